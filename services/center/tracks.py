"""Where each robot is and the path it travelled, from its odometry (``sar/<robot>/sensor/odom``).

Per robot the center keeps the latest pose and a path thinned to one point every ``step_m``
(at most ``max_points``, the oldest dropped first). Tracks live in memory: after a restart
of the center they start again from the robots' next poses; reports, not tracks, are what
the store keeps safely.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from common.messages import Odometry


@dataclass
class Track:
    """One robot's latest pose (site frame) and its thinned path."""

    x: float
    y: float
    yaw: float
    stamp: float  # sensor time of the latest pose
    received: float  # when the center got it (UNIX seconds)
    path: deque[tuple[float, float]] = field(default_factory=deque)
    length_m: float = 0.0


class Tracks:
    """Thread-safe tracks of every robot; :meth:`add` says whether the path grew."""

    def __init__(self, step_m: float, max_points: int) -> None:
        self.step_m, self.max_points = step_m, max_points
        self._lock = threading.Lock()
        self._tracks: dict[str, Track] = {}

    def add(self, robot: str, odom: Odometry, now: float) -> bool:
        """Take a pose; True when it added a point to the robot's path (moved ``step_m``)."""
        with self._lock:
            t = self._tracks.get(robot)
            if t is None:
                t = self._tracks[robot] = Track(odom.x, odom.y, odom.yaw, odom.header.stamp, now,
                                                deque([(odom.x, odom.y)], maxlen=self.max_points))
                return True
            t.x, t.y, t.yaw, t.stamp, t.received = odom.x, odom.y, odom.yaw, odom.header.stamp, now
            last = t.path[-1]
            step = math.dist(last, (odom.x, odom.y))
            if step < self.step_m:
                return False
            t.path.append((odom.x, odom.y))
            t.length_m += step
            return True

    def snapshot(self, robot: str | None = None) -> list[dict[str, Any]]:
        """Every robot's track (or one's), as the ``sar/center/tracks`` reply lists them."""
        with self._lock:
            chosen = sorted(r for r in self._tracks if robot is None or r == robot)
            return [{"robot": r, "pose": [round(t.x, 3), round(t.y, 3), round(t.yaw, 4)],
                     "stamp": t.stamp, "received": t.received, "length_m": round(t.length_m, 2),
                     "path": [[round(x, 2), round(y, 2)] for x, y in t.path]}
                    for r in chosen for t in (self._tracks[r],)]
