"""The fusion service: detections × clusters × 2D scan × odometry → objects, openings, reports.

Waits for the robot's calibration (a ``get`` on ``sar/<robot>/calib``, retried and logged
until answered), then subscribes to the perception and sensor streams and runs
:class:`services.fusion.core.Fusion` on them. Scans wait for their camera frame at most
``sync_timeout`` (a ticker thread releases them), then are fused without it.
"""

from __future__ import annotations

import threading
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


def wait_for_calibration(node: Node, robot: str, retry_s: float) -> Calibration | None:
    """Ask until the calibration owner answers; None if the node is stopped meanwhile."""
    attempt = 0
    while not node.stopped:
        for reply in node.get(keys.calib(robot), expect=Calibration, timeout=retry_s):
            if isinstance(reply.value, Calibration):
                node.log.info("calibration", source=reply.value.source or reply.key,
                              image=f"{reply.value.image_width}x{reply.value.image_height}")
                return reply.value
            if reply.error:
                node.log.warning("calibration_error", key=reply.key, error=reply.error)
        attempt += 1
        if attempt in (1, 5) or attempt % 30 == 0:
            node.log.warning("waiting_for_calibration", key=keys.calib(robot), attempt=attempt)
        node.wait(retry_s)
    return None


class Outputs:
    """Publishes what the fusion produces and mirrors its counters into the node's stats."""

    def __init__(self, node: Node, fusion: Fusion, robot: str) -> None:
        self.node = node
        self.fusion = fusion
        self.objects: Publisher[FusedObjects] = node.publisher(keys.fused_objects(robot), FusedObjects)
        self.openings: Publisher[Openings] = node.publisher(keys.openings(robot), Openings)
        # Reports are cached (REPORT_HISTORY per kind) so an uplink that (re)starts while fusion
        # runs still receives what it missed; its outbox takes over from there.
        self.reports = {kind: node.publisher(keys.report(robot, kind), Report, qos="events",
                                             history=REPORT_HISTORY)
                        for kind in REPORT_KINDS}
        self._counted: dict[str, int] = {}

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
        self.sync_counters()

    def report(self, reports: Iterable[Report]) -> None:
        for rep in reports:
            self.reports[rep.kind].put(rep)
            self.node.count(f"reports_{rep.kind}")
            self.node.log.info("report", kind=rep.kind, id=rep.report_id, label=rep.label,
                               track=rep.track_id)

    def sync_counters(self) -> None:
        for name, value in self.fusion.counters.items():
            delta = value - self._counted.get(name, 0)
            if delta:
                self.node.count(name, delta)
                self._counted[name] = value


def main(argv: list[str] | None = None) -> int:
    settings = FusionSettings.load(argv, service="fusion")
    params = settings.params
    robot = settings.robot_id
    with Node("fusion", settings) as node:
        calib = wait_for_calibration(node, robot, settings.calib_retry_s)
        if calib is None:
            return 0
        fusion = Fusion(robot, params, calib)
        out = Outputs(node, fusion, robot)
        lock = threading.Lock()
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

        @node.subscribe(keys.detections(robot), policy="latest")
        def on_detections(msg: Detections) -> None:
            with lock:
                run(objects_sync.add_detections(msg), openings_sync.add_detections(msg))

        @node.subscribe(keys.clusters(robot), policy="latest")
        def on_clusters(msg: Clusters) -> None:
            with lock:
                run(objects_sync.add_scan(msg, time.monotonic()), [])

        @node.subscribe(keys.lidar2d_scan(robot, settings.lidar2d), policy="latest")
        def on_scan(msg: LaserScan) -> None:
            with lock:
                run([], openings_sync.add_scan(msg, time.monotonic()))

        @node.subscribe(keys.odom(robot), policy="all")
        def on_odometry(msg: Odometry) -> None:
            with lock:
                fusion.add_odometry(msg)
                out.sync_counters()

        @node.subscribe(keys.floor(robot), policy="latest")
        def on_floor(msg: FloorAssessment) -> None:
            with lock:
                out.report(fusion.add_floor(msg))

        @node.subscribe(keys.camera_image(robot, settings.camera), policy="latest")
        def on_image(msg: CompressedImage) -> None:
            with lock:
                fusion.add_image(msg)

        @node.subscribe(keys.calib(robot), policy="latest")
        def on_calibration(msg: Calibration) -> None:
            with lock:
                old = fusion.calibration
                fusion.calibration = msg
            if old is None or old.source != msg.source:  # a replay may send one with every frame
                node.log.debug("calibration_updated", source=msg.source)

        def tick() -> None:
            while not node.wait(settings.tick_s):
                now = time.monotonic()
                try:
                    with lock:
                        run(objects_sync.expire(now), openings_sync.expire(now))
                except Exception as exc:  # a bug or a closing session must not stop the ticker
                    if node.stopped:
                        return
                    node.count("tick_errors")
                    node.log.error("tick_error", error=f"{type(exc).__name__}: {exc}")

        threading.Thread(target=tick, name="fusion-tick", daemon=True).start()
        node.log.info("fusing", slop_s=params.slop(), timeout_s=params.sync_timeout)
        return node.run()
