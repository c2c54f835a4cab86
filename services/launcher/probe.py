"""Real-time figures of a running pipeline: fused rate, camera share, latencies, drops, CPU, RSS.

Shared by ``bench/pipeline.py`` (KITTI) and ``sarbot demo --json`` (the synthetic site), so
both report the same fields. It watches from outside, as an operator would: subscribers on
the 3D scans and on FusedObjects (latency = when the FusedObjects came − when the scan of
its stamp came, both on this process's clock, so it holds whatever the sensor clock: the
synthetic site's stamps are not this machine's time), the services' own stats queryables
(frames each subscription dropped by policy, the center's ``sensor_to_stored_ms``, which
needs stamps on this machine's clock as KITTI replay gives), and ``/proc`` for each
process's CPU time and peak resident memory.
"""

from __future__ import annotations

import os
import threading
import time
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh

from common import keys
from common.codec import decode
from common.messages import FusedObjects, PointCloud, ServiceStats
from common.node import get

#: camera_state of a FusedObjects fused without a camera frame (the fusion's ``pairs_*``
#: counters say why: no frame within the slop, timeout, camera late or silent).
NO_FRAME = "no_frame"
_TICK = os.sysconf("SC_CLK_TCK")
#: Scans remembered to pair FusedObjects with (a few seconds at 10–20 Hz).
SCANS_KEPT = 100


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of a process so far (None: it is gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / _TICK  # utime, stime (fields 14, 15)


def peak_rss_mib(pid: int) -> float | None:
    """The process's peak resident set (VmHWM), MiB."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return round(int(line.split()[1]) / 1024, 1)
    except OSError:
        return None
    return None


def loadavg() -> list[float]:
    with open("/proc/loadavg") as f:
        return [float(v) for v in f.read().split()[:3]]


def _quantiles(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "p90": None, "p99": None}
    q = np.percentile(values, [50, 90, 99])
    return {"p50": round(float(q[0]), 1), "p90": round(float(q[1]), 1), "p99": round(float(q[2]), 1)}


@dataclass
class _Window:
    latencies: list[float] = field(default_factory=list)
    states: Counter[str] = field(default_factory=Counter)
    unpaired: int = 0  # FusedObjects whose scan this probe did not see


class PipelineProbe:
    """Measures a pipeline between :meth:`start` and :meth:`stop` (after a warm-up)."""

    def __init__(self, session: zenoh.Session, robot_id: str, pids: Mapping[str, int]) -> None:
        self.session = session
        self.robot_id = robot_id
        self.pids = dict(pids)
        self._lock = threading.Lock()
        self._window: _Window | None = None
        self._seen = 0
        self._t0 = self._t1 = 0.0
        self._cpu0: dict[str, float | None] = {}
        self._cpu1: dict[str, float | None] = {}
        self._load: list[float] = []
        self._scans: dict[float, tuple[float, int]] = {}  # stamp → (arrival, number of points)
        self._subs = [
            session.declare_subscriber(keys.LIDAR3D_POINTS.key(robot=robot_id, lidar="*"), self._on_scan),
            session.declare_subscriber(keys.fused_objects(robot_id), self._on_fused),
        ]

    def _on_scan(self, sample: zenoh.Sample) -> None:
        arrival = time.monotonic()
        cloud = decode(sample.payload.to_bytes(), PointCloud)
        with self._lock:
            self._scans[cloud.header.stamp] = (arrival, len(cloud.points))
            while len(self._scans) > SCANS_KEPT:
                del self._scans[next(iter(self._scans))]

    def _on_fused(self, sample: zenoh.Sample) -> None:
        received = time.monotonic()
        msg = decode(sample.payload.to_bytes(), FusedObjects)
        with self._lock:
            self._seen += 1
            scan = self._scans.get(msg.header.stamp)
            if self._window is not None:
                self._window.states[msg.camera_state] += 1
                if scan is None:
                    self._window.unpaired += 1
                else:
                    self._window.latencies.append((received - scan[0]) * 1e3)

    def points_of(self, stamp: float) -> int | None:
        """How many points the scan of ``stamp`` had (names a KITTI frame), if it was seen."""
        with self._lock:
            scan = self._scans.get(stamp)
        return None if scan is None else scan[1]

    def fused_seen(self) -> int:
        """FusedObjects received so far (warm-up included): has the pipeline started?"""
        with self._lock:
            return self._seen

    def start(self) -> None:
        """Begin the measured window: CPU counters read now, latencies kept from now."""
        with self._lock:
            self._window = _Window()
        self._t0 = time.monotonic()
        self._cpu0 = {name: cpu_seconds(pid) for name, pid in self.pids.items()}

    def stop(self) -> dict[str, Any]:
        """End the window and return the figures (stats are asked for while still running)."""
        self._t1 = time.monotonic()
        self._cpu1 = {name: cpu_seconds(pid) for name, pid in self.pids.items()}
        self._load = loadavg()
        with self._lock:
            window, self._window = self._window or _Window(), None
        for sub in self._subs:
            sub.undeclare()
        return self._result(window, self._stats())

    def _stats(self) -> dict[str, ServiceStats]:
        out = {}
        for name in self.pids:
            key = keys.center_stats(name) if name == "center" else keys.stats(self.robot_id, name)
            for reply in get(self.session, key, ServiceStats, timeout=3.0):
                if isinstance(reply.value, ServiceStats):
                    out[name] = reply.value
                    break
        return out

    def _result(self, w: _Window, stats: dict[str, ServiceStats]) -> dict[str, Any]:
        seconds = max(1e-6, self._t1 - self._t0)
        n = sum(w.states.values())
        used = n - w.states[NO_FRAME]
        services: dict[str, Any] = {}
        for name, pid in self.pids.items():
            c0, c1 = self._cpu0.get(name), self._cpu1.get(name)
            st = stats.get(name)
            services[name] = {
                "cpu_percent": None if c0 is None or c1 is None else round((c1 - c0) / seconds * 100, 1),
                "peak_rss_mib": peak_rss_mib(pid),
                "dropped": None if st is None else {s.key: s.dropped for s in st.subscriptions if s.dropped},
                "received": None if st is None else sum(s.received for s in st.subscriptions),
                "timings_ms": None if st is None else {
                    k.removesuffix("_ms_p50"): [round(v, 1), round(st.extra[k[:-3] + "p99"], 1)]
                    for k, v in st.extra.items() if k.endswith("_ms_p50") and k[:-3] + "p99" in st.extra},
            }
        center = stats.get("center")
        extra = center.extra if center is not None else {}
        stored = {q: (round(extra[f"sensor_to_stored_ms_{q}"], 1) if f"sensor_to_stored_ms_{q}" in extra
                      else None) for q in ("p50", "p99")}
        fusion = stats.get("fusion")
        pairs = {k.removeprefix("pairs_"): v for k, v in (fusion.extra if fusion else {}).items()
                 if k.startswith("pairs_")}
        return {
            "measured_s": round(seconds, 1),
            "fused_messages": n,
            "fused_rate_hz": round(n / seconds, 2),
            "camera_share": round(used / n, 3) if n else None,
            "camera_states": dict(w.states),
            "fusion_pairs": pairs,
            "latency_objects_ms": _quantiles(w.latencies),
            "unpaired_fused": w.unpaired,
            "latency_stored_ms": stored,
            "services": services,
            "loadavg": self._load,
            "cpus": os.cpu_count(),
        }
