"""Wire format: msgpack ``[MAGIC, kind, version, body]``.

numpy arrays travel as ``{dtype, shape, data}`` with ``data`` as msgpack bin and are
decoded with ``np.frombuffer`` (no copy beyond msgpack's own, never ``.tolist()``). The
kind and version travel inside the payload, and in the zenoh encoding string
(``application/msgpack;sarbot.<Kind>/<version>``), so a receiver can refuse a wrong kind
before decoding. Every malformed input raises :class:`DecodeError` and nothing else.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any, TypeVar, overload

import msgpack
from pydantic import ValidationError

from common.messages import KINDS, Message

MAGIC = "sb"
ENCODING_PREFIX = "application/msgpack;sarbot."
#: Payloads larger than this are refused without parsing (absurd sizes).
MAX_PAYLOAD_BYTES = 256 * 1024 * 1024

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


def encode(msg: Message) -> bytes:
    """Serialize a message; arrays are packed from their buffers without copies to lists."""
    body = msg.model_dump(mode="python")
    packed: bytes = msgpack.packb([MAGIC, msg.KIND, msg.VERSION, body], use_bin_type=True)
    return packed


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
    kind, version, _ = _unpack(payload)
    return kind, version


def _unpack(payload: Any) -> tuple[str, int, dict[str, Any]]:
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise DecodeError(f"payload must be bytes, not {type(payload).__name__}")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise DecodeError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    if not payload:
        raise DecodeError("empty payload")
    try:
        obj = msgpack.unpackb(payload, raw=False, use_list=True, strict_map_key=True)
    except Exception as exc:  # msgpack raises many types (ExtraData, ValueError, ...)
        raise DecodeError(f"not msgpack: {type(exc).__name__}: {exc}"[:200]) from None
    if not (isinstance(obj, list) and len(obj) == 4 and obj[0] == MAGIC):
        raise DecodeError("not a sarbot message (missing [magic, kind, version, body])")
    _, kind, version, body = obj
    if not isinstance(kind, str) or not isinstance(version, int) or isinstance(version, bool):
        raise DecodeError("bad kind or version in message header")
    if not isinstance(body, dict):
        raise DecodeError("message body is not a map")
    return kind, version, body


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
    kind, version, body = _unpack(payload)
    wanted = _kinds(expect)
    if wanted is not None and kind not in wanted:
        raise DecodeError(f"wrong kind {kind}, expected {' or '.join(sorted(wanted))}")
    cls = KINDS.get(kind)
    if cls is None:
        raise DecodeError(f"unknown kind {kind!r}")
    if version != cls.VERSION:
        raise DecodeError(f"{kind} version {version} not supported (this build reads {cls.VERSION})")
    try:
        return cls.model_validate(body)
    except ValidationError as exc:
        raise DecodeError(f"{kind}: {_summarize(exc)}") from None
    except Exception as exc:  # a validator hit something unforeseen: still a bad payload
        raise DecodeError(f"{kind}: {type(exc).__name__}: {exc}"[:200]) from None
