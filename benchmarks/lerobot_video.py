"""LeRobot camera videos with PyAV: encode / decode speed, file size and round-trip pixel error per codec setting.

Frames are real Meta-World renders (``reach-v3``, corner camera, random actions) when MuJoCo can render offscreen
(``MUJOCO_GL=egl``, the default here), else a synthetic moving-blob sequence (the JSON says which). Each setting
encodes the frames at 64x64 and at 256x256 (bicubic upscale, for a camera-sized decode rate), then decodes them
with :func:`omnisat_train.episodes.video.decode_frames` at every frame's timestamp, and once more one 20-frame
episode from the middle of the file (a seek), the way ``read_lerobot`` reads a v3.0 file packing many episodes.

    python -m benchmarks.lerobot_video [--frames 200] [--out benchmarks/results]
"""

from __future__ import annotations

import sys

if not __package__:
    sys.exit("run this benchmark as `python -m benchmarks.lerobot_video` from the repository root")

import argparse
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import RESULTS, RunInfo, write_results
from omnisat_train.episodes.video import decode_frames, encode_video, resize_frames

FPS = 80
SETTINGS = [  # (codec, pix_fmt, crf): the writer's default first, LeRobot's defaults last
    ("libx264", "yuv444p", 0),
    ("libx264", "yuv444p", 10),
    ("libx264", "yuv420p", 0),
    ("libx264", "yuv420p", 23),
    ("libsvtav1", "yuv420p", 30),
]


def metaworld_frames(n: int) -> tuple[np.ndarray, str]:
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        import gymnasium as gym
        import metaworld  # noqa: F401 (registers the Meta-World envs)

        env = gym.make("Meta-World/MT1", env_name="reach-v3", render_mode="rgb_array", width=64, height=64,
                       camera_name="corner")  # fmt: skip
        env.reset(seed=0)
        env.action_space.seed(0)
        frames = []
        for _ in range(n):
            env.step(env.action_space.sample())
            frames.append(env.render())
        env.close()
        return np.stack(frames).astype(np.uint8), "metaworld reach-v3 corner camera, 64x64"
    except Exception as e:  # no GL, no metaworld: synthetic frames, said so in the result
        yy, xx = np.mgrid[0:64, 0:64]
        frames = np.zeros((n, 64, 64, 3), np.uint8)
        for t in range(n):
            blob = np.exp(-((xx - 32 - 20 * np.sin(t / 10)) ** 2 + (yy - 32 - 20 * np.cos(t / 13)) ** 2) / 50)
            frames[t] = np.stack([xx * 3 + 60 * blob, yy * 3 + 100 * blob, 128 + 100 * blob], -1).clip(0, 255)
        return frames, f"synthetic moving blob, 64x64 (Meta-World render failed: {type(e).__name__})"


def measure(frames: np.ndarray, codec: str, pix_fmt: str, crf: int, tmp: Path) -> dict[str, Any]:
    path = tmp / f"{codec}_{pix_fmt}_{crf}_{frames.shape[1]}.mp4"
    opts = {"codec": codec, "pix_fmt": pix_fmt, "crf": crf}
    t0 = time.perf_counter()
    encode_video(path, frames, fps=FPS, **opts)
    enc_s = time.perf_counter() - t0
    ts = np.arange(len(frames)) / FPS
    t0 = time.perf_counter()
    out = decode_frames(path, ts, tolerance_s=0.5 / FPS)
    dec_s = time.perf_counter() - t0
    mid = len(frames) // 2
    t0 = time.perf_counter()
    decode_frames(path, ts[mid : mid + 20], tolerance_s=0.5 / FPS)
    seek_s = time.perf_counter() - t0
    err = np.abs(out.astype(np.int16) - frames.astype(np.int16))
    return {
        "codec": codec, "pix_fmt": pix_fmt, "crf": crf, "size": list(frames.shape[1:3]),
        "encode_fps": round(len(frames) / enc_s), "decode_fps": round(len(frames) / dec_s),
        "episode_20_frames_ms": round(seek_s * 1000, 1), "bytes_per_frame": path.stat().st_size // len(frames),
        "max_abs_err": int(err.max()), "p999_abs_err": float(np.percentile(err, 99.9)),
        "mean_abs_err": round(float(err.mean()), 3),
    }  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()
    run = RunInfo.start()
    import av

    frames, source = metaworld_frames(args.frames)
    big = resize_frames(frames, (256, 256))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for codec, pix_fmt, crf in SETTINGS:
            for f in (frames, big):
                rows.append(measure(f, codec, pix_fmt, crf, Path(tmp)))
                print(rows[-1], flush=True)
    result = {**run.metadata(), "frames": args.frames, "fps": FPS, "source": source, "pyav": av.__version__,
              "rows": rows}  # fmt: skip
    lines = [
        f"PyAV {av.__version__} encode/decode of {args.frames} frames ({source}; 256x256 = bicubic upscale), "
        f"{os.cpu_count()} CPU cores (load average at start {run.load_average_start}). Decode = every frame at its timestamp; episode = 20 frames from the middle "
        "(seek + decode). Error = |decoded - source| over all pixels and channels.",
        "",
        "| codec | pix_fmt | crf | size | encode fps | decode fps | 20-frame episode ms | bytes/frame | max err "
        "| p99.9 err | mean err |",
        "| --- | --- | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in rows:
        lines.append(
            f"| {r['codec']} | {r['pix_fmt']} | {r['crf']} | {r['size'][0]}x{r['size'][1]} | {r['encode_fps']:,} "
            f"| {r['decode_fps']:,} | {r['episode_20_frames_ms']} | {r['bytes_per_frame']:,} | {r['max_abs_err']} "
            f"| {r['p999_abs_err']:.0f} | {r['mean_abs_err']} |"
        )
    for p in write_results(args.out, "lerobot_video", result, "\n".join(lines)):
        print(p)


if __name__ == "__main__":
    main()
