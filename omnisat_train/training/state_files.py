"""Checkpoint files without pickle: json, the optimizer state (tensors in safetensors, the rest in json: the
lerobot way) and the RNG state; every load error names the file (:class:`CheckpointError`)."""

from __future__ import annotations

import json
import os
import random
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file


class CheckpointError(ValueError):
    """A checkpoint file is missing, unreadable or malformed; the message names the file."""


@contextmanager
def _reading(path: str | os.PathLike) -> Iterator[None]:
    """Any error while loading ``path`` becomes a :class:`CheckpointError` that names it."""
    try:
        yield
    except CheckpointError:
        raise
    except (OSError, ValueError, KeyError, TypeError, IndexError, AttributeError, SafetensorError) as e:
        raise CheckpointError(f"{path}: cannot load it ({type(e).__name__}: {e})") from e


def read_json(path: str | os.PathLike) -> Any:
    """A json file of a checkpoint; errors name the file."""
    with _reading(path):
        return json.loads(Path(path).read_text())


def _write_json(path: Path, data: Any) -> None:
    path.write_text(json.dumps(data, indent=2, sort_keys=True, allow_nan=False) + "\n")


def _jsonable(data: Any, what: str) -> Any:
    try:
        return json.loads(json.dumps(data, allow_nan=False))
    except (TypeError, ValueError) as e:
        raise TypeError(f"{what} must be json-able (numbers, strings, lists, dicts): {e}") from None


# --------------------------------------------------------------------------------------------------------------
# Optimizer state without pickle: tensors in safetensors, the rest in json (the lerobot way).


def _save_optimizer(optimizer: Any, state_dir: Path) -> None:
    sd = optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, Any] = {}
    for idx, entry in sd["state"].items():
        for key, value in entry.items():
            if isinstance(value, torch.Tensor):
                tensors[f"{idx}.{key}"] = value.detach().cpu().contiguous()
            else:
                scalars[f"{idx}.{key}"] = value
    groups = []
    for group in sd["param_groups"]:
        tuples = sorted(k for k, v in group.items() if isinstance(v, tuple))
        groups.append({**group, "__tuples__": tuples})
    save_file(tensors, str(state_dir / "optimizer_state.safetensors"))
    _write_json(state_dir / "optimizer_param_groups.json",
                _jsonable({"param_groups": groups, "scalars": scalars}, "optimizer param groups"))  # fmt: skip


def _load_optimizer(optimizer: Any, state_dir: Path) -> None:
    with _reading(state_dir / "optimizer_state.safetensors"):
        tensors = load_file(str(state_dir / "optimizer_state.safetensors"))
    meta = read_json(state_dir / "optimizer_param_groups.json")
    with _reading(state_dir / "optimizer_param_groups.json"):
        _load_optimizer_state(optimizer, tensors, meta)


def _load_optimizer_state(optimizer: Any, tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> None:
    state: dict[int, dict[str, Any]] = {}
    for flat, value in [*tensors.items(), *meta["scalars"].items()]:
        idx, key = flat.split(".", 1)
        state.setdefault(int(idx), {})[key] = value
    groups = []
    for group in meta["param_groups"]:
        tuples = group.pop("__tuples__")
        groups.append({k: (tuple(v) if k in tuples else v) for k, v in group.items()})
    optimizer.load_state_dict({"state": state, "param_groups": groups})


# --------------------------------------------------------------------------------------------------------------
# RNG state without pickle


def save_rng_state(path: str | os.PathLike) -> None:
    """This process's python, numpy, torch (and CUDA) generator states, as one safetensors file."""
    version, py_state, gauss = random.getstate()
    name, np_keys, np_pos, np_has_gauss, np_gauss = np.random.get_state()
    tensors = {
        "python": torch.tensor(py_state, dtype=torch.int64),
        "numpy": torch.from_numpy(np_keys.astype(np.int64)),
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"cuda.{i}"] = s
    metadata = {
        "python_version": str(version),
        "python_gauss": json.dumps(gauss),
        "numpy_name": name,
        "numpy_pos": str(np_pos),
        "numpy_has_gauss": str(np_has_gauss),
        "numpy_gauss": repr(float(np_gauss)),
    }
    save_file(tensors, str(path), metadata=metadata)


def load_rng_state(path: str | os.PathLike) -> None:
    """Restore what :func:`save_rng_state` wrote (CUDA states only where the device count matches)."""
    from safetensors import safe_open

    with _reading(path):
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata()
            tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (safe_open is not a Mapping)
        _restore_rng(meta, tensors)


def _restore_rng(meta: dict[str, str], tensors: dict[str, torch.Tensor]) -> None:
    random.setstate(
        (int(meta["python_version"]), tuple(tensors["python"].tolist()), json.loads(meta["python_gauss"]))
    )
    np.random.set_state((meta["numpy_name"], tensors["numpy"].numpy().astype(np.uint32), int(meta["numpy_pos"]),
                         int(meta["numpy_has_gauss"]), float(meta["numpy_gauss"])))  # fmt: skip
    torch.set_rng_state(tensors["torch"])
    cuda = [
        tensors[k] for k in sorted((k for k in tensors if k.startswith("cuda.")), key=lambda k: int(k[5:]))
    ]
    if cuda and torch.cuda.is_available() and len(cuda) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(cuda)
