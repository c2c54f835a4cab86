"""The vision service: camera images → Detections (with image quality) and FloorAssessment.

Per frame: decode (bad payloads are counted and dropped), image quality, YOLO detection,
floor accessibility and obstacles. The floor comes from the image, joined by the LiDAR's
ground points when a calibration (a ``get`` on ``sar/<robot>/calib``), a recent scan and
a ground plane (from the lidar service's Clusters) are at hand; on a degraded frame (dark,
smoke) the LiDAR floor alone is used. With ``debug_overlay`` an annotated JPEG is published.
"""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

import cv2
from pydantic import Field

from common import keys
from common import log as logs
from common.config import NodeSettings
from common.messages import (
    Calibration,
    Clusters,
    CompressedImage,
    Detections,
    FloorAssessment,
    PointCloud,
)
from common.node import Node
from services.vision.detector import Detector
from services.vision.frames import ImageError
from services.vision.models import ModelError, model_path
from services.vision.overlay import overlay
from services.vision.params import VisionParams
from services.vision.pipeline import Vision


class VisionSettings(NodeSettings):
    """Settings of the vision service (``services.vision`` section of a config file)."""

    camera: str = Field(default="*", description="camera name to subscribe to ('*': all)")
    model: Path | None = Field(default=None, description="ONNX model (default: the installed one)")
    debug_overlay: bool = Field(default=False, description="publish an annotated overlay JPEG")
    calib_retry_s: float = Field(default=5.0, gt=0, description="ask for the calibration again")
    params: VisionParams = Field(default_factory=VisionParams, description="the pipeline's parameters")


def main(argv: list[str] | None = None) -> int:
    settings = VisionSettings.load(argv, service="vision")
    try:
        detector = Detector(settings.model or model_path(), settings.params.detector_config())
    except (ModelError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    vision = Vision(settings.params, detector)
    robot = settings.robot_id
    with Node("vision", settings) as node:
        det_pub = node.publisher(keys.detections(robot), Detections, qos="sensor")
        floor_pub = node.publisher(keys.floor(robot), FloorAssessment, qos="sensor")
        debug_pub = (node.publisher(keys.vision_debug(robot), CompressedImage, qos="sensor")
                     if settings.debug_overlay else None)
        bad = logs.BurstLimiter()
        seq = 0

        def fetch_calibration() -> None:
            while vision.calibration is None and not node.stopped:
                for reply in node.get(keys.calib(robot), expect=Calibration, timeout=2.0):
                    if isinstance(reply.value, Calibration):
                        vision.calibration = reply.value
                        node.log.info("calibration", source=reply.value.source or reply.key)
                        return
                node.wait(settings.calib_retry_s)

        threading.Thread(target=fetch_calibration, name="calib", daemon=True).start()

        @node.subscribe(keys.camera_image(robot, settings.camera), policy="latest")
        def on_image(msg: CompressedImage, key: str) -> None:
            nonlocal seq
            t0 = time.perf_counter()
            try:
                result = vision.process(msg, seq)
            except ImageError as exc:
                node.count("bad_images")
                ok, suppressed = bad.should_log()
                if ok:
                    node.log.warning("bad_image", key=key, reason=str(exc), suppressed=suppressed)
                return
            seq += 1
            dets, frame = result.detections, result.frame
            det_pub.put(dets)
            if result.floor is not None:
                floor_pub.put(result.floor)
            if debug_pub is not None:
                ok_enc, jpeg = cv2.imencode(".jpg", overlay(frame, dets, result.floor_details),
                                            [cv2.IMWRITE_JPEG_QUALITY, 80])
                if ok_enc:
                    debug_pub.put(CompressedImage(
                        header=dets.header, width=frame.shape[1], height=frame.shape[0],
                        data=jpeg.tobytes()))
            node.timing("inference_ms", result.inference_ms)
            node.timing("frame_ms", (time.perf_counter() - t0) * 1e3)
            if dets.quality.degraded:
                node.count(f"degraded_{dets.quality.reason}")

        if settings.params.floor and settings.params.lidar_floor:
            @node.subscribe(keys.clusters(robot), policy="latest")
            def on_clusters(msg: Clusters) -> None:
                vision.set_ground(msg)

            @node.subscribe(keys.lidar3d_points(robot, "*"), policy="latest")
            def on_points(msg: PointCloud) -> None:
                vision.set_points(msg)

        return node.run()
