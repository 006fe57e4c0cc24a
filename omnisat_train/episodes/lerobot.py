"""LeRobot datasets on disk: ``meta/info.json`` + parquet files with an ``action`` column (codebase v2.x and v3.0).

v2.x keeps one parquet per episode (``data/chunk-000/episode_000000.parquet``), one mp4 per episode and camera
(``info.json`` ``video_path``, e.g. ``videos/chunk-000/<key>/episode_000000.mp4``) and tasks in
``meta/tasks.jsonl``. v3.0 packs many episodes per file (``data/chunk-000/file-000.parquet``,
``videos/<key>/chunk-000/file-000.mp4``), keeps tasks in ``meta/tasks.parquet`` and, per episode, where its video
stretch lies in ``meta/episodes/*/*.parquet`` (``videos/<key>/chunk_index``, ``file_index``, ``from_timestamp``).
Both carry ``episode_index`` and ``frame_index`` per row, which is all we need to rebuild episodes.

Camera frames (``image_keys``: features of dtype ``video``, or ``image`` stored in the parquet as PNG/JPEG bytes)
are decoded per episode with :mod:`omnisat_train.episodes.video`: row ``t`` gets the video frame shown at the row's
``timestamp`` (plus the episode's ``from_timestamp`` in v3.0), exactly or an error (see ``tolerance_s``). Like the
other readers, :func:`read_lerobot` returns a list of episodes with their frames; :func:`iter_lerobot` yields them
one at a time, decoding each episode's frames as it is yielded. Decode at the size the VQ model takes
(``image_size``) so a dataset's frames stay small in memory.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from omnisat_train.episodes.episode import Episode, make_episode
from omnisat_train.tokenizer.layout import ActionLayout

#: The v2.x video path when ``info.json`` does not give one.
V2_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
#: The v3.0 video path when ``info.json`` does not give one.
V3_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"


def _read_info(root: Path) -> dict:
    p = root / "meta" / "info.json"
    if not p.is_file():
        raise ValueError(f"{root}: not a LeRobot dataset (no meta/info.json)")
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{p}: invalid json ({e})") from e


def _read_tasks(root: Path) -> dict[int, str]:
    jsonl = root / "meta" / "tasks.jsonl"
    if jsonl.is_file():
        tasks = {}
        for n, line in enumerate(jsonl.read_text().splitlines()):
            if line.strip():
                try:
                    row = json.loads(line)
                    tasks[int(row["task_index"])] = str(row["task"])
                except (json.JSONDecodeError, KeyError, ValueError) as e:
                    raise ValueError(f"{jsonl}: line {n + 1}: bad task row ({e})") from e
        return tasks
    pq = root / "meta" / "tasks.parquet"
    if pq.is_file():
        import pyarrow.parquet as papq

        table = papq.read_table(pq).to_pydict()
        # v3.0 writes the task string as the (pandas) index column, named "task" or "__index_level_0__".
        names = table.get("task") or table.get("__index_level_0__")
        if names is None or "task_index" not in table:
            raise ValueError(f"{pq}: expected columns task_index and task")
        return {int(i): str(t) for i, t in zip(table["task_index"], names)}
    return {}


def _vectors(t: Any, key: str, width: int, f: Path) -> np.ndarray:
    """Column ``key`` of table ``t`` as ``[rows, width]`` float32 (list / fixed-size-list / scalar columns)."""
    import pyarrow as pa

    col = t.column(key).combine_chunks()
    if (
        pa.types.is_list(col.type)
        or pa.types.is_fixed_size_list(col.type)
        or pa.types.is_large_list(col.type)
    ):
        flat = col.flatten().to_numpy(zero_copy_only=False)
    elif pa.types.is_floating(col.type) or pa.types.is_integer(col.type):
        flat = col.to_numpy(zero_copy_only=False)
    else:
        raise ValueError(f"{f}: column {key!r} is {col.type}, expected a list of floats per row")
    if flat.size != width * len(t):
        raise ValueError(
            f"{f}: column {key!r} has {flat.size} values for {len(t)} rows; info.json says {width} per row"
        )
    return flat.reshape(len(t), width).astype(np.float32)


def _image_bytes(t: Any, key: str, f: Path) -> list[bytes]:
    """An ``image`` feature column (``struct<bytes, path>`` as HF datasets writes it, or plain binary)."""
    import pyarrow as pa

    col = t.column(key).combine_chunks()
    if pa.types.is_struct(col.type):
        if col.type.get_field_index("bytes") < 0:
            raise ValueError(f"{f}: image column {key!r} has no 'bytes' field ({col.type})")
        col = col.field("bytes")
    if not (pa.types.is_binary(col.type) or pa.types.is_large_binary(col.type)):
        raise ValueError(f"{f}: image column {key!r} is {col.type}, expected encoded image bytes")
    out = col.to_pylist()
    if any(b is None for b in out):
        raise ValueError(
            f"{f}: image column {key!r} has rows without embedded bytes (images stored as paths)"
        )
    return out


class _Videos:
    """Where each (episode, camera) video lies: the mp4 file and the time of the episode's first frame in it."""

    def __init__(self, root: Path, info: dict, keys: Sequence[str]) -> None:
        self.root, self.keys = root, list(keys)
        version = str(info.get("codebase_version", ""))
        self.v3 = version.startswith("v3")
        if not (self.v3 or version.startswith("v2")):
            raise ValueError(f"{root}/meta/info.json: codebase_version {version!r} is not v2.x or v3.0")
        self.template = info.get("video_path") or (V3_VIDEO_PATH if self.v3 else V2_VIDEO_PATH)
        self.chunks_size = int(info.get("chunks_size") or 1000)
        self.rows: dict[int, dict[str, Any]] = {}
        if self.v3 and self.keys:
            self._read_episodes_meta()

    def _read_episodes_meta(self) -> None:
        import pyarrow.parquet as papq

        files = sorted((self.root / "meta" / "episodes").rglob("*.parquet"))
        if not files:
            raise ValueError(f"{self.root}: v3.0 videos need meta/episodes/*/*.parquet (none found)")
        for f in files:
            names = papq.read_schema(f).names
            need = ["episode_index"] + [
                f"videos/{k}/{c}" for k in self.keys for c in ("chunk_index", "file_index", "from_timestamp")
            ]
            missing = [c for c in need if c not in names]
            if missing:
                raise ValueError(f"{f}: missing columns {missing}")
            for row in papq.read_table(f, columns=need).to_pylist():
                self.rows[int(row["episode_index"])] = row

    def locate(self, episode: int, key: str) -> tuple[Path, float]:
        if not self.v3:
            rel = self.template.format(
                episode_chunk=episode // self.chunks_size, video_key=key, episode_index=episode
            )
            return self.root / rel, 0.0
        if episode not in self.rows:
            raise ValueError(f"{self.root}/meta/episodes: no row for episode {episode}")
        row = self.rows[episode]
        rel = self.template.format(
            video_key=key,
            chunk_index=int(row[f"videos/{key}/chunk_index"]),
            file_index=int(row[f"videos/{key}/file_index"]),
        )
        return self.root / rel, float(row[f"videos/{key}/from_timestamp"])


def _camera_features(root: Path, features: dict, image_keys: Sequence[str]) -> dict[str, str]:
    cams = {k: v.get("dtype") for k, v in features.items() if v.get("dtype") in ("video", "image")}
    out = {}
    for k in image_keys:
        if k not in features:
            raise ValueError(
                f"{root}/meta/info.json: camera key {k!r} is not a feature (cameras: {sorted(cams)})"
            )
        if k not in cams:
            raise ValueError(
                f"{root}/meta/info.json: feature {k!r} has dtype {features[k].get('dtype')!r}, not video/image "
                f"(cameras: {sorted(cams)})"
            )
        out[k] = cams[k]
    if len(set(image_keys)) != len(image_keys):
        raise ValueError(f"read_lerobot: image_keys has duplicates {list(image_keys)}")
    return out


def iter_lerobot(
    root: str | Path,
    *,
    embodiment: str,
    layout: ActionLayout,
    action_key: str = "action",
    dims: list[int] | None = None,
    image_keys: Sequence[str] | None = None,
    image_size: tuple[int, int] | Sequence[int] | None = None,
    tolerance_s: float | None = None,
    state_keys: Sequence[str] | None = None,
) -> Iterator[Episode]:
    """Yield every episode of a LeRobot dataset folder in episode order (fps from ``meta/info.json``, tasks as
    instructions). The parquet columns are read up front; camera frames are decoded one episode at a time, as the
    episode is yielded, so a consumer that drops each episode holds one episode's frames at a time.

    Args:
        image_keys: camera features to load as ``Episode.frames`` views, in this order (e.g.
            ``["observation.images.top"]``): dtype ``video`` (mp4, decoded with PyAV) or ``image`` (encoded bytes
            in the parquet).
        image_size: ``(H, W)`` every frame is resized to (Pillow bicubic, aspect ratio not kept); default: as
            stored.
        tolerance_s: how far the nearest video frame may be from a row's timestamp before it is an error (default
            half a frame period, ``0.5 / fps``).
        state_keys: float features (e.g. ``["observation.state"]``) concatenated per row into
            ``Episode.state``, a ``[T, S]`` float32 array (``meta["state_keys"]`` names them).
    """
    import pyarrow as pa
    import pyarrow.parquet as papq
    from tqdm.auto import tqdm

    from omnisat_train.episodes.video import decode_frames, decode_images

    root = Path(root)
    info = _read_info(root)
    fps = info.get("fps")
    if not isinstance(fps, int | float) or fps <= 0:
        raise ValueError(f"{root}/meta/info.json: missing or invalid 'fps' ({fps!r})")
    features = info.get("features", {})
    feature = features.get(action_key)
    if feature is None:
        raise ValueError(f"{root}/meta/info.json: no feature {action_key!r} (has {sorted(features)})")
    width = int(np.prod(feature.get("shape", [0])))
    image_keys = list(image_keys or [])
    cams = _camera_features(root, features, image_keys)
    state_keys = list(state_keys or [])
    for k in state_keys:
        if k not in features or features[k].get("dtype") in ("video", "image", "string"):
            raise ValueError(
                f"{root}/meta/info.json: state key {k!r} is not a numeric feature (has {sorted(features)})"
            )
    state_widths = [int(np.prod(features[k].get("shape", [0]))) for k in state_keys]
    size = None if image_size is None else (int(image_size[0]), int(image_size[1]))
    tol = 0.5 / float(fps) if tolerance_s is None else float(tolerance_s)
    videos = _Videos(root, info, [k for k in image_keys if cams[k] == "video"]) if image_keys else None
    files = sorted((root / "data").rglob("*.parquet"))
    if not files:
        raise ValueError(f"{root}: no parquet files under data/")
    tasks = _read_tasks(root)

    per_episode: dict[int, list[dict[str, Any]]] = {}
    for f in files:
        try:
            schema = papq.read_schema(f)
        except (pa.ArrowInvalid, OSError) as e:
            raise ValueError(f"{f}: not a readable parquet file ({e})") from e
        need = [action_key, "episode_index", "frame_index", *state_keys]
        need += [k for k in image_keys if cams[k] == "image"]
        missing = [c for c in need if c not in schema.names]
        if missing:
            raise ValueError(f"{f}: missing columns {missing} (has {schema.names})")
        cols = need + [c for c in ("task_index", "timestamp") if c in schema.names]
        t = papq.read_table(f, columns=cols)
        actions = _vectors(t, action_key, width, f)
        states = [_vectors(t, k, w, f) for k, w in zip(state_keys, state_widths)]
        ep = t.column("episode_index").to_numpy()
        fr = t.column("frame_index").to_numpy()
        task = t.column("task_index").to_numpy() if "task_index" in cols else None
        stamps = (
            t.column("timestamp").to_numpy().astype(np.float64) if "timestamp" in cols else fr / float(fps)
        )
        blobs = {k: _image_bytes(t, k, f) for k in image_keys if cams[k] == "image"}
        for e in np.unique(ep):
            m = ep == e
            rows = np.flatnonzero(m)
            per_episode.setdefault(int(e), []).append({
                "file": f, "actions": actions[m], "frame": fr[m], "ts": stamps[m],
                "task": task[m] if task is not None else None,
                "state": np.concatenate([s[m] for s in states], axis=1) if states else None,
                "images": {k: [b[i] for i in rows] for k, b in blobs.items()},
            })  # fmt: skip

    bar = tqdm(
        sorted(per_episode), desc=f"lerobot {root.name}", unit="ep", disable=not image_keys, leave=False
    )
    for e in bar:
        parts = per_episode[e]
        src = parts[0]["file"]
        a = np.concatenate([p["actions"] for p in parts])
        fr = np.concatenate([p["frame"] for p in parts])
        order = np.argsort(fr, kind="stable")
        a, fr = a[order], fr[order]
        if not np.array_equal(fr, np.arange(len(fr))):
            raise ValueError(
                f"{src}: episode {e}: frame_index is not 0..{len(fr) - 1} (missing or repeated rows)"
            )
        if dims is not None:
            a = a[:, dims]
        if a.shape[1] != layout.dim:
            raise ValueError(f"{src}: {action_key!r} has {a.shape[1]} dims, the layout expects {layout.dim}")
        task_ids = [p["task"] for p in parts if p["task"] is not None]
        instruction = None
        if task_ids:
            instruction = tasks.get(int(np.concatenate(task_ids)[order][0]))
        meta: dict[str, Any] = {
            "source": str(root),
            "episode_index": e,
            "codebase_version": info.get("codebase_version"),
        }
        state = None
        if state_keys:
            state = np.concatenate([p["state"] for p in parts])[order]
            meta["state_keys"] = state_keys
        frames = None
        if image_keys:
            ts = np.concatenate([p["ts"] for p in parts])[order]
            views = []
            for k in image_keys:
                if cams[k] == "video":
                    path, start = videos.locate(e, k)
                    views.append(decode_frames(path, start + ts, tolerance_s=tol, size=size))
                else:
                    blobs = [b for p in parts for b in p["images"][k]]
                    views.append(decode_images([blobs[i] for i in order], f"{src}: episode {e}: {k}", size))
            if len({v.shape[1:3] for v in views}) > 1:
                raise ValueError(
                    f"{root}: episode {e}: views {image_keys} have different sizes "
                    f"{[v.shape[1:3] for v in views]}; pass image_size=(H, W)"
                )
            frames = np.stack(views, axis=1)
        yield make_episode(
            src,
            actions=a,
            fps=float(fps),
            embodiment=embodiment,
            layout=layout,
            episode_id=f"{root.name}/episode_{e:06d}",
            instruction=instruction,
            frames=frames,
            state=state,
            meta=meta,
        )


def read_lerobot(
    root: str | Path,
    *,
    embodiment: str,
    layout: ActionLayout,
    action_key: str = "action",
    dims: list[int] | None = None,
    image_keys: Sequence[str] | None = None,
    image_size: tuple[int, int] | Sequence[int] | None = None,
    tolerance_s: float | None = None,
    state_keys: Sequence[str] | None = None,
) -> list[Episode]:
    """Every episode of a LeRobot dataset folder, as a list (the arguments are :func:`iter_lerobot`'s)."""
    return list(
        iter_lerobot(
            root, embodiment=embodiment, layout=layout, action_key=action_key, dims=dims, image_keys=image_keys,
            image_size=image_size, tolerance_s=tolerance_s, state_keys=state_keys,
        )
    )  # fmt: skip
