"""RLDS TFRecord shards (Bridge / Open-X / DROID as written by TFDS), read without TensorFlow.

A TFRecord file is a sequence of records ``[u64 length][u32 masked crc32c(length)][data][u32 masked crc32c(data)]``
(little endian). In RLDS each record is one episode: a ``tf.train.Example`` whose features are the episode's steps
flattened per key, e.g. ``steps/action`` holds ``T * 7`` floats and ``steps/observation/image_0`` holds T JPEG
strings. The Example schema is four tiny messages; we declare it here and let the ``protobuf`` runtime parse it.
"""

from __future__ import annotations

import io
import struct
from collections.abc import Iterator, Sequence
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from omnisat_train.episodes.episode import Episode, make_episode
from omnisat_train.tokenizer.layout import ActionLayout

# ---------------------------------------------------------------------------------------------------------------
# TFRecord framing


@lru_cache(maxsize=1)
def _crc32c_table() -> tuple[int, ...]:
    poly = 0x82F63B78  # Castagnoli, reflected
    table = []
    for n in range(256):
        c = n
        for _ in range(8):
            c = (c >> 1) ^ poly if c & 1 else c >> 1
        table.append(c)
    return tuple(table)


def crc32c(data: bytes) -> int:
    """CRC-32C (Castagnoli) of ``data``; pure Python (no crc32c wheel is a dependency), ~10 MB/s."""
    table = _crc32c_table()
    crc = 0xFFFFFFFF
    for b in data:
        crc = table[(crc ^ b) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


def masked_crc32c(data: bytes) -> int:
    crc = crc32c(data)
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def iter_tfrecords(path: str | Path, *, verify_crc: bool = True) -> Iterator[bytes]:
    """Yield the raw records of one TFRecord file; a truncated or corrupt file raises ValueError naming it."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    with open(path, "rb") as f:
        index = 0
        while True:
            head = f.read(12)
            if not head:
                return
            if len(head) < 12:
                raise ValueError(f"{path}: record {index}: truncated header ({len(head)} of 12 bytes)")
            (length,) = struct.unpack("<Q", head[:8])
            (len_crc,) = struct.unpack("<I", head[8:])
            if masked_crc32c(head[:8]) != len_crc:
                raise ValueError(f"{path}: record {index}: length checksum mismatch (not a TFRecord file?)")
            data = f.read(length)
            tail = f.read(4)
            if len(data) < length or len(tail) < 4:
                raise ValueError(f"{path}: record {index}: truncated data ({len(data)} of {length} bytes)")
            if verify_crc and masked_crc32c(data) != struct.unpack("<I", tail)[0]:
                raise ValueError(f"{path}: record {index}: data checksum mismatch (corrupt file)")
            yield data
            index += 1


def write_tfrecords(path: str | Path, records: Sequence[bytes]) -> None:
    """Write records with TFRecord framing (used to build test slices from real shards)."""
    with open(path, "wb") as f:
        for data in records:
            head = struct.pack("<Q", len(data))
            f.write(
                head + struct.pack("<I", masked_crc32c(head)) + data + struct.pack("<I", masked_crc32c(data))
            )


# ---------------------------------------------------------------------------------------------------------------
# tf.train.Example


@lru_cache(maxsize=1)
def _example_class() -> type:
    """``tf.train.Example`` as a dynamic protobuf message (same wire format as tensorflow/core/example)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    F = descriptor_pb2.FieldDescriptorProto
    fdp = descriptor_pb2.FileDescriptorProto(
        name="omnisat_tf_example.proto", package="omnisat_tf", syntax="proto3"
    )

    def message(
        name: str, fields: list[tuple[str, int, int, int, str | None]]
    ) -> descriptor_pb2.DescriptorProto:
        m = fdp.message_type.add(name=name)
        for fname, number, ftype, label, type_name in fields:
            fld = m.field.add(name=fname, number=number, type=ftype, label=label)
            if type_name:
                fld.type_name = type_name
        return m

    rep, opt = F.LABEL_REPEATED, F.LABEL_OPTIONAL
    message("BytesList", [("value", 1, F.TYPE_BYTES, rep, None)])
    message("FloatList", [("value", 1, F.TYPE_FLOAT, rep, None)])
    message("Int64List", [("value", 1, F.TYPE_INT64, rep, None)])
    feature = message(
        "Feature",
        [
            ("bytes_list", 1, F.TYPE_MESSAGE, opt, ".omnisat_tf.BytesList"),
            ("float_list", 2, F.TYPE_MESSAGE, opt, ".omnisat_tf.FloatList"),
            ("int64_list", 3, F.TYPE_MESSAGE, opt, ".omnisat_tf.Int64List"),
        ],
    )
    feature.oneof_decl.add(name="kind")
    for fld in feature.field:
        fld.oneof_index = 0
    features = message("Features", [("feature", 1, F.TYPE_MESSAGE, rep, ".omnisat_tf.Features.FeatureEntry")])
    entry = features.nested_type.add(name="FeatureEntry")
    entry.field.add(name="key", number=1, type=F.TYPE_STRING, label=opt)
    entry.field.add(name="value", number=2, type=F.TYPE_MESSAGE, label=opt, type_name=".omnisat_tf.Feature")
    entry.options.map_entry = True
    message("Example", [("features", 1, F.TYPE_MESSAGE, opt, ".omnisat_tf.Features")])

    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("omnisat_tf.Example"))


def parse_example(record: bytes) -> dict[str, np.ndarray | list[bytes]]:
    """One serialized ``tf.train.Example`` -> {key: float32 / int64 array, or list of bytes}."""
    from google.protobuf.message import DecodeError

    ex = _example_class()()
    try:
        ex.ParseFromString(record)
    except DecodeError as e:
        raise ValueError(f"not a tf.train.Example ({e})") from e
    out: dict[str, Any] = {}
    for key, feat in ex.features.feature.items():
        kind = feat.WhichOneof("kind")
        if kind == "float_list":
            out[key] = np.asarray(feat.float_list.value, dtype=np.float32)
        elif kind == "int64_list":
            out[key] = np.asarray(feat.int64_list.value, dtype=np.int64)
        elif kind == "bytes_list":
            out[key] = list(feat.bytes_list.value)
        else:
            out[key] = np.zeros(0, dtype=np.float32)  # an empty feature: TFDS writes these for empty tensors
    return out


def _decode_images(blobs: list[bytes], where: str) -> np.ndarray:
    from PIL import Image  # optional: only when frames are requested

    frames = []
    for i, b in enumerate(blobs):
        try:
            img = Image.open(io.BytesIO(b)).convert("RGB")
        except Exception as e:  # Pillow raises several unrelated types for bad data
            raise ValueError(f"{where}: step {i}: image does not decode ({e})") from e
        frames.append(np.asarray(img, dtype=np.uint8))
    if len({f.shape for f in frames}) > 1:
        raise ValueError(f"{where}: images of different sizes {sorted({f.shape for f in frames})}")
    return np.stack(frames)


def read_rlds_tfrecord(
    paths: str | Path | Sequence[str | Path],
    *,
    embodiment: str,
    layout: ActionLayout,
    fps: float,
    action_key: str = "steps/action",
    dims: Sequence[int] | None = None,
    instruction_key: str | None = "steps/language_instruction",
    image_keys: Sequence[str] | None = None,
    id_key: str | None = "episode_metadata/file_path",
    verify_crc: bool = True,
) -> list[Episode]:
    """Read every episode of one or more RLDS TFRecord shards.

    Args:
        fps: control rate (RLDS does not store it; Bridge is 5 Hz, DROID 15 Hz).
        action_key: float feature with ``T * A`` values; A is the layout's dim, or the source width when ``dims``
            picks a column subset.
        instruction_key: bytes feature (one string per step; the first non-empty one is used), or None.
        image_keys: bytes features holding one encoded image per step (e.g. ``steps/observation/image_0``);
            decoded with Pillow into ``Episode.frames`` views.
        id_key: bytes feature naming the episode's source (kept in ``meta``), or None.
    """
    if isinstance(paths, str | Path):
        paths = [paths]
    episodes = []
    for path in map(Path, paths):
        for index, record in enumerate(iter_tfrecords(path, verify_crc=verify_crc)):
            where = f"{path}: record {index}"
            try:
                feats = parse_example(record)
            except ValueError as e:
                raise ValueError(f"{where}: {e}") from e
            if action_key not in feats or not isinstance(feats[action_key], np.ndarray):
                raise ValueError(f"{where}: no float feature {action_key!r} (has {sorted(feats)})")
            flat = feats[action_key].astype(np.float32)
            steps = _num_steps(feats, where)
            if flat.size % steps:
                raise ValueError(
                    f"{where}: {action_key!r} has {flat.size} values, not a multiple of {steps} steps"
                )
            a = flat.reshape(steps, -1)
            if dims is not None:
                a = a[:, list(dims)]
            if a.shape[1] != layout.dim:
                raise ValueError(
                    f"{where}: {action_key!r} has {a.shape[1]} dims per step, the layout expects {layout.dim}"
                )
            instruction = None
            if instruction_key and instruction_key in feats:
                texts = [t.decode("utf-8", "replace").strip() for t in feats[instruction_key]]
                instruction = next((t for t in texts if t), None)
            frames = None
            if image_keys:
                views = []
                for k in image_keys:
                    blobs = feats.get(k)
                    if not isinstance(blobs, list) or len(blobs) != steps:
                        raise ValueError(
                            f"{where}: image feature {k!r} missing or not {steps} encoded images"
                        )
                    views.append(_decode_images(blobs, f"{where}: {k}"))
                frames = np.stack(views, axis=1)
            meta: dict[str, Any] = {"source": str(path), "record": index}
            if id_key and isinstance(feats.get(id_key), list) and feats[id_key]:
                meta["source_episode"] = feats[id_key][0].decode("utf-8", "replace")
            episodes.append(
                make_episode(
                    where,
                    actions=a,
                    fps=fps,
                    embodiment=embodiment,
                    layout=layout,
                    episode_id=f"{path.name}/{index}",
                    instruction=instruction,
                    frames=frames,
                    meta=meta,
                )
            )
    return episodes


def _num_steps(feats: dict[str, Any], where: str) -> int:
    """Steps in the episode, from the per-step boolean RLDS markers (``steps/is_first`` is always written)."""
    for key in ("steps/is_first", "steps/is_last", "steps/is_terminal", "steps/reward"):
        v = feats.get(key)
        if isinstance(v, np.ndarray) and v.size:
            return int(v.size)
    raise ValueError(f"{where}: no RLDS step marker (steps/is_first) to count steps")
