"""``sarbot eval fusion DIR`` and ``sarbot eval scenarios``: paper 000's tables, measured.

**KITTI** (``main``). Every frame of a KITTI object folder goes through the real stages in
process: the LiDAR pipeline (:func:`services.lidar.pipeline.process`), the vision detector
with the vision service's settings, and :class:`services.fusion.core.Fusion`. Counted are
the labelled Car, Pedestrian and Cyclist objects whose box centre is within 30 m (bird's
eye), projects into the image, and whose 3D box holds at least 20 LiDAR points. For each
modality an object counts as found when a prediction of its class lies within 1.0 m of
its box centre (bird's eye; one prediction per object, Hungarian on distance):

- ``camera``: detections only; each placed where the bottom centre of its box meets the
  ground (KITTI's road plane, ``planes/``, through the calibration; the LiDAR's ground
  plane for a folder without ``planes/``), pushed back by the class's typical half depth;
- ``lidar``: clusters only; the class from the cluster's shape (:mod:`services.fusion.shapes`);
- ``camera+lidar``: the fused objects (matched clusters labelled by the camera; the rest as
  the fusion publishes them: LiDAR-only clusters by shape, camera-only boxes on the ground).

COCO labels map to KITTI classes as person → Pedestrian (Cyclist when a bicycle or
motorbike box overlaps it), car/truck/bus → Car, bicycle/motorbike → Cyclist.
``median_error_m`` is over the objects with a prediction of their class within 3 m.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from common.datasets import DatasetError
from common.datasets.kitti import (
    EVAL_CLASSES,
    KittiObjectFrame,
    iter_object_frames,
    plane_in_velo,
)
from common.geometry import iou_matrix
from common.messages import (
    DEFAULT_ROBOT_ID,
    Calibration,
    Clusters,
    Detection,
    Detections,
    FusedObject,
    FusedObjects,
    Header,
    Plane,
)
from common.progress import track
from evaluation.kitti import Target, targets
from services.fusion.core import Fusion
from services.fusion.params import FusionParams

CLASSES = EVAL_CLASSES
MODALITIES = ("camera", "lidar", "camera+lidar")
COCO_TO_KITTI = {"person": "Pedestrian", "car": "Car", "truck": "Car", "bus": "Car",
                 "bicycle": "Cyclist", "motorbike": "Cyclist", "motorcycle": "Cyclist"}
SHAPE_TO_KITTI = {"person": "Pedestrian", "person_lying": "Pedestrian", "vehicle": "Car",
                  "cyclist": "Cyclist"}
RIDDEN = ("bicycle", "motorbike", "motorcycle")


@dataclass(frozen=True)
class Criteria:
    max_range: float = 30.0
    min_points: int = 20
    hit_distance: float = 1.0
    error_gate: float = 3.0


@dataclass(frozen=True)
class Prediction:
    cls: str
    xy: np.ndarray
    source: str  # which sensors: "camera", "lidar3d", "camera+lidar3d"


def kitti_class(obj: FusedObject, ridden: np.ndarray) -> str | None:
    """The KITTI class of a fused object; ``ridden`` holds the frame's bicycle/motorbike boxes."""
    if "camera" in obj.sources:
        cls = COCO_TO_KITTI.get(obj.label)
        if cls == "Pedestrian" and obj.image_box is not None and len(ridden) and \
                iou_matrix(np.array([obj.image_box]), ridden).max() > 0.1:
            return "Cyclist"
        return cls
    return SHAPE_TO_KITTI.get(obj.label)


def predictions(objects: Sequence[FusedObject], detections: Sequence[Detection]) -> list[Prediction]:
    ridden = np.array([d.box for d in detections if d.label in RIDDEN]).reshape(-1, 4)
    out = []
    for o in objects:
        cls = kitti_class(o, ridden)
        if cls is not None:
            src = "+".join(s for s in o.sources if s != "lidar2d")
            out.append(Prediction(cls, np.array(o.position_base[:2]), src))
    return out


@dataclass
class ClassScore:
    n: int = 0
    hits: int = 0
    errors: list[float] = field(default_factory=list)
    by_source: dict[str, int] = field(default_factory=dict)
    missed: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {
            "n": self.n, "hits": self.hits,
            "accuracy": round(self.hits / self.n, 4) if self.n else None,
            "median_error_m": round(float(np.median(self.errors)), 3) if self.errors else None,
            "hits_by_source": dict(sorted(self.by_source.items())),
        }


def score(found: Sequence[Target], preds: Sequence[Prediction], scores: dict[str, ClassScore],
          criteria: Criteria) -> None:
    """Add one frame's objects to the per-class scores."""
    for cls in CLASSES:
        tg = [t for t in found if t.cls == cls]
        pr = [p for p in preds if p.cls == cls]
        s = scores[cls]
        s.n += len(tg)
        if not tg:
            continue
        hit = np.zeros(len(tg), dtype=bool)
        if pr:
            dist = np.linalg.norm(np.array([t.xy for t in tg])[:, None] - np.array([p.xy for p in pr])[None],
                                  axis=2)
            rows, cols = linear_sum_assignment(np.where(dist <= criteria.error_gate, dist, 1e6))
            for r, c in zip(rows, cols, strict=True):
                if dist[r, c] <= criteria.error_gate:
                    s.errors.append(float(dist[r, c]))
                if dist[r, c] <= criteria.hit_distance:
                    hit[r] = True
                    s.hits += 1
                    s.by_source[pr[c].source] = s.by_source.get(pr[c].source, 0) + 1
        s.missed += [f"{t.frame}:{t.cls}@({t.xy[0]:.1f},{t.xy[1]:.1f})" for t, h in zip(tg, hit, strict=True)
                     if not h]


def _camera_ground(frame: KittiObjectFrame, calib: Calibration, lidar: Plane | None) -> Plane | None:
    """The road plane of ``planes/`` in the LiDAR frame; the LiDAR's own where there is none."""
    plane = frame.plane()
    if plane is None:
        return lidar
    pv = plane_in_velo(plane, calib.T_cam_lidar3d)
    return Plane(normal=(float(pv[0]), float(pv[1]), float(pv[2])), d=float(pv[3]))


@dataclass
class FrameInputs:
    """One KITTI frame's stage outputs, computed once for all modalities."""

    frame: KittiObjectFrame
    calib: Calibration
    clusters: Clusters
    detections: Detections
    targets: list[Target]


def frame_inputs(root: Path, detect: Any, criteria: Criteria) -> Iterable[FrameInputs]:
    """Run the LiDAR pipeline and the detector on each labelled frame."""
    from services.lidar.params import LidarParams
    from services.lidar.pipeline import process, to_messages
    from services.vision.quality import assess

    lidar_params = LidarParams()
    for seq, frame in enumerate(track(list(iter_object_frames(root)), "sarbot eval fusion: frames")):
        if frame.label_path is None:
            continue
        calib = frame.calibration()
        points = frame.points()
        header = Header(stamp=float(seq), frame_id="velodyne", seq=seq)
        clusters, _ = to_messages(process(points, lidar_params), header, lidar_params)
        image = frame.image()
        h, w = image.shape[:2]
        dets = Detections(header=header, image_width=w, image_height=h, detections=detect(image),
                          quality=assess(image))
        yield FrameInputs(frame, calib, clusters, dets,
                          targets(frame, points, calib, max_range=criteria.max_range,
                                  min_points=criteria.min_points))


def evaluate(inputs: Iterable[FrameInputs], params: FusionParams | None = None,
             criteria: Criteria | None = None) -> dict[str, dict[str, ClassScore]]:
    """Scores per modality and class over the frames."""
    crit = criteria or Criteria()
    scores = {m: {c: ClassScore() for c in CLASSES} for m in MODALITIES}
    for fi in inputs:
        ground = _camera_ground(fi.frame, fi.calib, fi.clusters.ground)
        empty = fi.clusters.model_copy(update={"clusters": [], "hazards": [], "ground": ground,
                                               "n_input_points": 0})
        runs = {
            "camera": (empty, fi.detections),
            "lidar": (fi.clusters.model_copy(update={"hazards": []}), None),
            "camera+lidar": (fi.clusters.model_copy(update={"hazards": []}), fi.detections),
        }
        for modality, (clusters, dets) in runs.items():
            fusion = Fusion(DEFAULT_ROBOT_ID, params, fi.calib)
            result = fusion.fuse(clusters, dets)
            assert result.objects is not None
            preds = predictions(result.objects.objects, fi.detections.detections)
            score(fi.targets, preds, scores[modality], crit)
    return scores


def live_scores(root: Path, published: Iterable[tuple[int, FusedObjects, Sequence[Detection]]],
                criteria: Criteria | None = None) -> dict[str, ClassScore]:
    """camera+lidar scores of what a live pipeline published while replaying ``root``.

    Each item is (the number of LiDAR points of the scan it was fused from, the
    FusedObjects, the frame's detections or none): KITTI scans differ in point count, which
    names the frame without trusting stamps. Scored as :func:`evaluate` scores its
    ``camera+lidar`` run, so the two are comparable (``bench/pipeline.py``: live = offline).
    """
    crit = criteria or Criteria()
    frames: dict[int, list[Target]] = {}
    for frame in iter_object_frames(root):
        if frame.label_path is not None:
            points = frame.points()
            frames[len(points)] = targets(frame, points, frame.calibration(),
                                          max_range=crit.max_range, min_points=crit.min_points)
    scores = {c: ClassScore() for c in CLASSES}
    for n_points, fused, dets in published:
        if n_points in frames:
            score(frames[n_points], predictions(fused.objects, dets), scores, crit)
    return scores


def overall(per_class: dict[str, ClassScore]) -> ClassScore:
    total = ClassScore()
    for s in per_class.values():
        total.n += s.n
        total.hits += s.hits
        total.errors += s.errors
        for k, v in s.by_source.items():
            total.by_source[k] = total.by_source.get(k, 0) + v
        total.missed += s.missed
    return total


def report(scores: dict[str, dict[str, ClassScore]]) -> dict[str, Any]:
    return {"modalities": {
        m: {**{c: s.as_dict() for c, s in per.items()}, "overall": overall(per).as_dict()}
        for m, per in scores.items()
    }}


def main(argv: list[str] | None = None) -> int:
    """``sarbot eval fusion DIR [--json]``."""
    from services.vision.detector import Detector
    from services.vision.models import ModelError, model_path
    from services.vision.params import VisionParams

    parser = argparse.ArgumentParser(prog="sarbot eval fusion", description=__doc__.splitlines()[0])
    parser.add_argument("dir", type=Path, help="KITTI object folder (velodyne/, image_2/, calib/, label_2/)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--model", type=Path, default=None, help="ONNX model (default: installed)")
    parser.add_argument("--threads", type=int, default=2, help="onnxruntime threads")
    args = parser.parse_args(argv)
    crit = Criteria()
    try:
        detector = Detector(args.model or model_path(), VisionParams(threads=args.threads).detector_config())
        scores = evaluate(frame_inputs(args.dir, detector.detect, crit), criteria=crit)
    except (ModelError, DatasetError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    result = report(scores)
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"objects within {crit.max_range:.0f} m, in view, ≥ {crit.min_points} points; "
          f"found = right class within {crit.hit_distance} m")
    print(f"{'modality':<14}{'class':<12}{'n':>4}{'found':>7}{'accuracy':>10}{'median m':>10}")
    for m, per in scores.items():
        for cls, s in [*per.items(), ("overall", overall(per))]:
            d = s.as_dict()
            acc = "-" if d["accuracy"] is None else f"{d['accuracy']:.3f}"
            err = "-" if d["median_error_m"] is None else f"{d['median_error_m']:.2f}"
            print(f"{m:<14}{cls:<12}{s.n:>4}{s.hits:>7}{acc:>10}{err:>10}")
        missed = overall(per).missed
        if missed:
            print(f"  {m} missed: {', '.join(missed)}")
    return 0
