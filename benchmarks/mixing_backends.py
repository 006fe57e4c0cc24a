"""Which streaming backend mixes embodiments: webdataset RandomMix, ``datasets.interleave_datasets``, or an index.

All three read the same pretokenized smoke shards (built from the bundled real data) and hand out decoded
:class:`~omnisat_train.core.records.TokenizedEpisode` records 4:1 robot:human. Measured: decoded samples/s in one
process, the realized robot share, and whether a stream restored from a state saved after k samples continues
with the same samples (in one process; across DataLoader workers none of the library states apply without
torchdata's StatefulDataLoader, which is not a dependency here).

    python -m benchmarks.mixing_backends [--draws 3000] [--episodes-per-shard 64] [--out benchmarks/results]
"""

from __future__ import annotations

import sys

if not __package__:
    sys.exit("run this benchmark as `python -m benchmarks.mixing_backends` from the repository root")

import argparse
import itertools
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.common import RESULTS, RunInfo, write_results
from omnisat_train.data.mixing import MixtureStream, load_mixture
from omnisat_train.data.shard_format import decode_episode
from omnisat_train.smoke.build import build_smoke_shards

WEIGHTS = (4, 1)


def _tars(root: Path, emb: str) -> list[str]:
    return sorted(str(p) for p in (root / emb).glob("shard-*.tar"))


def bench_webdataset(root: Path, draws: int) -> dict:
    import webdataset as wds

    def source(emb: str, seed: int):
        return wds.WebDataset(
            _tars(root, emb), resampled=True, shardshuffle=False, seed=seed, empty_check=False
        )

    mix = wds.RandomMix([source("robot", 0), source("human", 1)], probs=list(WEIGHTS), longest=True)
    t0 = time.perf_counter()
    robot = 0
    for sample in itertools.islice(iter(mix), draws):
        ep = decode_episode({k: v for k, v in sample.items() if not k.startswith("__")})
        robot += ep.embodiment == "robot"
    dt = time.perf_counter() - t0
    return {"samples_per_s": draws / dt, "robot_share": robot / draws, "exact_resume": False,
            "resume_note": "no state_dict; RandomMix uses the global `random` module"}  # fmt: skip


def bench_datasets(root: Path, draws: int) -> dict:
    import datasets

    datasets.config.SLEEP_TIME_ON_THREADS_SHUTDOWN = 0  # 5 s sleep per stopped stream otherwise
    datasets.disable_progress_bars()

    def source(emb: str):
        ds = datasets.load_dataset(
            "webdataset", data_files={"train": _tars(root, emb)}, split="train", streaming=True
        )
        return ds.repeat(None)

    def make():
        return datasets.interleave_datasets(
            [source("robot"), source("human")], probabilities=[w / sum(WEIGHTS) for w in WEIGHTS], seed=0,
            stopping_strategy="first_exhausted",
        )  # fmt: skip

    def to_episode(row: dict):
        # The HF webdataset builder decodes .npy members to (nested) lists and json to dicts; re-encode to bytes
        # is what it would take to reuse decode_episode, so rebuild the arrays directly.
        return row["json"]["embodiment"], {k: np.asarray(v) for k, v in row.items() if k.endswith("npy")}

    mix = make()
    t0 = time.perf_counter()
    robot = 0
    for row in itertools.islice(iter(mix), draws):
        emb, _ = to_episode(row)
        robot += emb == "robot"
    dt = time.perf_counter() - t0

    a = make()
    it = iter(a)
    for _ in range(50):
        next(it)
    state = a.state_dict()
    want = [row["__key__"] for row in itertools.islice(it, 20)]
    b = make()
    b.load_state_dict(state)
    got = [row["__key__"] for row in itertools.islice(iter(b), 20)]
    return {"samples_per_s": draws / dt, "robot_share": robot / draws, "exact_resume": want == got,
            "resume_note": "IterableDataset.state_dict in one process; workers need torchdata StatefulDataLoader"}  # fmt: skip


def bench_index(root: Path, draws: int) -> dict:
    mixture = load_mixture("cpu_smoke")
    stream = MixtureStream(mixture, root)
    t0 = time.perf_counter()
    robot = sum(d.episode.embodiment == "robot" for d in itertools.islice(stream, draws))
    dt = time.perf_counter() - t0
    a = MixtureStream(mixture, root)
    list(itertools.islice(a, 50))
    state = a.state_dict()
    want = [(d.source, d.index) for d in itertools.islice(a, 20)]
    b = MixtureStream(mixture, root)
    b.load_state_dict(state)
    got = [(d.source, d.index) for d in itertools.islice(b, 20)]
    return {"samples_per_s": draws / dt, "robot_share": robot / draws, "exact_resume": want == got,
            "resume_note": "counters per consumer; exact across ranks and DataLoader workers (MixtureLoader)"}  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--draws", type=int, default=3000)
    p.add_argument(
        "--episodes-per-shard",
        type=int,
        default=64,
        help="shard size of the smoke build (tiny shards penalize the shard-streaming backends)",
    )
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args()
    info = RunInfo.start()
    with tempfile.TemporaryDirectory() as tmp:
        os.environ.setdefault("HF_HOME", str(Path(tmp) / "hf"))
        root = build_smoke_shards(Path(tmp) / "smoke", episodes_per_shard=args.episodes_per_shard).shards
        results = {
            "webdataset.RandomMix": bench_webdataset(root, args.draws),
            "datasets.interleave_datasets": bench_datasets(root, args.draws),
            "omnisat_train.data.mixing (indexed tars)": bench_index(root, args.draws),
        }
    report = {
        "benchmark": "mixing_backends",
        "draws": args.draws,
        "episodes_per_shard": args.episodes_per_shard,
        **info.metadata(),
        "results": results,
    }
    lines = ["| backend | decoded samples/s (1 process) | robot share (target 0.800) | exact resume |",
             "| --- | ---: | ---: | --- |"]  # fmt: skip
    for name, r in results.items():
        lines.append(f"| {name} | {r['samples_per_s']:.0f} | {r['robot_share']:.3f} | "
                     f"{'yes' if r['exact_resume'] else 'no'} ({r['resume_note']}) |")  # fmt: skip
    table = "\n".join(lines)
    write_results(args.out, "mixing_backends", report, table)
    print(table)


if __name__ == "__main__":
    main()
