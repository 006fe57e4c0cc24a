"""Rebuild the real-data test slices in this folder from the dev datasets (``--src``: the ../shared/data folder).

Run once by a maintainer; tests read only the committed outputs. Each slice keeps the source's file name and keys,
so ``load_dev_dataset(name, root="tests/data")`` reads it exactly like the full dataset. The HDF5 (robomimic
layout) and LeRobot (v2.1 parquet) slices are re-packed from the Bridge npz, because the Bridge originals are RLDS.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def _slice_npz(
    src: Path, dst: Path, episodes: list[int], per_step: list[str], per_episode: list[str] = ()
) -> None:
    z = np.load(src, allow_pickle=False)
    ends = z["episode_ends"]
    starts = np.r_[0, ends[:-1]]
    rows = np.concatenate([np.arange(starts[i], ends[i]) for i in episodes])
    out = {k: z[k][rows] for k in per_step}
    out.update({k: z[k][episodes] for k in per_episode})
    out["episode_ends"] = np.cumsum([ends[i] - starts[i] for i in episodes]).astype(np.int64)
    for k in z.files:
        if k.endswith("_names") or k == "fps":
            out[k] = z[k]
    dst.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(dst, **out)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--src", type=Path, required=True, help="folder holding the dev datasets (../shared/data)")
    src = p.parse_args().src

    # robosuite panda / handover and the MediaPipe hand are full-file copies (see their READMEs), not built here.
    door = src / "robosuite_human_demos" / "originals/robosuite-1.0.1/door/panda/demo.hdf5"
    (HERE / "robosuite_door_hdf5").mkdir(exist_ok=True)
    shutil.copyfile(door, HERE / "robosuite_door_hdf5" / "demo.hdf5")

    pu = "puma_real_abb_kinova_ee_poses"
    # ABB episode 0 has a 8.1 s recording gap; episode 9 is the ~93 Hz "test" demo.
    _slice_npz(
        src / pu / "abb_ee_pose.npz",
        HERE / pu / "abb_ee_pose.npz",
        [0, 9],
        ["pos", "quat_xyzw", "rotmat", "delta_t"],
        ["episode_task", "episode_source"],
    )
    _slice_npz(
        src / pu / "kinova_jaco2_ee_pose.npz",
        HERE / pu / "kinova_jaco2_ee_pose.npz",
        [0, 6, 7],
        ["pos", "quat_xyzw", "t"],
        ["episode_task", "episode_source"],
    )

    br = "bridge_widowx_octo_debug"
    (HERE / br).mkdir(exist_ok=True)
    _slice_npz(
        src / br / "bridge_debug_images.npz",
        HERE / br / "bridge_debug_images.npz",
        [0, 1],
        ["image_0", "image_1", "image_2"],
    )
    # The images npz of the slice has 2 episodes only; keep the action npz to the same 2 so rows line up.
    _slice_npz(
        src / br / "bridge_debug.npz",
        HERE / br / "bridge_debug.npz",
        [0, 1],
        ["action", "state"],
        ["episode_language", "episode_file_path", "episode_id"],
    )
    from omnisat_train.episodes.rlds import iter_tfrecords, write_tfrecords

    shard = "bridge_dataset-train.tfrecord-00000-of-00001"
    records = [r for _, r in zip(range(2), iter_tfrecords(src / br / "originals" / shard))]
    (HERE / br / "originals").mkdir(parents=True, exist_ok=True)
    write_tfrecords(HERE / br / "originals" / shard, records)  # same bytes per record, same framing

    _slice_npz(
        src / "adroit_door_human_demos" / "door_v0_demos.npz",
        HERE / "adroit_door_human_demos" / "door_v0_demos.npz",
        [0, 1],
        ["action"],
    )

    _build_robomimic(src / br, HERE / "robomimic_bridge" / "bridge_robomimic.hdf5")
    _build_lerobot(src / br, HERE / "lerobot_bridge")


def _bridge_episodes(folder: Path, n: int) -> list[dict]:
    z = np.load(folder / "bridge_debug.npz")
    im = np.load(folder / "bridge_debug_images.npz")
    ends = z["episode_ends"]
    starts = np.r_[0, ends[:-1]]
    return [
        {"action": z["action"][s:e], "image": im["image_0"][s:e], "language": str(z["episode_language"][i])}
        for i, (s, e) in enumerate(zip(starts[:n], ends[:n]))
    ]


def _build_robomimic(folder: Path, dst: Path) -> None:
    """robomimic layout: data/demo_N/{actions, obs/agentview_image}, data.attrs env_args / problem_info (json)."""
    import h5py

    dst.parent.mkdir(parents=True, exist_ok=True)
    eps = _bridge_episodes(folder, 3)
    with h5py.File(dst, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps(
            {"env_name": "bridge_widowx", "type": 0, "env_kwargs": {"control_freq": 5}}
        )
        data.attrs["problem_info"] = json.dumps({"language_instruction": eps[0]["language"]})
        for i, ep in enumerate(eps):
            g = data.create_group(f"demo_{i}")
            g.create_dataset("actions", data=ep["action"].astype(np.float64))
            g.create_dataset("obs/agentview_image", data=ep["image"], compression="gzip")
            g.attrs["num_samples"] = len(ep["action"])


def _build_lerobot(folder: Path, dst: Path) -> None:
    """LeRobot codebase v2.1: one parquet per episode, meta/{info.json, tasks.jsonl, episodes.jsonl}."""
    import pyarrow as pa
    import pyarrow.parquet as papq

    eps = _bridge_episodes(folder, 6)
    tasks = {t: i for i, t in enumerate(dict.fromkeys(ep["language"] for ep in eps))}
    (dst / "meta").mkdir(parents=True, exist_ok=True)
    (dst / "data" / "chunk-000").mkdir(parents=True, exist_ok=True)
    index = 0
    for e, ep in enumerate(eps):
        t = len(ep["action"])
        table = pa.table(
            {
                "action": pa.array(list(ep["action"].astype(np.float32)), type=pa.list_(pa.float32(), 7)),
                "timestamp": pa.array(np.arange(t, dtype=np.float32) / 5.0),
                "frame_index": pa.array(np.arange(t, dtype=np.int64)),
                "episode_index": pa.array(np.full(t, e, dtype=np.int64)),
                "index": pa.array(np.arange(index, index + t, dtype=np.int64)),
                "task_index": pa.array(np.full(t, tasks[ep["language"]], dtype=np.int64)),
            }
        )
        index += t
        papq.write_table(table, dst / "data" / "chunk-000" / f"episode_{e:06d}.parquet")
    info = {
        "codebase_version": "v2.1",
        "robot_type": "widowx",
        "fps": 5,
        "total_episodes": len(eps),
        "total_frames": index,
        "chunks_size": 1000,
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "features": {
            "action": {
                "dtype": "float32",
                "shape": [7],
                "names": ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"],
            },
            "timestamp": {"dtype": "float32", "shape": [1], "names": None},
            "frame_index": {"dtype": "int64", "shape": [1], "names": None},
            "episode_index": {"dtype": "int64", "shape": [1], "names": None},
            "index": {"dtype": "int64", "shape": [1], "names": None},
            "task_index": {"dtype": "int64", "shape": [1], "names": None},
        },
    }
    (dst / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    (dst / "meta" / "tasks.jsonl").write_text(
        "".join(json.dumps({"task_index": i, "task": t}) + "\n" for t, i in tasks.items())
    )
    (dst / "meta" / "episodes.jsonl").write_text(
        "".join(
            json.dumps({"episode_index": e, "tasks": [ep["language"]], "length": len(ep["action"])}) + "\n"
            for e, ep in enumerate(eps)
        )
    )


if __name__ == "__main__":
    main()
