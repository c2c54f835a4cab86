"""``sarbot eval scenarios``: paper 000's Table 2 on the synthetic disaster site, measured.

Each situation of Table 2 (:data:`services.sim.scene.SCENARIOS`: day, night, smoke,
overlapping obstacles, collapsed ceiling) is rendered by :mod:`services.sim` along the
robot's path, and every rendered frame goes through the real stages in process: the LiDAR
pipeline, the vision service's frame processing (detector, image quality, floor) and the
fusion. Five modalities are scored on the same frames:

- ``camera``: detections and floor obstacles, placed on the floor through the camera's
  known mounting (the floor plane ``z = −lidar3d.height`` of the base frame);
- ``2D LiDAR``: small objects in the 2D scan (:func:`services.fusion.scan2d.scan_objects`;
  they have no class, so they can be obstacles but never persons);
- ``camera+2D LiDAR``: camera boxes placed at the 2D scan's returns in their columns;
- ``3D LiDAR``: clusters only, classes from their shape, persons as possible victims;
- ``camera+3D LiDAR``: the fusion as the service runs it.

Counted per frame are the people and obstacles of the frame's ground truth within
``max_range`` of the robot, inside the camera's horizontal view (so every modality is
judged on the same region) and seen by some sensor (camera pixels or 3D points). An object
is **detected** when a prediction of its category (person: role ``victim``; obstacle: role
``obstacle``) lies within ``detect_gate`` of it or its image box overlaps the object's by
IoU ≥ 0.3; **localized** when one-to-one (Hungarian) a prediction of its category lies
within ``locate_gate``. A prediction in that region is *true* when some object of its
category (counted or not) lies within ``detect_gate``; the share of true ones is the
precision. A cell of the table is ``O`` when the share found is at least ``o_share`` and so
is the precision (paper 000 gives only O/X, "possible or not"; a modality that puts objects
everywhere would otherwise pass); the share found is printed beside.

Doors (paper 001): the COCO detector has no door class, so each door the camera fully sees,
unoccluded, within 6 m, gets its ground-truth image box as the door box, and the 2D-LiDAR
part of the method (eq. 2–8, the width) is scored: state accuracy and width error. Doors
seen so obliquely that less than half of the doorway can be seen through past the far
jamb's reveal (``(w·sin θ − t·cos θ) / w < door_see_through``, θ the angle between the line
of sight and the wall, t the wall's thickness) are not counted: no 2D scan can tell whether
they are open. Open doors are also looked for without a box, as wall gaps.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from common.geometry import iou_matrix, transform
from common.messages import DEFAULT_ROBOT_ID, Calibration, Clusters, FusedObject, Plane
from common.progress import track
from services.fusion.core import Fusion
from services.fusion.openings import Beams, door_state, prepare, wall_gaps
from services.fusion.params import FusionParams
from services.fusion.scan2d import locate_box, scan_objects
from services.vision.params import VisionParams

MODALITIES = ("camera", "2D LiDAR", "camera+2D LiDAR", "3D LiDAR", "camera+3D LiDAR")
CATEGORIES = ("obstacle", "person")
ROLE_OF = {"obstacle": "obstacle", "person": "victim"}


@dataclass(frozen=True)
class Criteria:
    max_range: float = 8.0
    min_pixels: int = 30
    min_points: int = 5
    detect_gate: float = 1.5
    locate_gate: float = 1.0
    min_iou: float = 0.3
    o_share: float = 0.5
    door_range: float = 6.0
    door_visible: float = 0.9
    door_see_through: float = 0.5


@dataclass(frozen=True)
class Prediction:
    category: str
    xy: np.ndarray  # base frame
    image_box: tuple[float, float, float, float] | None = None


@dataclass
class Tally:
    n: int = 0
    detected: int = 0
    localized: int = 0
    predicted: int = 0
    true_predictions: int = 0
    errors: list[float] = field(default_factory=list)

    def as_dict(self, o_share: float) -> dict[str, Any]:
        det = self.detected / self.n if self.n else 0.0
        loc = self.localized / self.n if self.n else 0.0
        prec = self.true_predictions / self.predicted if self.predicted else 0.0
        return {"n": self.n, "detection": round(det, 3), "localization": round(loc, 3),
                "precision": round(prec, 3), "predictions": self.predicted,
                "detection_ok": "O" if self.n and det >= o_share and prec >= o_share else "X",
                "localization_ok": "O" if self.n and loc >= o_share and prec >= o_share else "X",
                "median_error_m": round(float(np.median(self.errors)), 3) if self.errors else None}


@dataclass
class DoorTally:
    n: int = 0
    correct: int = 0
    width_errors: list[float] = field(default_factory=list)
    open_n: int = 0
    gaps_found: int = 0
    gap_width_errors: list[float] = field(default_factory=list)
    wrong: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        def stats(v: list[float]) -> dict[str, float | None]:
            return {"median": round(float(np.median(v)), 3) if v else None,
                    "max": round(float(np.max(v)), 3) if v else None}

        return {"n": self.n, "state_accuracy": round(self.correct / self.n, 4) if self.n else None,
                "width_error_m": stats(self.width_errors), "open_doors": self.open_n,
                "gaps_found": self.gaps_found, "gap_width_error_m": stats(self.gap_width_errors),
                "wrong": self.wrong[:20]}


def predictions(objects: Sequence[FusedObject]) -> list[Prediction]:
    out = []
    for o in objects:
        for cat, role in ROLE_OF.items():
            if o.role == role:
                out.append(Prediction(cat, np.array(o.position_base[:2]), o.image_box))
    return out


def score(truth: Sequence[Any], every: Sequence[Any], preds: Sequence[Prediction], tally: Tally,
          c: Criteria) -> None:
    """Add one frame's objects of one category: ``truth`` the counted sim SeenObjects,
    ``every`` all of the frame's objects of the category (a prediction near any of them is
    true), ``preds`` the predictions inside the counted region."""
    if preds:
        exy = np.array([t.position_base[:2] for t in every]).reshape(-1, 2)
        pxy_all = np.array([p.xy for p in preds])
        tally.predicted += len(preds)
        if len(exy):
            d_all = np.linalg.norm(pxy_all[:, None] - exy[None], axis=2)
            tally.true_predictions += int((d_all.min(axis=1) <= c.detect_gate).sum())
    if not truth:
        return
    tally.n += len(truth)
    txy = np.array([t.position_base[:2] for t in truth])
    if not preds:
        return
    pxy = np.array([p.xy for p in preds])
    dist = np.linalg.norm(txy[:, None] - pxy[None], axis=2)
    near = (dist <= c.detect_gate).any(axis=1)
    boxed = [p for p in preds if p.image_box is not None]
    if boxed:
        tb = np.array([t.image_box if t.image_box is not None else (0, 0, 0, 0) for t in truth], dtype=float)
        near |= (iou_matrix(tb, np.array([p.image_box for p in boxed])) >= c.min_iou).any(axis=1)
    tally.detected += int(near.sum())
    rows, cols = linear_sum_assignment(np.where(dist <= c.locate_gate, dist, 1e6))
    for r, k in zip(rows, cols, strict=True):
        if dist[r, k] <= c.locate_gate:
            tally.localized += 1
            tally.errors.append(float(dist[r, k]))


def _counted(objs: Sequence[Any], half_fov: float, c: Criteria) -> list[Any]:
    return [o for o in objs if o.distance <= c.max_range and abs(o.bearing) <= half_fov
            and (o.pixels >= c.min_pixels or o.lidar3d_points >= c.min_points)]


class ScenarioRun:
    """One scene through every modality; :meth:`step` takes one rendered frame."""

    def __init__(self, calib: Calibration, floor_depth: float, params: FusionParams, criteria: Criteria,
                 jambs: dict[str, tuple[tuple[float, float], tuple[float, float]]] | None = None,
                 wall_thickness: float = 0.15) -> None:
        self.calib = calib
        self.jambs = jambs or {}
        self.wall_thickness = wall_thickness
        self.params = params
        self.criteria = criteria
        self.floor = Plane(normal=(0.0, 0.0, 1.0), d=floor_depth)
        self.fusions = {m: Fusion(DEFAULT_ROBOT_ID, params, calib, run_id="eval") for m in
                        ("camera", "camera+2D LiDAR", "3D LiDAR", "camera+3D LiDAR")}
        self.t_base_l2d = np.linalg.inv(calib.T_cam_lidar3d) @ calib.T_cam_lidar2d
        self.tallies = {m: {k: Tally() for k in CATEGORIES} for m in MODALITIES}
        self.doors = DoorTally()
        self.half_fov = calib.hfov() / 2.0
        self.frames = 0

    def _in_region(self, xy: np.ndarray) -> bool:
        return bool(np.hypot(*xy) <= self.criteria.max_range
                    and abs(math.atan2(xy[1], xy[0])) <= self.half_fov)

    def _base(self, xy: np.ndarray) -> np.ndarray:
        return transform(self.t_base_l2d, np.array([[xy[0], xy[1], 0.0]]))[0, :2]

    def _camera_2d(self, fusion: Fusion, beams: Beams, dets: Any, stamp: float) -> list[Prediction]:
        _, ok, found, boxes = fusion.camera_inputs(dets, self.calib)
        items = [(d, b) for d, b in zip(found, boxes, strict=True) if d.role in ROLE_OF.values()]
        if ok:
            items += fusion.floor_detections(stamp, self.calib)
        out = []
        for d, b in items:
            box = (float(b[0]), float(b[1]), float(b[2]), float(b[3]))
            xy = locate_box(beams, box)
            if xy is not None:
                cat = "person" if d.role == "victim" else "obstacle"
                out.append(Prediction(cat, self._base(xy), box))
        return out

    def step(self, frame: Any, clusters: Clusters, dets: Any, floor: Any) -> None:
        c = self.criteria
        stamp = frame.stamp
        beams = prepare(frame.scan, self.calib)
        for f in self.fusions.values():
            f.add_odometry(frame.odom)
            if floor is not None:
                f.add_floor(floor)
        no_clusters = clusters.model_copy(update={"clusters": [], "hazards": [], "ground": self.floor,
                                                  "n_input_points": 0})
        camera = self.fusions["camera"].fuse(no_clusters, dets).objects
        lidar = self.fusions["3D LiDAR"].fuse(clusters, None).objects
        self.fusions["camera+3D LiDAR"].add_points(frame.points)  # the raw scan (frustum search)
        fused = self.fusions["camera+3D LiDAR"].fuse(clusters, dets).objects
        assert camera is not None and lidar is not None and fused is not None
        preds = {
            "camera": predictions(camera.objects),
            "2D LiDAR": [Prediction("obstacle", self._base(xy)) for xy in scan_objects(beams)],
            "camera+2D LiDAR": self._camera_2d(self.fusions["camera+2D LiDAR"], beams, dets, stamp),
            "3D LiDAR": predictions(lidar.objects),
            "camera+3D LiDAR": predictions(fused.objects),
        }
        every = {"person": frame.truth.people, "obstacle": frame.truth.obstacles}
        truth = {k: _counted(v, self.half_fov, c) for k, v in every.items()}
        for m, ps in preds.items():
            for cat in CATEGORIES:
                region = [p for p in ps if p.category == cat and self._in_region(p.xy)]
                score(truth[cat], every[cat], region, self.tallies[m][cat], c)
        self._score_doors(frame, beams)
        self.frames += 1

    def _score_doors(self, frame: Any, beams: Beams) -> None:
        c, t = self.criteria, self.doors
        robot_width = self.params.robot_width or self.calib.robot_width
        gaps = wall_gaps(beams, self.params, robot_width)
        for d in frame.truth.doors:
            if not (d.in_camera_fov and d.image_box is not None and d.visible_share >= c.door_visible
                    and d.distance <= c.door_range and self._see_through(frame, d.id) >= c.door_see_through):
                continue
            o = door_state(beams, d.image_box, "door", self.params, robot_width)
            t.n += 1
            if o is not None and o.state == d.state:
                t.correct += 1
                t.width_errors.append(abs(o.width - d.width))
            else:
                t.wrong.append(f"{frame.seq}:{d.id} {d.state} → {o.state if o else 'none'}")
            if d.state == "OPEN" and d.width >= self.params.gap_min_width:
                t.open_n += 1
                hit = [g for g in gaps
                       if g.bearing_right < d.bearing_left and g.bearing_left > d.bearing_right]
                if hit:
                    t.gaps_found += 1
                    t.gap_width_errors.append(min(abs(g.width - d.width) for g in hit))

    def _see_through(self, frame: Any, door: str) -> float:
        """Share of the doorway's width visible through it from the 2D LiDAR (module docstring)."""
        if door not in self.jambs:
            return 1.0
        a, b = (np.array(j) for j in self.jambs[door])
        x, y, yaw = frame.truth.pose
        c, s = math.cos(yaw), math.sin(yaw)
        eye = np.array([x, y]) + np.array([[c, -s], [s, c]]) @ self.t_base_l2d[:2, 3]
        wall, sight = b - a, (a + b) / 2.0 - eye
        width = float(np.linalg.norm(wall))
        cross = wall[0] * sight[1] - wall[1] * sight[0]
        sin = abs(float(cross)) / (width * float(np.linalg.norm(sight)))
        return (width * sin - self.wall_thickness * math.sqrt(max(0.0, 1.0 - sin * sin))) / width

    def result(self) -> dict[str, Any]:
        return {"frames": self.frames,
                "modalities": {m: {k: v.as_dict(self.criteria.o_share) for k, v in per.items()}
                               for m, per in self.tallies.items()},
                "doors": self.doors.as_dict()}


def perceive(sim: Any, vision: Any, indices: Sequence[int]) -> Iterator[tuple[Any, Clusters, Any]]:
    """The robot's perception on the rendered frames ``indices`` of a
    :class:`services.sim.render.Simulator`, in order: each frame, its LiDAR clusters and
    what ``vision`` (a :class:`services.vision.pipeline.Vision` with the calibration set)
    made of its image, guided by those clusters."""
    from services.lidar.params import LidarParams
    from services.lidar.pipeline import process, to_messages

    lidar_params = LidarParams()
    for i in indices:
        frame = sim.frame(i)
        clusters, _ = to_messages(process(frame.points.points, lidar_params), frame.points.header,
                                  lidar_params)
        vision.clusters.add(clusters)  # what guides the crops
        yield frame, clusters, vision.process(frame.image, i)


def run(name: str, stride: int, max_frames: int | None, params: FusionParams, criteria: Criteria,
        detector: Any, indices: Sequence[int] | None = None,
        vision_params: VisionParams | None = None) -> dict[str, Any]:
    """Render scenario ``name`` and score every ``stride``-th frame (at most ``max_frames``),
    or the frames ``indices``; the vision stage with ``vision_params`` (default: its defaults)."""
    from services.sim.render import Simulator
    from services.sim.scene import scenario
    from services.vision.pipeline import Vision

    scene = scenario(name)
    sim = Simulator(scene)
    calib = sim.calibration()
    vision = Vision(vision_params or VisionParams(), detector)
    vision.calibration = calib
    jambs = {d.id: d.jambs for d in sim.ground_truth().doors}
    runner = ScenarioRun(calib, scene.sensors.lidar3d.height, params, criteria, jambs,
                         scene.site.wall_thickness)
    chosen = list(indices) if indices is not None else list(range(0, sim.n_frames, stride))[:max_frames]
    for frame, clusters, out in perceive(sim, vision, chosen):
        runner.step(frame, clusters, out.detections, out.floor)  # the floor keeps its image-only plane
    return {"variant": scene.variant, "scene": scene.name, **runner.result()}


def table(results: dict[str, dict[str, Any]]) -> str:
    """Paper 000's Table 2 layout: situation × algorithm × modality, O/X with the share."""
    head = f"{'situation':<24}{'algorithm':<24}" + "".join(f"{m:>17}" for m in MODALITIES)
    lines = [head, "-" * len(head)]
    for name, res in results.items():
        first = True
        for cat in CATEGORIES:
            for what in ("detection", "localization"):
                cells = ""
                for m in MODALITIES:
                    d = res["modalities"][m][cat]
                    cells += f"{d[what + '_ok'] + ' ' + format(d[what], '.2f'):>17}"
                label = f"{cat} {what}"
                lines.append(f"{(name if first else ''):<24}{label:<24}{cells}")
                first = False
        n = res["modalities"]["camera"]
        lines.append(f"{'':<24}{'(objects counted)':<24}"
                     f"{'obstacles ' + str(n['obstacle']['n']) + ', persons ' + str(n['person']['n']):>17}")
    return "\n".join(lines)


def summary(results: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The issue's targets: all O for camera + 3D LiDAR; doors state 1.0, width ≤ 0.1 m."""
    all_o = all(res["modalities"]["camera+3D LiDAR"][cat][f"{w}_ok"] == "O"
                for res in results.values() for cat in CATEGORIES for w in ("detection", "localization")
                if res["modalities"]["camera+3D LiDAR"][cat]["n"])
    doors = DoorTally()
    for res in results.values():
        d = res["doors"]
        doors.n += d["n"]
        doors.correct += round((d["state_accuracy"] or 0) * d["n"])
    errors = [res["doors"]["width_error_m"]["max"] for res in results.values()
              if res["doors"]["width_error_m"]["max"] is not None]
    return {"camera+3D LiDAR all O": all_o,
            "door_state_accuracy": round(doors.correct / doors.n, 4) if doors.n else None,
            "door_width_error_max_m": max(errors) if errors else None}


def main(argv: list[str] | None = None) -> int:
    """``sarbot eval scenarios [--json] [--stride N] [--frames N] [--only NAME ...]``."""
    from services.sim.scene import SCENARIOS
    from services.vision.models import ModelError
    from services.vision.persons import build

    parser = argparse.ArgumentParser(prog="sarbot eval scenarios", description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--stride", type=int, default=4, help="score every N-th frame (default 4)")
    parser.add_argument("--frames", type=int, default=None, help="at most N frames per scenario")
    parser.add_argument("--only", nargs="*", default=None, choices=list(SCENARIOS), help="these scenarios")
    parser.add_argument("--no-crops", action="store_true",
                        help="no LiDAR-guided crops (services/vision/crops.py)")
    parser.add_argument("--frustum", action="store_true",
                        help="search camera persons no cluster explains in the raw scan "
                             "(services/fusion/frustum.py; with frustum_rematch)")
    args = parser.parse_args(argv)
    if args.stride < 1:
        parser.error("--stride must be ≥ 1")
    vparams = VisionParams(crops=not args.no_crops)
    try:
        detector = build(vparams)
    except ModelError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    crit = Criteria()
    params = FusionParams(frustum_search=args.frustum, frustum_rematch=args.frustum)
    results = {name: run(name, args.stride, args.frames, params, crit, detector, vision_params=vparams)
               for name in track(list(args.only or SCENARIOS), "sarbot eval scenarios: scenarios")}
    out = {"scenarios": results, "targets": summary(results),
           "criteria": {k: v for k, v in vars(crit).items() if not math.isnan(v)}}
    if args.json:
        print(json.dumps(out))
        return 0
    print(table(results))
    for name, res in results.items():
        d = res["doors"]
        print(f"doors {name}: n={d['n']} state accuracy={d['state_accuracy']} "
              f"width error median/max={d['width_error_m']['median']}/{d['width_error_m']['max']} m; "
              f"open doors found as wall gaps {d['gaps_found']}/{d['open_doors']}")
    print("targets:", json.dumps(out["targets"]))
    return 0
