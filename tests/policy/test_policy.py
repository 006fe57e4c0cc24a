"""Policy.from_pretrained on a 2-step smoke checkpoint (all three path forms), inference on a real bundled Bridge
frame with structured decoding, batching, and the refusals (bad observations, incomplete checkpoints)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from omnisat_train.policy import Policy, PolicyLoadError
from omnisat_train.smoke.build import SMOKE_DATA_DIR
from omnisat_train.training.checkpoint import PRETRAINED_MODEL, find_latest_checkpoint


@pytest.fixture(scope="module")
def policy(policy_run) -> Policy:
    return Policy.from_pretrained(policy_run)


@pytest.fixture(scope="module")
def frame() -> np.ndarray:
    """A real Bridge WidowX camera frame (uint8 [64, 64, 3]) from the bundled smoke data."""
    with np.load(SMOKE_DATA_DIR / "bridge_widowx_images.npz") as z:
        arr = z[z.files[0]]
    img = arr.reshape(-1, *arr.shape[-3:])[0]
    assert img.dtype == np.uint8 and img.shape == (64, 64, 3)
    return img


def robot_obs(frame: np.ndarray, **over) -> dict:
    return {
        "embodiment": "robot",
        "instruction": "put the spoon in the pot",
        "images": {"image_0": frame},
        **over,
    }


def test_checkpoint_holds_what_inference_needs(policy_run):
    root = find_latest_checkpoint(policy_run) / PRETRAINED_MODEL
    cfg = json.loads((root / "policy_config.json").read_text())
    assert (root / "vqvae" / "config.json").is_file()
    robot = cfg["embodiments"]["robot"]
    assert robot == {"camera_views": ["image_0"], "image_size": [64, 64], "horizon": 5, "action_dim": 7,
                     "fps": 5.0, "state": None}  # fmt: skip
    assert cfg["embodiments"]["human"]["camera_views"] == [] and cfg["embodiments"]["human"]["horizon"] == 30
    assert cfg["sample_config"]["max_length"] == 512 and cfg["vq"]["spatial_factor"] == 4


def test_all_three_path_forms_load_the_same_checkpoint(policy_run, policy):
    ckpt = find_latest_checkpoint(policy_run)
    assert policy.path == ckpt / PRETRAINED_MODEL
    for path in (ckpt, ckpt / PRETRAINED_MODEL):
        assert Policy.from_pretrained(path).path == ckpt / PRETRAINED_MODEL
    with pytest.raises(PolicyLoadError, match="not a run directory"):
        Policy.from_pretrained(policy_run / "nothing-here")


def test_infer_on_a_real_frame_gives_a_valid_chunk_in_robot_units(policy, frame):
    out = policy.infer(robot_obs(frame))
    assert out.actions.shape == (5, 7) and out.actions.dtype == np.float32
    assert out.valid and out.repairs == "" and out.num_tokens > 0 and out.latency_s > 0
    assert np.isfinite(out.actions).all()
    # Original units: Bridge deltas are centimetres-scale, the gripper in [0, 1]; nothing normalized-looking huge.
    assert (
        np.abs(out.actions[:, :6]).max() < 1.0
        and -0.5 <= out.actions[:, 6].min() <= out.actions[:, 6].max() <= 1.5
    )
    # The prompt is the training layout with the current frame only: deterministic under greedy decoding.
    again = policy.infer(robot_obs(frame))
    np.testing.assert_array_equal(out.actions, again.actions)


def test_infer_batch_matches_single_calls(policy, frame):
    """Robot observations share one generate; the human one (no camera) gets its own, in the same call."""
    other = frame[::-1].copy()
    human = {"embodiment": "human", "instruction": "", "images": {}}
    batch = policy.infer_batch([robot_obs(frame), human, robot_obs(other)])
    assert [o.actions.shape for o in batch] == [(5, 7), (30, 60), (5, 7)]
    assert all(o.valid for o in batch) and np.isfinite(batch[1].actions).all()
    for obs, got in [(robot_obs(frame), batch[0]), (robot_obs(other), batch[2])]:
        np.testing.assert_allclose(policy.infer(obs).actions, got.actions, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"embodiment": "spot"}, r"embodiment: 'spot' is not one of this checkpoint's \['human', 'robot'\]"),
        ({"images": {}}, r"images: embodiment 'robot' expects views \['image_0'\], got \[\] \(missing"),
        ({"images": "x"}, "images: expected a dict"),
        ({"instruction": 3}, "instruction: expected a str, got int"),
        ({"state": np.zeros(3, np.float32)}, "state: the model was trained without a state input"),
        ({"extra": 1}, r"unknown keys \['extra'\]"),
    ],
)
def test_bad_observations_are_refused_naming_the_key(policy, frame, change, message):
    with pytest.raises(ValueError, match=message):
        policy.infer(robot_obs(frame, **change))


def test_bad_images_are_refused_with_expected_and_got(policy, frame):
    bad = {
        "image_0": frame[:32],
        "cam_1": frame,
    }
    with pytest.raises(ValueError, match=r"unknown \['cam_1'\]"):
        policy.infer(robot_obs(frame, images=bad))
    with pytest.raises(
        ValueError, match=r"images\['image_0'\]: expected uint8 \[64, 64, 3\], got uint8 \[32, 64, 3\]"
    ):
        policy.infer(robot_obs(frame, images={"image_0": frame[:32]}))
    with pytest.raises(ValueError, match=r"got float32 \[64, 64, 3\]"):
        policy.infer(robot_obs(frame, images={"image_0": frame.astype(np.float32)}))
    with pytest.raises(ValueError, match="observation: expected a dict"):
        policy.infer([1, 2])  # type: ignore[arg-type]


def test_incomplete_or_mismatched_checkpoints_are_refused(policy_run, tmp_path):
    src = find_latest_checkpoint(policy_run) / PRETRAINED_MODEL
    broken = tmp_path / "no_vq"
    shutil.copytree(src, broken)
    shutil.rmtree(broken / "vqvae")
    with pytest.raises(PolicyLoadError, match=r"missing \['vqvae'\]"):
        Policy.from_pretrained(broken)

    other = tmp_path / "other_hash"
    shutil.copytree(src, other)
    manifest = json.loads((other / "omnisat_checkpoint.json").read_text())
    manifest["action_tokenizer_content_hash"] = "0" * 16
    (other / "omnisat_checkpoint.json").write_text(json.dumps(manifest))
    with pytest.raises(PolicyLoadError, match="content hash"):
        Policy.from_pretrained(other)

    old = tmp_path / "old"
    shutil.copytree(src, old)
    (old / "policy_config.json").unlink()
    with pytest.raises(PolicyLoadError, match=r"policy_config\.json not found"):
        Policy.from_pretrained(old)


def test_the_trainer_finds_the_shards_vq_model_by_fingerprint(policy_run, tmp_path):
    from omnisat_train.data.mixing import load_mixture
    from omnisat_train.training.data import locate_vqvae

    smoke = policy_run.parents[1] / "omnisat_smoke"
    mix = load_mixture("cpu_smoke")
    assert locate_vqvae(mix, smoke / "shards") == (smoke / "vqvae").resolve()
    with pytest.raises(ValueError, match="not the VQ model the shards"):
        locate_vqvae(mix, smoke / "shards", explicit=smoke / "text_tokenizer")
    # Shards moved away from their VQ model: found nowhere, so checkpoints carry none (and a policy refuses).
    moved = tmp_path / "a" / "b" / "c" / "d" / "shards"
    shutil.copytree(smoke / "shards", moved)
    assert locate_vqvae(mix, moved) is None
