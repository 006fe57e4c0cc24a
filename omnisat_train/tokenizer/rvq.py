"""Residual vector quantization with EMA codebooks, k-means init, dead-code restarts and layer dropout.

One :class:`ResidualVQ` per part group (position / rotation / gripper / ...); an item is one DoF's vector of N
B-spline control points (or its learned latent), so the codeword dimension is N and a codebook is shared by all
DoFs of its group, across embodiments.

Two deliberate differences from lucidrains' ``ResidualVQ``:
- *Layer dropout* follows the OmniSAT paper: every level is skipped independently with probability p (per item)
  in training, not "drop every level after one random cutoff for the whole batch".
- Non-finite input raises before any EMA update: one NaN batch never poisons a codebook.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

#: Distance entries (rows x codes) per block of the CPU nearest-codeword search. A small block stays in L2 cache
#: and, above all, keeps OpenBLAS single-threaded: on the loaded 2-core machine a [256, 8] x [8, 512] block already
#: crossed its threading threshold and ran 25x slower (1.1 s vs 46 ms for 12k rows), and torch's 2-thread addmm +
#: argmin over [M, K] measured 4-12x slower than this (torch's argmin over a short last dim alone ~7x slower).
NEAREST_ENTRIES = 65536


def block_rows(codebook_size: int) -> int:
    """Rows per block for a codebook of this size (256 rows at K=256, 64 at K=1024)."""
    return max(16, min(1024, NEAREST_ENTRIES // codebook_size))


def _nearest(x: torch.Tensor, codebook: torch.Tensor) -> torch.Tensor:
    """Index of the nearest codeword (squared L2) for every row of ``x``."""
    if x.device.type == "cpu":
        return torch.from_numpy(nearest_np(_np(x), _np(codebook)))
    # ||x||² is constant per row, so argmin over ||c||² - 2·x·c suffices (one fused addmm).
    return torch.addmm((codebook * codebook).sum(1)[None], x, codebook.T, alpha=-2).argmin(1)


def nearest_np(x: np.ndarray, codebook: np.ndarray) -> np.ndarray:
    """numpy nearest-codeword search: ``[M, d], [K, d] -> [M]`` int64. The one-level case of :func:`rvq_encode_np`,
    so k-means, the training path and the encode all pick codewords with the same arithmetic."""
    return rvq_encode_np(x, codebook[None])[:, 0]


def _np(x: torch.Tensor) -> np.ndarray:
    """A CPU tensor as a float32/float64 numpy array (zero-copy where the dtype allows)."""
    x = x.detach()
    return (x if x.dtype in (torch.float32, torch.float64) else x.float()).numpy()


def rvq_encode_np(x: np.ndarray, codebooks: np.ndarray, tol: float | None = None) -> np.ndarray:
    """Greedy residual encode in numpy, level by level: ``[M, d], [L, K, d] -> [M, L]`` int64.

    ``tol``: a residual whose RMS is <= tol gets code 0 (the zero codeword, see ``ResidualVQ.residual_tol``); such a
    row keeps its residual, so it is done: later levels skip its search (most rows, at the default tolerance).

    A row's codes do not depend on the other rows: each distance is one dot product over d, computed by the same
    loop for every row whatever the block (a test encodes chunks alone and in batches).
    """
    num_levels, k, dim = codebooks.shape
    # Distances up to the constant ||r||²: [r, 1] @ [-2·Cᵀ; ||c||²], the bias folded into the GEMM (a separate add
    # over [rows, K] cost 40% of the search).
    table = np.concatenate([-2 * codebooks.transpose(0, 2, 1), (codebooks * codebooks).sum(2)[:, None]], 1)
    table = np.ascontiguousarray(table)  # [L, d + 1, K]
    limit = None if tol is None else tol * tol * dim
    out = np.zeros((len(x), num_levels), dtype=np.int64)
    rows = block_rows(k)
    # The residual, with the constant-1 column of `table`.
    r = np.ones((len(x), dim + 1), dtype=codebooks.dtype)
    r[:, :dim] = x
    active = np.arange(len(x))
    dist = np.empty((rows, k), dtype=codebooks.dtype)
    for lvl in range(num_levels):
        ra = r[active]
        if limit is not None:
            keep = np.einsum("ij,ij->i", ra[:, :dim], ra[:, :dim]) > limit
            active, ra = active[keep], ra[keep]
            if not len(active):
                break  # every row is within tol: the remaining codes stay 0
        idx = np.empty(len(active), dtype=np.int64)
        for i in range(0, len(active), rows):
            # einsum's own loop, not BLAS: OpenBLAS picks other kernels (other summation orders) for other row
            # counts on some CPUs (AMD EPYC: 6 of 75 chunks got other codes alone than in their batch).
            d = np.einsum("ij,jk->ik", ra[i : i + rows], table[lvl], out=dist[: min(rows, len(active) - i)],
                          optimize=False)  # fmt: skip
            d.argmin(1, out=idx[i : i + rows])
        out[active, lvl] = idx
        if lvl + 1 < num_levels:
            ra[:, :dim] -= codebooks[lvl][idx]
            r[active] = ra
    return out


def kmeans(
    x: torch.Tensor, k: int, iters: int = 20, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Lloyd's k-means with k-means++ seeding; empty clusters are re-seeded from the worst-fit points."""
    n = len(x)
    if n == 0:
        raise ValueError("kmeans: no data")
    # k-means++ seeding on a subsample, in numpy: k sequential small steps are cheaper there than as torch ops.
    seed = int(torch.randint(0, 2**31 - 1, (1,), generator=generator))
    rng = np.random.default_rng(seed)
    sub = x[torch.randperm(n, generator=generator)[: max(8 * k, 2048)]].double().cpu().numpy()
    chosen = [int(rng.integers(len(sub)))]
    dist = ((sub - sub[chosen[0]]) ** 2).sum(1)
    for _ in range(1, k):
        total = dist.sum()
        j = int(rng.choice(len(sub), p=dist / total)) if total > 0 else int(rng.integers(len(sub)))
        chosen.append(j)
        dist = np.minimum(dist, ((sub - sub[j]) ** 2).sum(1))
    centers = torch.from_numpy(sub[chosen]).to(x.dtype).to(x.device)
    for _ in range(iters):
        assign = _nearest(x, centers)
        counts = torch.bincount(assign, minlength=k).to(x.dtype)
        sums = torch.zeros_like(centers).index_add_(0, assign, x)
        empty = counts == 0
        centers = torch.where(empty[:, None], centers, sums / counts.clamp(min=1)[:, None])
        if empty.any():
            err = ((x - centers[assign]) ** 2).sum(1)
            centers[empty] = x[err.topk(int(empty.sum())).indices]
    return centers


class ResidualVQ(nn.Module):
    """L levels of EMA-updated codebooks over ``dim``-dimensional items."""

    def __init__(
        self,
        dim: int,
        codebook_size: int,
        num_levels: int = 8,
        decay: float = 0.99,
        eps: float = 1e-5,
        dead_code_threshold: float = 1.0,
        layer_dropout: float = 0.1,
        residual_tol: float | None = None,
    ) -> None:
        super().__init__()
        if residual_tol is not None and residual_tol <= 0:
            raise ValueError(f"residual_tol must be > 0 or None, got {residual_tol}")
        # With a tolerance, code 0 of every level is pinned to the zero vector and used for every residual whose
        # RMS is already <= tol: "nothing left to code" costs one frequent symbol that BPE merges into runs.
        self.residual_tol = residual_tol
        self.dim, self.codebook_size, self.num_levels = dim, codebook_size, num_levels
        self.decay, self.eps = decay, eps
        self.dead_code_threshold, self.layer_dropout = dead_code_threshold, layer_dropout
        self.register_buffer("codebooks", torch.zeros(num_levels, codebook_size, dim))
        self.register_buffer("ema_count", torch.ones(num_levels, codebook_size))
        self.register_buffer("ema_sum", torch.zeros(num_levels, codebook_size, dim))
        self.register_buffer("initialized", torch.tensor(False))

    # -- initialization -------------------------------------------------------------------------------------
    @torch.no_grad()
    def kmeans_init(
        self,
        x: torch.Tensor,
        iters: int = 20,
        batch_items: int | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        """Residual k-means, level by level, on a sample of items ``[M, dim]``.

        ``batch_items`` is the number of items per training batch: the EMA counts start at the k-means cluster
        sizes rescaled to one batch, so the first EMA steps neither erase the init nor mark used codes dead.
        """
        _check_finite(x, "kmeans_init")
        residual = x.float()
        zero = self.residual_tol is not None
        for level in range(self.num_levels):
            k = self.codebook_size - zero
            # Only residuals above the tolerance need codewords (the rest take the zero code).
            todo = residual[~self._small(residual)] if zero else residual
            todo = todo if len(todo) else residual
            if len(todo) < k:  # tiny data: repeat points (with jitter) so every code starts somewhere
                reps = math.ceil(k / len(todo))
                residual_k = todo.repeat(reps, 1)
                residual_k = residual_k + 1e-4 * torch.randn(residual_k.shape, generator=generator)
            else:
                residual_k = todo
            centers = kmeans(residual_k, k, iters=iters, generator=generator)
            if zero:
                centers = torch.cat([centers.new_zeros(1, self.dim), centers])
            self.codebooks[level] = centers
            assign = self._select(residual, centers)
            counts = torch.bincount(assign, minlength=self.codebook_size).float()
            # EMA state consistent with the init (avoids the embed_avg/cluster_size mismatch of lucidrains#66).
            per_batch = (batch_items or len(residual)) / len(residual)
            self.ema_count[level] = (counts * per_batch).clamp(min=self.eps)
            self.ema_sum[level] = centers * self.ema_count[level][:, None]
            residual = residual - centers[assign]
        self.initialized.fill_(True)

    # -- inference ------------------------------------------------------------------------------------------
    @torch.no_grad()
    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """``[M, dim]`` -> codes ``[M, L]`` (all levels, deterministic)."""
        _check_finite(x, "ResidualVQ.encode")
        if x.device.type == "cpu":
            return torch.from_numpy(rvq_encode_np(_np(x), _np(self.codebooks), self.residual_tol))
        residual = x
        codes = []
        for level in range(self.num_levels):
            cb = self.codebooks[level].to(x.dtype)
            idx = self._select(residual, cb)
            codes.append(idx)
            residual = residual - cb[idx]
        return torch.stack(codes, 1)

    def _small(self, residual: torch.Tensor) -> torch.Tensor:
        """Rows whose RMS is within the tolerance (all False without one)."""
        if self.residual_tol is None:
            return torch.zeros(len(residual), dtype=torch.bool, device=residual.device)
        return residual.pow(2).mean(1) <= self.residual_tol**2

    def _select(self, residual: torch.Tensor, codebook: torch.Tensor) -> torch.Tensor:
        """Nearest codeword, or the zero code 0 where the residual is already within the tolerance."""
        idx = _nearest(residual, codebook)
        return idx.masked_fill(self._small(residual), 0) if self.residual_tol is not None else idx

    def decode(self, codes: torch.Tensor) -> torch.Tensor:
        """Codes ``[M, l]`` with ``l <= L`` -> ``[M, dim]``. A code of -1 means "level missing": contributes 0."""
        if codes.shape[1] > self.num_levels:
            raise ValueError(f"{codes.shape[1]} levels given, the quantizer has {self.num_levels}")
        n_lvl = codes.shape[1]
        if n_lvl == 0:
            return torch.zeros(len(codes), self.dim, dtype=self.codebooks.dtype, device=codes.device)
        # One gather over [L*K, dim] with a zero row appended for missing (-1) codes, then a sum over levels.
        flat = torch.cat(
            [self.codebooks[:n_lvl].reshape(-1, self.dim), self.codebooks.new_zeros(1, self.dim)]
        )
        offsets = torch.arange(n_lvl, device=codes.device) * self.codebook_size
        idx = torch.where(codes >= 0, codes + offsets, n_lvl * self.codebook_size)
        return flat[idx].sum(1)

    def decode_np(self, codes: np.ndarray) -> np.ndarray:
        """:meth:`decode` in numpy (CPU decode): codes ``[M, l]`` (-1 = missing) -> ``[M, dim]`` float32."""
        n_lvl = codes.shape[1]
        if n_lvl > self.num_levels:
            raise ValueError(f"{n_lvl} levels given, the quantizer has {self.num_levels}")
        cb = _np(self.codebooks).astype(np.float32, copy=False)
        flat = np.concatenate([cb[:n_lvl].reshape(-1, self.dim), np.zeros((1, self.dim), np.float32)])
        idx = np.where(codes >= 0, codes + np.arange(n_lvl) * self.codebook_size, n_lvl * self.codebook_size)
        return flat[idx].sum(1) if n_lvl != 1 else flat[idx[:, 0]]

    # -- training -------------------------------------------------------------------------------------------
    def forward(
        self, x: torch.Tensor, with_dropped: bool = True, generator: torch.Generator | None = None
    ) -> dict[str, torch.Tensor]:
        """Quantize ``[M, dim]``. In training mode also updates the EMA codebooks (from the full path).

        Returns ``quantized`` (straight-through, all levels), ``dropped`` (straight-through, with each level skipped
        independently with p = ``layer_dropout`` in training; equal to ``quantized`` in eval or when
        ``with_dropped=False``, which skips its cost), ``codes [M, L]`` and ``commit_loss`` (MSE between the
        input and its detached quantization).
        """
        _check_finite(x, "ResidualVQ.forward")
        codes = self.encode(x.detach())
        q_full = self.decode(codes).to(x.dtype)
        if self.training and not with_dropped:
            self._ema_update(x.detach().float(), codes)
            q_drop = q_full
        elif self.training:
            keep = torch.rand(codes.shape, generator=generator, device=codes.device) >= self.layer_dropout
            # Re-quantize with dropout: a skipped level passes its residual on, so later levels learn to cover it.
            residual = x.detach()
            drop_codes = torch.full_like(codes, -1)
            for level in range(self.num_levels):
                cb = self.codebooks[level].to(x.dtype)
                idx = self._select(residual, cb)
                drop_codes[:, level] = torch.where(keep[:, level], idx, -1)
                residual = residual - cb[idx] * keep[:, level : level + 1]
            q_drop = self.decode(drop_codes).to(x.dtype)
            # After both paths used the same codewords: move them (EMA) towards this batch's assignments.
            self._ema_update(x.detach().float(), codes)
        else:
            q_drop = q_full
        return {
            "quantized": x + (q_full - x).detach(),
            "dropped": x + (q_drop - x).detach(),
            "codes": codes,
            "commit_loss": torch.mean((x - q_full.detach()) ** 2),
        }

    @torch.no_grad()
    def _ema_update(self, x: torch.Tensor, codes: torch.Tensor) -> None:
        residual = x
        for level in range(self.num_levels):
            idx = codes[:, level]
            res_in = residual
            counts = torch.bincount(idx, minlength=self.codebook_size).float()
            sums = torch.zeros(self.codebook_size, self.dim, device=x.device).index_add_(0, idx, res_in)
            self.ema_count[level].mul_(self.decay).add_(counts, alpha=1 - self.decay)
            self.ema_sum[level].mul_(self.decay).add_(sums, alpha=1 - self.decay)
            n = self.ema_count[level].sum()
            smoothed = (self.ema_count[level] + self.eps) / (n + self.codebook_size * self.eps) * n
            # The next level's residual uses the codewords the codes were assigned with.
            residual = res_in - self.codebooks[level][idx]
            self.codebooks[level] = self.ema_sum[level] / smoothed[:, None]
            if self.residual_tol is not None:  # the zero code stays zero
                self.codebooks[level][0] = 0
                self.ema_sum[level][0] = 0
            self._restart_dead(level, res_in)

    @torch.no_grad()
    def _restart_dead(self, level: int, residual_in: torch.Tensor) -> None:
        """Codes used less than ``dead_code_threshold`` times per batch (EMA) restart at random batch residuals."""
        dead = self.ema_count[level] < self.dead_code_threshold
        if self.residual_tol is not None:
            dead[0] = False
        n_dead = int(dead.sum())
        if n_dead == 0 or len(residual_in) == 0:
            return
        pick = residual_in[torch.randint(len(residual_in), (n_dead,), device=residual_in.device)]
        self.codebooks[level][dead] = pick
        self.ema_count[level][dead] = self.dead_code_threshold
        self.ema_sum[level][dead] = pick * self.dead_code_threshold

    @torch.no_grad()
    def usage(self, codes: torch.Tensor) -> list[dict[str, float]]:
        """Per level: fraction of codes used and perplexity (exp of the code-distribution entropy)."""
        out = []
        for level in range(codes.shape[1]):
            c = codes[:, level]
            c = c[c >= 0]
            counts = torch.bincount(c, minlength=self.codebook_size).float()
            p = counts / counts.sum().clamp(min=1)
            ent = -(p[p > 0] * p[p > 0].log()).sum()
            out.append({"used": float((counts > 0).float().mean()), "perplexity": float(ent.exp())})
        return out


def _check_finite(x: torch.Tensor, where: str) -> None:
    ok = np.isfinite(_np(x)).all() if x.device.type == "cpu" else bool(torch.isfinite(x).all())
    if not ok:
        raise ValueError(f"{where}: non-finite values in input; refusing to quantize (codebooks untouched)")
