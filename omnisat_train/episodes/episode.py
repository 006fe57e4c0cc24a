"""The unit every episode source yields: one demonstration's actions, with its rate, embodiment and layout."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from omnisat_train.tokenizer.layout import ActionLayout


@dataclass
class Episode:
    """One episode of one embodiment, actions in original units.

    Validated on construction: a reader that builds an ``Episode`` cannot hand out a wrong shape, a NaN or a
    layout that does not match the action width.
    """

    actions: np.ndarray
    """``[T, D]`` float32 actions in the source's units (see ``meta["units"]`` where the reader knows them)."""
    fps: float
    """Control rate in steps per second (actions[t] and actions[t+1] are ``1/fps`` seconds apart)."""
    embodiment: str
    """Embodiment name; episodes with the same name share normalization stats and layout."""
    layout: ActionLayout
    """Which action dimensions are position / rotation / gripper / other groups."""
    episode_id: str
    """Stable id, unique within the dataset (used for splits and reports)."""
    instruction: str | None = None
    """Language instruction, where the source has one."""
    frames: np.ndarray | None = None
    """Optional ``[T, views, H, W, 3]`` uint8 RGB camera frames, aligned 1:1 with ``actions``."""
    timestamps: np.ndarray | None = None
    """Optional ``[T]`` float64 seconds since the episode start (recorded time; may be irregular)."""
    state: np.ndarray | None = None
    """Optional ``[T, S]`` float32 proprioceptive state (joint / end-effector / gripper readings) at each step,
    observed before ``actions[t]`` is taken."""
    meta: dict[str, Any] = field(default_factory=dict)
    """Free-form json-able metadata: source file, task, units, conversions applied..."""

    def __post_init__(self) -> None:
        where = f"Episode {self.episode_id!r}"
        a = np.asarray(self.actions)
        if a.ndim != 2:
            raise ValueError(f"{where}: actions must be [T, D], got shape {a.shape}")
        if not np.issubdtype(a.dtype, np.floating):
            raise ValueError(f"{where}: actions dtype {a.dtype} is not floating point")
        a = np.ascontiguousarray(a, dtype=np.float32)
        if a.shape[0] < 1:
            raise ValueError(f"{where}: no steps")
        if not np.isfinite(a).all():
            t, d = np.argwhere(~np.isfinite(a))[0]
            raise ValueError(f"{where}: non-finite action {a[t, d]} at step {t}, dim {d}")
        if not isinstance(self.layout, ActionLayout):
            raise ValueError(f"{where}: layout must be an ActionLayout, got {type(self.layout).__name__}")
        if a.shape[1] != self.layout.dim:
            raise ValueError(f"{where}: actions have D={a.shape[1]}, the layout says dim={self.layout.dim}")
        if not (isinstance(self.fps, int | float) and np.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"{where}: fps must be a positive finite number, got {self.fps!r}")
        self.fps = float(self.fps)
        self.actions = a
        if self.frames is not None:
            f = np.asarray(self.frames)
            if f.dtype != np.uint8 or f.ndim != 5 or f.shape[-1] != 3 or f.shape[0] != a.shape[0]:
                raise ValueError(
                    f"{where}: frames must be uint8 [T={a.shape[0]}, views, H, W, 3], got {f.dtype} {f.shape}"
                )
            self.frames = f
        if self.timestamps is not None:
            ts = np.asarray(self.timestamps, dtype=np.float64)
            if ts.shape != (a.shape[0],):
                raise ValueError(f"{where}: timestamps must be [T={a.shape[0]}], got {ts.shape}")
            if not np.isfinite(ts).all() or (np.diff(ts) <= 0).any():
                raise ValueError(f"{where}: timestamps must be finite and strictly increasing")
            self.timestamps = ts
        if self.state is not None:
            st = np.asarray(self.state)
            if st.ndim != 2 or st.shape[0] != a.shape[0] or not np.issubdtype(st.dtype, np.floating):
                raise ValueError(f"{where}: state must be float [T={a.shape[0]}, S], got {st.dtype} {st.shape}")
            if not np.isfinite(st).all():
                t, d = np.argwhere(~np.isfinite(st))[0]
                raise ValueError(f"{where}: non-finite state {st[t, d]} at step {t}, dim {d}")
            self.state = np.ascontiguousarray(st, dtype=np.float32)

    def __len__(self) -> int:
        return self.actions.shape[0]

    @property
    def duration_s(self) -> float:
        """Length in seconds at the nominal rate."""
        return len(self) / self.fps

    def with_(self, **changes: Any) -> Episode:
        """A validated copy with some fields replaced (``meta`` is copied, not shared)."""
        changes.setdefault("meta", dict(self.meta))
        return replace(self, **changes)


def chunk_episodes(
    episodes: list[Episode] | list[np.ndarray], chunk_len: int, stride: int
) -> tuple[np.ndarray, np.ndarray]:
    """Sliding windows ``[B, chunk_len, D]`` over every episode, and ``[B]`` the episode index of each window.

    Episodes shorter than ``chunk_len`` give no window (they are not padded: padding would invent motion).
    """
    if chunk_len < 1 or stride < 1:
        raise ValueError(f"chunk_len and stride must be >= 1, got {chunk_len}, {stride}")
    windows, owners = [], []
    dims = set()
    for i, ep in enumerate(episodes):
        a = ep.actions if isinstance(ep, Episode) else np.asarray(ep, dtype=np.float32)
        dims.add(a.shape[-1])
        n = (a.shape[0] - chunk_len) // stride + 1
        if n <= 0:
            continue
        idx = np.arange(n)[:, None] * stride + np.arange(chunk_len)[None, :]
        windows.append(a[idx])
        owners.append(np.full(n, i, dtype=np.int64))
    if len(dims) > 1:
        raise ValueError(f"chunk_episodes: episodes have different action dims {sorted(dims)}")
    if not windows:
        raise ValueError(f"chunk_episodes: no episode has at least chunk_len={chunk_len} steps")
    return np.concatenate(windows).astype(np.float32, copy=False), np.concatenate(owners)


def make_episode(source: object, **fields: object) -> Episode:
    """``Episode(**fields)``, with validation errors prefixed by the source file (readers use this)."""
    try:
        return Episode(**fields)  # type: ignore[arg-type]
    except ValueError as e:
        raise ValueError(f"{source}: {e}") from None
