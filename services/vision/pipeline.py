"""The vision pipeline per camera frame, independent of zenoh.

Decode, image quality, YOLO detection, then floor accessibility and obstacles: from the
image, joined by the LiDAR's ground points when a calibration, a recent scan and a ground
plane are at hand; on a degraded frame (dark, smoke) the LiDAR floor alone is used. The
service wires it to the node; the evaluations run it in process.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np

from common.messages import (
    Calibration,
    Clusters,
    CompressedImage,
    Detections,
    FloorAssessment,
    Header,
    PointCloud,
)
from services.vision.floor import FloorPlane, FloorResult, assess_floor, lidar_floor_mask
from services.vision.frames import decode_image
from services.vision.params import VisionParams
from services.vision.persons import Detectors
from services.vision.quality import assess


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

    def __init__(self, params: VisionParams, detector: Detectors) -> None:
        self.params = params
        self.detector = detector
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
        if calib is not None and self.params.camera_height_m is not None:
            return FloorPlane.make((0.0, -1.0, 0.0), self.params.camera_height_m, calib.K)
        return None

    def _lidar_mask(self, stamp: float, size: tuple[int, int]) -> np.ndarray | None:
        calib = self.calibration
        with self._lock:
            points, ground, t = self.lidar.points, self.lidar.ground, self.lidar.points_stamp
        if (not self.params.lidar_floor or calib is None or points is None or ground is None
                or abs(t - stamp) > self.params.lidar_max_age_s):
            return None
        if (calib.image_width, calib.image_height) != size:
            return None  # the calibration belongs to another resolution
        return lidar_floor_mask(points, calib, ground, size, self.params.floor_config)

    def process(self, msg: CompressedImage, seq: int) -> FrameResult:
        """One frame → detections and floor; :class:`ImageError` if the payload is no image."""
        frame = decode_image(msg.data, self.params.max_pixels)
        h, w = frame.shape[:2]
        header = Header(stamp=msg.header.stamp, frame_id=msg.header.frame_id, seq=seq,
                        robot_id=msg.header.robot_id)
        quality = assess(frame, self.params.quality)
        t0 = time.perf_counter()
        detections = self.detector.detect(frame)
        infer_ms = (time.perf_counter() - t0) * 1e3
        det_msg = Detections(header=header, image_width=w, image_height=h, detections=detections,
                             quality=quality, model=self.detector.model_name,
                             inference_ms=infer_ms)
        if not self.params.floor:
            return FrameResult(det_msg, None, frame, None, infer_ms)
        use_image = not (quality.degraded and quality.reason in ("dark", "smoke"))
        floor = assess_floor(frame, (w, h), self.params.floor_config,
                             lidar_mask=self._lidar_mask(msg.header.stamp, (w, h)),
                             plane=self._plane(), use_image=use_image)
        return FrameResult(det_msg, floor.message(header, w, h), frame, floor, infer_ms)
