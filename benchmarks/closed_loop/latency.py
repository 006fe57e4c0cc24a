"""Inference latency per chunk of trained policies, measured side by side on the same observations.

    python -m benchmarks.closed_loop.latency --work runs/closed_loop            # every cached cell's last checkpoint
    python -m benchmarks.closed_loop.latency --work W --cells fast_seed1_...,omnisat_seed0_...

The closed-loop evaluator's milliseconds per chunk come from rollouts: each policy is timed on the episodes it
happens to play, batches thin out as episodes end (a policy that fails more keeps more single-episode re-plans),
and cells trained hours apart see different machine load. Here every policy decodes the *same* observations
(unseen expert episodes' states, every re-plan step), at batch 1 (one robot) and at the evaluator's batch, the
policies taking turns round by round so that drift in the machine's speed reaches all of them alike. Reported:
milliseconds per chunk (total time / chunks, median over rounds), tokens per chunk, and the share of valid packets.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.closed_loop.run import CellResult
from benchmarks.common import RunInfo, write_results


def _args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m benchmarks.closed_loop.latency", description=__doc__.split("\n")[0])
    p.add_argument("--work", required=True, help="the closed-loop benchmark's work folder (cells/, runs/)")
    p.add_argument("--cells", default=None, help="cell names (comma-separated; default: every cell under cells/)")
    p.add_argument("--tasks", default="reach-v3,push-v3,pick-place-v3")
    p.add_argument("--episodes", type=int, default=2, help="unseen expert episodes per task")
    p.add_argument("--stride", type=int, default=8, help="an observation every N steps (the evaluator re-plans every 8)")
    p.add_argument("--batch-sizes", default="1,10")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", required=True)
    p.add_argument("--name", default="closed_loop_latency")
    return p.parse_args(argv)


def observations(tasks: list[str], episodes: int, stride: int) -> list[dict[str, Any]]:
    """Observations of unseen expert episodes (the diagnosis's seeds), one every ``stride`` steps: the state and the
    default camera's frame (:func:`for_policy` drops the frame for a state-only policy)."""
    from benchmarks.closed_loop.diagnose import validation_episodes
    from omnisat_train.sim.demos import CAMERA_KEY, EMBODIMENT
    from omnisat_train.sim.pipeline import SimDataConfig

    view = CAMERA_KEY.format(SimDataConfig.camera)
    out = []
    for ep in validation_episodes(tasks, episodes, image_size=SimDataConfig.image_size, camera=SimDataConfig.camera):
        out += [{"embodiment": EMBODIMENT, "instruction": ep["instruction"], "state": ep["state"][t],
                 "images": {view: ep["images"][t]}} for t in range(0, len(ep["actions"]), stride)]  # fmt: skip
    return out


def for_policy(policy: Any, obs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """``obs`` as ``policy`` takes them: without frames when its embodiment has no camera."""
    if policy.embodiments[obs[0]["embodiment"]].camera_views:
        return obs
    return [{**o, "images": {}} for o in obs]


def time_policy(policy: Any, obs: list[dict[str, Any]], batch: int) -> dict[str, float]:
    """One pass over ``obs`` in batches of ``batch``: wall time per chunk, tokens per chunk, valid share."""
    seconds, tokens, valid = 0.0, [], []
    for i in range(0, len(obs), batch):
        t0 = time.perf_counter()
        outs = policy.infer_batch(obs[i : i + batch])
        seconds += time.perf_counter() - t0
        tokens += [o.num_tokens for o in outs]
        valid += [o.valid for o in outs]
    return {"ms_per_chunk": 1e3 * seconds / len(obs), "tokens_per_chunk": float(np.mean(tokens)),
            "valid": float(np.mean(valid))}  # fmt: skip


def main(argv: list[str] | None = None) -> dict[str, Any]:
    from threadpoolctl import threadpool_limits

    from omnisat_train.policy import Policy

    a = _args(argv)
    info = RunInfo.start()
    work = Path(a.work)
    names = a.cells.split(",") if a.cells else sorted(p.stem for p in (work / "cells").glob("*.json"))
    if not names:
        raise SystemExit(f"no cells under {work / 'cells'}")
    policies = {}
    for name in names:
        cell = CellResult(**json.loads((work / "cells" / f"{name}.json").read_text()))
        policies[name] = (cell, Policy.from_pretrained(cell.last_checkpoint(work), device=a.device))
    batches = [int(b) for b in a.batch_sizes.split(",")]
    with threadpool_limits(1, "blas"):  # as in the closed-loop evaluation
        obs = observations(a.tasks.split(","), a.episodes, a.stride)
        feeds = {name: for_policy(policy, obs) for name, (_, policy) in policies.items()}
        for name, (_, policy) in policies.items():  # warm-up: first-call allocations and lazy imports
            time_policy(policy, feeds[name][: max(batches)], max(batches))
        runs: dict[tuple[str, int], list[dict[str, float]]] = {}
        for _ in range(a.rounds):  # policies take turns within a round
            for name, (_, policy) in policies.items():
                for b in batches:
                    runs.setdefault((name, b), []).append(time_policy(policy, feeds[name], b))
    rows = []
    for (name, b), rs in runs.items():
        cell = policies[name][0]
        rows.append({"cell": name, "tokenizer": cell.tokenizer, "seed": cell.seed, "step": cell.steps[-1],
                     "batch": b, "ms_per_chunk": float(np.median([r["ms_per_chunk"] for r in rs])),
                     "ms_per_chunk_rounds": [round(r["ms_per_chunk"], 2) for r in rs],
                     "tokens_per_chunk": rs[0]["tokens_per_chunk"], "valid": rs[0]["valid"]})  # fmt: skip
    result = {**info.metadata(), "observations": len(obs), "rounds": a.rounds, "rows": rows}
    table = ["| policy | seed | step | batch | ms / chunk (median of rounds) | rounds | tokens / chunk | valid |",
             "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in sorted(rows, key=lambda r: (r["batch"], r["tokenizer"], r["seed"])):
        table.append(f"| {r['tokenizer']} | {r['seed']} | {r['step']} | {r['batch']} | {r['ms_per_chunk']:.1f} | "
                     + " / ".join(f"{x:.1f}" for x in r["ms_per_chunk_rounds"])
                     + f" | {r['tokens_per_chunk']:.2f} | {r['valid']:.2f} |")  # fmt: skip
    md = f"{len(obs)} observations (unseen expert episodes' states), {a.rounds} rounds, policies in turn:\n\n"
    write_results(Path(a.out), a.name, result, md + "\n".join(table))
    print("\n".join(table))
    return result


if __name__ == "__main__":
    main()
