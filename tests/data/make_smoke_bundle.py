"""Rebuild the smoke episodes bundled in ``omnisat_train/smoke/data/`` from the dev datasets (``--src``: the folder
holding full copies of the public datasets, see each tests/data README).

Run once by a maintainer; nothing at training or test time reads ``--src``. The outputs keep the dev datasets'
npz layout (per-step arrays concatenated along axis 0 + ``episode_ends``), so the npz episode reader reads them.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parents[2] / "omnisat_train" / "smoke" / "data"
#: The MediaPipe recording is one continuous 20.7 s take; cut into 3 s segments so the human set has several
#: episodes (for rank/worker sharding and the mixture), each still several 1 s chunks long.
HUMAN_SEGMENT_STEPS = 90


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--src", type=Path, required=True, help="folder holding the dev datasets (../shared/data)")
    src = p.parse_args().src

    # Robot: all 25 Bridge episodes; actions and language unchanged, camera view image_0 only (size budget).
    br = src / "bridge_widowx_octo_debug"
    with np.load(br / "bridge_debug.npz", allow_pickle=False) as z:
        np.savez_compressed(HERE / "bridge_widowx.npz", **{k: z[k] for k in z.files})
    with np.load(br / "bridge_debug_images.npz", allow_pickle=False) as z:
        np.savez_compressed(
            HERE / "bridge_widowx_images.npz",
            image_0=z["image_0"],
            image_is_padding=z["image_is_padding"][:, :1],
            image_view_names=z["image_view_names"][:1],
            episode_ends=z["episode_ends"],
        )

    # Human: MediaPipe right-hand keypoints, cut into consecutive segments (no frame dropped or changed).
    with np.load(
        src / "dexretarget_mediapipe_human_hand" / "mediapipe_right_hand.npz", allow_pickle=False
    ) as z:
        kp, fps = z["keypoints"], z["fps"]
    ends = np.r_[np.arange(HUMAN_SEGMENT_STEPS, len(kp), HUMAN_SEGMENT_STEPS), len(kp)].astype(np.int64)
    np.savez_compressed(HERE / "mediapipe_hand.npz", keypoints=kp, episode_ends=ends, fps=fps)


if __name__ == "__main__":
    main()
