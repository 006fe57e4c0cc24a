"""The ``klt`` quantizer of a part group: KLT of the control points, uniform scalar quantization, BPE as entropy coder.

Why: the fixed-rate residual VQ saturates. Each 256-code level over a 12-30-dimensional control-point vector buys
little, so N16/N20/N30 at 8 levels all ended near the same held-out error although their spline fit floors differ
5x (docs/tokenizer.md). Scalar rounding of decorrelated coefficients keeps paying for detail as the step shrinks,
and the BPE that follows turns the many near-zero components into runs of one symbol: a variable rate from one knob.

An item is one DoF's vector of N control points (as for the residual VQ, so a group's DoFs share the transform and
the symbols, across embodiments). ``fit`` computes the mean and the eigenvectors of the items' covariance (the KLT,
components by descending variance); ``encode`` rotates, divides by ``step`` and rounds: code
``round(c_k / step) + K // 2`` clipped to ``[0, K)``, one code per component, component 0 (the largest) first.
``decode`` inverts it; a missing code (-1) contributes nothing (its component decodes to the mean). With a rounding
offset ``f < 0.5`` the integer is ``sign(c) floor(|c| / step + f)`` instead (a dead zone around zero, round 5).

With a ``metric`` ``M`` (``B^T B`` of the spline basis at the fit's chunk length) the components are orthonormal
in the decoded trajectory's space instead: the KLT of ``M^(1/2) (c - mean)``, so the analysis matrix is
``M^(1/2) V`` and the synthesis ``V^T M^(-1/2)``. One step on any component then moves the decoded chunk by one
step in norm, as one step of an orthonormal DCT coefficient does in FAST; in control-point space the spline's
high-frequency components (which the decode attenuates) took full-rate steps.

The arithmetic is float64 numpy on the CPU: a row's codes do not depend on the other rows of the batch (rounding at
a float32 tie could otherwise flip with the BLAS blocking), and the ``[M, N] x [N, N]`` products are tiny.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from .rvq import ResidualVQ


class ScalarKLT(nn.Module):
    """KLT + uniform scalar quantization of ``dim``-dimensional items into ``dim`` codes of ``num_symbols`` each."""

    def __init__(self, dim: int, num_symbols: int, step: float, metric: np.ndarray | None = None,
                 rounding: float = 0.5) -> None:  # fmt: skip
        super().__init__()
        if not step > 0:
            raise ValueError(f"ScalarKLT: step must be > 0, got {step}")
        if not 0 < rounding <= 0.5:
            raise ValueError(f"ScalarKLT: rounding must be in (0, 0.5], got {rounding}")
        self.rounding = float(rounding)
        if num_symbols < 2:
            raise ValueError(f"ScalarKLT: num_symbols must be >= 2, got {num_symbols}")
        self.dim, self.num_symbols, self.step = dim, num_symbols, float(step)
        self.num_levels = dim  # codes per item, the name the code stream and the metrics read
        self.codebook_size = num_symbols
        self.register_buffer("mean", torch.zeros(dim, dtype=torch.float64))
        self.register_buffer("basis", torch.eye(dim, dtype=torch.float64))
        self.register_buffer("initialized", torch.tensor(False))
        self.metric: np.ndarray | None = None
        if metric is not None:
            m = np.asarray(metric, dtype=np.float64)
            if m.shape != (dim, dim) or not np.allclose(m, m.T) or np.linalg.eigvalsh(m).min() <= 0:
                raise ValueError(f"ScalarKLT: metric must be a symmetric positive definite [{dim}, {dim}] matrix")
            self.metric = m
            # Decode reads this (coefficients -> items); without a metric it is the basis transposed.
            self.register_buffer("synthesis", torch.eye(dim, dtype=torch.float64))

    # -- fitting --------------------------------------------------------------------------------------------
    @torch.no_grad()
    def fit(self, x: torch.Tensor) -> None:
        """Mean and KLT basis from items ``[M, dim]`` (the training control points)."""
        _check_finite(x, "ScalarKLT.fit")
        if len(x) < 2:
            raise ValueError(f"ScalarKLT.fit: {len(x)} items; at least 2 are needed")
        xs = x.detach().cpu().double().numpy()
        mean = xs.mean(0)
        root = inv_root = np.eye(self.dim)
        if self.metric is not None:
            w, u = np.linalg.eigh(self.metric)
            root, inv_root = (u * np.sqrt(w)) @ u.T, (u / np.sqrt(w)) @ u.T
        cov = np.cov(((xs - mean) @ root).T).reshape(self.dim, self.dim)
        w, v = np.linalg.eigh(cov)
        v = v[:, np.argsort(-w, kind="stable")]
        # Deterministic signs: the largest-magnitude entry of every component is positive.
        v = v * np.where(v[np.abs(v).argmax(0), np.arange(self.dim)] < 0, -1.0, 1.0)[None]
        self.mean.copy_(torch.from_numpy(mean))
        self.basis.copy_(torch.from_numpy(np.ascontiguousarray(root @ v)))
        if self.metric is not None:
            self.synthesis.copy_(torch.from_numpy(np.ascontiguousarray(v.T @ inv_root)))
        self.initialized.fill_(True)

    # -- inference ------------------------------------------------------------------------------------------
    @torch.no_grad()
    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """``[M, dim]`` -> codes ``[M, dim]`` int64 in ``[0, num_symbols)``."""
        # numpy throughout: a torch op (isfinite, a dtype cast) between the numpy BLAS calls of the CPU encode left
        # torch's OpenMP workers spinning on the loaded machine (0.37 s of a 0.42 s encode of 4096 chunks, measured).
        xs = x.detach().cpu().numpy().astype(np.float64)
        if not np.isfinite(xs).all():
            raise ValueError("ScalarKLT.encode: non-finite input")
        xs -= self.mean.cpu().numpy()
        r = xs @ self.basis.cpu().numpy()
        r /= self.step
        # 0.5: round half to even (np.rint, as files saved before ``rounding`` existed); below: a dead zone. In place
        # throughout: the temporaries were a third of the quantizer's time.
        if self.rounding == 0.5:
            q = np.rint(r, out=r)
        else:
            sign = np.sign(r)
            q = np.floor(np.abs(r, out=r) + self.rounding, out=r)
            q *= sign
        q += self.num_symbols // 2
        return torch.from_numpy(np.clip(q, 0, self.num_symbols - 1, out=q).astype(np.int64)).to(x.device)

    def decode(self, codes: torch.Tensor) -> torch.Tensor:
        """Codes ``[M, l]`` with ``l <= dim`` (-1 = missing: contributes 0) -> items ``[M, dim]`` (float32)."""
        return torch.from_numpy(self.decode_np(codes.detach().cpu().numpy())).to(codes.device)

    def decode_np(self, c: np.ndarray, then: np.ndarray | None = None) -> np.ndarray:
        """:meth:`decode` on a numpy ``[M, l]`` int array -> ``[M, dim]`` float32. With ``then`` (``[dim, H]``, e.g. a
        spline basis transposed) the items mapped by it, ``[M, H]``: the synthesis and ``then`` folded into one
        float64 product (one GEMM instead of two, no float32 round trip between them)."""
        if c.shape[1] > self.dim:
            raise ValueError(f"{c.shape[1]} codes given, the quantizer has {self.dim} components")
        synthesis = (self.synthesis if self.metric is not None else self.basis.T).cpu().numpy()
        mean = self.mean.cpu().numpy()
        if then is not None:  # per call ([dim, dim] x [dim, H], microseconds): it never outlives a refit or a load
            synthesis, mean = synthesis @ then, mean @ then
        coef = np.zeros((len(c), self.dim))
        coef[:, : c.shape[1]] = np.where(c >= 0, (c - self.num_symbols // 2) * self.step, 0.0)
        out = coef @ synthesis
        out += mean
        return out.astype(np.float32)

    @torch.no_grad()
    def usage(self, codes: torch.Tensor) -> list[dict[str, float]]:
        """Per component: fraction of symbols used and perplexity (as :meth:`ResidualVQ.usage` per level)."""
        return ResidualVQ.usage(self, codes)

    def forward(self, x: torch.Tensor, with_dropped: bool = True) -> dict[str, torch.Tensor]:
        """The quantization as the fit's loss sees it (straight-through; nothing here learns)."""
        codes = self.encode(x)
        q = self.decode(codes).to(x.dtype)
        st = x + (q - x).detach()
        return {"quantized": st, "dropped": st, "codes": codes, "commit_loss": torch.mean((x - q) ** 2)}


def _check_finite(x: torch.Tensor, where: str) -> None:
    if not torch.isfinite(x).all():
        raise ValueError(f"{where}: non-finite input")
