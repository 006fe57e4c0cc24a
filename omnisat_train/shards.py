"""Webdataset tar shards of :class:`~omnisat_train.records.TokenizedEpisode`: one shard set per embodiment.

A shard set is a folder::

    <root>/<embodiment>/
        shard-000000.tar     webdataset samples, one per episode (members below)
        shard-000000.json    the shard's journal entry: written after the tar, it marks the shard as done
        ...
        meta.json            the set: format, embodiment spec, action tokenizer content hash, counts, shard list
        norm_stats.json      normalization stats the action tokenizer was checked against
        report.json          skipped (bad) episodes with their reasons

Members of one sample (webdataset groups them by the key before the first dot)::

    <key>.json               episode_id, embodiment, meta, shapes
    <key>.instruction.npy    [n] text-tokenizer ids
    <key>.vq.npy             [frames, views, h, w] VQ codebook indices (absent for an embodiment without images)
    <key>.action_ids.npy     [sum of packet lengths] action-tokenizer ids, packets concatenated
    <key>.action_lengths.npy [frames] packet lengths
    <key>.actions.npy        [frames, T, D] float32 chunks in original units (optional)

Integer arrays are stored as int16 when every value fits (Emu3's 32768-entry codebook does: ids 0..32767) and as
int32 otherwise; they are always read back as int32. Tars are written with a fixed mtime, so the same episodes give
byte-identical shards (which is what the resume test checks), and atomically (temp file + rename), so a killed writer
never leaves a truncated shard behind under the final name.
"""

from __future__ import annotations

import io
import json
import os
import re
import tarfile
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import webdataset as wds

from omnisat_train.records import FrameTokens, TokenizedEpisode

SHARD_FORMAT = "omnisat-train/tokenized-episode-shards/1"
SHARD_GLOB = "shard-*.tar"
INT16_MAX = np.iinfo(np.int16).max


class ShardFormatError(ValueError):
    """A shard or shard set that is not what this reader expects (wrong format, hash, embodiment, corrupt)."""


# --------------------------------------------------------------------------------------------- sample <-> bytes


def _npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


# np.save's version-1.0 header for a C-order array, e.g. {'descr': '<i2', 'fortran_order': False, 'shape': (2, 16), }
_NPY_HEADER = re.compile(
    rb"\{'descr': '([<>|]?[a-z]\d+)', 'fortran_order': False, 'shape': \(([\d, ]*)\), \}"
)


def _npy_load(b: bytes) -> np.ndarray:
    """``np.load`` of one ``.npy`` member; the headers this module writes are parsed directly.

    ``np.load`` parses the header with ``ast.literal_eval``, which was ~45% of the loader's time per sample; the
    data itself is a plain buffer. Anything unexpected takes the ``np.load`` path. Returns a read-only view.
    """
    if b[:8] == b"\x93NUMPY\x01\x00":
        end = 10 + int.from_bytes(b[8:10], "little")
        m = _NPY_HEADER.match(b, 10, end)
        if m:
            shape = tuple(int(x) for x in m.group(2).split(b",") if x.strip())
            return np.frombuffer(b, dtype=np.dtype(m.group(1).decode()), offset=end).reshape(shape)
    return np.load(io.BytesIO(b), allow_pickle=False)


def _compact_ids(a: np.ndarray, what: str) -> np.ndarray:
    """int16 when every id fits, else int32; negative ids are a bug upstream and are refused."""
    a = np.asarray(a)
    if a.size and not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"{what}: ids must be integers, got dtype {a.dtype}")
    if a.size == 0:
        return a.astype(np.int16)
    lo, hi = int(a.min()), int(a.max())
    if lo < 0:
        raise ValueError(f"{what}: negative id {lo}")
    if hi > np.iinfo(np.int32).max:
        raise ValueError(f"{what}: id {hi} does not fit int32")
    return a.astype(np.int16 if hi <= INT16_MAX else np.int32)


def encode_episode(ep: TokenizedEpisode, key: str) -> dict[str, Any]:
    """One :class:`TokenizedEpisode` -> a webdataset sample dict of bytes (``__key__`` plus members)."""
    if not key or "." in key or "/" in key:
        raise ValueError(f"shard key {key!r} must be non-empty and contain no '.' or '/'")
    where = f"episode {ep.episode_id!r}"
    if not ep.frames:
        raise ValueError(f"{where}: no frames (a sample needs at least one keyframe)")
    n_views = {len(f.views) for f in ep.frames}
    if len(n_views) != 1:
        raise ValueError(f"{where}: frames have different numbers of camera views {sorted(n_views)}")
    sample: dict[str, Any] = {"__key__": key}
    grid_shape: list[int] = []
    if n_views.pop():
        shapes = {np.asarray(v).shape for f in ep.frames for v in f.views}
        if len(shapes) != 1 or len(next(iter(shapes))) != 2:
            raise ValueError(f"{where}: VQ grids must all be 2-D of one shape, got {sorted(shapes)}")
        vq = np.stack([np.stack([np.asarray(v) for v in f.views]) for f in ep.frames])
        sample["vq.npy"] = _npy_bytes(_compact_ids(vq, f"{where} VQ grid"))
        grid_shape = list(vq.shape[1:])
    packets = [np.asarray(f.action_ids).reshape(-1) for f in ep.frames]
    sample["action_ids.npy"] = _npy_bytes(_compact_ids(np.concatenate(packets), f"{where} action ids"))
    sample["action_lengths.npy"] = _npy_bytes(np.array([len(p) for p in packets], dtype=np.int32))
    sample["instruction.npy"] = _npy_bytes(_compact_ids(ep.instruction_ids, f"{where} instruction ids"))
    if ep.actions is not None:
        sample["actions.npy"] = _npy_bytes(np.asarray(ep.actions, dtype=np.float32))
    header = {
        "episode_id": ep.episode_id,
        "embodiment": ep.embodiment,
        "num_frames": len(ep.frames),
        "grid_shape": grid_shape,  # [views, h, w], or [] without images
        "meta": ep.meta,
    }
    sample["json"] = json.dumps(header, sort_keys=True).encode()
    return sample


def decode_episode(files: dict[str, bytes]) -> TokenizedEpisode:
    """The inverse of :func:`encode_episode` (member extension -> bytes, without the key)."""
    try:
        header = json.loads(files["json"])
        lengths = _npy_load(files["action_lengths.npy"]).astype(np.int64)
        ids = _npy_load(files["action_ids.npy"]).astype(np.int32)
        instruction = _npy_load(files["instruction.npy"]).astype(np.int32)
    except KeyError as e:
        raise ShardFormatError(f"sample is missing member {e.args[0]!r} (has {sorted(files)})") from None
    n = header["num_frames"]
    if len(lengths) != n or int(lengths.sum()) != len(ids):
        raise ShardFormatError(
            f"episode {header['episode_id']!r}: {len(lengths)} packet lengths summing to {int(lengths.sum())} "
            f"for {n} frames and {len(ids)} action ids"
        )
    if "vq.npy" in files:
        vq = _npy_load(files["vq.npy"]).astype(np.int32)
        views = [list(frame) for frame in vq]
    else:
        views = [[] for _ in range(n)]
    packets = np.split(ids, np.cumsum(lengths)[:-1])
    actions = np.array(_npy_load(files["actions.npy"]), dtype=np.float32) if "actions.npy" in files else None
    return TokenizedEpisode(
        episode_id=header["episode_id"],
        embodiment=header["embodiment"],
        instruction_ids=instruction,
        frames=[FrameTokens(views=v, action_ids=p) for v, p in zip(views, packets)],
        actions=actions,
        meta=header["meta"],
    )


def episode_token_counts(ep: TokenizedEpisode) -> dict[str, int]:
    """Local token counts by kind (before the sample builder adds specials and image-row markers)."""
    return {
        "instruction_tokens": int(ep.instruction_ids.size),
        "vq_tokens": int(sum(np.asarray(v).size for f in ep.frames for v in f.views)),
        "action_tokens": int(sum(np.asarray(f.action_ids).size for f in ep.frames)),
        "frames": len(ep.frames),
    }


# --------------------------------------------------------------------------------------------- one shard


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temp file in the same folder and a rename (never a partial file)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def atomic_write_json(path: str | Path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=1, sort_keys=True) + "\n").encode())


def write_shard(path: str | Path, samples: Iterable[tuple[str, TokenizedEpisode]]) -> list[str]:
    """Write ``(key, episode)`` pairs to one tar shard, atomically; returns the keys written."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    keys = []
    try:
        with open(tmp, "wb") as f:
            # mtime=0: byte-identical shards for identical content; encoder=False: members are already bytes.
            with wds.TarWriter(f, encoder=False, mtime=0) as writer:
                for key, ep in samples:
                    writer.write(encode_episode(ep, key))
                    keys.append(key)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    if len(set(keys)) != len(keys):
        raise ValueError(f"{path}: duplicate sample keys")
    return keys


class ShardReader:
    """Random access to the samples of one tar shard.

    The index (key -> member offsets) is built from the tar headers on first use; reads are a seek and a read per
    member. The file is (re)opened lazily per process, so a reader created before a DataLoader forks its workers is
    safe to use in each of them.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._index: list[tuple[str, dict[str, tuple[int, int]]]] | None = None
        self._file = None
        self._pid = -1

    def _build_index(self) -> list[tuple[str, dict[str, tuple[int, int]]]]:
        groups: dict[str, dict[str, tuple[int, int]]] = {}
        size = self.path.stat().st_size
        try:
            with tarfile.open(self.path, "r:") as tar:
                for m in tar:
                    if not m.isfile():
                        continue
                    if m.offset_data + m.size > size:
                        raise ShardFormatError(f"{self.path}: truncated inside member {m.name!r}")
                    key, _, ext = m.name.rpartition("/")[2].partition(".")
                    groups.setdefault(key, {})[ext] = (m.offset_data, m.size)
        except tarfile.TarError as e:
            raise ShardFormatError(f"{self.path}: not a readable tar shard ({e})") from e
        return list(groups.items())

    @property
    def index(self) -> list[tuple[str, dict[str, tuple[int, int]]]]:
        if self._index is None:
            self._index = self._build_index()
        return self._index

    @property
    def keys(self) -> list[str]:
        return [k for k, _ in self.index]

    def __len__(self) -> int:
        return len(self.index)

    def _fh(self):
        if self._file is None or self._pid != os.getpid():
            self._file = open(self.path, "rb")  # noqa: SIM115 - kept open across reads, closed in close()
            self._pid = os.getpid()
        return self._file

    def read_raw(self, i: int) -> dict[str, bytes]:
        """Member bytes of sample ``i`` (extension -> bytes)."""
        _, members = self.index[i]
        fh = self._fh()
        out = {}
        for ext, (offset, size) in members.items():
            fh.seek(offset)
            out[ext] = fh.read(size)
        return out

    def __getitem__(self, i: int) -> TokenizedEpisode:
        try:
            return decode_episode(self.read_raw(i))
        except ShardFormatError as e:
            raise ShardFormatError(f"{self.path} sample {i} ({self.index[i][0]!r}): {e}") from None

    def __iter__(self) -> Iterator[TokenizedEpisode]:
        for i in range(len(self)):
            yield self[i]

    def close(self) -> None:
        if self._file is not None and self._pid == os.getpid():
            self._file.close()
        self._file = None

    def __getstate__(self) -> dict:
        # Pickled into DataLoader workers: send the index, not an open file.
        return {**self.__dict__, "_file": None, "_pid": -1}


def read_shard(path: str | Path) -> list[TokenizedEpisode]:
    """All episodes of one shard, in write order."""
    reader = ShardReader(path)
    try:
        return list(reader)
    finally:
        reader.close()


# --------------------------------------------------------------------------------------------- a shard set


@dataclass(frozen=True)
class ShardEntry:
    path: Path
    num_samples: int


@dataclass
class ShardSet:
    """A finalized shard set (one embodiment): its metadata and shard list, validated on open."""

    root: Path
    meta: dict[str, Any]

    @classmethod
    def open(
        cls,
        root: str | Path,
        *,
        expect_content_hash: str | None = None,
        expect_embodiment: str | None = None,
    ) -> ShardSet:
        """Open ``root`` (which holds ``meta.json``); raise :class:`ShardFormatError` on any mismatch."""
        root = Path(root)
        meta_path = root / "meta.json"
        if not meta_path.is_file():
            pending = sorted(p.name for p in root.glob("shard-*.json")) if root.is_dir() else []
            hint = (
                f" ({len(pending)} shard journal entries found: pretokenization unfinished?)"
                if pending
                else ""
            )
            raise ShardFormatError(f"{root}: no meta.json, not a finalized shard set{hint}")
        meta = json.loads(meta_path.read_text())
        if meta.get("format") != SHARD_FORMAT:
            raise ShardFormatError(
                f"{root}: format {meta.get('format')!r}, this reader expects {SHARD_FORMAT!r}"
            )
        if expect_embodiment is not None and meta["embodiment"] != expect_embodiment:
            raise ShardFormatError(
                f"{root}: holds embodiment {meta['embodiment']!r}, expected {expect_embodiment!r}"
            )
        if expect_content_hash is not None and meta["action_tokenizer_hash"] != expect_content_hash:
            raise ShardFormatError(
                f"{root}: action ids were made by tokenizer {meta['action_tokenizer_hash']}, "
                f"but the model's tokenizer is {expect_content_hash}; re-run pretokenization"
            )
        for s in meta["shards"]:
            if not (root / s["file"]).is_file():
                raise ShardFormatError(f"{root}: shard {s['file']} listed in meta.json is missing")
        return cls(root=root, meta=meta)

    @property
    def embodiment(self) -> str:
        return self.meta["embodiment"]

    @property
    def content_hash(self) -> str:
        """Content hash of the action tokenizer that produced the action ids."""
        return self.meta["action_tokenizer_hash"]

    @property
    def shards(self) -> list[ShardEntry]:
        return [ShardEntry(self.root / s["file"], int(s["num_samples"])) for s in self.meta["shards"]]

    @property
    def num_samples(self) -> int:
        return sum(s.num_samples for s in self.shards)

    def __iter__(self) -> Iterator[TokenizedEpisode]:
        for entry in self.shards:
            reader = ShardReader(entry.path)
            if len(reader) != entry.num_samples:  # a tar cut between samples still parses: count them
                raise ShardFormatError(
                    f"{entry.path}: {len(reader)} samples, meta.json lists {entry.num_samples}"
                )
            yield from reader
            reader.close()
