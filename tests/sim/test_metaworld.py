"""Meta-World plumbing: seeded layouts, frames, experts, demos -> LeRobot -> episodes, and the closed loop."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

import omnisat_train.sim  # noqa: F401  (sets MUJOCO_GL before MuJoCo is imported)

pytest.importorskip("metaworld")

from omnisat_train.policy import PolicyOutput
from omnisat_train.sim.closed_loop import ClosedLoopConfig, evaluate_closed_loop
from omnisat_train.sim.metaworld import STATE_DIMS, MetaWorldTask


def test_layouts_are_seeded_and_frames_upright():
    with MetaWorldTask("reach-v3", image_size=32) as env:
        a, b, a2 = env.reset(3), env.reset(4), env.reset(3)
        assert np.array_equal(a.raw, a2.raw) and not np.array_equal(a.raw, b.raw)  # goal moves with the seed
        assert a.image.shape == (32, 32, 3) and a.image.dtype == np.uint8
        assert a.state.shape == (len(STATE_DIMS),) and a.state.dtype == np.float32
        np.testing.assert_allclose(a.state[-3:], a.raw[36:39])  # the goal is observable
        # Upright: the table (brown/grey) is in the lower half, the background above it is lighter.
        assert a.image[:8].mean() > a.image[-8:].mean()
        obs, _, _ = env.step(np.zeros(4), render=False)
        assert obs.image.size == 0
        with pytest.raises(ValueError, match="4 finite values"):
            env.step(np.zeros(3))
    with pytest.raises(ValueError, match="unknown Meta-World task"):
        MetaWorldTask("reach-v9")


def test_expert_solves_reach():
    with MetaWorldTask("reach-v3", image_size=16, max_steps=150) as env:
        for seed in (0, 1):
            env.reset(seed)
            done = ok = False
            while not done:
                _, ok, done = env.step(env.expert_action(), render=False)
            assert ok and env.steps < 100


def test_demos_record_a_tail_after_success():
    from omnisat_train.sim.demos import rollout_expert

    with MetaWorldTask("reach-v3", image_size=16, max_steps=150) as env:
        plain, ok = rollout_expert(env, 0)
        assert ok
        tailed, ok = rollout_expert(env, 0, tail_steps=16)
        assert ok and len(tailed.actions) == len(plain.actions) + 16 == len(tailed.state) == len(tailed.images)
        # The same episode up to the first success, then the expert's final approach on toward the goal.
        n = len(plain.actions)
        np.testing.assert_array_equal(tailed.actions[:n], plain.actions)
        goal_dist = np.linalg.norm(tailed.state[n:, 7:10] - tailed.state[n:, :3], axis=1)
        assert (np.diff(goal_dist) < 0).all() and goal_dist[-1] < 0.04
        with pytest.raises(ValueError, match="tail_steps"):
            rollout_expert(env, 0, tail_steps=-1)


@dataclass
class _IO:
    camera_views: tuple[str, ...] = ("observation.images.corner",)
    state_dim: int = len(STATE_DIMS)


class ReachFromState:
    """A chunked policy that moves toward the goal it reads in the state (the expert's rule, p=5)."""

    def __init__(self) -> None:
        self.embodiments = {"metaworld": _IO()}
        self.calls: list[int] = []

    def infer_batch(self, observations):
        self.calls.append(len(observations))
        outs = []
        for o in observations:
            assert o["images"]["observation.images.corner"].shape == (32, 32, 3)
            s = o["state"]
            delta = np.clip(5.0 * (s[7:10] - s[0:3]), -1, 1)
            outs.append(PolicyOutput(np.tile(np.r_[delta, 0.0], (16, 1)).astype(np.float32), True, 3, 0.0))
        return outs


def test_closed_loop_runs_batched_episodes_and_records(tmp_path):
    policy = ReachFromState()
    cfg = ClosedLoopConfig(tasks=("reach-v3",), episodes=3, batch_size=2, execute_steps=4, max_steps=120,
                           videos_per_task=1, image_size=32)  # fmt: skip
    report = evaluate_closed_loop(policy, cfg, embodiment="metaworld", video_dir=tmp_path, progress=False)
    r = report.tasks["reach-v3"]
    assert r.episodes == 3 and r.success_rate == 1.0 and r.invalid_frac == 0.0
    assert 10 < r.mean_episode_steps < 120 and r.tokens_per_chunk == 3 and r.control_hz > 0
    assert max(policy.calls) == 2  # episodes in lockstep, one call per re-plan
    assert len(r.videos) == 1 and (tmp_path / r.videos[0].split("/")[-1]).stat().st_size > 1000
    m = report.metrics()
    assert m["eval/success/reach-v3"] == 1.0 and m["eval/success/mean"] == 1.0
    # Execute 4 of 16 steps: a 40-step episode re-plans ~10 times (one batched call for both episodes).
    assert sum(policy.calls) >= 3 * r.mean_episode_steps / 4 - 3
