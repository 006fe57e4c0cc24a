"""BEAST (Zhou et al. 2025): B-spline control points, each uniformly binned into 256 levels; fixed length, no BPE.

Per chunk and coded DoF, a clamped uniform B-spline with ``num_basis`` control points is ridge-fit (the project's
:class:`~omnisat_train.tokenizer.bspline.BSpline`, the same fit as OmniSAT): degree 4 for continuous DoFs and a
degree-0 (piecewise-constant) spline for the layout's **gripper** dims, picked by index, not "the last dims". Each
control point is binned uniformly between per-parameter bounds that are the min/max over the training chunks,
frozen after fit (the reference grows them from every batch, so one outlier coarsens all later bins). Tokens are
control-point-major (all DoFs of control point 0 first), ``num_basis * Dc`` per chunk.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from omnisat_train.tokenizer.base import range_violations
from omnisat_train.tokenizer.baselines.common import BaselineTokenizer, fixed_length_bins
from omnisat_train.tokenizer.bspline import BSpline
from omnisat_train.tokenizer.grammar import PacketGrammar
from omnisat_train.tokenizer.layout import ActionLayout


@dataclass(frozen=True)
class BEASTConfig:
    num_basis: int = 10
    """Control points per DoF (reference CALVIN config: 10; LIBERO: 5)."""
    degree: int = 4
    """Spline degree for continuous DoFs (reference: 4)."""
    gripper_degree: int = 0
    """Spline degree for the layout's gripper dims (reference: 0, piecewise constant)."""
    num_bins: int = 256
    """Uniform bins per control point (reference: 256); also the vocabulary size."""
    ridge: float = 1e-4
    """Ridge weight of the least-squares fit (reference: 1e-4 / 1e-5)."""

    def __post_init__(self) -> None:
        BSpline(self.num_basis, self.degree, self.ridge)  # validates num_basis vs degree
        BSpline(self.num_basis, self.gripper_degree, self.ridge)
        if not 2 <= self.num_bins <= 1 << 16:
            raise ValueError(f"BEASTConfig.num_bins must be in [2, 65536], got {self.num_bins}")


class BEASTTokenizer(BaselineTokenizer):
    """The BEAST baseline behind the shared tokenizer interface (see module docstring)."""

    kind = "beast"
    config_cls = BEASTConfig
    state_keys = ("lo", "hi")

    def _setup(self) -> None:
        c = self.config
        self.spline = BSpline(c.num_basis, c.degree, c.ridge)
        self.gripper_spline = BSpline(c.num_basis, c.gripper_degree, c.ridge)
        # Positions of the gripper dims within the coded dims.
        self.grip = np.flatnonzero(np.isin(self.coded, self.layout.gripper))
        self.cont = np.flatnonzero(~np.isin(self.coded, self.layout.gripper))
        self.lo = self.state["lo"].astype(np.float64)
        self.hi = self.state["hi"].astype(np.float64)

    @property
    def vocab_size(self) -> int:
        return self.config.num_bins

    # --- splines --------------------------------------------------------------------------------------------------
    @staticmethod
    def _control_points(x: np.ndarray, config: BEASTConfig, cont: np.ndarray, grip: np.ndarray) -> np.ndarray:
        """``[B, T, Dc]`` -> ``[B, Dc, N]``."""
        t = torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))
        out = torch.empty(t.shape[0], t.shape[2], config.num_basis)
        if len(cont):
            out[:, cont] = BSpline(config.num_basis, config.degree, config.ridge).fit(t[:, :, cont])
        if len(grip):
            out[:, grip] = BSpline(config.num_basis, config.gripper_degree, config.ridge).fit(t[:, :, grip])
        return out.numpy()

    def _curves(self, ctrl: np.ndarray, horizon: int) -> np.ndarray:
        c = torch.from_numpy(np.ascontiguousarray(ctrl, dtype=np.float32))
        out = torch.empty(c.shape[0], horizon, c.shape[1])
        if len(self.cont):
            out[:, :, self.cont] = self.spline.evaluate(c[:, self.cont], horizon)
        if len(self.grip):
            out[:, :, self.grip] = self.gripper_spline.evaluate(c[:, self.grip], horizon)
        return out.numpy()

    def _split(self, layout: ActionLayout) -> tuple[np.ndarray, np.ndarray]:
        coded = np.asarray(layout.coded_dims)
        g = np.isin(coded, layout.gripper)
        return np.flatnonzero(~g), np.flatnonzero(g)

    @classmethod
    def _fit_state(cls, x, config: BEASTConfig, layout: ActionLayout) -> tuple[dict[str, np.ndarray], dict]:
        coded = np.asarray(layout.coded_dims)
        g = np.isin(coded, layout.gripper)
        xs = [x] if isinstance(x, np.ndarray) else [c[None] for c in x]
        ctrl = np.concatenate(
            [cls._control_points(c, config, np.flatnonzero(~g), np.flatnonzero(g)) for c in xs]
        )
        lo, hi = ctrl.min(0), ctrl.max(0)
        hi = np.where(hi - lo < 1e-6, lo + 1e-6, hi)  # a constant parameter still gets a valid bin width
        return {"lo": lo.astype(np.float32), "hi": hi.astype(np.float32)}, {}

    # --- encode / decode ------------------------------------------------------------------------------------------
    def control_points(self, chunks) -> np.ndarray:
        """Unquantized control points ``[B, Dc, N]`` of normalized chunks (original-unit input)."""
        x = self.normalize(chunks)
        xs = [x] if isinstance(x, np.ndarray) else [c[None] for c in x]
        return np.concatenate([self._control_points(c, self.config, self.cont, self.grip) for c in xs])

    def fit_error(self, chunks) -> np.ndarray:
        """``[B, T, Dc]`` normalized error of the spline fit alone (no binning): BEAST's error floor."""
        x = self.normalize(chunks)
        return self._curves(self._control_points(x, self.config, self.cont, self.grip), x.shape[1]) - x

    def _encode_norm(self, x: np.ndarray) -> tuple[list[list[int]], np.ndarray, list[str]]:
        ctrl = self._control_points(x, self.config, self.cont, self.grip).astype(np.float64)
        width = self.hi - self.lo
        # Outside the fitted bounds by more than half a bin cannot be represented by the nearest bin.
        tol = width / (self.config.num_bins - 1) / 2
        bad, reasons = range_violations(
            ctrl,
            self.lo - tol,
            self.hi + tol,
            what="control points",
            locate=lambda b, i: f"dof {self.coded[i[0]]}, control point {i[1]}",
        )
        q = np.rint((np.clip(ctrl, self.lo, self.hi) - self.lo) / width * (self.config.num_bins - 1)).astype(
            np.int64
        )
        ids = q.transpose(0, 2, 1).reshape(len(q), -1)  # control-point-major
        return ids.tolist(), bad, reasons

    def _grammar(self, horizon: int) -> PacketGrammar:
        return PacketGrammar.fixed_length(self.config.num_basis * len(self.coded), self.config.num_bins)

    def _decode_norm(self, ids, horizon: int, strict: bool):
        n, dc, bins = self.config.num_basis, len(self.coded), self.config.num_bins
        length = n * dc
        q, valid, repairs = fixed_length_bins(ids, length, bins, stride=dc)
        ctrl = q.reshape(len(q), n, dc).transpose(0, 2, 1) / (bins - 1) * (self.hi - self.lo) + self.lo
        return self._curves(ctrl, horizon).astype(np.float32), valid, repairs
