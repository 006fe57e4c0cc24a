"""Checking one observation against what the checkpoint was trained on, before any model work.

``obs = {"embodiment": str, "instruction": str, "images": {view: uint8 [H, W, 3]}, "state": float [S]}``.
Every problem is a :class:`ValueError` naming the key and the expected vs the received value: a robot client
that sends a 128x128 frame to a model trained on 64x64 frames must hear so, not get actions from a silently
resized (and differently coded) image.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from omnisat_train.policy.config import EmbodimentIO

OBS_KEYS = ("embodiment", "instruction", "images", "state")


@dataclass(frozen=True)
class Observation:
    """A checked observation: views in the checkpoint's order, the state as float32 (or None)."""

    embodiment: str
    instruction: str
    images: tuple[np.ndarray, ...]
    """One uint8 ``[H, W, 3]`` frame per camera view, in :attr:`EmbodimentIO.camera_views` order."""
    state: np.ndarray | None


def _describe(x: Any) -> str:
    if isinstance(x, np.ndarray):
        return f"{x.dtype} {list(x.shape)}"
    return type(x).__name__


def check_state(state: Any, io: EmbodimentIO) -> np.ndarray | None:
    """``obs["state"]`` as float32 ``[S]``; refused when the model has no state input or S differs."""
    if state is None:
        if io.state_dim is not None:
            raise ValueError(
                f"state: embodiment {io.name!r} expects a float [{io.state_dim}] state, got none"
            )
        return None
    if io.state_dim is None:
        raise ValueError(
            f"state: the model was trained without a state input for embodiment {io.name!r}; drop obs['state']"
        )
    arr = np.asarray(state)
    if arr.dtype.kind not in "fiu" or arr.shape != (io.state_dim,):
        raise ValueError(f"state: expected float [{io.state_dim}], got {_describe(arr)}")
    arr = arr.astype(np.float32)
    if not np.isfinite(arr).all():
        raise ValueError("state: holds NaN or inf")
    return arr


def check_observation(obs: Any, embodiments: Mapping[str, EmbodimentIO]) -> Observation:
    """Validate ``obs`` (see the module docstring); returns the views in prompt order."""
    if not isinstance(obs, Mapping):
        raise ValueError(f"observation: expected a dict with keys {list(OBS_KEYS)}, got {type(obs).__name__}")
    extra = sorted(str(k) for k in set(obs) - set(OBS_KEYS))
    if extra:
        raise ValueError(f"observation: unknown keys {extra}; expected {list(OBS_KEYS)}")
    for key in ("embodiment", "instruction"):
        if key not in obs:
            raise ValueError(f"{key}: missing from the observation")
        if not isinstance(obs[key], str):
            raise ValueError(f"{key}: expected a str, got {type(obs[key]).__name__}")
    name = obs["embodiment"]
    if name not in embodiments:
        raise ValueError(f"embodiment: {name!r} is not one of this checkpoint's {sorted(embodiments)}")
    io = embodiments[name]
    images = obs.get("images", {})
    if images is None:
        images = {}
    if not isinstance(images, Mapping):
        raise ValueError(f"images: expected a dict {{view: uint8 [H, W, 3]}}, got {type(images).__name__}")
    got, want = set(images), set(io.camera_views)
    if got != want:
        raise ValueError(
            f"images: embodiment {name!r} expects views {list(io.camera_views)}, got {sorted(map(str, got))}"
            + (f" (missing {sorted(want - got)})" if want - got else "")
            + (f" (unknown {sorted(map(str, got - want))})" if got - want else "")
        )
    frames = []
    for view in io.camera_views:
        img = images[view]
        expected = (*io.image_size, 3) if io.image_size else None
        if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.shape != expected:
            shape = list(expected) if expected else "[H, W, 3]"
            raise ValueError(f"images[{view!r}]: expected uint8 {shape}, got {_describe(img)}")
        frames.append(np.ascontiguousarray(img))
    return Observation(name, obs["instruction"], tuple(frames), check_state(obs.get("state"), io))
