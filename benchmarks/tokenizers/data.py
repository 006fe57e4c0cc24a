"""The dev datasets, split by source episode and cut into chunks: what every method is fit on and measured on."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import RESULTS
from omnisat_train.episodes import Episode, chunk_episodes, load_dev_dataset
from omnisat_train.tokenizer.normalize import RunningStats

THROUGHPUT_BATCH = 4096

DATASETS: dict[str, dict[str, Any]] = {
    # name: registry sources pooled as one embodiment, chunk length T (steps), stride (steps), natural chunk length
    # (1 s of steps at the dataset's rate; the horizon sweep runs T = 10 / 20 / 50 and each natural T)
    "robosuite": {"sources": ["robosuite_panda", "robosuite_handover"], "T": 30, "stride": 10, "natural_T": 20},
    "puma": {"sources": ["puma_abb", "puma_kinova"], "T": 30, "stride": 10, "natural_T": 10},
    "myodm_wrist": {"sources": ["myodm_wrist"], "T": 30, "stride": 10, "natural_T": 50},
    # Held out: chose no default or grid value (robosuite and PUMA did; MyoDM wrist is reported and chose nothing
    # too). Adroit: human CyberGlove teleop, 28-D joint targets at 100 Hz; MyoDM hand: the wrist plus 23 finger joints.
    "adroit_door": {"sources": ["adroit_door"], "T": 30, "stride": 10, "natural_T": 100},
    "myodm_hand": {"sources": ["myodm_hand"], "T": 30, "stride": 10, "natural_T": 50},
    # smoke check only: 10-step episodes (no T = 30 window); 10 steps is the whole episode at 5 Hz
    "bridge": {"sources": ["bridge"], "T": 10, "stride": 2, "natural_T": 10},
}


def default_root() -> Path:
    """The dev data next to the checkout (``../shared/data``) or, on a user's clone, the bundled test slices."""
    repo = Path(__file__).resolve().parents[2]
    shared = repo.parent / "shared" / "data"
    return shared if shared.is_dir() else repo / "tests" / "data"


def study_parser(module: str, doc: str, datasets: str, quick: str) -> argparse.ArgumentParser:
    """The command line of a study over the dev datasets (``benchmarks.tokenizers.<module>``): ``--quick``,
    ``--datasets``, ``--root`` (:func:`default_root` when left out: ``args.root`` is always a Path) and ``--out``."""
    p = argparse.ArgumentParser(prog=f"python -m benchmarks.tokenizers.{module}", description=doc.split("\n")[0])
    p.add_argument("--quick", action="store_true", help=quick)
    p.add_argument("--datasets", default=datasets)
    p.add_argument("--root", type=Path, default=default_root(), help="dev data folder (default: ../shared/data, "
                   "else tests/data)")  # fmt: skip
    p.add_argument("--out", default=str(RESULTS))
    return p


def study_splits(args: argparse.Namespace) -> Iterator[tuple[str, dict[str, Any]]]:
    """A study's datasets as ``(name, split)``: ``--datasets`` (robosuite alone with ``--quick``) under ``--root``,
    those whose data is missing skipped (:func:`load_or_skip`), under one BLAS thread while the caller works on each
    (the studies' numpy hot loops; the limit is lifted when the last one is done)."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1, "blas"):
        for name in ["robosuite"] if args.quick else args.datasets.split(","):
            data = load_or_skip(name, args.root)
            if data is not None:
                yield name, data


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


def load_or_skip(name: str, root: Path, horizon: int | None = None) -> dict[str, Any] | None:
    """:func:`load_split`, announced; ``None`` (the reason on stderr) where the data is missing or too short."""
    label = name if horizon is None else f"{name} T={horizon}"
    try:
        data = load_split(name, root, horizon=horizon)
    except ValueError as e:
        print(f"skip {label}: {e}", file=sys.stderr)
        return None
    print(f"== {label}: {data['split']}", flush=True)
    return data


def throughput_batch(data: dict) -> np.ndarray:
    """``THROUGHPUT_BATCH`` distinct T-step windows of the train episodes (stride 1, a fixed random pick; tiled
    only when a dataset has fewer windows). Tiling the few test chunks would time the BPE's word cache, not BPE."""
    if "_throughput_batch" not in data:
        windows, _ = chunk_episodes(data["train"], data["T"], 1)
        rng = np.random.default_rng(0)
        pick = rng.permutation(len(windows))[:THROUGHPUT_BATCH]
        data["_throughput_batch"] = np.resize(windows[pick], (THROUGHPUT_BATCH, *windows.shape[1:]))
    return data["_throughput_batch"]
