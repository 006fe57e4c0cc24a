"""Proprioceptive state as text tokens, the way pi0-FAST feeds it: per-dimension bins written as numbers.

A frame's state (joint / end-effector / gripper readings, ``[S]`` floats) is clipped to a robust per-dimension
range fitted on the dataset (1st..99th percentile, widened by 5% of the range so a rare extreme still lands in an
end bin, not outside), cut into ``bins`` equal bins, and written as ``"12 200 7 ..."``; the model's own text
tokenizer turns that into ids. The ids sit between a frame's views and its action packet and are context only
(never a loss target). Text digits need no new embedding rows, work with any decoder, and keep one vocabulary
for training and serving; the price is ~3–4 ids per dimension, so keep ``S`` to what the task needs.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

STATE_STATS_VERSION = 1
#: Name of the quantizer's json next to an embodiment's shards and in a checkpoint (``state_stats/<emb>.json``).
STATE_STATS_FILE = "state_stats.json"


@dataclass(frozen=True)
class StateQuantizer:
    """Per-dimension bins over ``[low, high]`` (fitted by :meth:`fit`, saved as json with the shards)."""

    low: tuple[float, ...]
    high: tuple[float, ...]
    bins: int = 256

    def __post_init__(self) -> None:
        if len(self.low) != len(self.high) or not self.low:
            raise ValueError(f"StateQuantizer: low/high must be non-empty and of one length, got "
                             f"{len(self.low)} / {len(self.high)}")  # fmt: skip
        if not 2 <= self.bins <= 10_000:
            raise ValueError(f"StateQuantizer: bins must be in [2, 10000], got {self.bins}")
        lo, hi = np.asarray(self.low), np.asarray(self.high)
        if not (np.isfinite(lo).all() and np.isfinite(hi).all() and (hi > lo).all()):
            raise ValueError("StateQuantizer: every dimension needs finite low < high")

    @property
    def dim(self) -> int:
        return len(self.low)

    @classmethod
    def fit(cls, states: np.ndarray, bins: int = 256) -> StateQuantizer:
        """Robust range per dimension from ``[N, S]`` states (a constant dimension gets a unit-wide range)."""
        s = np.asarray(states, dtype=np.float64)
        if s.ndim != 2 or len(s) == 0:
            raise ValueError(f"StateQuantizer.fit: states must be [N, S] with N > 0, got shape {s.shape}")
        lo, hi = np.percentile(s, 1, axis=0), np.percentile(s, 99, axis=0)
        pad = 0.05 * (hi - lo)
        lo, hi = lo - pad, hi + pad
        flat = hi - lo < 1e-6
        lo, hi = np.where(flat, lo - 0.5, lo), np.where(flat, hi + 0.5, hi)
        return cls(tuple(float(x) for x in lo), tuple(float(x) for x in hi), bins)

    def quantize(self, state: np.ndarray) -> np.ndarray:
        """``[..., S]`` floats -> ``[..., S]`` int bins in ``[0, bins)`` (values outside the range clip)."""
        s = np.asarray(state, dtype=np.float64)
        if s.shape[-1:] != (self.dim,):
            raise ValueError(f"state has {s.shape[-1:] or 'no'} dims, expected {self.dim}")
        if not np.isfinite(s).all():
            raise ValueError("state holds a non-finite value")
        lo, hi = np.asarray(self.low), np.asarray(self.high)
        b = np.floor((s - lo) / (hi - lo) * self.bins)
        return np.clip(b, 0, self.bins - 1).astype(np.int64)

    def dequantize(self, bins: np.ndarray) -> np.ndarray:
        """Bin centres in the state's units (for inspection and tests)."""
        lo, hi = np.asarray(self.low), np.asarray(self.high)
        return (lo + (np.asarray(bins) + 0.5) / self.bins * (hi - lo)).astype(np.float32)

    def text(self, state: np.ndarray) -> str:
        """One ``[S]`` state -> ``"12 200 7"``, what the text tokenizer encodes."""
        return " ".join(str(int(b)) for b in self.quantize(np.asarray(state).reshape(-1)))

    def to_dict(self) -> dict[str, Any]:
        return {"format_version": STATE_STATS_VERSION, "low": list(self.low), "high": list(self.high),
                "bins": self.bins}  # fmt: skip

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> StateQuantizer:
        if d.get("format_version") != STATE_STATS_VERSION:
            raise ValueError(f"state stats format_version {d.get('format_version')!r}, expected {STATE_STATS_VERSION}")
        try:
            return cls(tuple(float(x) for x in d["low"]), tuple(float(x) for x in d["high"]), int(d["bins"]))
        except (KeyError, TypeError) as e:
            raise ValueError(f"state stats lack or mistype a field ({e})") from None
