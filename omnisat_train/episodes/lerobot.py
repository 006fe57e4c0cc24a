"""LeRobot datasets on disk: ``meta/info.json`` + parquet files with an ``action`` column (codebase v2.x and v3.0).

v2.x keeps one parquet per episode (``data/chunk-000/episode_000000.parquet``) and tasks in ``meta/tasks.jsonl``;
v3.0 packs many episodes per file (``data/chunk-000/file-000.parquet``) and keeps tasks in ``meta/tasks.parquet``.
Both carry ``episode_index`` and ``frame_index`` per row, which is all we need to rebuild episodes. Camera frames
are mp4 videos in LeRobot and are not decoded here.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from omnisat_train.episodes.episode import Episode, make_episode
from omnisat_train.tokenizer.layout import ActionLayout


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


def read_lerobot(
    root: str | Path,
    *,
    embodiment: str,
    layout: ActionLayout,
    action_key: str = "action",
    dims: list[int] | None = None,
) -> list[Episode]:
    """Read every episode of a LeRobot dataset folder (fps from ``meta/info.json``, tasks as instructions)."""
    import pyarrow as pa
    import pyarrow.parquet as papq

    root = Path(root)
    info = _read_info(root)
    fps = info.get("fps")
    if not isinstance(fps, int | float) or fps <= 0:
        raise ValueError(f"{root}/meta/info.json: missing or invalid 'fps' ({fps!r})")
    feature = info.get("features", {}).get(action_key)
    if feature is None:
        raise ValueError(
            f"{root}/meta/info.json: no feature {action_key!r} (has {sorted(info.get('features', {}))})"
        )
    width = int(np.prod(feature.get("shape", [0])))
    files = sorted((root / "data").rglob("*.parquet"))
    if not files:
        raise ValueError(f"{root}: no parquet files under data/")
    tasks = _read_tasks(root)

    per_episode: dict[int, list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]]] = {}
    for f in files:
        try:
            schema = papq.read_schema(f)
        except (pa.ArrowInvalid, OSError) as e:
            raise ValueError(f"{f}: not a readable parquet file ({e})") from e
        need = [action_key, "episode_index", "frame_index"]
        missing = [c for c in need if c not in schema.names]
        if missing:
            raise ValueError(f"{f}: missing columns {missing} (has {schema.names})")
        cols = need + [c for c in ("task_index", "timestamp") if c in schema.names]
        t = papq.read_table(f, columns=cols)
        col = t.column(action_key).combine_chunks()
        if not pa.types.is_list(col.type) and not pa.types.is_fixed_size_list(col.type):
            raise ValueError(f"{f}: column {action_key!r} is {col.type}, expected a list of floats per row")
        flat = col.flatten().to_numpy(zero_copy_only=False)
        if flat.size != width * len(t):
            raise ValueError(
                f"{f}: column {action_key!r} has {flat.size} values for {len(t)} rows; info.json says {width} per row"
            )
        actions = flat.reshape(len(t), width).astype(np.float32)
        ep = t.column("episode_index").to_numpy()
        fr = t.column("frame_index").to_numpy()
        task = t.column("task_index").to_numpy() if "task_index" in cols else None
        for e in np.unique(ep):
            m = ep == e
            per_episode.setdefault(int(e), []).append(
                (actions[m], fr[m], f, task[m] if task is not None else None)
            )

    episodes = []
    for e in sorted(per_episode):
        parts = per_episode[e]
        a = np.concatenate([p[0] for p in parts])
        fr = np.concatenate([p[1] for p in parts])
        order = np.argsort(fr, kind="stable")
        a, fr = a[order], fr[order]
        if not np.array_equal(fr, np.arange(len(fr))):
            raise ValueError(
                f"{parts[0][2]}: episode {e}: frame_index is not 0..{len(fr) - 1} (missing or repeated rows)"
            )
        if dims is not None:
            a = a[:, dims]
        if a.shape[1] != layout.dim:
            raise ValueError(
                f"{parts[0][2]}: {action_key!r} has {a.shape[1]} dims, the layout expects {layout.dim}"
            )
        task_ids = [p[3] for p in parts if p[3] is not None]
        instruction = None
        if task_ids:
            first = int(np.concatenate(task_ids)[0])
            instruction = tasks.get(first)
        episodes.append(
            make_episode(
                parts[0][2],
                actions=a,
                fps=float(fps),
                embodiment=embodiment,
                layout=layout,
                episode_id=f"{root.name}/episode_{e:06d}",
                instruction=instruction,
                meta={
                    "source": str(root),
                    "episode_index": e,
                    "codebase_version": info.get("codebase_version"),
                },
            )
        )
    return episodes
