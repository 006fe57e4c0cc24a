"""Which Meta-World tasks leave the calibration baseline headroom: expert success and a state MLP's closed-loop
success per task, each task on its own.

    python -m benchmarks.closed_loop.headroom                           # every Meta-World v3 task, ~25 min on 2 cores
    python -m benchmarks.closed_loop.headroom --tasks box-close-v3,basketball-v3 --demos 100 --episodes 30

On reach / push / pick-place the MLP behaviour-cloning baseline (``bc.py``) succeeds in every episode, so no policy
can beat it there (``docs/closed_loop.md``). This screen records ``--demos`` frame-free expert demonstrations per
task (the benchmark's settings: fingertip aim, a 16-step tail), fits the same MLP on that task alone and runs it in
the same closed loop on ``--episodes`` unseen layouts. Tasks are screened with the baseline only, so the harder set
is chosen before any token policy has seen them.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import RESULTS, RunInfo, write_results


def _args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m benchmarks.closed_loop.headroom", description=__doc__.split("\n")[0])
    p.add_argument("--tasks", default="all", help="Meta-World tasks, comma-separated, or all")
    p.add_argument("--demos", type=int, default=100, help="expert episodes per task the MLP learns from")
    p.add_argument("--episodes", type=int, default=30, help="unseen layouts per task in closed loop")
    p.add_argument("--out", default=str(RESULTS))
    p.add_argument("--name", default="closed_loop_headroom")
    return p.parse_args(argv)


@dataclass
class _StateEpisode:
    """What :class:`~benchmarks.closed_loop.bc.BCPolicy` reads of an episode, without frames."""

    state: np.ndarray
    actions: np.ndarray
    instruction: str
    frames: None = None

    def __len__(self) -> int:
        return len(self.actions)


def screen_task(task: str, demos: int, episodes: int) -> dict[str, Any]:
    """Expert success over the seeds it took to get ``demos`` successes, and the MLP's closed-loop success."""
    from benchmarks.closed_loop.bc import BCPolicy
    from omnisat_train.sim.closed_loop import ClosedLoopConfig, evaluate_closed_loop
    from omnisat_train.sim.demos import CAMERA_KEY, EMBODIMENT, rollout_expert
    from omnisat_train.sim.metaworld import MetaWorldTask
    from omnisat_train.sim.pipeline import SimDataConfig

    cfg, t0 = SimDataConfig(), time.perf_counter()
    kept: list[_StateEpisode] = []
    failed = 0
    with MetaWorldTask(task, expert_aim=cfg.expert_aim) as env:
        seed = 0
        while len(kept) < demos and failed <= demos:
            ep, ok = rollout_expert(env, seed, tail_steps=cfg.demo_tail_steps, frames=False)
            seed += 1
            if ok:
                kept.append(_StateEpisode(ep.state, ep.actions, ep.instruction))
            else:
                failed += 1
    row: dict[str, Any] = {"task": task, "expert_success": len(kept) / (len(kept) + failed),
                           "expert_steps": float(np.mean([len(e) for e in kept])) if kept else None}  # fmt: skip
    if len(kept) < demos:  # the expert fails more often than it succeeds: no baseline to screen
        return row | {"mlp_success": None, "mlp_steps": None, "seconds": round(time.perf_counter() - t0, 1)}
    bc = BCPolicy(kept, horizon=cfg.chunk_steps, stride=cfg.keyframe_stride_steps, view=CAMERA_KEY.format(cfg.camera),
                  embodiment=EMBODIMENT, use_images=False)  # fmt: skip
    loop = ClosedLoopConfig(tasks=(task,), episodes=episodes, videos_per_task=0)
    # Its own environments, closed after the task (each is ~115 MB: fifty tasks' would not fit).
    r = evaluate_closed_loop(bc, loop, embodiment=EMBODIMENT, progress=False).tasks[task]
    return row | {"mlp_success": r.success_rate, "mlp_steps": r.mean_episode_steps,
                  "seconds": round(time.perf_counter() - t0, 1)}  # fmt: skip


def _table(rows: list[dict[str, Any]], demos: int, episodes: int) -> str:
    def f(x: float | None, spec: str) -> str:
        return "-" if x is None else format(x, spec)

    lines = [f"{demos} expert demonstrations per task (fingertip aim, 16-step tail), the state MLP trained on that task "
             f"alone, {episodes} unseen layouts in closed loop; lowest MLP success first (-: the expert failed too "
             "often to record them):", "",
             "| task | expert success | expert steps | MLP success | MLP steps |", "|---|---|---|---|---|"]  # fmt: skip
    for r in sorted(rows, key=lambda r: (-1.0 if r["mlp_success"] is None else r["mlp_success"], r["task"])):
        lines.append(f"| {r['task']} | {r['expert_success']:.2f} | {f(r['expert_steps'], '.0f')} | "
                     f"{f(r['mlp_success'], '.2f')} | {f(r['mlp_steps'], '.0f')} |")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    from threadpoolctl import threadpool_limits
    from tqdm.auto import tqdm

    import omnisat_train.sim  # noqa: F401  (sets MUJOCO_GL before MuJoCo is imported)

    a = _args(argv)
    info = RunInfo.start()
    if a.tasks == "all":
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE as envs

        tasks = sorted(k.removesuffix("-goal-observable") for k in envs)
    else:
        tasks = a.tasks.split(",")
    t0, rows = time.perf_counter(), []
    with threadpool_limits(1, "blas"):  # numpy's BLAS threads fight torch's on small machines
        for task in tqdm(tasks, desc="tasks", unit="task", dynamic_ncols=True):
            rows.append(screen_task(task, a.demos, a.episodes))
    result = {**info.metadata(), "demos": a.demos, "episodes": a.episodes, "rows": rows,
              "seconds": round(time.perf_counter() - t0, 1)}  # fmt: skip
    table = _table(rows, a.demos, a.episodes)
    write_results(Path(a.out), a.name, result, table)
    print(table)
    return result


if __name__ == "__main__":
    main()
