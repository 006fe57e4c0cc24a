"""``python -m benchmarks.tokenizers``: the command line and the sweeps it runs."""

from __future__ import annotations

import sys

if not __package__:
    sys.exit("run this benchmark as `python -m benchmarks.tokenizers` from the repository root")

import argparse
import dataclasses
import time
from pathlib import Path

import benchmarks.tokenizers
from benchmarks.common import RESULTS, RunInfo
from benchmarks.tokenizers import measure as measuring
from benchmarks.tokenizers.data import DATASETS, default_root, load_or_skip
from benchmarks.tokenizers.methods import (
    consistency_run,
    fit_omnisat,
    fit_pooled,
    fit_speed,
    klt_grid,
    klt_traj_grid,
    omnisat_grid,
    omnisat_record,
    run_baselines,
    run_omnisat_grid,
    synthetic_fast_check,
    throughput_run,
)
from benchmarks.tokenizers.report import merge_records, write_outputs


def main() -> None:
    p = argparse.ArgumentParser(
        prog=f"python -m {__package__}",
        description=benchmarks.tokenizers.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--quick", action="store_true", help="CI-sized run (< 5 min on 2 cores)")
    p.add_argument("--root", type=Path, default=default_root(),
                   help="folder with the dev datasets (default: ../shared/data where it exists, else the bundled "
                   "tests/data slices)")  # fmt: skip
    p.add_argument("--datasets", default=None, help="comma-separated subset of " + ",".join(DATASETS))
    p.add_argument("--methods", default="fast,beast,binning,omnisat", help="comma-separated method families")
    p.add_argument("--sweeps", default="grid,pooled,horizon,consistency,speed",
                   help="full-run parts: grid (every method per dataset), pooled (one OmniSAT over all datasets), "
                   "horizon (T = 10/20/50 and the natural T for OmniSAT and FAST), klt (the KLT + scalar quantizer's step x control points fronts), klt-traj (the same, orthonormal in the trajectory's space: the default's family), consistency (the default fitted at T on shorter chunks and decoded at 2T-1), speed (fit on 1M chunks), throughput (encode/decode "
                   "rates of FAST and OmniSAT back to back in the default environment (torch threads left as they are); not in the default list: run it alone)")  # fmt: skip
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
    if args.threads and args.sweeps != "throughput":  # throughput: the user's default environment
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
    info = RunInfo.start()
    partial = args.out / f"tokenizers{tag}.partial.jsonl"  # this run's records as made; removed once written
    partial.unlink(missing_ok=True)
    measuring.PARTIAL = partial

    records: list[dict] = []
    if args.merge:
        records = merge_records([args.out / f"tokenizers{tag}.json", *map(Path, args.merge.split(","))])
        write_outputs(records, args, tag, info)
        return
    if "fast" in methods and "grid" in sweeps and only is None:
        records += synthetic_fast_check()
    datas = {}
    for name in names:
        data = load_or_skip(name, args.root)
        if data is None:
            continue
        datas[name] = data
        if "grid" in sweeps:
            records += run_baselines(data, args.quick, methods, only)
            if "omnisat" in methods and name != "bridge" and (not args.quick or name == "robosuite"):
                records += run_omnisat_grid(data, args.quick, steps, only)
        if "klt" in sweeps and "omnisat" in methods and name != "bridge":
            records += run_omnisat_grid(data, args.quick, steps, only, grid=klt_grid(steps, data["T"]))
        if "klt-traj" in sweeps and "omnisat" in methods and name != "bridge":
            records += run_omnisat_grid(data, args.quick, steps, only, grid=klt_traj_grid(steps, data["T"]))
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
                    omnisat_record(d, label.replace("OmniSAT", "OmniSAT-pooled"), grid[label], tok, fit_s)
                )
    if not args.quick and "horizon" in sweeps:
        for name in [n for n in names if n != "bridge"]:
            for T in sorted({10, 20, 50, DATASETS[name]["natural_T"]}):  # Adroit's natural T is 100
                data = load_or_skip(name, args.root, horizon=T)
                if data is None:
                    continue
                if "fast" in methods:
                    records += run_baselines(
                        data, False, {"fast"}, {"FAST s10 v2048", "FAST s20 v2048", "FAST-dofmajor s10 v2048"}
                    )
                if "omnisat" in methods:
                    grid = dict(omnisat_grid(False, steps, T))
                    for label in args.horizon_omnisat.split(","):
                        cfg = dataclasses.replace(grid[label], chunk_len=T)
                        tok, fit_s = fit_omnisat(data, cfg)
                        records.append(omnisat_record(data, label, cfg, tok, fit_s))
    if not args.quick and "omnisat" in methods and "speed" in sweeps and "robosuite" in datas:
        # Throughput of FAST and OmniSAT back to back in one quiet process (the grid's numbers share the CPU).
        records += run_baselines(
            datas["robosuite"], False, {"fast"}, {"FAST s10 v2048", "FAST-dofmajor s10 v2048"}
        )
        records.append(fit_speed(datas["robosuite"]))

    if not args.quick and "omnisat" in methods and "consistency" in sweeps:
        for name in [n for n in datas if n != "bridge"]:
            records += consistency_run(datas[name], args.root, steps)

    if not args.quick and "throughput" in sweeps and "robosuite" in datas:
        records += throughput_run(datas["robosuite"])

    write_outputs(records, args, tag, info)
    partial.unlink(missing_ok=True)
    print(f"wrote {args.out}/tokenizers{tag}.* in {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
