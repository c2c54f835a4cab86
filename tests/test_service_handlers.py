"""Services' handlers on an in-process session (``Node(local=True)``): their wiring
(``serve``) is tested without a router; the process tests stay in test_*_service.py."""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import pytest

from common import keys
from common.codec import decode
from common.config import NodeSettings
from common.messages import Clusters, FusedObjects, Header, Message, PointCloud, TraversabilityGrid
from common.node import Node
from services.fusion import service as fusion_service
from services.lidar import service as lidar_service
from tests.helpers import wait_for
from tests.test_fusion_support import calibration, cluster


def inbox(node: Node, key: str, kind: type[Message]) -> list[Message]:
    got: list[Message] = []
    node.session.declare_subscriber(key, lambda s: got.append(decode(s.payload.to_bytes(), kind)))
    return got


@pytest.fixture
def node() -> Iterator[Node]:
    with Node("handlers", NodeSettings.build({"log_level": "WARNING"}), local=True) as n:
        yield n


def floor_and_box() -> np.ndarray:
    """A flat floor 0.5 m below the sensor and a 1 m box standing on it, 6 m ahead."""
    rng = np.random.default_rng(3)
    floor = np.column_stack([rng.uniform(1, 15, 4000), rng.uniform(-5, 5, 4000),
                             np.full(4000, -0.5)])
    box = np.column_stack([rng.uniform(6, 7, 800), rng.uniform(-1, 0, 800),
                           rng.uniform(-0.5, 0.8, 800)])
    pts = np.vstack([floor, box])
    return np.column_stack([pts, np.ones(len(pts))]).astype(np.float32)


def test_lidar_handler_publishes_clusters_and_grid_with_the_scans_header(node: Node) -> None:
    settings = lidar_service.LidarSettings.build({"log_level": "WARNING"})
    lidar_service.serve(node, settings)
    clusters = inbox(node, keys.clusters("r1"), Clusters)
    grids = inbox(node, keys.grid("r1"), TraversabilityGrid)
    scan = PointCloud(header=Header(stamp=12.5, seq=4, frame_id="velodyne"), points=floor_and_box())
    node.publisher(keys.LIDAR3D_POINTS.bind(lidar="top")).put(scan)
    wait_for(lambda: clusters and grids, 20, "clusters and grid")
    c = clusters[0]
    assert isinstance(c, Clusters) and c.header.seq == 4 and c.header.stamp == 12.5
    assert c.ground is not None and c.clusters
    assert grids[0].header == c.header
    assert any(name.endswith("_ms_p50") for name in node.stats().extra), "stage timings"


def test_fusion_waits_for_the_calibration_then_fuses_lidar_only(node: Node) -> None:
    settings = fusion_service.FusionSettings.build({"log_level": "WARNING", "calib_retry_s": 0.05})
    cal = calibration()
    node.queryable(keys.calib("r1"), lambda q: cal)
    assert fusion_service.serve(node, settings)
    objects = inbox(node, keys.fused_objects("r1"), FusedObjects)
    clusters = node.publisher(keys.CLUSTERS)
    t = time.time()
    deadline = time.monotonic() + 10
    while not objects and time.monotonic() < deadline:
        clusters.put(Clusters(header=Header(stamp=t, frame_id="velodyne"), clusters=[cluster(5.0, 0.5)]))
        t += 0.1
        time.sleep(0.1)
    wait_for(lambda: objects, 5, "LiDAR-only objects (the timer released the scans)")
    first = objects[0]
    assert isinstance(first, FusedObjects) and not first.camera_used
    extra = node.stats().extra
    assert extra["pairs_timeout"] >= 1, "the fusion core's counters are in the node's stats"
