"""msgpack + numpy without pickle: arrays round-trip exactly, object arrays and malformed messages are refused."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from omnisat_train.serving.msgpack_numpy import CodecError, packb, unpackb


def test_arrays_and_scalars_round_trip():
    obs = {
        "images": {"image_0": np.arange(64 * 64 * 3, dtype=np.uint8).reshape(64, 64, 3)},
        "state": np.linspace(-1, 1, 7, dtype=np.float32),
        "flags": np.array([True, False]),
        "empty": np.zeros((0, 3), dtype=np.int64),
        "scalar": np.float32(0.5),
        "nested": [1, "two", {"three": np.int16(3)}],
        "transposed": np.arange(6, dtype=np.float64).reshape(2, 3).T,
    }
    back = unpackb(packb(obs))
    for key in ("state", "flags", "empty", "transposed"):
        np.testing.assert_array_equal(back[key], obs[key])
        assert back[key].dtype == obs[key].dtype and back[key].shape == obs[key].shape
    np.testing.assert_array_equal(back["images"]["image_0"], obs["images"]["image_0"])
    assert back["images"]["image_0"].flags.writeable
    assert back["scalar"] == 0.5 and back["nested"] == [1, "two", {"three": 3}]


@pytest.mark.parametrize(
    "bad", [np.array([object()], dtype=object), np.zeros(2, dtype=[("a", "f4"), ("b", "i4")])]
)
def test_object_and_structured_arrays_are_refused(bad):
    with pytest.raises(CodecError, match="cannot be sent"):
        packb({"x": bad})


@pytest.mark.parametrize(
    ("message", "match"),
    [
        (b"\xc1garbage", "not a msgpack message"),
        (b"", "not a msgpack message"),
        ("text", "expected a binary msgpack message"),
        (
            msgpack.packb({"__ndarray__": True, "dtype": "|O", "shape": [1], "data": b"\0" * 8}),
            "cannot be sent",
        ),
        (
            msgpack.packb({"__ndarray__": True, "dtype": "<f4", "shape": [4], "data": b"\0" * 3}),
            "needs 16 bytes, got 3",
        ),
        (msgpack.packb({"__ndarray__": True, "dtype": "<f4"}), "malformed array"),
    ],
)
def test_malformed_messages_raise_one_error_type(message, match):
    with pytest.raises(CodecError, match=match):
        unpackb(message)
