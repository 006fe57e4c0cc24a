"""``omnisat-train pretokenize``: a dataset path + an action tokenizer -> training shards and a mixture table.

The simple case is one command: the dataset's format and rate are detected (:mod:`omnisat_train.cli.dataset`), an
embodiment spec for it is written to ``OUT/embodiments.yaml`` and a one-source mixture to ``OUT/mixture.yaml``, and
the shards are made by the same :func:`~omnisat_train.data.pretokenize.run_pretokenize` that
``recipes/pretokenize.py`` runs (resumable: the same command again continues, and several processes under
``accelerate launch`` split the work). Several datasets or custom options: write the spec YAML yourself and pass
``--specs``. Without ``--text-tokenizer`` a small BPE instruction tokenizer is trained on the dataset's instructions
and saved to ``OUT/text_tokenizer`` (enough for the CPU model; an Emu3 run passes Emu3's tokenizer).
"""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path
from typing import Any

import yaml

from omnisat_train.atomic import atomic_directory, atomic_write_text
from omnisat_train.cli.dataset import CLIError, dataset_spec, reader_options

SPECS_FILE = "embodiments.yaml"
MIXTURE_FILE = "mixture.yaml"
TEXT_TOKENIZER_DIR = "text_tokenizer"
#: Where training looks for the VQ model of the shards (next to them).
VQVAE_DIR = "vqvae"


def add_parser(sub: Any) -> None:
    p = sub.add_parser("pretokenize", help="dataset + action tokenizer -> webdataset shards + mixture.yaml",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("dataset", nargs="?", help="dataset path (LeRobot folder, .tfrecord, .hdf5, .npz)")
    p.add_argument("--specs", type=Path, help="embodiment spec YAML instead of a dataset path (several sources)")
    p.add_argument("--tokenizer", required=True, type=Path, help="action tokenizer directory (tokenizer fit --out)")
    p.add_argument("--out", required=True, type=Path, help="output folder: one shard set per embodiment")
    p.add_argument("--text-tokenizer", type=Path, help="HF text tokenizer dir (default: train a small one)")
    p.add_argument("--vqvae", type=Path, help="Emu3VQVAE directory (needed with --camera); 'tiny': a seeded "
                   "random 64-code VQ model for CPU plumbing trials")
    p.add_argument("--reader-option", action="append", default=[], metavar="KEY=VALUE",
                   help="extra episode-reader option, e.g. frames_path=images.npz or instruction_key=episode_language")
    p.add_argument("--embodiment", help="embodiment name (default: the tokenizer's, when it has one)")
    p.add_argument("--layout", default="single_arm", help="as for tokenizer fit")
    p.add_argument("--key", help="action key (default: the format's own)")
    p.add_argument("--fps", type=float, help="control rate, when the dataset does not record it (RLDS)")
    p.add_argument("--chunk-len", type=int, help="action steps per keyframe chunk (default: 1 s of steps)")
    p.add_argument("--camera", nargs="+", default=[], metavar="VIEW", help="camera views to VQ-encode")
    p.add_argument("--episodes-per-shard", type=int, default=64)
    p.add_argument("--vq-batch-size", type=int, default=64)
    p.add_argument("--device", help="VQ device (default: this process's GPU, else CPU)")
    p.set_defaults(func=run)


def _embodiment(args: argparse.Namespace, tok_dir: Path) -> str:
    from omnisat_train.tokenizer.registry import load_action_tokenizer

    names = list(load_action_tokenizer(tok_dir).embodiments)
    if args.embodiment:
        if args.embodiment not in names:
            raise CLIError(f"{tok_dir}: the tokenizer knows embodiments {names}, not {args.embodiment!r}")
        return args.embodiment
    if len(names) != 1:
        raise CLIError(f"{tok_dir}: the tokenizer knows embodiments {names}; pick one with --embodiment")
    return names[0]


def _text_tokenizer(specs: dict[str, Any], out: Path, vqvae: Path | None) -> Path:
    """Train and save a small instruction tokenizer (with the VQ model's visual tokens) unless one is there."""
    import dataclasses
    import json

    from omnisat_train.core.vision import EMU3_CODEBOOK_SIZE
    from omnisat_train.data.spec_episodes import read_spec_episodes
    from omnisat_train.smoke.text_tokenizer import train_instruction_tokenizer

    path = out / TEXT_TOKENIZER_DIR
    if (path / "tokenizer.json").is_file():
        return path
    # Instructions only: the spec without its camera views, so no video is decoded for this.
    texts = [getattr(e, "instruction", None) for s in specs.values()
             for e in read_spec_episodes(dataclasses.replace(s, camera_views=()))]  # fmt: skip
    texts = [t for t in texts if t] or list(specs)  # no instruction in the data: the names, so BPE has text
    # Without a VQ model training still lays out Emu3's visual token range (its 32768 codes).
    codebook = json.loads((vqvae / "config.json").read_text())["codebook_size"] if vqvae else EMU3_CODEBOOK_SIZE
    tok = train_instruction_tokenizer(texts, vocab_size=384, codebook_size=codebook)
    with atomic_directory(path) as tmp:
        tok.save_pretrained(tmp)
    print(f"wrote {path} (a small BPE instruction tokenizer for CPU runs; pass --text-tokenizer for Emu3's)")
    return path


def _tiny_vqvae(out: Path) -> Path:
    """The smoke build's tiny random-init VQ model (seeded, so every call makes the same one) in ``OUT/vqvae``."""
    import torch
    from transformers import Emu3VQVAE

    from omnisat_train.smoke.build import tiny_vqvae_config

    dest = out / VQVAE_DIR
    if not (dest / "config.json").is_file():
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(0)
            model = Emu3VQVAE(tiny_vqvae_config()).eval()
        with atomic_directory(dest) as tmp:
            model.save_pretrained(tmp)
        print(f"wrote {dest} (a tiny random VQ model: for CPU trials only; pass Emu3's VQ model for real runs)")
    return dest


def _keep_vqvae(vqvae: Path, out: Path) -> Path:
    """A copy of the VQ model in ``OUT/vqvae``: where training looks for it, to put it in every checkpoint."""
    import shutil

    if str(vqvae) == "tiny":
        return _tiny_vqvae(out)
    dest = out / VQVAE_DIR
    if not (vqvae / "config.json").is_file():
        raise CLIError(f"--vqvae {vqvae}: no config.json (an Emu3VQVAE save_pretrained directory is needed)")
    if dest.resolve() == vqvae.resolve() or (dest / "config.json").is_file():
        return dest
    with atomic_directory(dest) as tmp:
        shutil.copytree(vqvae, tmp, dirs_exist_ok=True)
    return dest


def write_simple_case(args: argparse.Namespace) -> tuple[Path, Path]:
    """``OUT/embodiments.yaml`` (the detected spec) and ``OUT/mixture.yaml`` for one dataset path."""
    name = _embodiment(args, args.tokenizer)
    spec = dataset_spec(args.dataset, embodiment=name, layout=args.layout, action_key=args.key, fps=args.fps,
                        chunk_len=args.chunk_len, camera_views=args.camera,
                        options=reader_options(args.reader_option))  # fmt: skip
    d = spec.to_dict()
    for derived in ("chunk_steps", "keyframe_stride_steps"):
        d.pop(derived)
    d["norm_stats"] = f"{name}/norm_stats.json"
    args.out.mkdir(parents=True, exist_ok=True)
    specs_file = atomic_write_text(args.out / SPECS_FILE, yaml.safe_dump({"embodiments": [d]}, sort_keys=False))
    mixture = {
        "name": f"{name}_only",
        "description": f"{spec.source.format} dataset {spec.source.path} as embodiment {name!r}",
        "sources": [{"embodiment": name, "shards": f"{name}/shard-*.tar", "weight": 1}],
    }
    mixture_file = atomic_write_text(args.out / MIXTURE_FILE, yaml.safe_dump(mixture, sort_keys=False))
    return specs_file, mixture_file


def _mixture_for(specs_file: Path, names: list[str], out: Path) -> Path:
    mixture = {
        "name": specs_file.stem,
        "description": f"every embodiment of {specs_file}, equal weight per sample",
        "sources": [{"embodiment": n, "shards": f"{n}/shard-*.tar", "weight": 1} for n in names],
    }
    out.mkdir(parents=True, exist_ok=True)
    return atomic_write_text(out / MIXTURE_FILE, yaml.safe_dump(mixture, sort_keys=False))


def _vocab_rows(text_tokenizer: Path) -> int:
    """Rows the model's base vocabulary needs for ``text_tokenizer``, rounded up to a multiple of 128."""
    from transformers import AutoTokenizer

    return -(-len(AutoTokenizer.from_pretrained(text_tokenizer)) // 128) * 128


def run(args: argparse.Namespace) -> int:
    from omnisat_train.data.embodiment import load_embodiment_specs
    from omnisat_train.data.pretokenize import run_pretokenize

    if not args.tokenizer.is_dir():
        raise CLIError(f"--tokenizer {args.tokenizer}: no such directory")
    if (args.dataset is None) == (args.specs is None):
        raise CLIError("give a dataset path or --specs YAML (exactly one)")
    if args.camera and args.vqvae is None:
        raise CLIError("--camera needs --vqvae (the VQ model that turns frames into image tokens)")
    if args.specs is not None:
        specs_file = args.specs
        names = list(load_embodiment_specs(specs_file))
        mixture_file = _mixture_for(specs_file, names, args.out)
    else:
        specs_file, mixture_file = write_simple_case(args)
    specs = load_embodiment_specs(specs_file)
    vqvae = _keep_vqvae(args.vqvae, args.out) if args.vqvae is not None else None
    text = args.text_tokenizer or _text_tokenizer(specs, args.out, vqvae)
    metas = run_pretokenize(
        specs_file, args.out, action_tokenizer=args.tokenizer, text_tokenizer=text, vqvae=vqvae,
        episodes_per_shard=args.episodes_per_shard, vq_batch_size=args.vq_batch_size, device=args.device,
    )  # fmt: skip
    if not metas:  # not rank 0 of a multi-process run: rank 0 reports
        return 0
    for name, meta in metas.items():
        c = meta["counts"]
        print(f"wrote {args.out / name}: {len(meta['shards'])} shard(s), {c['episodes']} episodes "
              f"({c['skipped']} skipped, see report.json)")  # fmt: skip
    print(f"wrote {specs_file} and {mixture_file}")
    nxt = ["accelerate", "launch", "recipes/emu3_finetune.py", "--data.no_build_smoke_data",
           "--data.shard_dir", str(args.out), "--data.mixture", str(mixture_file),
           "--action_tokenizer.path", str(args.tokenizer), "--model.tokenizer_path", str(text),
           "--output_dir", "runs", "--run_name", "my_policy"]  # fmt: skip
    if args.text_tokenizer is None:  # the small CPU model: its base vocabulary must hold the text tokenizer
        nxt += ["--model.vocab_size", str(_vocab_rows(text))]
    print("next: " + shlex.join(nxt))
    return 0
