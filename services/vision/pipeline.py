"""The vision pipeline per camera frame, independent of zenoh.

Decode, image quality, YOLO detection, then floor accessibility and obstacles: from the
image, joined by the LiDAR's ground points when a calibration, a recent scan and a ground
plane are at hand; on a degraded frame (dark, smoke) the LiDAR floor alone is used. The
service wires it to the node; the evaluations run it in process.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from common.messages import (
    Box2D,
    Calibration,
    Clusters,
    CompressedImage,
    Detection,
    Detections,
    FloorAssessment,
    Header,
    ImageQuality,
    Look,
    PointCloud,
)
from services.vision.crops import CropTurns, agrees, crop_plan, looks, merge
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
    crop_ms: float = 0.0
    crops_waited: bool = False  # crops were on but the frame's clusters did not come in time
    tiles_shed: int = 0  # tiles left out for the frame budget
    crops_cut: bool = False  # the frame budget allowed fewer crops than crop_max (maybe none)


class Crops(NamedTuple):
    """What the LiDAR-guided crops of a frame gave."""

    detections: list[Detection]  # the frame's, joined by the crops' persons
    windows: list[Box2D]  # the crop windows (x1, y1, x2, y2)
    looks: list[Look]  # each person-sized cluster the windows held, and how person-like it looked


def guided_crops(detector: Detectors, params: VisionParams, frame: np.ndarray,
                 detections: list[Detection], clusters: Clusters | None, calib: Calibration | None,
                 limit: int | None = None, turns: CropTurns | None = None) -> Crops:
    """The frame's detections joined by the person model's on LiDAR-guided crops
    (:mod:`services.vision.crops`; ``limit`` of them at most: the plan's first, or those
    whose ``turns`` it is), the crop windows and
    the looks (:func:`services.vision.crops.looks`); the detections unchanged without
    crops, clusters, a calibration of the frame's size or a crop model."""
    h, w = frame.shape[:2]
    if (not params.crops or getattr(detector, "crops", None) is None or clusters is None or calib is None
            or (calib.image_width, calib.image_height) != (w, h)):
        return Crops(detections, [], [])
    plan = crop_plan(clusters.clusters, calib, clusters.header.frame_id, margin=params.crop_margin,
                     min_side=params.crop_min_side, max_box=params.crop_max_box,
                     max_crops=params.crop_max, size_margin=params.crop_size_margin,
                     min_points=params.crop_min_points,
                     seen=[d.box for d in detections if d.role == "victim"] if params.crop_skip_seen else (),
                     seen_cover=params.crop_seen_cover, stand=params.crop_stand_height)
    n = len(plan.windows) if limit is None else min(limit, len(plan.windows))
    chosen = turns.pick(plan.places, clusters.header.stamp, n) if turns is not None else range(n)
    windows = [plan.windows[i] for i in chosen]
    if not windows:
        return Crops(detections, [], [])
    found, weak = detector.detect_crops(frame, windows, params.look_floor)
    held = looks(plan, windows, weak, (w, h), params.look_grow)
    if params.crop_agree is not None:
        found = agrees(found, plan.guides, params.crop_agree)
    boxes = [(float(x), float(y), float(x + s), float(y + t)) for x, y, s, t in windows]
    return Crops(merge(detections, found, params.iou_threshold), boxes, held)


#: Crops a frame with a budget runs before one crop's cost is known.
PROBE_CROPS = 4

#: A LiDAR whose newest Clusters are older than this (sensor time) than the frame is not
#: waited for.
LIVE_S = 1.0


@dataclass
class ClusterBuffer:
    """The lidar service's newest Clusters; :meth:`at` waits a while for a frame's own."""

    depth: int = 4
    _items: deque[Clusters] = field(default_factory=deque)
    _cond: threading.Condition = field(default_factory=threading.Condition)

    def add(self, clusters: Clusters) -> None:
        with self._cond:
            self._items.append(clusters)
            while len(self._items) > self.depth:
                self._items.popleft()
            self._cond.notify_all()

    def _nearest(self, stamp: float, max_age: float) -> Clusters | None:
        near = [c for c in self._items if abs(c.header.stamp - stamp) <= max_age]
        return min(near, key=lambda c: abs(c.header.stamp - stamp)) if near else None

    def at(self, stamp: float, max_age: float, wait_s: float = 0.0) -> Clusters | None:
        """The Clusters whose stamp is nearest ``stamp`` within ``max_age``; waits up to
        ``wait_s`` (wall clock) for them while none is newer than ``stamp``, and only when
        Clusters came within ``LIVE_S`` of the frame's stamp (no LiDAR, no waiting)."""
        deadline = time.monotonic() + wait_s
        with self._cond:
            if not self._items or self._items[-1].header.stamp < stamp - LIVE_S:
                return None
            while True:
                found = self._nearest(stamp, max_age)
                newer = any(c.header.stamp > stamp + max_age for c in self._items)
                left = deadline - time.monotonic()
                if found is not None or newer or left <= 0:
                    return found
                self._cond.wait(left)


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
        self.clusters = ClusterBuffer()
        self._lock = threading.Lock()
        self._crop_s: float | None = None  # one crop's share of a batch's time, smoothed
        self._crop_guess = False  # _crop_s was lowered since the last measurement
        self._turns = CropTurns()

    def set_clusters(self, clusters: Clusters) -> None:
        """The lidar service's Clusters: its ground plane (with ``lidar_floor``), and the
        person-sized clusters that guide the crops of the frame of their stamp (with ``crops``)."""
        if self.params.floor and self.params.lidar_floor:
            self.set_ground(clusters)
        if self.params.crops:
            self.clusters.add(clusters)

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

    def _crop_limit(self, deadline: float | None) -> int | None:
        """How many crops still fit before ``deadline`` at the measured cost of one (none
        without a deadline; ``PROBE_CROPS`` until a cost is measured, if any time is left: the
        first batch of a size also pays onnxruntime's set-up, 0.7 s for 32 crops on KITTI). While none fits
        the cost is taken 10 % lower each frame, so one measured in a burst of load cannot
        keep the crops off for good: one crop runs again and measures anew (one: an
        estimate lowered that way says nothing of what 32 crops cost; measured, letting
        it run as many as it allowed made frames of 0.6–1 s)."""
        if deadline is None:
            return None
        left = deadline - time.perf_counter()
        if self._crop_s is None:
            return PROBE_CROPS if left > 0 else 0
        n = max(0, int(left / self._crop_s))
        if n == 0:
            self._crop_s *= 0.9
            self._crop_guess = True
        return min(n, 1) if self._crop_guess else n

    def process(self, msg: CompressedImage, seq: int) -> FrameResult:
        """One frame → detections and floor; :class:`ImageError` if the payload is no image.

        Within ``frame_budget_ms`` from the call: the floor and the whole-frame pass always
        run, first; tiles, the wait for the frame's clusters and the crops only as far as
        the budget allows (a late frame is one fusion cannot use; measured, with the floor
        last the frames took 115 ms at p50 on a 100 ms budget and the camera dropped 15 %)."""
        start = time.perf_counter()
        budget = self.params.frame_budget_ms
        deadline = None if budget is None else start + budget / 1e3
        frame = decode_image(msg.data, self.params.max_pixels)
        h, w = frame.shape[:2]
        header = Header(stamp=msg.header.stamp, frame_id=msg.header.frame_id, seq=seq,
                        robot_id=msg.header.robot_id)
        quality = assess(frame, self.params.quality)
        floor = self._floor(frame, header, quality) if self.params.floor else None
        t0 = time.perf_counter()
        detections = self.detector.detect(frame, deadline)
        infer_ms = (time.perf_counter() - t0) * 1e3
        crops = Crops(detections, [], [])
        crop_ms, waited, cut = 0.0, False, False
        if (self.params.crops and getattr(self.detector, "crops", None) is not None
                and self.calibration is not None):
            wait = self.params.crop_wait_s
            if deadline is not None:
                wait = max(0.0, min(wait, deadline - time.perf_counter()))
            clusters = self.clusters.at(msg.header.stamp, self.params.crop_max_age_s, wait)
            waited = clusters is None
            limit = self._crop_limit(deadline)
            cut = limit is not None and limit < self.params.crop_max
            t1 = time.perf_counter()
            if limit != 0:
                crops = guided_crops(self.detector, self.params, frame, detections, clusters,
                                     self.calibration, limit, self._turns)
            crop_ms = (time.perf_counter() - t1) * 1e3
            if crops.windows:
                one = crop_ms / 1e3 / len(crops.windows)
                self._crop_s = one if self._crop_s is None else 0.7 * self._crop_s + 0.3 * one
                self._crop_guess = False
        det_msg = Detections(header=header, image_width=w, image_height=h, detections=crops.detections,
                             quality=quality, model=self.detector.model_name,
                             inference_ms=infer_ms + crop_ms, crops=crops.windows, looks=crops.looks)
        shed = self.detector.shed
        return FrameResult(det_msg, floor.message(header, w, h) if floor is not None else None, frame, floor,
                           infer_ms + crop_ms, crop_ms, waited, shed, cut)

    def _floor(self, frame: np.ndarray, header: Header, quality: ImageQuality) -> FloorResult:
        """The floor of a frame: from the image and the LiDAR's ground points, from the
        LiDAR alone on a dark or smoky frame."""
        h, w = frame.shape[:2]
        use_image = not (quality.degraded and quality.reason in ("dark", "smoke"))
        return assess_floor(frame, (w, h), self.params.floor_config,
                            lidar_mask=self._lidar_mask(header.stamp, (w, h)),
                            plane=self._plane(), use_image=use_image)
