"""Write LeRobot datasets (codebase v3.0), the layout LeRobot's own ``LeRobotDataset`` reads.

::

    meta/info.json                                  fps, robot_type, totals, path templates, features
    meta/tasks.parquet                              task string (pandas index "task") -> task_index
    meta/episodes/chunk-000/file-000.parquet        per episode: length, tasks, data/video file and offsets, stats
    meta/stats.json                                 per feature min / max / mean / std / count / q01..q99
    data/chunk-000/file-000.parquet                 one row per frame: features + index, episode_index,
                                                    frame_index, timestamp, task_index
    videos/<key>/chunk-000/file-000.mp4             every episode of one camera, back to back

Files roll over to ``file-001`` ... when they pass ``data_files_size_in_mb`` / ``video_files_size_in_mb`` (LeRobot's
defaults, 100 / 200 MB), and to the next ``chunk-XXX`` after ``chunks_size`` files. Episode ``i``'s video stretch
is ``[from_timestamp, to_timestamp)`` of its file, frame ``j`` at ``from_timestamp + j / fps``. Video is encoded
with PyAV (:mod:`omnisat_train.episodes.video`: lossless 4:4:4 h264 by default; its docstring has the measured
round-trip error). Everything is built in a temp folder beside ``root`` and renamed into place by
:meth:`LeRobotWriter.finalize` (:func:`omnisat_train.atomic.atomic_directory`): a crash leaves no half dataset.

Stats follow LeRobot's ``compute_stats``: per episode over all its frames (images per channel in [0, 1], shape
``[3, 1, 1]``), aggregated as min of mins, max of maxes, count-weighted mean, pooled variance, and count-weighted
mean of the per-episode quantiles.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Mapping
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import numpy as np

from omnisat_train.atomic import atomic_directory
from omnisat_train.episodes.video import (
    DEFAULT_CODEC,
    DEFAULT_CRF,
    DEFAULT_GOP,
    DEFAULT_PIX_FMT,
    VideoEncoder,
    encode_png,
)

CODEBASE_VERSION = "v3.0"
DEFAULT_CHUNK_SIZE = 1000
DEFAULT_DATA_FILE_SIZE_IN_MB = 100
DEFAULT_VIDEO_FILE_SIZE_IN_MB = 200
CHUNK_FILE_PATTERN = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DEFAULT_DATA_PATH = "data/" + CHUNK_FILE_PATTERN + ".parquet"
DEFAULT_VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE_PATTERN + ".mp4"
DEFAULT_EPISODES_PATH = "meta/episodes/" + CHUNK_FILE_PATTERN + ".parquet"
DEFAULT_TASKS_PATH = "meta/tasks.parquet"
#: The per-frame bookkeeping columns every LeRobot dataset has (LeRobot's ``DEFAULT_FEATURES``).
DEFAULT_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
NUMERIC_DTYPES = ("float32", "float64", "int32", "int64", "bool")
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
_CODEC_NAMES = {"libx264": "h264", "libx265": "hevc", "libsvtav1": "av1", "mpeg4": "mpeg4"}
_MB = 1024 * 1024


def _next(chunk: int, file: int, chunks_size: int) -> tuple[int, int]:
    return (chunk + 1, 0) if file == chunks_size - 1 else (chunk, file + 1)


def _check_features(features: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    if not features:
        raise ValueError("LeRobotWriter: features is empty")
    for key, ft in features.items():
        where = f"LeRobotWriter: feature {key!r}"
        if key in DEFAULT_FEATURES:
            raise ValueError(f"{where} is written by the writer itself ({sorted(DEFAULT_FEATURES)})")
        if "/" in key:
            raise ValueError(f"{where}: names must not contain '/'")
        dtype, shape = ft.get("dtype"), [int(s) for s in ft.get("shape", [])]
        if dtype in ("video", "image"):
            if len(shape) != 3 or shape[2] != 3:
                raise ValueError(f"{where}: {dtype} shape must be [H, W, 3], got {shape}")
            names = ["height", "width", "channels"]
        elif dtype in NUMERIC_DTYPES:
            if len(shape) != 1 or shape[0] < 1:
                raise ValueError(f"{where}: numeric features must be 1-D ([n]), got shape {shape}")
            names = ft.get("names")
            if names is not None and len(names) != shape[0]:
                raise ValueError(f"{where}: {len(names)} names for shape {shape}")
        else:
            raise ValueError(
                f"{where}: dtype {dtype!r} not supported (video, image, {', '.join(NUMERIC_DTYPES)})"
            )
        out[key] = {"dtype": dtype, "shape": shape, "names": list(names) if names is not None else None}
    return out


def _image_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel stats of uint8 frames in [0, 1], exact, from 256-bin histograms (np.quantile's "linear" rule);
    a sort of every pixel would cost ~100x more at Meta-World sizes."""
    hist = np.stack([np.bincount(x[..., c].ravel(), minlength=256) for c in range(3)]).astype(np.float64)
    n = hist[0].sum()
    levels = np.arange(256) / 255.0
    mean = hist @ levels / n
    var = np.maximum(hist @ levels**2 / n - mean**2, 0.0)
    cum = np.cumsum(hist, axis=1)
    nz = hist > 0

    def kth(k: np.ndarray) -> np.ndarray:  # the k-th smallest value (0-based) of each channel
        return np.array([np.searchsorted(cum[c], k[c], side="right") for c in range(3)]) / 255.0

    stats = {
        "min": np.argmax(nz, axis=1) / 255.0,
        "max": (255 - np.argmax(nz[:, ::-1], axis=1)) / 255.0,
        "mean": mean,
        "std": np.sqrt(var),
    }
    for q in QUANTILES:
        pos = np.full(3, q * (n - 1))
        lo, frac = np.floor(pos), pos - np.floor(pos)
        a, b = kth(lo), kth(np.minimum(lo + 1, n - 1))
        stats[f"q{round(q * 100):02d}"] = a + frac * (b - a)
    return {k: v.reshape(3, 1, 1) for k, v in stats.items()}


def _episode_stats(x: np.ndarray, dtype: str) -> dict[str, np.ndarray]:
    """min / max / mean / std / count / quantiles of one episode's values (images per channel, in [0, 1])."""
    if dtype in ("video", "image"):
        stats = _image_stats(x)
    else:
        v = x.reshape(len(x), -1).astype(np.float64)
        stats = {"min": v.min(axis=0), "max": v.max(axis=0), "mean": v.mean(axis=0), "std": v.std(axis=0)}
        stats.update({f"q{round(q * 100):02d}": np.quantile(v, q, axis=0) for q in QUANTILES})
    stats["count"] = np.array([len(x)])
    return stats


def _aggregate(per_episode: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    n = np.array([float(s["count"][0]) for s in per_episode])
    w = (n / n.sum()).reshape(-1, *([1] * per_episode[0]["mean"].ndim))
    means = np.stack([s["mean"] for s in per_episode])
    mean = (w * means).sum(axis=0)
    var = (w * (np.stack([s["std"] for s in per_episode]) ** 2 + (means - mean) ** 2)).sum(axis=0)
    out = {
        "min": np.min([s["min"] for s in per_episode], axis=0),
        "max": np.max([s["max"] for s in per_episode], axis=0),
        "mean": mean,
        "std": np.sqrt(var),
        "count": np.array([int(n.sum())]),
    }
    for q in QUANTILES:
        k = f"q{round(q * 100):02d}"
        out[k] = (w * np.stack([s[k] for s in per_episode])).sum(axis=0)
    return out


def _tasks_table(tasks: dict[str, int]) -> Any:
    """``meta/tasks.parquet`` as ``pandas.DataFrame({"task_index": ...}, index=tasks).to_parquet`` writes it:
    LeRobot reads it with ``pd.read_parquet`` and looks tasks up by the index, so the pandas metadata that makes
    ``task`` the index is written too (by hand: pandas is not a dependency)."""
    import pyarrow as pa

    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
             "metadata": {"encoding": "UTF-8"}},
        ],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
             "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
        "attributes": {},
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }  # fmt: skip
    names = sorted(tasks, key=tasks.get)
    table = pa.table({"task_index": pa.array([tasks[t] for t in names], pa.int64()), "task": pa.array(names)})
    return table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)})


class LeRobotWriter:
    """Build a LeRobot v3.0 dataset episode by episode; :meth:`finalize` writes the metadata and publishes it.

    Example (Meta-World demonstrations)::

        features = {
            "observation.images.corner": {"dtype": "video", "shape": [64, 64, 3]},
            "observation.state": {"dtype": "float32", "shape": [39]},
            "action": {"dtype": "float32", "shape": [4]},
        }
        with LeRobotWriter(root, fps=80, robot_type="sawyer", features=features) as writer:
            writer.add_episode({"observation.images.corner": frames, "observation.state": s, "action": a},
                               task="reach the goal")
        # leaving the block finalizes (or, on an exception, removes the unfinished dataset)
    """

    def __init__(
        self,
        root: str | Path,
        *,
        fps: float,
        features: Mapping[str, Mapping[str, Any]],
        robot_type: str | None = None,
        codec: str = DEFAULT_CODEC,
        pix_fmt: str = DEFAULT_PIX_FMT,
        crf: int | None = DEFAULT_CRF,
        gop: int = DEFAULT_GOP,
        chunks_size: int = DEFAULT_CHUNK_SIZE,
        data_files_size_in_mb: float = DEFAULT_DATA_FILE_SIZE_IN_MB,
        video_files_size_in_mb: float = DEFAULT_VIDEO_FILE_SIZE_IN_MB,
        overwrite: bool = False,
    ) -> None:
        self.root = Path(root)
        if not (isinstance(fps, int | float) and np.isfinite(fps) and fps > 0):
            raise ValueError(f"LeRobotWriter: fps must be a positive number, got {fps!r}")
        if self.root.exists() and not overwrite:
            raise ValueError(f"{self.root}: already exists (pass overwrite=True to replace it)")
        if chunks_size < 1:
            raise ValueError(f"LeRobotWriter: chunks_size must be >= 1, got {chunks_size}")
        self.fps, self.robot_type = fps, robot_type
        self.features = _check_features(features)
        self.video_keys = [k for k, f in self.features.items() if f["dtype"] == "video"]
        self._video_opts = {"codec": codec, "pix_fmt": pix_fmt, "crf": crf, "gop": gop}
        self.chunks_size = int(chunks_size)
        self.data_mb, self.video_mb = float(data_files_size_in_mb), float(video_files_size_in_mb)
        self._stack = ExitStack()
        self._tmp = self._stack.enter_context(atomic_directory(self.root))
        self._open = True
        self.tasks: dict[str, int] = {}
        self._episodes: list[dict[str, Any]] = []
        self._stats: list[dict[str, dict[str, np.ndarray]]] = []
        self._frames = 0
        self._data_pos, self._data_rows, self._data_bytes = (0, 0), [], 0
        self._video: dict[str, tuple[tuple[int, int], VideoEncoder | None]] = {
            k: ((0, 0), None) for k in self.video_keys
        }

    # ------------------------------------------------------------------------------------------------ episodes

    def add_episode(self, data: Mapping[str, np.ndarray], *, task: str) -> int:
        """Append one episode: every feature as a ``[T, *shape]`` array (videos/images ``[T, H, W, 3]`` uint8 RGB).
        Returns its episode index."""
        if not self._open:
            raise ValueError(f"{self.root}: writer already finalized or aborted")
        ep = len(self._episodes)
        where = f"{self.root}: episode {ep}"
        missing, extra = sorted(set(self.features) - set(data)), sorted(set(data) - set(self.features))
        if missing or extra:
            raise ValueError(f"{where}: missing features {missing}, unknown features {extra}")
        if not isinstance(task, str) or not task:
            raise ValueError(f"{where}: task must be a non-empty string")
        arrays: dict[str, np.ndarray] = {}
        lengths = set()
        for key, ft in self.features.items():
            a = np.asarray(data[key])
            if ft["dtype"] in ("video", "image"):
                if a.dtype != np.uint8 or a.shape[1:] != tuple(ft["shape"]):
                    raise ValueError(f"{where}: {key!r} must be uint8 [T, {', '.join(map(str, ft['shape']))}], "
                                     f"got {a.dtype} {a.shape}")  # fmt: skip
            else:
                if a.ndim == 1 and ft["shape"] == [1]:
                    a = a[:, None]
                if a.ndim != 2 or a.shape[1] != ft["shape"][0]:
                    raise ValueError(f"{where}: {key!r} must be [T, {ft['shape'][0]}], got {a.shape}")
                a = a.astype(ft["dtype"])
                if a.dtype.kind == "f" and not np.isfinite(a).all():
                    raise ValueError(f"{where}: {key!r} has non-finite values")
            arrays[key] = a
            lengths.add(len(a))
        if len(lengths) != 1 or 0 in lengths:
            raise ValueError(f"{where}: features have different or zero lengths {sorted(lengths)}")
        n = lengths.pop()
        task_index = self.tasks.setdefault(task, len(self.tasks))
        row: dict[str, Any] = {"episode_index": ep, "tasks": [task], "length": n}

        for key in self.video_keys:
            pos, enc = self._video[key]
            if enc is not None and enc.bytes_written >= self.video_mb * _MB:
                enc.close()
                pos, enc = _next(*pos, self.chunks_size), None
            if enc is None:
                path = self._tmp / DEFAULT_VIDEO_PATH.format(
                    video_key=key, chunk_index=pos[0], file_index=pos[1]
                )
                path.parent.mkdir(parents=True, exist_ok=True)
                h, w, _ = self.features[key]["shape"]
                enc = VideoEncoder(path, fps=self.fps, height=h, width=w, **self._video_opts)
            self._video[key] = (pos, enc)
            start = enc.num_frames
            enc.write(arrays[key])
            row[f"videos/{key}/chunk_index"], row[f"videos/{key}/file_index"] = pos
            row[f"videos/{key}/from_timestamp"] = start / self.fps
            row[f"videos/{key}/to_timestamp"] = enc.num_frames / self.fps

        cols = self._columns(arrays, ep, n, task_index)
        size = sum(c.nbytes for c in cols.values())
        if self._data_rows and self._data_bytes + size >= self.data_mb * _MB:
            self._flush_data()
            self._data_pos = _next(*self._data_pos, self.chunks_size)
        self._data_rows.append(cols)
        self._data_bytes += size
        row["data/chunk_index"], row["data/file_index"] = self._data_pos
        row["dataset_from_index"], row["dataset_to_index"] = self._frames, self._frames + n
        row["meta/episodes/chunk_index"], row["meta/episodes/file_index"] = 0, 0
        self._frames += n
        stats = {k: _episode_stats(a, self.features[k]["dtype"]) for k, a in arrays.items()}
        for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
            stats[k] = _episode_stats(cols[k].to_numpy(zero_copy_only=False), DEFAULT_FEATURES[k]["dtype"])
        for k, s in stats.items():
            for name, v in s.items():
                row[f"stats/{k}/{name}"] = v.tolist()
        self._episodes.append(row)
        self._stats.append(stats)
        return ep

    def _columns(self, arrays: dict[str, np.ndarray], ep: int, n: int, task_index: int) -> dict[str, Any]:
        import pyarrow as pa

        cols: dict[str, Any] = {}
        for key, ft in self.features.items():
            a = arrays[key]
            if ft["dtype"] == "video":
                continue
            if ft["dtype"] == "image":
                blobs = pa.array([encode_png(f) for f in a], pa.binary())
                cols[key] = pa.StructArray.from_arrays([blobs, pa.nulls(n, pa.string())], ["bytes", "path"])
            elif ft["shape"] == [1]:
                cols[key] = pa.array(a[:, 0])
            else:
                cols[key] = pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1)), ft["shape"][0])
        frame = np.arange(n, dtype=np.int64)
        cols["timestamp"] = pa.array((frame / self.fps).astype(np.float32))
        cols["frame_index"] = pa.array(frame)
        cols["episode_index"] = pa.array(np.full(n, ep, dtype=np.int64))
        cols["index"] = pa.array(frame + self._frames)
        cols["task_index"] = pa.array(np.full(n, task_index, dtype=np.int64))
        return cols

    def _flush_data(self) -> None:
        import pyarrow as pa
        import pyarrow.parquet as papq

        if not self._data_rows:
            return
        names = list(self._data_rows[0])
        table = pa.table({k: pa.concat_arrays([r[k] for r in self._data_rows]) for k in names})
        path = self._tmp / DEFAULT_DATA_PATH.format(
            chunk_index=self._data_pos[0], file_index=self._data_pos[1]
        )
        path.parent.mkdir(parents=True, exist_ok=True)
        papq.write_table(table, path)
        self._data_rows, self._data_bytes = [], 0

    # ------------------------------------------------------------------------------------------------ finishing

    def info(self) -> dict[str, Any]:
        """``meta/info.json`` for the episodes added so far."""
        features: dict[str, dict[str, Any]] = {}
        for key, ft in self.features.items():
            features[key] = dict(ft)
            if ft["dtype"] == "video":
                h, w, c = ft["shape"]
                codec = self._video_opts["codec"]
                features[key]["info"] = {
                    "video.height": h, "video.width": w, "video.codec": _CODEC_NAMES.get(codec, codec),
                    "video.pix_fmt": self._video_opts["pix_fmt"], "video.is_depth_map": False,
                    "video.fps": self.fps, "video.channels": c, "has_audio": False,
                }  # fmt: skip
        features.update({k: dict(v) for k, v in DEFAULT_FEATURES.items()})
        return {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "total_episodes": len(self._episodes),
            "total_frames": self._frames,
            "total_tasks": len(self.tasks),
            "chunks_size": self.chunks_size,
            "data_files_size_in_mb": self.data_mb,
            "video_files_size_in_mb": self.video_mb,
            "fps": self.fps,
            "splits": {"train": f"0:{len(self._episodes)}"},
            "data_path": DEFAULT_DATA_PATH,
            "video_path": DEFAULT_VIDEO_PATH if self.video_keys else None,
            "features": features,
        }

    def finalize(self) -> Path:
        """Close the videos, write data and metadata, and move the dataset into place at ``root``."""
        import pyarrow as pa
        import pyarrow.parquet as papq

        if not self._open:
            raise ValueError(f"{self.root}: writer already finalized or aborted")
        if not self._episodes:
            self.abort()
            raise ValueError(f"{self.root}: no episodes added; nothing written")
        try:
            for _, enc in self._video.values():
                if enc is not None:
                    enc.close()
            self._flush_data()
            meta = self._tmp / "meta"
            ep_path = self._tmp / DEFAULT_EPISODES_PATH.format(chunk_index=0, file_index=0)
            ep_path.parent.mkdir(parents=True, exist_ok=True)
            papq.write_table(pa.Table.from_pylist(self._episodes), ep_path)
            papq.write_table(_tasks_table(self.tasks), self._tmp / DEFAULT_TASKS_PATH)
            stats = {k: {n: v.tolist() for n, v in _aggregate([s[k] for s in self._stats]).items()}
                     for k in self._stats[0]}  # fmt: skip
            (meta / "stats.json").write_text(json.dumps(stats, indent=2))
            (meta / "info.json").write_text(json.dumps(self.info(), indent=2))
        except BaseException as e:
            self._open = False
            self._stack.__exit__(type(e), e, e.__traceback__)
            raise
        self._open = False
        self._stack.close()
        return self.root

    def abort(self) -> None:
        """Drop everything written so far; ``root`` is left as it was."""
        if not self._open:
            return
        self._open = False
        for _, enc in self._video.values():
            if enc is not None:
                with contextlib.suppress(Exception):  # the folder is removed next
                    enc.close()
        err = RuntimeError("LeRobotWriter aborted")
        try:
            self._stack.__exit__(RuntimeError, err, None)
        except RuntimeError as e:
            if e is not err:
                raise

    def __enter__(self) -> LeRobotWriter:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if exc_type is None:
            self.finalize()
        else:
            self.abort()
