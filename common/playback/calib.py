"""Serving a robot's calibration on ``sar/<robot>/calib`` (a queryable, DESIGN §3).

Whoever owns the robot's configuration serves it: a driver given ``--calib``, or the replay
(the recording's own calibration). The served value can change while running (KITTI object
frames each come with their own calibration file).
"""

from __future__ import annotations

import threading

from common.messages import Calibration
from common.node import IncomingQuery, Node, QueryError


class CalibrationServer:
    """Answers ``key`` with the latest calibration given to :meth:`set`."""

    def __init__(self, node: Node, key: str) -> None:
        self.key = key
        self._value: Calibration | None = None
        self._lock = threading.Lock()
        self.updates = 0
        node.queryable(key, self._answer)

    def set(self, calib: Calibration) -> None:
        with self._lock:
            self._value = calib
            self.updates += 1

    @property
    def value(self) -> Calibration | None:
        return self._value

    def _answer(self, query: IncomingQuery) -> Calibration:
        with self._lock:
            value = self._value
        if value is None:
            raise QueryError(f"no calibration loaded yet for {self.key}")
        return value
