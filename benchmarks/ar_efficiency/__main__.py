"""``python -m benchmarks.ar_efficiency``: the command line (modes, overrides, --render, --add-timing)."""

from __future__ import annotations

import sys

if not __package__:
    sys.exit("run this benchmark as `python -m benchmarks.ar_efficiency` from the repository root")

import argparse
import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path

import benchmarks.ar_efficiency
from benchmarks.ar_efficiency.config import MODES, TOKENIZERS, BenchConfig
from benchmarks.ar_efficiency.data import load_run_tokenizers
from benchmarks.ar_efficiency.report import markdown, render, write
from benchmarks.ar_efficiency.run import interleaved_timing, run_benchmark
from benchmarks.ar_efficiency.summary import add_interleaved
from benchmarks.common import RESULTS


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog=f"python -m {__package__}",
        description=benchmarks.ar_efficiency.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--mode", choices=sorted(MODES), default="full")
    p.add_argument("--quick", action="store_true", help="same as --mode quick (< 5 min on 2 cores)")
    p.add_argument(
        "--smoke-test", action="store_true", help="same as --mode smoke_test (2 tokenizers x 2 steps)"
    )
    p.add_argument("--tokenizers", help=f"comma-separated subset of {','.join(TOKENIZERS)}")
    p.add_argument("--steps", type=int, help="optimizer steps per tokenizer (overrides the mode's)")
    p.add_argument("--out", type=Path, default=RESULTS, help="where the json / md / png go")
    p.add_argument(
        "--work-dir", type=Path, default=Path("runs/ar_efficiency"), help="smoke shards and run dirs"
    )
    p.add_argument("--render", type=Path, help="rewrite the .md and .png of this results JSON, then exit")
    p.add_argument(
        "--add-timing",
        type=Path,
        help="run the round-robin timing for this results JSON's runs, then render it",
    )
    p.add_argument("--timing-rounds", type=int, help="round-robin timing rounds (overrides the mode's)")
    p.add_argument("--structured", action="store_true",
                   help="evaluate under each tokenizer's packet grammar; results are ar_efficiency[_<mode>]_structured.*")  # fmt: skip
    p.add_argument("--smoke-dir", type=Path, help="smoke build to (re)use (default: <work-dir>/<mode>/smoke)")
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch CPU threads, 0 = torch's default (default: 1; gpu mode: 0). The tiny decoder's generation is "
        "per-op overhead: on the shared 2-core machine at load 12, 2 OpenMP threads made it 44x slower (333 vs 7.6 ms "
        "per token)",
    )
    args = p.parse_args(argv)
    import torch

    threads = torch.get_num_threads()
    wanted = args.threads if args.threads is not None else (0 if args.mode == "gpu" else 1)
    if wanted:
        torch.set_num_threads(wanted)
    try:
        return _run(args, p)
    finally:
        torch.set_num_threads(threads)  # a caller's process (a test) keeps its own setting


def _run(args: argparse.Namespace, p: argparse.ArgumentParser) -> int:
    if args.render:
        result = render(args.render)
        print(markdown(result))
        return 0
    if args.add_timing:
        result = json.loads(args.add_timing.read_text())
        bench = BenchConfig.from_result(result)
        if args.timing_rounds is not None:
            bench = dataclasses.replace(bench, timing_rounds=args.timing_rounds)
        work_dir = Path(result["recipe"]["output_dir"]).parent
        timing = interleaved_timing(
            load_run_tokenizers(result), bench, work_dir, Path(result["recipe"]["data"]["shard_dir"])
        )
        add_interleaved(result, timing)
        print(markdown(write(result, args.add_timing.parent, args.add_timing.stem)))
        return 0
    mode = "quick" if args.quick else "smoke_test" if args.smoke_test else args.mode
    bench = MODES[mode]
    if args.tokenizers:
        names = tuple(t.strip() for t in args.tokenizers.split(",") if t.strip())
        unknown = set(names) - set(TOKENIZERS)
        if unknown:
            p.error(f"unknown tokenizers {sorted(unknown)}; known: {','.join(TOKENIZERS)}")
        bench = dataclasses.replace(bench, tokenizers=names)
    if args.steps:
        bench = dataclasses.replace(bench, steps=args.steps, eval_every=min(bench.eval_every, args.steps))
    if args.timing_rounds is not None:
        bench = dataclasses.replace(bench, timing_rounds=args.timing_rounds)
    if args.structured:
        bench = dataclasses.replace(bench, structured=True)
    stem = ("ar_efficiency" if mode == "full" else f"ar_efficiency_{mode}") + (
        "_structured" if args.structured else ""
    )
    work_dir = args.work_dir / (mode + ("_structured" if args.structured else ""))
    result = run_benchmark(bench, out_dir=args.out, work_dir=work_dir, stem=stem, smoke_dir=args.smoke_dir)
    print(markdown(result))
    print(
        f"[ar_efficiency] wrote {args.out / stem}.json/.md and {', '.join(result['plots'])} in {result['total_s']:.0f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
