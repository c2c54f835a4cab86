"""The fusion stage on plain messages, without zenoh: what the service runs on every input.

:class:`Fusion` keeps the state between messages (calibration, odometry, recent frames,
tracks) and turns

- a 3D scan's Clusters paired with a camera frame's Detections (or with none) into
  :class:`FusedObjects` and the reports they trigger (victims, obstacles, hazards),
- a 2D LaserScan paired with a frame into :class:`Openings` and opening reports,
- a FloorAssessment saying "not accessible" into an inaccessible-area report at once.

Bad input is counted in :attr:`Fusion.counters`, never raised: detections for an image
size that does not match the calibration (rescaled when only the resolution differs,
dropped otherwise), clusters behind the camera, invalid ranges in a scan, odometry jumps.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from common.geometry import invert, iou_matrix, transform
from common.messages import (
    Calibration,
    Cluster,
    Clusters,
    CompressedImage,
    Detection,
    Detections,
    FloorAssessment,
    FusedObject,
    FusedObjects,
    Header,
    LaserScan,
    Odometry,
    Opening,
    Openings,
    PointCloud,
    Report,
    Role,
    Source,
    Vec3,
)
from services.fusion import associate as assoc
from services.fusion import frustum
from services.fusion.openings import door_state, prepare, recessed_doors, wall_gaps
from services.fusion.params import FusionParams
from services.fusion.reports import ImageBuffer, Reporter, crop_jpeg
from services.fusion.shapes import Shape, classify_all, size_ranges
from services.fusion.sync import OdometryBuffer, Pose
from services.fusion.tracker import Track, Tracker
from services.fusion.victims import (
    Sighting,
    VictimMap,
    VictimTrack,
    camera_state,
    camera_usable,
    possible_victim,
)

#: Detection roles that are places, not objects: they go to the openings, not to clusters.
PLACE_ROLES = ("door", "window", "stairs")
#: Label of the obstacles found by vision's floor analysis.
FLOOR_LABEL = "floor_obstacle"
#: An oriented box: centre, (length, width, height), yaw of the length axis (base frame).
OrientedBox = tuple[Vec3, Vec3, float]


@dataclass
class FrameResult:
    """What one paired input produced."""

    objects: FusedObjects | None = None
    openings: Openings | None = None
    reports: list[Report] = field(default_factory=list)


@dataclass(frozen=True)
class Observation:
    """One fused object before tracking: where, what, and from which sensors."""

    label: str
    role: Role
    sources: list[Source]
    confidence: float
    position: np.ndarray  # base frame
    distance: float
    box: OrientedBox
    image_box: tuple[float, float, float, float] | None
    possible_victim: bool = False
    victim_confidence: float = 0.0
    report_obstacle: bool = False
    camera_label: bool = False  # the label is the camera's: its track vote counts double
    shape: str = ""  # the cluster's LiDAR shape class ("" without a cluster)
    height: float = 0.0  # the cluster's top above the ground (0 without a cluster), m
    detectability: float = 0.0  # how surely a usable camera would have boxed a person here
    looked: float = math.nan  # the person model's best score on a crop of its cluster (NaN: none)


@dataclass(frozen=True)
class _Where:
    """A cluster's position, distance and oriented box in the base frame."""

    position: np.ndarray
    distance: float
    box: OrientedBox
    height: float  # top above the ground, m


#: Sample points per side of an image box for the share of it hidden behind nearer clusters.
OCCLUSION_GRID = 8


#: An opening track's reported width is the median of its last this many widths (in its state).
WIDTH_HISTORY = 50


@dataclass
class _Widths:
    """An opening track's widths per state: one view may be oblique or clipped; the median is
    not, and an opened door's gap is measured afresh."""

    seen: dict[str, list[float]] = field(default_factory=dict)
    reported: float = math.nan


def _vec(v: np.ndarray) -> Vec3:
    return (float(v[0]), float(v[1]), float(v[2]))


class Fusion:
    """Fusion state and steps for one robot (see the module docstring)."""

    def __init__(self, robot_id: str, params: FusionParams | None = None,
                 calibration: Calibration | None = None, run_id: str | None = None) -> None:
        self.robot_id = robot_id
        self.params = p = params or FusionParams()
        self.calibration = calibration
        self.odometry = OdometryBuffer(p.odom_buffer_s, p.odom_max_gap, p.odom_max_speed,
                                       p.odom_max_yaw_rate)
        self.images = ImageBuffer(p.image_buffer)
        self.objects = Tracker(p.gate, p.min_hits, p.max_age, p.smoothing)
        self.openings = Tracker(p.gate, p.min_hits, p.max_age, p.smoothing)
        self.hazards = Tracker(p.hazard_gate, p.min_hits, p.max_age, p.smoothing)
        self.reporter = Reporter(robot_id, run_id)
        self.counters: dict[str, int] = {}
        self._ranges = size_ranges(p)
        self._floor: FloorAssessment | None = None
        self._last_inaccessible: np.ndarray | None = None
        self._seq = {"objects": 0, "openings": 0}
        self._widths: dict[int, _Widths] = {}
        self.victims = VictimMap(p)
        self._ceiling_seen: deque[float] = deque()  # stamps of the recent scans that saw a ceiling
        self._clouds: deque[PointCloud] = deque(maxlen=3)  # raw scans, for the frustum search
        self._searched: list[int] = []  # detections the frustum search placed this scan

    # --- bookkeeping -------------------------------------------------------------------

    def count(self, name: str, n: int = 1) -> None:
        if n:
            self.counters[name] = self.counters.get(name, 0) + n

    def _header(self, stamp: float, stream: str) -> Header:
        self._seq[stream] += 1
        return Header(stamp=stamp, frame_id="base", seq=self._seq[stream], robot_id=self.robot_id)

    def _pose(self, stamp: float) -> Pose:
        pose = self.odometry.pose_at(stamp)
        if pose.status in ("none", "stale"):
            self.count(f"odometry_{pose.status}")
        return pose

    # --- inputs without output ----------------------------------------------------------

    def add_odometry(self, odom: Odometry) -> None:
        before = (self.odometry.resets, self.odometry.rejected)
        if self.odometry.add(odom):
            self.count("odometry_jumps")
        self.count("odometry_resets", self.odometry.resets - before[0])
        self.count("odometry_rejected", self.odometry.rejected - before[1])

    def add_image(self, image: CompressedImage) -> None:
        self.images.add(image)

    # --- camera detections ----------------------------------------------------------------

    def detection_boxes(self, det: Detections, calib: Calibration) -> np.ndarray | None:
        """M×4 boxes in the calibration's pixels, or None for a frame of another shape.

        A frame at another resolution with the same aspect (a camera streaming half size)
        is rescaled and counted; any other mismatch is dropped and counted.
        """
        boxes = np.array([d.box for d in det.detections], dtype=np.float64).reshape(-1, 4)
        scale = self._image_scale(det, calib)
        if scale is None:
            self.count("detections_size_mismatch")
            return None
        if scale[0] != 1.0 or scale[1] != 1.0:
            self.count("detections_rescaled")
        return boxes * scale

    def _image_scale(self, det: Detections, calib: Calibration) -> np.ndarray | None:
        """(sx, sy, sx, sy) from the frame's pixels to the calibration's; None when the
        aspects differ."""
        sx = calib.image_width / det.image_width
        sy = calib.image_height / det.image_height
        if abs(sx / sy - 1.0) > self.params.size_tolerance:
            return None
        return np.array([sx, sy, sx, sy])

    def looked(self, det: Detections | None, calib: Calibration, proj: assoc.Projection) -> np.ndarray:
        """Per cluster, the person score of the camera's close look at it (``Detections.looks``:
        the best of the looks whose box overlaps its projected box by ``look_min_iou``); NaN
        where the camera did not look (no crop held it, or no usable frame)."""
        out = np.full(len(proj.boxes), np.nan)
        if det is None or not det.looks or not proj.visible.any():
            return out
        scale = self._image_scale(det, calib)
        if scale is None:
            return out
        boxes = np.array([k.box for k in det.looks], dtype=np.float64) * scale
        ious = iou_matrix(boxes, proj.boxes)
        ious[:, ~proj.visible] = 0.0
        for k, look in enumerate(det.looks):
            i = int(ious[k].argmax())
            if ious[k, i] >= self.params.look_min_iou:
                out[i] = look.score if np.isnan(out[i]) else max(out[i], look.score)
        return out

    def camera_inputs(self, det: Detections | None, calib: Calibration, count: bool = True
                      ) -> tuple[str, bool, list[Detection], np.ndarray]:
        """(camera state, usable, its detections, their boxes in calibration pixels);
        ``count`` adds a frame without a usable camera to the counters."""
        state = camera_state(det)
        if det is None or not camera_usable(state, self.params):
            if count:
                self.count("frames_without_camera" if det is None else f"frames_{state}")
            return state, False, [], np.zeros((0, 4))
        boxes = self.detection_boxes(det, calib)
        if boxes is None:
            return "size_mismatch", False, [], np.zeros((0, 4))
        return state, True, list(det.detections), boxes

    # --- objects ----------------------------------------------------------------------------

    def add_points(self, cloud: PointCloud) -> None:
        """A raw 3D scan, for the camera person boxes no cluster explains (:mod:`frustum`)."""
        self._clouds.append(cloud)

    def points_for(self, clusters: Clusters) -> np.ndarray | None:
        """The raw scan of ``clusters``' stamp (within the pairing slop), in their frame."""
        near = [c for c in self._clouds if abs(c.header.stamp - clusters.header.stamp) <= self.params.slop()]
        if not near or self.calibration is None:
            return None
        cloud = min(near, key=lambda c: abs(c.header.stamp - clusters.header.stamp))
        pts = np.asarray(cloud.points[:, :3], dtype=np.float64)
        if clusters.header.frame_id == "base" and cloud.header.frame_id != "base":
            pts = transform(self.calibration.T_base_lidar3d, pts)
        return pts

    def fuse(self, clusters: Clusters, det: Detections | None, points: np.ndarray | None = None
             ) -> FrameResult:
        """One 3D scan with its camera frame (or None) → FusedObjects and reports; ``points``:
        the raw scan in the clusters' frame (default: the one :meth:`add_points` kept)."""
        calib = self.calibration
        if calib is None:
            self.count("no_calibration")
            return FrameResult()
        p = self.params
        state, camera_ok, dets, det_boxes = self.camera_inputs(det, calib)
        t_base = assoc.t_base_from(calib, clusters.header.frame_id)
        t_cam = assoc.t_cam_from(calib, clusters.header.frame_id)
        cl = clusters.clusters
        corners = assoc.box_corners(cl)
        proj = assoc.project_boxes(corners, calib.P, t_cam, calib.image_width, calib.image_height,
                                   p.min_depth)
        self.count("clusters_behind_camera", int(proj.behind.sum()))
        # the detector's boxes first, then vision's floor obstacles for the clusters left over
        objs = [(d, det_boxes[j]) for j, d in enumerate(dets) if d.role not in PLACE_ROLES]
        if camera_ok:
            objs += self.floor_detections(clusters.header.stamp, calib)
        n_yolo = sum(d.label != FLOOR_LABEL for d, _ in objs)
        boxes = np.array([b for _, b in objs]).reshape(-1, 4)
        closest = np.array([c.closest_point for c in cl], dtype=np.float64).reshape(-1, 3)
        behind = assoc.behind_feet(closest, boxes[:n_yolo], calib.P, t_cam, clusters.ground,
                                   p.behind_tol_m, p.behind_tol_share)
        by_cluster = {m.cluster: (m.detection, m.iou) for m in assoc.match(
            proj.boxes, proj.visible, boxes[:n_yolo], p.min_iou, p.centre_weight, ~behind)}
        shapes = classify_all(cl, p, self._ranges)
        turn = math.atan2(t_base[1, 0], t_base[0, 0])
        found: list[Observation] = []
        self._searched = []
        if p.frustum_search and camera_ok:
            if points is None:
                points = self.points_for(clusters)
            if points is not None:
                found = self._search_persons(clusters, objs[:n_yolo], by_cluster, shapes, points,
                                             t_base, t_cam, turn, proj.boxes)
        free = proj.visible.copy()
        free[list(by_cluster)] = False
        by_cluster |= {m.cluster: (n_yolo + m.detection, m.iou) for m in assoc.match(
            proj.boxes, free, boxes[n_yolo:], p.min_iou, p.centre_weight)}
        obs: list[Observation] = []
        centres = transform(t_base, np.array([c.center for c in cl]).reshape(-1, 3))
        obb = transform(t_base, np.array([c.obb_center for c in cl]).reshape(-1, 3))
        seen = (self.person_detectability(cl, shapes, corners, proj, calib, t_cam) if camera_ok
                else np.zeros(len(cl)))
        looked = self.looked(det if camera_ok else None, calib, proj)
        for i, (c, shape) in enumerate(zip(cl, shapes, strict=True)):
            where = _Where(centres[i], c.range,
                           (_vec(obb[i]), c.obb_size, math.remainder(c.obb_yaw + turn, math.tau)), c.height)
            j, iou = by_cluster.get(i, (-1, 0.0))
            if 0 <= j < n_yolo:
                obs.append(self._fused(where, objs[j][0], objs[j][1], iou, shape, float(looked[i])))
                continue
            alone = self._lidar_only(where, shape, float(seen[i]), float(looked[i]))
            if j < 0 or (alone.possible_victim and shape.label != "person_lying"):
                # no box at all; or a floor obstacle at a standing shape's foot, which says
                # nothing of a person: the person detector's silence there still counts
                # (measured: a coat rack the floor analysis boxed became a confirmed victim)
                obs.append(alone)
            elif alone.possible_victim:
                # a floor obstacle says "something lies on the floor here", as a lying person
                # does: it corroborates the cluster, it is no evidence against the person shape
                obs.append(replace(alone, sources=["camera", "lidar3d"], image_box=_box2d(objs[j][1]),
                                   detectability=0.0))
            else:
                obs.append(self._fused(where, objs[j][0], objs[j][1], iou, shape, float(looked[i])))
        obs += found
        matched = {j for j, _ in by_cluster.values()} | set(self._searched)
        # a floor obstacle no cluster corroborates, where a 3D scan covered the floor, is
        # dropped: vision's floor analysis alone is too noisy (README, measured)
        lidar_saw = clusters.n_input_points > 0
        lonely = [j for j in range(len(objs))
                  if j not in matched and not (lidar_saw and objs[j][0].label == FLOOR_LABEL)]
        if lonely:
            obs += self._camera_only(clusters, [objs[j][0] for j in lonely], boxes[lonely], calib)
        obs = self._indoor_labels(obs, clusters)
        pose = self._pose(clusters.header.stamp)
        header = self._header(clusters.header.stamp, "objects")
        result = self._track_objects(obs, header, pose, camera_ok, state)
        result.reports += self._hazards(clusters, t_base, pose, header)
        return result

    def _search_persons(self, clusters: Clusters, yolo: Sequence[tuple[Detection, np.ndarray]],
                        by_cluster: dict[int, tuple[int, float]], shapes: Sequence[Shape],
                        points: np.ndarray, t_base: np.ndarray, t_cam: np.ndarray, turn: float,
                        cluster_boxes: np.ndarray) -> list[Observation]:
        """And back (:mod:`services.fusion.frustum`): each camera person box no cluster
        explains (none matched, or the one matched is no person's size) searched in the raw
        scan for a person-shaped group. Found ones become camera+LiDAR observations there (a
        non-person cluster the box had taken goes back to being LiDAR-only, ``by_cluster``
        is updated); their detection indices are kept in ``_searched``. Counted in
        ``frustum_searches`` and ``frustum_found``."""
        calib = self.calibration
        assert calib is not None
        self._searched = []
        of_det = {j: i for i, (j, _) in by_cluster.items()}
        ground = assoc.plane_in(clusters.ground, np.eye(4)) if clusters.ground is not None else None
        out = []
        uv: np.ndarray | None = None  # the scan projected once, at the first search
        for j, (d, box) in enumerate(yolo):
            if d.role != "victim":
                continue
            i = of_det.get(j)
            rematch = False
            if i is not None and self.params.frustum_rematch:
                # the cluster is no person's size, or its image box is much wider than the
                # person's: it holds more than this person (two side by side, a person at a car)
                width = cluster_boxes[i, 2] - cluster_boxes[i, 0]
                wide = width >= self.params.frustum_wide * (box[2] - box[0])
                rematch = shapes[i].label not in frustum.PERSON_SHAPES or bool(wide)
            if i is not None and not rematch:
                continue
            self.count("frustum_searches")
            within = None
            if i is not None:  # a part of the too-big cluster it had taken, or nothing
                k = clusters.clusters[i]
                within = (np.asarray(k.obb_center, dtype=np.float64), max(k.obb_size[:2]) / 2.0 + 0.3)
            if uv is None:
                uv = frustum.project(points, calib.P, t_cam, self.params.min_depth)
            c = frustum.search(points, _box2d(box), calib.P, t_cam, ground, self.params, within, uv)
            if c is None:
                continue
            self.count("frustum_found")
            if i is not None:
                del by_cluster[i]
            centre = transform(t_base, np.array([c.center]))[0]
            obb = transform(t_base, np.array([c.obb_center]))[0]
            yaw = math.remainder(c.obb_yaw + turn, math.tau)
            where = _Where(centre, c.range, (_vec(obb), c.obb_size, yaw), c.height)
            shape = classify_all([c], self.params, self._ranges)[0]
            out.append(self._fused(where, d, box, 0.5, shape))
            self._searched.append(j)
        return out

    def _sensor_origin(self, clusters: Clusters) -> np.ndarray:
        """Where the 3D LiDAR is in the clusters' frame (its own frame's origin, or its
        mount in ``base`` when the calibration gives it)."""
        if clusters.header.frame_id == "base" and self.calibration is not None:
            return np.asarray(self.calibration.T_base_lidar3d[:3, 3], dtype=np.float64)
        return np.zeros(3)

    def _indoor_labels(self, obs: list[Observation], clusters: Clusters) -> list[Observation]:
        """Under a ceiling (seen in ``ceiling_min_scans`` scans of the last ``indoor_hold_s``:
        one overhead branch or sign is no roof), a car or a bicycle is a detector's or a size
        rule's mistake: such labels become a generic ``obstacle`` (its report gives the
        size), counted in ``outdoor_labels_indoors``."""
        stamp = clusters.header.stamp
        hold = self.params.indoor_hold_s
        if sees_ceiling(clusters, self.params, self._sensor_origin(clusters)):
            self._ceiling_seen.append(stamp)
        while self._ceiling_seen and not 0.0 <= stamp - self._ceiling_seen[0] <= hold:
            self._ceiling_seen.popleft()
        if len(self._ceiling_seen) < self.params.ceiling_min_scans:
            return obs
        outdoor = set(self.params.outdoor_labels)
        out = [replace(o, label="obstacle") if o.label in outdoor else o for o in obs]
        self.count("outdoor_labels_indoors", sum(o.label in outdoor for o in obs))
        return out

    def _fused(self, where: _Where, d: Detection, box: np.ndarray, iou: float, shape: Shape,
               looked: float = math.nan) -> Observation:
        """A cluster a detector box explains: the box's label, unless the cluster is
        vehicle-shaped, the box names no person and scores below the shape's confidence (a
        car cut by the image's edge or seen small is called a bench or a suitcase; the scan
        holds all of it); a person box is never overruled."""
        conf = min(1.0, d.score + (1.0 - d.score) * 0.5 * iou)  # the LiDAR corroborates the box
        if shape.label == "vehicle" and d.role != "victim" and d.score < shape.confidence \
                and d.label not in self.params.outdoor_labels:
            self.count("camera_labels_overruled")
            return replace(self._lidar_only(where, shape, 0.0), sources=["camera", "lidar3d"],
                           image_box=_box2d(box), looked=looked)
        return Observation(
            label=d.label, role=d.role, sources=["camera", "lidar3d"], confidence=conf,
            position=where.position, distance=where.distance, box=where.box, image_box=_box2d(box),
            victim_confidence=conf if d.role == "victim" else 0.0, report_obstacle=d.role == "obstacle",
            camera_label=True, shape=shape.label, height=where.height, looked=looked,
        )

    def _lidar_only(self, where: _Where, shape: Shape, detectability: float,
                    looked: float = math.nan) -> Observation:
        """A cluster no detector box explains. That the camera found no person there makes a
        person shape less likely one only as far as the camera could have found one
        (:meth:`person_detectability`): its confidence is scaled from 1 (the camera could not
        have seen a person there) down to ``unconfirmed_victim_factor`` (it surely could).
        Where the camera looked at a standing shape closely (``looked``: the person model's
        best score on its crop) and scored below ``look_max_score``, it is no possible
        victim (:func:`services.vision.crops.looks`). A lying shape stays one: the person
        model is surest of upright people (``lying_detectability``), and a body on the
        floor is whom a rescuer must not lose (measured: the synthetic close-pair scene's
        lying person was lost in daylight when lying shapes were judged too)."""
        limit = self.params.look_max_score
        if shape.label == "person" and limit is not None and looked < limit:
            self.count("persons_the_camera_contradicts")
            return Observation(
                label="obstacle", role="obstacle", sources=["lidar3d"], confidence=shape.confidence,
                position=where.position, distance=where.distance, box=where.box, image_box=None,
                report_obstacle=True, shape=shape.label, detectability=1.0, height=where.height,
                looked=looked)
        factor = 1.0 - (1.0 - self.params.unconfirmed_victim_factor) * detectability
        flag, vconf = possible_victim(shape, self.params, factor)
        role: Role = "victim" if flag else ("unknown" if shape.label in ("structure", "unknown")
                                            else "obstacle")
        return Observation(
            label=shape.label, role=role, sources=["lidar3d"],
            confidence=vconf if flag else shape.confidence,
            position=where.position, distance=where.distance, box=where.box, image_box=None,
            possible_victim=flag,
            victim_confidence=vconf, report_obstacle=role == "obstacle",
            shape=shape.label, detectability=detectability, height=where.height, looked=looked,
        )

    def _camera_only(self, clusters: Clusters, dets: Sequence[Detection], boxes: np.ndarray,
                     calib: Calibration) -> list[Observation]:
        """Boxes no cluster explains, placed where their bottom edge meets the ground plane,
        pushed back by the label's typical half depth (a box's bottom edge is its near side)."""
        if clusters.ground is None:
            self.count("camera_only_without_ground", len(dets))
            return []
        t_base = assoc.t_base_from(calib, clusters.header.frame_id)
        t_cam = assoc.t_cam_from(calib, clusters.header.frame_id)
        on_ground = assoc.feet_on_ground(boxes, calib.P, t_cam, clusters.ground)
        t_base_cam = t_base @ invert(t_cam)
        cam_origin = t_base_cam[:3, 3]
        n_base = t_base_cam[:3, :3] @ assoc.plane_in(clusters.ground, invert(t_cam))[0]
        out = []
        for d, box, x in zip(dets, boxes, on_ground, strict=True):
            if not np.isfinite(x).all():
                continue
            pb = transform(t_base_cam, x[None])[0]
            ray = pb - cam_origin
            ray -= (ray @ n_base) * n_base
            norm = float(np.linalg.norm(ray))
            if norm < 1e-6 or norm > self.params.camera_only_max_range:
                continue
            half = self.params.camera_half_depth.get(d.label, self.params.camera_default_half_depth)
            centre = pb + ray / norm * half
            out.append(Observation(
                label=d.label, role=d.role, sources=["camera"], confidence=d.score * 0.8,
                position=centre, distance=float(np.linalg.norm(pb)),
                box=(_vec(centre), (0.0, 0.0, 0.0), 0.0), image_box=_box2d(box),
                victim_confidence=d.score * 0.8 if d.role == "victim" else 0.0,
                report_obstacle=d.role == "obstacle", camera_label=True,
            ))
        return out

    def person_detectability(self, clusters: Sequence[Cluster], shapes: Sequence[Shape], corners: np.ndarray,
                             proj: assoc.Projection, calib: Calibration, t_cam: np.ndarray) -> np.ndarray:
        """0..1 per cluster: how surely the detector would have boxed a person there, had the
        cluster been one. The product of the share of its image box inside the image, the
        share not hidden behind nearer clusters, a ramp on its size in pixels
        (``detect_min_size``…``detect_full_size`` of the image's longer side) and, for a lying
        shape, ``lying_detectability`` (COCO's person class is mostly upright people).
        ``corners`` and ``proj`` are the clusters' box corners and their projection."""
        p = self.params
        w, h = calib.image_width, calib.image_height
        # the same boxes on an image plane three times as large around this one: unclipped
        shift = np.array([[1.0, 0.0, w], [0.0, 1.0, h], [0.0, 0.0, 1.0]])
        wide = assoc.project_boxes(corners, shift @ calib.P, t_cam, 3 * w, 3 * h, p.min_depth).boxes
        in_view = np.where(proj.visible, _area(proj.boxes) / np.maximum(_area(wide), 1e-9), 0.0)
        side = np.maximum(proj.boxes[:, 2] - proj.boxes[:, 0], proj.boxes[:, 3] - proj.boxes[:, 1])
        size = np.clip((side / max(w, h) - p.detect_min_size) / (p.detect_full_size - p.detect_min_size),
                       0.0, 1.0)
        pose = np.array([p.lying_detectability if s.label == "person_lying" else 1.0 for s in shapes],
                        dtype=np.float64)
        ranges = np.array([c.range for c in clusters], dtype=np.float64)
        hidden = hidden_share(proj.boxes, proj.visible, ranges)
        return np.clip(in_view, 0.0, 1.0) * (1.0 - hidden) * size * pose

    def floor_detections(self, stamp: float, calib: Calibration) -> list[tuple[Detection, np.ndarray]]:
        """Vision's floor obstacles (paper 000's floor pattern analysis) of the frame at
        ``stamp``, as obstacle boxes in calibration pixels."""
        floor = self._floor
        if floor is None or not floor.obstacles or abs(floor.header.stamp - stamp) > self.params.slop():
            return []
        s = np.array([calib.image_width / floor.image_width, calib.image_height / floor.image_height] * 2)
        return [(Detection(class_id=0, label=FLOOR_LABEL, role="obstacle", score=floor.confidence,
                           box=o.box), np.array(o.box, dtype=np.float64) * s) for o in floor.obstacles]

    def _track_objects(self, obs: list[Observation], header: Header, pose: Pose, camera_ok: bool,
                       state: str) -> FrameResult:
        stamp = header.stamp
        site = transform(pose.matrix, np.array([o.position for o in obs]).reshape(-1, 3))
        resets = self.objects.resets
        tracks = self.objects.update(site, stamp)
        if self.objects.resets != resets:
            self.victims.reset()
        robot_xy = (float(pose.matrix[0, 3]), float(pose.matrix[1, 3]))
        objects, reports, sightings = [], [], []
        for o, t, ps in zip(obs, tracks, site, strict=True):
            o = self._recent_look(o, t, stamp)
            t.vote(o.role, o.confidence * (2.0 if o.camera_label else 1.0))
            centre, size, yaw = o.box
            fo = FusedObject(
                track_id=t.id, label=o.label, role=o.role, sources=o.sources,
                confidence=min(1.0, max(0.0, o.confidence)), position_base=_vec(o.position),
                position_site=_vec(ps), distance=max(0.0, o.distance), box_center=centre,
                box_size=size, box_yaw=yaw, image_box=o.image_box, possible_victim=o.possible_victim,
                victim_confidence=min(1.0, max(0.0, o.victim_confidence)),
            )
            objects.append(fo)
            sightings.append(self._sighting(o, fo, ps, robot_xy))
            if o.role == "victim" or not self.objects.confirmed(t):
                continue
            if t.best() == "obstacle" and o.report_obstacle and "obstacle" not in t.reported:
                t.reported.add("obstacle")
                reports.append(self.reporter.obstacle(fo, header))
        for place in self.victims.update(sightings):
            self._keep_picture(place, sightings, stamp)
            new = place.state(self.params)
            if new is not None and new != place.reported and place.last is not None:
                place.reported = new
                fo = place.last.model_copy(update={"track_id": place.id,
                                                   "position_site": _vec(place.position)})
                reports.append(self.reporter.victim(fo, header, new, place.evidence(), place.image))
        msg = FusedObjects(header=header, objects=objects, camera_used=camera_ok, camera_state=state)
        return FrameResult(objects=msg, reports=reports)

    def _recent_look(self, o: Observation, track: Track, stamp: float) -> Observation:
        """A look lasts: a standing person shape the LiDAR alone reports, whose track the
        camera looked at closely within ``look_keep_s`` and saw no one on, is an obstacle, as
        it was on that scan (:meth:`_lidar_only`). Live, the frame budget lets one or two
        crops run a frame and they take turns (:class:`services.vision.crops.CropTurns`), so a
        cluster is looked at every few frames, not every one."""
        if not math.isnan(o.looked):
            track.look = (stamp, o.looked)
            return o
        limit, look = self.params.look_max_score, track.look
        if (limit is None or look is None or stamp - look[0] > self.params.look_keep_s or look[1] >= limit
                or o.role != "victim" or o.shape != "person" or o.sources != ["lidar3d"]):
            return o
        self.count("persons_a_recent_look_contradicts")
        return replace(o, label="obstacle", role="obstacle", possible_victim=False, victim_confidence=0.0,
                       report_obstacle=True, detectability=1.0)

    def _sighting(self, o: Observation, fo: FusedObject, site: np.ndarray,
                  robot_xy: tuple[float, float]) -> Sighting:
        """What an observation says about a victim's place."""
        person = o.role == "victim"
        camera_box = person and o.camera_label
        return Sighting(
            position=site, person=person, camera_agrees=camera_box and "lidar3d" in o.sources,
            clear_miss=o.possible_victim and o.detectability >= self.params.clear_view,
            sources=o.sources, shape=o.shape, height=o.height,
            detector_label=o.label if camera_box else None,
            detector_score=o.confidence if camera_box else None, distance=o.distance,
            robot_xy=robot_xy, obj=fo, image_box=o.image_box if camera_box else None, looked=o.looked)

    def _keep_picture(self, place: VictimTrack, sightings: Sequence[Sighting], stamp: float) -> None:
        """Keep the best crop of a person box at the place (box area × score, ``crop_better``
        times the kept one's to replace it: each crop is a JPEG encode)."""
        for s in sightings:
            if s.image_box is None or s.obj is not place.last:
                continue
            x1, y1, x2, y2 = s.image_box
            score = max(0.0, x2 - x1) * max(0.0, y2 - y1) * (s.detector_score or 0.0)
            if score > place.image_score * self.params.crop_better:
                jpeg = self._crop(s.obj, stamp)
                if jpeg is not None:
                    place.image, place.image_score = jpeg, score

    def _crop(self, obj: FusedObject, stamp: float) -> bytes | None:
        calib = self.calibration
        image = self.images.nearest(stamp)
        if obj.image_box is None or image is None or calib is None:
            return None
        if abs(image.header.stamp - stamp) > max(self.params.slop(), self.params.frame_period):
            return None
        p = self.params
        return crop_jpeg(image, obj.image_box, (calib.image_width, calib.image_height),
                         p.crop_margin, p.crop_quality, p.crop_max_side, p.crop_max_bytes)

    def _hazards(self, clusters: Clusters, t_base: np.ndarray, pose: Pose, header: Header
                 ) -> list[Report]:
        hz = clusters.hazards
        if not hz:
            return []
        base = transform(t_base, np.array([h.position for h in hz]))
        site = transform(pose.matrix, base)
        tracks = self.hazards.update(site, header.stamp, [h.kind for h in hz])
        out = []
        for h, t, ps in zip(hz, tracks, site, strict=True):
            if self.hazards.confirmed(t) and "hazard" not in t.reported:
                t.reported.add("hazard")
                out.append(self.reporter.hazard(h, _vec(ps), t.id, header))
        return out

    # --- floor ------------------------------------------------------------------------------

    def add_floor(self, floor: FloorAssessment) -> list[Report]:
        """Keep the floor; an inaccessible one is reported at once (paper 000 sends it
        straight to the server), again only after the robot moved ``inaccessible_spacing``."""
        self._floor = floor
        if floor.accessible:
            self._last_inaccessible = None
            return []
        pose = self._pose(floor.header.stamp)
        here = pose.matrix[:3, 3]
        last = self._last_inaccessible
        if last is not None and np.linalg.norm(here[:2] - last[:2]) < self.params.inaccessible_spacing:
            return []
        self._last_inaccessible = here.copy()
        ahead = transform(pose.matrix, np.array([[self.params.inaccessible_ahead, 0.0, 0.0]]))[0]
        header = Header(stamp=floor.header.stamp, frame_id="site", robot_id=self.robot_id)
        return [self.reporter.inaccessible(floor, _vec(ahead), header)]

    # --- openings ---------------------------------------------------------------------------

    def openings_for(self, scan: LaserScan, det: Detections | None) -> FrameResult:
        """One 2D scan with its camera frame (or None) → Openings and opening reports."""
        calib = self.calibration
        if calib is None:
            self.count("no_calibration")
            return FrameResult()
        p = self.params
        beams = prepare(scan, calib)
        self.count("scan_invalid_ranges", beams.invalid)
        robot_width = p.robot_width or calib.robot_width
        _, _, dets, boxes = self.camera_inputs(det, calib, count=False)  # counted per 3D scan
        found: list[Opening] = []
        for d, box in zip(dets, boxes, strict=True):
            if d.role in p.opening_kinds:
                o = door_state(beams, _box2d(box), d.role, p, robot_width)
                if o is not None:
                    found.append(o)
        boxed = [(o.bearing_right, o.bearing_left) for o in found]
        all_round = p.gaps_all_round
        found += wall_gaps(beams, p, robot_width, boxed, in_view=not all_round)
        found += recessed_doors(beams, p, boxed, in_view=not all_round)
        stamp = scan.header.stamp
        t_base_l2d = calib.T_base_lidar3d @ invert(calib.T_cam_lidar3d) @ calib.T_cam_lidar2d
        pose = self._pose(stamp)
        base = transform(t_base_l2d, np.array([o.position_base for o in found]).reshape(-1, 3))
        site = transform(pose.matrix, base)
        tracks = self.openings.update(site, stamp, ["opening"] * len(found))
        live = {t.id for t in self.openings.tracks}
        self._widths = {k: v for k, v in self._widths.items() if k in live}
        header = self._header(stamp, "openings")
        out, reports = [], []
        for o, t, pb, ps in zip(found, tracks, base, site, strict=True):
            t.observe_state(o.state, p.state_hits)
            o = o.model_copy(update={"position_base": _vec(pb), "position_site": _vec(ps),
                                     "track_id": t.id})
            out.append(o)
            w = self._widths.setdefault(t.id, _Widths())
            w.seen[o.state] = [*w.seen.get(o.state, [])[-(WIDTH_HISTORY - 1):], o.width]
            if not self.openings.confirmed(t) or t.state not in w.seen:
                continue
            width = float(np.median(w.seen[t.state]))
            if t.state != t.reported_state or abs(width - w.reported) > p.report_width_change:
                t.reported_state, w.reported = t.state, width
                passable = t.state == "OPEN" and width > robot_width + 2.0 * p.passage_margin
                reports.append(self.reporter.opening(o.model_copy(update={
                    "state": t.state, "width": width, "passable": passable}), header))
        return FrameResult(openings=Openings(header=header, openings=out), reports=reports)


def sees_ceiling(clusters: Clusters, params: FusionParams, sensor: np.ndarray | None = None) -> bool:
    """Whether the scan shows a ceiling: the lidar stage's ceiling plane, or a ring of
    returns overhead (a cluster at least ``ceiling_min_height`` above the ground, no thicker
    than ``ceiling_ring_max_extent``, ``ceiling_ring_min_length`` long, and seen from the
    ``sensor`` at least ``ceiling_min_elevation_deg`` above its horizon). A low-cost
    LiDAR's top ring sweeps a corridor's ceiling as one arc, too narrow to fit a plane to
    (measured on the synthetic site: no ceiling plane in any of 385 scans, a ring in 323).
    The elevation keeps out a top beam grazing a sign or a branch far off: on KITTI (+2°
    top beam) such rings lie at 1–2.5°, the synthetic site's ceiling rings at 4.8–14.6°."""
    if clusters.ceiling is not None:
        return True
    origin = np.zeros(3) if sensor is None else sensor
    min_tan = math.tan(math.radians(params.ceiling_min_elevation_deg))
    for c in clusters.clusters:
        if (c.height - c.obb_size[2] >= params.ceiling_min_height
                and c.obb_size[2] <= params.ceiling_ring_max_extent
                and max(c.obb_size[0], c.obb_size[1]) >= params.ceiling_ring_min_length):
            rise = c.obb_center[2] - origin[2]
            if rise >= min_tan * math.hypot(c.obb_center[0] - origin[0], c.obb_center[1] - origin[1]):
                return True
    return False


def _box2d(box: np.ndarray | Sequence[float]) -> tuple[float, float, float, float]:
    return (float(box[0]), float(box[1]), float(box[2]), float(box[3]))


def _area(boxes: np.ndarray) -> np.ndarray:
    return np.clip(boxes[:, 2] - boxes[:, 0], 0.0, None) * np.clip(boxes[:, 3] - boxes[:, 1], 0.0, None)


def hidden_share(boxes: np.ndarray, visible: np.ndarray, ranges: np.ndarray,
                 grid: int = OCCLUSION_GRID) -> np.ndarray:
    """Share of each visible image box covered by the boxes of clusters nearer to the camera
    (sampled on a ``grid``×``grid`` lattice): a person behind a pile cannot be detected.
    All boxes at once: a sample is covered where some nearer box holds both its column and
    its row, a product of two inside-tables summed over the nearer boxes."""
    out = np.zeros(len(boxes))
    idx = np.flatnonzero(visible)
    if len(idx) < 2:
        return out
    b, r = boxes[idx], ranges[idx]
    t = (np.arange(grid) + 0.5) / grid
    u = b[:, 0:1] + t * (b[:, 2:3] - b[:, 0:1])  # n × grid sample columns
    v = b[:, 1:2] + t * (b[:, 3:4] - b[:, 1:2])  # n × grid sample rows
    in_u = (u[:, :, None] >= b[:, 0]) & (u[:, :, None] <= b[:, 2])  # n × grid × n
    in_v = (v[:, :, None] >= b[:, 1]) & (v[:, :, None] <= b[:, 3])
    front = r[None, :] < r[:, None]  # [i, j]: j nearer than i
    hits = np.matmul((in_u & front[:, None, :]).astype(np.float32),
                     in_v.transpose(0, 2, 1).astype(np.float32))  # n × grid × grid
    out[idx] = (hits > 0).mean(axis=(1, 2))
    return out
