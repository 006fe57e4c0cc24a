"""Measuring an OmniSAT tokenizer on chunks: reconstruction error by stage and group, token counts, codebook use.

The fit report (``fit.py``) and the benchmarks call these; they are methods of
:class:`~omnisat_train.tokenizer.omnisat.OmniSATTokenizer` through :class:`OmniSATMetricsMixin`, which runs the
tokenizer's own pipeline (``encode_report``, ``decode``, ``encode_codes``, ``control_points``) and reads its parts.
This module does not import ``omnisat.py`` (which imports it).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from .base import ChunkInput, as_chunk_list


class OmniSATMetricsMixin:
    """``spline_roundtrip``, ``evaluate`` and ``codebook_usage`` of an OmniSAT tokenizer."""

    @torch.no_grad()
    def spline_roundtrip(
        self, chunks: ChunkInput, embodiment: str | None = None, horizon: int | None = None
    ) -> list[np.ndarray]:
        """Fit + evaluate the splines only (no quantization): isolates the consistency-encoding error."""
        emb = self._embodiment(embodiment)
        lay = self.layouts[emb]
        items = as_chunk_list(chunks, lay.dim)
        out: list[np.ndarray] = [None] * len(items)  # type: ignore[list-item]
        for rows, x in self._normalized_batches(items, emb, clip=None)[0]:
            h = horizon or x.shape[1]
            y = torch.zeros(len(x), h, lay.dim, device=x.device)
            for g, ctrl in self.control_points(x, emb).items():
                y[:, :, list(lay.groups[g])] = self.splines[g].evaluate(ctrl, h)
            y = self.stats[emb].denormalize(y.cpu().numpy())
            for r, yy in zip(rows, y, strict=True):
                out[r] = yy.astype(np.float32)
        return out

    def evaluate(self, chunks: ChunkInput, embodiment: str | None = None) -> dict[str, Any]:
        """Reconstruction and length metrics on chunks (same T within the call is not required)."""
        emb = self._embodiment(embodiment)
        lay, st = self.layouts[emb], self.stats[emb]
        items = as_chunk_list(chunks, lay.dim)
        report = self.encode_report(items, emb)  # measurement: out-of-range chunks are clipped and counted
        ids = report.ids
        rec, fit, lengths = [], [], np.array([len(i) for i in ids])
        by_len: dict[int, list[int]] = {}
        for i, c in enumerate(items):
            by_len.setdefault(len(c), []).append(i)
        for t, rows in by_len.items():
            rec.extend(zip(rows, self.decode([ids[r] for r in rows], t, emb), strict=True))
        rec = [r for _, r in sorted(rec, key=lambda p: p[0])]
        fit = self.spline_roundtrip(items, emb)
        x = np.concatenate(items)
        xr, xf = np.concatenate(rec), np.concatenate(fit)
        xn, xrn, xfn = (np.asarray(st.normalize(a)) for a in (x, xr, xf))
        coded = list(lay.coded_dims)
        err_n = np.abs(xrn - xn)[:, coded]
        steps = sum(len(c) for c in items)
        out = {
            "embodiment": emb,
            "chunks": len(items),
            "codes_per_chunk": self.codes_per_chunk(emb),
            "tokens_mean": float(lengths.mean()),
            "tokens_p99": float(np.percentile(lengths, 99)),
            "tokens_max": int(lengths.max()),
            "values_per_token": float(steps * len(coded) / lengths.sum()),
            "steps_per_token": float(steps / lengths.sum()),
            "mae_norm": float(err_n.mean()),
            "mae_orig": float(np.abs(xr - x)[:, coded].mean()),
            "max_err_norm": float(err_n.max()),
            "fit_mae_norm": float(np.abs(xfn - xn)[:, coded].mean()),
            "outside_fraction": float((np.abs(xn[:, coded]) > 1).mean()),
            "clipped_fraction": report.clipped_fraction,
            "group_mae_norm": {g: float(np.abs(xrn - xn)[:, list(d)].mean()) for g, d in lay.groups.items()},
            "group_mae_orig": {g: float(np.abs(xr - x)[:, list(d)].mean()) for g, d in lay.groups.items()},
        }
        out["quant_mae_norm"] = out["mae_norm"] - out["fit_mae_norm"]
        return out

    def codebook_usage(
        self, chunks: ChunkInput, embodiment: str | None = None
    ) -> dict[str, list[dict[str, float]]]:
        """Per group and level: fraction of codes used and perplexity on these chunks."""
        emb = self._embodiment(embodiment)
        codes = self.encode_codes(chunks, emb, clip=True)
        stream = self._streams[emb]
        return {
            g: self.quantizers[g].usage(
                torch.from_numpy(codes[:, stream.index[g]].reshape(-1, self.config.group(g).num_levels))
            )
            for g in self.layouts[emb].groups
        }
