"""Expert demonstrations -> a LeRobot dataset (so the data opens in LeRobot's own tools too).

Each task's scripted expert runs on seeded layouts ``seed_base + i``; every step records the camera frame, the
compact state (:data:`~omnisat_train.sim.metaworld.STATE_DIMS`) and the action, and the task's instruction becomes
the LeRobot task string. Only successful episodes are kept (the report says how many were dropped).

``action_noise`` (DART, Laskey et al. 2017) perturbs the *executed* action with Gaussian noise while the *recorded*
action stays the expert's clean one, so the demonstrations show how to recover from small drifts a learned policy
will make; 0 records the expert's own trajectory.

``frames=False`` records no camera frames, for state-only runs: rendering and encoding the video are ~90% of the
recording time (measured on box-close-v3, 22 expert runs of ~124 steps: 45 s with 64x64 frames, 4 s without). Such a dataset has no
image feature, and a run that asks for images refuses it (``omnisat_train.sim.pipeline``).

``tail_steps``: the expert keeps acting for that many steps after the task first succeeds, and those steps are
recorded too. A training sample needs the whole action chunk after its keyframe, so without a tail no sample
starts in the last chunk before success: the final approach is never trained, and a policy stalls just short of
the goal (measured: an MLP on reach stops at 0.050-0.051 m from the goal where success needs 0.05; 0.64 success
without a tail, 1.00 with a 16-step one, `docs/closed_loop.md`). Set it to at least the chunk length.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from omnisat_train.atomic import atomic_write_json
from omnisat_train.sim.metaworld import ACTION_DIM, FPS, STATE_DIMS, MetaWorldTask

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


def _record_task(writer: Any, name: str, episodes: int, bar: Any, *, view: str | None, seed_base: int,
                 image_size: int, camera: str, max_steps: int, action_noise: float, tail_steps: int,
                 expert_aim: str) -> dict[str, Any]:  # fmt: skip
    kept, dropped, steps, t0 = 0, 0, [], time.perf_counter()
    with MetaWorldTask(name, image_size=image_size, camera=camera, max_steps=max_steps,
                       expert_aim=expert_aim) as task:  # fmt: skip
        seed = seed_base
        while kept < episodes:
            if dropped > episodes:
                raise RuntimeError(f"{name}: the expert failed {dropped} of {kept + dropped} episodes")
            ep, ok = rollout_expert(task, seed, action_noise=action_noise, tail_steps=tail_steps,
                                    frames=view is not None)  # fmt: skip
            seed += 1
            if not ok:
                dropped += 1
                continue
            data = {STATE_KEY: ep.state, "action": ep.actions} | ({view: ep.images} if view is not None else {})
            writer.add_episode(data, task=ep.instruction)
            kept += 1
            steps.append(len(ep.actions))
            bar.update(1)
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
    progress: bool = True,
) -> DemoReport:
    """Record ``episodes_per_task`` successful expert episodes of each task into a LeRobot dataset at
    ``out_dir`` (written atomically: the folder appears complete or not at all), each with ``tail_steps`` steps
    after its first success (keep it at least the training chunk length: see the module docstring); ``expert_aim``
    is where the experts steer (:data:`omnisat_train.sim.metaworld.EXPERT_AIMS`); ``frames=False`` records the
    state and actions only (the module docstring has the cost)."""
    from omnisat_train.episodes.lerobot_write import LeRobotWriter

    if episodes_per_task < 1:
        raise ValueError(f"episodes_per_task must be >= 1, got {episodes_per_task}")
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
                                              expert_aim=expert_aim)  # fmt: skip
    bar.close()
    report.seconds = round(time.perf_counter() - t0, 2)
    atomic_write_json(Path(out_dir) / "meta" / "omnisat_demos.json", {
        **asdict(report), "action_noise": action_noise, "tail_steps": tail_steps, "expert_aim": expert_aim, "seed_base": seed_base,
        "frames": frames, "camera": camera, "image_size": image_size})  # fmt: skip
    return report
