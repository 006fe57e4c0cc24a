"""Rebuild this slice from the full Octo Bridge debug set (``--src``: ../shared/data/bridge_widowx_octo_debug).

Run once by a maintainer; tests read only the committed ``bridge.npz``. Keeps the actions and instructions of all 25
episodes (tokenizer fitting) and the RGB frames of two camera views for ``FRAME_EPISODES`` only (the VQ round trip).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
FRAME_EPISODES = [0, 1, 3]  # three different tasks
VIEWS = ["image_0", "image_1"]  # primary over-the-shoulder camera and a second third-person camera


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--src", type=Path, required=True)
    src = p.parse_args().src
    meta = np.load(src / "bridge_debug.npz", allow_pickle=False)
    imgs = np.load(src / "bridge_debug_images.npz", allow_pickle=False)
    ends = meta["episode_ends"]
    starts = np.r_[0, ends[:-1]]
    rows = np.concatenate([np.arange(starts[i], ends[i]) for i in FRAME_EPISODES])
    out = {
        "action": meta["action"],
        "episode_ends": ends,
        "episode_language": meta["episode_language"],
        "action_dim_names": meta["action_dim_names"],
        "fps": meta["fps"],
        "frame_episodes": np.asarray(FRAME_EPISODES, dtype=np.int64),
        "view_names": np.asarray(VIEWS),
    }
    for v in VIEWS:
        out[v] = imgs[v][rows]
    np.savez_compressed(HERE / "bridge.npz", **out)


if __name__ == "__main__":
    main()
