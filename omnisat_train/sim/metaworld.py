"""Meta-World tasks for demonstrations and closed-loop evaluation: seeded layouts, goal visible, fast offscreen
frames, the shipped scripted experts.

Meta-World 3 (MIT, MuJoCo 3) ships a scripted expert per task. What it takes to use the environments as a policy
benchmark, each measured on a 2-core CPU machine:

- **The goal must be observable** (the goal-observable classes set ``_partially_observable = False`` and drop the
  clipped observation space; with the goal hidden it is clipped to 0 and the experts score 0/20).
- **A new seeded layout on every reset**: those classes freeze the layout after their first reset; we set
  ``_freeze_rand_vec = False`` and ``seeded_rand_vec = True`` and seed the env's generator per episode, so episode
  ``s`` of a task is the same layout in every run and every process.
- **Frames at ~70 fps instead of 4–5**: no multisampling (``vis.quality.offsamples = 0``), no shadows or
  reflections; frames come out upside down and are flipped. ``MUJOCO_GL=egl`` renders offscreen on CPU (Mesa);
  it is set here before MuJoCo is imported unless the caller chose a backend.
- Actions are 4-D: xyz mocap displacement (×0.01 m per step after clipping to ±1) and the gripper (−1 open,
  +1 closed); the control rate is 80 Hz (frame_skip 5 × 2.5 ms).

The policy's observation is one camera image and a compact state: the hand position and gripper opening, the
first object's position, and the goal (``STATE_DIMS`` of the 39-D Meta-World observation).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

FPS = 80.0
"""Meta-World's control rate: frame_skip 5 × timestep 2.5 ms."""
ACTION_DIM = 4
#: Indices of the 39-D observation fed as state: hand xyz, gripper opening, object xyz, goal xyz.
STATE_DIMS = (0, 1, 2, 3, 4, 5, 6, 36, 37, 38)
HAND_DIMS, GOAL_DIMS = [0, 1, 2], [36, 37, 38]
#: The tasks of the benchmark and their instruction (what the language model reads).
INSTRUCTIONS = {
    "reach-v3": "reach the red goal position",
    "push-v3": "push the puck to the goal",
    "pick-place-v3": "pick up the puck and place it at the goal",
    "drawer-open-v3": "open the drawer",
    "button-press-topdown-v3": "press the button from the top",
    # The harder set (docs/closed_loop.md, session 20): where a state MLP trained on 100 demonstrations fails most.
    "box-close-v3": "put the lid on the box",
    "basketball-v3": "put the ball in the hoop",
    "shelf-place-v3": "place the puck on the shelf",
}


#: Tasks whose success Meta-World measures at the fingertips' centre (``tcp_center``), not at an object.
FINGERTIP_GOAL_TASKS = ("reach-v3", "reach-wall-v3")
#: Where a scripted expert steers: ``"hand"`` (Meta-World's own experts: the hand position of the observation onto
#: the goal) or ``"fingertips"`` (the same expert, shown the goal moved by the fingertips' offset from the hand, so
#: that on :data:`FINGERTIP_GOAL_TASKS` the point success is measured at ends on the goal).
EXPERT_AIMS = ("hand", "fingertips")


def check_task(task: str) -> None:
    """Raise a ``ValueError`` naming the known tasks unless ``task`` is a Meta-World v3 task."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE as envs

    if f"{task}-goal-observable" not in envs:
        known = sorted(k.removesuffix("-goal-observable") for k in envs)
        raise ValueError(f"unknown Meta-World task {task!r} (known: {', '.join(known)})")


@dataclass
class Observation:
    """What the policy sees at one step (and the raw observation the expert reads)."""

    image: np.ndarray
    """``[H, W, 3]`` uint8, upright."""
    state: np.ndarray
    """``[len(STATE_DIMS)]`` float32."""
    raw: np.ndarray
    """The 39-D Meta-World observation."""


class MetaWorldTask:
    """One Meta-World task with seeded layouts, a fast renderer and its expert."""

    def __init__(self, task: str, *, image_size: int = 64, camera: str = "corner", max_steps: int = 200,
                 expert_aim: str = "hand") -> None:  # fmt: skip
        import metaworld.policies as policies
        import mujoco
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE as envs

        check_task(task)
        key = f"{task}-goal-observable"
        if expert_aim not in EXPERT_AIMS:
            raise ValueError(f"expert_aim must be one of {EXPERT_AIMS}, got {expert_aim!r}")
        self.task, self.camera, self.max_steps, self.image_size = task, camera, max_steps, image_size
        self.expert_aim = expert_aim
        self.instruction = INSTRUCTIONS.get(task, task.removesuffix("-v3").replace("-", " "))
        self.env = envs[key]()
        self.env._freeze_rand_vec = False
        self.env.seeded_rand_vec = True
        self.env.max_path_length = max(max_steps, self.env.max_path_length)
        # Meta-World's own table: its class names do not follow the task names everywhere
        # (peg-insert-side-v3 -> SawyerPegInsertionSideV3Policy).
        expert = policies.ENV_POLICY_MAP.get(task)
        if expert is None:
            raise ValueError(f"Meta-World ships no scripted expert for {task!r}")
        self.expert = expert()
        model = self.env.model
        model.vis.quality.offsamples = 0
        self.renderer = mujoco.Renderer(model, image_size, image_size)
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION):
            self.renderer.scene.flags[flag] = False
        self.steps = 0
        self.goal_distance = float("nan")
        """Meta-World's own success distance after the last step (``info["obj_to_target"]``: the fingertips' centre
        to the goal on reach, the object to the goal on push / pick-place), in metres."""
        self._raw: np.ndarray | None = None

    def _observe(self, raw: np.ndarray, render: bool = True) -> Observation:
        image = np.zeros((0, 0, 3), np.uint8)
        if render:  # ~10 ms a frame: a closed loop renders only where the policy looks (or a video records)
            self.renderer.update_scene(self.env.data, camera=self.camera)
            image = np.ascontiguousarray(self.renderer.render()[::-1])
        self._raw = raw
        return Observation(image=image, state=raw[list(STATE_DIMS)].astype(np.float32), raw=raw)

    def reset(self, seed: int, *, render: bool = True) -> Observation:
        """Layout ``seed`` of this task (the same in every process); ``render=False``: no image, as in :meth:`step`."""
        self.env.seed(int(seed))
        raw, _ = self.env.reset()
        self.steps = 0
        self.goal_distance = float("nan")
        return self._observe(raw, render)

    def step(self, action: np.ndarray, *, render: bool = True) -> tuple[Observation, bool, bool]:
        """``(observation, success, done)``; ``done`` when the task succeeded or ``max_steps`` ran out.
        ``render=False`` leaves the observation's image empty (``[0, 0, 3]``)."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (ACTION_DIM,) or not np.isfinite(a).all():
            raise ValueError(f"action must be {ACTION_DIM} finite values, got {a!r}")
        raw, _, _, _, info = self.env.step(np.clip(a, -1.0, 1.0))
        self.steps += 1
        success = bool(info["success"])
        self.goal_distance = float(info["obj_to_target"])
        return self._observe(raw, render), success, success or self.steps >= self.max_steps

    def expert_action(self) -> np.ndarray:
        """The scripted expert's action for the current observation."""
        if self._raw is None:
            raise RuntimeError("reset() first")
        raw = self._raw
        if self.expert_aim == "fingertips" and self.task in FINGERTIP_GOAL_TASKS:
            # Reach succeeds when the fingertips' centre, 4.5 cm below the observed hand, is within 5 cm of the goal.
            # The shipped expert puts the hand on the goal, leaving the fingertips 5 mm inside the radius, so a
            # policy that copies it to within 5 mm from below fails (docs/closed_loop.md, session 10). Shown the goal
            # moved up by that offset, the same expert ends with the fingertips on the goal: 5 cm of margin all round.
            raw = raw.copy()
            raw[GOAL_DIMS] += raw[HAND_DIMS] - np.asarray(self.env.tcp_center)
        return np.asarray(self.expert.get_action(raw), dtype=np.float32)

    def close(self) -> None:
        self.renderer.close()
        self.env.close()

    def __enter__(self) -> MetaWorldTask:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
