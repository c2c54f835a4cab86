"""The vision service: camera images → Detections (with image quality) and FloorAssessment.

Per frame: decode (bad payloads are counted and dropped), image quality, YOLO detection,
then the person model again on enlarged crops around the person-sized clusters of the
lidar service's Clusters of the frame's stamp (waiting up to ``crop_wait_s`` for them),
floor accessibility and obstacles. The floor comes from the image, joined by the LiDAR's
ground points when a calibration (a ``get`` on ``sar/<robot>/calib``), a recent scan and
a ground plane (from the lidar service's Clusters) are at hand; on a degraded frame (dark,
smoke) the LiDAR floor alone is used. With ``debug_overlay`` an annotated JPEG is published.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import cv2
from pydantic import Field

from common import keys
from common import log as logs
from common.config import NodeSettings
from common.messages import (
    Calibration,
    Clusters,
    CompressedImage,
    Message,
    PointCloud,
)
from common.node import Node, Publisher
from services.vision.frames import ImageError
from services.vision.models import ModelError
from services.vision.overlay import overlay
from services.vision.params import VisionParams
from services.vision.persons import build
from services.vision.pipeline import Vision


class VisionSettings(NodeSettings):
    """Settings of the vision service (``services.vision`` section of a config file)."""

    camera: str = Field(default="*", description="camera name to subscribe to ('*': all)")
    model: Path | None = Field(default=None, description="ONNX model (default: the installed one)")
    debug_overlay: bool = Field(default=False, description="publish an annotated overlay JPEG")
    calib_retry_s: float = Field(default=5.0, gt=0, description="ask for the calibration again")
    params: VisionParams = Field(default_factory=VisionParams, description="the pipeline's parameters")


def serve(node: Node, settings: VisionSettings, vision: Vision) -> None:
    """Declare the service on ``node``: camera frames (and LiDAR floor inputs) in,
    detections, floor and the optional overlay out; the calibration asked for meanwhile."""
    outputs: list[Publisher[Any]] = [node.publisher(keys.DETECTIONS), node.publisher(keys.FLOOR)]
    if settings.debug_overlay:
        outputs.append(node.publisher(keys.VISION_DEBUG))
    bad = logs.BurstLimiter()
    seq = 0

    def on_calibration(calibration: Calibration) -> None:
        vision.calibration = calibration

    node.calibration(settings.calib_retry_s, on_update=on_calibration)

    @node.subscribe(keys.CAMERA_IMAGE.bind(cam=settings.camera), policy="latest", publish=outputs)
    def on_image(msg: CompressedImage, key: str) -> list[Message | None] | None:
        nonlocal seq
        t0 = time.perf_counter()
        try:
            result = vision.process(msg, seq)
        except ImageError as exc:
            node.count("bad_images")
            ok, suppressed = bad.should_log()
            if ok:
                node.log.warning("bad_image", key=key, reason=str(exc), suppressed=suppressed)
            return None
        seq += 1
        dets, frame = result.detections, result.frame
        out: list[Message | None] = [dets, result.floor]
        if settings.debug_overlay:
            ok_enc, jpeg = cv2.imencode(".jpg", overlay(frame, dets, result.floor_details),
                                        [cv2.IMWRITE_JPEG_QUALITY, 80])
            if ok_enc:
                out.append(CompressedImage(
                    header=dets.header, width=frame.shape[1], height=frame.shape[0],
                    data=jpeg.tobytes()))
        node.timing("inference_ms", result.inference_ms)
        if dets.crops:
            node.timing("crop_ms", result.crop_ms)
            node.count("crops", len(dets.crops))
            node.count("crop_persons", sum(d.origin == "crop" for d in dets.detections))
        if result.crops_waited:
            node.count("crops_no_clusters")
        if result.tiles_shed:
            node.count("tiles_shed", result.tiles_shed)
        if result.crops_cut:
            node.count("crops_budget_limited")
        node.timing("frame_ms", (time.perf_counter() - t0) * 1e3)
        if dets.quality.degraded:
            node.count(f"degraded_{dets.quality.reason}")
        return out

    lidar_floor = settings.params.floor and settings.params.lidar_floor
    if lidar_floor or settings.params.crops:
        @node.subscribe(keys.CLUSTERS, policy="latest")
        def on_clusters(msg: Clusters) -> None:
            vision.set_clusters(msg)

    if lidar_floor:
        @node.subscribe(keys.LIDAR3D_POINTS.bind(lidar="*"), policy="latest")
        def on_points(msg: PointCloud) -> None:
            vision.set_points(msg)


def main(argv: list[str] | None = None) -> int:
    settings = VisionSettings.load(argv, service="vision")
    try:
        detector = build(settings.params, settings.model)
    except (ModelError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    vision = Vision(settings.params, detector)
    with Node("vision", settings) as node:
        if settings.params.crops and detector.crops is None:
            node.log.warning("crops_off", reason="person model not installed: sarbot models install")
        serve(node, settings, vision)
        return node.run()
