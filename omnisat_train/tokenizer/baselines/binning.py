"""Per-value uniform binning (RT-2 / OpenVLA): every normalized action value -> one of 256 bins over [-1, 1].

``T * Dc`` tokens per chunk, time-major (all DoFs of step 0, then step 1, ...), decoded to bin centers. Values
outside [-1, 1] (beyond the training 1st/99th percentiles) fall in the edge bins: encode raises or, with
``clip=True``, clips and reports them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from omnisat_train.tokenizer.base import range_violations
from omnisat_train.tokenizer.baselines.common import BaselineTokenizer, fixed_length_bins
from omnisat_train.tokenizer.grammar import PacketGrammar
from omnisat_train.tokenizer.layout import ActionLayout


@dataclass(frozen=True)
class BinningConfig:
    num_bins: int = 256
    """Uniform bins over the normalized range [-1, 1] (RT-2 / OpenVLA: 256); also the vocabulary size."""

    def __post_init__(self) -> None:
        if not 2 <= self.num_bins <= 1 << 16:
            raise ValueError(f"BinningConfig.num_bins must be in [2, 65536], got {self.num_bins}")


class BinningTokenizer(BaselineTokenizer):
    """The binning baseline behind the shared tokenizer interface (see module docstring)."""

    kind = "binning"
    config_cls = BinningConfig

    @classmethod
    def _fit_state(cls, x, config: BinningConfig, layout: ActionLayout) -> tuple[dict[str, np.ndarray], dict]:
        return {}, {}  # nothing beyond the normalization stats

    @property
    def vocab_size(self) -> int:
        return self.config.num_bins

    def _encode_norm(self, x: np.ndarray) -> tuple[list[list[int]], np.ndarray, list[str]]:
        bad, reasons = range_violations(
            x, -1.0, 1.0, what="normalized values", locate=lambda b, i: f"step {i[0]}, dof {self.coded[i[1]]}"
        )
        n = self.config.num_bins
        q = np.clip(np.floor((x.astype(np.float64) + 1.0) / 2.0 * n), 0, n - 1).astype(np.int64)
        return q.reshape(len(q), -1).tolist(), bad, reasons

    def _grammar(self, horizon: int) -> PacketGrammar:
        return PacketGrammar.fixed_length(horizon * len(self.coded), self.config.num_bins)

    def _decode_norm(self, ids, horizon: int, strict: bool):
        n, dc = self.config.num_bins, len(self.coded)
        length = horizon * dc
        q, valid, repairs = fixed_length_bins(ids, length, n, stride=dc)
        x = -1.0 + (q + 0.5) * (2.0 / n)
        return x.reshape(len(q), horizon, dc).astype(np.float32), valid, repairs
