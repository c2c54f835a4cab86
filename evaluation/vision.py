"""``sarbot eval vision DIR``: detector precision and recall on a KITTI object folder.

KITTI 2D boxes are matched at IoU ≥ 0.5, one detection per labelled object, best score
first. Counted objects are those of at least ``min_height`` pixels with occlusion ≤ 1;
Cyclists count as Pedestrian, and the ``persons`` group counts Pedestrian, Cyclist and
Person_sitting (to a rescuer all are people). ``median_error_m`` is how far from the
label's box centre a hit lands when placed on the ground from its box's bottom centre, as
the fusion places camera-only objects (:func:`ground_error`). Several folders are each
reported and pooled; ``--explain`` lists each missed object with the best box on it and
each false detection with what it overlaps. A detection that instead overlaps an object left out of the
count (too small, too occluded, a Van/Truck/Person_sitting/Misc, or a DontCare region) is
neither a true nor a false positive, and so is a detection lower than ``min_height``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from common.datasets import DatasetError
from common.datasets.kitti import KittiLabel, iter_object_frames
from common.geometry import iou_matrix
from common.messages import Calibration, Clusters, Detection
from common.progress import track
from evaluation.kitti import GT_TYPES, counts, coverage_matrix, split_labels
from evaluation.score3d import folders_json, short
from services.fusion.params import FusionParams

#: Evaluated class → COCO labels that detect it.
DETECTED_BY = {"Pedestrian": ("person",), "Car": ("car", "truck", "bus"), "persons": ("person",)}
#: Detector settings for KITTI's wide 1242×375 frames, over the service's own: 250 px tiles
#: (each enlarged to the 416 px input, so a 25 px car becomes 42 px) on top of the
#: whole-frame pass, and a higher threshold for vehicles than for persons (a missed person
#: costs more than a false one).
EVAL_SETTINGS: dict[str, Any] = {
    "tile_size": 250,
    "score_threshold": 0.25,
    "class_thresholds": {"car": 0.35, "truck": 0.35, "bus": 0.35},
}


@dataclass
class ClassScore:
    """Counts for one evaluated class over a data set; ``missed`` and ``false`` are the
    ``--explain`` lines, ``errors`` the ground-placement errors of the hits (m)."""

    n: int = 0
    hits: int = 0
    fp: int = 0
    ignored: int = 0
    errors: list[float] = field(default_factory=list)
    missed: list[str] = field(default_factory=list)
    false: list[str] = field(default_factory=list)

    @property
    def precision(self) -> float:
        return self.hits / (self.hits + self.fp) if self.hits + self.fp else 1.0

    @property
    def accuracy(self) -> float:
        return self.hits / self.n if self.n else 1.0

    def add(self, other: ClassScore) -> None:
        """Pool ``other`` into this score."""
        self.n += other.n
        self.hits += other.hits
        self.fp += other.fp
        self.ignored += other.ignored
        self.errors += other.errors
        self.missed += other.missed
        self.false += other.false

    def as_dict(self, explain: bool = False) -> dict[str, Any]:
        out: dict[str, Any] = {
            "n": self.n, "hits": self.hits, "accuracy": round(self.accuracy, 4),
            "precision": round(self.precision, 4), "fp": self.fp, "ignored": self.ignored,
            "median_error_m": round(float(np.median(self.errors)), 3) if self.errors else None,
        }
        if explain:
            out |= {"missed": list(self.missed), "false": list(self.false)}
        return out


def ground_error(box: np.ndarray, lab: KittiLabel, P: np.ndarray, half_depth: float) -> float | None:
    """Bird's-eye distance (m) from where the box's bottom centre meets the label's ground
    (the horizontal plane through the label's foot, camera frame), pushed back by the class's
    typical half depth as the fusion places camera-only objects, to the label's box centre.
    None when the ray does not reach that plane ahead of the camera."""
    u, v = (box[0] + box[2]) / 2.0, box[3]
    y0 = lab.location[1]
    # (P0 − u·P2)·[x, y0, z, 1] = 0 and (P1 − v·P2)·[x, y0, z, 1] = 0: two equations in x, z
    a = np.array([P[0] - u * P[2], P[1] - v * P[2]])
    m = a[:, [0, 2]]
    rhs = -(a[:, 1] * y0 + a[:, 3])
    if abs(np.linalg.det(m)) < 1e-9:
        return None
    x, z = np.linalg.solve(m, rhs)
    if z <= 0:
        return None
    ahead = np.array([x, z]) / math.hypot(x, z)
    placed = np.array([x, z]) + half_depth * ahead
    return float(math.hypot(placed[0] - lab.location[0], placed[1] - lab.location[2]))


def _overlap_text(box: np.ndarray, labels: Sequence[KittiLabel]) -> str:
    """What a false detection overlaps most, among all labels."""
    if not labels:
        return "no label overlaps it"
    ious = iou_matrix(box[None], np.array([lab.bbox for lab in labels]))[0]
    k = int(np.argmax(ious))
    return f"overlaps {labels[k].type} at IoU {ious[k]:.2f}" if ious[k] > 0 else "no label overlaps it"


def _missed_text(box: np.ndarray, dets: Sequence[Detection]) -> str:
    """Why a counted object was missed: the best box on it, of any class."""
    if not dets:
        return "no detection in the frame"
    ious = iou_matrix(box[None], np.array([d.box for d in dets]))[0]
    k = int(np.argmax(ious))
    if ious[k] <= 0:
        return "no box overlaps it"
    return f"best box '{dets[k].label}' {dets[k].score:.2f} at IoU {ious[k]:.2f}"


def score_frame(
    detections: Sequence[Detection], labels: Sequence[KittiLabel], score: ClassScore, cls: str,
    frame: str = "", iou: float = 0.5, min_height: float = 25.0, max_occlusion: int = 1,
    P: np.ndarray | None = None, explain: bool = False,
) -> None:
    """Add one frame's matches for class ``cls`` to ``score``; with the projection ``P`` the
    hits' ground-placement errors (:func:`ground_error`)."""
    gt, ignore = split_labels(labels, cls, min_height, max_occlusion)
    counted = [lab for lab in labels if counts(lab, cls, min_height, max_occlusion)]
    dets = sorted((d for d in detections if d.label in DETECTED_BY[cls]), key=lambda d: -d.score)
    boxes = np.array([d.box for d in dets], dtype=np.float64).reshape(-1, 4)
    ious = iou_matrix(boxes, gt)
    ignore_iou = iou_matrix(boxes, ignore)
    ignore_cover = coverage_matrix(boxes, ignore)
    fparams = FusionParams()
    matched = np.zeros(len(gt), dtype=bool)
    for k, box in enumerate(boxes):
        cand = np.where(~matched & (ious[k] >= iou))[0]
        if len(cand):
            j = cand[np.argmax(ious[k, cand])]
            matched[j] = True
            score.hits += 1
            if P is not None:
                half = fparams.camera_half_depth.get(dets[k].label, fparams.camera_default_half_depth)
                err = ground_error(box, counted[j], P, half)
                if err is not None:
                    score.errors.append(err)
        elif (box[3] - box[1] < min_height or (ignore_iou[k] >= iou).any()
              or (ignore_cover[k] >= 0.5).any()):
            score.ignored += 1
        else:
            score.fp += 1
            if explain:
                score.false.append(f"{frame}:'{dets[k].label}' {dets[k].score:.2f} "
                                   f"{tuple(round(v) for v in box)}: {_overlap_text(box, labels)}")
    score.n += len(gt)
    for j in np.where(~matched)[0]:
        line = f"{frame}:{tuple(round(v) for v in gt[j])}"
        score.missed.append(f"{line}: {_missed_text(gt[j], detections)}" if explain else line)


def evaluate(
    frames: Iterable[tuple[Any, ...]],
    detect: object, iou: float = 0.5, min_height: float = 25.0, max_occlusion: int = 1,
    explain: bool = False,
) -> dict[str, ClassScore]:
    """Score ``detect(image, *more) -> list[Detection]`` over (name, BGR image, labels, P,
    *more) frames (``more``: what guides the detector, :func:`kitti_frames`)."""
    scores = {cls: ClassScore() for cls in GT_TYPES}
    assert callable(detect)
    for name, image, labels, P, *more in frames:
        detections = detect(image, *more)
        for cls, score in scores.items():
            score_frame(detections, labels, score, cls, name, iou, min_height, max_occlusion, P,
                        explain)
    return scores


def kitti_frames(root: Path, lidar: bool = False) -> Iterable[tuple[Any, ...]]:
    """(name, image, labels, camera projection P) of every labelled frame of a KITTI object
    folder; with ``lidar`` also the frame's Clusters (the LiDAR pipeline on its scan) and its
    Calibration, which guide the crops."""
    from common.messages import Header
    from services.lidar.params import LidarParams
    from services.lidar.pipeline import process, to_messages

    lidar_params = LidarParams()
    for seq, frame in enumerate(track(list(iter_object_frames(root)), "sarbot eval vision: frames")):
        if frame.label_path is None:
            continue
        calib = frame.calibration()
        if not lidar:
            yield frame.name, frame.image(), frame.labels(), calib.P
            continue
        header = Header(stamp=float(seq), frame_id="velodyne", seq=seq)
        clusters, _ = to_messages(process(frame.points(), lidar_params), header, lidar_params)
        yield frame.name, frame.image(), frame.labels(), calib.P, clusters, calib


def main(argv: list[str] | None = None) -> int:
    """``sarbot eval vision DIR... [--json] [--explain]``."""
    from services.vision.models import ModelError
    from services.vision.params import VisionParams
    from services.vision.persons import build
    from services.vision.pipeline import guided_crops

    parser = argparse.ArgumentParser(prog="sarbot eval vision", description=__doc__.splitlines()[0])
    parser.add_argument("dirs", type=Path, nargs="+", help="KITTI object folders (with image_2/, label_2/)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--explain", action="store_true",
                        help="list every missed object and every false detection with the reason")
    parser.add_argument("--model", type=Path, default=None, help="ONNX model (default: installed)")
    parser.add_argument("--no-tiles", action="store_true", help="whole-image pass only (COCO model)")
    parser.add_argument("--person-model", action="store_true",
                        help="persons from the person model (services/vision/persons.py)")
    parser.add_argument("--no-crops", action="store_true",
                        help="no LiDAR-guided crops (services/vision/crops.py)")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    per_folder: dict[str, dict[str, ClassScore]] = {}
    try:
        params = VisionParams(threads=args.threads, person_model=args.person_model,
                              crops=not args.no_crops)
        config = replace(params.detector_config(), **EVAL_SETTINGS)  # the service's, tiles aside
        if args.no_tiles:
            config.tile_aspect = None
        detector = build(params, args.model, coco_config=config)

        def detect(image: np.ndarray, clusters: Clusters | None = None,
                   calib: Calibration | None = None) -> list[Detection]:
            return guided_crops(detector, params, image, detector.detect(image), clusters, calib).detections

        for d in args.dirs:
            per_folder[str(d)] = evaluate(kitti_frames(d, lidar=params.crops), detect,
                                          explain=args.explain)
    except (ModelError, DatasetError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    if len(per_folder) > 1:
        total = {cls: ClassScore() for cls in GT_TYPES}
        for scores in list(per_folder.values()):
            for cls, s in scores.items():
                total[cls].add(s)
        per_folder["pooled"] = total
    if args.json:
        print(json.dumps(folders_json({
            k: {"classes": {c: s.as_dict(args.explain) for c, s in v.items()}}
            for k, v in per_folder.items()})))
        return 0
    print(f"{'folder':<16}{'class':<12}{'n':>4}{'hits':>6}{'fp':>5}{'precision':>11}{'recall':>8}"
          f"{'median m':>10}")
    for name, scores in per_folder.items():
        for cls, s in scores.items():
            err = "-" if not s.errors else f"{np.median(s.errors):.2f}"
            print(f"{short(name):<16}{cls:<12}{s.n:>4}{s.hits:>6}{s.fp:>5}{s.precision:>11.3f}"
                  f"{s.accuracy:>8.3f}{err:>10}")
    for cls, s in next(reversed(per_folder.values())).items():
        if s.missed:
            print(f"{cls} missed: " + ("\n  " if args.explain else "") +
                  ("\n  " if args.explain else ", ").join(s.missed))
        if args.explain and s.false:
            print(f"{cls} false:\n  " + "\n  ".join(s.false))
    return 0
