"""Per-tokenizer summaries of the runs: median step times, ratios to the reference, steps to the MAE target, and
the paper's targets checked on them."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from benchmarks.ar_efficiency.config import BenchConfig


def summarize(name: str, run: dict[str, Any], stats: dict[str, Any], bench: BenchConfig) -> dict[str, Any]:
    """Step time, time per action chunk and throughput (medians over the steps after ``timing_warmup``), and per
    embodiment the MAE target, the first evaluation that reached it, and the final / best MAE and invalid fraction."""
    steps = run["steps"]
    timed = [s for s in steps if s["step"] > bench.timing_warmup] or steps
    step_s = float(np.median([s["seconds"] for s in timed]))
    embs = list(stats)
    # Action chunks trained per step: action targets are each packet's ids plus its <|action end|>.
    chunks = [
        sum(s.get(f"act_targets/{e}", 0.0) / (stats[e]["action_tokens_per_chunk"] + 1) for e in embs)
        for s in timed
    ]
    s_per_chunk = (
        float(np.median([s["seconds"] / c for s, c in zip(timed, chunks) if c > 0])) if any(chunks) else None
    )
    tokens = float(np.mean([s["tokens"] for s in timed]))
    out: dict[str, Any] = {
        "step_time_median_s": step_s,
        "s_per_chunk_median": s_per_chunk,
        "tokens_per_step": tokens,
        "samples_per_step": float(np.mean([s.get("samples", 0.0) for s in timed])),
        "chunks_per_step": float(np.mean(chunks)),
        "tokens_per_s": float(np.sum([s["tokens"] for s in timed]) / np.sum([s["seconds"] for s in timed])),
        "sample_len_mean": float(np.mean([s["tokens"] / s["samples"] for s in timed if s.get("samples")])),
        "packing_efficiency": float(np.mean([s.get("packing_efficiency", 0.0) for s in timed])),
        "loss_start": steps[0]["loss"],
        "loss_end": steps[-1]["loss"],
        "train_s": steps[-1]["train_s"],
        # Generation dominates an evaluation: a longer action code costs proportionally more decode steps.
        "eval_s_mean": float(np.mean([ev["eval_s"] for ev in run["evals"] if ev.get("eval_s")]))
        if run["evals"]
        else None,
    }
    final = run["evals"][-1] if run["evals"] else {}
    for e in embs:
        target = bench.mae_target_fraction * stats[e]["constant_predictor_mae"]
        hit = next((ev for ev in run["evals"] if ev.get(f"mae/{e}", math.inf) <= target), None)
        out[e] = {
            "mae_target": target,
            "steps_to_target": hit["step"] if hit else None,
            "train_s_to_target": hit["train_s"] if hit else None,
            "final_mae": final.get(f"mae/{e}"),
            "best_mae": min((ev[f"mae/{e}"] for ev in run["evals"] if f"mae/{e}" in ev), default=None),
            "final_invalid_frac": final.get(f"invalid_frac/{e}"),
            "mean_invalid_frac": float(np.mean([ev[f"invalid_frac/{e}"] for ev in run["evals"]
                                                if f"invalid_frac/{e}" in ev])) if run["evals"] else None,
            "final_acc": final.get(f"acc/{e}"),
        }  # fmt: skip
    return out


def add_ratios(records: list[dict[str, Any]]) -> str:
    """Step time and time per chunk as ratios to OmniSAT's (else the first tokenizer's); returns the reference."""
    ref = next((r for r in records if r["tokenizer"] == "omnisat"), records[0])
    for r in records:
        s, q = r["summary"], ref["summary"]
        s["step_time_ratio"] = s["step_time_median_s"] / q["step_time_median_s"]
        s["s_per_chunk_ratio"] = (
            s["s_per_chunk_median"] / q["s_per_chunk_median"]
            if s["s_per_chunk_median"] and q["s_per_chunk_median"]
            else None
        )
    return ref["tokenizer"]


def paper_targets(records: list[dict[str, Any]], embodiments: Sequence[str]) -> list[dict[str, Any]]:
    """The OmniSAT paper's efficiency claims as targets, checked on this run: OmniSAT's step time (and time per
    chunk) <= 0.92x FAST's and <= 0.87x BEAST's, its invalid-packet fraction the lowest, and the fewest steps to the
    MAE target."""
    by = {r["tokenizer"]: r["summary"] for r in records}
    if "omnisat" not in by:
        return []
    o = by["omnisat"]
    out = []
    for other, limit in (("fast", 0.92), ("beast", 0.87)):
        if other in by:
            keys = [
                "step_time_median_s",
                "s_per_chunk_median",
                "interleaved_step_s",
                "interleaved_s_per_chunk",
            ]
            for key in [k for k in keys if k in o]:
                if o[key] and by[other][key]:
                    ratio = o[key] / by[other][key]
                    out.append(
                        {
                            "target": f"omnisat {key} <= {limit} x {other}",
                            "value": ratio,
                            "met": ratio <= limit,
                        }
                    )
    for e in embodiments:
        inv = {n: s[e]["mean_invalid_frac"] for n, s in by.items() if s[e]["mean_invalid_frac"] is not None}
        if inv:
            best = min(inv.values())
            tie = sum(v == best for v in inv.values()) > 1
            out.append({"target": f"omnisat lowest invalid-packet fraction ({e})", "value": inv.get("omnisat"),
                        "met": "tie" if tie and inv.get("omnisat") == best else inv.get("omnisat") == best,
                        "all": inv})  # fmt: skip
        hit = {n: s[e]["steps_to_target"] for n, s in by.items()}
        reached = [v for v in hit.values() if v is not None]
        met = (
            (hit.get("omnisat") is not None and hit["omnisat"] == min(reached))
            if reached
            else "none reached it"
        )
        out.append({"target": f"omnisat fewest steps to the MAE target ({e})", "value": hit.get("omnisat"),
                    "met": met, "all": hit})  # fmt: skip
    return out


def add_interleaved(result: dict[str, Any], timing: dict[str, Any]) -> None:
    """Interleaved medians into the records (``summary["interleaved_*"]``), as ratios to the reference too."""
    result["interleaved_timing"] = timing
    med = timing["step_time_median_s"]
    ref = result["reference"]
    for r in result["records"]:
        s, n = r["summary"], r["tokenizer"]
        if n in med and ref in med:
            s["interleaved_step_s"] = med[n]
            s["interleaved_step_ratio"] = med[n] / med[ref]
            ref_chunks = next(
                x["summary"]["chunks_per_step"] for x in result["records"] if x["tokenizer"] == ref
            )
            if s["chunks_per_step"] and ref_chunks:
                s["interleaved_s_per_chunk"] = med[n] / s["chunks_per_step"]
                s["interleaved_s_per_chunk_ratio"] = s["interleaved_s_per_chunk"] / (med[ref] / ref_chunks)
