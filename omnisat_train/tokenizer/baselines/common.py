"""What the baseline tokenizers share: fitting data intake, normalization, input checks, decode plumbing, artifacts.

Each baseline is fit for one embodiment. Actions are normalized per DoF with the same statistics as OmniSAT (the
1st/99th percentile of the training steps map to -1/+1, nothing is clipped: see ``tokenizer/normalize.py``), then the
layout's coded dims (``layout.coded_dims``, ignored dims dropped) go to the subclass's ``_encode_norm``. Ignored dims
decode to the dataset's mid-range.

Subclasses implement ``_fit_state`` / ``_encode_norm`` / ``_decode_norm`` and ``vocab_size``; the rest is here.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from safetensors.numpy import save_file

from omnisat_train.atomic import atomic_directory
from omnisat_train.episodes.episode import Episode, chunk_episodes
from omnisat_train.tokenizer.artifacts import TokenizerFileError, malformed, read_json, read_safetensors
from omnisat_train.tokenizer.base import (
    ChunkInput,
    DecodeResult,
    EncodeReport,
    TokenizerInputError,
    as_chunk_batches,
    as_chunk_list,
    as_horizon,
    as_id_batch,
    check_in_range,
    id_lists,
)
from omnisat_train.tokenizer.grammar import PacketGrammar
from omnisat_train.tokenizer.layout import ActionLayout
from omnisat_train.tokenizer.normalize import NormStats, RunningStats

FORMAT_VERSION = 1
CONFIG_FILE = "tokenizer_config.json"
STATE_FILE = "state.safetensors"

FitData = Sequence[Episode] | Sequence[np.ndarray] | np.ndarray


def _fit_inputs(
    data: FitData,
    layout: ActionLayout | None,
    embodiment: str | None,
    chunk_len: int | None,
    stride: int | None,
) -> tuple[list[np.ndarray], ActionLayout, str]:
    """-> (training chunks, layout, embodiment). Episodes are chunked; arrays are validated like encode inputs."""
    items = list(data) if not isinstance(data, np.ndarray) else data
    if isinstance(items, list) and items and all(isinstance(e, Episode) for e in items):
        layouts = {json.dumps(e.layout.to_dict(), sort_keys=True) for e in items}
        names = {e.embodiment for e in items}
        if len(layouts) > 1 or len(names) > 1:
            raise TokenizerInputError(
                f"fit: episodes mix embodiments {sorted(names)} / {len(layouts)} layouts"
            )
        layout = layout or items[0].layout
        embodiment = embodiment or items[0].embodiment
        items = [e.actions for e in items]
        if chunk_len is None:
            raise TokenizerInputError("fit: Episode inputs need chunk_len (the window length to tokenize)")
    if layout is None:
        raise TokenizerInputError(
            "fit: pass the ActionLayout of the data (or Episode objects, which carry one)"
        )
    if isinstance(items, np.ndarray) and items.ndim == 3:
        chunks = as_chunk_list(items, layout.dim, what="fit chunks")
    else:
        eps = as_chunk_list(items, layout.dim, what="fit episodes")
        if chunk_len is None:
            chunks = eps
        else:
            windows, _ = chunk_episodes(eps, chunk_len, stride or max(1, chunk_len // 3))
            chunks = list(windows)
    return chunks, layout, embodiment or "default"


def fixed_length_bins(
    ids: Sequence[Sequence[int]], length: int, num_bins: int, stride: int
) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Relaxed reading of fixed-length bin-id sequences (BEAST, binning): ``[B, length]`` bins, validity, repairs.

    Ids outside ``[0, num_bins)`` are clamped; a short sequence is padded by holding each DoF's last value
    (``stride`` ids back; the mid bin when none was decoded), a long one truncated. Every repair is reported.
    """
    q = np.zeros((len(ids), length), dtype=np.int64)
    valid = np.ones(len(ids), dtype=bool)
    repairs = [""] * len(ids)
    for b, seq in enumerate(ids):
        arr = np.asarray(seq, dtype=np.int64)
        notes = []
        oob = (arr < 0) | (arr >= num_bins)
        if oob.any():
            notes.append(f"{int(oob.sum())} ids outside [0, {num_bins}) clamped")
            arr = np.clip(arr, 0, num_bins - 1)
        if len(arr) != length:
            notes.append(
                f"{len(arr)} ids for {length} expected ({'padded' if len(arr) < length else 'truncated'})"
            )
            full = np.empty(length, dtype=np.int64)
            k = min(len(arr), length)
            full[:k] = arr[:k]
            for j in range(k, length):
                full[j] = full[j - stride] if j >= stride else num_bins // 2
            arr = full
        if notes:
            valid[b] = False
            repairs[b] = "; ".join(notes)
        q[b] = arr
    return q, valid, repairs


class BaselineTokenizer:
    """Base class: one embodiment, normalization stats, and the ``ActionTokenizer`` protocol around the hooks."""

    kind: ClassVar[str] = ""
    config_cls: ClassVar[type]
    state_keys: ClassVar[tuple[str, ...]] = ()
    """Arrays ``state.safetensors`` must hold (checked on load, so a damaged file is named, not a KeyError)."""

    def __init__(
        self,
        config: Any,
        layout: ActionLayout,
        embodiment: str,
        stats: NormStats,
        state: dict[str, np.ndarray],
        extra: dict[str, Any],
    ) -> None:
        if stats.dim != layout.dim:
            raise ValueError(f"normalization stats are for D={stats.dim}, the layout has dim={layout.dim}")
        self.config, self.layout, self.embodiment = config, layout, embodiment
        self.stats, self.state, self.extra = stats, state, extra
        self.coded = np.asarray(layout.coded_dims, dtype=np.int64)
        self._grammars: dict[int, PacketGrammar] = {}
        self._setup()

    # --- hooks ----------------------------------------------------------------------------------------------------
    def _setup(self) -> None:
        """Derived, non-persistent caches (called after construction and load)."""

    @classmethod
    def _fit_state(
        cls, x: np.ndarray, config: Any, layout: ActionLayout
    ) -> tuple[dict[str, np.ndarray], dict]:
        raise NotImplementedError

    def _encode_norm(self, x: np.ndarray) -> tuple[list[list[int]], np.ndarray, list[str]]:
        raise NotImplementedError

    def _decode_norm(
        self, ids: list[list[int]], horizon: int, strict: bool
    ) -> tuple[np.ndarray, np.ndarray, list[str]]:
        raise NotImplementedError

    @property
    def vocab_size(self) -> int:
        raise NotImplementedError

    # --- fit ------------------------------------------------------------------------------------------------------
    @classmethod
    def fit(
        cls,
        data: FitData,
        layout: ActionLayout | None = None,
        config: Any = None,
        *,
        embodiment: str | None = None,
        chunk_len: int | None = 30,
        stride: int | None = None,
    ):
        """Fit on episodes (``Episode`` or ``[T_i, D]`` arrays, cut into ``chunk_len`` windows every ``stride``
        steps, default ``chunk_len // 3``) or on ready chunks (a ``[B, T, D]`` array, or a list with
        ``chunk_len=None``). Normalization stats come from the steps of the given data."""
        config = config if config is not None else cls.config_cls()
        if not isinstance(config, cls.config_cls):
            raise TypeError(
                f"{cls.__name__}.fit: config must be a {cls.config_cls.__name__}, got {type(config).__name__}"
            )
        chunks, layout, embodiment = _fit_inputs(data, layout, embodiment, chunk_len, stride)
        steps = np.concatenate(chunks)
        running = RunningStats(layout.dim, reservoir_size=min(len(steps), 1_000_000))
        running.update(steps)
        stats = running.finalize()
        x = cls._normalized(stats, chunks, layout)
        state, extra = cls._fit_state(x, config, layout)
        return cls(config, layout, embodiment, stats, state, extra)

    @staticmethod
    def _normalized(
        stats: NormStats, chunks: np.ndarray | list[np.ndarray], layout: ActionLayout
    ) -> np.ndarray | list[np.ndarray]:
        """Normalized coded dims: one pass over a ``[B, T, D]`` array (or a list of equal-length chunks, stacked);
        a list of mixed lengths stays a list."""
        coded = list(layout.coded_dims)
        if not isinstance(chunks, np.ndarray) and len({len(c) for c in chunks}) == 1:
            chunks = np.stack(chunks)
        if isinstance(chunks, np.ndarray):
            return np.asarray(stats.normalize(chunks), dtype=np.float32)[:, :, coded]
        return [np.asarray(stats.normalize(c), dtype=np.float32)[:, coded] for c in chunks]

    # --- protocol -------------------------------------------------------------------------------------------------
    @property
    def embodiments(self) -> list[str]:
        return [self.embodiment]

    def packet_grammar(self, embodiment: str | None = None, horizon: int | None = None) -> PacketGrammar:
        """Which ids may come next at each position of a ``horizon``-step packet (constrained generation)."""
        self._check_embodiment(embodiment)
        horizon = as_horizon(horizon, f"{type(self).__name__}.packet_grammar needs the horizon")
        if horizon not in self._grammars:
            self._grammars[horizon] = self._grammar(horizon)
        return self._grammars[horizon]

    def _grammar(self, horizon: int) -> PacketGrammar:
        raise NotImplementedError(f"{type(self).__name__} has no packet grammar")

    def _check_embodiment(self, embodiment: str | None) -> None:
        if embodiment is not None and embodiment != self.embodiment:
            raise TokenizerInputError(
                f"unknown embodiment {embodiment!r}; this tokenizer knows {self.embodiments}"
            )

    def normalize(self, chunks: ChunkInput) -> np.ndarray | list[np.ndarray]:
        """Validated chunks -> normalized coded dims ``[B, T, Dc]`` (a list when lengths differ)."""
        batches = as_chunk_batches(chunks, self.layout.dim)  # one vectorized check for a [B, T, D] array
        if len(batches) == 1:
            return self._normalized(self.stats, batches[0][1], self.layout)
        items: list[np.ndarray] = [np.empty(0)] * sum(len(rows) for rows, _ in batches)
        for rows, x in batches:  # back to the caller's order
            for i, c in zip(rows, x, strict=True):
                items[i] = c
        return self._normalized(self.stats, items, self.layout)

    def encode_report(self, chunks: ChunkInput, embodiment: str | None = None) -> EncodeReport:
        """Encode, clipping out-of-range values, and say which chunks were clipped (for benchmarks and audits)."""
        self._check_embodiment(embodiment)
        x = self.normalize(chunks)
        if isinstance(x, list):
            parts = [self._encode_norm(c[None]) for c in x]
            ids = [p[0][0] for p in parts]
            clipped = np.array([p[1][0] for p in parts])
            reasons = [p[2][0] for p in parts]
        else:
            ids, clipped, reasons = self._encode_norm(x)
        return EncodeReport(ids=ids, clipped=np.asarray(clipped, dtype=bool), reasons=reasons)

    def encode(
        self, chunks: ChunkInput, embodiment: str | None = None, *, clip: bool = False
    ) -> list[list[int]]:
        """``[B, T, D]`` (or a list of ``[T, D]``) in original units -> token ids per chunk.

        A chunk the tokenizer cannot represent (values beyond the fitted range) raises, naming the chunk; with
        ``clip=True`` it is clipped to the range instead (see :meth:`encode_report` to know which).
        """
        rep = self.encode_report(chunks, embodiment)
        check_in_range(rep.clipped, rep.reasons, clip=clip)
        return rep.ids

    def decode(
        self, ids: Sequence[Sequence[int]], horizon: int, embodiment: str | None = None, strict: bool = True
    ) -> np.ndarray | DecodeResult:
        """Token ids -> ``[B, horizon, D]`` float32 actions in original units.

        ``strict=True`` raises ValueError on any malformed sequence (wrong length, id out of range). ``strict=False``
        repairs what it can (drops out-of-range ids, pads / truncates to the expected length, lerobot-style) and
        returns a :class:`DecodeResult` whose ``valid`` / ``repairs`` say which chunks were repaired.
        """
        self._check_embodiment(embodiment)
        horizon = as_horizon(horizon)
        seqs = id_lists(*as_id_batch(ids))
        x, valid, repairs = self._decode_norm(seqs, horizon, strict)
        if strict and not valid.all():
            i = int(np.flatnonzero(~valid)[0])
            raise ValueError(f"decode: ids[{i}] is malformed: {repairs[i]} (pass strict=False to repair)")
        full = np.zeros((len(seqs), horizon, self.layout.dim), dtype=np.float32)
        full[..., self.coded] = x
        actions = np.asarray(self.stats.denormalize(full), dtype=np.float32)
        if strict:
            return actions
        return DecodeResult(actions=actions, valid=valid, repairs=repairs)

    # --- artifacts ------------------------------------------------------------------------------------------------
    def _config_json(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "format_version": FORMAT_VERSION,
            "config": dataclasses.asdict(self.config),
            "layout": self.layout.to_dict(),
            "embodiment": self.embodiment,
            "norm_stats": self.stats.to_dict(),
            "extra": self.extra,
        }

    @property
    def content_hash(self) -> str:
        """sha256 (16 hex) of everything that maps actions to ids: config, layout, stats, fitted state."""
        h = hashlib.sha256(json.dumps(self._config_json(), sort_keys=True).encode())
        for k in sorted(self.state):
            a = np.ascontiguousarray(self.state[k])
            h.update(f"{k}:{a.dtype.str}:{a.shape}".encode())
            h.update(a.tobytes())
        return h.hexdigest()[:16]

    def save_pretrained(self, path: str | os.PathLike) -> None:
        """Write ``tokenizer_config.json`` + ``state.safetensors`` atomically (temp dir, then rename)."""
        path = Path(path)
        with atomic_directory(path) as tmp:
            cfg = {**self._config_json(), "content_hash": self.content_hash}
            (tmp / CONFIG_FILE).write_text(json.dumps(cfg, indent=1))
            save_file({k: np.ascontiguousarray(v) for k, v in self.state.items()}, str(tmp / STATE_FILE))
            from omnisat_train.tokenizer.model_card import write_tokenizer_card

            write_tokenizer_card(self, tmp)  # README.md: the model card (descriptive, not hashed)

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike):
        """Load a directory written by :meth:`save_pretrained`; a missing, corrupt or malformed file is named
        (``FileNotFoundError`` / :class:`~omnisat_train.tokenizer.artifacts.TokenizerFileError`)."""
        path = Path(path)
        cfg_path, state_path = path / CONFIG_FILE, path / STATE_FILE
        if not cfg_path.is_file():
            raise FileNotFoundError(f"{path}: no {CONFIG_FILE} (not a saved {cls.kind} tokenizer)")
        cfg = read_json(cfg_path)
        if cfg.get("kind") != cls.kind:
            raise ValueError(f"{cfg_path}: a {cfg.get('kind')!r} tokenizer, not {cls.kind!r}")
        if cfg.get("format_version") != FORMAT_VERSION:
            raise ValueError(
                f"{cfg_path}: format_version {cfg.get('format_version')} (this code reads {FORMAT_VERSION})"
            )
        state = read_safetensors(state_path, "np")
        missing = [k for k in cls.state_keys if k not in state]
        if missing:
            raise TokenizerFileError(f"{state_path}: lacks the arrays {missing}")
        with malformed(cfg_path, f"{cls.kind} tokenizer config"):
            tok = cls(
                cls.config_cls(**cfg["config"]),
                ActionLayout.from_dict(cfg["layout"]),
                cfg["embodiment"],
                NormStats.from_dict(cfg["norm_stats"]),
                state,
                cfg["extra"],
            )
        if tok.content_hash != cfg.get("content_hash"):
            raise ValueError(f"{path}: content hash mismatch (files modified or corrupt)")
        return tok

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.config}, embodiment={self.embodiment!r}, vocab_size={self.vocab_size})"
