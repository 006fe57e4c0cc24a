"""One record per fitted tokenizer: token counts, errors in the dataset's normalization, encode/decode rates."""

from __future__ import annotations

import json
import time
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.tokenizers.data import THROUGHPUT_BATCH, throughput_batch
from omnisat_train.tokenizer.layout import ActionLayout
from omnisat_train.tokenizer.normalize import NormStats

#: Where :func:`measure` appends every record as a JSON line, when set (``__main__`` sets it to
#: ``<out>/tokenizers[_quick].partial.jsonl`` for the run).
PARTIAL: Path | None = None


def _cfg_dict(cfg: Any) -> dict[str, Any]:
    return asdict(cfg) if is_dataclass(cfg) else dict(cfg or {})


def _errors(data: dict, truth: np.ndarray, decoded: np.ndarray) -> dict[str, Any]:
    st: NormStats = data["stats"]
    lay: ActionLayout = data["layout"]
    coded = list(lay.coded_dims)
    en = np.abs(np.asarray(st.normalize(decoded)) - np.asarray(st.normalize(truth)))
    eo = np.abs(decoded - truth)
    return {
        "mae_norm": float(en[..., coded].mean()),
        "mae_orig": float(eo[..., coded].mean()),
        "max_err": float(en[..., coded].max()),
        "group_mae_norm": {g: float(en[..., list(d)].mean()) for g, d in lay.groups.items()},
        "group_mae_orig": {g: float(eo[..., list(d)].mean()) for g, d in lay.groups.items()},
        "group_max_err": {g: float(en[..., list(d)].max()) for g, d in lay.groups.items()},
        "_per_chunk_mae": en[..., coded].mean(axis=(1, 2)),
    }


def measure(
    data: dict, method: str, cfg: Any, tok: Any, fit_s: float, *, omnisat: bool = False
) -> dict[str, Any]:
    test, T = data["test_chunks"], data["T"]
    name = data["name"]
    emb = name if omnisat else None
    # Held-out chunks may lie outside the fitted range: clipped and counted, the same for every method.
    rep = tok.encode_report(test, embodiment=emb)
    ids, clipped = rep.ids, rep.clipped
    decoded = tok.decode(ids, T, embodiment=emb)
    lengths = np.array([len(i) for i in ids])
    dc = len(data["layout"].coded_dims)
    err = _errors(data, test, decoded)
    per_chunk = err.pop("_per_chunk_mae")
    rec: dict[str, Any] = {
        "dataset": name,
        "method": method,
        "config": _cfg_dict(cfg),
        "horizon": T,
        "stride": data["stride"],
        "split": data["split"],
        "vocab_size": int(tok.vocab_size),
        "content_hash": tok.content_hash,
        "tokens_mean": float(lengths.mean()),
        "tokens_p50": float(np.median(lengths)),
        "tokens_p99": float(np.percentile(lengths, 99)),
        "tokens_max": int(lengths.max()),
        "values_per_token": float(T * dc / lengths.mean()),
        "steps_per_token": float(T / lengths.mean()),
        **err,
        "clipped_fraction": float(clipped.mean()),
        "mae_norm_unclipped": float(per_chunk[~clipped].mean()) if (~clipped).any() else None,
        "fit_s": fit_s,
    }
    # Spline methods: the fit floor (no quantization) and the train/test quantization gap.
    sample = data["train_chunks"][:: max(1, len(data["train_chunks"]) // 1000)]
    if method.startswith("BEAST"):
        st, coded = data["stats"], list(data["layout"].coded_dims)
        fit_norm = np.asarray(tok.stats.denormalize(_pad(tok, tok.normalize(test) + tok.fit_error(test))))
        rec["fit_mae_norm"] = float(
            np.abs(np.asarray(st.normalize(fit_norm)) - np.asarray(st.normalize(test)))[..., coded].mean()
        )
        tr_ids = tok.encode(sample, clip=True)
        rec["train_mae_norm"] = _errors(data, sample, tok.decode(tr_ids, T))["mae_norm"]
    if omnisat:
        fit = np.stack(tok.spline_roundtrip(test, emb))
        rec["fit_mae_norm"] = _errors(data, test, fit)["mae_norm"]
        rec["train_mae_norm"] = _errors(data, sample, tok.decode(tok.encode(sample, emb), T, embodiment=emb))[
            "mae_norm"
        ]
        rec["codebook_usage"] = tok.codebook_usage(test, emb)
    if "fit_mae_norm" in rec:
        rec["quant_mae_norm"] = rec["mae_norm"] - rec["fit_mae_norm"]
    rec.update(rates(data, tok, omnisat=omnisat))
    if PARTIAL is not None:  # one JSON line per record as it is made: a long run that dies keeps its results
        with PARTIAL.open("a") as f:
            f.write(json.dumps(rec) + "\n")
    return rec


def rates(data: dict, tok: Any, *, omnisat: bool = False, repeats: int = 3, clip: bool = False) -> dict[str, float]:
    """Encode / decode chunks per second at batch 4096 distinct chunks, encode including BPE; best of ``repeats``
    (the machine is shared), with the median beside it. ``clip``: an OmniSAT encode clips out-of-range windows
    (the baselines always do)."""
    batch, T = throughput_batch(data), data["T"]
    emb = data["name"] if omnisat else None
    enc_s, dec_s = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        bids = tok.encode(batch, embodiment=emb, clip=clip) if omnisat else tok.encode(batch, clip=True)
        t1 = time.perf_counter()
        tok.decode(bids, T, embodiment=emb)
        enc_s.append(t1 - t0)
        dec_s.append(time.perf_counter() - t1)
    return {
        "encode_chunks_per_s": THROUGHPUT_BATCH / min(enc_s),
        "decode_chunks_per_s": THROUGHPUT_BATCH / min(dec_s),
        "encode_chunks_per_s_median": THROUGHPUT_BATCH / float(np.median(enc_s)),
        "decode_chunks_per_s_median": THROUGHPUT_BATCH / float(np.median(dec_s)),
    }


def _pad(tok: Any, x_coded: np.ndarray) -> np.ndarray:
    """Coded dims (normalized) -> full D (ignored dims at 0)."""
    full = np.zeros((*x_coded.shape[:-1], tok.layout.dim), dtype=np.float32)
    full[..., tok.coded] = x_coded
    return full
