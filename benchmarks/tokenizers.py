"""Tokenizer benchmark (issue 3): OmniSAT vs FAST, BEAST and per-value binning on the dev datasets.

    .venv/bin/python -m benchmarks.tokenizers --quick          # CI-sized, < 5 min on 2 cores
    .venv/bin/python -m benchmarks.tokenizers                  # full sweeps (long: OmniSAT fits dominate)
    .venv/bin/python -m benchmarks.tokenizers --root PATH      # dev data (default: ../shared/data, else tests/data)

(Run it as a module from the repo root: run as a script, this file's folder comes first on the import path and
``tokenizers.py`` would shadow the Hugging Face ``tokenizers`` package.)

Per dataset: split by source episode (90/10, at least one test source; both arms of a handover demo together),
chunks of ``T`` steps at the dataset's rate with a stated stride, every method fit on the train split only and
measured on the test chunks. All MAEs are in ONE normalization per dataset (train-split 1st/99th percentiles -> +-1,
not clipped), so methods with different internal stats compare on the same scale. Writes
``benchmarks/results/tokenizers.json`` (list of records), ``tokenizers.md`` (a table per dataset) and
``tokenizers_<dataset>.png`` (Pareto: values per token vs MAE, log-log, every point labelled).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import os
import sys
import time
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Any

if __name__ == "__main__" and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.exit(
        "run this benchmark as `python -m benchmarks.tokenizers` from the repository root (see the docstring)"
    )

import numpy as np

from omnisat_train.baselines import BEASTConfig, BEASTTokenizer, BinningTokenizer, FASTConfig, FASTTokenizer
from omnisat_train.baselines.synthetic import synthetic_split
from omnisat_train.episodes import Episode, chunk_episodes, load_dev_dataset
from omnisat_train.tokenizer.layout import ActionLayout
from omnisat_train.tokenizer.normalize import NormStats, RunningStats

RESULTS = Path(__file__).resolve().parent / "results"
THROUGHPUT_BATCH = 4096
#: Where :func:`measure` appends every record as a JSON line (``<out>/tokenizers[_quick].partial.jsonl``).
PARTIAL: Path | None = None
#: The reference FAST processor on the synthetic set (peer-tokenizers.md §4): scale 10, vocab 2048.
REFERENCE_FAST = {"tokens_mean": 19.5, "mae_norm": 1.03e-2}

DATASETS: dict[str, dict[str, Any]] = {
    # name: registry sources pooled as one embodiment, chunk length T (steps), stride (steps)
    "robosuite": {"sources": ["robosuite_panda", "robosuite_handover"], "T": 30, "stride": 10},
    "puma": {"sources": ["puma_abb", "puma_kinova"], "T": 30, "stride": 10},
    "myodm_wrist": {"sources": ["myodm_wrist"], "T": 30, "stride": 10},
    "bridge": {"sources": ["bridge"], "T": 10, "stride": 2},  # smoke check only: 10-step episodes
}


# ---------------------------------------------------------------------------------------------------------------
# Data


def source_key(ep: Episode) -> str:
    """Episodes cut from one recording (two arms, gap segments) share a key and land on the same side of the split."""
    return ep.episode_id.split("/arm")[0].split("/seg")[0]


def load_split(name: str, root: Path, seed: int = 0, horizon: int | None = None) -> dict[str, Any]:
    """Split by source (10%, at least 2 sources held out), chunk at ``horizon`` (default: the dataset's T)."""
    spec = DATASETS[name]
    eps: list[Episode] = []
    for src in spec["sources"]:
        eps += [e.with_(embodiment=name) for e in load_dev_dataset(src, root)]
    layouts = {json.dumps(e.layout.to_dict(), sort_keys=True) for e in eps}
    assert len(layouts) == 1, f"{name}: sources with different layouts"
    keys = sorted({source_key(e) for e in eps})
    rng = np.random.default_rng(seed)
    # 10% of sources, but at least 2: one held-out robosuite source is 2-4% of its chunks and one task only.
    n_test = max(2, round(0.1 * len(keys)))
    test_keys = set(rng.permutation(keys)[:n_test].tolist())
    train = [e for e in eps if source_key(e) not in test_keys]
    test = [e for e in eps if source_key(e) in test_keys]
    T, stride = horizon or spec["T"], spec["stride"]
    train_chunks, _ = chunk_episodes(train, T, stride)
    test_chunks, _ = chunk_episodes(test, T, stride)
    rs = RunningStats(eps[0].layout.dim, reservoir_size=len(train_chunks) * T)
    rs.update(train_chunks.reshape(-1, eps[0].layout.dim))
    return {
        "name": name,
        "train": train,
        "train_chunks": train_chunks,
        "test_chunks": test_chunks,
        "layout": eps[0].layout,
        "stats": rs.finalize(),
        "T": T,
        "stride": stride,
        "split": f"{len(keys) - n_test}/{n_test} sources ({len(train)}/{len(test)} streams), "
        f"{len(train_chunks)}/{len(test_chunks)} chunks, T={T} at {eps[0].fps:g} Hz, stride {stride}",
    }


def throughput_batch(data: dict) -> np.ndarray:
    """``THROUGHPUT_BATCH`` distinct T-step windows of the train episodes (stride 1, a fixed random pick; tiled
    only when a dataset has fewer windows). Tiling the few test chunks would time the BPE's word cache, not BPE."""
    if "_throughput_batch" not in data:
        windows, _ = chunk_episodes(data["train"], data["T"], 1)
        rng = np.random.default_rng(0)
        pick = rng.permutation(len(windows))[:THROUGHPUT_BATCH]
        data["_throughput_batch"] = np.resize(windows[pick], (THROUGHPUT_BATCH, *windows.shape[1:]))
    return data["_throughput_batch"]


# ---------------------------------------------------------------------------------------------------------------
# Measurement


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
    if omnisat:
        ids = tok.encode(test, embodiment=emb)
        clipped = np.zeros(len(test), dtype=bool)
    else:
        rep = tok.encode_report(test)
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
    # Throughput at batch 4096 distinct chunks, encode includes BPE; best of 3 (the machine is shared).
    batch = throughput_batch(data)
    enc_s, dec_s = [], []
    for _ in range(3):
        t0 = time.perf_counter()
        bids = tok.encode(batch, embodiment=emb) if omnisat else tok.encode(batch, clip=True)
        t1 = time.perf_counter()
        tok.decode(bids, T, embodiment=emb)
        enc_s.append(t1 - t0)
        dec_s.append(time.perf_counter() - t1)
    rec["encode_chunks_per_s"] = THROUGHPUT_BATCH / min(enc_s)
    rec["decode_chunks_per_s"] = THROUGHPUT_BATCH / min(dec_s)
    if PARTIAL is not None:  # one JSON line per record as it is made: a long run that dies keeps its results
        with PARTIAL.open("a") as f:
            f.write(json.dumps(rec) + "\n")
    return rec


def _pad(tok: Any, x_coded: np.ndarray) -> np.ndarray:
    """Coded dims (normalized) -> full D (ignored dims at 0)."""
    full = np.zeros((*x_coded.shape[:-1], tok.layout.dim), dtype=np.float32)
    full[..., tok.coded] = x_coded
    return full


# ---------------------------------------------------------------------------------------------------------------
# Method grids


def baseline_grid(quick: bool, T: int) -> list[tuple[str, type, Any]]:
    # Scales 2 and 3 reach the coarse errors (3e-2 and above) where spline+VQ tokenizers compete.
    fast_scales = [5, 10, 20] if quick else [2, 3, 5, 10, 20, 50, 100]
    vocabs = [2048] if quick else [1024, 2048]
    grid: list[tuple[str, type, Any]] = []
    for s in fast_scales:
        for v in vocabs:
            grid.append((f"FAST s{s} v{v}", FASTTokenizer, FASTConfig(scale=s, vocab_size=v)))
    grid.append(
        (
            "FAST-refsplit s10 v2048",
            FASTTokenizer,
            FASTConfig(scale=10, vocab_size=2048, word_split="reference"),
        )
    )
    if not quick:
        for s in (2, 3, 5, 10, 20):
            grid.append(
                (
                    f"FAST-dofmajor s{s} v2048",
                    FASTTokenizer,
                    FASTConfig(scale=s, vocab_size=2048, order="dof"),
                )
            )
    for n in [5, 10] if quick else [5, 8, 10]:
        if n <= T:
            grid.append((f"BEAST N{n}", BEASTTokenizer, BEASTConfig(num_basis=n)))
    grid.append(("Binning 256", BinningTokenizer, None))
    return grid


def omnisat_grid(quick: bool, steps: int, T: int) -> list[tuple[str, Any]]:
    """OmniSAT configurations per dataset: the N x L grid (paper Table 5) plus one-factor variations around N8 L4."""
    from omnisat_train.tokenizer.config import GroupConfig, OmniSATConfig, preset

    fast = _omnisat_fit_settings(steps)
    if quick:
        return [("OmniSAT default", OmniSATConfig(**fast)), ("OmniSAT paper", preset("paper", **fast))]

    def cfg(n: int = 8, lv: int = 4, pos: int = 256, grip: GroupConfig | None = None, **kw) -> Any:
        groups = {
            "position": GroupConfig(pos, 3),
            "rotation": GroupConfig(pos, 3),
            "gripper": grip or GroupConfig(64, 0),
        }
        return OmniSATConfig(num_ctrl=n, num_levels=lv, groups=groups, **{**fast, "residual_tol": None, **kw})

    def grip_t(n: int, lv: int, **kw) -> Any:  # gripper: one degree-0 segment per step (N = T), one level
        return cfg(n, lv, grip=GroupConfig(64, 0, num_ctrl=T, num_levels=1), **kw)

    # First the configurations the defaults are picked from (a run cut short still has them), then the sweeps.
    grid = [("OmniSAT paper", preset("paper", **fast)), ("OmniSAT default", OmniSATConfig(**fast))]
    grid += [
        (f"OmniSAT N{n} L{lv} grip-N{T} grip-L1", grip_t(n, lv))
        for n, lv in ((8, 4), (12, 4), (12, 8), (12, 2))
    ]
    # Variable rate (residual_tol): stop coding a DoF once its control-point residual is within tol.
    grid += [(f"OmniSAT N{n} L8 grip-N{T} grip-L1 tol{t:g}", grip_t(n, 8, residual_tol=t))
             for n in (12, 16) for t in (0.01, 0.02, 0.04)]  # fmt: skip
    grid += [(f"OmniSAT N{n} L{lv}", cfg(n, lv)) for n in (4, 6, 8, 10, 12) for lv in (1, 2, 4, 8)]
    grid += [(f"OmniSAT N{n} L4 grip-N{T} grip-L1 mlp", grip_t(n, 4, encoder="mlp")) for n in (8, 12)]
    grid += [("OmniSAT N8 L4 mlp", cfg(encoder="mlp"))]
    # Codebook size per level (paper Table 6); 1024 needs a larger BPE vocab for its 2112-symbol alphabet.
    grid += [
        (f"OmniSAT N8 L4 K{k}", cfg(pos=k, bpe_vocab_size=2048 if k < 1024 else 4096))
        for k in (64, 128, 512, 1024)
    ]
    grid += [(f"OmniSAT N8 L{lv} level_major", cfg(lv=lv, order="level_major")) for lv in (4, 8)]
    grid += [("OmniSAT N8 L2 group_level", cfg(lv=2, symbol_map="group_level")),
             ("OmniSAT N8 L4 group_level v4096", cfg(symbol_map="group_level", bpe_vocab_size=4096)),
             ("OmniSAT N8 L4 v4096", cfg(bpe_vocab_size=4096))]  # fmt: skip
    # 512 is below the 576-symbol alphabet of 256/256/64 codes: halve the codebooks to fit it.
    grid += [("OmniSAT N8 L4 bpe-off", cfg(bpe_vocab_size=None)), ("OmniSAT N8 L4 v1024", cfg(bpe_vocab_size=1024)),
             ("OmniSAT N8 L4 K128 v512", cfg(pos=128, bpe_vocab_size=512))]  # fmt: skip
    grid += [(f"OmniSAT N8 L4 grip-N{T // 2}", cfg(grip=GroupConfig(64, 0, num_ctrl=T // 2)))]
    # Training length: 5x the steps (convergence check).
    grid += [("OmniSAT N8 L4 5x steps", cfg(steps=5 * steps))]
    # The old protocol: fit on the stride-10 train chunks only (10x fewer windows), the control for "more data".
    grid += [("OmniSAT N8 L4 stride10-fit", cfg())]
    return grid


def _omnisat_fit_settings(steps: int) -> dict[str, Any]:
    """Fit settings of every benchmark OmniSAT run (moderate batch: 2 shared cores); the fit report is skipped."""
    return {
        "steps": steps,
        "batch_size": 2048,
        "kmeans_init_chunks": 4096,
        "kmeans_iters": 10,
        "val_fraction": 0.0,
        "bpe_train_chunks": 20_000,
    }


def fit_omnisat(data: dict, cfg: Any, *, stride10: bool = False) -> tuple[Any, float]:
    """Fit on the train split's *episodes* (windows drawn at every start, stride 1) or, as the old protocol, on its
    stride-10 chunks only (``stride10``)."""
    from omnisat_train.tokenizer.omnisat import OmniSATTokenizer

    episodes = list(data["train_chunks"]) if stride10 else [e.actions for e in data["train"]]
    t0 = time.perf_counter()
    tok = OmniSATTokenizer.fit(episodes, data["layout"], cfg, embodiment=data["name"], progress=False)
    return tok, time.perf_counter() - t0


def fit_pooled(datas: list[dict], cfg: Any) -> tuple[Any, float]:
    """One tokenizer over every dataset (the unified token space): shared group codebooks, per-dataset stats."""
    from omnisat_train.tokenizer.omnisat import EmbodimentData, OmniSATTokenizer

    t0 = time.perf_counter()
    tok = OmniSATTokenizer.fit(
        [EmbodimentData(d["name"], [e.actions for e in d["train"]], d["layout"]) for d in datas], config=cfg,
        progress=False,
    )  # fmt: skip
    return tok, time.perf_counter() - t0


# ---------------------------------------------------------------------------------------------------------------
# Synthetic check of the FAST baseline against the reference processor's published numbers


def synthetic_fast_check() -> list[dict[str, Any]]:
    train, test = synthetic_split()
    lay = ActionLayout.single_arm(7)
    out = []
    for label, cfg in [
        ("FAST-refsplit s10 v2048", FASTConfig(scale=10, vocab_size=2048, word_split="reference")),
        ("FAST s10 v2048", FASTConfig(scale=10, vocab_size=2048)),
    ]:
        t0 = time.perf_counter()
        tok = FASTTokenizer.fit(train, lay, cfg)
        fit_s = time.perf_counter() - t0
        ids = tok.encode(test)
        lengths = np.array([len(i) for i in ids])
        mae = float(np.abs(tok.decode(ids, 30) - test).mean())
        rec = {
            "dataset": "synthetic",
            "method": label,
            "config": asdict(cfg),
            "horizon": 30,
            "stride": 5,
            "split": "400/100 episodes, 22000/5500 chunks (peer-tokenizers.md §4)",
            "tokens_mean": float(lengths.mean()),
            "tokens_p99": float(np.percentile(lengths, 99)),
            "tokens_max": int(lengths.max()),
            "values_per_token": float(210 / lengths.mean()),
            "steps_per_token": float(30 / lengths.mean()),
            "mae_norm": mae,
            "mae_orig": mae,
            "max_err": float(np.abs(tok.decode(ids, 30) - test).max()),
            "fit_s": fit_s,
            "reference_tokens_mean": REFERENCE_FAST["tokens_mean"],
            "reference_mae_norm": REFERENCE_FAST["mae_norm"],
            "tokens_vs_reference": float(lengths.mean() / REFERENCE_FAST["tokens_mean"] - 1),
        }
        out.append(rec)
        print(f"synthetic {label}: {rec['tokens_mean']:.2f} tokens ({rec['tokens_vs_reference']:+.1%} vs reference 19.5), "
              f"MAE {mae:.3g} (reference 1.03e-2)", flush=True)  # fmt: skip
    return out


# ---------------------------------------------------------------------------------------------------------------
# Reporting


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1e4 else f"{v:.3e}"
    return str(v)


def markdown(records: list[dict], splits: dict[str, str], args: argparse.Namespace) -> str:
    lines = [
        "# Tokenizer benchmark (issue 3)",
        "",
        f"`benchmarks/tokenizers.py{' --quick' if args.quick else ''}`, CPU, {os.cpu_count()} cores, "
        f"torch threads {__import__('torch').get_num_threads()}. MAE in normalized units (train 1st/99th percentile "
        "-> +-1, not clipped) over coded dims; `clip%` = test chunks outside a baseline's fitted range (clipped and "
        "reported; `MAE unclipped` leaves them out). Values/token = T*D/E[L] (the paper's R), steps/token = T/E[L]. "
        f"Throughput at batch {THROUGHPUT_BATCH}, BPE included. Methods run: `{args.methods}`"
        + (
            f" (OmniSAT fitting steps: {args.omnisat_steps or (10 if args.quick else 200)})."
            if "omnisat" in args.methods
            else "."
        ),
        "",
    ]
    for ds in dict.fromkeys(r["dataset"] for r in records):
        rows = [r for r in records if r["dataset"] == ds]
        lines += [f"## {ds}", "", splits.get(ds, rows[0].get("split", "")), ""]
        if ds == "synthetic":
            lines += ["| method | tokens mean (p99/max) | vs reference 19.5 | values/tok | MAE norm (reference 1.03e-2) | max err |",
                      "|---|---|---|---|---|---|"]  # fmt: skip
            lines += [f"| {r['method']} | {r['tokens_mean']:.2f} ({r['tokens_p99']:.0f}/{r['tokens_max']}) | "
                      f"{r['tokens_vs_reference']:+.1%} | {r['values_per_token']:.2f} | {r['mae_norm']:.3g} | {r['max_err']:.3g} |"
                      for r in rows]  # fmt: skip
            lines.append("")
            continue
        if ds in DATASETS:
            lines += [
                "Matched error (Pareto front of each family at the dataset's T, interpolated log-log):",
                "",
            ]
            lines += matched_table(records, ds)
        groups = list(rows[0]["group_mae_orig"])
        lines.append(
            "| method | T | tokens mean (p99/max) | values/tok | steps/tok | MAE norm | MAE unclipped | clip% | max err | "
            + " | ".join(f"MAE {g} (orig)" for g in groups)
            + " | fit MAE | train MAE | vocab | enc/s | dec/s |"
        )
        lines.append("|" + "---|" * (14 + len(groups)))
        for r in sorted(rows, key=lambda r: (r["method"].split()[0], r["horizon"], -r["values_per_token"])):
            lines.append(
                f"| {r['method']} | {r['horizon']} | {r['tokens_mean']:.1f} ({r['tokens_p99']:.0f}/{r['tokens_max']}) | "
                f"{r['values_per_token']:.2f} | {r['steps_per_token']:.2f} | {r['mae_norm']:.3g} | "
                f"{_fmt(r['mae_norm_unclipped'])} | {100 * r['clipped_fraction']:.1f} | {r['max_err']:.3g} | "
                + " | ".join(_fmt(r["group_mae_orig"][g]) for g in groups)
                + f" | {_fmt(r.get('fit_mae_norm'))} | {_fmt(r.get('train_mae_norm'))} | {r['vocab_size']} | "
                f"{r['encode_chunks_per_s']:.0f} | {r['decode_chunks_per_s']:.0f} |"
            )
        lines.append("")
    return "\n".join(lines)


#: MAE targets (normalized units) of the matched-error table.
MAE_TARGETS = (3e-2, 2e-2, 1e-2, 5e-3)


def family(method: str) -> str:
    """Method family for the fronts: FAST (reference order), FAST-dofmajor, BEAST, Binning, OmniSAT, OmniSAT-pooled,
    OmniSAT-paper (the paper preset, always reported on its own)."""
    head = method.split()[0]
    if head == "FAST-refsplit":
        return "FAST"
    if method.endswith("paper"):
        return head + "-paper" if head == "OmniSAT" else head
    return head


def _on_front(r: dict) -> bool:
    """Records that belong in the fronts and plots (not the short fits of the throughput run)."""
    return "(throughput run)" not in r["method"]


def front(points: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """Pareto front of (values/token, MAE): keep a point if no other has both more values/token and lower MAE."""
    pts = sorted(points, key=lambda p: (p[1], -p[0]))  # by MAE ascending
    out: list[tuple[float, float]] = []
    for vpt, mae in pts:
        if not out or vpt > out[-1][0]:
            out.append((vpt, mae))
    return out


def at_mae(points: list[tuple[float, float]], target: float) -> str:
    """Values/token the family's front reaches at ``target`` MAE (log-log interpolation, no extrapolation):
    '-' if it never gets that low, '>=x' if even its coarsest point is below the target."""
    f = front(points)
    if not f or f[0][1] > target:
        return "-"
    if f[-1][1] <= target:
        return f">={f[-1][0]:.1f}"
    for (v0, m0), (v1, m1) in itertools.pairwise(f):
        if m0 <= target <= m1:
            w = 0.0 if m1 == m0 else math.log(target / m0) / math.log(m1 / m0)
            return f"{math.exp(math.log(v0) + w * math.log(v1 / v0)):.1f}"
    return "-"


def matched_table(records: list[dict], ds: str) -> list[str]:
    rows = [r for r in records if r["dataset"] == ds and r["horizon"] == DATASETS[ds]["T"] and _on_front(r)]
    fams = list(dict.fromkeys(family(r["method"]) for r in rows))
    lines = ["| family: values/token at test MAE = | " + " | ".join(f"{t:g}" for t in MAE_TARGETS)
             + " | lowest MAE (its values/token) |", "|---|" + "---|" * (len(MAE_TARGETS) + 1)]  # fmt: skip
    for fam in fams:
        pts = [(r["values_per_token"], r["mae_norm"]) for r in rows if family(r["method"]) == fam]
        best = min(pts, key=lambda p: p[1])
        lines.append(
            f"| {fam} | "
            + " | ".join(at_mae(pts, t) for t in MAE_TARGETS)
            + f" | {best[1]:.3g} ({best[0]:.2f}) |"
        )
    return [*lines, ""]


def pareto_plot(records: list[dict], ds: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in records if r["dataset"] == ds and r["horizon"] == DATASETS[ds]["T"] and _on_front(r)]
    fig, ax = plt.subplots(figsize=(9, 6))
    colors = {"FAST": "tab:blue", "FAST-refsplit": "tab:cyan", "FAST-dofmajor": "tab:purple", "BEAST": "tab:orange",
              "Binning": "tab:gray", "OmniSAT": "tab:green"}  # fmt: skip
    for fam in colors:
        pts = [r for r in rows if r["method"].split()[0] == fam]
        if not pts:
            continue
        ax.scatter(
            [r["values_per_token"] for r in pts], [r["mae_norm"] for r in pts], c=colors[fam], label=fam, s=25
        )
        for r in pts:
            ax.annotate(r["method"].split(" ", 1)[-1], (r["values_per_token"], r["mae_norm"]), fontsize=6,
                        xytext=(3, 2), textcoords="offset points")  # fmt: skip
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("values per token (T*D / E[tokens]), higher is better")
    ax.set_ylabel("test MAE, normalized units (lower is better)")
    ax.set_title(f"{ds}: {rows[0]['split'] if rows else ''}", fontsize=8)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------------------------


def run_baselines(data: dict, quick: bool, methods: set[str], only: set[str] | None = None) -> list[dict]:
    out = []
    for label, cls, cfg in baseline_grid(quick, data["T"]):
        if label.split()[0].split("-")[0].lower() not in methods or (only is not None and label not in only):
            continue
        t0 = time.perf_counter()
        try:
            tok = cls.fit(data["train_chunks"], data["layout"], cfg, embodiment=data["name"])
        except ValueError as e:  # e.g. FAST: alphabet larger than the vocab at this scale
            print(f"  {label}: not fitted ({e})", flush=True)
            continue
        rec = measure(data, label, cfg, tok, time.perf_counter() - t0)
        out.append(rec)
        print(f"  {label} T{data['T']}: {rec['tokens_mean']:.1f} tok, {rec['values_per_token']:.2f} v/tok, "
              f"MAE {rec['mae_norm']:.3g}, clip {rec['clipped_fraction']:.1%}, "
              f"enc {rec['encode_chunks_per_s']:.0f}/s", flush=True)  # fmt: skip
    return out


def _omnisat_record(data: dict, label: str, cfg: Any, tok: Any, fit_s: float) -> dict:
    rec = measure(data, label, cfg, tok, fit_s, omnisat=True)
    print(f"  {label} T{data['T']}: {rec['tokens_mean']:.1f} tok, {rec['values_per_token']:.2f} v/tok, "
          f"MAE {rec['mae_norm']:.3g} (fit {rec['fit_mae_norm']:.3g}, train {rec['train_mae_norm']:.3g}), "
          f"max {rec['max_err']:.2f}, fit {fit_s:.0f}s, enc {rec['encode_chunks_per_s']:.0f}/s", flush=True)  # fmt: skip
    return rec


def run_omnisat_grid(data: dict, quick: bool, steps: int, only: set[str] | None = None) -> list[dict]:
    out = []
    grid = omnisat_grid(quick, steps, data["T"])
    labels = {label for label, _ in grid}
    for label, cfg in grid:
        if only is not None and label not in only:
            continue
        without_grip = " ".join(w for w in label.split() if not w.startswith("grip-"))
        if "gripper" not in data["layout"].groups and without_grip != label and without_grip in labels:
            continue  # no gripper: the same tokenizer as the grid's entry without the gripper setting
        try:
            tok, fit_s = fit_omnisat(data, cfg, stride10=label.endswith("stride10-fit"))
        except ValueError as e:  # e.g. an alphabet larger than the BPE vocab
            print(f"  {label}: not fitted ({e})", flush=True)
            continue
        out.append(_omnisat_record(data, label, cfg, tok, fit_s))
    return out


def default_root() -> Path:
    """The dev data next to the checkout (``../shared/data``) or, on a user's clone, the bundled test slices."""
    repo = Path(__file__).resolve().parents[1]
    shared = repo.parent / "shared" / "data"
    return shared if shared.is_dir() else repo / "tests" / "data"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="CI-sized run (< 5 min on 2 cores)")
    p.add_argument("--root", type=Path, default=default_root(),
                   help="folder with the dev datasets (default: ../shared/data where it exists, else the bundled "
                   "tests/data slices)")  # fmt: skip
    p.add_argument("--datasets", default=None, help="comma-separated subset of " + ",".join(DATASETS))
    p.add_argument("--methods", default="fast,beast,binning,omnisat", help="comma-separated method families")
    p.add_argument("--sweeps", default="grid,pooled,horizon,speed",
                   help="full-run parts: grid (every method per dataset), pooled (one OmniSAT over all datasets), "
                   "horizon (T = 10/20/50 for OmniSAT and FAST), speed (fit on 1M chunks), throughput (encode/decode "
                   "rates of FAST and OmniSAT back to back; not in the default list: run it alone)")  # fmt: skip
    p.add_argument(
        "--only", default=None, help="comma-separated method labels to run (default: all of the grid)"
    )
    p.add_argument("--horizon-omnisat", default="OmniSAT default,OmniSAT paper",
                   help="grid labels re-fitted at each horizon of the horizon sweep")  # fmt: skip
    p.add_argument("--pooled-omnisat", default="OmniSAT default,OmniSAT N12 L4 grip-N30 grip-L1 mlp,OmniSAT paper",
                   help="grid labels fitted once over all datasets")  # fmt: skip
    p.add_argument(
        "--omnisat-steps", type=int, default=None, help="OmniSAT fitting steps (default: 10 quick, 200 full)"
    )
    p.add_argument("--threads", type=int, default=1,
                   help="torch intra-op threads (default 1: on the shared 2-core machine a 2-thread fit measured 5x "
                   "slower than a 1-thread one, from contention on small ops; 0 leaves torch's default)")  # fmt: skip
    p.add_argument("--out", type=Path, default=RESULTS)
    p.add_argument("--merge", default=None,
                   help="comma-separated result JSONs (e.g. of parallel partial runs): merge them into --out's "
                   "tokenizers.json (a newer record replaces one with the same dataset/method/horizon), rewrite "
                   "the tables and plots, run nothing")  # fmt: skip
    args = p.parse_args()
    if args.threads:
        __import__("torch").set_num_threads(args.threads)
    methods = set(args.methods.split(","))
    sweeps = set(args.sweeps.split(","))
    only = set(args.only.split(",")) if args.only else None
    names = (
        args.datasets.split(",")
        if args.datasets
        else (["robosuite", "puma", "bridge"] if args.quick else list(DATASETS))
    )
    steps = args.omnisat_steps or (10 if args.quick else 200)
    args.out.mkdir(parents=True, exist_ok=True)
    tag = "_quick" if args.quick else ""
    t_start = time.perf_counter()
    global PARTIAL
    PARTIAL = args.out / f"tokenizers{tag}.partial.jsonl"  # this run's records as made; removed once written
    PARTIAL.unlink(missing_ok=True)

    records: list[dict] = []
    if args.merge:
        records = merge_records([args.out / f"tokenizers{tag}.json", *map(Path, args.merge.split(","))])
        write_outputs(records, args, tag)
        return
    if "fast" in methods and "grid" in sweeps and only is None:
        records += synthetic_fast_check()
    datas = {}
    for name in names:
        try:
            datas[name] = data = load_split(name, args.root)
        except ValueError as e:
            print(f"skip {name}: {e}", file=sys.stderr)
            continue
        print(f"== {name}: {data['split']}", flush=True)
        if "grid" in sweeps:
            records += run_baselines(data, args.quick, methods, only)
            if "omnisat" in methods and name != "bridge" and (not args.quick or name == "robosuite"):
                records += run_omnisat_grid(data, args.quick, steps, only)
    spline_sets = [
        d for n, d in datas.items() if n != "bridge"
    ]  # Bridge: 10-step episodes, no 30-step window
    if not args.quick and "omnisat" in methods and "pooled" in sweeps and len(spline_sets) > 1:
        grid = dict(omnisat_grid(False, steps, DATASETS["robosuite"]["T"]))
        for label in args.pooled_omnisat.split(","):
            tok, fit_s = fit_pooled(spline_sets, grid[label])
            print(f"== pooled {label} over {[d['name'] for d in spline_sets]}: fit {fit_s:.0f}s", flush=True)
            for d in spline_sets:
                records.append(
                    _omnisat_record(d, label.replace("OmniSAT", "OmniSAT-pooled"), grid[label], tok, fit_s)
                )
    if not args.quick and "horizon" in sweeps:
        for name in [n for n in names if n != "bridge"]:
            for T in (10, 20, 50):
                try:
                    data = load_split(name, args.root, horizon=T)
                except ValueError as e:
                    print(f"skip {name} T={T}: {e}", file=sys.stderr)
                    continue
                print(f"== {name} T={T}: {data['split']}", flush=True)
                if "fast" in methods:
                    records += run_baselines(
                        data, False, {"fast"}, {"FAST s10 v2048", "FAST s20 v2048", "FAST-dofmajor s10 v2048"}
                    )
                if "omnisat" in methods:
                    grid = dict(omnisat_grid(False, steps, T))
                    for label in args.horizon_omnisat.split(","):
                        cfg = dataclasses.replace(grid[label], chunk_len=T)
                        tok, fit_s = fit_omnisat(data, cfg)
                        records.append(_omnisat_record(data, label, cfg, tok, fit_s))
    if not args.quick and "omnisat" in methods and "speed" in sweeps and "robosuite" in datas:
        # Throughput of FAST and OmniSAT back to back in one quiet process (the grid's numbers share the CPU).
        records += run_baselines(
            datas["robosuite"], False, {"fast"}, {"FAST s10 v2048", "FAST-dofmajor s10 v2048"}
        )
        records.append(fit_speed(datas["robosuite"]))

    if not args.quick and "throughput" in sweeps and "robosuite" in datas:
        records += throughput_run(datas["robosuite"])

    write_outputs(records, args, tag)
    PARTIAL.unlink(missing_ok=True)
    print(f"wrote {args.out}/tokenizers{tag}.* in {time.perf_counter() - t_start:.0f} s")


def throughput_run(data: dict) -> list[dict]:
    """Encode/decode rates of FAST and OmniSAT back to back in one process (run it alone: ``--sweeps throughput``).

    OmniSAT is fitted briefly (50 steps): the rates depend on the configuration and on the token counts, which
    the short fit gets close to (the records carry their own tokens and MAE)."""
    from omnisat_train.tokenizer.config import OmniSATConfig, preset

    out = []
    for label, cls, cfg in baseline_grid(False, data["T"]):
        if label in ("FAST s10 v2048", "FAST-dofmajor s10 v2048"):
            tok = cls.fit(data["train_chunks"], data["layout"], cfg, embodiment=data["name"])
            out.append(measure(data, f"{label} (throughput run)", cfg, tok, 0.0))
    fast = _omnisat_fit_settings(50)
    for label, cfg in [("OmniSAT default", OmniSATConfig(**fast)), ("OmniSAT paper", preset("paper", **fast)),
                       (f"OmniSAT N8 L4 grip-N{data['T']} grip-L1", OmniSATConfig(num_ctrl=8, num_levels=4, residual_tol=None, **fast))]:  # fmt: skip
        tok, fit_s = fit_omnisat(data, cfg)
        out.append(_omnisat_record(data, f"{label} (throughput run)", cfg, tok, fit_s))
    for r in out:
        print(
            f"  {r['method']}: encode {r['encode_chunks_per_s']:.0f}/s, decode {r['decode_chunks_per_s']:.0f}/s"
        )
    return out


def fit_speed(data: dict) -> dict:
    """Fit the default configuration on 1M sampled chunks (batch 8192) and measure it like every other record."""
    from omnisat_train.tokenizer.config import OmniSATConfig

    cfg = OmniSATConfig(steps=math.ceil(1_000_000 / 8192), batch_size=8192)
    tok, fit_s = fit_omnisat(data, cfg)  # the full fit: k-means init, EMA steps, BPE, the fit report
    rec = _omnisat_record(data, "OmniSAT default fit-1M", cfg, tok, fit_s)
    rec["fit_chunks"] = cfg.steps * cfg.batch_size
    return rec


def merge_records(paths: list[Path]) -> list[dict]:
    merged: dict[tuple, dict] = {}
    for path in paths:
        if path.exists():
            text = path.read_text()
            rows = (
                [json.loads(x) for x in text.splitlines() if x]
                if path.suffix == ".jsonl"
                else json.loads(text)
            )
            for r in rows:
                merged[(r["dataset"], r["method"], r.get("horizon"))] = r
    return list(merged.values())


def write_outputs(records: list[dict], args: argparse.Namespace, tag: str) -> None:
    splits = {
        r["dataset"]: r["split"]
        for r in records
        if r.get("horizon") == DATASETS.get(r["dataset"], {}).get("T")
    }
    (args.out / f"tokenizers{tag}.json").write_text(json.dumps(records, indent=1))
    (args.out / f"tokenizers{tag}.md").write_text(markdown(records, splits, args))
    for ds in splits:
        pareto_plot(records, ds, args.out / f"tokenizers{tag}_{ds}.png")


if __name__ == "__main__":
    main()
