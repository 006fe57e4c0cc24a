"""An embodiment spec's episodes: read from its source, checked against the spec, and their normalization stats.

:func:`read_spec_episodes` reads every episode of a spec's source through the :mod:`omnisat_train.episodes`
readers, in the source's order. A bad episode (non-finite values, too short for one chunk, missing or all-black
camera frames, wrong rate or layout) becomes a :class:`SkippedEpisode` with its reason (here or in
:func:`check_episode`), never a silent drop. :func:`check_stats_agree` refuses an action tokenizer whose
normalization does not fit the dataset (other data, or other units).
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from omnisat_train.data.embodiment import EmbodimentSpec
from omnisat_train.episodes.episode import Episode
from omnisat_train.tokenizer.normalize import NormStats, RunningStats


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

        # camera_views name LeRobot camera features (e.g. observation.images.top); size them with image_size.
        return list(read_lerobot(src.path, image_keys=views, **opts, **common))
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
    if spec.state_bins and ep.state is None:
        return "missing state: the spec feeds proprioceptive state (state_bins) and the episode has none"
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
