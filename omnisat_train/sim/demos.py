"""Expert demonstrations -> a LeRobot dataset (so the data opens in LeRobot's own tools too).

Each task's scripted expert runs on seeded layouts ``seed_base + i``; every step records the camera frame, the
compact state (:data:`~omnisat_train.sim.metaworld.STATE_DIMS`) and the action, and the task's instruction becomes
the LeRobot task string. Only successful episodes are kept (the report says how many were dropped).

``action_noise`` (DART, Laskey et al. 2017) perturbs the *executed* action with Gaussian noise while the *recorded*
action stays the expert's clean one, so the demonstrations show how to recover from small drifts a learned policy
will make; 0 records the expert's own trajectory.

``frames=False`` records no camera frames, for state-only runs. Rendering and encoding the video are ~90% of the
recording time: on box-close-v3, 22 expert runs of ~124 steps took 45 s with 64x64 frames and 4 s without. Such a
dataset has no image feature, and a run that asks for images refuses it (``omnisat_train.sim.pipeline``).

``tail_steps``: the expert keeps acting for that many steps after the task first succeeds, and those steps are
recorded too. A training sample needs the whole action chunk after its keyframe, so without a tail no sample
starts in the last chunk before success: the final approach is never trained, and a policy stalls just short of
the goal (measured: an MLP on reach stops at 0.050-0.051 m from the goal where success needs 0.05; 0.64 success
without a tail, 1.00 with a 16-step one, `docs/closed_loop.md`). Set it to at least the chunk length.
"""

from __future__ import annotations

import itertools
import multiprocessing
import os
import time
from collections import deque
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from contextlib import closing
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from omnisat_train.atomic import atomic_write_json
from omnisat_train.sim.metaworld import ACTION_DIM, EXPERT_AIMS, FPS, STATE_DIMS, MetaWorldTask, check_task

CAMERA_KEY = "observation.images.{}"
STATE_KEY = "observation.state"
ROBOT_TYPE = "sawyer"
EMBODIMENT = "metaworld"


@dataclass
class DemoEpisode:
    task: str
    instruction: str
    seed: int
    images: np.ndarray
    """``[T, H, W, 3]`` uint8 (``[T, 0, 0, 3]`` when recorded without frames)."""
    state: np.ndarray
    """``[T, S]`` float32."""
    actions: np.ndarray
    """``[T, 4]`` float32: the expert's action at each recorded step."""


@dataclass
class DemoReport:
    root: str
    tasks: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Per task: kept, dropped (failed), mean steps, seconds."""
    seconds: float = 0.0


def rollout_expert(task: MetaWorldTask, seed: int, *, action_noise: float = 0.0, tail_steps: int = 0,
                   frames: bool = True) -> tuple[DemoEpisode, bool]:  # fmt: skip
    """One expert episode on layout ``seed``, until the first success plus ``tail_steps`` more steps (or until
    ``max_steps`` without success); ``(episode, success)``. ``frames=False`` renders nothing."""
    if tail_steps < 0:
        raise ValueError(f"tail_steps must be >= 0, got {tail_steps}")
    rng = np.random.default_rng(seed)
    obs = task.reset(seed, render=frames)
    images, states, actions = [], [], []
    ok, after = False, 0
    while True:
        a = task.expert_action()
        images.append(obs.image)
        states.append(obs.state)
        actions.append(np.clip(a, -1.0, 1.0))
        executed = a + rng.normal(0.0, action_noise, size=ACTION_DIM) if action_noise else a
        obs, success, done = task.step(np.clip(executed, -1.0, 1.0), render=frames)
        ok = ok or success
        if ok:  # past the first success `done` is always true: the tail counts its own steps
            if after == tail_steps:
                break
            after += 1
        elif done:
            break
    ep = DemoEpisode(task.task, task.instruction, seed, np.stack(images), np.stack(states).astype(np.float32),
                     np.stack(actions).astype(np.float32))  # fmt: skip
    return ep, ok


def default_workers() -> int:
    """Processes for recording demonstrations: the CPUs this process may use, at most 8."""
    return max(1, min(len(os.sched_getaffinity(0)), 8))


_worker_task: MetaWorldTask | None = None
"""The environment of a recording worker process (:func:`_expert_runs`)."""


def _init_worker(task_kwargs: dict[str, Any]) -> None:
    global _worker_task
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)  # a worker's numpy work is tiny; BLAS threads would only fight the other workers
    _worker_task = MetaWorldTask(**task_kwargs)


def _rollout_in_worker(seed: int, rollout: dict[str, Any]) -> tuple[DemoEpisode, bool]:
    assert _worker_task is not None
    return rollout_expert(_worker_task, seed, **rollout)


def _expert_runs(task_kwargs: dict[str, Any], seed_base: int, workers: int,
                 rollout: dict[str, Any]) -> Iterator[tuple[DemoEpisode, bool]]:  # fmt: skip
    """Expert episodes on layouts ``seed_base``, ``seed_base + 1``, ... in that order, for as long as the caller
    reads. With ``workers > 1`` they are rolled out in that many processes, a few seeds ahead of the reader; an
    episode depends on its seed only, so the output is the same as with one process (a test checks it)."""
    if workers <= 1:
        with MetaWorldTask(**task_kwargs) as task:
            for seed in itertools.count(seed_base):
                yield rollout_expert(task, seed, **rollout)
        return
    # spawn, not fork: a forked child would inherit the parent's MuJoCo / EGL state.
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), initializer=_init_worker,
                               initargs=(task_kwargs,))  # fmt: skip
    try:
        seeds = itertools.count(seed_base)
        ahead = deque(pool.submit(_rollout_in_worker, next(seeds), rollout) for _ in range(2 * workers))
        while True:
            result = ahead.popleft().result()
            ahead.append(pool.submit(_rollout_in_worker, next(seeds), rollout))
            yield result
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _record_task(writer: Any, name: str, episodes: int, bar: Any, *, view: str | None, seed_base: int,
                 image_size: int, camera: str, max_steps: int, action_noise: float, tail_steps: int,
                 expert_aim: str, workers: int) -> dict[str, Any]:  # fmt: skip
    kept, dropped, steps, t0 = 0, 0, [], time.perf_counter()
    task_kwargs = {"task": name, "image_size": image_size, "camera": camera, "max_steps": max_steps,
                   "expert_aim": expert_aim}  # fmt: skip
    rollout = {"action_noise": action_noise, "tail_steps": tail_steps, "frames": view is not None}
    with closing(_expert_runs(task_kwargs, seed_base, workers, rollout)) as runs:
        for ep, ok in runs:
            if not ok:
                dropped += 1
                if dropped > episodes:
                    raise RuntimeError(f"{name}: the expert failed {dropped} of {kept + dropped} episodes")
                continue
            data = {STATE_KEY: ep.state, "action": ep.actions} | ({view: ep.images} if view is not None else {})
            writer.add_episode(data, task=ep.instruction)
            kept += 1
            steps.append(len(ep.actions))
            bar.update(1)
            if kept == episodes:
                break
    return {"kept": kept, "dropped": dropped, "mean_steps": float(np.mean(steps)),
            "seconds": round(time.perf_counter() - t0, 2)}  # fmt: skip


def record_demos(
    tasks: Sequence[str],
    episodes_per_task: int,
    out_dir: str | Path,
    *,
    seed_base: int = 0,
    image_size: int = 64,
    camera: str = "corner",
    max_steps: int = 200,
    action_noise: float = 0.0,
    tail_steps: int = 16,
    expert_aim: str = "fingertips",
    frames: bool = True,
    workers: int = 1,
    progress: bool = True,
) -> DemoReport:
    """Record ``episodes_per_task`` successful expert episodes of each task into a LeRobot dataset at
    ``out_dir`` (written atomically: the folder appears complete or not at all), each with ``tail_steps`` steps
    after its first success (keep it at least the training chunk length: see the module docstring); ``expert_aim``
    is where the experts steer (:data:`omnisat_train.sim.metaworld.EXPERT_AIMS`); ``frames=False`` records the
    state and actions only (the module docstring has the cost). ``workers`` processes roll the experts out (the
    dataset is the same for any number: each episode depends on its seed only; on 2 cores 40 push-v3 demos with frames
    took 44 s in one process and 27 s with 2). The workers are spawned, and spawned processes re-import the main
    module: from a script of your own, call this under ``if __name__ == "__main__":`` (the CLI and benchmarks do)."""
    from omnisat_train.episodes.lerobot_write import LeRobotWriter

    if episodes_per_task < 1:
        raise ValueError(f"episodes_per_task must be >= 1, got {episodes_per_task}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if expert_aim not in EXPERT_AIMS:
        raise ValueError(f"expert_aim must be one of {EXPERT_AIMS}, got {expert_aim!r}")
    for name in tasks:  # here, not in a worker process, and before any task is recorded
        check_task(name)
    t0 = time.perf_counter()
    view = CAMERA_KEY.format(camera) if frames else None
    video = {"dtype": "video", "shape": [image_size, image_size, 3], "names": ["height", "width", "channels"]}
    features = {
        **({view: video} if view is not None else {}),
        STATE_KEY: {"dtype": "float32", "shape": [len(STATE_DIMS)], "names": None},
        "action": {"dtype": "float32", "shape": [ACTION_DIM], "names": ["dx", "dy", "dz", "gripper"]},
    }
    report = DemoReport(root=str(out_dir))
    bar = tqdm(total=episodes_per_task * len(tasks), desc="expert demos", unit="ep", disable=not progress,
               dynamic_ncols=True)  # fmt: skip
    # The dataset folder appears when the block ends without an error (LeRobotWriter publishes atomically).
    with LeRobotWriter(out_dir, fps=int(FPS), robot_type=ROBOT_TYPE, features=features) as writer:
        for name in tasks:
            report.tasks[name] = _record_task(writer, name, episodes_per_task, bar, view=view, seed_base=seed_base,
                                              image_size=image_size, camera=camera, max_steps=max_steps,
                                              action_noise=action_noise, tail_steps=tail_steps,
                                              expert_aim=expert_aim, workers=workers)  # fmt: skip
    bar.close()
    report.seconds = round(time.perf_counter() - t0, 2)
    atomic_write_json(Path(out_dir) / "meta" / "omnisat_demos.json", {
        **asdict(report), "action_noise": action_noise, "tail_steps": tail_steps, "expert_aim": expert_aim, "seed_base": seed_base,
        "frames": frames, "workers": workers, "camera": camera, "image_size": image_size})  # fmt: skip
    return report
