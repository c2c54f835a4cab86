"""Wire format: one msgpack array ``[MAGIC, kind, version, body, buffer0, buffer1, ...]``.

In ``body`` a numpy array is ``{dtype, shape, buf: i}``; its raw bytes are the bin
``buffer<i>`` that follows the body. Any msgpack reader can parse the whole payload, and
this codec decodes arrays with ``np.frombuffer`` straight on the received bytes: no copy at
all on decode, one on encode (never ``.tolist()``). Measured on a 2 MiB point cloud, this
halves the typed layer's cost against bins nested inside the body, which msgpack copies.

The kind and version travel inside the payload, and in the zenoh encoding string
(``application/msgpack;sarbot.<Kind>/<version>``), so a receiver can refuse a wrong kind
before decoding. Every malformed input raises :class:`DecodeError` and nothing else.
"""

from __future__ import annotations

import io
import struct
import threading
from collections.abc import Iterable
from typing import Any, TypeVar, overload

import msgpack
import numpy as np
from pydantic import ValidationError

from common.messages import BUFFERS, KINDS, Message

MAGIC = "sb"
ENCODING_PREFIX = "application/msgpack;sarbot."
#: Payloads larger than this are refused without parsing (absurd sizes).
MAX_PAYLOAD_BYTES = 256 * 1024 * 1024
#: At most this many out-of-line array buffers in one message.
MAX_BUFFERS = 64
_BIN32 = struct.Struct(">BI")
_local = threading.local()

M = TypeVar("M", bound=Message)


class DecodeError(ValueError):
    """A payload is not a valid sarbot message; ``reason`` says why in a few words."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def encoding_of(kind: type[Message] | Message) -> str:
    """The zenoh encoding string for a kind, e.g. ``application/msgpack;sarbot.PointCloud/1``."""
    return f"{ENCODING_PREFIX}{kind.KIND}/{kind.VERSION}"


def kind_from_encoding(encoding: str) -> tuple[str, int] | None:
    """(kind, version) from an encoding string, or None if it is not a sarbot encoding."""
    if not encoding.startswith(ENCODING_PREFIX):
        return None
    kind, _, version = encoding[len(ENCODING_PREFIX):].partition("/")
    try:
        return kind, int(version)
    except ValueError:
        return None


def _packer() -> msgpack.Packer:
    packer = getattr(_local, "packer", None)
    if packer is None:
        packer = _local.packer = msgpack.Packer(use_bin_type=True, autoreset=True)
    return packer


def encode(msg: Message) -> bytes:
    """Serialize a message; array bytes are joined once after the packed body."""
    buffers: list[np.ndarray] = []
    body = msg.model_dump(mode="python", context={BUFFERS: buffers})
    packer = _packer()
    parts: list[Any] = [
        packer.pack_array_header(4 + len(buffers)),
        packer.pack(MAGIC), packer.pack(msg.KIND), packer.pack(msg.VERSION), packer.pack(body),
    ]
    for arr in buffers:
        parts.append(_BIN32.pack(0xC6, arr.nbytes))
        parts.append(arr.data.cast("B") if arr.size else b"")
    return b"".join(parts)


def _kinds(expect: str | type[Message] | Iterable[str | type[Message]] | None) -> set[str] | None:
    if expect is None:
        return None
    if isinstance(expect, str):
        return {expect}
    if isinstance(expect, type):
        return {expect.KIND}
    return {e if isinstance(e, str) else e.KIND for e in expect}


def _summarize(exc: ValidationError) -> str:
    errors = exc.errors(include_url=False, include_input=False)
    first = errors[0]
    loc = ".".join(str(p) for p in first["loc"]) or "message"
    more = f" (+{len(errors) - 1} more)" if len(errors) > 1 else ""
    return f"invalid field {loc}: {first['msg']}{more}"


def header(payload: bytes) -> tuple[str, int]:
    """(kind, version) of a payload without validating its body."""
    kind, version, _, _ = _unpack(payload)
    return kind, version


_BIN_HEADERS = {0xC4: (1, ">B"), 0xC5: (2, ">H"), 0xC6: (4, ">I")}


def _buffers(payload: bytes, pos: int, count: int) -> list[memoryview]:
    """The ``count`` bins that follow the body, as zero-copy views of ``payload``."""
    view = memoryview(payload)
    out = []
    for i in range(count):
        if pos >= len(payload) or payload[pos] not in _BIN_HEADERS:
            raise DecodeError(f"array buffer {i} is missing or not a msgpack bin")
        width, fmt = _BIN_HEADERS[payload[pos]]
        if pos + 1 + width > len(payload):
            raise DecodeError(f"array buffer {i} is truncated")
        (size,) = struct.unpack_from(fmt, payload, pos + 1)
        start = pos + 1 + width
        if start + size > len(payload):
            raise DecodeError(f"array buffer {i} is truncated ({size} bytes declared)")
        out.append(view[start:start + size])
        pos = start + size
    if pos != len(payload):
        raise DecodeError(f"{len(payload) - pos} unexpected bytes after the message")
    return out


def _unpack(payload: Any) -> tuple[str, int, dict[str, Any], list[memoryview]]:
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise DecodeError(f"payload must be bytes, not {type(payload).__name__}")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise DecodeError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    if not payload:
        raise DecodeError("empty payload")
    payload = bytes(payload) if not isinstance(payload, bytes) else payload
    unpacker = msgpack.Unpacker(io.BytesIO(payload), read_size=64 * 1024, raw=False,
                                use_list=True, strict_map_key=True, max_buffer_size=MAX_PAYLOAD_BYTES)
    try:
        n = unpacker.read_array_header()
        if not 4 <= n <= 4 + MAX_BUFFERS:
            raise DecodeError("not a sarbot message (missing [magic, kind, version, body])")
        magic, kind, version, body = (unpacker.unpack() for _ in range(4))
        pos = unpacker.tell()
    except DecodeError:
        raise
    except Exception as exc:  # msgpack raises many types (OutOfData, ValueError, ...)
        raise DecodeError(f"not msgpack: {type(exc).__name__}: {exc}"[:200]) from None
    if magic != MAGIC:
        raise DecodeError("not a sarbot message (bad magic)")
    if not isinstance(kind, str) or not isinstance(version, int) or isinstance(version, bool):
        raise DecodeError("bad kind or version in message header")
    if not isinstance(body, dict):
        raise DecodeError("message body is not a map")
    return kind, version, body, _buffers(payload, pos, n - 4)


@overload
def decode(payload: Any, expect: type[M]) -> M: ...
@overload
def decode(
    payload: Any, expect: str | Iterable[str | type[Message]] | None = None
) -> Message: ...


def decode(
    payload: Any, expect: str | type[Message] | Iterable[str | type[Message]] | None = None
) -> Message:
    """Parse and validate a payload; ``expect`` restricts the accepted kind(s)."""
    kind, version, body, buffers = _unpack(payload)
    wanted = _kinds(expect)
    if wanted is not None and kind not in wanted:
        raise DecodeError(f"wrong kind {kind}, expected {' or '.join(sorted(wanted))}")
    cls = KINDS.get(kind)
    if cls is None:
        raise DecodeError(f"unknown kind {kind!r}")
    if version != cls.VERSION:
        raise DecodeError(f"{kind} version {version} not supported (this build reads {cls.VERSION})")
    try:
        return cls.model_validate(body, context={BUFFERS: buffers})
    except ValidationError as exc:
        raise DecodeError(f"{kind}: {_summarize(exc)}") from None
    except Exception as exc:  # a validator hit something unforeseen: still a bad payload
        raise DecodeError(f"{kind}: {type(exc).__name__}: {exc}"[:200]) from None
