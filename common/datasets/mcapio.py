"""sarbot recordings in MCAP: one channel per key, msgpack messages, JSON Schema per kind.

A file describes itself: each channel's ``message_encoding`` is ``msgpack`` and its schema
(``encoding: jsonschema``, name = the message kind) is :func:`wire_schema`: a JSON Schema of
the *decoded msgpack payload* itself, ``[magic, kind, version, body, bin0, bin1, ...]``, in
which an array is ``{dtype, shape, buf: i}`` (marked ``x-sarbot-array``; its raw
little-endian C-order bytes are payload item ``4 + i``) and a bytes field a msgpack bin
(marked ``x-msgpack: bin``). docs/formats/mcap.md states the rule; with it and the schema a
reader in any language decodes every message. ``log_time`` is when the recorder received a
sample and ``publish_time`` the sample's header stamp, both integer nanoseconds. Payloads are
stored byte for byte as they travelled.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from common.codec import MAGIC, decode
from common.datasets import DatasetError
from common.datasets.textlog import Bad
from common.messages import Header, Message, kind_schema

PROFILE = "sarbot"
MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "jsonschema"
COMPRESSION = {"zstd": CompressionType.ZSTD, "none": CompressionType.NONE}


#: ``x-sarbot-wire`` of :func:`wire_schema`: the rule's name and revision (docs/formats/mcap.md).
WIRE = "sarbot-msgpack/1"


def _wire(node: Any) -> Any:
    """The JSON-mode schema of a body rewritten to the msgpack form (arrays by buffer index,
    bytes as bins)."""
    if isinstance(node, list):
        return [_wire(n) for n in node]
    if not isinstance(node, dict):
        return node
    props = node.get("properties", {})
    if node.get("required") == ["dtype", "shape", "data"] and props.get("data", {}).get("contentEncoding"):
        return {
            **{k: v for k, v in node.items() if k not in ("properties", "required", "description")},
            "x-sarbot-array": True,
            "description": (node.get("description", "numpy array").split(";")[0]
                            + "; its bytes are payload item 4 + buf (a msgpack bin): raw, "
                            "little-endian, C order, len = prod(shape) * itemsize"),
            "properties": {"dtype": props["dtype"], "shape": props["shape"],
                           "buf": {"type": "integer", "minimum": 0,
                                   "description": "index of the bin after the body"}},
            "required": ["dtype", "shape", "buf"],
        }
    if node.get("type") == "string" and str(node.get("format", "")).startswith("base64"):
        kept = {k: v for k, v in node.items() if k not in ("type", "format", "maxLength")}
        return {**kept, "x-msgpack": "bin", "description": "raw bytes: a msgpack bin"}
    return {k: _wire(v) for k, v in node.items()}


def wire_schema(kind: type[Message]) -> dict[str, Any]:
    """JSON Schema (2020-12) of a kind's msgpack payload exactly as stored (see the module doc)."""
    body = _wire(kind_schema(kind))
    defs = body.pop("$defs", {})
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": kind.KIND,
        "description": (f"msgpack array [magic, kind, version, body, bin...]; body is the {kind.KIND} "
                        "message; every x-sarbot-array in it names the bin that holds its bytes"),
        "type": "array",
        "prefixItems": [{"const": MAGIC}, {"const": kind.KIND}, {"const": kind.VERSION}, body],
        "items": {"x-msgpack": "bin", "description": "array buffers, in buf order"},
        "minItems": 4,
        "$defs": defs,
        "x-sarbot-kind": kind.KIND,
        "x-sarbot-version": kind.VERSION,
        "x-sarbot-wire": WIRE,
    }


def payload_info(payload: bytes) -> tuple[type[Message], Header]:
    """(kind, header) of an encoded sarbot message, validated by the codec (so only messages
    a consumer can decode get recorded); :class:`DecodeError` if it is not one."""
    msg = decode(payload)
    return type(msg), msg.header


def to_ns(seconds: float) -> int:
    return max(0, int(round(seconds * 1e9)))


def rotated_path(base: Path, index: int) -> Path:
    """``out.mcap`` → ``out-0003.mcap``: the name of part ``index`` of a rotated recording."""
    return base.with_name(f"{base.stem}-{index:04d}{base.suffix or '.mcap'}")


class McapWriter:
    """Writes sarbot samples into MCAP, starting a new file past ``split_bytes`` of payload or
    ``split_seconds`` of log time (parts are named by :func:`rotated_path`).

    ``schema_of(kind)`` gives the JSON Schema stored for each kind (:func:`wire_schema`).
    """

    def __init__(self, path: str | Path,
                 schema_of: Callable[[type[Message]], dict[str, Any]] = wire_schema, *,
                 split_bytes: int | None = None, split_seconds: float | None = None,
                 compression: str = "zstd", metadata: dict[str, str] | None = None) -> None:
        if compression not in COMPRESSION:
            raise ValueError(f"compression must be one of {', '.join(COMPRESSION)}")
        self.base = Path(path)
        self.split_bytes = split_bytes
        self.split_seconds = split_seconds
        self.compression = COMPRESSION[compression]
        self.metadata = dict(metadata or {})
        self._schema_of = schema_of
        self.files: list[Path] = []
        self.messages = 0
        self._writer: Writer | None = None
        self._stream: Any = None
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self._bytes = 0
        self._first_log: int | None = None

    @property
    def rotating(self) -> bool:
        return bool(self.split_bytes or self.split_seconds)

    def _open(self) -> Writer:
        path = rotated_path(self.base, len(self.files)) if self.rotating else self.base
        path.parent.mkdir(parents=True, exist_ok=True)
        self._stream = path.open("wb")
        self._writer = Writer(self._stream, chunk_size=4 * 1024 * 1024, compression=self.compression)
        self._writer.start(profile=PROFILE, library="sarbot")
        if self.metadata:
            self._writer.add_metadata("sarbot", {**self.metadata, "part": str(len(self.files))})
        self.files.append(path)
        self._channels.clear()
        self._schemas.clear()
        self._bytes = 0
        self._first_log = None
        return self._writer

    def _close_file(self) -> None:
        if self._writer is not None:
            self._writer.finish()
            self._stream.close()
            self._writer = None

    def _channel(self, writer: Writer, key: str, kind: type[Message]) -> int:
        cid = self._channels.get(key)
        if cid is None:
            sid = self._schemas.get(kind.KIND)
            if sid is None:
                data = json.dumps(self._schema_of(kind), separators=(",", ":")).encode()
                sid = writer.register_schema(kind.KIND, SCHEMA_ENCODING, data)
                self._schemas[kind.KIND] = sid
            cid = writer.register_channel(key, MESSAGE_ENCODING, sid,
                                          {"kind": kind.KIND, "version": str(kind.VERSION), "wire": WIRE})
            self._channels[key] = cid
        return cid

    def write(self, key: str, kind: type[Message], payload: bytes, log_time: int, publish_time: int) -> None:
        if self._writer is not None and self.rotating and self._first_log is not None and (
            (self.split_bytes and self._bytes >= self.split_bytes)
            or (self.split_seconds and log_time - self._first_log >= self.split_seconds * 1e9)
        ):
            self._close_file()
        writer = self._writer or self._open()
        cid = self._channel(writer, key, kind)
        seq = self._seq.get(key, 0)
        self._seq[key] = seq + 1
        writer.add_message(cid, log_time=log_time, data=payload, publish_time=publish_time,
                           sequence=seq & 0xFFFFFFFF)
        self._bytes += len(payload)
        self.messages += 1
        if self._first_log is None:
            self._first_log = log_time

    def close(self) -> None:
        if self._writer is None and not self.files:
            self._open()  # an empty recording is still a valid file
        self._close_file()

    def __enter__(self) -> McapWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def mcap_files(source: str | Path) -> list[Path]:
    """The files of a recording: the file itself, its rotated parts, or a folder's ``*.mcap``."""
    source = Path(source)
    if source.is_dir():
        files = sorted(source.glob("*.mcap"))
    elif source.is_file():
        files = [source]
    else:
        files = sorted(source.parent.glob(f"{source.stem}-[0-9][0-9][0-9][0-9]{source.suffix or '.mcap'}"))
    if not files:
        raise DatasetError(f"{source}: no such MCAP recording")
    return files


@dataclass(frozen=True, slots=True)
class Recorded:
    """One message of a recording, as stored."""

    key: str
    kind: str
    payload: bytes
    log_time: int
    publish_time: int
    where: str


def iter_recording(files: list[Path]) -> Iterator[Recorded | Bad]:
    """Messages of the files in the order they were written; a corrupt file ends with a
    :class:`Bad` naming it, and the next file is read."""
    for path in files:
        n = 0
        try:
            with path.open("rb") as f:
                reader = make_reader(f)
                for schema, channel, message in reader.iter_messages(log_time_order=False):
                    n += 1
                    kind = schema.name if schema is not None else channel.metadata.get("kind", "")
                    yield Recorded(channel.topic, kind, message.data, message.log_time,
                                   message.publish_time, f"{path}#{n}")
        except (McapError, OSError, ValueError, EOFError, KeyError) as exc:
            yield Bad(f"{path}#{n + 1}", f"corrupt or truncated MCAP: {type(exc).__name__}: {exc}")


@dataclass
class ChannelInfo:
    key: str
    kind: str
    messages: int = 0
    bytes: int = 0
    first_log: int = 0
    last_log: int = 0
    first_stamp: int = 0
    last_stamp: int = 0

    def rate(self) -> float:
        span = (self.last_log - self.first_log) / 1e9
        return (self.messages - 1) / span if self.messages > 1 and span > 0 else 0.0


@dataclass
class RecordingInfo:
    files: list[Path]
    channels: dict[str, ChannelInfo] = field(default_factory=dict)
    errors: list[Bad] = field(default_factory=list)
    schemas: dict[str, str] = field(default_factory=dict)

    @property
    def messages(self) -> int:
        return sum(c.messages for c in self.channels.values())

    @property
    def start(self) -> int:
        return min((c.first_log for c in self.channels.values()), default=0)

    @property
    def end(self) -> int:
        return max((c.last_log for c in self.channels.values()), default=0)

    def duration(self) -> float:
        return (self.end - self.start) / 1e9


def recording_info(files: list[Path]) -> RecordingInfo:
    """Keys, kinds, counts, bytes and time span of a recording (reads every message)."""
    info = RecordingInfo(files=files)
    for item in iter_recording(files):
        if isinstance(item, Bad):
            info.errors.append(item)
            continue
        c = info.channels.get(item.key)
        if c is None:
            c = info.channels[item.key] = ChannelInfo(item.key, item.kind, first_log=item.log_time,
                                                      first_stamp=item.publish_time)
        c.messages += 1
        c.bytes += len(item.payload)
        c.last_log = item.log_time
        c.last_stamp = item.publish_time
    for path in files:
        try:
            with path.open("rb") as f:
                summary = make_reader(f).get_summary()
        except (McapError, OSError, ValueError, EOFError):
            continue
        if summary is not None:
            for s in summary.schemas.values():
                info.schemas[s.name] = s.encoding
    return info
