"""Tokenizer benchmark (issue 3): OmniSAT vs FAST, BEAST and per-value binning on the dev datasets.

    .venv/bin/python -m benchmarks.tokenizers --quick          # CI-sized, < 5 min on 2 cores
    .venv/bin/python -m benchmarks.tokenizers                  # full sweeps (long: OmniSAT fits dominate)
    .venv/bin/python -m benchmarks.tokenizers --root PATH      # dev data folder (default: ../shared/data)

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
import json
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


def load_split(name: str, root: Path, seed: int = 0) -> dict[str, Any]:
    spec = DATASETS[name]
    eps: list[Episode] = []
    for src in spec["sources"]:
        eps += [e.with_(embodiment=name) for e in load_dev_dataset(src, root)]
    layouts = {json.dumps(e.layout.to_dict(), sort_keys=True) for e in eps}
    assert len(layouts) == 1, f"{name}: sources with different layouts"
    keys = sorted({source_key(e) for e in eps})
    rng = np.random.default_rng(seed)
    n_test = max(1, round(0.1 * len(keys)))
    test_keys = set(rng.permutation(keys)[:n_test].tolist())
    train = [e for e in eps if source_key(e) not in test_keys]
    test = [e for e in eps if source_key(e) in test_keys]
    T, stride = spec["T"], spec["stride"]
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
    # Throughput at batch 4096 (test chunks tiled), encode includes BPE.
    batch = np.resize(test, (THROUGHPUT_BATCH, *test.shape[1:]))
    t0 = time.perf_counter()
    bids = tok.encode(batch, embodiment=emb) if omnisat else tok.encode(batch, clip=True)
    t1 = time.perf_counter()
    tok.decode(bids, T, embodiment=emb)
    t2 = time.perf_counter()
    rec["encode_chunks_per_s"] = THROUGHPUT_BATCH / (t1 - t0)
    rec["decode_chunks_per_s"] = THROUGHPUT_BATCH / (t2 - t1)
    return rec


def _pad(tok: Any, x_coded: np.ndarray) -> np.ndarray:
    """Coded dims (normalized) -> full D (ignored dims at 0)."""
    full = np.zeros((*x_coded.shape[:-1], tok.layout.dim), dtype=np.float32)
    full[..., tok.coded] = x_coded
    return full


# ---------------------------------------------------------------------------------------------------------------
# Method grids


def baseline_grid(quick: bool, T: int) -> list[tuple[str, type, Any]]:
    fast_scales = [5, 10, 20] if quick else [5, 10, 20, 50, 100]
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
        for s in (5, 10, 20):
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


def omnisat_grid(quick: bool, steps: int) -> list[tuple[str, Any]]:
    from omnisat_train.tokenizer.config import OmniSATConfig, preset

    fast = {
        "steps": steps,
        "batch_size": 2048,
        "kmeans_init_chunks": 4096,
        "kmeans_iters": 10,
        "val_fraction": 0.0,
    }
    if quick:
        return [("OmniSAT N8 L4", OmniSATConfig(num_ctrl=8, num_levels=4, **fast))]
    grid = [(f"OmniSAT N{n} L{lv}", OmniSATConfig(num_ctrl=n, num_levels=lv, **fast))
            for n in (4, 6, 8, 10, 12) for lv in (1, 2, 4, 8)]  # fmt: skip
    grid += [(f"OmniSAT N8 L8 bpe{v}", OmniSATConfig(num_ctrl=8, num_levels=8, bpe_vocab_size=v or None, **fast))
             for v in (0, 512, 1024)]  # fmt: skip
    grid += [
        ("OmniSAT N8 L8 level_major", OmniSATConfig(num_ctrl=8, num_levels=8, order="level_major", **fast))
    ]
    grid += [("OmniSAT paper", preset("paper", **fast))]
    return grid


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
            f" (OmniSAT fitting steps: {args.omnisat_steps or (10 if args.quick else 300)})."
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


def pareto_plot(records: list[dict], ds: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in records if r["dataset"] == ds and r["horizon"] == DATASETS[ds]["T"]]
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


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="CI-sized run (< 5 min on 2 cores)")
    p.add_argument("--root", type=Path, default=Path(__file__).resolve().parents[1] / ".." / "shared" / "data",
                   help="folder with the dev datasets (default: ../shared/data; tests/data works for a smoke run)")  # fmt: skip
    p.add_argument("--datasets", default=None, help="comma-separated subset of " + ",".join(DATASETS))
    p.add_argument("--methods", default="fast,beast,binning,omnisat", help="comma-separated method families")
    p.add_argument(
        "--omnisat-steps", type=int, default=None, help="OmniSAT fitting steps (default: 10 quick, 300 full)"
    )
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args()
    methods = set(args.methods.split(","))
    names = (
        args.datasets.split(",")
        if args.datasets
        else (["robosuite", "puma", "bridge"] if args.quick else list(DATASETS))
    )
    steps = args.omnisat_steps or (10 if args.quick else 300)
    args.out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()

    records: list[dict] = []
    splits: dict[str, str] = {}
    if "fast" in methods:
        records += synthetic_fast_check()
    for name in names:
        try:
            data = load_split(name, args.root)
        except ValueError as e:
            print(f"skip {name}: {e}", file=sys.stderr)
            continue
        splits[name] = data["split"]
        print(f"== {name}: {data['split']}", flush=True)
        for label, cls, cfg in baseline_grid(args.quick, data["T"]):
            if label.split()[0].split("-")[0].lower() not in methods:
                continue
            t0 = time.perf_counter()
            try:
                tok = cls.fit(data["train_chunks"], data["layout"], cfg, embodiment=name)
            except ValueError as e:  # e.g. FAST: alphabet larger than the vocab at this scale
                print(f"  {label}: not fitted ({e})", flush=True)
                continue
            rec = measure(data, label, cfg, tok, time.perf_counter() - t0)
            records.append(rec)
            print(f"  {label}: {rec['tokens_mean']:.1f} tok, {rec['values_per_token']:.2f} v/tok, "
                  f"MAE {rec['mae_norm']:.3g}, clip {rec['clipped_fraction']:.1%}, "
                  f"enc {rec['encode_chunks_per_s']:.0f}/s", flush=True)  # fmt: skip
        if "omnisat" in methods and name != "bridge":
            from omnisat_train.tokenizer.omnisat import OmniSATTokenizer

            grid = omnisat_grid(args.quick, steps)
            if args.quick and name != "robosuite":
                grid = []
            for label, cfg in grid:
                t0 = time.perf_counter()
                tok = OmniSATTokenizer.fit(
                    list(data["train_chunks"]), data["layout"], cfg, embodiment=name, progress=False
                )
                rec = measure(data, label, cfg, tok, time.perf_counter() - t0, omnisat=True)
                records.append(rec)
                print(f"  {label}: {rec['tokens_mean']:.1f} tok, {rec['values_per_token']:.2f} v/tok, "
                      f"MAE {rec['mae_norm']:.3g} (fit {rec['fit_mae_norm']:.3g}, train {rec['train_mae_norm']:.3g}), "
                      f"fit {rec['fit_s']:.0f}s", flush=True)  # fmt: skip

    tag = "_quick" if args.quick else ""
    (args.out / f"tokenizers{tag}.json").write_text(json.dumps(records, indent=1))
    (args.out / f"tokenizers{tag}.md").write_text(markdown(records, splits, args))
    for ds in splits:
        if any(r["dataset"] == ds for r in records):
            pareto_plot(records, ds, args.out / f"tokenizers{tag}_{ds}.png")
    print(f"wrote {args.out}/tokenizers{tag}.* in {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
