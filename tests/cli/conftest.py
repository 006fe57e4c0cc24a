"""Fixtures of the CLI tests: a real-format LeRobot v3 dataset made from the bundled Bridge episodes (one camera)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from omnisat_train.smoke import DATA_DIR

CAM = "observation.images.image_0"
BRIDGE = DATA_DIR / "bridge_widowx.npz"


def write_bridge_lerobot(root: Path, episodes: int = 12) -> Path:
    """The bundled Bridge episodes (real WidowX actions, 64x64 camera frames, instructions) as a LeRobot v3.0
    dataset, written by the package's LeRobot writer (frames encoded to mp4 with PyAV)."""
    from omnisat_train.episodes.lerobot_write import LeRobotWriter

    z, im = np.load(BRIDGE), np.load(DATA_DIR / "bridge_widowx_images.npz")
    ends = z["episode_ends"]
    features = {CAM: {"dtype": "video", "shape": [64, 64, 3]}, "action": {"dtype": "float32", "shape": [7]}}
    with LeRobotWriter(root, fps=5, robot_type="widowx", features=features) as w:
        for i in range(episodes):
            s, e = (0 if i == 0 else int(ends[i - 1])), int(ends[i])
            w.add_episode({CAM: im["image_0"][s:e], "action": z["action"][s:e]}, task=str(z["episode_language"][i]))
    return root


@pytest.fixture(scope="session")
def lerobot_bridge(tmp_path_factory) -> Path:
    return write_bridge_lerobot(tmp_path_factory.mktemp("lerobot") / "bridge")
