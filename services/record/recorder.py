"""Taps key expressions and writes every sarbot sample into MCAP, byte for byte.

The zenoh callback only copies the payload and its receive time into a queue; a worker
thread reads the kind and header stamp (``publish_time``) and writes. For each robot seen,
the recorder also asks ``sar/<robot>/calib`` once and stores the answer on that key, so a
replay of the file can serve the calibration again.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field

import zenoh

from common import keys
from common.codec import DecodeError
from common.datasets.mcapio import McapWriter, payload_info, to_ns
from common.messages import Calibration, Message
from common.node import Node

#: Payload bytes the queue may hold before samples are dropped (and counted).
MAX_BACKLOG_BYTES = 1024 * 1024 * 1024


@dataclass
class KeyCount:
    """What one key wrote; ``lost`` counts the header sequence numbers that never arrived
    (gaps between consecutive ``seq``), ``restarts`` the times ``seq`` went back (a publisher
    started again, or a replay looped)."""

    kind: str
    messages: int = 0
    bytes: int = 0
    lost: int = 0
    restarts: int = 0
    last_seq: int | None = None

    def saw(self, seq: int) -> None:
        last = self.last_seq
        if last is not None:
            if seq > last + 1:
                self.lost += seq - last - 1
            elif seq <= last:
                self.restarts += 1
        self.last_seq = seq


@dataclass
class RecorderStats:
    keys: dict[str, KeyCount] = field(default_factory=dict)
    not_sarbot: int = 0
    dropped: int = 0
    calibrations: int = 0
    last_error: str | None = None

    @property
    def messages(self) -> int:
        return sum(k.messages for k in self.keys.values())

    @property
    def lost(self) -> int:
        return sum(k.lost for k in self.keys.values())


class Recorder:
    """Records ``keyexprs`` through ``node`` into ``writer`` until :meth:`stop`."""

    def __init__(self, node: Node, keyexprs: list[str], writer: McapWriter, calibration: bool = True) -> None:
        self.node = node
        self.writer = writer
        self.stats = RecorderStats()
        self._queue: deque[tuple[str, bytes, int]] = deque()
        self._queued_bytes = 0
        self._cond = threading.Condition()
        self._closing = False
        self._calibration = calibration
        self._robots: set[str] = set()
        self._subs = [node.session.declare_subscriber(k, self._on_sample) for k in keyexprs]
        self._thread = threading.Thread(target=self._loop, name="record-writer", daemon=True)
        self._thread.start()

    def _on_sample(self, sample: zenoh.Sample) -> None:  # zenoh thread: copy and hand over
        if sample.kind != zenoh.SampleKind.PUT:
            return
        payload = sample.payload.to_bytes()
        item = (str(sample.key_expr), payload, time.time_ns())
        with self._cond:
            if self._queued_bytes + len(payload) > MAX_BACKLOG_BYTES:
                self.stats.dropped += 1
                return
            self._queue.append(item)
            self._queued_bytes += len(payload)
            self._cond.notify()

    def _loop(self) -> None:
        while True:
            with self._cond:
                while not self._queue and not self._closing:
                    self._cond.wait(0.1)
                if not self._queue:
                    return
                key, payload, received = self._queue.popleft()
                self._queued_bytes -= len(payload)
            self._write(key, payload, received)

    def _write(self, key: str, payload: bytes, received: int) -> None:
        try:
            kind, header = payload_info(payload)
        except DecodeError as exc:
            self.stats.not_sarbot += 1
            self.stats.last_error = f"{key}: {exc.reason}"
            return
        self._store(key, kind, payload, received, header.stamp, header.seq)
        if self._calibration and kind is not Calibration:
            self._ask_calibration(key)

    def _store(self, key: str, kind: type[Message], payload: bytes, received: int, stamp: float,
               seq: int) -> None:
        self.writer.write(key, kind, payload, log_time=received, publish_time=to_ns(stamp))
        count = self.stats.keys.get(key)
        if count is None:
            count = self.stats.keys[key] = KeyCount(kind.KIND)
        count.messages += 1
        count.bytes += len(payload)
        if kind is not Calibration:  # answers to a query, not a sequence
            count.saw(seq)

    def _ask_calibration(self, key: str) -> None:
        try:
            robot = keys.parse(key).robot
        except keys.InvalidKey:
            return
        if robot == keys.CENTER or robot in self._robots:
            return
        self._robots.add(robot)
        threading.Thread(target=self._fetch_calibration, args=(robot,), daemon=True).start()

    def _fetch_calibration(self, robot: str) -> None:
        key = keys.calib(robot)
        try:
            replies = self.node.get(key, Calibration, timeout=3.0)
        except zenoh.ZError:  # the session closed while asking
            return
        for reply in replies:
            if isinstance(reply.value, Calibration):
                payload = reply.payload  # decoded fine: stored as it came
                with self._cond:
                    if self._closing and not self._thread.is_alive():
                        return
                    self._queue.append((key, payload, time.time_ns()))
                    self._queued_bytes += len(payload)
                    self._cond.notify()
                self.stats.calibrations += 1
                return

    def stop(self) -> RecorderStats:
        """Stop listening, write what is queued, close the file(s)."""
        for sub in self._subs:
            sub.undeclare()
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        self._thread.join()
        self.writer.close()
        return self.stats
