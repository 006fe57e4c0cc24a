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


def test_every_goal_observable_task_has_its_expert():
    """Meta-World's expert class names do not always follow the task name (peg-insert-side-v3 is
    SawyerPegInsertionSideV3Policy): the lookup goes through its own table, so no task fails to build."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE
    from metaworld.policies import ENV_POLICY_MAP

    tasks = {k.removesuffix("-goal-observable") for k in ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE}
    assert len(tasks) == 50 and tasks <= set(ENV_POLICY_MAP)
    with MetaWorldTask("peg-insert-side-v3", image_size=16) as env:
        env.reset(0)
        assert env.expert_action().shape == (4,)


def test_fingertip_expert_puts_the_fingertips_not_the_hand_on_the_reach_goal():
    """Reach's success is measured at the fingertips, 4.5 cm below the observed hand: the shipped expert ends with
    them at the edge of the 5 cm radius, the fingertip-aimed one with them near the goal (the same layouts)."""
    from omnisat_train.sim.demos import rollout_expert

    final = {}
    for aim in ("hand", "fingertips"):
        with MetaWorldTask("reach-v3", image_size=16, max_steps=150, expert_aim=aim) as env:
            dists = []
            for seed in (0, 1):
                _, ok = rollout_expert(env, seed, tail_steps=16)
                assert ok
                dists.append(env.goal_distance)
            final[aim] = max(dists)
    assert final["hand"] > 0.04 and final["fingertips"] < 0.03, final
    with MetaWorldTask("push-v3", image_size=16, expert_aim="fingertips") as env:  # success at the puck: as shipped
        env.reset(0)
        with MetaWorldTask("push-v3", image_size=16) as stock:
            stock.reset(0)
            np.testing.assert_array_equal(env.expert_action(), stock.expert_action())
    with pytest.raises(ValueError, match="expert_aim"):
        MetaWorldTask("reach-v3", expert_aim="elbow")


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
    """A chunked policy that moves toward the goal it reads in the state (the expert's rule, p=5), or toward a point
    ``z_offset`` metres above it."""

    def __init__(self, z_offset: float = 0.0) -> None:
        self.embodiments = {"metaworld": _IO()}
        self.calls: list[int] = []
        self.aim = np.array([0.0, 0.0, z_offset])

    def infer_batch(self, observations):
        self.calls.append(len(observations))
        outs = []
        for o in observations:
            assert o["images"]["observation.images.corner"].shape == (32, 32, 3)
            s = o["state"]
            delta = np.clip(5.0 * (s[7:10] + self.aim - s[0:3]), -1, 1)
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
    assert all(c <= 0.05 for c in r.closest) and m["eval/closest_goal_m/reach-v3"] == pytest.approx(np.median(r.closest))
    # Execute 4 of 16 steps: a 40-step episode re-plans ~10 times (one batched call for both episodes).
    assert sum(policy.calls) >= 3 * r.mean_episode_steps / 4 - 3


def test_closed_loop_records_how_near_a_failure_came():
    """Reach succeeds on the fingertips' centre, which sits 4.5 cm below the hand position the state reports: a
    policy that parks the hand 1 cm below the goal fails by ~5 mm, and one 1 cm above it succeeds."""
    cfg = ClosedLoopConfig(tasks=("reach-v3",), episodes=2, batch_size=2, execute_steps=8, max_steps=100,
                           videos_per_task=0, image_size=32)  # fmt: skip
    low = evaluate_closed_loop(ReachFromState(-0.01), cfg, embodiment="metaworld", progress=False).tasks["reach-v3"]
    assert low.success_rate == 0.0 and low.failed_closest_median() == pytest.approx(0.055, abs=0.003)
    assert all(abs(f - 0.055) < 0.003 for f in low.final)  # it parked there
    high = evaluate_closed_loop(ReachFromState(0.01), cfg, embodiment="metaworld", progress=False).tasks["reach-v3"]
    assert high.success_rate == 1.0 and np.isnan(high.failed_closest_median()) and max(high.closest) <= 0.05
