"""A ROS 2 bag as a :class:`Recording` played at its bag times (conversion in
:mod:`common.datasets.rosbag`); topics of no type read, or not mapped by ``keys_for``, are
listed in the recording's notes and not played; a message that does not convert is a
:class:`Bad` naming the topic and its time."""

from __future__ import annotations

from collections.abc import Iterator
from functools import partial
from pathlib import Path

from common.datasets import DatasetError
from common.datasets.rosbag import BASE_FRAMES, KIND_OF, ODOMETRY, TF, KeysFor, convert, to_base
from common.datasets.textlog import Bad
from common.messages import Message
from common.playback.timeline import Entry, Item, Recording


def rosbag_recording(path: Path, robot: str, keys_for: KeysFor, quality: int = 90) -> Recording:
    """A rosbag2 bag played at its recorded (bag) times, topics mapped by ``keys_for(topic, type)``."""
    from rosbags.rosbag2 import Reader
    from rosbags.rosbag2.errors import ReaderError
    from rosbags.typesys import Stores, get_typestore

    typestore = get_typestore(Stores.ROS2_HUMBLE)
    try:
        with Reader(path) as reader:
            connections = list(reader.connections)
            span = (reader.start_time / 1e9, reader.end_time / 1e9) if reader.message_count else None
    except (ReaderError, OSError, ValueError) as exc:
        raise DatasetError(f"{path}: not a readable ROS 2 bag: {exc}") from None
    has_odometry = any(c.msgtype == ODOMETRY for c in connections)
    mapped: dict[str, tuple[str, str]] = {}
    notes: list[str] = []
    for c in connections:
        key = keys_for(c.topic, c.msgtype) if c.msgtype in KIND_OF else None
        if c.msgtype == TF and has_odometry:
            key = None
        if key is None:
            notes.append(f"{path}: topic {c.topic} ({c.msgtype}) not played")
        else:
            mapped[c.topic] = (key, c.msgtype)
    if not mapped:
        raise DatasetError(f"{path}: no topic to play ({len(connections)} topics, none of a type read "
                           "or mapped; see --map)")

    def build(msgtype: str, raw: bytes, seq: int, where: str) -> Message:
        try:
            out = convert(msgtype, typestore.deserialize_cdr(raw, msgtype), robot, seq, quality)
        except (ValueError, KeyError, AssertionError) as exc:
            raise DatasetError(f"{where}: {exc}") from None
        if out is None:
            raise DatasetError(f"{where}: no transform to the base frame ({', '.join(BASE_FRAMES)})")
        return out

    def stream() -> Iterator[Entry]:
        seqs: dict[str, int] = {}
        try:
            with Reader(path) as reader:
                wanted = [c for c in reader.connections if c.topic in mapped]
                for conn, t, raw in reader.messages(connections=wanted):
                    key, msgtype = mapped[conn.topic]
                    seq = seqs.get(conn.topic, 0)
                    seqs[conn.topic] = seq + 1
                    where = f"{path}:{conn.topic}@{t}"
                    if msgtype == TF and not to_base(typestore.deserialize_cdr(raw, msgtype)):
                        continue  # transforms between other frames: nothing to play
                    build_it = partial(build, msgtype, bytes(raw), seq, where)
                    yield Item(t / 1e9, key, KIND_OF[msgtype], build_it, where)
        except (ReaderError, OSError, ValueError) as exc:
            yield Bad(str(path), f"corrupt ROS 2 bag: {exc}")

    rec = Recording(str(path), lambda: [stream()], span=span)
    rec.notes.extend(notes)
    return rec
