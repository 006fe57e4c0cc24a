"""msgpack with numpy arrays, and nothing that executes on load (no pickle).

An array travels as ``{"__ndarray__": True, "dtype": "<u1", "shape": [64, 64, 3], "data": <raw bytes>}``: its
dtype string, shape and C-order bytes (what openpi's ``msgpack_numpy`` sends too, so a client in another language
only needs msgpack). Object, structured and void dtypes are refused both ways: they have no byte layout a peer can
rebuild without pickle. numpy scalars become Python numbers. A decoded array is a fresh writable copy, never a view
of the message buffer.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

ARRAY_KEY = "__ndarray__"
#: dtype kinds that are plain bytes: bool, signed/unsigned int, float, complex, bytes, str.
_PLAIN_KINDS = frozenset("biufcSU")


class CodecError(ValueError):
    """A message is not msgpack, or holds an array this codec refuses."""


def _check_dtype(dtype: np.dtype) -> np.dtype:
    if dtype.kind not in _PLAIN_KINDS or dtype.fields is not None or dtype.hasobject:
        raise CodecError(
            f"arrays of dtype {dtype} cannot be sent (only bool, int, float, complex, bytes, str)"
        )
    return dtype


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        dtype = _check_dtype(obj.dtype)
        data = np.ascontiguousarray(obj).tobytes()
        return {ARRAY_KEY: True, "dtype": dtype.str, "shape": list(obj.shape), "data": data}
    if isinstance(obj, np.generic):
        _check_dtype(obj.dtype)
        return obj.item()
    raise TypeError(f"cannot serialize a {type(obj).__name__}")


def _decode(d: dict[Any, Any]) -> Any:
    if d.get(ARRAY_KEY) is not True:
        return d
    try:
        dtype = _check_dtype(np.dtype(d["dtype"]))
        shape = tuple(int(s) for s in d["shape"])
        data = d["data"]
    except CodecError:
        raise
    except (KeyError, TypeError, ValueError) as e:
        raise CodecError(f"malformed array ({type(e).__name__}: {e})") from e
    if not isinstance(data, bytes) or any(s < 0 for s in shape):
        raise CodecError(f"malformed array: shape {list(shape)}, data of type {type(data).__name__}")
    if len(data) != math.prod(shape) * dtype.itemsize:
        need = math.prod(shape) * dtype.itemsize
        raise CodecError(f"array of {dtype} {list(shape)} needs {need} bytes, got {len(data)}")
    return np.frombuffer(data, dtype=dtype).reshape(shape).copy()


def packb(obj: Any) -> bytes:
    """``obj`` (dicts, lists, numbers, str, bytes, numpy arrays and scalars) as msgpack bytes."""
    try:
        return msgpack.packb(obj, default=_encode, use_bin_type=True)
    except TypeError as e:
        raise CodecError(str(e)) from e


def unpackb(data: bytes) -> Any:
    """Inverse of :func:`packb`; :class:`CodecError` for bytes that are not one msgpack message or a bad array."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise CodecError(f"expected a binary msgpack message, got {type(data).__name__}")
    try:
        return msgpack.unpackb(data, object_hook=_decode, raw=False, strict_map_key=True)
    except CodecError:
        raise
    except Exception as e:  # the decode boundary: whatever bytes arrive, the caller gets one error type
        raise CodecError(f"not a msgpack message ({type(e).__name__}: {e})") from e
