"""Packing efficiency (non-pad fraction of the rows) at 8192 tokens on samples shaped like real ones.

Sample lengths are built with the real layout arithmetic (:meth:`ImageLayout.num_view_tokens`: an ``h × w`` VQ grid
costs ``h·(w+1) + len("h*w") + 4`` tokens) plus a 20-60 token prefix and a 10-60 token action packet per keyframe:

* ``one_keyframe``: one keyframe per sample, grids of 28-62 × 28-62 codes (≈ 0.8k-3.9k visual tokens).
* ``fixed_resolutions``: three embodiments at fixed camera setups, one keyframe per sample: 256² (32×32 grid,
  1065 tokens), two 256² views (2130), 448² (56×56, 3201).
* ``windows_1to3``: 1-3 keyframes per sample (``SampleConfig.max_frames`` = 3) of one resolution per episode.

For each: plain best-fit-decreasing, the subset-sum packer and ``auto`` (fewer rows of the two), through
:class:`SequencePacker` one round of ``--buffer`` samples at a time, as the mixing loader packs its rounds.

    python -m benchmarks.packing [--samples 8192] [--buffer 1024] [--out benchmarks/results]
"""

from __future__ import annotations

import sys

if not __package__:
    sys.exit("run this benchmark as `python -m benchmarks.packing` from the repository root")

import argparse
import platform
import time
from pathlib import Path

import numpy as np

from benchmarks.common import RESULTS, RunInfo, write_results
from omnisat_train.core.packing import SequencePacker
from omnisat_train.core.vision import ImageLayout

SEQ_LEN = 8192
LAYOUT = ImageLayout.emu3()


def frame_tokens(h: int, w: int, views: int = 1) -> int:
    return views * LAYOUT.num_view_tokens(h, w)


def one_keyframe(n: int, rng: np.random.Generator) -> list[int]:
    h, w = rng.integers(28, 63, n), rng.integers(28, 63, n)
    return [
        int(p + frame_tokens(a, b) + k)
        for p, a, b, k in zip(rng.integers(20, 61, n), h, w, rng.integers(10, 61, n))
    ]


def fixed_resolutions(n: int, rng: np.random.Generator) -> list[int]:
    setups = [frame_tokens(32, 32), frame_tokens(32, 32, views=2), frame_tokens(56, 56)]
    pick = rng.integers(0, len(setups), n)
    return [int(p + setups[s] + k) for p, s, k in zip(rng.integers(20, 61, n), pick, rng.integers(10, 61, n))]


def windows_1to3(n: int, rng: np.random.Generator) -> list[int]:
    out = []
    while len(out) < n:
        frame = frame_tokens(int(rng.integers(28, 63)), int(rng.integers(28, 63)))
        prefix = int(rng.integers(20, 61))
        k = int(rng.integers(1, 4))
        while True:  # whole frames only: drop frames until the window fits the context
            length = prefix + sum(frame + int(rng.integers(10, 61)) for _ in range(k))
            if length <= SEQ_LEN:
                break
            k -= 1
        out.append(length)
    return out


SCENARIOS = {
    "one_keyframe": one_keyframe,
    "fixed_resolutions": fixed_resolutions,
    "windows_1to3": windows_1to3,
}


def run(lengths: list[int], strategy: str, buffer: int) -> dict:
    packer = SequencePacker(SEQ_LEN, strategy=strategy, length=int)
    t0 = time.perf_counter()
    rows = [row for i in range(0, len(lengths), buffer) for row in packer.pack(lengths[i : i + buffer])]
    dt = time.perf_counter() - t0
    assert sum(map(len, rows)) == len(lengths) and all(sum(r) <= SEQ_LEN for r in rows)
    # Lower bound on rows: all tokens, and one row for every sample longer than half a row.
    bound = max(-(-sum(lengths) // SEQ_LEN), sum(n > SEQ_LEN // 2 for n in lengths))
    return {
        "efficiency": sum(lengths) / (len(rows) * SEQ_LEN),
        "rows": len(rows),
        "rows_lower_bound": bound,
        "ms_per_1k_samples": 1000 * dt / len(lengths) * 1000,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--samples", type=int, default=8192)
    p.add_argument("--buffer", type=int, default=1024)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args()

    info = RunInfo.start()
    results = []
    for name, make in SCENARIOS.items():
        lengths = make(args.samples, np.random.default_rng(args.seed))
        mean = float(np.mean(lengths))
        for strategy in ("bfd", "subset_sum", "auto"):
            r = run(lengths, strategy, args.buffer)
            results.append({"scenario": name, "mean_sample_tokens": mean, "strategy": strategy, **r})
            print(f"{name:18s} {strategy:10s} eff={r['efficiency']:.4f} rows={r['rows']}")

    meta = {
        "seq_len": SEQ_LEN,
        "samples": args.samples,
        "buffer_size": args.buffer,
        "seed": args.seed,
        "python": platform.python_version(),
        "machine": platform.machine(),
    }
    lines = [
        f"Packing efficiency at {SEQ_LEN} tokens, {args.samples} samples per scenario, buffer {args.buffer} "
        "(`python -m benchmarks.packing`). Efficiency = non-pad tokens / row capacity; the lower bound counts "
        "rows needed for the tokens and for samples longer than half a row.",
        "",
        "| scenario | mean tokens/sample | strategy | efficiency | rows | rows lower bound | ms / 1k samples |",
        "| --- | ---: | --- | ---: | ---: | ---: | ---: |",
    ]
    for r in results:
        lines.append(
            f"| {r['scenario']} | {r['mean_sample_tokens']:.0f} | {r['strategy']} | "
            f"{100 * r['efficiency']:.2f}% | {r['rows']} | {r['rows_lower_bound']} | {r['ms_per_1k_samples']:.0f} |"
        )
    lines += [
        "",
        "`auto` (the default) takes whichever of BFD and subset-sum needs fewer rows for each buffer. "
        "`fixed_resolutions` cannot reach 98% with whole samples: they come in three sizes (≈1.14k, 2.2k and "
        "3.3k tokens on average); the fullest row any combination makes is ≈7.98k tokens (7 × 1.14k, 97%), and "
        "a row holding a 3.3k sample (a third of them) reaches at most ≈7.84k (4 × 1.14k + 3.3k, 96%). "
        "Shorter samples (lower resolution) or cutting samples across rows would be the way up there.",
    ]
    write_results(
        args.out, "packing", {"meta": meta, "results": results, **info.metadata()}, "\n".join(lines)
    )


if __name__ == "__main__":
    main()
