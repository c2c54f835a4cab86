"""The codec: every kind round-trips; any malformed input gives DecodeError and nothing else."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.codec import (
    MAGIC,
    DecodeError,
    decode,
    encode,
    encoding_of,
    header,
    kind_from_encoding,
)
from common.messages import KINDS, Header, Message, Odometry, PointCloud
from tests.strategies import arrays_equal, message

KIND_NAMES = sorted(KINDS)
SETTINGS = settings(max_examples=40, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])


@pytest.mark.parametrize("kind", KIND_NAMES)
def test_every_kind_round_trips(kind: str) -> None:
    @SETTINGS
    @given(message(KINDS[kind]))
    def check(msg: Message) -> None:
        payload = encode(msg)
        back = decode(payload, kind)
        assert arrays_equal(msg, back)
        assert header(payload) == (kind, msg.VERSION)
        assert encode(back) == payload

    check()


def valid_payloads() -> st.SearchStrategy[bytes]:
    return st.sampled_from(KIND_NAMES).flatmap(lambda k: message(KINDS[k])).map(encode)


@SETTINGS
@given(st.binary(max_size=2048))
def test_random_bytes_only_give_decode_error(data: bytes) -> None:
    try:
        decode(data)
    except DecodeError as exc:
        assert exc.reason
    # a random string that happens to decode is fine; any other exception fails the test


@SETTINGS
@given(valid_payloads(), st.data())
def test_truncated_payloads_only_give_decode_error(payload: bytes, data: st.DataObject) -> None:
    cut = data.draw(st.integers(0, len(payload) - 1))
    with pytest.raises(DecodeError):
        decode(payload[:cut])


@SETTINGS
@given(valid_payloads(), st.data())
def test_bit_flipped_payloads_only_give_decode_error_or_a_valid_message(
    payload: bytes, data: st.DataObject
) -> None:
    flips = data.draw(st.lists(st.integers(0, len(payload) * 8 - 1), min_size=1, max_size=8))
    buf = bytearray(payload)
    for bit in flips:
        buf[bit // 8] ^= 1 << (bit % 8)
    try:
        msg = decode(bytes(buf))
    except DecodeError:
        return
    assert isinstance(msg, Message)  # a flip inside a value can still be a valid message


def test_arrays_decode_without_copy_to_lists() -> None:
    pts = np.random.default_rng(0).random((120_000, 4), dtype=np.float32)
    payload = encode(PointCloud(header=Header(stamp=1.0), points=pts))
    assert len(payload) < pts.nbytes + 200  # raw bytes, not a list of floats
    back = decode(payload, PointCloud)
    assert back.points.base is not None  # a view on the received buffer (np.frombuffer)
    np.testing.assert_array_equal(back.points, pts)


def test_wrong_kind_and_version_are_refused() -> None:
    odom = encode(Odometry(header=Header(stamp=1.0), x=1, y=2))
    with pytest.raises(DecodeError, match="wrong kind Odometry"):
        decode(odom, PointCloud)
    _, kind, _, body = msgpack.unpackb(odom)
    with pytest.raises(DecodeError, match="version 99"):
        decode(msgpack.packb([MAGIC, kind, 99, body]))
    with pytest.raises(DecodeError, match="unknown kind"):
        decode(msgpack.packb([MAGIC, "Nope", 1, body]))


@pytest.mark.parametrize(
    ("points", "reason"),
    [
        ({"dtype": "float64", "shape": [1, 4], "data": b"\0" * 32}, "dtype"),
        ({"dtype": "float32", "shape": [1, 3], "data": b"\0" * 12}, "shape"),
        ({"dtype": "float32", "shape": [2, 4], "data": b"\0" * 16}, "bytes"),
        ({"dtype": "float32", "shape": [10**9, 4], "data": b""}, "too large"),
        ({"dtype": "bogus", "shape": [1, 4], "data": b""}, "header"),
        ({"dtype": "float32", "shape": [1, 4], "buf": 3}, "buffer"),
    ],
)
def test_bad_arrays_are_refused_with_a_reason(points: dict[str, object], reason: str) -> None:
    body = {"header": {"stamp": 1.0}, "points": points}
    with pytest.raises(DecodeError, match=reason):
        decode(msgpack.packb([MAGIC, "PointCloud", 1, body]))


def test_trailing_bytes_and_missing_buffers_are_refused() -> None:
    payload = encode(PointCloud(header=Header(stamp=1.0), points=np.ones((2, 4), np.float32)))
    with pytest.raises(DecodeError, match="unexpected bytes"):
        decode(payload + b"\x00")
    with pytest.raises(DecodeError, match="buffer 0"):
        decode(payload[: payload.rindex(b"\xc6")])
    assert msgpack.unpackb(payload)[0] == MAGIC  # still one plain msgpack object


def test_non_bytes_and_empty_payloads() -> None:
    for bad in (None, 3, "text", b""):
        with pytest.raises(DecodeError):
            decode(bad)


def test_encoding_string_carries_kind_and_version() -> None:
    assert kind_from_encoding(encoding_of(PointCloud)) == ("PointCloud", 1)
    assert kind_from_encoding("application/json") is None
    assert kind_from_encoding("application/msgpack;sarbot.X/notanumber") is None
