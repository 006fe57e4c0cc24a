"""Conversions (rotations, poses -> deltas, resampling, gap splitting) and the dev-dataset registry, on real data."""

from pathlib import Path

import numpy as np
import pytest

from omnisat_train.episodes import (
    DEV_DATASETS,
    axis_angle_to_rotmat,
    load_dev_dataset,
    poses_to_deltas,
    quat_to_axis_angle,
    quat_to_axis_angle_dims,
    quat_to_rotmat,
    read_npz,
    resample,
    rotmat_to_axis_angle,
    rotmat_to_quat,
    split_at_gaps,
)
from omnisat_train.tokenizer.layout import ActionLayout

DATA = Path(__file__).resolve().parents[1] / "data"
ABB = DATA / "puma_real_abb_kinova_ee_poses" / "abb_ee_pose.npz"


def abb(keys=("pos", "quat_xyzw")) -> list:
    dim = 3 + (4 if "quat_xyzw" in keys else 9)
    lay = ActionLayout(dim=dim, position=(0, 1, 2), rotation=tuple(range(3, dim)))
    return read_npz(ABB, embodiment="abb", layout=lay, action_keys=keys, fps=10.0, dt_key="delta_t")


def test_rotation_round_trips_including_near_pi():
    rng = np.random.default_rng(0)
    axis = rng.normal(size=(500, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = np.r_[rng.uniform(0, np.pi, 490), [0, 1e-9, 1e-5, np.pi - 1e-6, np.pi - 1e-3] * 2]
    v = axis * angle[:, None]
    r = axis_angle_to_rotmat(v)
    np.testing.assert_allclose(r @ np.swapaxes(r, 1, 2), np.broadcast_to(np.eye(3), r.shape), atol=1e-12)
    np.testing.assert_allclose(axis_angle_to_rotmat(rotmat_to_axis_angle(r)), r, atol=1e-9)
    q = rotmat_to_quat(r)
    np.testing.assert_allclose(quat_to_rotmat(q), r, atol=1e-12)
    np.testing.assert_allclose(quat_to_rotmat(q[:, [3, 0, 1, 2]], "wxyz"), r, atol=1e-12)
    # q and -q are the same rotation and give the same axis-angle.
    np.testing.assert_allclose(quat_to_axis_angle(-q), quat_to_axis_angle(q), atol=1e-12)
    with pytest.raises(ValueError, match="zero or non-finite norm"):
        quat_to_axis_angle(np.zeros((1, 4)))


def test_poses_to_deltas_quat_and_rotmat_agree_on_real_abb():
    """The file stores each orientation twice (as recorded rotmat, and a derived quaternion): deltas must agree."""
    from_quat = poses_to_deltas(
        abb()[0], position=(0, 1, 2), rotation=(3, 4, 5, 6), rotation_format="quat_xyzw"
    )
    from_mat = poses_to_deltas(
        abb(("pos", "rotmat"))[0], position=(0, 1, 2), rotation=range(3, 12), rotation_format="rotmat"
    )
    assert from_quat.actions.shape == (443, 6) and from_quat.layout == ActionLayout.single_arm(6)
    np.testing.assert_allclose(from_quat.actions, from_mat.actions, atol=2e-5)
    # Integrating the deltas gives back the trajectory: positions exactly, orientations by composing R_t^T R_{t+1}.
    src = abb()[0].actions.astype(np.float64)
    np.testing.assert_allclose(src[0, :3] + np.cumsum(from_quat.actions[:, :3], 0), src[1:, :3], atol=1e-5)
    r = quat_to_rotmat(src[0, 3:7])
    for step in from_quat.actions[:, 3:].astype(np.float64):
        r = r @ axis_angle_to_rotmat(step)
    np.testing.assert_allclose(r, quat_to_rotmat(src[-1, 3:7]), atol=1e-4)


def test_quat_dims_to_axis_angle_updates_layout():
    ep = abb()[0]
    out = quat_to_axis_angle_dims(ep, [3, 4, 5, 6])
    assert out.layout == ActionLayout(dim=6, position=(0, 1, 2), rotation=(3, 4, 5))
    np.testing.assert_allclose(
        axis_angle_to_rotmat(out.actions[:, 3:]), quat_to_rotmat(ep.actions[:, 3:]), atol=1e-5
    )


def test_split_at_recording_gaps():
    ep = abb()[0]
    big = np.diff(ep.timestamps) > 0.15
    assert big.sum() == 1  # one 8.1 s pause in this ABB demo
    segs = split_at_gaps(ep, 0.15)
    assert [len(s) for s in segs] == [int(np.argmax(big)) + 1, len(ep) - int(np.argmax(big)) - 1]
    assert all(np.diff(s.timestamps).max() <= 0.15 for s in segs)
    with pytest.raises(ValueError, match="no timestamps"):
        split_at_gaps(ep.with_(timestamps=None), 0.15)


def test_resample_irregular_93hz_demo_to_10hz():
    ep = abb()[1]  # the ABB "test" demo: irregular ~93 Hz
    rate = 1 / np.median(np.diff(ep.timestamps))
    out = resample(ep.with_(fps=rate), 10.0, quat_dims=[(3, 4, 5, 6)])
    assert out.fps == 10.0 and abs(len(out) / 10.0 - (ep.timestamps[-1] + 1 / rate)) < 0.1
    np.testing.assert_allclose(np.linalg.norm(out.actions[:, 3:], axis=1), 1.0, atol=1e-6)
    # Samples land on the recorded trajectory: compare with the recorded pose nearest in time.
    near = np.abs(ep.timestamps[None, :] - (np.arange(len(out)) / 10.0)[:, None]).argmin(1)
    assert np.abs(out.actions[:, :3] - ep.actions[near, :3]).max() < 5e-3  # m; ~5 ms apart at < 1 m/s


def test_resample_keeps_gripper_binary_and_delta_totals():
    ep = load_dev_dataset("robosuite_panda", DATA)[1]  # Lift: grasps, so the gripper switches
    half = resample(ep, 10.0, delta_dims=range(6))
    assert len(half) == len(ep) // 2 and set(np.unique(half.actions[:, 6])) == {-1.0, 1.0}
    # Delta streams are integrated, so the total commanded motion survives the rate change.
    np.testing.assert_allclose(half.actions[:, :6].sum(0), ep.actions[: 2 * len(half), :6].sum(0), atol=1e-4)
    with pytest.raises(ValueError, match="both hold_dims and delta_dims"):
        resample(ep, 10.0, delta_dims=[6])


EXPECTED = {
    # name: (episodes in the tests/data slice, D, fps, layout groups)
    "robosuite_panda": (5, 7, 20.0, ("position", "rotation", "gripper")),
    "robosuite_handover": (14, 7, 20.0, ("position", "rotation", "gripper")),
    "puma_abb": (3, 6, 10.0, ("position", "rotation")),
    "puma_kinova": (3, 6, 10.0, ("position", "rotation")),
    "bridge": (2, 7, 5.0, ("position", "rotation", "gripper")),
    "mediapipe_hand": (1, 60, 30.0, ("fingers",)),
    "adroit_door": (2, 28, 100.0, ("position", "rotation", "fingers")),
}


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_registry_loads_shipped_slices(name):
    n, dim, fps, groups = EXPECTED[name]
    eps = load_dev_dataset(name, DATA)
    assert len(eps) == n and {e.actions.shape[1] for e in eps} == {dim} and {e.fps for e in eps} == {fps}
    assert tuple(eps[0].layout.groups) == groups and len({e.episode_id for e in eps}) == n
    assert all(e.meta["dataset"] == name for e in eps)


def test_registry_semantics():
    arms = load_dev_dataset("robosuite_handover", DATA)
    both = np.load(DATA / "robosuite_human_demos" / "twoarm_handover_osc_pose.npz")["action"][:641]
    np.testing.assert_array_equal(arms[1].actions, both[:, 7:14])
    assert arms[1].episode_id.endswith("/arm1") and arms[0].embodiment == arms[1].embodiment == "panda_osc"
    puma = load_dev_dataset("puma_abb", DATA)
    # 10 Hz deltas: per-step position deltas of a slow real arm stay under 2 cm; rotations under 0.1 rad.
    steps = np.concatenate([e.actions for e in puma])
    assert np.abs(steps[:, :3]).max() < 0.02 and np.abs(steps[:, 3:]).max() < 0.1
    bridge = load_dev_dataset("bridge", DATA, with_frames=True)
    assert bridge[0].frames.shape == (10, 3, 64, 64, 3) and bridge[0].instruction
    with pytest.raises(ValueError, match="unknown dev dataset 'droid'"):
        load_dev_dataset("droid", DATA)
    with pytest.raises(ValueError, match="dataset folder for 'myodm_wrist' not found"):
        load_dev_dataset("myodm_wrist", DATA)  # research-only license: deliberately not shipped
    assert set(EXPECTED) | {"myodm_wrist", "myodm_hand"} == set(DEV_DATASETS)
