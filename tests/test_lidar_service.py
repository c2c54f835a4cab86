"""The LiDAR service as its own process, behind a real router: scans in, messages out."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import zenoh

from common import keys
from common.codec import decode, encode, encoding_of
from common.messages import (
    Clusters,
    Header,
    Message,
    PointCloud,
    ServiceStats,
    TraversabilityGrid,
)
from common.node import get
from tests.helpers import endpoint, python, wait_for
from tests.lidar_scenes import Box, Scene, scan

pytestmark = pytest.mark.slow

SCENE = Scene(floor_z=-0.5, boxes=[Box((6.0, -1.0, -0.5), (7.0, 0.0, 0.8))])


class Inbox:
    """Decoded messages of one kind arriving on a key (from a zenoh callback)."""

    def __init__(self, session: zenoh.Session, key: str, kind: type[Message]) -> None:
        self.items: list[Message] = []
        self._lock = threading.Lock()
        self._kind = kind
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.items.append(decode(sample.payload.to_bytes(), self._kind))

    def with_seq(self, seq: int) -> list[Message]:
        with self._lock:
            return [m for m in self.items if m.header.seq == seq]


def _send_until(session: zenoh.Session, points: np.ndarray, seq: int, done: Inbox) -> None:
    """Publish the scan every 200 ms until its result arrives (the service may be starting)."""
    msg = PointCloud(header=Header(stamp=100.0 + seq, seq=seq, frame_id="velo"), points=points)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        session.put(keys.lidar3d_points("r1", "top"), encode(msg),
                    encoding=zenoh.Encoding(encoding_of(msg)))
        end = time.monotonic() + 0.2
        while time.monotonic() < end:
            if done.with_seq(seq):
                return
            time.sleep(0.01)
    raise AssertionError(f"no result for scan {seq}")


def test_service_publishes_clusters_grid_and_stage_timings(procs, router_port, session) -> None:
    lidar = procs(python("services.lidar", "--connect", endpoint(router_port),
                         "--log-level", "WARNING"))
    clusters = Inbox(session, keys.clusters("r1"), Clusters)
    grids = Inbox(session, keys.grid("r1"), TraversabilityGrid)
    _send_until(session, scan(SCENE), 1, clusters)
    wait_for(lambda: bool(grids.with_seq(1)), 10, "the grid of scan 1")
    (msg,) = clusters.with_seq(1)[:1]
    assert isinstance(msg, Clusters)
    assert msg.header.stamp == 101.0 and msg.header.frame_id == "velo"
    assert msg.hazards_known and msg.ground is not None and len(msg.clusters) == 1
    assert set(msg.stage_ms) >= {"prep", "planes", "cluster", "boxes", "grid", "hazards"}
    grid = grids.with_seq(1)[0]
    assert isinstance(grid, TraversabilityGrid) and grid.cells.size > 0

    _send_until(session, np.zeros((0, 4), dtype=np.float32), 2, clusters)  # bad input
    empty = clusters.with_seq(2)[0]
    assert isinstance(empty, Clusters) and not empty.hazards_known and empty.clusters == []

    replies = get(session, keys.stats("r1", "lidar"), ServiceStats, timeout=3)
    stats = next(r.value for r in replies if isinstance(r.value, ServiceStats))
    assert stats.extra["cluster_ms_p50"] > 0 and stats.extra["scans_without_result"] >= 1
    assert stats.subscriptions[0].handler_errors == 0
    assert lidar.stop() == 0
