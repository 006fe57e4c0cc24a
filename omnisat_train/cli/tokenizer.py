"""``omnisat-train tokenizer fit|encode|decode|inspect|demo``.

``fit`` takes a dataset path of any supported format (detected: LeRobot folder, RLDS TFRecord, robomimic HDF5,
``.npz``; the older ``--npz FILE`` form still works) and fits one of the tokenizer kinds; ``encode``, ``decode`` and
``inspect`` read a saved action tokenizer of any kind. The ``.npz`` layout is the one of the bundled data: per-step
arrays of all episodes concatenated along axis 0, plus ``episode_ends`` (exclusive end of each episode).
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from omnisat_train.atomic import atomic_write_json
from omnisat_train.cli.dataset import (
    CLIError,
    chunk_episodes,
    dataset_spec,
    load_npz_episodes,
    read_dataset,
    reader_options,
)
from omnisat_train.smoke import DATA_DIR
from omnisat_train.tokenizer.config import PRESETS, preset
from omnisat_train.tokenizer.registry import (
    FIT_KINDS,
    fit_action_tokenizer,
    load_action_tokenizer,
    saved_kind,
)

DEMO_NPZ = DATA_DIR / "robosuite_panda" / "panda_osc_pose.npz"


def add_parser(sub: Any) -> None:
    tk = sub.add_parser("tokenizer", help="fit / use an action tokenizer").add_subparsers(dest="cmd", required=True)

    f = tk.add_parser("fit", help="fit on a dataset (LeRobot / RLDS / robomimic HDF5 / npz, detected) and save")
    f.add_argument("dataset", nargs="?", help="dataset path: a LeRobot folder, .tfrecord, .hdf5 or .npz")
    f.add_argument("--npz", help="(older form) an .npz episode file; same as giving it as DATASET")
    f.add_argument("--kind", default="omnisat", choices=FIT_KINDS, help="tokenizer kind (default omnisat)")
    f.add_argument("--key", help="action key (default: the format's own: action / steps/action / actions)")
    f.add_argument("--layout", default="single_arm",
                   help="'single_arm' or 'position=0,1,2;rotation=3-5;gripper=6' (groups of action dims)")
    f.add_argument("--embodiment", default="default", help="embodiment name (the mixture and policy use it)")
    f.add_argument("--fps", type=float, help="control rate, when the dataset does not record it (RLDS)")
    f.add_argument("--reader-option", action="append", default=[], metavar="KEY=VALUE",
                   help="extra episode-reader option (as for pretokenize), e.g. dims=[0,1,2,3,4,5,6]")
    f.add_argument("--preset", default="default", choices=sorted(PRESETS), help="OmniSAT config preset")
    f.add_argument("--coder", choices=("bpe", "place"),
                   help="OmniSAT ids: bpe (the preset's) or place (ids by stream place; docs/tokenizer.md round 9)")
    f.add_argument("--steps", type=int, help="OmniSAT training steps")
    f.add_argument("--chunk-len", type=int, help="action steps per chunk (default: OmniSAT's preset / 30)")
    f.add_argument("--batch-size", type=int)
    f.add_argument("--out", required=True, help="directory to write the tokenizer to")
    f.set_defaults(func=run_fit)

    e = tk.add_parser("encode", help="encode every chunk of an .npz file to a json list of id lists")
    e.add_argument("--tokenizer", required=True)
    e.add_argument("--npz", required=True)
    e.add_argument("--key", default="action")
    e.add_argument("--embodiment")
    e.add_argument("--chunk-len", type=int, default=30)
    e.add_argument("--stride", type=int, default=30)
    e.add_argument("--out", required=True)
    e.set_defaults(func=run_encode)

    d = tk.add_parser("decode", help="decode a json list of id lists to an .npz of actions")
    d.add_argument("--tokenizer", required=True)
    d.add_argument("--ids", required=True)
    d.add_argument("--horizon", type=int, required=True)
    d.add_argument("--embodiment")
    d.add_argument("--relaxed", action="store_true", help="repair malformed sequences and flag them")
    d.add_argument("--out", required=True)
    d.set_defaults(func=run_decode)

    i = tk.add_parser("inspect", help="print a tokenizer's summary (json)")
    i.add_argument("--tokenizer", required=True)
    i.set_defaults(func=run_inspect)

    m = tk.add_parser("demo", help="fit on the bundled robosuite Panda teleop data, print MAE and tokens per chunk")
    m.add_argument("--npz", default=str(DEMO_NPZ))
    m.add_argument("--preset", default="default", choices=sorted(PRESETS))
    m.add_argument("--steps", type=int, default=200)
    m.add_argument("--batch-size", type=int, default=2048)
    m.add_argument("--out", default="outputs/omnisat-panda")
    m.set_defaults(func=run_demo)


# --------------------------------------------------------------------------------------------- fit


def fit_dataset(args: argparse.Namespace) -> tuple[Any, dict[str, Any]]:
    """Read the dataset through the pretokenizer's reader, fit ``args.kind``, save with a model card."""
    from omnisat_train.episodes.episode import Episode
    from omnisat_train.tokenizer.model_card import write_tokenizer_card
    from omnisat_train.tokenizer.omnisat import EmbodimentData

    path = args.dataset or args.npz
    if path is None:
        raise CLIError("give the dataset path (or --npz FILE)")
    if args.dataset and args.npz:
        raise CLIError("give the dataset either as DATASET or as --npz, not both")
    spec = dataset_spec(path, embodiment=args.embodiment, layout=args.layout, action_key=args.key, fps=args.fps,
                        chunk_len=getattr(args, "chunk_len", None),
                        options=reader_options(getattr(args, "reader_option", [])))  # fmt: skip
    read = read_dataset(spec)
    episodes = [ep for ep in read if isinstance(ep, Episode)]
    skipped = [ep for ep in read if not isinstance(ep, Episode)]
    for s in skipped:
        print(f"skipped episode {s.episode_id}: {s.reason}", file=sys.stderr)
    if not episodes:
        raise CLIError(f"{path}: no usable episode ({len(skipped)} skipped)")
    data = [EmbodimentData(spec.name, [ep.actions.astype(np.float32) for ep in episodes], spec.layout)]
    if args.kind == "omnisat":
        given = (("steps", args.steps), ("chunk_len", args.chunk_len), ("batch_size", args.batch_size),
                 ("coder", getattr(args, "coder", None)))
        cfg = preset(args.preset, **{k: v for k, v in given if v is not None})
        tok = fit_action_tokenizer("omnisat", data, cfg, progress=True)
    else:
        tok = fit_action_tokenizer(args.kind, data, None, chunk_len=args.chunk_len or 30)
    tok.save_pretrained(args.out)
    training_data = {
        "path": spec.source.path, "format": spec.source.format, "embodiment": spec.name,
        "episodes": len(episodes), "skipped_episodes": len(skipped), "steps": int(sum(len(e) for e in episodes)),
        "fps": spec.fps,
    }  # fmt: skip
    write_tokenizer_card(tok, args.out, training_data)
    return tok, training_data


def print_report(tok: Any) -> None:
    rep = getattr(tok, "fit_report", None) or {}
    if not rep.get("embodiments"):
        print(f"fit: {saved_kind_name(tok)}, vocab {tok.vocab_size}, hash {tok.content_hash[:12]}")
        return
    print(f"fit: {rep['fit_seconds']} s, {rep['steps']} steps, vocab {tok.vocab_size}, hash {tok.content_hash[:12]}")
    for name, e in rep["embodiments"].items():
        print(
            f"[{name}] {e['train_episodes']} train / {e['val_episodes']} held-out episodes; "
            f"{100 * e['train_outside_fraction']:.1f}% of train values outside [-1, 1] (not clipped)"
        )
        for split in ("train", "val"):
            if split in e:
                r = e[split]
                print(
                    f"  {split:5s} chunks={r['chunks']:5d}  codes/chunk={r['codes_per_chunk']}  "
                    f"tokens/chunk={r['tokens_mean']:.1f} (p99 {r['tokens_p99']:.0f})  "
                    f"values/token={r['values_per_token']:.2f}  MAE norm={r['mae_norm']:.4f} "
                    f"(spline fit alone {r['fit_mae_norm']:.4f})  MAE orig={r['mae_orig']:.5f}"
                )


def saved_kind_name(tok: Any) -> str:
    member = getattr(tok, "member_kind", None)
    return f"{member} (per embodiment)" if member else str(getattr(tok, "kind", "omnisat"))


def run_fit(args: argparse.Namespace) -> int:
    tok, data = fit_dataset(args)
    print_report(tok)
    print(f"wrote {args.out} (tokenizer_config.json, README.md model card; {data['episodes']} episodes of "
          f"{data['path']})")  # fmt: skip
    # The same dataset options again: pretokenize must read the actions exactly as the fit did.
    nxt = ["omnisat-train", "pretokenize", str(args.dataset or args.npz), "--tokenizer", str(args.out), "--out",
           "SHARDS_DIR"]  # fmt: skip
    for flag, value, default in (("--layout", args.layout, "single_arm"), ("--key", args.key, None),
                                 ("--fps", args.fps, None), ("--chunk-len", args.chunk_len, None)):  # fmt: skip
        if value != default:
            nxt += [flag, str(value)]
    for option in args.reader_option:
        nxt += ["--reader-option", option]
    print("next: " + shlex.join(nxt))
    return 0


def _seconds(fn: Callable[[], object]) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def run_demo(args: argparse.Namespace) -> int:
    args.dataset, args.kind, args.key, args.layout, args.embodiment = None, "omnisat", None, "single_arm", "panda"
    args.chunk_len, args.fps = None, None
    tok, _ = fit_dataset(args)
    print_report(tok)
    chunks = chunk_episodes(load_npz_episodes(args.npz), 30, 1)
    big = np.concatenate([chunks] * max(1, 4096 // len(chunks) + 1))[:4096]
    ids = tok.encode(big, "panda")
    # Best of 3, as the benchmark reports it: a single first call also times one-off start-up (the encode's thread
    # pool, numpy's first touches), 43k instead of 60k chunks/s on the 2-core dev machine.
    enc = min(_seconds(lambda: tok.encode(big, "panda")) for _ in range(3))
    dec = min(_seconds(lambda: tok.decode(ids, 30, "panda")) for _ in range(3))
    print(f"throughput (batch 4096, 30x7, best of 3): encode {4096 / enc:,.0f} chunks/s, "
          f"decode {4096 / dec:,.0f} chunks/s")  # fmt: skip
    print(f"saved to {args.out}")
    return 0


# --------------------------------------------------------------------------------------------- use


def run_encode(args: argparse.Namespace) -> int:
    tok = load_action_tokenizer(args.tokenizer)
    chunks = chunk_episodes(load_npz_episodes(args.npz, args.key), args.chunk_len, args.stride)
    ids = tok.encode(chunks, args.embodiment)
    atomic_write_json(Path(args.out), {"content_hash": tok.content_hash, "horizon": args.chunk_len, "ids": ids},
                      indent=None)  # fmt: skip
    print(f"{len(ids)} chunks, {np.mean([len(r) for r in ids]):.1f} tokens/chunk -> {args.out}")
    return 0


def run_decode(args: argparse.Namespace) -> int:
    tok = load_action_tokenizer(args.tokenizer)
    doc = json.loads(Path(args.ids).read_text())
    if doc.get("content_hash") not in (None, tok.content_hash):
        raise CLIError(f"{args.ids} was encoded by a different tokenizer (hash {doc['content_hash'][:12]})")
    res = tok.decode(doc["ids"], args.horizon, args.embodiment, strict=not args.relaxed)
    if args.relaxed:
        np.savez(args.out, actions=res.actions, valid=res.valid)
        print(f"{int((~res.valid).sum())} of {len(res.valid)} sequences repaired")
    else:
        np.savez(args.out, actions=res)
    print(f"-> {args.out}")
    return 0


def run_inspect(args: argparse.Namespace) -> int:
    from omnisat_train.tokenizer.baselines.multi import PerEmbodimentTokenizer
    from omnisat_train.tokenizer.omnisat import OmniSATTokenizer

    tok = load_action_tokenizer(args.tokenizer)
    if isinstance(tok, OmniSATTokenizer):
        info = tok.inspect()
        info["fit_report"] = {k: v for k, v in info["fit_report"].items() if k != "loss_history"}
    else:  # a baseline: what identifies it (its fitted state is in its files)
        info = {
            "kind": saved_kind(args.tokenizer),
            "content_hash": tok.content_hash,
            "vocab_size": tok.vocab_size,
            "embodiments": tok.embodiments,
        }
        if isinstance(tok, PerEmbodimentTokenizer):
            info["member_kind"] = tok.member_kind
    json.dump(info, sys.stdout, indent=1)
    print()
    return 0
