"""Reader for the ``.npz`` episode layout: per-step arrays concatenated along axis 0 plus ``episode_ends``.

``episode_ends[i]`` is the exclusive end row of episode i; per-episode arrays (``episode_*``) have one entry per
episode; ``fps`` is a 0-d float (NaN = not recorded). Strings are fixed-width unicode, so no pickle is needed.
"""

from __future__ import annotations

import zipfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from omnisat_train.episodes.episode import Episode, make_episode
from omnisat_train.tokenizer.layout import ActionLayout


def _open(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
        raise ValueError(f"{path}: not a readable .npz archive ({e})") from e


def _get(arrays: dict[str, np.ndarray], key: str, path: Path) -> np.ndarray:
    if key not in arrays:
        raise ValueError(f"{path}: missing key {key!r} (has {sorted(arrays)})")
    return arrays[key]


def episode_bounds(ends: np.ndarray, num_rows: int, path: Path | str) -> list[tuple[int, int]]:
    """``[(start, end), ...]`` from ``episode_ends``, checked to be increasing and to cover all rows."""
    ends = np.asarray(ends)
    if ends.ndim != 1 or len(ends) == 0 or not np.issubdtype(ends.dtype, np.integer):
        raise ValueError(
            f"{path}: episode_ends must be a non-empty 1-D integer array, got {ends.dtype} {ends.shape}"
        )
    starts = np.r_[0, ends[:-1]]
    if (ends <= starts).any():
        i = int(np.argmax(ends <= starts))
        raise ValueError(
            f"{path}: episode_ends not strictly increasing at episode {i} ({starts[i]} -> {ends[i]})"
        )
    if ends[-1] != num_rows:
        raise ValueError(
            f"{path}: episode_ends[-1] = {ends[-1]} but the per-step arrays have {num_rows} rows"
        )
    return [(int(s), int(e)) for s, e in zip(starts, ends)]


def read_npz(
    path: str | Path,
    *,
    embodiment: str,
    layout: ActionLayout,
    action_keys: str | Sequence[str] = "action",
    dims: Sequence[int] | None = None,
    fps: float | None = None,
    instruction_key: str | None = None,
    time_key: str | None = None,
    dt_key: str | None = None,
    frame_keys: Sequence[str] | None = None,
    frames_path: str | Path | None = None,
    meta_keys: Sequence[str] = (),
) -> list[Episode]:
    """Read every episode of one ``.npz`` file.

    Args:
        action_keys: per-step array(s) forming the action; each is flattened to ``[N, -1]`` and they are
            concatenated in order (e.g. ``("pos", "quat_xyzw")`` -> 7 columns).
        dims: optional column subset of the concatenated action (applied before the layout check).
        fps: control rate; required when the file's ``fps`` is missing or NaN, and must agree with it otherwise.
        instruction_key: per-episode string array holding the language instruction.
        time_key / dt_key: per-step seconds since episode start / seconds since the previous step.
        frame_keys: per-step ``[N, H, W, 3]`` uint8 image arrays, one per camera view, read from ``frames_path``
            (default: the same file); rows must line up with the action rows.
        meta_keys: per-episode arrays copied into ``Episode.meta``.
    """
    path = Path(path)
    z = _open(path)
    keys = [action_keys] if isinstance(action_keys, str) else list(action_keys)
    parts = []
    for k in keys:
        a = _get(z, k, path)
        if a.ndim < 1 or not np.issubdtype(a.dtype, np.number):
            raise ValueError(f"{path}: {k!r} is not a numeric per-step array ({a.dtype} {a.shape})")
        parts.append(a.reshape(a.shape[0], -1))
    if len({p.shape[0] for p in parts}) > 1:
        raise ValueError(
            f"{path}: action arrays {keys} have different row counts {[p.shape[0] for p in parts]}"
        )
    actions = np.concatenate(parts, axis=1)
    if dims is not None:
        dims = list(dims)
        if any(not 0 <= d < actions.shape[1] for d in dims):
            raise ValueError(f"{path}: dims {dims} out of range for {actions.shape[1]} action columns")
        actions = actions[:, dims]
    if actions.shape[1] != layout.dim:
        raise ValueError(
            f"{path}: {keys} give {actions.shape[1]} action columns, the layout expects {layout.dim}"
        )
    bounds = episode_bounds(_get(z, "episode_ends", path), actions.shape[0], path)

    file_fps = float(z["fps"]) if "fps" in z else float("nan")
    if fps is None:
        if not np.isfinite(file_fps):
            raise ValueError(f"{path}: fps is not recorded in the file; pass fps= explicitly")
        fps = file_fps
    elif np.isfinite(file_fps) and not np.isclose(fps, file_fps):
        raise ValueError(f"{path}: fps={fps} given but the file records fps={file_fps}")

    def per_episode(key: str) -> np.ndarray:
        v = _get(z, key, path)
        if len(v) != len(bounds):
            raise ValueError(f"{path}: {key!r} has {len(v)} entries for {len(bounds)} episodes")
        return v

    def per_step(key: str, arrays: dict[str, np.ndarray], where: Path) -> np.ndarray:
        v = _get(arrays, key, where)
        if len(v) != actions.shape[0]:
            raise ValueError(f"{where}: {key!r} has {len(v)} rows, the actions have {actions.shape[0]}")
        return v

    instructions = per_episode(instruction_key) if instruction_key else None
    times = per_step(time_key, z, path).astype(np.float64) if time_key else None
    if dt_key:
        if times is not None:
            raise ValueError("read_npz: pass time_key or dt_key, not both")
        dt = per_step(dt_key, z, path).astype(np.float64)
    frames = None
    if frame_keys:
        fpath = Path(frames_path) if frames_path is not None else path
        fz = z if frames_path is None else _open(fpath)
        views = [per_step(k, fz, fpath) for k in frame_keys]
        for k, v in zip(frame_keys, views):
            if v.dtype != np.uint8 or v.ndim != 4 or v.shape[-1] != 3:
                raise ValueError(f"{fpath}: {k!r} must be uint8 [N, H, W, 3], got {v.dtype} {v.shape}")
        frames = np.stack(views, axis=1)
    extra = {k: per_episode(k) for k in meta_keys}

    episodes = []
    for i, (s, e) in enumerate(bounds):
        ts = None
        if times is not None:
            ts = times[s:e] - times[s]
        elif dt_key:
            # dt[t] is the time since the previous sample; the first one is ~0 by convention.
            ts = np.cumsum(np.r_[0.0, dt[s + 1 : e]])
        meta = {"source": str(path), "rows": [s, e]}
        meta.update({k: v[i].item() for k, v in extra.items()})
        episodes.append(
            make_episode(
                path,
                actions=actions[s:e].astype(np.float32),
                fps=fps,
                embodiment=embodiment,
                layout=layout,
                episode_id=f"{path.stem}/{i}",
                instruction=str(instructions[i]) if instructions is not None else None,
                frames=frames[s:e] if frames is not None else None,
                timestamps=ts,
                meta=meta,
            )
        )
    return episodes
