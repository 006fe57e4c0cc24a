"""Every episode source on real files from tests/data, plus the errors bad files get."""

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as papq
import pytest

from omnisat_train.episodes import (
    Episode,
    chunk_episodes,
    read_lerobot,
    read_npz,
    read_rlds_tfrecord,
    read_robomimic_hdf5,
)
from omnisat_train.episodes.rlds import crc32c, iter_tfrecords
from omnisat_train.tokenizer.layout import ActionLayout

DATA = Path(__file__).resolve().parents[1] / "data"
ARM = ActionLayout.single_arm(7)
BRIDGE = DATA / "bridge_widowx_octo_debug"
SHARD = BRIDGE / "originals" / "bridge_dataset-train.tfrecord-00000-of-00001"


def bridge_npz() -> list[Episode]:
    return read_npz(
        BRIDGE / "bridge_debug.npz", embodiment="widowx", layout=ARM, instruction_key="episode_language"
    )


# --- npz ----------------------------------------------------------------------------------------------------------


def test_npz_robosuite_episodes_and_metadata():
    eps = read_npz(
        DATA / "robosuite_human_demos" / "panda_osc_pose.npz",
        embodiment="panda",
        layout=ARM,
        meta_keys=["episode_task"],
    )
    assert [len(e) for e in eps] == [261, 412, 1036, 1482, 532]
    assert [e.meta["episode_task"] for e in eps] == ["Door", "Lift", "NutAssembly", "PickPlace", "Stack"]
    assert all(e.fps == 20.0 and e.actions.dtype == np.float32 for e in eps)
    # OSC_POSE actions are in [-1, 1] and the gripper is binary.
    grip = np.concatenate([e.actions[:, 6] for e in eps])
    assert (
        set(np.unique(grip)) <= {-1.0, 1.0} and np.abs(np.concatenate([e.actions for e in eps])).max() <= 1.0
    )


def test_npz_frames_and_instruction_line_up():
    eps = read_npz(BRIDGE / "bridge_debug.npz", embodiment="widowx", layout=ARM, instruction_key="episode_language",
                   frame_keys=["image_0", "image_1", "image_2"], frames_path=BRIDGE / "bridge_debug_images.npz")  # fmt: skip
    assert len(eps) == 2 and eps[0].frames.shape == (10, 3, 64, 64, 3)
    assert eps[0].instruction == "put cup from counter or drying rack into sink"
    assert eps[0].frames[:, 0].mean() > 20  # real photos, not the all-zero padding view
    # Bridge convention: the first action of every episode has zero motion (the gripper command is absolute).
    assert np.abs(eps[0].actions[0, :6]).max() < 1e-6 and eps[0].actions[0, 6] == 1.0


def test_npz_bad_files(tmp_path):
    with pytest.raises(ValueError, match="no such file"):
        read_npz(tmp_path / "missing.npz", embodiment="x", layout=ARM)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip archive")
    with pytest.raises(ValueError, match=r"junk\.npz: not a readable \.npz"):
        read_npz(junk, embodiment="x", layout=ARM)
    src = dict(np.load(BRIDGE / "bridge_debug.npz"))
    bad = tmp_path / "bad_ends.npz"
    np.savez(bad, **{**src, "episode_ends": np.array([10, 5])})
    with pytest.raises(ValueError, match=r"bad_ends\.npz: episode_ends not strictly increasing at episode 1"):
        read_npz(bad, embodiment="x", layout=ARM)
    np.savez(bad, **{**src, "episode_ends": np.array([10, 19])})
    with pytest.raises(ValueError, match=r"episode_ends\[-1\] = 19 but the per-step arrays have 20 rows"):
        read_npz(bad, embodiment="x", layout=ARM)
    with pytest.raises(ValueError, match=r"missing key 'actions'"):
        read_npz(BRIDGE / "bridge_debug.npz", embodiment="x", layout=ARM, action_keys="actions")
    with pytest.raises(ValueError, match="layout expects 6"):
        read_npz(BRIDGE / "bridge_debug.npz", embodiment="x", layout=ActionLayout.single_arm(6))
    nan = tmp_path / "nan.npz"
    a = src["action"].copy()
    a[13, 2] = np.nan
    np.savez(nan, **{**src, "action": a})
    with pytest.raises(
        ValueError, match=r"nan\.npz: Episode 'nan/1': non-finite action nan at step 3, dim 2"
    ):
        read_npz(nan, embodiment="x", layout=ARM)


def test_npz_fps_must_be_known():
    abb = DATA / "puma_real_abb_kinova_ee_poses" / "abb_ee_pose.npz"
    lay = ActionLayout(dim=3, position=(0, 1, 2))
    with pytest.raises(ValueError, match="fps is not recorded in the file; pass fps="):
        read_npz(abb, embodiment="abb", layout=lay, action_keys="pos")
    with pytest.raises(ValueError, match=r"fps=10\.0 given but the file records fps=5\.0"):
        read_npz(BRIDGE / "bridge_debug.npz", embodiment="x", layout=ARM, fps=10.0)
    eps = read_npz(abb, embodiment="abb", layout=lay, action_keys="pos", fps=10.0, dt_key="delta_t")
    assert eps[0].timestamps[0] == 0 and 44 < eps[0].timestamps[-1] < 60  # 444 steps at 10 Hz + an 8 s gap


# --- HDF5 ---------------------------------------------------------------------------------------------------------


def test_hdf5_robosuite_original_matches_npz():
    door = read_robomimic_hdf5(
        DATA / "robosuite_door_hdf5" / "demo.hdf5", embodiment="panda", layout=ARM, fps=20
    )
    npz = read_npz(DATA / "robosuite_human_demos" / "panda_osc_pose.npz", embodiment="panda", layout=ARM)
    assert len(door) == 1 and door[0].meta["env"] == "Door"
    np.testing.assert_array_equal(door[0].actions, npz[0].actions)


def test_hdf5_robomimic_fps_instruction_images():
    eps = read_robomimic_hdf5(DATA / "robomimic_bridge" / "bridge_robomimic.hdf5", embodiment="widowx", layout=ARM,
                              image_keys=["agentview_image"])  # fmt: skip
    ref = bridge_npz()
    images = np.load(BRIDGE / "bridge_debug_images.npz")["image_0"]
    assert [e.fps for e in eps] == [5.0] * 3 and eps[0].instruction == ref[0].instruction
    for e, r, k in zip(eps, ref, range(2)):
        np.testing.assert_array_equal(e.actions, r.actions)
        np.testing.assert_array_equal(e.frames[:, 0], images[10 * k : 10 * k + 10])


def test_hdf5_bad_files(tmp_path):
    door = DATA / "robosuite_door_hdf5" / "demo.hdf5"
    with pytest.raises(ValueError, match=r"demo\.hdf5: control rate not recorded"):
        read_robomimic_hdf5(door, embodiment="panda", layout=ARM)
    with pytest.raises(ValueError, match="fps=20 given but env_args records control_freq=5"):
        read_robomimic_hdf5(
            DATA / "robomimic_bridge" / "bridge_robomimic.hdf5", embodiment="w", layout=ARM, fps=20
        )
    with pytest.raises(ValueError, match=r"data/demo_1 has no 'obs/agentview_image'"):
        read_robomimic_hdf5(door, embodiment="panda", layout=ARM, fps=20, image_keys=["agentview_image"])
    empty = tmp_path / "empty.hdf5"
    with h5py.File(empty, "w") as f:
        f.create_group("mask")
    with pytest.raises(ValueError, match=r"empty\.hdf5: no 'data' group"):
        read_robomimic_hdf5(empty, embodiment="panda", layout=ARM, fps=20)
    cut = tmp_path / "cut.hdf5"
    cut.write_bytes(door.read_bytes()[:5000])
    with pytest.raises(ValueError, match=r"cut\.hdf5: not a readable HDF5 file"):
        read_robomimic_hdf5(cut, embodiment="panda", layout=ARM, fps=20)


# --- RLDS TFRecord ------------------------------------------------------------------------------------------------


def test_crc32c_known_vector():
    assert crc32c(b"123456789") == 0xE3069283  # the CRC-32C check value


def test_rlds_bridge_matches_parsed_npz():
    eps = read_rlds_tfrecord(
        SHARD, embodiment="widowx", layout=ARM, fps=5, image_keys=["steps/observation/image_0"]
    )
    ref = bridge_npz()
    images = np.load(BRIDGE / "bridge_debug_images.npz")["image_0"]
    assert len(eps) == 2
    for k, (e, r) in enumerate(zip(eps, ref)):
        np.testing.assert_array_equal(e.actions, r.actions)  # bit-identical per the dataset README
        assert e.instruction == r.instruction
        assert e.meta["source_episode"].endswith(".npy") or "bridge" in e.meta["source_episode"]
        assert e.frames.shape == (10, 1, 64, 64, 3)
        # Same JPEGs, same decoder: pixels agree (allow a count or two across libjpeg builds).
        diff = np.abs(e.frames[:, 0].astype(int) - images[10 * k : 10 * k + 10].astype(int))
        assert diff.mean() < 0.5


def test_rlds_bad_files(tmp_path):
    raw = SHARD.read_bytes()
    flipped = bytearray(raw)
    flipped[5000] ^= 0xFF
    bad = tmp_path / "flipped.tfrecord"
    bad.write_bytes(bytes(flipped))
    with pytest.raises(ValueError, match=r"flipped\.tfrecord: record 0: data checksum mismatch"):
        read_rlds_tfrecord(bad, embodiment="w", layout=ARM, fps=5)
    cut = tmp_path / "cut.tfrecord"
    cut.write_bytes(raw[: len(raw) - 100])
    with pytest.raises(ValueError, match=r"cut\.tfrecord: record 1: truncated data"):
        list(iter_tfrecords(cut))
    other = tmp_path / "other.tfrecord"
    other.write_bytes(b"\x00" * 64)
    with pytest.raises(ValueError, match="length checksum mismatch"):
        read_rlds_tfrecord(other, embodiment="w", layout=ARM, fps=5)
    with pytest.raises(ValueError, match=r"record 0: no float feature 'steps/actions'"):
        read_rlds_tfrecord(SHARD, embodiment="w", layout=ARM, fps=5, action_key="steps/actions")
    with pytest.raises(ValueError, match="'steps/action' has 7 dims per step, the layout expects 70"):
        # The width comes from the step count, so a wrong layout is caught, not silently re-chunked.
        read_rlds_tfrecord(
            SHARD, embodiment="w", layout=ActionLayout(dim=70, position=tuple(range(70))), fps=5
        )


# --- LeRobot ------------------------------------------------------------------------------------------------------


def test_lerobot_v21_matches_source():
    eps = read_lerobot(DATA / "lerobot_bridge", embodiment="widowx", layout=ARM)
    ref = bridge_npz()
    assert len(eps) == 6 and all(e.fps == 5.0 for e in eps)
    for e, r in zip(eps, ref):
        np.testing.assert_array_equal(e.actions, r.actions)
        assert e.instruction == r.instruction


def test_lerobot_v30_single_file_and_tasks_parquet(tmp_path):
    """v3.0 packs several episodes per file, rows possibly out of order; tasks live in meta/tasks.parquet."""
    root = tmp_path / "v30"
    shutil.copytree(DATA / "lerobot_bridge" / "meta", root / "meta")
    info = json.loads((root / "meta" / "info.json").read_text())
    info["codebase_version"] = "v3.0"
    (root / "meta" / "info.json").write_text(json.dumps(info))
    tasks = [json.loads(line) for line in (root / "meta" / "tasks.jsonl").read_text().splitlines()]
    (root / "meta" / "tasks.jsonl").unlink()
    papq.write_table(pa.table({"task": [t["task"] for t in tasks], "task_index": [t["task_index"] for t in tasks]}),
                     root / "meta" / "tasks.parquet")  # fmt: skip
    files = sorted((DATA / "lerobot_bridge" / "data").rglob("*.parquet"))
    table = pa.concat_tables([papq.read_table(f) for f in files])
    (root / "data" / "chunk-000").mkdir(parents=True)
    papq.write_table(
        table.take(np.random.default_rng(0).permutation(len(table))),
        root / "data" / "chunk-000" / "file-000.parquet",
    )
    a, b = (
        read_lerobot(root, embodiment="w", layout=ARM),
        read_lerobot(DATA / "lerobot_bridge", embodiment="w", layout=ARM),
    )
    assert [e.instruction for e in a] == [e.instruction for e in b]
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.actions, y.actions)


def test_lerobot_bad_datasets(tmp_path):
    with pytest.raises(ValueError, match="not a LeRobot dataset"):
        read_lerobot(tmp_path, embodiment="w", layout=ARM)
    root = tmp_path / "gap"
    shutil.copytree(DATA / "lerobot_bridge", root)
    f = root / "data" / "chunk-000" / "episode_000002.parquet"
    papq.write_table(
        papq.read_table(f)
        .slice(0, 9)
        .filter(pa.compute.not_equal(papq.read_table(f).slice(0, 9)["frame_index"], 4)),
        f,
    )
    with pytest.raises(ValueError, match=r"episode_000002\.parquet: episode 2: frame_index is not 0\.\.7"):
        read_lerobot(root, embodiment="w", layout=ARM)
    (root / "data" / "chunk-000" / "episode_000002.parquet").write_bytes(b"garbage")
    with pytest.raises(ValueError, match=r"episode_000002\.parquet: not a readable parquet file"):
        read_lerobot(root, embodiment="w", layout=ARM)


# --- Episode ------------------------------------------------------------------------------------------------------


def test_episode_validation_and_chunking():
    ep = bridge_npz()[0]
    with pytest.raises(ValueError, match="layout says dim=6"):
        ep.with_(layout=ActionLayout.single_arm(6))
    with pytest.raises(ValueError, match="fps must be a positive"):
        ep.with_(fps=float("nan"))
    with pytest.raises(ValueError, match=r"frames must be uint8 \[T=10"):
        ep.with_(frames=np.zeros((9, 1, 4, 4, 3), np.uint8))
    chunks, owner = chunk_episodes(bridge_npz(), chunk_len=4, stride=3)
    assert chunks.shape == (6, 4, 7) and owner.tolist() == [0, 0, 0, 1, 1, 1]
    np.testing.assert_array_equal(chunks[4], bridge_npz()[1].actions[3:7])
    with pytest.raises(ValueError, match="no episode has at least chunk_len=11"):
        chunk_episodes(bridge_npz(), chunk_len=11, stride=1)
