"""The bytes of one shard sample and of its journal entry: members, id compaction, checksums, format errors.

Members of one sample (webdataset groups them by the key before the first dot)::

    <key>.json               episode_id, embodiment, meta, shapes
    <key>.instruction.npy    [n] text-tokenizer ids
    <key>.vq.npy             [frames, views, h, w] VQ codebook indices (absent for an embodiment without images)
    <key>.action_ids.npy     [sum of packet lengths] action-tokenizer ids, packets concatenated
    <key>.action_lengths.npy [frames] packet lengths
    <key>.actions.npy        [frames, T, D] float32 chunks in original units (optional)
    <key>.state_ids.npy      [sum of state lengths] text ids of each frame's proprioceptive state (optional)
    <key>.state_lengths.npy  [frames] state id counts (with state_ids.npy)

Integer arrays are stored as int16 when every value fits (Emu3's 32768-entry codebook does: ids 0..32767) and as
int32 otherwise; they are always read back as int32.

**Integrity.** A flipped bit inside an id array still decodes to valid, in-range ids that would train silently, so
the shard index in each journal entry (``shard-XXXXXX.json``) stores a CRC-32 of every member, and the readers of a
shard set (:mod:`omnisat_train.data.shards`) verify each member they read. CRC-32 (what TFRecord and Parquet put on
every record / page) catches accidental corruption, the threat here, not tampering; ``zlib.crc32`` runs at ~5 GB/s
where ``hashlib.blake2b`` runs at ~0.8 GB/s on the CI machine. Ids are also range-checked on decode against the
sizes recorded in ``meta.json``. Both together cost ~9 µs per smoke sample (a ~35 µs read + decode). Either
failure, and any unreadable file or member, is a :class:`ShardFormatError` naming the file, the sample key and the
member. Format-1 sets (no checksums) are refused with a re-run hint.
"""

from __future__ import annotations

import io
import json
import re
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from omnisat_train.core.records import FrameTokens, TokenizedEpisode

SHARD_FORMAT = "omnisat-train/tokenized-episode-shards/2"
"""2: per-member checksums in the shard journals, id ranges (VQ codebook, text vocab) in ``meta.json``."""
OLD_FORMATS = ("omnisat-train/tokenized-episode-shards/1",)
CHECKSUM = "crc32"
SHARD_GLOB = "shard-*.tar"
INT16_MAX = np.iinfo(np.int16).max


class ShardFormatError(ValueError):
    """A shard or shard set that is not what this reader expects (wrong format, hash, embodiment, corrupt)."""


def member_checksum(data: bytes) -> int:
    """The checksum of one member's bytes (CRC-32, stored as 8 hex digits)."""
    return zlib.crc32(data)


def read_json(path: str | Path, what: str) -> dict[str, Any]:
    """A json object from ``path``; a missing, unreadable or non-object file is a :class:`ShardFormatError`
    naming the file, what it should be and what is wrong."""
    path = Path(path)
    try:
        obj = json.loads(path.read_bytes())
    except FileNotFoundError:
        raise ShardFormatError(f"{path}: {what} is missing") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ShardFormatError(f"{path}: {what} is not readable JSON ({e})") from None
    if not isinstance(obj, dict):
        raise ShardFormatError(f"{path}: {what} must be a JSON object, got {type(obj).__name__}")
    return obj


def journal_path(shard: str | Path) -> Path:
    """The journal entry (``shard-XXXXXX.json``) of a tar shard."""
    return Path(shard).with_suffix(".json")


def read_journal(path: str | Path) -> dict[str, Any]:
    """A shard journal entry, checked for its ``episodes`` list (errors name the file)."""
    j = read_json(path, "shard journal")
    missing = {"shard", "fingerprint", "episodes", "skipped"} - set(j)
    if missing:
        raise ShardFormatError(f"{path}: shard journal lacks {sorted(missing)}")
    if not isinstance(j["episodes"], list) or not all(isinstance(e, dict) for e in j["episodes"]):
        raise ShardFormatError(f"{path}: shard journal's 'episodes' is not a list of objects")
    return j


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
    has_state = {f.state_ids is not None for f in ep.frames}
    if has_state == {True}:
        states = [np.asarray(f.state_ids).reshape(-1) for f in ep.frames]
        sample["state_ids.npy"] = _npy_bytes(_compact_ids(np.concatenate(states), f"{where} state ids"))
        sample["state_lengths.npy"] = _npy_bytes(np.array([len(x) for x in states], dtype=np.int32))
    elif len(has_state) > 1:
        raise ValueError(f"{where}: some frames have state ids and some do not")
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


#: ``meta.json`` field bounding the ids of each integer member (a ``decode_episode`` id limit).
ID_LIMIT_FIELDS = {
    "vq.npy": "vq_codebook_size",
    "action_ids.npy": "action_vocab_size",
    "instruction.npy": "text_vocab_size",
    "state_ids.npy": "text_vocab_size",
}


def _member_array(files: dict[str, bytes], ext: str, integer: bool = True) -> np.ndarray:
    try:
        a = _npy_load(files[ext])
    except KeyError:
        raise ShardFormatError(f"sample is missing member {ext!r} (has {sorted(files)})") from None
    except (ValueError, EOFError, OSError) as e:
        raise ShardFormatError(f"member {ext!r} is not a readable .npy array ({e})") from None
    if integer and a.dtype.kind not in "iu" and a.size:
        raise ShardFormatError(f"member {ext!r} holds {a.dtype}, expected integer ids")
    return a


_UNSIGNED = {np.dtype(f"<i{n}"): np.dtype(f"<u{n}") for n in (2, 4, 8)}


def _check_ids(a: np.ndarray, ext: str, limit: int | None) -> None:
    if limit is None or a.size == 0:
        return
    # One pass: viewed as unsigned, a negative id is >= 2**(bits - 1), above every valid id a signed dtype holds.
    unsigned = _UNSIGNED.get(a.dtype) or np.dtype(a.dtype.str.replace("i", "u"))
    top = 1 << (8 * a.itemsize - (a.dtype.kind == "i"))
    if int(a.view(unsigned).max()) >= min(limit, top):
        bad = int(a.min()) if a.min() < 0 else int(a.max())
        raise ShardFormatError(
            f"member {ext!r}: id {bad} outside [0, {limit}) ({ID_LIMIT_FIELDS[ext]} recorded in meta.json)"
        )


def decode_episode(
    files: dict[str, bytes], id_limits: dict[str, int | None] | None = None
) -> TokenizedEpisode:
    """The inverse of :func:`encode_episode` (member extension -> bytes, without the key).

    ``id_limits`` (member -> id bound, e.g. :attr:`ShardSet.id_limits`) range-checks the id members. Anything
    unreadable is a :class:`ShardFormatError` naming the member and what is wrong.
    """
    limits = id_limits or {}
    if "json" not in files:
        raise ShardFormatError(f"sample is missing member 'json' (has {sorted(files)})")
    try:
        header = json.loads(files["json"])
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ShardFormatError(f"member 'json' is not readable JSON ({e})") from None
    missing = {"episode_id", "embodiment", "num_frames", "meta"} - set(
        header if isinstance(header, dict) else ()
    )
    if missing:
        raise ShardFormatError(f"member 'json' lacks {sorted(missing)}")
    lengths = _member_array(files, "action_lengths.npy").astype(np.int64)
    ids = _member_array(files, "action_ids.npy")
    instruction = _member_array(files, "instruction.npy")
    _check_ids(ids, "action_ids.npy", limits.get("action_ids.npy"))
    _check_ids(instruction, "instruction.npy", limits.get("instruction.npy"))
    n = header["num_frames"]
    if len(lengths) != n or int(lengths.sum()) != len(ids) or (lengths.size and lengths.min() < 0):
        raise ShardFormatError(
            f"episode {header['episode_id']!r}: {len(lengths)} packet lengths summing to {int(lengths.sum())} "
            f"for {n} frames and {len(ids)} action ids"
        )
    if "vq.npy" in files:
        vq = _member_array(files, "vq.npy")
        _check_ids(vq, "vq.npy", limits.get("vq.npy"))
        if vq.ndim != 4 or len(vq) != n:
            raise ShardFormatError(f"member 'vq.npy': shape {vq.shape}, expected [{n} frames, views, h, w]")
        views = [list(frame) for frame in vq.astype(np.int32)]
    else:
        views = [[] for _ in range(n)]
    packets = np.split(ids.astype(np.int32), np.cumsum(lengths)[:-1])
    states: list[np.ndarray | None] = [None] * n
    if "state_ids.npy" in files:
        st_len = _member_array(files, "state_lengths.npy").astype(np.int64)
        st_ids = _member_array(files, "state_ids.npy")
        _check_ids(st_ids, "state_ids.npy", limits.get("state_ids.npy"))
        if len(st_len) != n or int(st_len.sum()) != len(st_ids) or (st_len.size and st_len.min() < 0):
            raise ShardFormatError(f"episode {header['episode_id']!r}: state lengths do not match state_ids.npy")
        states = list(np.split(st_ids.astype(np.int32), np.cumsum(st_len)[:-1]))
    actions = None
    if "actions.npy" in files:
        actions = np.array(_member_array(files, "actions.npy", integer=False), dtype=np.float32)
    try:
        return TokenizedEpisode(
            episode_id=header["episode_id"],
            embodiment=header["embodiment"],
            instruction_ids=instruction.astype(np.int32),
            frames=[FrameTokens(views=v, action_ids=p, state_ids=st) for v, p, st in zip(views, packets, states)],
            actions=actions,
            meta=header["meta"],
        )
    except ValueError as e:
        raise ShardFormatError(str(e)) from None


def episode_token_counts(ep: TokenizedEpisode) -> dict[str, int]:
    """Local token counts by kind (before the sample builder adds specials and image-row markers)."""
    return {
        "instruction_tokens": int(ep.instruction_ids.size),
        "vq_tokens": int(sum(np.asarray(v).size for f in ep.frames for v in f.views)),
        "action_tokens": int(sum(np.asarray(f.action_ids).size for f in ep.frames)),
        "frames": len(ep.frames),
    }
