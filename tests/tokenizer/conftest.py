"""Real action data (robosuite Panda teleop, 20 Hz) and one tokenizer fitted on it, shared by the module tests."""

from pathlib import Path

import numpy as np
import pytest

from omnisat_train.tokenizer.config import preset
from omnisat_train.tokenizer.layout import ActionLayout
from omnisat_train.tokenizer.omnisat import OmniSATTokenizer

DATA = Path(__file__).resolve().parents[1] / "data"


def npz_episodes(path: Path, key: str = "action") -> list[np.ndarray]:
    d = np.load(path)
    return np.split(d[key], d["episode_ends"][:-1])


@pytest.fixture(scope="session")
def panda_episodes() -> list[np.ndarray]:
    return npz_episodes(DATA / "robosuite_human_demos" / "panda_osc_pose.npz")


@pytest.fixture(scope="session")
def panda_chunks(panda_episodes) -> np.ndarray:
    ep = panda_episodes[3]
    return np.stack([ep[i : i + 30] for i in range(0, len(ep) - 30, 7)])


@pytest.fixture(scope="session")
def panda_tok(panda_episodes) -> OmniSATTokenizer:
    return OmniSATTokenizer.fit(
        panda_episodes, ActionLayout.single_arm(7), preset("tiny"), embodiment="panda", progress=False
    )


@pytest.fixture(scope="session")
def handover_episodes() -> list[np.ndarray]:
    """Two-arm handover, 14-D: [arm0 pos, rot, grip, arm1 pos, rot, grip]."""
    return npz_episodes(DATA / "robosuite_human_demos" / "twoarm_handover_osc_pose.npz")


@pytest.fixture(scope="session")
def hand_episodes() -> list[np.ndarray]:
    """MediaPipe fingertip positions (thumb, index, middle) relative to the wrist: 9-D, cut into 3 episodes."""
    kp = np.load(DATA / "dexretarget_mediapipe_human_hand" / "mediapipe_right_hand.npz")["keypoints"]
    return [kp[:, [4, 8, 12]].reshape(len(kp), 9)[i : i + 200] for i in range(0, 600, 200)]
