"""The CPU smoke dataset: pretokenized shards built by one call from the real episodes bundled in ``omnisat_train/smoke/data/``.

``build_smoke_shards(out_dir)`` fits everything a smoke run needs, from the bundled data only (no Hub), and
pretokenizes into ``out_dir``::

    out_dir/
        text_tokenizer/       byte-level BPE trained on the Bridge instructions + Emu3 specials + visual tokens
        vqvae/                a tiny random-init Emu3VQVAE (seeded): 64x64 frames -> 16x16 grids of 64 codes
        action_tokenizer/     OmniSAT fitted on both embodiments (small codebooks, a few steps)
        shards/robot/ ...     Bridge WidowX: 25 episodes, 2 keyframes each, one real camera view
        shards/human/ ...     MediaPipe hand keypoints: 7 episodes of 2-3 keyframes, no camera frames
        smoke.json            manifest (written last: its presence means the build is complete)

The build is deterministic and resumable: every part is written atomically (a killed build leaves a part complete
or absent), finished parts are loaded, not refitted, and pretokenization resumes shard by shard (the VQ model
fingerprints the same built in memory or loaded back from ``vqvae/``). ``data_mixing/cpu_smoke.yaml`` mixes the
two shard sets (its patterns are relative to ``shards/``).
"""

from __future__ import annotations

import json
import logging
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

from omnisat_train.atomic import atomic_directory, atomic_write_json
from omnisat_train.data.embodiment import EmbodimentSpec, load_embodiment_specs
from omnisat_train.data.pretokenize import pretokenize
from omnisat_train.data.spec_episodes import read_spec_episodes
from omnisat_train.data.tokenization import Tokenizers
from omnisat_train.smoke import DATA_DIR

#: The bundled raw episodes (package data; see smoke/data/README.md for sources and licenses).
SMOKE_DATA_DIR = DATA_DIR
SMOKE_SPECS = SMOKE_DATA_DIR / "embodiments.yaml"
MANIFEST = "smoke.json"
#: Bump when the build changes what it produces: an old out_dir is then rebuilt instead of reused.
#: 2: batch-independent OmniSAT encode (a few near-tie codes differ from version 1's shards).
#: 3: shard format 2 (member checksums, id ranges in meta.json) and a path-independent VQ fingerprint.
#: 4: OmniSAT resamples chunks shorter than a piecewise-constant group's grid (the 5-step robot gripper's codes).
SMOKE_VERSION = 4
#: Written when a build starts: a partial build of another version is cleared, not resumed.
BUILDING = "building.json"
#: Everything a build writes under out_dir (``tokenized/`` holds the shards made with other action tokenizers).
_PATH_FIELDS = ("shards", "text_tokenizer", "vqvae", "action_tokenizer")
_BUILD_PARTS = ("text_tokenizer", "vqvae", "action_tokenizer", "shards", "tokenized", MANIFEST, BUILDING)
SEED = 0

log = logging.getLogger(__name__)


def tiny_vqvae_config():
    """A ~0.3M-parameter Emu3VQVAE: spatial factor 4 (three resolution levels), 64 codes."""
    from transformers import Emu3VQVAEConfig

    return Emu3VQVAEConfig(
        codebook_size=64, embed_dim=4, latent_channels=4, base_channels=32, channel_multiplier=[1, 1, 1],
        num_res_blocks=1, attn_resolutions=[], temporal_downsample_factor=2, hidden_size=32, num_attention_heads=1,
    )  # fmt: skip


def smoke_omnisat_config():
    """OmniSAT small enough to fit in ~3 s on 2 cores; 5-step robot chunks and 30-step human chunks."""
    from omnisat_train.tokenizer.config import GroupConfig, preset

    groups = {"position": GroupConfig(32, 3), "rotation": GroupConfig(32, 3), "gripper": GroupConfig(16, 0)}
    return preset(
        "tiny", chunk_len=5, extra_chunk_lens=(30,), groups=groups, default_group=GroupConfig(32, 3),
        num_levels=3, steps=8, batch_size=256, kmeans_init_chunks=512, kmeans_iters=5,
        bpe_vocab_size=256, bpe_train_chunks=1000, seed=SEED,
    )  # fmt: skip


@dataclass(frozen=True)
class SmokeArtifacts:
    """Paths of a built smoke dataset."""

    root: Path
    shards: Path
    """Holds one shard set per embodiment (``robot/``, ``human/``): the ``data_root`` of ``cpu_smoke.yaml``."""
    text_tokenizer: Path
    vqvae: Path
    action_tokenizer: Path
    action_tokenizer_hash: str
    embodiments: tuple[str, ...]

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in d.items()}


def _load_or_build_text_tokenizer(
    path: Path, specs: dict[str, EmbodimentSpec], episodes: dict, codebook_size: int
):
    from transformers import PreTrainedTokenizerFast

    from omnisat_train.smoke.text_tokenizer import train_instruction_tokenizer

    if (path / "tokenizer.json").is_file():
        return PreTrainedTokenizerFast.from_pretrained(path)
    texts = [e.instruction for name in specs for e in episodes[name] if getattr(e, "instruction", None)]
    tok = train_instruction_tokenizer(texts, vocab_size=384, codebook_size=codebook_size)
    with atomic_directory(path) as tmp:
        tok.save_pretrained(tmp)
    return tok


def _load_or_build_vqvae(path: Path):
    from transformers import Emu3VQVAE

    if (path / "config.json").is_file():
        return Emu3VQVAE.from_pretrained(path).eval()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(SEED)
        model = Emu3VQVAE(tiny_vqvae_config()).eval()
    with atomic_directory(path) as tmp:
        model.save_pretrained(tmp)
    return model


def _load_or_fit_action_tokenizer(path: Path, specs: dict[str, EmbodimentSpec], episodes: dict):
    from omnisat_train.episodes.episode import Episode
    from omnisat_train.tokenizer.omnisat import EmbodimentData, OmniSATTokenizer
    from omnisat_train.tokenizer.registry import load_action_tokenizer

    if (path / "tokenizer_config.json").is_file():
        return load_action_tokenizer(path)
    data = [
        EmbodimentData(name, [e.actions for e in episodes[name] if isinstance(e, Episode)], spec.layout)
        for name, spec in specs.items()
    ]
    tok = OmniSATTokenizer.fit(data, config=smoke_omnisat_config(), progress=False)
    tok.save_pretrained(path)
    return tok


def load_smoke_artifacts(out_dir: str | Path) -> SmokeArtifacts | None:
    """The artifacts of a complete build in ``out_dir`` (None when absent, incomplete or from another version)."""
    manifest = Path(out_dir) / MANIFEST
    if _version_mark(manifest) != SMOKE_VERSION:
        return None
    root = Path(out_dir).resolve()
    # Paths are stored relative to out_dir, so a moved or copied build stays usable.
    try:
        a = json.loads(manifest.read_text())["artifacts"]
        return SmokeArtifacts(
            root=root, shards=root / a["shards"], text_tokenizer=root / a["text_tokenizer"],
            vqvae=root / a["vqvae"], action_tokenizer=root / a["action_tokenizer"],
            action_tokenizer_hash=a["action_tokenizer_hash"], embodiments=tuple(a["embodiments"]),
        )  # fmt: skip
    except (KeyError, TypeError) as e:
        log.warning("%s: manifest lacks %s; rebuilding", manifest, e)
        return None


def _version_mark(path: Path) -> int | None:
    """The ``version`` of a manifest or building mark; None when absent or unreadable (a cache: rebuilt)."""
    if not path.is_file():
        return None
    try:
        d = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        log.warning("%s: unreadable (%s); treating the build as unknown", path, e)
        return None
    return d.get("version") if isinstance(d, dict) else None


def build_smoke_shards(
    out_dir: str | Path, *, episodes_per_shard: int = 4, progress: bool = False
) -> SmokeArtifacts:
    """Build (or reuse) the pretokenized smoke dataset in ``out_dir``; returns its paths. Single process."""
    from omnisat_train.core.vision import VQImageEncoder

    out = Path(out_dir).resolve()
    done = load_smoke_artifacts(out)
    if done is not None:
        return done
    if not SMOKE_SPECS.is_file():
        raise FileNotFoundError(f"bundled smoke data not found at {SMOKE_DATA_DIR} (needs a repo checkout)")
    out.mkdir(parents=True, exist_ok=True)
    _clear_other_version(out)
    for part in _PATH_FIELDS[1:]:  # temp dirs of an atomic part write that a SIGKILL interrupted
        for stale in out.glob(f".{part}.*"):
            shutil.rmtree(stale, ignore_errors=True)
    atomic_write_json(out / BUILDING, {"version": SMOKE_VERSION})
    specs = load_embodiment_specs(SMOKE_SPECS)
    episodes = {name: read_spec_episodes(spec) for name, spec in specs.items()}

    vqvae = _load_or_build_vqvae(out / "vqvae")
    text = _load_or_build_text_tokenizer(out / "text_tokenizer", specs, episodes, vqvae.config.codebook_size)
    action = _load_or_fit_action_tokenizer(out / "action_tokenizer", specs, episodes)
    tok = Tokenizers(action=action, frames=VQImageEncoder(vqvae), text=text)
    pretokenize(
        list(specs.values()), tok, out / "shards", episodes=episodes,
        episodes_per_shard=episodes_per_shard, progress=progress,
    )  # fmt: skip
    artifacts = SmokeArtifacts(
        root=out, shards=out / "shards", text_tokenizer=out / "text_tokenizer", vqvae=out / "vqvae",
        action_tokenizer=out / "action_tokenizer", action_tokenizer_hash=action.content_hash,
        embodiments=tuple(specs),
    )  # fmt: skip
    stored = {k: (str(Path(v).relative_to(out)) if k in _PATH_FIELDS else v) for k, v in artifacts.to_dict().items()
              if k != "root"}  # fmt: skip
    atomic_write_json(out / MANIFEST, {"version": SMOKE_VERSION, "artifacts": stored})
    (out / BUILDING).unlink()
    return artifacts


def _clear_other_version(out: Path) -> None:
    """Remove the parts of a build made by another smoke version (complete or not), or by an unknown one (parts
    without a version mark); a same-version partial build is kept and resumed. Only the names a build writes are
    touched."""
    marks = [_version_mark(f) for f in (out / MANIFEST, out / BUILDING) if f.is_file()]
    if marks and all(v == SMOKE_VERSION for v in marks):
        return
    if not marks and not any((out / name).exists() for name in _BUILD_PARTS):
        return  # an empty (or unrelated) directory
    log.warning(
        "%s: smoke build of version %s, this is version %d: rebuilding",
        out,
        marks or "unknown",
        SMOKE_VERSION,
    )
    for name in _BUILD_PARTS:
        path = out / name
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()


def smoke_sample_builder(artifacts: SmokeArtifacts, max_length: int = 8192):
    """``(text_tokenizer, SampleBuilder)`` for the smoke shards, without a model.

    The action vocab is the one :func:`omnisat_train.core.vocab.add_action_tokens` gives a model whose embedding has
    ``len(text_tokenizer)`` rows (no row padding): action ids, ``<|action start|>``/``<|action end|>``, one tag
    per embodiment. The training recipe gets the same from ``add_action_tokens`` on its model.
    """
    from transformers import PreTrainedTokenizerFast

    from omnisat_train.core.sequence import SampleBuilder, SampleConfig
    from omnisat_train.core.vision import ImageLayout
    from omnisat_train.core.vocab import ActionVocab
    from omnisat_train.tokenizer.registry import load_action_tokenizer

    text = PreTrainedTokenizerFast.from_pretrained(artifacts.text_tokenizer)
    action = load_action_tokenizer(artifacts.action_tokenizer)
    first, size, embs = len(text), action.vocab_size, tuple(action.embodiments)
    vocab = ActionVocab(
        first_id=first, size=size, action_start_id=first + size, action_end_id=first + size + 1,
        embodiments=embs, embodiment_tag_ids=tuple(range(first + size + 2, first + size + 2 + len(embs))),
        content_hash=action.content_hash, vocab_size=first + size + 2 + len(embs),
    )  # fmt: skip
    codebook = json.loads((artifacts.vqvae / "config.json").read_text())["codebook_size"]
    layout = ImageLayout.from_tokenizer(text, codebook)
    return text, SampleBuilder(vocab, layout, SampleConfig(max_length=max_length, bos_id=text.bos_token_id))
