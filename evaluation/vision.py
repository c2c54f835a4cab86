"""``sarbot eval vision DIR``: detector precision and recall on a KITTI object folder.

KITTI 2D boxes are matched at IoU ≥ 0.5, one detection per labelled object, best score
first. Counted objects are those of at least ``min_height`` pixels with occlusion ≤ 1;
Cyclists count as persons. A detection that instead overlaps an object left out of the
count (too small, too occluded, a Van/Truck/Person_sitting/Misc, or a DontCare region) is
neither a true nor a false positive, and so is a detection lower than ``min_height``.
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

from common.datasets import DatasetError
from common.datasets.kitti import KittiLabel, iter_object_frames
from common.geometry import iou_matrix
from common.messages import Detection
from common.progress import track
from evaluation.kitti import GT_TYPES, coverage_matrix, split_labels

#: Evaluated class → COCO labels that detect it.
DETECTED_BY = {"Pedestrian": ("person",), "Car": ("car", "truck", "bus")}
#: Detector settings for KITTI's wide 1242×375 frames: 250 px tiles (each enlarged to the
#: 416 px input, so a 25 px car becomes 42 px) on top of the whole-frame pass, and a higher
#: threshold for vehicles than for persons (a missed person costs more than a false one).
EVAL_SETTINGS: dict[str, Any] = {
    "tile_size": 250,
    "score_threshold": 0.25,
    "class_thresholds": {"car": 0.35, "truck": 0.35, "bus": 0.35},
}


@dataclass
class ClassScore:
    """Counts for one evaluated class over a data set."""

    n: int = 0
    tp: int = 0
    fp: int = 0
    ignored: int = 0
    missed: list[str] = field(default_factory=list)

    @property
    def precision(self) -> float:
        return self.tp / (self.tp + self.fp) if self.tp + self.fp else 1.0

    @property
    def recall(self) -> float:
        return self.tp / self.n if self.n else 1.0


def score_frame(
    detections: Sequence[Detection], labels: Sequence[KittiLabel], score: ClassScore, cls: str,
    frame: str = "", iou: float = 0.5, min_height: float = 25.0, max_occlusion: int = 1,
) -> None:
    """Add one frame's matches for class ``cls`` to ``score``."""
    gt, ignore = split_labels(labels, cls, min_height, max_occlusion)
    dets = sorted((d for d in detections if d.label in DETECTED_BY[cls]), key=lambda d: -d.score)
    boxes = np.array([d.box for d in dets], dtype=np.float64).reshape(-1, 4)
    ious = iou_matrix(boxes, gt)
    ignore_iou = iou_matrix(boxes, ignore)
    ignore_cover = coverage_matrix(boxes, ignore)
    matched = np.zeros(len(gt), dtype=bool)
    for k, box in enumerate(boxes):
        cand = np.where(~matched & (ious[k] >= iou))[0]
        if len(cand):
            matched[cand[np.argmax(ious[k, cand])]] = True
            score.tp += 1
        elif (box[3] - box[1] < min_height or (ignore_iou[k] >= iou).any()
              or (ignore_cover[k] >= 0.5).any()):
            score.ignored += 1
        else:
            score.fp += 1
    score.n += len(gt)
    score.missed += [f"{frame}:{tuple(round(v) for v in gt[j])}" for j in np.where(~matched)[0]]


def evaluate(
    frames: Iterable[tuple[str, np.ndarray, Sequence[KittiLabel]]],
    detect: object, iou: float = 0.5, min_height: float = 25.0, max_occlusion: int = 1,
) -> dict[str, ClassScore]:
    """Score ``detect(image) -> list[Detection]`` over (name, BGR image, labels) frames."""
    scores = {cls: ClassScore() for cls in GT_TYPES}
    assert callable(detect)
    for name, image, labels in frames:
        detections = detect(image)
        for cls, score in scores.items():
            score_frame(detections, labels, score, cls, name, iou, min_height, max_occlusion)
    return scores


def kitti_frames(root: Path) -> Iterable[tuple[str, np.ndarray, Sequence[KittiLabel]]]:
    """(name, image, labels) of every labelled frame of a KITTI object folder."""
    for frame in track(list(iter_object_frames(root)), "sarbot eval vision: frames"):
        if frame.label_path is not None:
            yield frame.name, frame.image(), frame.labels()


def main(argv: list[str] | None = None) -> int:
    """``sarbot eval vision DIR [--json]``."""
    from services.vision.detector import Detector, DetectorConfig
    from services.vision.models import ModelError, model_path

    parser = argparse.ArgumentParser(prog="sarbot eval vision", description=__doc__.splitlines()[0])
    parser.add_argument("dir", type=Path, help="KITTI object folder (with image_2/, label_2/)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--model", type=Path, default=None, help="ONNX model (default: installed)")
    parser.add_argument("--no-tiles", action="store_true", help="whole-image pass only")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    try:
        config = DetectorConfig(threads=args.threads, **EVAL_SETTINGS)
        if args.no_tiles:
            config.tile_aspect = None
        detector = Detector(args.model or model_path(), config)
        scores = evaluate(kitti_frames(args.dir), detector.detect)
    except (ModelError, DatasetError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    result = {"classes": {
        cls: {"n": s.n, "tp": s.tp, "fp": s.fp, "ignored": s.ignored,
              "precision": round(s.precision, 4), "recall": round(s.recall, 4)}
        for cls, s in scores.items()
    }}
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"{'class':<12}{'n':>4}{'TP':>5}{'FP':>5}{'precision':>11}{'recall':>8}")
    for cls, s in scores.items():
        print(f"{cls:<12}{s.n:>4}{s.tp:>5}{s.fp:>5}{s.precision:>11.3f}{s.recall:>8.3f}")
        if s.missed:
            print(f"  missed: {', '.join(s.missed)}")
    return 0

