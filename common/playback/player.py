"""Plays a :class:`Recording` in its recorded order and timing into a sink (zenoh or a test).

Timing: item k is published at ``wall0 + (t_k − t_0) / speed`` (``speed`` 0: at once), never
earlier than the item before it, so a source whose streams interleave slightly out of time
order (CARMEN logs) keeps its recorded order. Each message is built (file read, encoded)
*before* its deadline, so loading overlaps the wait. Per key, a time going backwards is bad
input like an unreadable file: an error naming the file and line, or with ``skip_bad``
counted, listed in the summary, and skipped.

``--loop`` replays the window again, shifting every header stamp by the window's length plus
one frame period, so time keeps increasing for the consumers.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol, TextIO

from common import keys
from common.codec import DecodeError, decode, encode
from common.datasets import DatasetError
from common.datasets.calib import CalibrationError
from common.datasets.textlog import Bad
from common.messages import Calibration, Message
from common.node import Node, Publisher
from common.playback.calib import CalibrationServer
from common.playback.timeline import Item, Recording, merge

QosChoice = Literal["auto", "sensor", "state", "events"]
#: How many skipped entries the summary lists (all are counted).
MAX_LISTED = 100
#: What building an item may raise for bad input (anything else is a bug and propagates).
BAD_INPUT = (DatasetError, CalibrationError, DecodeError, OSError, ValueError)


class ReplayError(Exception):
    """Bad input met without ``skip_bad``; the message names the file (and line)."""

    def __init__(self, message: str, summary: Summary) -> None:
        super().__init__(message)
        self.summary = summary


@dataclass
class PlayOptions:
    speed: float = 1.0
    loop: bool = False
    start: float = 0.0
    duration: float | None = None
    skip_bad: bool = False
    qos: QosChoice = "auto"
    robot: str | None = None
    calibration: Calibration | None = None
    progress: bool = False


@dataclass
class KeyStats:
    kind: str
    messages: int = 0
    bytes: int = 0


@dataclass
class Summary:
    source: str
    keys: dict[str, KeyStats] = field(default_factory=dict)
    skipped: list[Bad] = field(default_factory=list)
    skipped_count: int = 0
    calibrations: int = 0
    loops: int = 0
    wall_s: float = 0.0
    recording_s: float = 0.0
    stopped: bool = False
    notes: list[str] = field(default_factory=list)

    @property
    def messages(self) -> int:
        return sum(k.messages for k in self.keys.values())

    @property
    def bytes(self) -> int:
        return sum(k.bytes for k in self.keys.values())

    def skip(self, bad: Bad) -> None:
        self.skipped_count += 1
        if len(self.skipped) < MAX_LISTED:
            self.skipped.append(bad)

    def to_dict(self) -> dict[str, Any]:
        return {
            "source": self.source, "messages": self.messages, "bytes": self.bytes,
            "wall_s": round(self.wall_s, 3), "recording_s": round(self.recording_s, 3),
            "loops": self.loops, "stopped": self.stopped, "calibrations_served": self.calibrations,
            "keys": {k: {"kind": v.kind, "messages": v.messages, "bytes": v.bytes}
                     for k, v in sorted(self.keys.items())},
            "skipped_count": self.skipped_count,
            "skipped": [{"where": b.where, "reason": b.reason} for b in self.skipped],
            "notes": self.notes,
        }

    def table(self) -> str:
        width = max([len("KEY"), *(len(k) for k in self.keys)])
        lines = [f"{'KEY':<{width}}  {'KIND':<16} {'MESSAGES':>9} {'BYTES':>13}"]
        for key, st in sorted(self.keys.items()):
            lines.append(f"{key:<{width}}  {st.kind:<16} {st.messages:>9} {st.bytes:>13,}")
        lines.append(f"{'total':<{width}}  {'':<16} {self.messages:>9} {self.bytes:>13,}")
        state = "stopped" if self.stopped else "done"
        lines.append(f"{state}: {self.recording_s:.2f} s of recording in {self.wall_s:.2f} s"
                     f" ({self.loops} pass{'es' if self.loops != 1 else ''}),"
                     f" {self.calibrations} calibration update(s) served")
        if self.skipped_count:
            lines.append(f"skipped {self.skipped_count} bad entr{'ies' if self.skipped_count > 1 else 'y'}:")
            lines += [f"  {b.where}: {b.reason}" for b in self.skipped[:20]]
            if self.skipped_count > 20:
                lines.append(f"  ... and {self.skipped_count - 20} more (see --json)")
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)


class Sink(Protocol):
    """Where played messages go."""

    def publish(self, key: str, kind: type[Message], payload: bytes, qos: keys.QoS) -> None:
        ...

    def calibration(self, key: str, calib: Calibration) -> None:
        ...


class NodeSink:
    """Publishes through a :class:`Node`: one publisher per key, calibration as a queryable."""

    def __init__(self, node: Node) -> None:
        self.node = node
        self._pubs: dict[str, Publisher[Any]] = {}
        self._calib: dict[str, CalibrationServer] = {}

    def publish(self, key: str, kind: type[Message], payload: bytes, qos: keys.QoS) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.node.publisher(key, kind, qos=qos)
        pub.put_payload(payload)

    def calibration(self, key: str, calib: Calibration) -> None:
        server = self._calib.get(key)
        if server is None:
            server = self._calib[key] = CalibrationServer(self.node, key)
        server.set(calib)


class Progress:
    """A one-line text bar on stderr (redrawn in place on a terminal, a line every 5 s otherwise)."""

    def __init__(self, total_s: float | None, stream: TextIO | None = None) -> None:
        self.total = total_s if total_s and total_s > 0 else None
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self._last = 0.0
        self._drawn = False

    def update(self, rel: float, summary: Summary, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last < (0.2 if self.tty else 5.0):
            return
        self._last = now
        if self.total:
            frac = min(max(rel / self.total, 0.0), 1.0)
            filled = int(frac * 30)
            bar = f"[{'#' * filled}{'.' * (30 - filled)}] {frac * 100:5.1f}% {rel:7.1f}/{self.total:.1f} s"
        else:
            bar = f"[{rel:9.1f} s]"
        text = (f"replay {bar}  pass {summary.loops + 1}  {summary.messages} msgs"
                f"  {summary.bytes / 1e6:.1f} MB" + (f"  {summary.skipped_count} skipped"
                                                     if summary.skipped_count else ""))
        if self.tty:
            self.stream.write("\r" + text + "\x1b[K")
            self._drawn = True
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self._drawn:
            self.stream.write("\n")
            self.stream.flush()


def _restamp(payload: bytes, shift: float, seq: int | None, robot: str | None) -> bytes:
    """A recorded payload with its header moved in time / to another robot (re-encoded)."""
    msg = decode(payload)
    update: dict[str, Any] = {"stamp": msg.header.stamp + shift}
    if seq is not None:
        update["seq"] = seq
    if robot is not None:
        update["robot_id"] = robot
    msg.header = msg.header.model_copy(update=update)
    return encode(msg)


def remap_key(key: str, robot: str | None) -> str:
    """``sar/<any>/...`` → ``sar/<robot>/...`` (the control center's keys stay as they are)."""
    parts = key.split("/")
    if robot is None or len(parts) < 3 or parts[0] != keys.ROOT or parts[1] == keys.CENTER:
        return key
    return "/".join([parts[0], keys.check_id(robot), *parts[2:]])


def play(recording: Recording, sink: Sink, options: PlayOptions,
         wait: Callable[[float], bool]) -> Summary:
    """Play ``recording`` into ``sink``; ``wait(seconds)`` sleeps and returns True to stop.

    Raises :class:`ReplayError` on bad input unless ``options.skip_bad``.
    """
    summary = Summary(source=recording.name, notes=list(recording.notes))
    paced = options.speed > 0 and not recording.live
    progress = Progress(_window_length(recording, options)) if options.progress else None
    started = time.monotonic()
    origin: float | None = None  # first item time of the recording
    wall0 = play0 = 0.0
    last_target = 0.0
    shift = 0.0
    counters: dict[str, int] = {}
    if options.calibration is not None:
        robot = options.robot or options.calibration.header.robot_id
        sink.calibration(keys.calib(robot), options.calibration)
        summary.calibrations += 1

    def bad(entry: Bad) -> None:
        if not options.skip_bad:
            summary.wall_s = time.monotonic() - started
            raise ReplayError(f"{entry.where}: {entry.reason}", summary)
        summary.skip(entry)

    try:
        while True:
            last_t: dict[str, float] = {}
            per_key: dict[str, int] = {}
            first_played = last_played = None
            for entry in merge(recording.streams()):
                if isinstance(entry, Bad):
                    bad(entry)
                    continue
                prev = last_t.get(entry.key)
                if prev is not None and entry.t < prev:
                    bad(Bad(entry.where, f"time goes backwards on {entry.key}: "
                                             f"{entry.t:.6f} < {prev:.6f}"))
                    continue
                last_t[entry.key] = entry.t
                if origin is None:
                    origin = entry.t
                rel = entry.t - origin
                if rel < options.start:
                    continue
                if options.duration is not None and rel > options.start + options.duration:
                    break
                try:
                    built = entry.build()
                except BAD_INPUT as exc:
                    bad(Bad.of(entry.where, exc))
                    continue
                if first_played is None:
                    first_played = entry.t
                    if summary.loops == 0:
                        wall0, play0 = time.monotonic(), entry.t
                last_played = entry.t
                per_key[entry.key] = per_key.get(entry.key, 0) + 1
                if entry.kind is Calibration:
                    if options.calibration is None:
                        try:
                            _serve_calibration(sink, entry, built, options.robot)
                        except DecodeError as exc:
                            bad(Bad(entry.where, f"calibration does not decode: {exc.reason}"))
                            continue
                        summary.calibrations += 1
                    continue
                key = remap_key(entry.key, options.robot)
                seq = counters.get(key, 0)
                counters[key] = seq + 1
                try:
                    payload = _payload(built, shift, seq, options.robot)
                except DecodeError as exc:
                    bad(Bad(entry.where, f"recorded payload does not decode: {exc.reason}"))
                    continue
                if paced:
                    target = wall0 + (entry.t + shift - play0) / options.speed
                    last_target = target = max(target, last_target)
                    delay = target - time.monotonic()
                    if delay > 0 and wait(delay):
                        summary.stopped = True
                        return summary
                elif wait(0):
                    summary.stopped = True
                    return summary
                sink.publish(key, entry.kind, payload, _qos(options, entry.kind, recording.live))
                st = summary.keys.get(key)
                if st is None:
                    st = summary.keys[key] = KeyStats(entry.kind.KIND)
                st.messages += 1
                st.bytes += len(payload)
                if progress is not None:
                    progress.update(entry.t - first_played, summary)
            summary.loops += 1
            if first_played is not None and last_played is not None:
                summary.recording_s += last_played - first_played
            if progress is not None and first_played is not None and last_played is not None:
                progress.update(last_played - first_played, summary, force=True)
            if not options.loop or recording.live or first_played is None or last_played is None:
                break
            span = last_played - first_played
            frames = max(per_key.values(), default=1)
            shift += span + (span / (frames - 1) if frames > 1 else 0.1)
    finally:
        summary.wall_s = time.monotonic() - started
        if progress is not None:
            progress.close()
    return summary


def _window_length(recording: Recording, options: PlayOptions) -> float | None:
    if recording.span is None:
        return options.duration
    length = recording.span[1] - recording.span[0] - options.start
    return min(length, options.duration) if options.duration is not None else length


def _payload(built: Message | bytes, shift: float, seq: int, robot: str | None) -> bytes:
    if isinstance(built, bytes):
        if shift == 0 and robot is None:
            return built
        return _restamp(built, shift, seq if shift else None, robot)
    update: dict[str, Any] = {"seq": seq}
    if shift:
        update["stamp"] = built.header.stamp + shift
    if robot is not None:
        update["robot_id"] = robot
    built.header = built.header.model_copy(update=update)
    return encode(built)


def _serve_calibration(sink: Sink, entry: Item, built: Message | bytes, robot: str | None) -> None:
    calib = decode(built, Calibration) if isinstance(built, bytes) else built
    if not isinstance(calib, Calibration):
        raise TypeError(f"{entry.where}: a calibration item built a {type(calib).__name__}")
    if robot is not None:
        calib.header = calib.header.model_copy(update={"robot_id": robot})
    sink.calibration(remap_key(entry.key, robot), calib)


def _qos(options: PlayOptions, kind: type[Message], live: bool) -> keys.QoS:
    if options.qos != "auto":
        return options.qos
    if kind not in keys.SENSOR_QOS or (options.speed == 0 and not live):
        return "events"  # as fast as possible: let the network set the pace, drop nothing
    return keys.SENSOR_QOS[kind]


def replay(recording: Recording, node: Node, options: PlayOptions | None = None) -> Summary:
    """Play an opened recording (a driver's source, or ``services.replay.sources.open_recording``)
    through a running :class:`Node` (the library entry point)."""
    return play(recording, NodeSink(node), options or PlayOptions(), node.wait)
