"""Named dev datasets (full copies of the public datasets, or the slices of them in ``tests/data``), with layouts,
rates and the conversions each needs. One entry per dataset; ``load_dev_dataset(name, root)`` returns episodes.

Every entry documents its units, so a benchmark can report errors in original units.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from omnisat_train.episodes.convert import poses_to_deltas, resample, select_dims, split_at_gaps
from omnisat_train.episodes.episode import Episode
from omnisat_train.episodes.npz import read_npz
from omnisat_train.tokenizer.layout import ActionLayout

#: Environment variable naming the folder that holds the dev datasets (one sub-folder per dataset).
ROOT_ENV = "OMNISAT_DEV_DATA"

#: PUMA recordings pause between takes; a step longer than this (s, at 10 Hz) starts a new segment.
PUMA_MAX_GAP_S = 0.15


@dataclass(frozen=True)
class DevDataset:
    name: str
    """Registry key."""
    folder: str
    """Sub-folder of the data root."""
    description: str
    """Source, action space and units in one paragraph."""
    units: dict[str, str]
    """Original units per layout group (for reporting errors in original units)."""
    load: Callable[[Path, bool], list[Episode]]
    """``load(folder_path, with_frames) -> episodes``."""


def _robosuite_panda(folder: Path, with_frames: bool) -> list[Episode]:
    return read_npz(
        folder / "panda_osc_pose.npz",
        embodiment="panda_osc",
        layout=ActionLayout.single_arm(7),
        meta_keys=("episode_task",),
    )


def _robosuite_handover(folder: Path, with_frames: bool) -> list[Episode]:
    both = read_npz(
        folder / "twoarm_handover_osc_pose.npz",
        embodiment="panda_osc",
        layout=ActionLayout(
            dim=14, position=(0, 1, 2, 7, 8, 9), rotation=(3, 4, 5, 10, 11, 12), gripper=(6, 13)
        ),
        meta_keys=("episode_task",),
    )
    arm = ActionLayout.single_arm(7)
    return [select_dims(ep, range(k * 7, k * 7 + 7), arm, f"arm{k}") for ep in both for k in (0, 1)]


def _puma(file: str, embodiment: str, time_key: str | None, dt_key: str | None) -> Callable:
    def load(folder: Path, with_frames: bool) -> list[Episode]:
        poses = read_npz(
            folder / file,
            embodiment=embodiment,
            layout=ActionLayout(dim=7, position=(0, 1, 2), rotation=(3, 4, 5, 6)),
            action_keys=("pos", "quat_xyzw"),
            fps=10.0,
            time_key=time_key,
            dt_key=dt_key,
            meta_keys=("episode_task", "episode_source"),
        )
        out = []
        for ep in poses:
            rate = 1.0 / float(np.median(np.diff(ep.timestamps)))
            if not np.isclose(rate, 10.0, rtol=0.1):
                # The ABB "test" demo is recorded at ~93 Hz: resample the absolute pose (nlerp on the quaternion),
                # then difference, so its deltas mean the same motion per step as the 10 Hz demos.
                segments = [resample(ep.with_(fps=rate), 10.0, quat_dims=[(3, 4, 5, 6)])]
            else:
                segments = split_at_gaps(ep, PUMA_MAX_GAP_S)
            out += [poses_to_deltas(s, position=(0, 1, 2), rotation=(3, 4, 5, 6), rotation_format="quat_xyzw")
                    for s in segments]  # fmt: skip
        return out

    return load


def _myodm(dims: list[int], layout: ActionLayout) -> Callable:
    def load(folder: Path, with_frames: bool) -> list[Episode]:
        return read_npz(
            folder / "myodm_hand_object.npz",
            embodiment="myohand",
            layout=layout,
            action_keys="hand_qpos",
            dims=dims,
            time_key="time",
            meta_keys=("episode_task",),
        )

    return load


def _bridge(folder: Path, with_frames: bool) -> list[Episode]:
    return read_npz(
        folder / "bridge_debug.npz",
        embodiment="widowx_bridge",
        layout=ActionLayout.single_arm(7),
        instruction_key="episode_language",
        # View 3 is all-zero padding in this subset (see the dataset README).
        frame_keys=("image_0", "image_1", "image_2") if with_frames else None,
        frames_path=folder / "bridge_debug_images.npz" if with_frames else None,
        meta_keys=("episode_file_path",),
    )


def _mediapipe(folder: Path, with_frames: bool) -> list[Episode]:
    # Keypoint 0 (the wrist) is the origin of the canonical hand frame: always 0, so it is not an action dim.
    return read_npz(
        folder / "mediapipe_right_hand.npz",
        embodiment="mediapipe_hand",
        layout=ActionLayout(dim=60, extra={"fingers": tuple(range(60))}),
        action_keys="keypoints",
        dims=list(range(3, 63)),
    )


def _adroit(folder: Path, with_frames: bool) -> list[Episode]:
    return read_npz(
        folder / "door_v0_demos.npz",
        embodiment="adroit_hand",
        layout=ActionLayout(
            dim=28, position=(0,), rotation=(1, 2, 3), extra={"fingers": tuple(range(4, 28))}
        ),
    )


_OSC = {
    "position": "1.0 = 5 cm/step",
    "rotation": "1.0 = 0.5 rad/step (axis-angle)",
    "gripper": "-1 open, +1 closed",
}
_POSE_DELTA = {"position": "m/step", "rotation": "rad/step (axis-angle of R_t^T R_t+1)"}

DEV_DATASETS: dict[str, DevDataset] = {
    d.name: d
    for d in [
        DevDataset("robosuite_panda", "robosuite_human_demos",
                   "robosuite 1.0.1 human teleop, Panda OSC_POSE deltas + binary gripper, 20 Hz, 5 tasks (1 demo each)",
                   _OSC, _robosuite_panda),
        DevDataset("robosuite_handover", "robosuite_human_demos",
                   "robosuite 1.4.1 TwoArmHandover, 7 demos x 2 Panda arms, each arm a 7-D single-arm stream, 20 Hz",
                   _OSC, _robosuite_handover),
        DevDataset("puma_abb", "puma_real_abb_kinova_ee_poses",
                   "PUMA real ABB absolute EE poses -> deltas at 10 Hz, split at recording gaps > 0.15 s; "
                   "the ~93 Hz test demo resampled to 10 Hz first",
                   _POSE_DELTA, _puma("abb_ee_pose.npz", "puma_abb", None, "delta_t")),
        DevDataset("puma_kinova", "puma_real_abb_kinova_ee_poses",
                   "PUMA real Kinova Jaco2 absolute EE poses -> deltas at 10 Hz",
                   _POSE_DELTA, _puma("kinova_jaco2_ee_pose.npz", "puma_kinova", "t", None)),
        DevDataset("myodm_wrist", "myodm_grab_human_hand",
                   "MyoDM / GRAB human wrist, absolute translation (m) + 3 hinge angles (rad), 50 Hz "
                   "(research-only license: not shipped in tests/data)",
                   {"position": "m", "rotation": "rad"},
                   _myodm(list(range(6)), ActionLayout(dim=6, position=(0, 1, 2), rotation=(3, 4, 5)))),
        DevDataset("myodm_hand", "myodm_grab_human_hand",
                   "MyoDM / GRAB human wrist + 23 finger joints, absolute, 50 Hz (research-only license)",
                   {"position": "m", "rotation": "rad", "fingers": "rad"},
                   _myodm(list(range(29)), ActionLayout(dim=29, position=(0, 1, 2), rotation=(3, 4, 5),
                                                        extra={"fingers": tuple(range(6, 29))}))),
        DevDataset("bridge", "bridge_widowx_octo_debug",
                   "Bridge (WidowX, real) Octo debug subset: delta EE pos (m) + delta Euler (rad) + gripper in [0, 1], "
                   "5 Hz, 25 episodes x 10 steps (smoke check only)",
                   {"position": "m/step", "rotation": "rad/step (Euler)", "gripper": "0 closed .. 1 open"}, _bridge),
        DevDataset("mediapipe_hand", "dexretarget_mediapipe_human_hand",
                   "MediaPipe 3-D hand keypoints 1..20 in the wrist frame (m), 30 Hz, one 621-frame sequence",
                   {"fingers": "m"}, _mediapipe),
        DevDataset("adroit_door", "adroit_door_human_demos",
                   "Adroit door DAPG human demos, 28-D joint position targets normalized to ~[-1, 1], 100 Hz",
                   {"position": "normalized", "rotation": "normalized", "fingers": "normalized"}, _adroit),
    ]
}  # fmt: skip


def load_dev_dataset(
    name: str, root: str | Path | None = None, *, with_frames: bool = False
) -> list[Episode]:
    """Episodes of one named dev dataset.

    Args:
        root: folder holding the dataset folders (``<root>/robosuite_human_demos/...``); defaults to the
            ``OMNISAT_DEV_DATA`` environment variable.
        with_frames: also load camera frames where the dataset has them (Bridge).
    """
    if name not in DEV_DATASETS:
        raise ValueError(f"unknown dev dataset {name!r}; known: {sorted(DEV_DATASETS)}")
    if root is None:
        root = os.environ.get(ROOT_ENV)
        if not root:
            raise ValueError(
                f"load_dev_dataset: pass root= or set {ROOT_ENV} to the folder holding the datasets"
            )
    spec = DEV_DATASETS[name]
    folder = Path(root) / spec.folder
    if not folder.is_dir():
        raise ValueError(f"{folder}: dataset folder for {name!r} not found")
    episodes = spec.load(folder, with_frames)
    for ep in episodes:
        ep.meta["dataset"] = name
    return episodes
