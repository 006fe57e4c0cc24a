"""Offline pretokenization: episodes -> (VQ grids, OmniSAT action ids, instruction ids) -> webdataset shards.

At Emu3 scale the VQ image tokenizer never runs in the training loop; this runs once per dataset, on as many
processes as there are GPUs (``accelerate launch``), and training streams the shards.

How the work is cut, and why that makes it resumable:

- The episodes of an embodiment, in the source's order, are cut into shards of ``episodes_per_shard`` consecutive
  episodes. The plan depends only on the data and that number, never on the number of processes.
- Process ``rank`` of ``world_size`` takes shards ``rank, rank + world_size, ...``.
- A shard is done when its journal entry ``shard-XXXXXX.json`` exists. The tar is written to a temp file and renamed
  first, the journal entry after it (atomically too), so a process killed at any point leaves either a finished
  shard or nothing under the final names. A restarted run (any world size) skips finished shards and redoes the
  rest: no episode is duplicated or lost, and the shards come out byte-identical to an uninterrupted run.
- Each journal entry carries a fingerprint (action tokenizer hash, spec, VQ and text tokenizer identity, the shard's
  episode ids); resuming with anything different is refused instead of mixing two tokenizations in one set. The
  VQ identity is its weights and code-changing config values, not the folder it was loaded from.
- Each journal entry is also the shard's index: per sample its key, episode id, token counts and a CRC-32
  of every member, which the readers verify (see :mod:`omnisat_train.data.shards`).
- Once every shard is done, :func:`finalize_shard_set` writes ``meta.json`` (counts, content hash, spec, shard
  list) and ``report.json`` (every skipped episode with its reason).

A bad episode (non-finite values, too short for one chunk, missing or all-black camera frames, wrong rate) is
skipped and reported by id and reason, never dropped silently.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from tqdm.auto import tqdm

from omnisat_train.atomic import atomic_write_json, stale_temp_files
from omnisat_train.core.records import CONTENT_HASH_KEY, FrameTokens, TokenizedEpisode
from omnisat_train.data.embodiment import EmbodimentSpec
from omnisat_train.data.shards import (
    CHECKSUM,
    SHARD_FORMAT,
    ShardFormatError,
    episode_token_counts,
    read_journal,
    write_shard,
)
from omnisat_train.episodes.episode import Episode
from omnisat_train.tokenizer.normalize import NormStats, RunningStats

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------------------------- interfaces


class FrameTokenizer(Protocol):
    """Camera frames -> VQ grids: :class:`omnisat_train.core.vision.VQImageEncoder` is the implementation."""

    def encode(self, images: np.ndarray) -> Sequence[np.ndarray]:
        """``[N, H, W, 3]`` uint8 RGB -> ``N`` integer ``[h, w]`` codebook-index grids."""
        ...


def _generic_config_keys() -> set[str]:
    """Keys every ``PretrainedConfig`` has (path, versions, output flags, labels): they never change the codes, and
    ``_name_or_path`` differs between ``vqvae``, ``vqvae/`` and a copied folder of the same weights."""
    from transformers import PretrainedConfig

    return set(PretrainedConfig().to_dict()) | {"transformers_version", "architectures", "_name_or_path"}


def vq_semantic_config(config: Any) -> dict[str, Any]:
    """The VQ config values that decide the codes: the model's own fields, without the generic
    ``PretrainedConfig`` ones (path, versions, dtype, output flags) or dropout (inactive in eval)."""
    generic = _generic_config_keys()
    d = {k: v for k, v in config.to_dict().items() if k not in generic and not k.startswith("_")}
    return {
        "model_type": getattr(config, "model_type", ""),
        **{k: v for k, v in d.items() if "dropout" not in k},
    }


def vq_fingerprint(encoder: Any) -> str:
    """Identity of a VQ encoder: its weights (names, dtypes, shapes, bytes), the config values that change the
    codes and the pixel normalization; part of the shard fingerprint. Where the weights were loaded from is not
    part of it: the same model under any path (or freshly built in memory) fingerprints the same."""
    h = hashlib.sha256()
    vqvae = getattr(encoder, "vqvae", None)
    if vqvae is None:
        return type(encoder).__name__
    h.update(type(vqvae).__name__.encode())
    h.update(json.dumps(vq_semantic_config(vqvae.config), sort_keys=True).encode())
    for name, t in sorted(vqvae.state_dict().items()):
        t = t.detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(t.view(-1).view(torch.uint8).numpy().tobytes())
    for attr in ("mean", "std"):
        if hasattr(encoder, attr):
            h.update(np.asarray(getattr(encoder, attr), dtype=np.float32).tobytes())
    return h.hexdigest()[:16]


@dataclass
class SkippedEpisode:
    """An episode that was not tokenized, and why (goes to ``report.json``)."""

    episode_id: str
    reason: str


# --------------------------------------------------------------------------------------------- reading a spec


def _nan_tolerant_npz(
    path: Path, action_keys: list[str], read: Callable[[Path], list[Episode]]
) -> list[Episode | SkippedEpisode]:
    """Read an npz source where some episodes may hold NaN/inf actions.

    :class:`Episode` refuses non-finite actions (rightly), so a reader aborts the whole file on one bad episode.
    Here the bad episodes are found first, their non-finite values zeroed in a temp copy of the file (same file
    name, so episode ids are unchanged), the copy is read, and those episodes are swapped for a report entry.
    """
    from omnisat_train.episodes.npz import episode_bounds

    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    rows = len(arrays[action_keys[0]])
    bad_rows = np.zeros(rows, dtype=bool)
    for k in action_keys:
        a = arrays[k]
        if np.issubdtype(a.dtype, np.floating):
            bad_rows |= ~np.isfinite(a.reshape(rows, -1)).all(axis=1)
    if not bad_rows.any():
        return list(read(path))
    bounds = episode_bounds(arrays["episode_ends"], rows, path)
    reasons = {}
    for i, (s, e) in enumerate(bounds):
        if bad_rows[s:e].any():
            step = int(np.argmax(bad_rows[s:e]))
            reasons[i] = f"non-finite action values (first at step {step})"
    for k in action_keys:
        if np.issubdtype(arrays[k].dtype, np.floating):
            arrays[k] = np.where(np.isfinite(arrays[k]), arrays[k], 0).astype(arrays[k].dtype)
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / path.name
        np.savez(copy, **arrays)
        episodes = read(copy)
    out: list[Episode | SkippedEpisode] = []
    for i, ep in enumerate(episodes):
        if i in reasons:
            out.append(SkippedEpisode(ep.episode_id, reasons[i]))
        else:
            ep.meta["source"] = str(path)
            out.append(ep)
    return out


def read_spec_episodes(spec: EmbodimentSpec) -> list[Episode | SkippedEpisode]:
    """Every episode of ``spec``'s source, in the source's order, through the :mod:`omnisat_train.episodes` readers."""
    src, opts = spec.source, dict(spec.source.options)
    common = {"embodiment": spec.name, "layout": spec.layout}
    views = list(spec.camera_views) or None
    if src.format == "npz":
        from omnisat_train.episodes.npz import read_npz

        keys = opts.get("action_keys", "action")
        keys = [keys] if isinstance(keys, str) else list(keys)
        kwargs = {"fps": spec.fps, "frame_keys": views, **opts, **common}
        return _nan_tolerant_npz(Path(src.path), keys, lambda p: read_npz(p, **kwargs))
    if src.format == "rlds":
        from omnisat_train.episodes.rlds import read_rlds_tfrecord

        return list(read_rlds_tfrecord(src.path, fps=spec.fps, image_keys=views, **opts, **common))
    if src.format == "hdf5":
        from omnisat_train.episodes.hdf5 import read_robomimic_hdf5

        return list(read_robomimic_hdf5(src.path, fps=spec.fps, image_keys=views, **opts, **common))
    if src.format == "lerobot":
        from omnisat_train.episodes.lerobot import read_lerobot

        if views:
            raise ValueError(
                f"embodiment {spec.name!r}: the LeRobot reader does not decode camera videos; set camera_views: []"
            )
        return list(read_lerobot(src.path, **opts, **common))
    raise ValueError(
        f"embodiment {spec.name!r}: unknown source format {src.format!r} (npz, rlds, hdf5, lerobot)"
    )


def check_episode(ep: Episode, spec: EmbodimentSpec) -> str | None:
    """Why ``ep`` cannot become a sample of ``spec`` (None when it can)."""
    if ep.layout != spec.layout:
        return f"layout {ep.layout.to_dict()} differs from the spec's {spec.layout.to_dict()}"
    if not np.isclose(ep.fps, spec.fps):
        return f"recorded at {ep.fps} Hz, the spec says {spec.fps} Hz"
    if len(ep) < spec.chunk_steps:
        return f"too short: {len(ep)} steps, one {spec.chunk_s} s chunk needs {spec.chunk_steps}"
    if spec.camera_views:
        if ep.frames is None:
            return f"missing frames: no camera frames, the spec wants views {list(spec.camera_views)}"
        if ep.frames.shape[1] != len(spec.camera_views):
            return (
                f"missing frames: {ep.frames.shape[1]} camera views, the spec wants {list(spec.camera_views)}"
            )
        for t in spec.keyframe_starts(len(ep)):
            for v, name in enumerate(spec.camera_views):
                # All-zero frames are padding for a view that was not recorded (Bridge's image_3).
                if not ep.frames[t, v].any():
                    return f"missing frames: view {name!r} at step {t} is all-zero padding"
    return None


def dataset_norm_stats(episodes: Sequence[Episode | SkippedEpisode], spec: EmbodimentSpec) -> NormStats:
    """Streaming per-DoF stats over the good episodes of a dataset (openpi's ``compute_norm_stats``)."""
    stats = RunningStats(spec.layout.dim)
    for ep in episodes:
        if isinstance(ep, Episode):
            stats.update(ep.actions)
    return stats.finalize()


def check_stats_agree(
    dataset: NormStats, tokenizer: NormStats, name: str, *, max_abs: float = 2.0, min_half_span: float = 0.05
) -> None:
    """Refuse a tokenizer whose normalization does not fit this dataset (other data, or other units).

    The tokenizer's stats come from its own fit (a train split, maybe of a larger dataset), so they never match
    exactly and a subset may well span less. What is refused: the dataset's 1st-99th percentile range landing
    beyond ``±max_abs`` in the tokenizer's normalized space (e.g. millimetres fed to a tokenizer fit on metres), or
    spanning less than ``±min_half_span`` of it on a DoF that does move (metres fed to a millimetre tokenizer).
    """
    lo = np.asarray(tokenizer.normalize(dataset.q01.astype(np.float32)))
    hi = np.asarray(tokenizer.normalize(dataset.q99.astype(np.float32)))
    moving = (dataset.q99 - dataset.q01) > 1e-6
    too_far = np.maximum(np.abs(lo), np.abs(hi)) > max_abs
    too_narrow = moving & ((hi - lo) / 2 < min_half_span)
    bad = too_far | too_narrow
    if bad.any():
        d = int(np.argmax(bad))
        raise ValueError(
            f"embodiment {name!r}: the action tokenizer's normalization does not fit this dataset: dim {d} has "
            f"q01..q99 = {dataset.q01[d]:.4g}..{dataset.q99[d]:.4g}, which the tokenizer maps to "
            f"{lo[d]:.3f}..{hi[d]:.3f} instead of roughly -1..1 (tokenizer fit on other data, or other units?)"
        )


# --------------------------------------------------------------------------------------------- tokenizing


def _frames_codebook_size(frames: Any) -> int:
    """Number of codes of a VQ adapter (``codebook_size``, or its model's config)."""
    size = getattr(frames, "codebook_size", None)
    if size is None and getattr(frames, "vqvae", None) is not None:
        size = frames.vqvae.config.codebook_size
    if size is None:
        raise ValueError(f"{type(frames).__name__}: no codebook_size to record with the shards")
    return int(size)


def _text_fingerprint(text_tokenizer: Any) -> str:
    backend = getattr(text_tokenizer, "backend_tokenizer", None)
    blob = backend.to_str() if backend is not None else repr(text_tokenizer)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


@dataclass
class Tokenizers:
    """The three tokenizers a sample needs."""

    action: Any
    """OmniSAT (or any :class:`~omnisat_train.tokenizer.base.ActionTokenizer`) fitted on this embodiment."""
    frames: FrameTokenizer | None
    """VQ adapter; None is allowed only when no embodiment has camera views."""
    text: Any
    """Hugging Face tokenizer for the instruction (``PreTrainedTokenizerFast``)."""
    _vq_fp: str | None = field(default=None, init=False, repr=False)

    def _vq_fingerprint(self) -> str:
        if self.frames is None:
            return ""
        if self._vq_fp is None:
            self._vq_fp = vq_fingerprint(self.frames)  # hashing the weights once per run is enough
        return self._vq_fp

    def fingerprint(self, spec: EmbodimentSpec) -> dict[str, str]:
        return {
            "action_tokenizer_hash": self.action.content_hash,
            "spec": spec.tokenization_hash,
            "vq": self._vq_fingerprint() if spec.camera_views else "",
            "text_tokenizer": _text_fingerprint(self.text),
        }


def tokenize_episodes(
    episodes: Sequence[Episode],
    spec: EmbodimentSpec,
    tok: Tokenizers,
    *,
    vq_batch_size: int = 64,
    store_actions: bool = True,
) -> list[TokenizedEpisode]:
    """Good episodes of one embodiment -> :class:`TokenizedEpisode` records, every model call batched."""
    if not episodes:
        return []
    starts = [spec.keyframe_starts(len(ep)) for ep in episodes]
    h = spec.chunk_steps
    # Actions: every chunk of every episode in one encode call (they all have the same length).
    chunks = np.stack([ep.actions[t : t + h] for ep, st in zip(episodes, starts) for t in st])
    ids = tok.action.encode(chunks, embodiment=spec.name)
    # Frames: every (keyframe, view) image, encoded in batches; images of one embodiment share one size.
    grids: list[np.ndarray] = []
    if spec.camera_views:
        if tok.frames is None:
            raise ValueError(f"embodiment {spec.name!r} has camera views but no VQ adapter was given")
        sizes = {ep.frames.shape[2:4] for ep in episodes}
        if len(sizes) > 1:
            odd = next(ep for ep in episodes if ep.frames.shape[2:4] != episodes[0].frames.shape[2:4])
            raise ValueError(
                f"embodiment {spec.name!r}: episode {odd.episode_id} has {odd.frames.shape[2:4]} frames, "
                f"{episodes[0].episode_id} has {episodes[0].frames.shape[2:4]}; resize to one size in the reader"
            )
        images = np.stack(
            [
                ep.frames[t, v]
                for ep, st in zip(episodes, starts)
                for t in st
                for v in range(len(spec.camera_views))
            ]
        )
        for i in range(0, len(images), vq_batch_size):
            grids.extend(np.asarray(g) for g in tok.frames.encode(images[i : i + vq_batch_size]))
    texts = [ep.instruction or "" for ep in episodes]
    text_ids = tok.text(texts, add_special_tokens=False)["input_ids"]

    out, c, g = [], 0, 0
    nv = len(spec.camera_views)
    for ep, st, instr in zip(episodes, starts, text_ids):
        frames = []
        for _ in st:
            frames.append(FrameTokens(views=grids[g : g + nv], action_ids=np.asarray(ids[c], dtype=np.int32)))
            c, g = c + 1, g + nv
        meta = {
            "fps": spec.fps,
            "chunk_steps": h,
            "keyframe_steps": st,
            "camera_views": list(spec.camera_views),
            CONTENT_HASH_KEY: tok.action.content_hash,
            "instruction": ep.instruction or "",
            "source": Path(str(ep.meta.get("source", spec.source.path))).name,
        }
        actions = np.stack([ep.actions[t : t + h] for t in st]) if store_actions else None
        out.append(
            TokenizedEpisode(
                ep.episode_id, spec.name, np.asarray(instr, dtype=np.int32), frames, actions, meta
            )
        )
    return out


# --------------------------------------------------------------------------------------------- the run


def shard_name(index: int) -> str:
    return f"shard-{index:06d}"


@dataclass
class PretokenizeResult:
    """What one process did for one embodiment."""

    embodiment: str
    out_dir: Path
    shards_done: list[int] = field(default_factory=list)
    shards_skipped_as_finished: list[int] = field(default_factory=list)
    episodes_written: int = 0
    episodes_skipped: int = 0
    seconds: float = 0.0


def _norm_stats(spec: EmbodimentSpec, episodes: Sequence[Episode | SkippedEpisode], tok: Tokenizers, root: Path,
                rank: int) -> NormStats:  # fmt: skip
    """The dataset's own stats (computed once, kept at ``spec.norm_stats`` and with the shards), checked against
    the tokenizer's. Every rank computes them when missing (deterministic, actions only: cheap); rank 0 writes."""
    path = Path(spec.norm_stats) if spec.norm_stats else None
    if path is not None and path.is_file():
        stats = NormStats.load(path)
        if stats.dim != spec.layout.dim:
            raise ValueError(
                f"{path}: stats for D={stats.dim}, embodiment {spec.name!r} has D={spec.layout.dim}"
            )
    else:
        stats = dataset_norm_stats(episodes, spec)
        if path is not None and rank == 0:
            path.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_json(path, stats.to_dict())
    if hasattr(tok.action, "stats"):
        # OmniSAT keeps stats per embodiment; a baseline tokenizer (one embodiment) has a single NormStats.
        tok_stats = tok.action.stats
        check_stats_agree(
            stats, tok_stats[spec.name] if isinstance(tok_stats, Mapping) else tok_stats, spec.name
        )
    if rank == 0:
        atomic_write_json(root / "norm_stats.json", stats.to_dict())
    return stats


def _write_shard(
    spec: EmbodimentSpec, tok: Tokenizers, root: Path, s: int, part: Sequence[Episode | SkippedEpisode],
    episodes_per_shard: int, fingerprint: dict[str, str], *, vq_batch_size: int, store_actions: bool,
) -> tuple[int, list[dict[str, str]]]:  # fmt: skip
    """Tokenize and write shard ``s`` (tar, then its journal entry); returns (episodes written, skipped)."""
    good, skipped = [], []
    for ep in part:
        reason = ep.reason if isinstance(ep, SkippedEpisode) else check_episode(ep, spec)
        if reason is None:
            good.append(ep)
        else:
            skipped.append({"episode_id": ep.episode_id, "reason": reason})
            log.warning("skipping episode %s of %s: %s", ep.episode_id, spec.name, reason)
    # A killed earlier run may have left this shard's temp files; only this process owns shard s now.
    for target in (f"{shard_name(s)}.tar", f"{shard_name(s)}.json"):
        for stale in stale_temp_files(root / target):
            stale.unlink(missing_ok=True)
    records = tokenize_episodes(good, spec, tok, vq_batch_size=vq_batch_size, store_actions=store_actions)
    index_of = {e.episode_id: s * episodes_per_shard + i for i, e in enumerate(part)}
    entries = []
    if records:
        # Keys are the episode's global index: unique in the set, free of '.' and '/', stable across resumes.
        index = write_shard(
            root / f"{shard_name(s)}.tar", [(f"e{index_of[r.episode_id]:09d}", r) for r in records]
        )
        entries = [
            {"episode_id": r.episode_id, **e, **episode_token_counts(r)} for r, e in zip(records, index)
        ]
    atomic_write_json(root / f"{shard_name(s)}.json", {
        "shard": f"{shard_name(s)}.tar" if records else None,
        "index": s,
        "fingerprint": fingerprint,
        "episodes": entries,
        "skipped": skipped,
    })  # fmt: skip
    return len(records), skipped


def pretokenize_embodiment(
    spec: EmbodimentSpec,
    tok: Tokenizers,
    out_dir: str | Path,
    *,
    episodes: Sequence[Episode | SkippedEpisode] | None = None,
    rank: int = 0,
    world_size: int = 1,
    episodes_per_shard: int = 64,
    vq_batch_size: int = 64,
    store_actions: bool = True,
    progress: bool = True,
) -> PretokenizeResult:
    """Write this process's share of ``spec``'s shards into ``out_dir/<spec.name>/`` (resuming finished ones).

    ``episodes`` defaults to :func:`read_spec_episodes`; pass them to reuse an already loaded dataset.
    """
    if not 0 <= rank < world_size:
        raise ValueError(f"rank {rank} is not in [0, world_size={world_size})")
    if episodes_per_shard < 1:
        raise ValueError(f"episodes_per_shard must be >= 1, got {episodes_per_shard}")
    if spec.name not in tok.action.embodiments:
        raise ValueError(
            f"the action tokenizer does not know embodiment {spec.name!r} (knows {tok.action.embodiments})"
        )
    layout = getattr(tok.action, "layout", None)  # OmniSAT: layout(embodiment); baselines: an attribute
    layout = layout(spec.name) if callable(layout) else layout
    if layout is not None and layout != spec.layout:
        raise ValueError(f"embodiment {spec.name!r}: the action tokenizer's layout differs from the spec's")
    t0 = time.perf_counter()
    root = Path(out_dir) / spec.name
    root.mkdir(parents=True, exist_ok=True)
    episodes = read_spec_episodes(spec) if episodes is None else list(episodes)
    ids = [e.episode_id for e in episodes]
    if len(set(ids)) != len(ids):
        raise ValueError(f"embodiment {spec.name!r}: episode ids are not unique")

    _norm_stats(spec, episodes, tok, root, rank)
    fingerprint = tok.fingerprint(spec)
    result = PretokenizeResult(spec.name, root)
    mine = list(range(rank, -(-len(episodes) // episodes_per_shard), world_size))
    bar = tqdm(
        total=sum(len(ids[i * episodes_per_shard : (i + 1) * episodes_per_shard]) for i in mine),
        desc=f"pretokenize {spec.name} [rank {rank}]",
        unit="ep",
        disable=not progress,
        dynamic_ncols=True,
    )
    for s in mine:
        part = episodes[s * episodes_per_shard : (s + 1) * episodes_per_shard]
        shard_fp = dict(
            fingerprint,
            episodes=hashlib.sha256("\n".join(e.episode_id for e in part).encode()).hexdigest()[:16],
        )
        journal = root / f"{shard_name(s)}.json"
        if journal.is_file():
            done = read_journal(journal)
            if any("checksums" not in e for e in done["episodes"]):
                raise ShardFormatError(
                    f"{journal}: finished by an older pretokenize (shard format 1, no sample checksums); "
                    f"use a fresh output folder or delete {root}"
                )
            if done.get("fingerprint") != shard_fp:
                raise ShardFormatError(
                    f"{journal}: finished with a different setup ({done.get('fingerprint')} vs {shard_fp}); "
                    f"use a fresh output folder or delete {root}"
                )
            result.shards_skipped_as_finished.append(s)
            bar.update(len(part))
            continue
        records, skipped = _write_shard(spec, tok, root, s, part, episodes_per_shard, shard_fp,
                                        vq_batch_size=vq_batch_size, store_actions=store_actions)  # fmt: skip
        result.shards_done.append(s)
        result.episodes_written += records
        result.episodes_skipped += len(skipped)
        bar.update(len(part))
        bar.set_postfix(written=result.episodes_written, skipped=result.episodes_skipped)
    bar.close()
    result.seconds = time.perf_counter() - t0
    return result


def finalize_shard_set(
    spec: EmbodimentSpec, tok: Tokenizers, out_dir: str | Path, *, num_episodes: int, episodes_per_shard: int
) -> dict[str, Any]:
    """Check every shard is done, then write ``meta.json`` and ``report.json`` (call once, after all ranks)."""
    root = Path(out_dir) / spec.name
    n_shards = -(-num_episodes // episodes_per_shard)
    missing = [shard_name(i) for i in range(n_shards) if not (root / f"{shard_name(i)}.json").is_file()]
    if missing:
        raise ShardFormatError(
            f"{root}: {len(missing)} shard(s) not finished yet: {missing[:5]}... (re-run to resume)"
        )
    shards, skipped, totals = (
        [],
        [],
        {"instruction_tokens": 0, "vq_tokens": 0, "action_tokens": 0, "frames": 0},
    )
    for i in range(n_shards):
        journal = root / f"{shard_name(i)}.json"
        j = read_journal(journal)
        if any("checksums" not in e for e in j["episodes"]):
            raise ShardFormatError(
                f"{journal}: no sample checksums (shard format 1); re-run it in a fresh folder"
            )
        skipped.extend(j["skipped"])
        if j["shard"]:
            shards.append({"file": j["shard"], "num_samples": len(j["episodes"])})
        for e in j["episodes"]:
            for k in totals:
                totals[k] += e[k]
    written = sum(s["num_samples"] for s in shards)
    fp = tok.fingerprint(spec)
    meta = {
        "format": SHARD_FORMAT,
        "embodiment": spec.name,
        "action_tokenizer_hash": fp["action_tokenizer_hash"],
        "action_vocab_size": int(tok.action.vocab_size),
        # Id ranges the readers check every sample against; the training run takes its visual codebook from here.
        "vq_codebook_size": _frames_codebook_size(tok.frames) if spec.camera_views else None,
        "text_vocab_size": len(tok.text),
        "checksum": CHECKSUM,
        "fingerprint": fp,
        "spec": spec.to_dict(),
        "episodes_per_shard": episodes_per_shard,
        "counts": {
            "episodes_in_source": num_episodes,
            "episodes": written,
            "skipped": len(skipped),
            **totals,
        },
        "shards": shards,
    }
    atomic_write_json(root / "meta.json", meta)
    atomic_write_json(root / "report.json", {"embodiment": spec.name, "skipped": skipped})
    return meta


def pretokenize(
    specs: Sequence[EmbodimentSpec],
    tok: Tokenizers,
    out_dir: str | Path,
    *,
    rank: int = 0,
    world_size: int = 1,
    barrier: Callable[[], None] | None = None,
    episodes: Mapping[str, Sequence[Episode | SkippedEpisode]] | None = None,
    episodes_per_shard: int = 64,
    vq_batch_size: int = 64,
    store_actions: bool = True,
    progress: bool = True,
) -> dict[str, dict[str, Any]]:
    """Pretokenize every embodiment; returns ``{name: meta}`` on rank 0 after finalizing (``{}`` elsewhere).

    ``barrier`` (e.g. ``accelerator.wait_for_everyone``) must be given when ``world_size > 1``: rank 0 finalizes only
    once every rank has finished its shards. ``episodes`` (by embodiment name) reuses already loaded datasets.
    """
    if world_size > 1 and barrier is None:
        raise ValueError(
            "pretokenize with world_size > 1 needs a barrier (e.g. accelerator.wait_for_everyone)"
        )
    loaded = {}
    for spec in specs:
        eps = episodes[spec.name] if episodes is not None else read_spec_episodes(spec)
        loaded[spec.name] = len(eps)
        r = pretokenize_embodiment(
            spec, tok, out_dir, episodes=eps, rank=rank, world_size=world_size,
            episodes_per_shard=episodes_per_shard, vq_batch_size=vq_batch_size,
            store_actions=store_actions, progress=progress,
        )  # fmt: skip
        rate = (r.episodes_written + r.episodes_skipped) / max(r.seconds, 1e-9)
        log.info("%s rank %d: %d shards done, %d resumed, %d episodes (%.1f ep/s), %d skipped",
                 spec.name, rank, len(r.shards_done), len(r.shards_skipped_as_finished),
                 r.episodes_written, rate, r.episodes_skipped)  # fmt: skip
    if barrier is not None:
        barrier()
    if rank != 0:
        return {}
    return {
        spec.name: finalize_shard_set(
            spec, tok, out_dir, num_episodes=loaded[spec.name], episodes_per_shard=episodes_per_shard
        )
        for spec in specs
    }


# --------------------------------------------------------------------------------------------- entry point


def process_context() -> tuple[int, int, Callable[[], None] | None]:
    """``(rank, world_size, barrier)`` of this process: accelerate's state under ``accelerate launch``/torchrun.

    The world size accelerate reports is checked against ``WORLD_SIZE``: a launcher that silently starts one
    process per "rank" without connecting them (``accelerate launch --cpu``) fails here instead of making every
    process pretokenize the same shards.
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return 0, 1, None
    from accelerate import PartialState

    state = PartialState(**({} if torch.cuda.is_available() else {"cpu": True, "backend": "gloo"}))
    if state.num_processes != world:
        raise RuntimeError(f"WORLD_SIZE={world} but accelerate sees {state.num_processes} process(es)")
    return state.process_index, state.num_processes, state.wait_for_everyone


def load_tokenizers(action_tokenizer: str | Path, text_tokenizer: str | Path, vqvae: str | Path | None, *,
                    device: str | None = None, vq_batch_size: int = 64) -> Tokenizers:  # fmt: skip
    """Load the three tokenizers from local directories (``save_pretrained`` outputs); the VQ model goes to
    ``device`` (default: this process's GPU when there is one)."""
    from transformers import AutoTokenizer, Emu3VQVAE

    from omnisat_train.core.vision import VQImageEncoder
    from omnisat_train.tokenizer.omnisat import OmniSATTokenizer

    if device is None:
        local = int(os.environ.get("LOCAL_RANK", "0"))
        device = f"cuda:{local}" if torch.cuda.is_available() else "cpu"
    frames = None
    if vqvae is not None:
        model = Emu3VQVAE.from_pretrained(vqvae).to(device).eval()
        frames = VQImageEncoder(model, batch_size=vq_batch_size)
    return Tokenizers(
        action=OmniSATTokenizer.from_pretrained(action_tokenizer),
        frames=frames,
        text=AutoTokenizer.from_pretrained(text_tokenizer),
    )


def run_pretokenize(
    specs_file: str | Path,
    out_dir: str | Path,
    *,
    action_tokenizer: str | Path,
    text_tokenizer: str | Path,
    vqvae: str | Path | None,
    embodiments: Sequence[str] | None = None,
    episodes_per_shard: int = 64,
    vq_batch_size: int = 64,
    device: str | None = None,
    store_actions: bool = True,
    progress: bool = True,
) -> dict[str, dict[str, Any]]:
    """What ``recipes/pretokenize.py`` runs: every (or the named) embodiment of a spec file, on this process's share."""
    from omnisat_train.data.embodiment import load_embodiment_specs

    specs = load_embodiment_specs(specs_file)
    if embodiments:
        unknown = set(embodiments) - set(specs)
        if unknown:
            raise ValueError(f"{specs_file}: no embodiment {sorted(unknown)} (has {sorted(specs)})")
        specs = {k: specs[k] for k in embodiments}
    rank, world, barrier = process_context()
    tok = load_tokenizers(action_tokenizer, text_tokenizer, vqvae, device=device, vq_batch_size=vq_batch_size)
    return pretokenize(
        list(specs.values()), tok, out_dir, rank=rank, world_size=world, barrier=barrier,
        episodes_per_shard=episodes_per_shard, vq_batch_size=vq_batch_size, store_actions=store_actions,
        progress=progress and rank == 0,
    )  # fmt: skip
