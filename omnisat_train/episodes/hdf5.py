"""Reader for robosuite / robomimic HDF5 demonstrations: ``data/demo_N/actions`` (+ optional ``obs/<image>``)."""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from omnisat_train.episodes.episode import Episode, make_episode
from omnisat_train.tokenizer.layout import ActionLayout


def _demo_order(name: str) -> tuple[int, str]:
    m = re.search(r"(\d+)$", name)
    return (int(m.group(1)) if m else -1, name)


def _recorded_fps(attrs: dict, path: Path) -> float | None:
    """robomimic stores ``env_args`` (json) with ``env_kwargs.control_freq``; robosuite 1.0 stores nothing."""
    raw = attrs.get("env_args")
    if raw is None:
        return None
    try:
        env_args = json.loads(raw)
    except (TypeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: data.attrs['env_args'] is not valid json ({e})") from e
    freq = env_args.get("env_kwargs", {}).get("control_freq")
    return float(freq) if freq is not None else None


def _instruction(attrs: dict) -> str | None:
    """LIBERO-style robomimic files keep the language in ``data.attrs['problem_info']['language_instruction']``."""
    raw = attrs.get("problem_info")
    if raw is None:
        return None
    try:
        text = json.loads(raw).get("language_instruction")
    except (TypeError, json.JSONDecodeError):
        return None
    return " ".join(text) if isinstance(text, list) else text


def read_robomimic_hdf5(
    path: str | Path,
    *,
    embodiment: str,
    layout: ActionLayout,
    fps: float | None = None,
    action_key: str = "actions",
    dims: Sequence[int] | None = None,
    demos: Sequence[str] | None = None,
    image_keys: Sequence[str] | None = None,
) -> list[Episode]:
    """Read ``data/demo_*`` groups in numeric order (``demo_2`` before ``demo_10``).

    Args:
        fps: control rate; taken from ``env_args.env_kwargs.control_freq`` when recorded (and checked against
            this value when both exist), required otherwise.
        action_key: dataset inside each demo group holding ``[T, D]`` actions.
        dims: optional column subset of the actions.
        demos: demo group names to read (default: all).
        image_keys: ``obs/<key>`` uint8 ``[T, H, W, 3]`` datasets to load as camera views.
    """
    import h5py  # optional dependency (the `data` extra)

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise ValueError(f"{path}: not a readable HDF5 file ({e})") from e
    with f:
        if "data" not in f or not isinstance(f["data"], h5py.Group):
            raise ValueError(f"{path}: no 'data' group (robomimic layout is data/demo_N/{action_key})")
        data = f["data"]
        attrs = dict(data.attrs)
        recorded = _recorded_fps(attrs, path)
        if fps is None:
            if recorded is None:
                raise ValueError(f"{path}: control rate not recorded (no env_args.control_freq); pass fps=")
            fps = recorded
        elif recorded is not None and not np.isclose(fps, recorded):
            raise ValueError(f"{path}: fps={fps} given but env_args records control_freq={recorded}")
        names = sorted((k for k in data if k.startswith("demo")), key=_demo_order)
        if demos is not None:
            missing = sorted(set(demos) - set(names))
            if missing:
                raise ValueError(f"{path}: demos {missing} not found (has {names})")
            names = [n for n in names if n in set(demos)]
        if not names:
            raise ValueError(f"{path}: no demo_* groups under 'data'")
        instruction = _instruction(attrs)

        episodes = []
        for name in names:
            g = data[name]
            if action_key not in g:
                raise ValueError(f"{path}: data/{name} has no {action_key!r} dataset (has {sorted(g)})")
            a = np.asarray(g[action_key])
            if a.ndim != 2 or not np.issubdtype(a.dtype, np.number):
                raise ValueError(
                    f"{path}: data/{name}/{action_key} must be numeric [T, D], got {a.dtype} {a.shape}"
                )
            if dims is not None:
                a = a[:, list(dims)]
            if a.shape[1] != layout.dim:
                raise ValueError(
                    f"{path}: data/{name}/{action_key} has {a.shape[1]} columns, the layout expects {layout.dim}"
                )
            frames = None
            if image_keys:
                views = []
                for k in image_keys:
                    key = f"obs/{k}"
                    if key not in g:
                        raise ValueError(f"{path}: data/{name} has no {key!r}")
                    v = np.asarray(g[key])
                    if v.dtype != np.uint8 or v.ndim != 4 or v.shape[0] != len(a):
                        raise ValueError(
                            f"{path}: data/{name}/{key} must be uint8 [T={len(a)}, H, W, 3], got {v.dtype} {v.shape}"
                        )
                    views.append(v)
                frames = np.stack(views, axis=1)
            episodes.append(
                make_episode(
                    path,
                    actions=a.astype(np.float32),
                    fps=fps,
                    embodiment=embodiment,
                    layout=layout,
                    episode_id=f"{path.stem}/{name}",
                    instruction=instruction,
                    frames=frames,
                    meta={"source": str(path), "demo": name, "env": str(attrs.get("env", ""))},
                )
            )
    return episodes
