"""Per-dataset, per-DoF robust normalization: the 1st/99th percentile map to -1/+1.

Statistics are computed streaming over episodes: exact count/mean/std/min/max (Welford), and percentiles from a
uniform reservoir sample of whole steps (exact when the dataset fits the reservoir; at DROID scale a 1M-step
reservoir puts the 1st/99th percentile within ~0.01 percentile points). Values outside the range are *not*
clipped: normalization is affine, and the tokenizer reports the fraction that falls outside [-1, 1].
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

#: Below this half-range a DoF counts as constant; it is then only shifted (half-range 1), never blown up.
MIN_HALF_RANGE = 1e-6


@dataclass
class NormStats:
    """Per-DoF statistics of one dataset (arrays of shape ``[D]``, original units)."""

    q01: np.ndarray
    q99: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    min: np.ndarray
    max: np.ndarray
    count: int
    """Number of steps the statistics were computed over."""

    @property
    def dim(self) -> int:
        return len(self.q01)

    @property
    def center(self) -> np.ndarray:
        return ((self.q01 + self.q99) / 2).astype(np.float32)

    @property
    def half_range(self) -> np.ndarray:
        half = (self.q99 - self.q01) / 2
        return np.where(half < MIN_HALF_RANGE, 1.0, half).astype(np.float32)

    def normalize(self, x: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        """Original units -> normalized (q01 -> -1, q99 -> +1), last axis = DoF. Not clipped."""
        c, h = self._params_like(x)
        return (x - c) / h

    def denormalize(self, x: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        c, h = self._params_like(x)
        return x * h + c

    def _params_like(self, x):
        if x.shape[-1] != self.dim:
            raise ValueError(
                f"normalization stats are for D={self.dim}, got data with last dim {x.shape[-1]}"
            )
        if isinstance(x, torch.Tensor):
            return (
                torch.as_tensor(self.center, dtype=x.dtype, device=x.device),
                torch.as_tensor(self.half_range, dtype=x.dtype, device=x.device),
            )
        return self.center, self.half_range

    def outside_fraction(self, x: np.ndarray) -> float:
        """Fraction of values that normalize outside [-1, 1] (for reporting; nothing is clipped)."""
        n = np.asarray(self.normalize(np.asarray(x, dtype=np.float32)))
        return float((np.abs(n) > 1.0).mean()) if n.size else 0.0

    def to_dict(self) -> dict:
        keys = ("q01", "q99", "mean", "std", "min", "max")
        return {**{k: [float(v) for v in getattr(self, k)] for k in keys}, "count": int(self.count)}

    @classmethod
    def from_dict(cls, d: dict) -> NormStats:
        arrays = {k: np.asarray(d[k], dtype=np.float64) for k in ("q01", "q99", "mean", "std", "min", "max")}
        dims = {len(v) for v in arrays.values()}
        if len(dims) != 1:
            raise ValueError(f"NormStats: arrays of different lengths {sorted(dims)}")
        return cls(**arrays, count=int(d["count"]))

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=1))

    @classmethod
    def load(cls, path: str | Path) -> NormStats:
        return cls.from_dict(json.loads(Path(path).read_text()))


class RunningStats:
    """Streaming accumulator: ``update(episode [T, D])`` repeatedly, then ``finalize() -> NormStats``."""

    def __init__(self, dim: int, reservoir_size: int = 1_000_000, seed: int = 0) -> None:
        self.dim = dim
        self.count = 0
        self._mean = np.zeros(dim)
        self._m2 = np.zeros(dim)
        self._min = np.full(dim, np.inf)
        self._max = np.full(dim, -np.inf)
        self._reservoir = np.empty((reservoir_size, dim), dtype=np.float32)
        self._rng = np.random.default_rng(seed)

    def update(self, x: np.ndarray) -> None:
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.dim:
            raise ValueError(f"RunningStats.update expects [T, {self.dim}], got {x.shape}")
        if not np.isfinite(x).all():
            raise ValueError("RunningStats.update: non-finite values in episode")
        n_new = len(x)
        if n_new == 0:
            return
        # Chan et al. parallel update of mean / M2.
        mean_b, m2_b = x.mean(0), ((x - x.mean(0)) ** 2).sum(0)
        tot = self.count + n_new
        delta = mean_b - self._mean
        self._mean = self._mean + delta * n_new / tot
        self._m2 = self._m2 + m2_b + delta**2 * self.count * n_new / tot
        self._min, self._max = np.minimum(self._min, x.min(0)), np.maximum(self._max, x.max(0))
        # Reservoir sampling of whole steps (Algorithm R, vectorized).
        cap = len(self._reservoir)
        pos = np.arange(self.count, tot)
        fill = pos < cap
        self._reservoir[pos[fill]] = x[fill]
        if (~fill).any():
            slots = self._rng.integers(0, pos[~fill] + 1)
            keep = slots < cap
            self._reservoir[slots[keep]] = x[~fill][keep]
        self.count = tot

    def finalize(self) -> NormStats:
        if self.count == 0:
            raise ValueError("RunningStats.finalize: no data was seen")
        sample = self._reservoir[: min(self.count, len(self._reservoir))].astype(np.float64)
        q01, q99 = np.percentile(sample, [1, 99], axis=0)
        return NormStats(
            q01=q01,
            q99=q99,
            mean=self._mean.copy(),
            std=np.sqrt(self._m2 / self.count),
            min=self._min.copy(),
            max=self._max.copy(),
            count=self.count,
        )


def compute_norm_stats(episodes: Iterable[np.ndarray], dim: int, **kwargs) -> NormStats:
    """One pass over ``episodes`` (arrays ``[T_i, D]``) -> :class:`NormStats`."""
    stats = RunningStats(dim, **kwargs)
    for ep in episodes:
        stats.update(ep)
    return stats.finalize()
