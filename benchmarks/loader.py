"""Loader throughput with packing: mixture stream -> sample builder -> packer -> collated batches, on 2 CPU cores.

What it must beat: the token rate an 8.5B decoder consumes on one H100 at 8k context, times 10.

    FLOPs per trained token   = 6 · N = 6 · 8.5e9 = 5.1e10   (fwd + bwd; attention adds ~12% at 8k unpacked,
                                                              less when packed, so leaving it out *raises* the rate)
    H100 SXM bf16 dense peak  = 989 TFLOP/s; at 40-50% MFU: 396-495 TFLOP/s achieved
    tokens/s consumed per GPU = 495e12 / 5.1e10 ≈ 9.7k (50% MFU)   ·   396e12 / 5.1e10 ≈ 7.8k (40% MFU)
    target (10×, upper end)   ≈ 97k tokens/s per GPU from the loader of that GPU's rank

The loader reads the smoke shards built from the bundled real data (Bridge frames at 16×16 VQ grids, MediaPipe
hand keypoints), mixes them 4:1, builds samples, packs them into 8192-token rows (best-fit decreasing) and collates
them the way a flash-attention (varlen) GPU run takes them. The process and its workers are pinned to 2 cores.

    python -m benchmarks.loader [--seconds 20] [--workers 0 2] [--out benchmarks/results]
"""

from __future__ import annotations

import sys

if not __package__:
    sys.exit("run this benchmark as `python -m benchmarks.loader` from the repository root")

import argparse
import os
import tempfile
import time
from pathlib import Path

import torch

from benchmarks.common import RESULTS, RunInfo, write_results
from omnisat_train.core.packing import PackingCollator
from omnisat_train.data.loader import MixtureLoader, Packing
from omnisat_train.data.mixing import load_mixture
from omnisat_train.smoke.build import build_smoke_shards, smoke_sample_builder
from omnisat_train.training.flops import peak_flops_per_device

MODEL_PARAMS = 8.5e9
CONTEXT = 8192
MFU_RANGE = (0.40, 0.50)


def consumption_tokens_per_s(mfu: float, params: float = MODEL_PARAMS) -> float:
    """Tokens/s one H100 trains at ``mfu`` with 6·N FLOPs per token."""
    return mfu * peak_flops_per_device("NVIDIA H100 80GB HBM3") / (6.0 * params)


def measure(
    shards: Path, builder, pad_id: int, *, workers: int, seconds: float, warmup: int, rows_per_batch: int
) -> dict:
    collate = PackingCollator(CONTEXT, pad_id, attn_implementation="flash_attention_2")
    packing = Packing(build=builder.build, collate=collate, seq_len=CONTEXT, rows_per_batch=rows_per_batch)
    loader = MixtureLoader(load_mixture("cpu_smoke"), shards, num_workers=workers, packing=packing)
    it = iter(loader)
    for _ in range(warmup):
        next(it)
    samples0, tokens0 = sum(loader.samples.values()), sum(loader.tokens.values())
    batches, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        next(it)
        batches += 1
    dt = time.perf_counter() - t0
    samples = sum(loader.samples.values()) - samples0
    tokens = sum(loader.tokens.values()) - tokens0
    return {
        "workers": workers,
        "seconds": dt,
        "batches": batches,
        "rows_per_batch": rows_per_batch,
        "samples_per_s": samples / dt,
        "tokens_per_s": tokens / dt,
        "packing_efficiency": tokens / (batches * rows_per_batch * CONTEXT),
        "realized_ratios": loader.realized_ratios(),
    }


def run(out: Path, *, seconds: float = 20.0, workers: tuple[int, ...] = (0, 2), warmup: int = 10,
        rows_per_batch: int = 1, data: Path | None = None) -> dict:  # fmt: skip
    """Measure every worker count, write ``loader.json`` and ``loader.md`` into ``out``; returns the report."""
    info = RunInfo.start()
    before, threads = os.sched_getaffinity(0), torch.get_num_threads()
    cores = sorted(before)[:2]
    os.sched_setaffinity(0, cores)  # workers inherit it: the whole loader gets 2 cores
    torch.set_num_threads(1)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            artifacts = build_smoke_shards(data or Path(tmp) / "smoke")
            text, builder = smoke_sample_builder(artifacts, max_length=CONTEXT)
            runs = [measure(artifacts.shards, builder, text.pad_token_id, workers=w, seconds=seconds,
                            warmup=warmup, rows_per_batch=rows_per_batch) for w in workers]  # fmt: skip
    finally:
        os.sched_setaffinity(0, before)
        torch.set_num_threads(threads)
    consumed = {f"{m:.0%}": consumption_tokens_per_s(m) for m in MFU_RANGE}
    target = 10 * max(consumed.values())
    best = max(runs, key=lambda r: r["tokens_per_s"])
    report = {
        "benchmark": "loader",
        "context": CONTEXT,
        "cores": len(cores),
        **info.metadata(),
        "arithmetic": {
            "model_params": MODEL_PARAMS,
            "flops_per_token": 6 * MODEL_PARAMS,
            "h100_peak_bf16_flops": peak_flops_per_device("NVIDIA H100 80GB HBM3"),
            "h100_tokens_per_s_consumed": consumed,
            "target_tokens_per_s": target,
        },
        "runs": runs,
        "best_tokens_per_s": best["tokens_per_s"],
        "margin_over_target": best["tokens_per_s"] / target,
        "meets_target": best["tokens_per_s"] >= target,
    }
    lines = [
        f"Loader on {len(cores)} CPU cores, {CONTEXT}-token rows, packing + flash-style collation "
        f"(smoke shards, mixture cpu_smoke). Target: 10 × {max(consumed.values()):,.0f} = {target:,.0f} tokens/s "
        f"(8.5B on one H100 at {max(MFU_RANGE):.0%} MFU, 6·N FLOPs/token).",
        "",
        "| workers | samples/s | tokens/s | × target | packing efficiency | robot share |",
        "| ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in runs:
        lines.append(f"| {r['workers']} | {r['samples_per_s']:,.0f} | {r['tokens_per_s']:,.0f} | "
                     f"{r['tokens_per_s'] / target:.1f} | {r['packing_efficiency']:.3f} | "
                     f"{r['realized_ratios'].get('robot', 0):.3f} |")  # fmt: skip
    write_results(out, "loader", report, "\n".join(lines))
    print("\n".join(lines))
    return report


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=20.0, help="measured time per configuration")
    p.add_argument(
        "--workers", type=int, nargs="+", default=[0, 2], help="DataLoader worker counts to measure"
    )
    p.add_argument("--warmup", type=int, default=10, help="batches drawn before the clock starts")
    p.add_argument("--rows-per-batch", type=int, default=1)
    p.add_argument(
        "--data", type=Path, default=None, help="reuse a smoke build dir (default: build in a temp dir)"
    )
    p.add_argument("--out", type=Path, default=RESULTS)
    a = p.parse_args()
    run(a.out, seconds=a.seconds, workers=tuple(a.workers), warmup=a.warmup, rows_per_batch=a.rows_per_batch,
        data=a.data)  # fmt: skip


if __name__ == "__main__":
    main()
