"""The outputs: a table per dataset, the matched-error fronts, the Pareto plots, and the files they go to."""

from __future__ import annotations

import argparse
import itertools
import json
import math
from pathlib import Path
from typing import Any

from benchmarks.common import RunInfo, pyplot, save_figure, write_results
from benchmarks.tokenizers.data import DATASETS, THROUGHPUT_BATCH


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1e4 else f"{v:.3e}"
    return str(v)


def markdown(
    records: list[dict], splits: dict[str, str], args: argparse.Namespace, meta: dict[str, Any]
) -> str:
    code, modified = meta["code"], len(meta["code"]["modified"])
    lines = [
        "# Tokenizer benchmark",
        "",
        f"`python -m benchmarks.tokenizers{' --quick' if args.quick else ''}`, CPU, {meta['machine']['cpus']} cores, "
        f"torch threads {__import__('torch').get_num_threads()}; written {meta['timestamp']} from commit "
        f"{code['commit'][:12] or 'unknown'}"
        + (f" (+{modified} modified files)" if modified else "")
        + ". MAE in normalized units (train 1st/99th percentile "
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
        rows = [r for r in records if r["dataset"] == ds and "kind" not in r]
        if not rows:
            continue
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
                f"Matched error at T={DATASETS[ds]['T']} (Pareto front of each family, interpolated log-log; "
                "`A / B` rows: A's values/token over B's at that error):",
                "",
            ]
            lines += matched_table(records, ds)
            nat = DATASETS[ds].get("natural_T")
            if nat and nat != DATASETS[ds]["T"] and any(r["dataset"] == ds and r["horizon"] == nat for r in rows):
                lines += [f"Matched error at the natural chunk length T={nat} (1 s; the horizon sweep's methods only):",
                          ""]  # fmt: skip
                lines += matched_table(records, ds, nat)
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
    return "\n".join(lines + consistency_table(records))


def consistency_table(records: list[dict]) -> list[str]:
    """The consistency sweep: each dataset's default, fitted at its T, on shorter chunks and at a finer horizon."""
    recs = [r for r in records if r.get("kind") == "consistency"]
    if not recs:
        return []
    lines = ["## Consistency encoding: one tokenizer, other chunk lengths", "",
             "The default fitted at the dataset's T (`--sweeps consistency`), tokens / MAE norm on held-out chunks of "
             "fewer steps (decoded at their length) and on every other step of a 2T-1-step window decoded at 2T-1; "
             "`knots-uniform` is the same configuration with round 6's uniform knots.", ""]  # fmt: skip
    cases = list(dict.fromkeys(row["case"] for r in recs for row in r["rows"]))
    lines += ["| dataset | method | " + " | ".join(cases) + " |", "|---|---|" + "---|" * len(cases)]
    for r in recs:
        by_case = {row["case"]: row for row in r["rows"]}
        cells = [f"{by_case[c]['tokens_mean']:.1f} / {by_case[c]['mae_norm']:.3g}" if c in by_case else "-"
                 for c in cases]  # fmt: skip
        lines.append(f"| {r['dataset']} | {r['method'].removesuffix(' (consistency)')} | " + " | ".join(cells) + " |")
    return [*lines, ""]


#: MAE targets (normalized units) of the matched-error table.
MAE_TARGETS = (3e-2, 2e-2, 1e-2, 5e-3)


def family(method: str) -> str:
    """Method family for the fronts: FAST (reference order), FAST-dofmajor, BEAST, Binning, OmniSAT (the residual-VQ
    grid), OmniSAT-klt (the KLT + scalar quantizer, orthonormal in control-point space), OmniSAT-klt-traj (the same
    orthonormal in the decoded trajectory's space, and the default), OmniSAT-pooled, OmniSAT-paper (the paper preset,
    always reported on its own)."""
    head = method.split()[0]
    if head == "FAST-refsplit":
        return "FAST"
    if method.endswith("paper"):
        return head + "-paper" if head == "OmniSAT" else head
    if head == "OmniSAT" and (" klt-traj " in f" {method} " or method == "OmniSAT default"):
        return "OmniSAT-klt-traj"  # the trajectory-space KLT's grid and the default (one of its points)
    if head == "OmniSAT" and " klt " in f" {method} ":
        return "OmniSAT-klt"
    return head


def families(method: str) -> list[str]:
    """The fronts a record belongs to: its :func:`family`, and for the KLT and RVQ grids also ``OmniSAT-all``, the
    best of every non-paper, non-pooled OmniSAT configuration."""
    fam = family(method)
    return [fam, "OmniSAT-all"] if fam in ("OmniSAT", "OmniSAT-klt", "OmniSAT-klt-traj") else [fam]


def _on_front(r: dict) -> bool:
    """Records that belong in the fronts and plots (not the short fits of the throughput run, nor the consistency
    sweep's records, which hold a row per encoded chunk length)."""
    return "kind" not in r and "(throughput run)" not in r["method"]


def front(points: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """Pareto front of (values/token, MAE): keep a point if no other has both more values/token and lower MAE."""
    pts = sorted(points, key=lambda p: (p[1], -p[0]))  # by MAE ascending
    out: list[tuple[float, float]] = []
    for vpt, mae in pts:
        if not out or vpt > out[-1][0]:
            out.append((vpt, mae))
    return out


def at_mae_value(points: list[tuple[float, float]], target: float) -> tuple[str, float | None]:
    """``(kind, values/token)`` the family's front reaches at ``target`` MAE (log-log interpolation, no
    extrapolation): kind ``"-"`` (never that low, value None), ``">="`` (even its coarsest point is below: the value
    is that point's) or ``"="``."""
    f = front(points)
    if not f or f[0][1] > target:
        return "-", None
    if f[-1][1] <= target:
        return ">=", f[-1][0]
    for (v0, m0), (v1, m1) in itertools.pairwise(f):
        if m0 <= target <= m1:
            w = 0.0 if m1 == m0 else math.log(target / m0) / math.log(m1 / m0)
            return "=", math.exp(math.log(v0) + w * math.log(v1 / v0))
    return "-", None


def at_mae(points: list[tuple[float, float]], target: float) -> str:
    """:func:`at_mae_value` as a table cell: '-', '>=x' or 'x'."""
    kind, v = at_mae_value(points, target)
    return "-" if v is None else f"{'>=' if kind == '>=' else ''}{v:.1f}"


def _ratio(ours: tuple[str, float | None], ref: tuple[str, float | None]) -> str:
    """``ours / ref`` where both are reached ('>=' on ours makes it a lower bound; '-' where either never is)."""
    if ours[1] is None or ref[1] is None or ref[0] == ">=":
        return "-"
    return f"{'>=' if ours[0] == '>=' else ''}{ours[1] / ref[1]:.2f}x"


def matched_table(records: list[dict], ds: str, horizon: int | None = None) -> list[str]:
    """Values/token per family at each target MAE; OmniSAT families also as a ratio to FAST's and BEAST's front."""
    t = horizon or DATASETS[ds]["T"]
    rows = [r for r in records if r["dataset"] == ds and r["horizon"] == t and _on_front(r)]
    fams = list(dict.fromkeys(f for r in rows for f in families(r["method"])))
    pts = {f: [(r["values_per_token"], r["mae_norm"]) for r in rows if f in families(r["method"])] for f in fams}
    lines = ["| family: values/token at test MAE = | " + " | ".join(f"{t:g}" for t in MAE_TARGETS)
             + " | lowest MAE (its values/token) |", "|---|" + "---|" * (len(MAE_TARGETS) + 1)]  # fmt: skip
    for fam in fams:
        best = min(pts[fam], key=lambda p: p[1])
        lines.append(
            f"| {fam} | "
            + " | ".join(at_mae(pts[fam], t) for t in MAE_TARGETS)
            + f" | {best[1]:.3g} ({best[0]:.2f}) |"
        )
    for ref in ("FAST", "BEAST"):
        if ref not in pts:
            continue
        for fam in (f for f in fams if f.startswith("OmniSAT")):
            cells = [_ratio(at_mae_value(pts[fam], t), at_mae_value(pts[ref], t)) for t in MAE_TARGETS]
            lines.append(f"| {fam} / {ref} | " + " | ".join(cells) + " | |")
    return [*lines, ""]


def _label_points(ax: Any, rows: list[dict]) -> None:
    """Label each family's Pareto-front points and the presets (default / paper), skipping a label that would
    overlap one already placed (presets first); the rest stay unlabelled dots."""
    fams = {family(r["method"]) for r in rows}
    on_front = set()
    for fam in fams:
        fr = set(front([(r["values_per_token"], r["mae_norm"]) for r in rows if family(r["method"]) == fam]))
        on_front |= {id(r) for r in rows if family(r["method"]) == fam and (r["values_per_token"], r["mae_norm"]) in fr}
    preset = [r for r in rows if r["method"].endswith((" default", " paper"))]
    cands = preset + [r for r in rows if id(r) in on_front and r not in preset]
    placed: list[tuple[float, float, float]] = []  # (log10 x, log10 y, half width in log10 x)
    x0, x1 = ax.get_xlim()
    y0, y1 = ax.get_ylim()
    span_x, span_y = math.log10(x1 / x0), math.log10(y1 / y0)
    for r in cands:
        text = r["method"].split(" ", 1)[-1]
        lx, ly = math.log10(r["values_per_token"]), math.log10(r["mae_norm"])
        half = 0.0055 * len(text) * span_x  # ~ fontsize-6 characters on a 9-inch axis
        if any(abs(lx + half - px - ph) < half + ph and abs(ly - py) < 0.028 * span_y for px, py, ph in placed):
            continue
        placed.append((lx, ly, half))
        ax.annotate(text, (r["values_per_token"], r["mae_norm"]), fontsize=6, xytext=(3, 2),
                    textcoords="offset points", fontweight="bold" if r in preset else "normal")  # fmt: skip


def pareto_plot(records: list[dict], ds: str, path: Path, horizon: int | None = None) -> None:
    plt = pyplot()
    t = horizon or DATASETS[ds]["T"]
    rows = [r for r in records if r["dataset"] == ds and r["horizon"] == t and _on_front(r)]
    fig, ax = plt.subplots(figsize=(9, 6))
    colors = {"FAST": "tab:blue", "FAST-refsplit": "tab:cyan", "FAST-dofmajor": "tab:purple", "BEAST": "tab:orange",
              "Binning": "tab:gray", "OmniSAT": "tab:green", "OmniSAT-pooled": "tab:olive",
              "OmniSAT-paper": "tab:red", "OmniSAT-klt": "tab:brown",
              "OmniSAT-klt-traj": "tab:pink"}  # fmt: skip
    for fam, color in colors.items():
        pts = [r for r in rows if family(r["method"]) == fam]
        if not pts:
            continue
        ax.scatter([r["values_per_token"] for r in pts], [r["mae_norm"] for r in pts], c=color, label=fam, s=18)
        fr = front([(r["values_per_token"], r["mae_norm"]) for r in pts])
        ax.plot([p[0] for p in fr], [p[1] for p in fr], c=color, lw=0.8, alpha=0.7)
    ax.set_xscale("log")
    ax.set_yscale("log")
    _label_points(ax, rows)
    ax.set_xlabel("values per token (T*D / E[tokens]), higher is better")
    ax.set_ylabel("test MAE, normalized units (lower is better)")
    ax.set_title(f"{ds}, T={t}: {rows[0]['split'] if rows else ''}", fontsize=8)
    ax.grid(True, which="both", alpha=0.3)
    if rows:
        ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, dpi=120)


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


def write_outputs(records: list[dict], args: argparse.Namespace, tag: str, info: RunInfo) -> None:
    """``tokenizers<tag>.json`` (the list of records), ``.md`` (the tables) and a Pareto plot per dataset."""
    splits = {
        r["dataset"]: r["split"]
        for r in records
        if r.get("horizon") == DATASETS.get(r["dataset"], {}).get("T")
    }
    write_results(args.out, f"tokenizers{tag}", records, markdown(records, splits, args, info.metadata()))
    for ds in splits:
        pareto_plot(records, ds, args.out / f"tokenizers{tag}_{ds}.png")
