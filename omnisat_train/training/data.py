"""The data side of a training run: where the shards come from, and the held-back / training split.

Three questions, answered once per run and the same way on every rank:

1. **Which shards?** A pretokenized dataset: ``data.shard_dir`` holding one shard set per embodiment, made with
   the action tokenizer ``action_tokenizer.path`` (the smoke data is one too, built before training by
   :mod:`omnisat_train.smoke.prepare`). Action ids never meet a model trained with another tokenizer: the loader
   checks every shard set's content hash.
2. **Which episodes are held back?** Per embodiment, the ``eval.holdout_episodes`` episodes whose
   ``sha256("<embodiment>/<episode_id>")`` is smallest: stable across runs, world sizes and shard layouts, and
   independent of the mixture's order. The training streams never see them (:class:`TrainSplit`).
3. **How long is an epoch?** The training split's tokens divided by the row capacity of one optimizer step
   (:func:`estimate_steps_per_epoch`), from the shard journals' token counts, without reading a sample.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from omnisat_train.core.records import TokenizedEpisode
from omnisat_train.data.mixing import Mixture, SourceIndex, load_mixture, source_shards, vq_codebook_size
from omnisat_train.data.shard_format import ShardFormatError, read_journal
from omnisat_train.data.shards import ShardSet
from omnisat_train.tokenizer.registry import load_action_tokenizer

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------------------------- the shards


@dataclass
class RunData:
    """What the loop needs from the data side (identical on every rank)."""

    data_root: Path
    """``data_root`` of the mixture: one shard set per embodiment below it."""
    mixture: Mixture
    """The mixture table."""
    action_tokenizer: Any
    """The action tokenizer the shards' action ids come from (its ``content_hash`` is checked on read)."""
    text_tokenizer: Any
    """HF text tokenizer of the instructions (ids = the model's base vocabulary)."""
    codebook_size: int
    """VQ codes per image token grid (the model's visual tokens): the size recorded with the shards."""
    norm_stats: dict[str, Path] = field(default_factory=dict)
    """Per embodiment, the dataset's ``norm_stats.json`` (copied into every checkpoint)."""
    state_stats: dict[str, Path] = field(default_factory=dict)
    """Per embodiment fed proprioceptive state, its shards' ``state_stats.json`` (the state bins; copied into every
    checkpoint so that serving quantizes state as pretokenization did)."""
    vqvae_path: Path | None = None
    """The VQ model the shards' grids were made with, when given or found (:func:`locate_vqvae`): copied into
    every checkpoint so that a policy encodes camera frames exactly as pretokenization did."""


def prepare_data(
    *,
    shard_dir: str | Path,
    mixture: str,
    action_tokenizer: Any = None,
    action_tokenizer_path: str | Path | None = None,
    text_tokenizer_path: str | Path | None = None,
    codebook_size: int | None = None,
    vqvae_path: str | Path | None = None,
) -> RunData:
    """Open the run's shards and tokenizers (read only: the smoke data is built before training, by
    :func:`omnisat_train.smoke.prepare.with_smoke_data`).

    ``action_tokenizer`` (an object) wins over ``action_tokenizer_path``; one of them is required (the tokenizer the
    shards were made with), and ``text_tokenizer_path`` too (an Emu3 checkpoint directory holds its tokenizer).
    ``vqvae_path`` names the VQ model of the shards' images (default: found by :func:`locate_vqvae`).
    """
    from transformers import AutoTokenizer

    from omnisat_train.core.vision import EMU3_CODEBOOK_SIZE

    mix = load_mixture(mixture)
    if action_tokenizer is None and action_tokenizer_path is not None:
        action_tokenizer = load_action_tokenizer(action_tokenizer_path)
    if action_tokenizer is None:
        raise ValueError(
            "a pretokenized dataset needs its action tokenizer: set action_tokenizer.path (the tokenizer the "
            "shards were made with) or pass action_tokenizer="
        )
    if text_tokenizer_path is None:
        raise ValueError(
            "a pretokenized dataset needs a text tokenizer: set model.tokenizer_path (or model.path)"
        )
    root, text_dir = Path(shard_dir), Path(text_tokenizer_path)
    # The VQ model's size, recorded in meta.json at pretokenization; Emu3's only when no set holds images.
    recorded = vq_codebook_size(mix, root)
    if codebook_size and recorded and codebook_size != recorded:
        raise ValueError(
            f"codebook_size={codebook_size}, but the shards hold codes of a {recorded}-code VQ model"
        )
    text_tokenizer = AutoTokenizer.from_pretrained(text_dir)
    # Without images in any set: the text tokenizer's own visual tokens (Emu3's 32,768, or a small test vocab's).
    codebook = codebook_size or recorded or _visual_token_count(text_tokenizer) or EMU3_CODEBOOK_SIZE
    norm_stats, state_stats = {}, {}
    for src in mix.sources:
        for p in sorted(Path(root).glob(src.shards)):
            stats = p.parent / "norm_stats.json"
            if stats.is_file():
                norm_stats.setdefault(src.embodiment, stats)
            if (p.parent / "state_stats.json").is_file():
                state_stats.setdefault(src.embodiment, p.parent / "state_stats.json")
    return RunData(
        data_root=Path(root), mixture=mix, action_tokenizer=action_tokenizer,
        text_tokenizer=text_tokenizer, codebook_size=codebook, norm_stats=norm_stats,
        state_stats=state_stats,
        vqvae_path=locate_vqvae(mix, root, vqvae_path),
    )  # fmt: skip


# --------------------------------------------------------------------------------------------- inference files

#: Folders named so next to (or above) the shard root are where :func:`locate_vqvae` looks for the VQ model.
VQVAE_DIR = "vqvae"
#: How many levels above the shard root :func:`locate_vqvae` looks (the smoke build's other-tokenizer shards
#: sit at ``<root>/tokenized/<hash>/shards``, its VQ model at ``<root>/vqvae``).
_VQ_SEARCH_LEVELS = 3


def recorded_vq_fingerprints(mixture: Mixture, data_root: str | Path) -> set[str]:
    """The VQ fingerprints recorded with the mixture's shard sets that hold camera frames."""
    found = set()
    for src in mixture.sources:
        for shard_set in source_shards(src, data_root)[1].values():
            if shard_set.meta["spec"].get("camera_views"):
                found.add(shard_set.meta["fingerprint"]["vq"])
    return found


def locate_vqvae(mixture: Mixture, data_root: str | Path, explicit: str | Path | None = None) -> Path | None:
    """The directory of the VQ model the shards' grids were made with, identified by its fingerprint.

    The shards record only the VQ model's fingerprint (weights + config + normalization), not its path; a policy
    must encode camera frames with exactly that model, so the checkpoint carries a copy. ``explicit`` is checked
    (a mismatch is an error); without it ``vqvae/`` folders at and above ``data_root`` are tried. None when no
    shard set holds images, or when no candidate matches (logged: such a checkpoint cannot serve images).
    """
    wanted = recorded_vq_fingerprints(mixture, data_root)
    if not wanted:
        return None
    if len(wanted) > 1:
        log.warning("shard sets were made with %d different VQ models; checkpoints get none", len(wanted))
        return None
    root = Path(data_root).resolve()
    candidates = [Path(explicit)] if explicit is not None else [
        d / VQVAE_DIR for d in [root, *list(root.parents)[:_VQ_SEARCH_LEVELS]]
    ]  # fmt: skip
    for cand in candidates:
        if (cand / "config.json").is_file() and _vq_dir_fingerprint(cand) in wanted:
            return cand
    if explicit is not None:
        raise ValueError(f"vqvae_path={explicit}: not the VQ model the shards in {data_root} were made with")
    log.warning("no VQ model matching the shards found at %s; checkpoints will not serve camera frames",
                [str(c) for c in candidates])  # fmt: skip
    return None


def _vq_dir_fingerprint(path: Path) -> str:
    """The fingerprint of a saved VQ model, built with the plain constructor + its safetensors: the trainer runs
    this under ZeRO-3, where ``from_pretrained`` would build the model under ``zero.Init`` (partitioned, empty
    parameters) and fail initializing them."""
    import torch
    from safetensors.torch import load_file
    from transformers import Emu3VQVAE, Emu3VQVAEConfig

    from omnisat_train.core.vision import VQImageEncoder
    from omnisat_train.data.tokenization import vq_fingerprint

    with torch.random.fork_rng(devices=[]):  # the constructor's random init must not move the run's seeded RNG
        model = Emu3VQVAE(Emu3VQVAEConfig.from_pretrained(path))
    weights = path / "model.safetensors"
    if not weights.is_file():
        raise ValueError(f"{path}: no model.safetensors (a VQ model folder written by save_pretrained)")
    model.load_state_dict(load_file(str(weights)), strict=True)
    return vq_fingerprint(VQImageEncoder(model.eval()))


def _visual_token_count(text_tokenizer: Any) -> int:
    from omnisat_train.core.vision import VISUAL_TOKEN

    prefix = VISUAL_TOKEN.split("{")[0]
    return sum(1 for t in text_tokenizer.get_vocab() if t.startswith(prefix))


def _state_input(data: RunData, embodiment: str) -> dict[str, Any] | None:
    """The embodiment's state input in ``policy_config.json``: its width and the bins' json in the checkpoint."""
    path = data.state_stats.get(embodiment)
    if path is None:
        return None
    return {"dim": len(json.loads(Path(path).read_text())["low"]), "stats": f"state_stats/{embodiment}.json"}


def policy_config(data: RunData, sources: Sequence[SourceIndex], sample_config: Any) -> dict[str, Any]:
    """What a policy needs to rebuild the training prompt from a camera frame and an instruction
    (``policy_config.json`` of every checkpoint): the sample config's prompt fields, the VQ model's
    normalization and grid factor, and per embodiment its camera views, frame size, chunk horizon and action dim.

    The frame size is the one the shards' grids were encoded at (pretokenization does not resize: a reader gives
    one size per embodiment), read from each embodiment's first sample.
    """
    vq = None
    if data.vqvae_path is not None:
        cfg = json.loads((Path(data.vqvae_path) / "config.json").read_text())
        vq = {"dir": VQVAE_DIR, "codebook_size": int(cfg["codebook_size"]),
              "spatial_factor": 2 ** (len(cfg["channel_multiplier"]) - 1),
              "image_mean": [0.5, 0.5, 0.5], "image_std": [0.5, 0.5, 0.5],  # VQImageEncoder's, in the fingerprint
              "fingerprint": sorted(recorded_vq_fingerprints(data.mixture, data.data_root))[0]}  # fmt: skip
    embodiments: dict[str, Any] = {}
    for src in sources:
        emb = src.source.embodiment
        if emb in embodiments:
            continue
        spec = ShardSet.open(src.readers[0].path.parent).meta["spec"]
        views = list(spec.get("camera_views") or [])
        size = None
        if views and vq is not None:
            h, w = np.asarray(src[0].frames[0].views[0]).shape
            size = [int(h) * vq["spatial_factor"], int(w) * vq["spatial_factor"]]
        embodiments[emb] = {"camera_views": views, "image_size": size, "horizon": int(spec["chunk_steps"]),
                            "action_dim": int(spec["layout"]["dim"]), "fps": float(spec["fps"]), "state": _state_input(data, emb)}  # fmt: skip
    sc = sample_config
    prompt = {"max_length": sc.max_length, "bos_id": sc.bos_id, "system_ids": list(sc.system_ids),
              "embodiment_tag": sc.embodiment_tag, "max_frames": sc.max_frames}  # fmt: skip
    return {
        "format_version": 1,
        "sample_config": prompt,
        "codebook_size": data.codebook_size,
        "vq": vq,
        "embodiments": embodiments,
    }


# --------------------------------------------------------------------------------------------- held-back split


@dataclass(frozen=True)
class EpisodeRef:
    """Where one episode of a mixture source lives."""

    embodiment: str
    episode_id: str
    source: int
    """Index of the mixture row."""
    index: int
    """Sample index in the source's flat index."""


def holdout_key(embodiment: str, episode_id: str) -> str:
    return hashlib.sha256(f"{embodiment}/{episode_id}".encode()).hexdigest()


def _journal_entries(reader: Any) -> list[dict[str, Any]] | None:
    """The per-episode entries of a shard's journal (``shard-*.json``, written with every tar), None without one."""
    journal = reader.path.with_suffix(".json")
    return read_journal(journal)["episodes"] if journal.is_file() else None


def source_episode_ids(source: SourceIndex) -> list[str]:
    """Episode ids of a source in its flat-index order: from the shard journals, falling back to each sample's
    small json member."""
    ids: list[str] = []
    for reader, count in zip(source.readers, source.counts):
        entries = _journal_entries(reader)
        if entries is not None and len(entries) == count:
            ids += [e["episode_id"] for e in entries]
        else:
            ids += [json.loads(reader.read_raw(i)["json"])["episode_id"] for i in range(int(count))]
    return ids


def split_holdout(sources: Sequence[SourceIndex], per_embodiment: int) -> list[EpisodeRef]:
    """The held-back episodes: per embodiment, the ``per_embodiment`` smallest :func:`holdout_key`."""
    by_emb: dict[str, list[tuple[str, EpisodeRef]]] = {}
    for s, src in enumerate(sources):
        emb = src.source.embodiment
        for i, eid in enumerate(source_episode_ids(src)):
            by_emb.setdefault(emb, []).append((holdout_key(emb, eid), EpisodeRef(emb, eid, s, i)))
    held = []
    for emb, refs in by_emb.items():
        if per_embodiment >= len(refs):
            raise ValueError(
                f"eval.holdout_episodes={per_embodiment} but embodiment {emb!r} has only {len(refs)} episodes; "
                "nothing would be left to train on"
            )
        held += [r for _, r in sorted(refs, key=lambda kr: kr[0])[:per_embodiment]]
    return held


class TrainSplit:
    """A mixture source without its held-back samples; the interface of :class:`~omnisat_train.data.mixing.SourceIndex`
    that :class:`~omnisat_train.data.mixing.MixtureStream` uses (``len``, indexing, ``source``, ``content_hash``)."""

    def __init__(self, base: SourceIndex, exclude: Sequence[int] = ()) -> None:
        drop = set(int(i) for i in exclude)
        self.base = base
        self.source = base.source
        self.content_hash = base.content_hash
        self.keep = np.array([i for i in range(len(base)) if i not in drop], dtype=np.int64)
        if len(self.keep) == 0:
            raise ValueError(f"mixture source {base.source.embodiment!r}: every sample is held back")

    def __len__(self) -> int:
        return len(self.keep)

    def __getitem__(self, i: int) -> TokenizedEpisode:
        return self.base[int(self.keep[i])]


def train_sources(sources: Sequence[SourceIndex], held: Sequence[EpisodeRef]) -> list[TrainSplit]:
    return [TrainSplit(src, [r.index for r in held if r.source == s]) for s, src in enumerate(sources)]


def load_episodes(sources: Sequence[SourceIndex], refs: Sequence[EpisodeRef]) -> list[TokenizedEpisode]:
    return [sources[r.source][r.index] for r in refs]


# --------------------------------------------------------------------------------------------- epoch length


def estimate_steps_per_epoch(
    sources: Sequence[SourceIndex],
    held: Sequence[EpisodeRef],
    *,
    rows_per_step: int,
    seq_len: int,
) -> int:
    """Optimizer steps for the training split's tokens to pass once: ``ceil(tokens / (rows · seq_len))``.

    Tokens per episode come from the shard journals (instruction, VQ codes, action ids, frames) plus the sample
    layout's structure tokens (each view's row ends and image specials, each packet's start/end, bos and tag),
    so this is exact up to the square-grid assumption for the row count; windows that repeat the prefix and
    packing slack are not counted.
    """
    held_idx = {(r.source, r.index) for r in held}
    total = 0
    for s, src in enumerate(sources):
        sets = {reader.path.parent for reader in src.readers}
        views = {p: len(ShardSet.open(p).meta["spec"].get("camera_views") or []) for p in sets}
        i = 0
        for reader in src.readers:
            entries = _journal_entries(reader)
            if entries is None:
                journal = reader.path.with_suffix(".json")
                raise ShardFormatError(
                    f"{journal}: no shard journal with an episode list (needed for the epoch length)"
                )
            nv = views[reader.path.parent]
            for e in entries:
                if (s, i) not in held_idx:
                    per_view = e["vq_tokens"] / max(1, e["frames"] * nv) if nv else 0
                    h = math.isqrt(int(per_view)) if per_view else 0
                    structure = e["frames"] * (nv * (h + len(f"{h}*{h}") + 4) + 2) + 3
                    total += e["instruction_tokens"] + e["vq_tokens"] + e["action_tokens"] + structure
                i += 1
    return max(1, math.ceil(total / (rows_per_step * seq_len)))
