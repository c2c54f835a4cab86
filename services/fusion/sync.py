"""Time: pairing camera detections with LiDAR clusters, and the robot's pose at any stamp.

Everything here runs on sensor time (header stamps); only how long a scan waits for its
camera frame is wall-clock time, passed in by the caller, because it guards against a
camera that answers late or never.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass
from typing import Generic, Literal, TypeVar

import numpy as np

from common.messages import Detections, Header, Message, Odometry

PairReason = Literal["matched", "no_frame", "timeout", "overflow", "camera_late", "camera_silent"]
S = TypeVar("S", bound=Message)


@dataclass(frozen=True)
class Pair(Generic[S]):
    """A scan and the camera frame fused with it (None: fuse without the camera, and why)."""

    scan: S
    detections: Detections | None
    reason: PairReason


@dataclass
class _Waiting(Generic[S]):
    scan: S
    deadline: float  # wall clock when it is fused with what there is
    reason: PairReason  # why, if then without the camera


class Delays:
    """How late each stream arrives after its stamp (wall clock − stamp), recent samples.

    Only differences between two streams mean anything (the sensor clock and the wall clock
    need not agree), so the camera's lag behind the scans is the camera's high quantile
    minus the scans' median.
    """

    def __init__(self, size: int = 50) -> None:
        self._frames: deque[float] = deque(maxlen=size)
        self._scans: deque[float] = deque(maxlen=size)

    def frame(self, offset: float) -> None:
        self._frames.append(offset)

    def scan(self, offset: float) -> None:
        self._scans.append(offset)

    def camera_lag(self, quantile: float = 0.9) -> float | None:
        """Seconds a frame arrives after a scan of the same stamp (None: not seen yet)."""
        if not self._frames or not self._scans:
            return None
        return float(np.quantile(self._frames, quantile) - np.median(self._scans))


class FrameSync(Generic[S]):
    """Approximate time synchronisation of Detections with scans (Clusters, LaserScan) by stamp.

    A scan is paired with the detection frame nearest in stamp within ``slop``. Frames
    arrive in stamp order, so once a frame at or after the scan's stamp is known, no closer
    one can come and the pair is final; until then the scan waits and is then fused with
    the best frame within the slop, or without the camera.

    How long it waits follows the camera's observed lag behind the scans (its 90th
    percentile plus ``margin``), at most ``timeout``. A scan does not wait at all for a
    frame that cannot come in time: when that lag exceeds ``timeout`` (a detector slower
    than the budget: ``camera_late``), or when no frame came for ``buffer_s`` (no camera:
    ``camera_silent``). Before the first frame a scan waits the whole ``timeout``.
    """

    def __init__(self, slop: float, timeout: float, buffer_s: float = 2.0, max_waiting: int = 8,
                 margin: float = 0.02) -> None:
        self.slop = slop
        self.timeout = timeout
        self.buffer_s = buffer_s
        self.max_waiting = max_waiting
        self.margin = margin
        self.delays = Delays()
        self._frames: deque[Detections] = deque()
        self._waiting: deque[_Waiting[S]] = deque()
        self._last_frame: float | None = None  # wall clock of the newest frame's arrival
        self._first_scan: float | None = None
        self.resets = 0

    def wait_s(self, now: float) -> tuple[float, PairReason]:
        """How long a scan arriving ``now`` may wait, and the reason if it is fused without."""
        heard = self._last_frame if self._last_frame is not None else self._first_scan
        if heard is not None and now - heard > self.buffer_s:
            return 0.0, "camera_silent"
        lag = self.delays.camera_lag()
        if lag is None:
            return self.timeout, "timeout"
        wait = max(0.0, lag + self.margin)
        if wait > self.timeout:
            return 0.0, "camera_late"
        return wait, "timeout"

    def _best(self, stamp: float) -> Detections | None:
        best, err = None, self.slop
        for f in self._frames:
            d = abs(f.header.stamp - stamp)
            if d <= err:
                best, err = f, d
        return best

    def _newest(self) -> float:
        return self._frames[-1].header.stamp if self._frames else -math.inf

    def _final(self, stamp: float) -> bool:
        return self._newest() >= stamp

    def _settle(self) -> list[Pair[S]]:
        out = []
        while self._waiting and self._final(self._waiting[0].scan.header.stamp):
            w = self._waiting.popleft()
            frame = self._best(w.scan.header.stamp)
            out.append(Pair(w.scan, frame, "matched" if frame is not None else "no_frame"))
        return out

    def add_detections(self, det: Detections, now: float | None = None) -> list[Pair[S]]:
        """Keep a frame arriving at wall clock ``now``; returns the waiting scans it completes."""
        stamp = det.header.stamp
        if now is not None:
            self.delays.frame(now - stamp)
            self._last_frame = now
        if self._frames and stamp < self._newest() - self.buffer_s:
            self._frames.clear()  # the source restarted (a replay looping): old frames are void
            self.resets += 1
        if self._frames and stamp < self._newest():
            self._frames = deque(sorted([*self._frames, det], key=lambda f: f.header.stamp))
        else:
            self._frames.append(det)
        while self._frames and self._frames[0].header.stamp < stamp - self.buffer_s:
            self._frames.popleft()
        return self._settle()

    def add_scan(self, scan: S, now: float) -> list[Pair[S]]:
        """Queue a scan; returns the pairs that are final now (this scan's included if so)."""
        stamp = scan.header.stamp
        self.delays.scan(now - stamp)
        if self._first_scan is None:
            self._first_scan = now
        out: list[Pair[S]] = []
        if self._waiting and stamp < self._waiting[-1].scan.header.stamp - self.buffer_s:
            self.resets += 1  # time went back: the old scans will never be matched
            out = [Pair(w.scan, None, "overflow") for w in self._waiting]
            self._waiting.clear()
        wait, reason = self.wait_s(now)
        self._waiting.append(_Waiting(scan, now + wait, reason))
        while len(self._waiting) > self.max_waiting:
            out.append(Pair(self._waiting.popleft().scan, None, "overflow"))
        return out + self._settle() + self.expire(now)

    def expire(self, now: float) -> list[Pair[S]]:
        """Scans whose wait is over, fused with what there is."""
        out = []
        while self._waiting and now >= self._waiting[0].deadline:
            w = self._waiting.popleft()
            frame = self._best(w.scan.header.stamp)
            out.append(Pair(w.scan, frame, "matched" if frame is not None else w.reason))
        return out

    def waiting(self) -> int:
        return len(self._waiting)


PoseStatus = Literal["interpolated", "nearest", "held", "stale", "none"]


@dataclass(frozen=True)
class Pose:
    """``T_site_base`` at a stamp and how it was obtained."""

    matrix: np.ndarray
    yaw: float
    status: PoseStatus


_FIELDS = ("x", "y", "z", "roll", "pitch", "yaw")
_ANGLES = np.array([False, False, False, True, True, True])


def _matrix(v: np.ndarray) -> np.ndarray:
    x, y, z, roll, pitch, yaw = (float(a) for a in v)
    return Odometry.model_construct(header=Header(stamp=0.0), x=x, y=y, z=z, roll=roll,
                                    pitch=pitch, yaw=yaw).matrix()


class OdometryBuffer:
    """Recent poses of ``base`` in the site frame, interpolated to any sensor stamp.

    A sample implying a speed above ``max_speed`` or a turn above ``max_yaw_rate`` is a
    jump (a relocalisation or a glitch): it is kept, counted, and never interpolated
    across: stamps between the two samples take the nearer one. A stamp earlier than the
    buffer's newest by more than its length means the source restarted: the buffer resets.
    """

    def __init__(self, horizon: float = 10.0, max_gap: float = 0.5, max_speed: float = 3.0,
                 max_yaw_rate: float = 6.0) -> None:
        self.horizon = horizon
        self.max_gap = max_gap
        self.max_speed = max_speed
        self.max_yaw_rate = max_yaw_rate
        self._t: list[float] = []
        self._v: list[np.ndarray] = []
        self._jump: list[bool] = []  # sample i starts a new segment
        self.jumps = 0
        self.resets = 0
        self.rejected = 0

    def __len__(self) -> int:
        return len(self._t)

    def add(self, odom: Odometry) -> bool:
        """Keep a pose; True if it was a jump."""
        t = odom.header.stamp
        v = np.array([getattr(odom, f) for f in _FIELDS], dtype=np.float64)
        if not np.isfinite(v).all() or not math.isfinite(t):
            self.rejected += 1
            return False
        if self._t and t < self._t[-1] - self.horizon:
            self._t, self._v, self._jump = [], [], []
            self.resets += 1
        i = bisect.bisect_right(self._t, t)
        if i > 0 and t == self._t[i - 1]:
            self._v[i - 1] = v  # same stamp again: the newer value wins
            return False
        jump = False
        if i > 0:
            prev_t, prev = self._t[i - 1], self._v[i - 1]
            dt = t - prev_t
            dist = math.hypot(v[0] - prev[0], v[1] - prev[1])
            turn = abs(math.remainder(v[5] - prev[5], math.tau))
            jump = dist > self.max_speed * dt + 0.05 or turn > self.max_yaw_rate * dt + 0.05
        self._t.insert(i, t)
        self._v.insert(i, v)
        self._jump.insert(i, jump)
        self.jumps += jump
        cut = bisect.bisect_left(self._t, self._t[-1] - self.horizon)
        if cut > 0:
            del self._t[:cut], self._v[:cut], self._jump[:cut]
        return jump

    def pose_at(self, stamp: float) -> Pose:
        """The pose at ``stamp``: interpolated, the nearer sample across a jump, the newest
        one held up to ``max_gap`` past the end (``stale`` beyond), identity without any."""
        if not self._t:
            return Pose(np.eye(4), 0.0, "none")
        i = bisect.bisect_left(self._t, stamp)
        if i < len(self._t) and self._t[i] == stamp:
            v, status = self._v[i], "interpolated"
        elif i == 0 or i == len(self._t):
            k = 0 if i == 0 else len(self._t) - 1
            v = self._v[k]
            status = "held" if abs(stamp - self._t[k]) <= self.max_gap else "stale"
        elif self._jump[i]:
            k = i if self._t[i] - stamp < stamp - self._t[i - 1] else i - 1
            v, status = self._v[k], "nearest"
        else:
            a = (stamp - self._t[i - 1]) / (self._t[i] - self._t[i - 1])
            lo, hi = self._v[i - 1], self._v[i]
            delta = hi - lo
            delta[_ANGLES] = np.remainder(delta[_ANGLES] + math.pi, math.tau) - math.pi
            v, status = lo + a * delta, "interpolated"
        return Pose(_matrix(v), float(v[5]), status)  # type: ignore[arg-type]
