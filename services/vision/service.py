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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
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
    Header,
    ImageQuality,
    Message,
    PointCloud,
)
from common.node import Node, Publisher
from services.vision.detector import Detector, DetectorConfig
from services.vision.floor import FloorConfig, FloorPlane, FloorResult, assess_floor, lidar_floor_mask
from services.vision.frames import MAX_PIXELS, ImageError, decode_image
from services.vision.models import ModelError, model_path
from services.vision.quality import QualityThresholds, assess


class VisionSettings(NodeSettings):
    """Settings of the vision service (``services.vision`` section of a config file)."""

    camera: str = Field(default="*", description="camera name to subscribe to ('*': all)")
    model: Path | None = Field(default=None, description="ONNX model (default: the installed one)")
    threads: int = Field(default=2, ge=1, le=64, description="onnxruntime intra-op threads")
    score_threshold: float = Field(default=0.25, ge=0, le=1, description="detection score")
    person_threshold: float = Field(default=0.25, ge=0, le=1, description="score for persons")
    iou_threshold: float = Field(default=0.45, gt=0, le=1, description="NMS IoU")
    tiling: bool = Field(default=True, description="add square tiles on wide frames")
    tile_aspect: float = Field(default=2.0, ge=1, description="tile frames wider than this")
    tile_size: int | None = Field(default=None, ge=32, description="tile side in pixels")
    floor: bool = Field(default=True, description="assess the floor and obstacles on it")
    lidar_floor: bool = Field(default=True, description="use LiDAR ground points for the floor")
    lidar_max_age_s: float = Field(default=0.5, gt=0, description="scan/frame stamp difference")
    camera_height_m: float | None = Field(
        default=None, gt=0, description="level floor this far below the camera, if no LiDAR plane")
    debug_overlay: bool = Field(default=False, description="publish an annotated overlay JPEG")
    max_pixels: int = Field(default=MAX_PIXELS, ge=1024, description="larger frames are shrunk")
    calib_retry_s: float = Field(default=5.0, gt=0, description="ask for the calibration again")


@dataclass
class FrameResult:
    """What one camera frame gave: the messages to publish and what the overlay draws."""

    detections: Detections
    floor: FloorAssessment | None
    frame: np.ndarray
    floor_details: FloorResult | None
    inference_ms: float


@dataclass
class LidarFloor:
    """The newest LiDAR inputs for the floor: a scan and the ground plane (LiDAR frame)."""

    points: np.ndarray | None = None
    points_stamp: float = 0.0
    ground: tuple[tuple[float, float, float], float] | None = None


class Vision:
    """Everything per frame, independent of zenoh (the service wires it to the node)."""

    def __init__(self, settings: VisionSettings, detector: Detector) -> None:
        self.settings = settings
        self.detector = detector
        self.floor_config = FloorConfig()
        self.quality_thresholds = QualityThresholds()
        self.calibration: Calibration | None = None
        self.lidar = LidarFloor()
        self._lock = threading.Lock()

    def set_ground(self, clusters: Clusters) -> None:
        """Keep the lidar service's ground plane, expressed in the LiDAR frame."""
        if clusters.ground is None:
            return
        n = np.asarray(clusters.ground.normal, dtype=np.float64)
        d = clusters.ground.d
        if clusters.header.frame_id == "base" and self.calibration is not None:
            t = self.calibration.T_base_lidar3d  # p_base = T p_lidar
            n, d = t[:3, :3].T @ n, d + float(n @ t[:3, 3])
        with self._lock:
            self.lidar.ground = ((float(n[0]), float(n[1]), float(n[2])), float(d))

    def set_points(self, cloud: PointCloud) -> None:
        with self._lock:
            self.lidar.points = cloud.points
            self.lidar.points_stamp = cloud.header.stamp

    def _plane(self) -> FloorPlane | None:
        calib = self.calibration
        if calib is not None and self.lidar.ground is not None:
            return FloorPlane.from_lidar(*self.lidar.ground, calib)
        if calib is not None and self.settings.camera_height_m is not None:
            return FloorPlane.make((0.0, -1.0, 0.0), self.settings.camera_height_m, calib.K)
        return None

    def _lidar_mask(self, stamp: float, size: tuple[int, int]) -> np.ndarray | None:
        calib = self.calibration
        with self._lock:
            points, ground, t = self.lidar.points, self.lidar.ground, self.lidar.points_stamp
        if (not self.settings.lidar_floor or calib is None or points is None or ground is None
                or abs(t - stamp) > self.settings.lidar_max_age_s):
            return None
        if (calib.image_width, calib.image_height) != size:
            return None  # the calibration belongs to another resolution
        return lidar_floor_mask(points, calib, ground, size, self.floor_config)

    def process(self, msg: CompressedImage, seq: int) -> FrameResult:
        """One frame → detections and floor; :class:`ImageError` if the payload is no image."""
        frame = decode_image(msg.data, self.settings.max_pixels)
        h, w = frame.shape[:2]
        header = Header(stamp=msg.header.stamp, frame_id=msg.header.frame_id, seq=seq,
                        robot_id=msg.header.robot_id)
        quality = assess(frame, self.quality_thresholds)
        t0 = time.perf_counter()
        detections = self.detector.detect(frame)
        infer_ms = (time.perf_counter() - t0) * 1e3
        det_msg = Detections(header=header, image_width=w, image_height=h, detections=detections,
                             quality=quality, model=self.detector.model_name,
                             inference_ms=infer_ms)
        if not self.settings.floor:
            return FrameResult(det_msg, None, frame, None, infer_ms)
        use_image = not (quality.degraded and quality.reason in ("dark", "smoke"))
        floor = assess_floor(frame, (w, h), self.floor_config,
                             lidar_mask=self._lidar_mask(msg.header.stamp, (w, h)),
                             plane=self._plane(), use_image=use_image)
        return FrameResult(det_msg, floor.message(header, w, h), frame, floor, infer_ms)


def overlay(frame: np.ndarray, detections: Detections, floor: FloorResult | None) -> np.ndarray:
    """The frame with the floor (green), floor obstacles (orange), detections and quality."""
    out = frame.copy()
    if floor is not None and floor.mask.any():
        mask = cv2.resize(floor.mask, (out.shape[1], out.shape[0]),
                          interpolation=cv2.INTER_NEAREST) > 0
        out[mask] = (out[mask] * 0.6 + np.array([0, 160, 0]) * 0.4).astype(np.uint8)
        for obs in floor.obstacles:
            x1, y1, x2, y2 = (int(v) for v in obs.box)
            cv2.rectangle(out, (x1, y1), (x2, y2), (0, 140, 255), 2)
            text = f"{obs.height_m:.2f} m" if obs.height_m is not None else "obstacle"
            cv2.putText(out, text, (x1, max(12, y1 - 4)), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                        (0, 140, 255), 1)
    colours = {"victim": (0, 0, 255), "door": (255, 128, 0), "window": (255, 255, 0)}
    for det in detections.detections:
        x1, y1, x2, y2 = (int(v) for v in det.box)
        colour = colours.get(det.role, (200, 200, 200))
        cv2.rectangle(out, (x1, y1), (x2, y2), colour, 2)
        cv2.putText(out, f"{det.label} {det.score:.2f}", (x1, max(12, y1 - 4)),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1)
    q: ImageQuality = detections.quality
    status = f"degraded: {q.reason}" if q.degraded else "ok"
    if floor is not None:
        status += f" | floor {'accessible' if floor.accessible else 'NOT accessible'} ({floor.shape})"
    cv2.putText(out, status, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2)
    return out


def detector_config(settings: VisionSettings) -> DetectorConfig:
    return DetectorConfig(
        score_threshold=settings.score_threshold,
        class_thresholds={"person": settings.person_threshold},
        iou_threshold=settings.iou_threshold, threads=settings.threads,
        tile_aspect=settings.tile_aspect if settings.tiling else None,
        tile_size=settings.tile_size,
    )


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
        node.timing("frame_ms", (time.perf_counter() - t0) * 1e3)
        if dets.quality.degraded:
            node.count(f"degraded_{dets.quality.reason}")
        return out

    if settings.floor and settings.lidar_floor:
        @node.subscribe(keys.CLUSTERS, policy="latest")
        def on_clusters(msg: Clusters) -> None:
            vision.set_ground(msg)

        @node.subscribe(keys.LIDAR3D_POINTS.bind(lidar="*"), policy="latest")
        def on_points(msg: PointCloud) -> None:
            vision.set_points(msg)


def main(argv: list[str] | None = None) -> int:
    settings = VisionSettings.load(argv, service="vision")
    try:
        detector = Detector(settings.model or model_path(), detector_config(settings))
    except (ModelError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    vision = Vision(settings, detector)
    with Node("vision", settings) as node:
        serve(node, settings, vision)
        return node.run()
