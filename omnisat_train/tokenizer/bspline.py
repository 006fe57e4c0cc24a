"""Consistency encoding: any chunk length T -> a fixed number N of B-spline control points per DoF.

Clamped knots (the first/last knot repeated p+1 times, so the curve starts and ends at the first/last control
point), uniform or *averaged* (below), basis evaluated with Cox-de Boor on normalized time ``linspace(0, 1, T)``,
ridge least squares ``(BᵀB + λI) c = Bᵀy`` solved once per (T, N, degree, λ, knots) through a Cholesky factor. The
solve is folded into a cached projection ``P = (BᵀB + λI)⁻¹ Bᵀ`` so fitting a batch is one matmul.

A piecewise-constant (degree-0) spline with more segments than the chunk has steps (T < N) leaves segments that no
step falls in; the ridge fit sets them to 0, a control-point vector no codebook was trained on (OmniSAT's default
gripper, N = 30 segments, quantized a 10-step chunk to the zero code: gripper 0.0 on every step). With
``resample_short=True`` such a chunk is resampled onto the spline's own N-step grid first (nearest step: a binary
gripper stays binary) and a horizon H < N is read back from that grid, so every segment holds a real value and a
chunk decoded at its own length gets its steps back exactly (step h -> grid point round(h (N-1)/(H-1)) -> step h).
Both are folded into the cached matrices: fitting and evaluating stay one matmul.

Uniform interior knots make an N = T fit ill-conditioned as T grows: the samples drift against the knots, and where
they fall midway between two knots an alternating control-point pattern all but vanishes from them. The smallest
eigenvalue of ``BᵀB`` falls from 1.7e-2 (T = 10) to 3.6e-5 (30), 5.6e-8 (50) and 6e-15 (100); a ridge above it
leaves a fit floor, and a quantizer that undoes the metric (the ``klt`` quantizer's trajectory space) amplifies
that mode's rounding error ~170x at T = 30, unseen at the 30 fitted steps and visible at any other horizon.
``knots="averaged"`` places the interior knots by de Boor's knot averaging of N evenly spaced parameters,
``t_{j+p} = (u_j + ... + u_{j+p-1}) / p`` (for a cubic: the interior samples but the second and the second to last,
the not-a-knot end condition): the smallest eigenvalue stays 6.9e-2 at every T = N.

A spline of degree >= 1 fitting fewer steps than it has control points (an N = T spline given a shorter chunk) is
underdetermined, and the ridge alone then picks the control points between the steps: a small ridge leaves them
free to swing, which a quantizer pays for. With ``smooth_short=True`` such a fit instead minimizes the curve's
bending, ``(BᵀB + μ DᵀD + εI) c = Bᵀy`` with ``D`` the second differences of the control points (a P-spline's
penalty, μ = :data:`SHORT_CURVATURE`): it still passes through the steps (test MAE below 1e-4 on robosuite and
PUMA chunks of 5-25 steps, N = 30) and between them bends no more than it must.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import torch

KNOT_PLACEMENTS = ("uniform", "averaged")


def clamped_knots(num_ctrl: int, degree: int, placement: str = "uniform") -> np.ndarray:
    """Knot vector of length ``num_ctrl + degree + 1`` on [0, 1]: interior knots evenly spaced (``"uniform"``) or
    averaged from ``num_ctrl`` evenly spaced parameters (``"averaged"``, degree >= 2; below it they coincide or,
    for degree 0, averaging is undefined and the knots stay uniform)."""
    if placement not in KNOT_PLACEMENTS:
        raise ValueError(f"knot placement must be one of {KNOT_PLACEMENTS}, got {placement!r}")
    if degree < 0:
        raise ValueError(f"B-spline degree must be >= 0, got {degree}")
    if num_ctrl < degree + 1:
        raise ValueError(
            f"a degree-{degree} B-spline needs at least {degree + 1} control points, got {num_ctrl}"
        )
    if placement == "averaged" and degree >= 2:
        u = np.linspace(0.0, 1.0, num_ctrl)
        inner = np.array([u[j : j + degree].mean() for j in range(1, num_ctrl - degree)])
        return np.concatenate([np.zeros(degree + 1), inner, np.ones(degree + 1)])
    inner = np.linspace(0.0, 1.0, num_ctrl - degree + 1)
    return np.concatenate([np.zeros(degree), inner, np.ones(degree)])


_NP_DTYPES = {torch.float32: np.float32, torch.float64: np.float64}


@lru_cache(maxsize=256)
def basis_matrix(num_steps: int, num_ctrl: int, degree: int, knots: str = "uniform") -> np.ndarray:
    """``[T, N]`` float64 basis values at ``t = linspace(0, 1, T)`` (Cox-de Boor, last interval closed)."""
    if num_steps < 1:
        raise ValueError(f"need at least one time step, got {num_steps}")
    kv = clamped_knots(num_ctrl, degree, knots)
    t = np.linspace(0.0, 1.0, num_steps)
    # Degree 0: indicator of [k_i, k_{i+1}); the last non-empty interval also owns t = 1.
    n_basis0 = len(kv) - 1
    b = np.zeros((num_steps, n_basis0))
    for i in range(n_basis0):
        lo, hi = kv[i], kv[i + 1]
        if hi > lo:
            b[:, i] = (t >= lo) & (t < hi)
    last = max(i for i in range(n_basis0) if kv[i + 1] > kv[i])
    b[t >= 1.0, :] = 0.0
    b[t >= 1.0, last] = 1.0
    for p in range(1, degree + 1):
        nb = np.zeros((num_steps, n_basis0 - p))
        for i in range(n_basis0 - p):
            d1 = kv[i + p] - kv[i]
            d2 = kv[i + p + 1] - kv[i + 1]
            left = (t - kv[i]) / d1 * b[:, i] if d1 > 0 else 0.0
            right = (kv[i + p + 1] - t) / d2 * b[:, i + 1] if d2 > 0 else 0.0
            nb[:, i] = left + right
        b = nb
    assert b.shape == (num_steps, num_ctrl), b.shape
    return b


def grid_index(num_steps: int, grid: int) -> np.ndarray:
    """For each of ``grid`` evenly spaced times on [0, 1], the nearest of ``num_steps`` evenly spaced steps."""
    if grid == 1:
        return np.zeros(1, dtype=np.int64)
    return np.rint(np.arange(grid) * ((num_steps - 1) / (grid - 1))).astype(np.int64)


@lru_cache(maxsize=256)
def _projection(
    num_steps: int, num_ctrl: int, degree: int, ridge: float, bend: float = 0.0, knots: str = "uniform"
) -> np.ndarray:
    """``[N, T]`` ridge projection via the Cholesky factor of ``BᵀB (+ μ DᵀD) + λI`` (cached per key); ``bend`` is
    the μ of the second-difference penalty of an underdetermined ``smooth_short`` fit (0: none)."""
    b = basis_matrix(num_steps, num_ctrl, degree, knots)
    gram = b.T @ b
    if bend:
        d2 = np.diff(np.eye(num_ctrl), n=2, axis=0)
        gram = gram + bend * d2.T @ d2
    gram = gram + ridge * np.eye(num_ctrl)
    chol = np.linalg.cholesky(gram)  # raises LinAlgError if not positive definite (ridge=0 and T < N)
    # Solve L Lᵀ X = Bᵀ by two triangular solves.
    z = np.linalg.solve(chol, b.T)
    return np.linalg.solve(chol.T, z)


#: μ of the bending penalty of an underdetermined ``smooth_short`` fit (see the module docstring). 1e-4 fits the
#: steps to < 1e-4 (normalized units) at 5-25 of 30; 1e-2 let 20-step chunks off by 2e-3.
SHORT_CURVATURE = 1e-4


class BSpline:
    """One spline family (N control points, degree p, ridge λ, knot placement); batched over chunks and DoFs, CPU
    or GPU."""

    def __init__(
        self, num_ctrl: int, degree: int, ridge: float = 1e-3, *, resample_short: bool = False,
        smooth_short: bool = False, knots: str = "uniform",
    ) -> None:  # fmt: skip
        clamped_knots(num_ctrl, degree, knots)  # validates
        self.knots = knots
        if ridge < 0:
            raise ValueError(f"ridge must be >= 0, got {ridge}")
        self.num_ctrl, self.degree, self.ridge = int(num_ctrl), int(degree), float(ridge)
        # Only a piecewise-constant spline has segments a short chunk can leave empty (see the module docstring).
        self.resample_short = bool(resample_short) and self.degree == 0
        # A degree-0 spline has no bending to penalize (it resamples instead).
        self.smooth_short = bool(smooth_short) and self.degree >= 1
        self._cache: dict[tuple, torch.Tensor] = {}

    def __repr__(self) -> str:
        extra = (
            (", resample_short=True" if self.resample_short else "")
            + (", smooth_short=True" if self.smooth_short else "")
            + (f", knots={self.knots!r}" if self.knots != "uniform" else "")
        )
        return f"BSpline(num_ctrl={self.num_ctrl}, degree={self.degree}, ridge={self.ridge}{extra})"

    def _on_grid(self, steps: int) -> bool:
        """Whether ``steps`` steps go through the N-step grid (a short chunk of a resampling spline)."""
        return self.resample_short and steps < self.num_ctrl

    def _get(self, kind: str, steps: int, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
        key = (kind, steps, device, dtype)
        if key not in self._cache:
            m = self._projection(steps) if kind == "P" else self._basis(steps)
            self._cache[key] = torch.as_tensor(m, dtype=dtype, device=device)
        return self._cache[key]

    def _projection(self, steps: int) -> np.ndarray:
        """``[N, T]``: control points = this @ trajectory (through the N-step grid for a short resampled chunk)."""
        if self._on_grid(steps):
            # Grid point k takes step grid_index[k]: the selection matrix folded into the N-step projection.
            n = self.num_ctrl
            select = np.zeros((n, steps))
            select[np.arange(n), grid_index(steps, n)] = 1.0
            return _projection(n, n, self.degree, self.ridge, knots=self.knots) @ select
        if self.smooth_short and steps < self.num_ctrl:
            # The ridge only keeps the penalized Gram positive definite here (1e-9, whatever the config's).
            return _projection(steps, self.num_ctrl, self.degree, 1e-9, SHORT_CURVATURE, self.knots)
        if self.ridge == 0 and steps < self.num_ctrl:
            raise ValueError(f"T={steps} < N={self.num_ctrl} control points needs ridge > 0")
        return _projection(steps, self.num_ctrl, self.degree, self.ridge, knots=self.knots)

    def _basis(self, steps: int) -> np.ndarray:
        """``[T, N]``: trajectory = this @ control points (read back from the N-step grid for a short horizon)."""
        if self._on_grid(steps):
            # Step h reads grid point round(h (N-1)/(H-1)): the inverse of the fit's selection for T = H <= N.
            n = self.num_ctrl
            return basis_matrix(n, n, self.degree, self.knots)[grid_index(n, steps)]
        return basis_matrix(steps, self.num_ctrl, self.degree, self.knots)

    def gram(self, steps: int) -> np.ndarray:
        """``[N, N]`` ``B^T B`` of the basis at ``steps`` steps, plus the fit's ridge on the diagonal (positive
        definite even where ``steps < N``): the squared norm a control-point change ``e`` gives the decoded
        trajectory is ``e^T B^T B e`` (the ``klt`` quantizer's trajectory metric)."""
        b = self._basis(int(steps))
        return b.T @ b + max(self.ridge, 1e-9) * np.eye(self.num_ctrl)

    def fit(self, y: torch.Tensor) -> torch.Tensor:
        """``[B, T, D]`` trajectories -> ``[B, D, N]`` control points."""
        if y.ndim != 3 or y.shape[1] < 2:
            raise ValueError(f"BSpline.fit expects [B, T>=2, D], got {tuple(y.shape)}")
        if y.device.type == "cpu" and y.dtype in _NP_DTYPES and not y.requires_grad:
            return torch.from_numpy(self._fit_np(y.numpy()).astype(_NP_DTYPES[y.dtype], copy=False))
        proj = self._get("P", y.shape[1], y.device, y.dtype)
        return torch.einsum("nt,btd->bdn", proj, y)

    def _fit_np(self, y: np.ndarray) -> np.ndarray:
        """CPU fit that gives every chunk the same control points whatever batch it comes in.

        torch's batched matmul picks its kernel by batch size, and the last-bit differences that follow (2e-7)
        flipped near-tie RVQ codes: a third of a small tokenizer's chunks got other ids alone than in a batch.
        Here each row is one row of a 2-D float64 GEMM (one dot product over T per value, in the same order for
        any batch) and is rounded to float32 afterwards, so the ids of a chunk do not depend on its neighbours.
        """
        b, t, d = y.shape
        proj_t = self._projection(t).T  # [T, N] float64
        rows = np.ascontiguousarray(y.transpose(0, 2, 1), dtype=np.float64).reshape(b * d, t)
        return (rows @ proj_t).reshape(b, d, self.num_ctrl)

    def basis_np(self, horizon: int) -> np.ndarray:
        """``[horizon, N]`` float64 (cached): a DoF's trajectory is this times its control points."""
        return self._get("B", int(horizon), torch.device("cpu"), torch.float64).numpy()

    def evaluate_np(self, ctrl: np.ndarray, horizon: int) -> np.ndarray:
        """:meth:`evaluate` in numpy for the CPU decode: ``[B, D, N]`` float32 -> ``[B, horizon, D]`` float32 (one
        2-D GEMM; no torch kernel between the decode's numpy steps)."""
        b, d, n = ctrl.shape
        basis = self._get("B", int(horizon), torch.device("cpu"), torch.float32).numpy()  # [H, N]
        out = ctrl.reshape(b * d, n).astype(np.float32, copy=False) @ basis.T
        return out.reshape(b, d, int(horizon)).transpose(0, 2, 1)

    def evaluate(self, ctrl: torch.Tensor, horizon: int) -> torch.Tensor:
        """``[B, D, N]`` control points -> ``[B, horizon, D]`` trajectories (any horizon >= 1)."""
        if ctrl.ndim != 3 or ctrl.shape[-1] != self.num_ctrl:
            raise ValueError(f"BSpline.evaluate expects [B, D, {self.num_ctrl}], got {tuple(ctrl.shape)}")
        basis = self._get("B", int(horizon), ctrl.device, ctrl.dtype)
        return torch.einsum("tn,bdn->btd", basis, ctrl)
