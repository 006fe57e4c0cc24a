"""Camera videos as frames and back: decode mp4 at exact timestamps, encode uint8 frames to mp4, with PyAV.

Why PyAV (``av``): it is a self-contained wheel (it bundles its own ffmpeg: libx264, mpeg4, libsvtav1 encoders and
every common decoder), it is what LeRobot used before torchcodec, and it needs nothing from torch. torchcodec,
LeRobot's current default, has to match the installed torch build and a system ffmpeg of a supported version, which
is a heavy and brittle install next to a pinned CUDA torch. Decode speed, measured on a shared, heavily loaded
2-core CPU (load 8-12): lossless 4:4:4 h264 decodes ~1.3-4k frames/s at 64x64 and ~150-200 at 256x256, LeRobot's
AV1 (dav1d) at ~8-10k / ~3.5k, and seeking into a packed file to decode a 20-frame episode takes 4-40 ms, RGB
conversion included (``python -m benchmarks.lerobot_video``, ``benchmarks/results/lerobot_video.md``).

Frame lookup is exact or an error: each requested timestamp gets the decoded frame whose presentation time is
nearest, and a nearest frame farther than ``tolerance_s`` (default half a frame period) raises, naming the file and
the timestamp. A frame is never silently repeated or skipped. Decoding starts at a seek to the keyframe before the
first requested time and stops after the last, so reading one episode of a file packing many (LeRobot v3.0) decodes
that episode's stretch only.

Resizing (``size=(H, W)``, the VQ model's input) uses Pillow's bicubic filter, as Emu3's image processor does
(``Emu3ImageProcessor(resample=BICUBIC)``), on the full frame: the aspect ratio is not kept (no crop, no pad).

Encoding round trip (``encode_video`` defaults: libx264, yuv444p, crf 0, i.e. lossless 4:4:4 h264), measured on
real 64x64 Meta-World renders (corner camera, 200 frames): max abs pixel error 2 (RGB<->YUV rounding), mean 0.2,
~2.1 KB/frame. yuv420p, the pixel format of LeRobot's default (libsvtav1, crf 30, g 2), halves the chroma
resolution, which at 64x64 wrecks thin colored edges: max abs error ~164 even with lossless h264 (mean 2.7), ~164
with LeRobot's AV1 settings (mean 3.7). yuv444p at crf 10 gives max ~60, mean 1.6, ~0.9 KB/frame. yuv444p h264
decodes everywhere ffmpeg does (LeRobot, torchcodec, PyAV); browsers play only yuv420p.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

#: libx264 options of :func:`encode_video` / :class:`VideoEncoder` (see the module docstring for the measurements).
DEFAULT_CODEC = "libx264"
DEFAULT_PIX_FMT = "yuv444p"
DEFAULT_CRF = 0
#: Keyframe interval: LeRobot encodes with ``g=2`` so that random access decodes at most one extra frame.
DEFAULT_GOP = 2


def resize_frames(frames: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
    """``[N, h, w, 3]`` uint8 -> ``[N, H, W, 3]`` with Pillow bicubic (unchanged when ``size`` is None or equal)."""
    if size is None or tuple(frames.shape[1:3]) == tuple(size):
        return frames
    from PIL import Image

    h, w = int(size[0]), int(size[1])
    if h < 1 or w < 1:
        raise ValueError(f"image size must be positive (H, W), got {size}")
    out = np.empty((len(frames), h, w, 3), dtype=np.uint8)
    for i, f in enumerate(frames):
        out[i] = np.asarray(Image.fromarray(f).resize((w, h), Image.Resampling.BICUBIC))
    return out


def _open(path: Path) -> Any:
    import av

    if not path.is_file():
        raise ValueError(f"{path}: video file not found")
    try:
        return av.open(str(path))
    except (av.FFmpegError, OSError) as e:
        raise ValueError(f"{path}: not a readable video ({e})") from e


def decode_frames(
    path: str | Path,
    timestamps: Sequence[float] | np.ndarray,
    *,
    tolerance_s: float,
    size: tuple[int, int] | None = None,
) -> np.ndarray:
    """The frames of ``path`` shown at ``timestamps`` (seconds in the file's timeline), ``[N, H, W, 3]`` uint8 RGB.

    Each timestamp gets the decoded frame with the nearest presentation time; if that is farther than
    ``tolerance_s`` (a timestamp past the end of the video, a dropped frame, a wrong ``from_timestamp``) this raises
    ``ValueError`` naming the file, the timestamp and the nearest frame time. Timestamps must be non-decreasing.
    """
    import av

    path = Path(path)
    ts = np.asarray(timestamps, dtype=np.float64)
    if ts.ndim != 1 or len(ts) == 0 or not np.isfinite(ts).all():
        raise ValueError(f"{path}: timestamps must be a non-empty 1-D array of finite seconds")
    if (np.diff(ts) < 0).any():
        raise ValueError(f"{path}: timestamps must be non-decreasing")
    if not tolerance_s > 0:
        raise ValueError(f"{path}: tolerance_s must be > 0, got {tolerance_s}")
    lo, hi = float(ts[0]) - tolerance_s, float(ts[-1]) + tolerance_s
    times: list[float] = []
    images: list[np.ndarray] = []
    container = _open(path)
    try:
        if not container.streams.video:
            raise ValueError(f"{path}: no video stream")
        stream = container.streams.video[0]
        base = stream.time_base
        if lo > 0:
            # To the keyframe at or before ``lo``; the frames before ``lo`` are decoded and dropped below.
            container.seek(int(Fraction(lo) / base), stream=stream, backward=True, any_frame=False)
        before = None  # the last frame before the window and the first after it: the nearest, for the error
        for frame in container.decode(stream):
            if frame.pts is None:
                continue
            t = float(frame.pts * base)
            if t < lo:
                before = (t, frame)
                continue
            times.append(t)
            images.append(frame.to_ndarray(format="rgb24"))
            if t > hi:
                break
        if before is not None:
            times.insert(0, before[0])
            images.insert(0, before[1].to_ndarray(format="rgb24"))
    except av.FFmpegError as e:
        raise ValueError(f"{path}: decoding failed ({e})") from e
    finally:
        container.close()
    if not times:
        raise ValueError(f"{path}: no decodable frame near {ts[0]:.4f}..{ts[-1]:.4f} s (empty video?)")
    t_arr = np.asarray(times)
    order = np.argsort(t_arr, kind="stable")  # decode order is presentation order after the decoder; be safe
    t_arr = t_arr[order]
    pos = np.clip(np.searchsorted(t_arr, ts), 1, max(len(t_arr) - 1, 1))
    left = np.clip(pos - 1, 0, len(t_arr) - 1)
    right = np.clip(pos, 0, len(t_arr) - 1)
    pick = np.where(np.abs(t_arr[left] - ts) <= np.abs(t_arr[right] - ts), left, right)
    err = np.abs(t_arr[pick] - ts)
    if (err > tolerance_s).any():
        i = int(np.argmax(err > tolerance_s))
        raise ValueError(
            f"{path}: no frame at {ts[i]:.4f} s: the nearest decoded frame is at {t_arr[pick[i]]:.4f} s, "
            f"{err[i]:.4g} s away (tolerance {tolerance_s:.4g} s; frames decoded "
            f"{t_arr[0]:.4f}..{t_arr[-1]:.4f} s)"
        )
    return resize_frames(np.stack([images[order[j]] for j in pick]), size)


def decode_images(blobs: Sequence[bytes], where: str, size: tuple[int, int] | None = None) -> np.ndarray:
    """Encoded images (PNG/JPEG bytes, LeRobot ``image`` features) -> ``[N, H, W, 3]`` uint8 RGB, resized."""
    from PIL import Image

    out = []
    for i, b in enumerate(blobs):
        if not b:
            raise ValueError(f"{where}: row {i}: empty image")
        try:
            with Image.open(io.BytesIO(b)) as img:
                out.append(np.asarray(img.convert("RGB"), dtype=np.uint8))
        except OSError as e:
            raise ValueError(f"{where}: row {i}: image does not decode ({e})") from e
    if len({f.shape for f in out}) > 1:
        raise ValueError(f"{where}: images of different sizes {sorted({f.shape for f in out})}")
    return resize_frames(np.stack(out), size)


def encode_png(frame: np.ndarray) -> bytes:
    """One ``[H, W, 3]`` uint8 frame as PNG bytes (lossless)."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(frame)).save(buf, format="PNG")
    return buf.getvalue()


def _rate(fps: float) -> Fraction:
    return Fraction(fps).limit_denominator(1001)


class VideoEncoder:
    """An mp4 file written frame by frame at a constant rate: frame ``i`` is shown at ``i / fps`` seconds.

    ``write`` appends frames (several episodes may share one file, as in LeRobot v3.0), ``num_frames`` is the
    next frame's index, ``close`` flushes the encoder. Use as a context manager, or call ``close``.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        fps: float,
        height: int,
        width: int,
        codec: str = DEFAULT_CODEC,
        pix_fmt: str = DEFAULT_PIX_FMT,
        crf: int | None = DEFAULT_CRF,
        gop: int = DEFAULT_GOP,
    ) -> None:
        import av

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if pix_fmt.startswith("yuv420") and (height % 2 or width % 2):
            raise ValueError(f"{self.path}: {pix_fmt} needs an even frame size, got {height}x{width}")
        try:
            self._container = av.open(str(self.path), "w")
            self._stream = self._container.add_stream(codec, rate=_rate(fps))
        except (av.FFmpegError, ValueError) as e:
            raise ValueError(f"{self.path}: cannot encode with {codec!r} ({e})") from e
        self._stream.width, self._stream.height = int(width), int(height)
        self._stream.pix_fmt = pix_fmt
        self._stream.codec_context.gop_size = int(gop)
        if crf is not None and codec in ("libx264", "libx265"):
            self._stream.options = {"crf": str(int(crf)), "preset": "medium"}
        elif crf is not None and codec == "libsvtav1":
            self._stream.options = {"crf": str(int(crf))}
        self.codec, self.pix_fmt, self.height, self.width = codec, pix_fmt, int(height), int(width)
        self.num_frames = 0
        #: Compressed bytes handed to the muxer so far (the encoder holds back a few frames until ``close``).
        self.bytes_written = 0

    def write(self, frames: np.ndarray) -> None:
        """Append ``[N, H, W, 3]`` uint8 RGB frames."""
        import av

        f = np.asarray(frames)
        if f.dtype != np.uint8 or f.ndim != 4 or f.shape[1:] != (self.height, self.width, 3):
            raise ValueError(
                f"{self.path}: frames must be uint8 [N, {self.height}, {self.width}, 3], got {f.dtype} {f.shape}"
            )
        for img in f:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            frame.pts = self.num_frames
            packets = self._stream.encode(frame)
            self.bytes_written += sum(p.size for p in packets)
            self._container.mux(packets)
            self.num_frames += 1

    def close(self) -> None:
        if self._container is not None:
            try:
                self._container.mux(self._stream.encode(None))
            finally:
                self._container.close()
                self._container = None

    def __enter__(self) -> VideoEncoder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def encode_video(path: str | Path, frames: np.ndarray, *, fps: float, **options: Any) -> Path:
    """Write ``[N, H, W, 3]`` uint8 frames to one mp4 (``options``: see :class:`VideoEncoder`)."""
    f = np.asarray(frames)
    if f.ndim != 4:
        raise ValueError(f"{path}: frames must be [N, H, W, 3], got {f.shape}")
    with VideoEncoder(path, fps=fps, height=f.shape[1], width=f.shape[2], **options) as enc:
        enc.write(f)
    return Path(path)
