"""A dataset path on the command line -> its format, action width, rate, and an :class:`EmbodimentSpec` for it.

The CLI takes a path and works out the rest, so the simple case needs no spec YAML: a LeRobot folder
(``meta/info.json``), an RLDS TFRecord shard (or a folder of them), a robomimic HDF5 file or a bundled-style ``.npz``.
The episodes are then read through the same :func:`~omnisat_train.data.spec_episodes.read_spec_episodes` that
pretokenization uses, so ``tokenizer fit`` and ``pretokenize`` see exactly the same actions.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from omnisat_train.data.embodiment import EmbodimentSpec
from omnisat_train.tokenizer.layout import ActionLayout

FORMATS = ("lerobot", "rlds", "hdf5", "npz")

#: Default action key per format (what each reader defaults to).
ACTION_KEYS = {"lerobot": "action", "rlds": "steps/action", "hdf5": "actions", "npz": "action"}


class CLIError(Exception):
    """Bad input on the command line: printed as one line, exit status 2, no traceback."""


def parse_layout(spec: str, dim: int) -> ActionLayout:
    """``single_arm`` or ``"position=0,1,2;rotation=3,4,5;gripper=6;fingers=7-12;ignored=13"``."""
    if spec == "single_arm":
        return ActionLayout.single_arm(dim)
    groups: dict[str, tuple[int, ...]] = {}
    for part in filter(None, (p.strip() for p in spec.split(";"))):
        name, _, idx = part.partition("=")
        values: list[int] = []
        for tok in filter(None, idx.split(",")):
            lo, _, hi = tok.partition("-")
            values.extend(range(int(lo), int(hi) + 1) if hi else [int(lo)])
        groups[name.strip()] = tuple(values)
    std = {k: groups.pop(k) for k in ("position", "rotation", "gripper", "ignored") if k in groups}
    return ActionLayout(dim=dim, extra=groups, **std)


def load_npz_episodes(path: str | Path, key: str = "action", layout: str = "single_arm") -> list[np.ndarray]:
    """The action arrays of every episode of an ``.npz`` file (read and validated by the episode reader)."""
    from omnisat_train.episodes.npz import read_npz

    with np.load(path) as arrays:  # the action width decides the layout; the reader checks the rest
        if key not in arrays:
            raise ValueError(f"{path}: no array {key!r} (has {sorted(arrays.keys())})")
        dim = int(np.prod(arrays[key].shape[1:]))
    episodes = read_npz(path, embodiment="cli", layout=parse_layout(layout, dim), action_keys=key)
    return [ep.actions.astype(np.float32) for ep in episodes]


def chunk_episodes(episodes: list[np.ndarray], t: int, stride: int) -> np.ndarray:
    """Every window of ``t`` steps, ``stride`` apart, of every episode: ``[N, t, D]``."""
    chunks = [e[s : s + t] for e in episodes for s in range(0, len(e) - t + 1, stride)]
    if not chunks:
        raise ValueError(f"no episode has {t} steps")
    return np.stack(chunks)


def _tfrecords(path: Path) -> list[Path]:
    if path.is_file():
        return [path]
    return sorted(p for p in path.glob("*.tfrecord*") if p.is_file())


def detect_format(path: str | Path) -> str:
    """``lerobot`` / ``rlds`` / ``hdf5`` / ``npz`` for ``path``; a :class:`CLIError` saying what was looked for."""
    path = Path(path)
    if not path.exists():
        raise CLIError(f"{path}: no such file or directory")
    if path.is_dir():
        if (path / "meta" / "info.json").is_file():
            return "lerobot"
        if _tfrecords(path):
            return "rlds"
        raise CLIError(
            f"{path}: not a dataset this tool can detect (a LeRobot folder has meta/info.json, an RLDS folder "
            "*.tfrecord* shards; or pass a robomimic .hdf5 / an .npz file)"
        )
    name = path.name.lower()
    if name.endswith(".npz"):
        return "npz"
    if name.endswith((".hdf5", ".h5")):
        return "hdf5"
    if ".tfrecord" in name:
        return "rlds"
    raise CLIError(f"{path}: unknown dataset file type (expected .npz, .hdf5/.h5 or .tfrecord*)")


def action_width(fmt: str, path: Path, key: str) -> int:
    """Values per action step, read from the dataset's metadata (or its first episode for RLDS)."""
    if fmt == "lerobot":
        info = json.loads((path / "meta" / "info.json").read_text())
        feature = info.get("features", {}).get(key)
        if feature is None:
            raise CLIError(f"{path}/meta/info.json: no feature {key!r} (has {sorted(info.get('features', {}))})")
        return int(np.prod(feature.get("shape", [0])))
    if fmt == "npz":
        with np.load(path) as arrays:
            if key not in arrays:
                raise CLIError(f"{path}: no array {key!r} (has {sorted(arrays.keys())})")
            return int(np.prod(arrays[key].shape[1:]))
    if fmt == "hdf5":
        import h5py

        with h5py.File(path, "r") as f:
            demos = sorted(k for k in f.get("data", {}) if k.startswith("demo"))
            if not demos or key not in f["data"][demos[0]]:
                raise CLIError(f"{path}: no data/demo_*/{key} dataset (robomimic layout)")
            return int(np.prod(f["data"][demos[0]][key].shape[1:]))
    from omnisat_train.episodes.rlds import iter_tfrecords, parse_example

    first = next(iter_tfrecords(_tfrecords(path)[0]), None)
    if first is None:
        raise CLIError(f"{path}: empty TFRecord file")
    feats = parse_example(first)
    if key not in feats:
        raise CLIError(f"{path}: no feature {key!r} in the first record (has {sorted(feats)})")
    steps = next((len(v) for k, v in feats.items() if k.startswith("steps/") and isinstance(v, list)), None)
    if not steps:
        raise CLIError(f"{path}: cannot tell the step count of the first record; pass a spec YAML instead")
    return int(np.asarray(feats[key]).size // steps)


def recorded_fps(fmt: str, path: Path) -> float | None:
    """The control rate the dataset records (LeRobot's info.json, the npz ``fps`` key, robomimic's control_freq)."""
    if fmt == "lerobot":
        fps = json.loads((path / "meta" / "info.json").read_text()).get("fps")
        return float(fps) if isinstance(fps, int | float) else None
    if fmt == "npz":
        with np.load(path) as arrays:
            if "fps" in arrays.files and np.isfinite(float(arrays["fps"])):
                return float(arrays["fps"])
        return None
    if fmt == "hdf5":
        import h5py

        from omnisat_train.episodes.hdf5 import _recorded_fps  # the reader's own parse of env_args

        with h5py.File(path, "r") as f:
            return _recorded_fps(dict(f["data"].attrs), path) if "data" in f else None
    return None  # RLDS stores no rate


def reader_options(items: list[str]) -> dict[str, Any]:
    """``KEY=VALUE`` pairs; values are YAML scalars/lists (``dims=[0,1,2]``), ``*_path`` values made absolute."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise CLIError(f"--reader-option {item!r}: expected KEY=VALUE")
        out[key] = str(Path(value).resolve()) if key.endswith("_path") else yaml.safe_load(value)
    return out


def dataset_spec(
    path: str | Path,
    *,
    embodiment: str,
    layout: str = "single_arm",
    action_key: str | None = None,
    fps: float | None = None,
    chunk_s: float | None = None,
    chunk_len: int | None = None,
    camera_views: Sequence[str] = (),
    options: dict[str, Any] | None = None,
) -> EmbodimentSpec:
    """The embodiment spec of one dataset path, its format and rate detected; ``chunk_len`` (steps) or ``chunk_s``
    (seconds, default 1 s) sets the action chunk, keyframes one chunk apart."""
    path = Path(path).resolve()
    fmt = detect_format(path)
    key = action_key or ACTION_KEYS[fmt]
    dim = action_width(fmt, path, key)
    rate = fps or recorded_fps(fmt, path)
    if rate is None:
        raise CLIError(f"{path}: the {fmt} dataset records no control rate; pass --fps")
    opts: dict[str, Any] = dict(options or {})
    if key != ACTION_KEYS[fmt]:
        opts["action_keys" if fmt == "npz" else "action_key"] = key
    if fmt == "rlds":
        files = _tfrecords(path)
        path = files[0] if len(files) == 1 else path
        if len(files) > 1:
            raise CLIError(f"{path}: {len(files)} TFRecord shards; pass one file or a spec YAML listing them")
    seconds = chunk_len / rate if chunk_len else (chunk_s or 1.0)
    try:
        return EmbodimentSpec.from_dict({
            "name": embodiment, "source": {"format": fmt, "path": str(path), **opts},
            "layout": parse_layout(layout, dim).to_dict(), "fps": rate, "chunk_s": seconds,
            "keyframe_stride_s": seconds, "camera_views": list(camera_views),
        })  # fmt: skip
    except (ValueError, TypeError) as e:
        raise CLIError(str(e)) from e


def read_dataset(spec: EmbodimentSpec) -> list[Any]:
    """The spec's episodes (and skipped ones, with their reasons) through the pretokenizer's own reading."""
    from omnisat_train.data.spec_episodes import read_spec_episodes

    return read_spec_episodes(spec)
