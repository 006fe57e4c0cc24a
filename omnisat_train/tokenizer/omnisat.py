"""The OmniSAT action tokenizer: normalize -> B-spline control points -> part-group quantizer -> BPE.

The quantizer of a group is the paper's residual VQ (``rvq.py``) or, with ``GroupConfig.scalar_step``, a KLT of the
control points with uniform scalar quantization (``klt.py``), the BPE then coding its symbols at a variable rate.

>>> tok = OmniSATTokenizer.fit(episodes, ActionLayout.single_arm(7), OmniSATConfig(), embodiment="panda")
>>> ids = tok.encode(chunks, embodiment="panda")           # list[list[int]], ids in [0, tok.vocab_size)
>>> actions = tok.decode(ids, horizon=30, embodiment="panda")   # [B, 30, 7] in original units
>>> tok.save_pretrained("omnisat-panda"); OmniSATTokenizer.from_pretrained("omnisat-panda")

Encode accepts values up to ``config.encode_margin`` normalized units beyond the robust range [-1, 1] (or within the
fitted min/max, whichever is wider); a chunk beyond raises naming chunk, step, DoF and value, or with ``clip=True``
is clipped there and reported (:meth:`OmniSATTokenizer.encode_report`), the contract the baselines follow too.

This module builds the tokenizer and runs its pipeline (encode / decode). The rest lives next to it: the layout of
a chunk's code stream and reading decoded symbols back into codes in ``stream.py``; fitting in ``fit.py``;
measurement (``evaluate``, ``spline_roundtrip``, ``codebook_usage``) in ``omnisat_metrics.py``; the saved
directory, the content hash and ``inspect`` in ``omnisat_files.py``.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
import torch
from torch import nn

from .base import (
    ChunkInput,
    DecodeResult,
    EncodeReport,
    as_chunk_batches,
    as_horizon,
    as_id_batch,
    check_in_range,
    range_violations,
)
from .bpe import CodeBPE
from .bspline import BSpline
from .config import OmniSATConfig
from .fit import EmbodimentData, fit_tokenizer
from .grammar import PacketGrammar
from .klt import ScalarKLT
from .layout import ActionLayout
from .normalize import NormStats
from .omnisat_files import OmniSATFilesMixin
from .omnisat_metrics import OmniSATMetricsMixin
from .place_coder import PlaceDictionary
from .rvq import ResidualVQ
from .stream import CodeStream, symbol_offsets
from .threads import one_blas_thread

#: Rows per BPE call of a large encode (:meth:`OmniSATTokenizer._encode_ids`): 4 parts of the 4096-chunk throughput
#: batch measured best; much smaller parts pay the per-call cost of ``tokenizers``.
ENCODE_PART_ROWS = 1024


class ResidualMLP(nn.Module):
    """``x + f(x)`` with the last layer zero-initialized, so training starts from the identity."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))
        nn.init.zeros_(self.net[2].weight)
        nn.init.zeros_(self.net[2].bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.net(x)


class OmniSATTokenizer(OmniSATMetricsMixin, OmniSATFilesMixin):
    """Encode action chunks of any length to compact token ids and back. See the module docstring."""

    def __init__(
        self,
        config: OmniSATConfig,
        layouts: dict[str, ActionLayout],
        stats: dict[str, NormStats],
        bpe: CodeBPE | None = None,
        fit_report: dict[str, Any] | None = None,
    ) -> None:
        if set(layouts) != set(stats):
            raise ValueError(
                f"layouts {sorted(layouts)} and norm stats {sorted(stats)} name different embodiments"
            )
        for name, lay in layouts.items():
            if stats[name].dim != lay.dim:
                raise ValueError(
                    f"embodiment {name!r}: layout has D={lay.dim}, norm stats D={stats[name].dim}"
                )
        self.config = config
        self.layouts = dict(layouts)
        self.stats = dict(stats)
        self.group_names = sorted({g for lay in layouts.values() for g in lay.groups}, key=_group_sort_key)
        self.splines = {}
        quantizers, encoders, decoders = {}, {}, {}
        for g in self.group_names:
            gc = config.group(g)
            self.splines[g] = BSpline(
                gc.num_ctrl, gc.degree, config.ridge, resample_short=config.resample_short,
                smooth_short=config.short_fit == "curvature", knots=config.knots,
            )  # fmt: skip
            quantizers[g] = (
                ScalarKLT(gc.num_ctrl, gc.codebook_size, gc.scalar_step, rounding=gc.scalar_rounding, metric=(
                    self.splines[g].gram(config.chunk_len) if gc.klt_space == "trajectory" else None))
                if gc.scalar_step is not None
                else ResidualVQ(
                    gc.num_ctrl,
                    gc.codebook_size,
                    gc.num_levels,
                    decay=config.ema_decay,
                    dead_code_threshold=config.dead_code_threshold,
                    layer_dropout=config.layer_dropout,
                    residual_tol=config.residual_tol,
                )
            )
            make = (
                (lambda n: ResidualMLP(n, config.encoder_hidden))
                if config.encoder == "mlp"
                else (lambda n: nn.Identity())
            )
            encoders[g], decoders[g] = make(gc.num_ctrl), make(gc.num_ctrl)
        self.quantizers = nn.ModuleDict(quantizers)
        self.encoders = nn.ModuleDict(encoders)
        self.decoders = nn.ModuleDict(decoders)
        self.modules = nn.ModuleDict(
            {"quantizers": self.quantizers, "encoders": self.encoders, "decoders": self.decoders}
        )
        self.modules.eval()
        # Base-symbol alphabet: per group (shared by levels) or per (group, level).
        self._offsets, self.alphabet_size = symbol_offsets(self.group_names, config)
        self._streams = {name: CodeStream(lay, config, self._offsets, self.alphabet_size) for name, lay in layouts.items()}
        self.bpe = bpe
        #: With ``config.coder == "place"``: each embodiment's place dictionary, instead of the BPE.
        self.place: dict[str, PlaceDictionary] | None = None
        self.fit_report = fit_report or {}
        self._hash: str | None = None
        self._grammars: dict[str, PacketGrammar] = {}
        self._limits: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    # -- basic properties -----------------------------------------------------------------------------------
    def symbol_offset(self, group: str, level: int) -> int:
        return self._offsets[(group, level)]

    @property
    def embodiments(self) -> list[str]:
        return sorted(self.layouts)

    @property
    def vocab_size(self) -> int:
        self._require_bpe()
        return self.bpe.vocab_size if self.place is None else int(self.config.bpe_vocab_size)

    def codes_per_chunk(self, embodiment: str | None = None) -> int:
        """Base symbols (RVQ codes) per chunk before BPE: coded DoFs × levels."""
        return self._streams[self._embodiment(embodiment)].length

    def packet_grammar(self, embodiment: str | None = None, horizon: int | None = None) -> PacketGrammar:
        """Which ids may come next at each position of a packet (constrained generation, see
        :mod:`~omnisat_train.tokenizer.grammar`). The code stream does not depend on the horizon."""
        self._require_bpe()
        emb = self._embodiment(embodiment)
        if emb not in self._grammars and self.place is not None:
            self._grammars[emb] = self.place[emb].grammar()
        if emb not in self._grammars:
            stream, bpe = self._streams[emb], self.bpe
            starts, lengths = bpe.token_starts, bpe.token_lengths
            symbols = [bpe.token_symbols[a : a + n] for a, n in zip(starts, lengths, strict=True)]
            self._grammars[emb] = PacketGrammar.from_tokens(
                symbols, stream.lo, stream.hi, end_of_run=stream.eod, run_end=stream.run_end
            )
        return self._grammars[emb]

    def layout(self, embodiment: str | None = None) -> ActionLayout:
        return self.layouts[self._embodiment(embodiment)]

    def _embodiment(self, embodiment: str | None) -> str:
        if embodiment is None:
            if len(self.layouts) != 1:
                raise ValueError(
                    f"this tokenizer knows several embodiments {self.embodiments}; pass embodiment="
                )
            return next(iter(self.layouts))
        if embodiment not in self.layouts:
            raise ValueError(f"unknown embodiment {embodiment!r}; this tokenizer knows {self.embodiments}")
        return embodiment

    def _require_bpe(self) -> None:
        if self.bpe is None and self.place is None:
            raise RuntimeError("this tokenizer has no BPE model yet (fit() trains it)")

    def _coder_encode(self, emb: str, codes: np.ndarray) -> list[list[int]]:
        """Stream-ordered codes -> ids: the BPE over the symbols, or the place coder over symbols and places."""
        stream = self._streams[emb]
        if self.place is not None:
            return self.place[emb].encode(*stream.symbols_and_places(codes))
        return self.bpe.encode(stream.symbols(codes))

    def to(self, device: str | torch.device) -> OmniSATTokenizer:
        self.modules.to(device)
        return self

    @property
    def device(self) -> torch.device:
        return next(self.modules.buffers()).device

    # -- the pipeline, stage by stage -----------------------------------------------------------------------
    def encodable_range(self, embodiment: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Per DoF, the normalized values encode accepts: ``[-1 - m, 1 + m]`` (``m = config.encode_margin``),
        widened to the fitted min/max where those lie further out; ignored dims are unbounded. ``[D]`` each."""
        emb = self._embodiment(embodiment)
        if emb not in self._limits:
            st, lay, m = self.stats[emb], self.layouts[emb], self.config.encode_margin
            # float32 like the chunks, so a training extreme normalizes to exactly its limit.
            lo = np.minimum(-1.0 - m, st.normalize(st.min.astype(np.float32)))
            hi = np.maximum(1.0 + m, st.normalize(st.max.astype(np.float32)))
            free = np.ones(lay.dim, dtype=bool)
            free[list(lay.coded_dims)] = False
            self._limits[emb] = (
                np.where(free, -np.inf, lo).astype(np.float32),
                np.where(free, np.inf, hi).astype(np.float32),
            )
        return self._limits[emb]

    def _normalized_batches(
        self, chunks: ChunkInput, embodiment: str, clip: bool | None = False
    ) -> tuple[list[tuple[np.ndarray, torch.Tensor]], np.ndarray, list[str]]:
        """Validate, normalize, range-check and group chunks by length: ([(row indices, [b, T, D] tensor)], [B]
        out of range, reasons). Out-of-range chunks raise (``clip=False``), are clipped (``True``) or left as they
        are (``None``: measurement only)."""
        lay, st = self.layouts[embodiment], self.stats[embodiment]
        lo, hi = self.encodable_range(embodiment)
        batches = as_chunk_batches(chunks, lay.dim)
        n = sum(len(rows) for rows, _ in batches)
        clipped, reasons = np.zeros(n, dtype=bool), [""] * n
        out = []
        for rows, x in batches:
            xn = st.normalize(x)
            bad, why = range_violations(
                xn,
                lo,
                hi,
                what="normalized values",
                locate=lambda b, i, x=x: (
                    f"step {i[0]}, dof {i[1]} = {float(x[b][i]):.4g} in original units, normalized"
                ),
            )
            if bad.any():
                clipped[rows] = bad
                for r in np.flatnonzero(bad):
                    reasons[rows[r]] = why[r]
                if clip:
                    xn = np.clip(xn, lo, hi)
            out.append((rows, torch.from_numpy(xn).to(self.device)))
        if clip is not None:
            check_in_range(clipped, reasons, clip=clip)
        return out, clipped, reasons

    def control_points(self, x_norm: torch.Tensor, embodiment: str) -> dict[str, torch.Tensor]:
        """Normalized ``[B, T, D]`` -> per group ``[B, |g|, N]`` control points (the consistency encoding)."""
        lay = self.layouts[embodiment]
        return {g: self.splines[g].fit(_take_dims(x_norm, dims)) for g, dims in lay.groups.items()}

    @torch.no_grad()
    def _codes(self, x_norm: torch.Tensor, embodiment: str) -> np.ndarray:
        """Normalized ``[B, T, D]`` -> stream-ordered codes ``[B, S]`` (group-local code indices)."""
        stream = self._streams[embodiment]
        out = np.zeros((len(x_norm), stream.length), dtype=np.int64)
        for g, ctrl in self.control_points(x_norm, embodiment).items():
            b, n_dof, n_ctrl = ctrl.shape
            z = self.encoders[g](ctrl.reshape(b * n_dof, n_ctrl))
            codes = self.quantizers[g].encode(z).reshape(b, n_dof, -1).cpu().numpy()
            if stream.span[g] is not None:  # DoF-major: the group's codes are one slice of the stream
                out[:, stream.span[g]] = codes.reshape(b, -1)
            else:
                out[np.arange(b)[:, None, None], stream.index[g][None]] = codes
        return out

    @torch.no_grad()
    def _reconstruct(self, codes: np.ndarray, embodiment: str, horizon: int) -> torch.Tensor:
        """Stream-ordered codes ``[B, S]`` (-1 = missing) -> normalized ``[B, horizon, D]``."""
        lay, stream = self.layouts[embodiment], self._streams[embodiment]
        b = len(codes)
        if self.device.type == "cpu" and self.config.encoder == "identity":
            # numpy end to end on CPU: the torch gather / sum / einsum kernels between numpy steps took ~70% of the
            # decode on the loaded 2-core machine.
            xn = np.zeros((b, horizon, lay.dim), dtype=np.float32)
            for g, dims in lay.groups.items():
                # A DoF-major group's codes are one slice of the stream: a copy in C order, 10x faster than the
                # fancy-index gather (whose result numpy lays out in column order).
                span = stream.span[g]
                c = (codes[:, span] if span is not None else codes[:, stream.index[g]]).reshape(b * len(dims), -1)
                traj = self._decode_group_np(g, c, horizon).reshape(b, len(dims), -1)
                xn[:, :, list(dims)] = traj.transpose(0, 2, 1)
            return torch.from_numpy(xn)
        x = torch.zeros(b, horizon, lay.dim, device=self.device)
        for g, dims in lay.groups.items():
            # The gather in numpy and a slice assignment where the dims are a range: torch indexing kernels between
            # the numpy steps cost more than the decode itself on the loaded CPU (see _take_dims).
            c = torch.from_numpy(np.ascontiguousarray(codes[:, stream.index[g]])).to(self.device)  # [B, |g|, L]
            z = self.quantizers[g].decode(c.reshape(b * len(dims), -1))
            ctrl = self.decoders[g](z).reshape(b, len(dims), -1)
            lo, hi = dims[0], dims[-1] + 1
            where = slice(lo, hi) if list(dims) == list(range(lo, hi)) else list(dims)
            x[:, :, where] = self.splines[g].evaluate(ctrl, horizon)
        return x

    def _decode_group_np(self, g: str, c: np.ndarray, horizon: int) -> np.ndarray:
        """One group's codes ``[M, L]`` (-1 = missing) -> its DoFs' normalized trajectories ``[M, horizon]``. A KLT
        group folds its synthesis and the spline basis into one product (:meth:`ScalarKLT.decode_np` with ``then``)."""
        q, spline = self.quantizers[g], self.splines[g]
        if isinstance(q, ScalarKLT):
            return q.decode_np(c, then=spline.basis_np(horizon).T)
        return spline.evaluate_np(q.decode_np(c)[:, None], horizon)[:, :, 0]  # via [M, 1, N] control points

    # -- public encode / decode -----------------------------------------------------------------------------
    @one_blas_thread()
    def _encode_codes(
        self, chunks: ChunkInput, emb: str, clip: bool
    ) -> tuple[np.ndarray, np.ndarray, list[str]]:
        parts, clipped, reasons = self._normalized_batches(chunks, emb, clip)
        out = np.zeros((len(clipped), self._streams[emb].length), dtype=np.int64)
        for rows, x in parts:
            out[rows] = self._codes(x, emb)
        return out, clipped, reasons

    def encode_codes(
        self, chunks: ChunkInput, embodiment: str | None = None, *, clip: bool = False
    ) -> np.ndarray:
        """Chunks -> RVQ codes before BPE, ``[B, S]`` in stream order (group-local indices). Range: as encode."""
        return self._encode_codes(chunks, self._embodiment(embodiment), clip)[0]

    def codes_to_symbols(self, codes: np.ndarray, embodiment: str | None = None) -> np.ndarray:
        """Stream-ordered codes -> the BPE's base symbols ``[B, S]`` (with ``end_of_dof``: -1 after a row's end)."""
        return self._streams[self._embodiment(embodiment)].symbols(codes)

    def encode_report(self, chunks: ChunkInput, embodiment: str | None = None) -> EncodeReport:
        """Encode, clipping out-of-range values, and say which chunks were clipped (benchmarks, audits)."""
        self._require_bpe()
        return EncodeReport(*self._encode_ids(chunks, self._embodiment(embodiment), clip=True))

    def encode(
        self, chunks: ChunkInput, embodiment: str | None = None, *, clip: bool = False
    ) -> list[list[int]]:
        """Chunks ``[B, T, D]`` (or a list of ``[T_i, D]``, any T >= 2) in original units -> token ids per chunk.

        A chunk with a value beyond :meth:`encodable_range` raises :class:`TokenizerInputError` naming the chunk,
        step, DoF and value; ``clip=True`` clips it to the range instead (:meth:`encode_report` says which).
        """
        self._require_bpe()
        return self._encode_ids(chunks, self._embodiment(embodiment), clip)[0]

    @one_blas_thread()
    def _encode_ids(self, chunks: ChunkInput, emb: str, clip: bool) -> tuple[list[list[int]], np.ndarray, list[str]]:
        """Ids per chunk, which were out of range, why. A large batch goes in parts of ``ENCODE_PART_ROWS``: while
        the HF ``tokenizers`` BPE spells one part (in Rust, without the GIL) this thread computes the next part's
        codes, so the two halves of an encode overlap instead of taking turns (+10-20% chunks/s on 2 cores). The ids
        are the same: a chunk's codes do not depend on the rest of its batch (``_fit_np``), nor its BPE."""
        parts, clipped, reasons = self._normalized_batches(chunks, emb, clip)
        stream, step = self._streams[emb], ENCODE_PART_ROWS
        pieces = [(rows[i : i + step], x[i : i + step]) for rows, x in parts for i in range(0, len(rows), step)]
        if len(pieces) == 1:
            spelled = [self._coder_encode(emb, self._codes(pieces[0][1], emb))]
        elif self.place is not None:  # numpy under the GIL: nothing to overlap
            spelled = [self._coder_encode(emb, self._codes(x, emb)) for _, x in pieces]
        else:
            with ThreadPoolExecutor(1, thread_name_prefix="omnisat-bpe") as pool:
                futures = [pool.submit(self.bpe.encode, stream.symbols(self._codes(x, emb))) for _, x in pieces]
                spelled = [f.result() for f in futures]
        ids: list[list[int]] = [[] for _ in range(len(clipped))]
        for (rows, _), part in zip(pieces, spelled, strict=True):
            for r, row_ids in zip(rows.tolist(), part, strict=True):
                ids[r] = row_ids
        return ids, clipped, reasons

    @one_blas_thread()
    def decode(
        self,
        ids: Sequence[Sequence[int]],
        horizon: int,
        embodiment: str | None = None,
        strict: bool = True,
    ) -> np.ndarray | DecodeResult:
        """Token ids per chunk -> ``[B, horizon, D]`` actions in original units.

        Ids must be integers (a list of sequences or a 2-D integer array) and ``horizon`` a positive int: anything
        else raises :class:`TokenizerInputError` in both modes. ``strict=True`` raises ``ValueError`` on any
        malformed sequence (out-of-range id, wrong code count, a code in the wrong position). ``strict=False``
        returns a :class:`DecodeResult`: missing codes decode coarsely (their levels contribute nothing), extra
        codes are dropped, and each repaired chunk is flagged.
        """
        self._require_bpe()
        emb = self._embodiment(embodiment)
        horizon = as_horizon(horizon)
        flat, lengths = as_id_batch(ids)
        coder = self.bpe if self.place is None else self.place[emb]
        codes, repairs = self._streams[emb].to_codes(*coder.decode_arrays(flat, lengths))
        if strict and any(repairs):
            i = next(i for i, r in enumerate(repairs) if r)
            raise ValueError(
                f"decode: chunk {i} is malformed: {repairs[i]} (use strict=False for a repaired decode)"
            )
        x = self._reconstruct(codes, emb, horizon)
        actions = self.stats[emb].denormalize(x.cpu().numpy()).astype(np.float32)
        if strict:
            return actions
        return DecodeResult(actions=actions, valid=np.array([not r for r in repairs]), repairs=repairs)

    # -- fitting (implementation in fit.py) -----------------------------------------------------------------
    @classmethod
    def fit(
        cls,
        episodes: Iterable[np.ndarray] | Sequence[EmbodimentData],
        layout: ActionLayout | None = None,
        config: OmniSATConfig | None = None,
        embodiment: str = "default",
        progress: bool = True,
    ) -> OmniSATTokenizer:
        """Fit on one dataset (``episodes`` + ``layout``) or on several (a list of :class:`EmbodimentData`).

        Several datasets learn shared group codebooks (one token space), each with its own normalization.
        """
        if layout is not None:
            datasets = [EmbodimentData(embodiment, episodes, layout)]
        else:
            datasets = list(episodes)
            if not datasets or not all(isinstance(d, EmbodimentData) for d in datasets):
                raise ValueError("fit: pass episodes with a layout, or a non-empty list of EmbodimentData")
        return fit_tokenizer(datasets, config or OmniSATConfig(), cls, progress=progress)


def _take_dims(x: torch.Tensor, dims: Sequence[int]) -> torch.Tensor:
    """``x[:, :, dims]`` as a view when the dims are a range; on CPU never a torch kernel.

    A torch indexing op between the numpy BLAS calls of the CPU encode left torch's OpenMP workers spinning on
    the cores OpenBLAS wanted: the spline fit measured 20 ms instead of 1.5 ms for 4096 chunks.
    """
    lo, hi = dims[0], dims[-1] + 1
    if list(dims) == list(range(lo, hi)):
        return x[:, :, lo:hi]
    if x.device.type == "cpu":
        return torch.from_numpy(x.numpy()[:, :, list(dims)])
    return x[:, :, list(dims)]


def _group_sort_key(name: str) -> tuple[int, str]:
    order = {"position": 0, "rotation": 1, "gripper": 2}
    return (order.get(name, 3), name)
