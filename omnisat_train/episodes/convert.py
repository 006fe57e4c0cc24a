"""Explicit conversions between action conventions. Each returns new, validated episodes; none runs implicitly.

Rotation conventions: quaternions are ``xyzw`` (ROS, scipy) or ``wxyz`` (MuJoCo); axis-angle vectors are
``angle * unit_axis`` in radians. Relative rotations are ``R_t^T R_{t+1}`` (expressed in the frame of pose t, the
convention of OSC/"delta EE" controllers), positions deltas are ``p_{t+1} - p_t`` in the base frame.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from omnisat_train.episodes.episode import Episode
from omnisat_train.tokenizer.layout import ActionLayout

# ---------------------------------------------------------------------------------------------------------------
# Rotation math (float64, batched over leading axes)


def _as_xyzw(q: np.ndarray, order: str) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1] != 4:
        raise ValueError(f"quaternions must have 4 components in the last axis, got shape {q.shape}")
    if order == "xyzw":
        out = q
    elif order == "wxyz":
        out = q[..., [1, 2, 3, 0]]
    else:
        raise ValueError(f"quaternion order must be 'xyzw' or 'wxyz', got {order!r}")
    norm = np.linalg.norm(out, axis=-1, keepdims=True)
    if (norm < 1e-8).any() or not np.isfinite(norm).all():
        raise ValueError("quaternion with zero or non-finite norm")
    return out / norm


def quat_to_axis_angle(q: np.ndarray, order: str = "xyzw") -> np.ndarray:
    """Unit quaternions ``[..., 4]`` -> axis-angle ``[..., 3]`` with angle in [0, pi] (q and -q agree)."""
    q = _as_xyzw(q, order)
    q = np.where(q[..., 3:4] < 0, -q, q)  # shortest rotation
    v, w = q[..., :3], q[..., 3]
    s = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(s, w)
    # angle / sin(angle/2) -> 2 / w as s -> 0 (w -> 1): avoids 0/0 for the identity.
    scale = np.where(s > 1e-12, angle / np.maximum(s, 1e-300), 2.0 / np.maximum(w, 1e-12))
    return v * scale[..., None]


def quat_to_rotmat(q: np.ndarray, order: str = "xyzw") -> np.ndarray:
    """Unit quaternions ``[..., 4]`` -> rotation matrices ``[..., 3, 3]``."""
    x, y, z, w = np.moveaxis(_as_xyzw(q, order), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def rotmat_to_quat(r: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` -> unit quaternions ``[..., 4]`` (xyzw), Shepperd's stable branch choice."""
    r = np.asarray(r, dtype=np.float64)
    if r.shape[-2:] != (3, 3):
        raise ValueError(f"rotation matrices must be [..., 3, 3], got {r.shape}")
    flat = r.reshape(-1, 3, 3)
    t = np.trace(flat, axis1=1, axis2=2)
    diag = np.diagonal(flat, axis1=1, axis2=2)
    choice = np.argmax(np.concatenate([diag, t[:, None]], axis=1), axis=1)
    q = np.empty((len(flat), 4))
    for c in range(4):
        m = choice == c
        if not m.any():
            continue
        a = flat[m]
        if c == 3:  # w largest
            w = np.sqrt(np.maximum(1 + t[m], 1e-300)) / 2
            q[m] = np.stack([(a[:, 2, 1] - a[:, 1, 2]) / (4 * w), (a[:, 0, 2] - a[:, 2, 0]) / (4 * w),
                             (a[:, 1, 0] - a[:, 0, 1]) / (4 * w), w], 1)  # fmt: skip
        else:
            i, j, k = c, (c + 1) % 3, (c + 2) % 3
            s = np.sqrt(np.maximum(1 + a[:, i, i] - a[:, j, j] - a[:, k, k], 1e-300)) * 2  # s = 4 * q_i
            qq = np.empty((len(a), 4))
            qq[:, i] = s / 4
            qq[:, j] = (a[:, j, i] + a[:, i, j]) / s
            qq[:, k] = (a[:, k, i] + a[:, i, k]) / s
            qq[:, 3] = (a[:, k, j] - a[:, j, k]) / s
            q[m] = qq
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q.reshape(*r.shape[:-2], 4)


def rotmat_to_axis_angle(r: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` -> axis-angle ``[..., 3]`` (accurate near 0 and near pi)."""
    return quat_to_axis_angle(rotmat_to_quat(r), "xyzw")


def axis_angle_to_rotmat(v: np.ndarray) -> np.ndarray:
    """Axis-angle ``[..., 3]`` -> rotation matrices ``[..., 3, 3]`` (Rodrigues)."""
    v = np.asarray(v, dtype=np.float64)
    angle = np.linalg.norm(v, axis=-1, keepdims=True)
    axis = v / np.maximum(angle, 1e-300)
    x, y, z = np.moveaxis(axis, -1, 0)
    zero = np.zeros_like(x)
    k = np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1), np.stack([-y, x, zero], -1)], -2)
    a = angle[..., None]
    eye = np.broadcast_to(np.eye(3), k.shape)
    return eye + np.sin(a) * k + (1 - np.cos(a)) * (k @ k)


def _rotations(values: np.ndarray, fmt: str) -> np.ndarray:
    """``[T, k]`` columns in ``fmt`` -> ``[T, 3, 3]``."""
    if fmt in ("quat_xyzw", "quat_wxyz"):
        return quat_to_rotmat(values, fmt[5:])
    if fmt == "rotmat":
        if values.shape[-1] != 9:
            raise ValueError(f"rotation format 'rotmat' needs 9 columns (row-major), got {values.shape[-1]}")
        return values.reshape(-1, 3, 3).astype(np.float64)
    if fmt == "axis_angle":
        return axis_angle_to_rotmat(values)
    raise ValueError(f"unknown rotation format {fmt!r}; use quat_xyzw, quat_wxyz, rotmat or axis_angle")


# ---------------------------------------------------------------------------------------------------------------
# Episode conversions


def poses_to_deltas(
    ep: Episode,
    *,
    position: Sequence[int],
    rotation: Sequence[int],
    rotation_format: str,
    gripper: Sequence[int] = (),
) -> Episode:
    """Absolute end-effector poses -> delta actions ``[dx, dy, dz, rx, ry, rz, gripper...]`` (T-1 steps).

    Step t is the motion from pose t to pose t+1: ``p_{t+1} - p_t`` (base frame, source units) and the relative
    rotation ``R_t^T R_{t+1}`` as an axis-angle vector (rad). Gripper columns are absolute commands and take
    the value at t+1 (the state the step drives to).
    """
    position, rotation, gripper = list(position), list(rotation), list(gripper)
    if len(position) != 3:
        raise ValueError(f"poses_to_deltas: need 3 position columns, got {position}")
    if len(ep) < 2:
        raise ValueError(f"Episode {ep.episode_id!r}: needs at least 2 poses to form a delta")
    a = ep.actions.astype(np.float64)
    rot = _rotations(a[:, rotation], rotation_format)
    rel = np.einsum("tji,tjk->tik", rot[:-1], rot[1:])  # R_t^T R_{t+1}
    out = np.concatenate([np.diff(a[:, position], axis=0), rotmat_to_axis_angle(rel), a[1:, gripper]], axis=1)
    layout = ActionLayout(
        dim=6 + len(gripper),
        position=(0, 1, 2),
        rotation=(3, 4, 5),
        gripper=tuple(range(6, 6 + len(gripper))),
    )
    meta = dict(ep.meta, conversions=[*ep.meta.get("conversions", []), f"poses_to_deltas({rotation_format})"])
    return ep.with_(
        actions=out.astype(np.float32),
        layout=layout,
        frames=ep.frames[:-1] if ep.frames is not None else None,
        timestamps=ep.timestamps[:-1] if ep.timestamps is not None else None,
        meta=meta,
    )


def quat_to_axis_angle_dims(ep: Episode, dims: Sequence[int], order: str = "xyzw") -> Episode:
    """Replace 4 absolute-quaternion columns by 3 axis-angle columns, in place of the first of them.

    The new columns join the layout group that held ``dims[0]``. Note that an absolute axis-angle flips
    direction where the rotation angle passes pi; use :func:`poses_to_deltas` for motion.
    """
    dims = list(dims)
    if len(dims) != 4 or len(set(dims)) != 4:
        raise ValueError(f"quat_to_axis_angle_dims: need 4 distinct quaternion columns, got {dims}")
    aa = quat_to_axis_angle(ep.actions[:, dims], order)
    first = dims[0]
    keep = [i for i in range(ep.layout.dim) if i not in dims]
    before = [i for i in keep if i < first]
    after = [i for i in keep if i > first]
    cols = [ep.actions[:, before], aa.astype(np.float32), ep.actions[:, after]]
    new_index = {old: n for n, old in enumerate(before)}
    new_index.update({old: len(before) + 3 + n for n, old in enumerate(after)})
    aa_idx = tuple(range(len(before), len(before) + 3))

    def remap(idx: tuple[int, ...]) -> tuple[int, ...]:
        out = [new_index[i] for i in idx if i in new_index]
        return tuple(sorted([*out, *aa_idx])) if first in idx else tuple(out)

    lay = ep.layout
    layout = ActionLayout(
        dim=lay.dim - 1,
        position=remap(lay.position),
        rotation=remap(lay.rotation),
        gripper=remap(lay.gripper),
        extra={k: remap(v) for k, v in lay.extra.items()},
        ignored=remap(lay.ignored),
    )
    meta = dict(ep.meta, conversions=[*ep.meta.get("conversions", []), f"quat_to_axis_angle({order})"])
    return ep.with_(actions=np.concatenate(cols, axis=1), layout=layout, meta=meta)


def split_at_gaps(ep: Episode, max_gap_s: float, min_len: int = 2) -> list[Episode]:
    """Cut an episode where consecutive timestamps are more than ``max_gap_s`` apart (recording pauses).

    Segments shorter than ``min_len`` steps are dropped. Needs recorded ``timestamps``.
    """
    if ep.timestamps is None:
        raise ValueError(f"Episode {ep.episode_id!r}: no timestamps, so recording gaps cannot be found")
    cuts = np.flatnonzero(np.diff(ep.timestamps) > max_gap_s) + 1
    bounds = list(zip(np.r_[0, cuts], np.r_[cuts, len(ep)]))
    out = []
    for n, (s, e) in enumerate(bounds):
        if e - s < min_len:
            continue
        out.append(
            ep.with_(
                actions=ep.actions[s:e],
                frames=ep.frames[s:e] if ep.frames is not None else None,
                timestamps=ep.timestamps[s:e] - ep.timestamps[s],
                episode_id=f"{ep.episode_id}/seg{n}" if len(bounds) > 1 else ep.episode_id,
                meta=dict(ep.meta, segment=[int(s), int(e)]),
            )
        )
    return out


def resample(
    ep: Episode,
    target_fps: float,
    *,
    delta_dims: Sequence[int] = (),
    hold_dims: Sequence[int] | None = None,
    quat_dims: Sequence[Sequence[int]] = (),
) -> Episode:
    """Resample to ``target_fps`` on the recorded timestamps (or the nominal rate when there are none).

    - ordinary columns (absolute values): linear interpolation;
    - ``hold_dims`` (default: the layout's gripper): zero-order hold, so a binary gripper stays binary;
    - ``delta_dims`` (per-step increments): integrated, interpolated, and differenced again, so the total motion is
      preserved (exact for positions; first order for rotation vectors, fine for small per-step rotations);
    - ``quat_dims``: groups of 4 columns interpolated linearly and renormalized (nlerp).

    Frames are resampled by nearest previous frame.
    """
    if not (np.isfinite(target_fps) and target_fps > 0):
        raise ValueError(f"target_fps must be positive, got {target_fps}")
    hold = list(ep.layout.gripper if hold_dims is None else hold_dims)
    delta = list(delta_dims)
    if set(hold) & set(delta):
        raise ValueError(f"dims {sorted(set(hold) & set(delta))} are both hold_dims and delta_dims")
    t = ep.timestamps if ep.timestamps is not None else np.arange(len(ep)) / ep.fps
    t = t - t[0]
    # The last action covers one nominal step after the last timestamp.
    t_end = t[-1] + 1.0 / ep.fps
    n_out = int(np.floor(t_end * target_fps + 1e-9))
    if n_out < 1:
        raise ValueError(
            f"Episode {ep.episode_id!r}: {t_end:.3f} s is shorter than one step at {target_fps} Hz"
        )
    u = np.arange(n_out) / target_fps
    a = ep.actions.astype(np.float64)
    out = np.empty((n_out, a.shape[1]))
    for d in range(a.shape[1]):
        if d in delta:
            c = np.r_[0.0, np.cumsum(a[:, d])]
            cu = np.interp(np.r_[u, u[-1] + 1.0 / target_fps], np.r_[t, t_end], c)
            out[:, d] = np.diff(cu)
        elif d not in hold:
            out[:, d] = np.interp(u, t, a[:, d])
    prev = np.clip(np.searchsorted(t, u + 1e-9, side="right") - 1, 0, len(t) - 1)
    out[:, hold] = a[prev][:, hold]
    for group in quat_dims:
        g = list(group)
        out[:, g] /= np.linalg.norm(out[:, g], axis=1, keepdims=True)
    meta = dict(
        ep.meta, conversions=[*ep.meta.get("conversions", []), f"resample({ep.fps:g}->{target_fps:g} Hz)"]
    )
    return ep.with_(
        actions=out.astype(np.float32),
        fps=float(target_fps),
        frames=ep.frames[prev] if ep.frames is not None else None,
        timestamps=None,
        meta=meta,
    )


def select_dims(ep: Episode, dims: Sequence[int], layout: ActionLayout, suffix: str) -> Episode:
    """Keep the columns ``dims`` (in order) under a new layout, e.g. one arm of a bimanual robot."""
    dims = list(dims)
    if len(dims) != layout.dim:
        raise ValueError(f"select_dims: {len(dims)} dims for a layout of dim {layout.dim}")
    return ep.with_(
        actions=ep.actions[:, dims],
        layout=layout,
        episode_id=f"{ep.episode_id}/{suffix}",
        meta=dict(ep.meta, dims=dims),
    )
