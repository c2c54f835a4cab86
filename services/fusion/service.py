"""The fusion service: detections × clusters × 2D scan × odometry → objects, openings, reports.

Waits for the robot's calibration (the runtime's :meth:`common.node.Node.calibration`: a
``get`` on ``sar/<robot>/calib``, retried and logged until answered, then followed), then
subscribes to the perception and sensor streams and runs
:class:`services.fusion.core.Fusion` on them, one handler at a time. Scans wait for their
camera frame only as long as the camera's observed lag behind them (at most
``sync_timeout``; a runtime timer releases them), and not at all when no frame can come in
time (a detector slower than that, or no camera): see :class:`services.fusion.sync.FrameSync`.
"""

from __future__ import annotations

import time
from collections.abc import Iterable

from pydantic import Field

from common import keys
from common.config import NodeSettings
from common.messages import (
    REPORT_KINDS,
    Calibration,
    Clusters,
    CompressedImage,
    Detections,
    FloorAssessment,
    FusedObjects,
    LaserScan,
    Odometry,
    Openings,
    PointCloud,
    Report,
)
from common.node import Node, Publisher
from services.fusion.core import FrameResult, Fusion
from services.fusion.params import FusionParams
from services.fusion.sync import FrameSync, Pair

#: Reports each publisher keeps for late subscribers.
REPORT_HISTORY = 1000


class FusionSettings(NodeSettings):
    """Settings of the fusion service (``services.fusion`` section of a config file)."""

    camera: str = Field(default="*", description="camera name to subscribe to ('*': all)")
    lidar2d: str = Field(default="*", description="2D LiDAR name to subscribe to ('*': all)")
    calib_retry_s: float = Field(default=2.0, gt=0, description="ask for the calibration again after")
    tick_s: float = Field(default=0.02, gt=0, le=1, description="how often waiting scans are checked")
    params: FusionParams = Field(default_factory=FusionParams, description="the fusion's parameters")


class Outputs:
    """Publishes what the fusion produces."""

    def __init__(self, node: Node) -> None:
        self.node = node
        self.objects: Publisher[FusedObjects] = node.publisher(keys.FUSED_OBJECTS)
        self.openings: Publisher[Openings] = node.publisher(keys.OPENINGS)
        # Reports are cached (REPORT_HISTORY per kind) so an uplink that (re)starts while fusion
        # runs still receives what it missed; its outbox takes over from there.
        self.reports = {kind: node.publisher(keys.REPORT.bind(kind=kind), history=REPORT_HISTORY)
                        for kind in REPORT_KINDS}

    def emit(self, results: Iterable[FrameResult]) -> None:
        for r in results:
            if r.objects is not None:
                self.objects.put(r.objects)
                age = time.time() - r.objects.header.stamp
                if 0.0 <= age < 60.0:  # the stamp is this machine's clock: latency from the sensor
                    self.node.timing("sensor_to_objects_ms", age * 1e3)
            if r.openings is not None:
                self.openings.put(r.openings)
            self.report(r.reports)

    def report(self, reports: Iterable[Report]) -> None:
        for rep in reports:
            self.reports[rep.kind].put(rep)
            self.node.count(f"reports_{rep.kind}")
            self.node.log.info("report", kind=rep.kind, id=rep.report_id, label=rep.label,
                               track=rep.track_id)


def serve(node: Node, settings: FusionSettings) -> bool:
    """Declare the service on ``node`` once the calibration came; False if stopped first.

    Every handler and the ticker run one at a time (they share the fusion's state); the
    fusion's own counters are reported with the node's.
    """
    params = settings.params
    robot = settings.robot_id
    fusion = Fusion(robot, params)
    node.metrics.include(fusion.counters)
    serial = node.serial()

    def on_calibration(msg: Calibration) -> None:
        old = fusion.calibration
        fusion.calibration = msg
        if old is None or old.source != msg.source:  # a replay may send one with every frame
            node.log.debug("calibration_updated", source=msg.source)

    calibration = node.calibration(settings.calib_retry_s, follow=True, on_update=on_calibration,
                                   executor=serial)
    if calibration.wait() is None:
        return False
    out = Outputs(node)
    slop, timeout, keep = params.slop(), params.sync_timeout, params.sync_buffer_s
    objects_sync: FrameSync[Clusters] = FrameSync(slop, timeout, keep)
    openings_sync: FrameSync[LaserScan] = FrameSync(slop, timeout, keep)

    def run(objects: list[Pair[Clusters]], openings: list[Pair[LaserScan]]) -> None:
        results = []
        for pair in objects:
            t0 = time.perf_counter()
            results.append(fusion.fuse(pair.scan, pair.detections))
            node.timing("fuse_ms", (time.perf_counter() - t0) * 1e3)
            fusion.count(f"pairs_{pair.reason}")
        for scan_pair in openings:
            t0 = time.perf_counter()
            results.append(fusion.openings_for(scan_pair.scan, scan_pair.detections))
            node.timing("openings_ms", (time.perf_counter() - t0) * 1e3)
        out.emit(results)

    @node.subscribe(keys.DETECTIONS, policy="latest", executor=serial)
    def on_detections(msg: Detections) -> None:
        now = time.monotonic()
        run(objects_sync.add_detections(msg, now), openings_sync.add_detections(msg, now))

    @node.subscribe(keys.CLUSTERS, policy="latest", executor=serial)
    def on_clusters(msg: Clusters) -> None:
        run(objects_sync.add_scan(msg, time.monotonic()), [])

    @node.subscribe(keys.LIDAR2D_SCAN.bind(lidar=settings.lidar2d), policy="latest", executor=serial)
    def on_scan(msg: LaserScan) -> None:
        run([], openings_sync.add_scan(msg, time.monotonic()))

    @node.subscribe(keys.ODOM, policy="all", executor=serial)
    def on_odometry(msg: Odometry) -> None:
        fusion.add_odometry(msg)

    @node.subscribe(keys.FLOOR, policy="latest", executor=serial)
    def on_floor(msg: FloorAssessment) -> None:
        out.report(fusion.add_floor(msg))

    @node.subscribe(keys.CAMERA_IMAGE.bind(cam=settings.camera), policy="latest", executor=serial)
    def on_image(msg: CompressedImage) -> None:
        fusion.add_image(msg)

    if params.frustum_search:
        @node.subscribe(keys.LIDAR3D_POINTS.bind(lidar="*"), policy="latest", executor=serial)
        def on_points(msg: PointCloud) -> None:
            fusion.add_points(msg)  # raw scans: camera persons no cluster explains are searched in them

    def tick() -> None:
        now = time.monotonic()
        run(objects_sync.expire(now), openings_sync.expire(now))

    node.timer(settings.tick_s, tick, name="tick", executor=serial)
    node.log.info("fusing", slop_s=params.slop(), timeout_s=params.sync_timeout)
    return True


def main(argv: list[str] | None = None) -> int:
    settings = FusionSettings.load(argv, service="fusion")
    with Node("fusion", settings) as node:
        if not serve(node, settings):
            return 0
        return node.run()
