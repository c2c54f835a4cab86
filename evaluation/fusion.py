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
- ``lidar``: clusters only; the class from the cluster's shape (:mod:`services.fusion.shapes`),
  a person's only where the fusion reports it as a possible victim (what the center is told);
- ``camera+lidar``: the fused objects (matched clusters labelled by the camera; the rest as
  the fusion publishes them: LiDAR-only clusters by shape, camera-only boxes on the ground).

COCO labels map to KITTI classes as person → Pedestrian (Cyclist when a bicycle or
motorbike box overlaps it), car/truck/bus → Car; a bicycle or motorbike alone is no class
(a parked bicycle is no person).
``median_error_m`` is over the objects with a prediction of their class within 3 m.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from common.datasets import DatasetError
from common.datasets.kitti import KittiObjectFrame, iter_object_frames, plane_in_velo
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
from evaluation.kitti import Target
from evaluation.lidar import frame_truth, why_lost
from evaluation.score3d import (
    GROUPS,
    HEADER,
    PERSON_CLASSES,
    SHAPE_TO_KITTI,
    ClassScore,
    Criteria,
    FrameTruth,
    Prediction,
    folders_json,
    new_scores,
    overall,
    pooled,
    render,
    score_frame,
    short,
    what_was,
)
from services.fusion.core import Fusion
from services.fusion.params import FusionParams
from services.lidar.pipeline import LidarResult
from services.vision.params import VisionParams

MODALITIES = ("camera", "lidar", "camera+lidar")
#: A bicycle or motorbike box alone is a vehicle without its rider, no person: the person box
#: on it is the Cyclist (``kitti_class``).
COCO_TO_KITTI = {"person": "Pedestrian", "car": "Car", "truck": "Car", "bus": "Car"}
RIDDEN = ("bicycle", "motorbike", "motorcycle")
#: A camera box on a labelled object's box at this IoU saw it (KITTI's 2D criterion).
SEEN_IOU = 0.5


def kitti_class(obj: FusedObject, ridden: np.ndarray) -> str | None:
    """The KITTI class of a fused object, by its camera label or else by its shape label (a
    vehicle shape can overrule a weak camera label); ``ridden`` holds the frame's
    bicycle/motorbike boxes."""
    if "camera" in obj.sources and (obj.label in COCO_TO_KITTI or obj.label not in SHAPE_TO_KITTI):
        cls = COCO_TO_KITTI.get(obj.label)
        if cls == "Pedestrian" and obj.image_box is not None and len(ridden) and \
                iou_matrix(np.array([obj.image_box]), ridden).max() > 0.1:
            return "Cyclist"
        return cls
    cls = SHAPE_TO_KITTI.get(obj.label)
    if cls in PERSON_CLASSES and obj.role != "victim":
        return None  # a person-sized shape the fusion does not report as a person
    return cls


def predictions(objects: Sequence[FusedObject], detections: Sequence[Detection]) -> list[Prediction]:
    ridden = np.array([d.box for d in detections if d.label in RIDDEN]).reshape(-1, 4)
    out = []
    for o in objects:
        cls = kitti_class(o, ridden)
        if cls is not None:
            src = "+".join(s for s in o.sources if s != "lidar2d")
            l, w, h = o.box_size
            what = f"'{o.label}' ({o.confidence:.2f})" + (
                f", box {l:.1f}×{w:.1f}×{h:.1f} m" if "lidar3d" in o.sources else "")
            out.append(Prediction(cls, np.array(o.position_base), src, what))
    return out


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
    truth: FrameTruth
    points: np.ndarray
    lidar: LidarResult

    @property
    def targets(self) -> list[Target]:
        return self.truth.targets


def frame_inputs(root: Path, detect: Any, criteria: Criteria,
                 explain: bool = False, vision: VisionParams | None = None) -> Iterable[FrameInputs]:
    """Run the LiDAR pipeline and the detector on each labelled frame. ``detect`` is a
    :class:`services.vision.persons.Detectors` (its LiDAR-guided crops run as the vision
    service runs them, :func:`services.vision.pipeline.guided_crops`, with ``vision``'s
    parameters) or a plain ``detect(image)``."""
    from services.lidar.params import LidarParams
    from services.lidar.pipeline import process, to_messages
    from services.vision.persons import Detectors
    from services.vision.pipeline import Crops, guided_crops
    from services.vision.quality import assess

    lidar_params = LidarParams()
    for seq, frame in enumerate(track(list(iter_object_frames(root)), "sarbot eval fusion: frames")):
        if frame.label_path is None:
            continue
        points = frame.points()
        header = Header(stamp=float(seq), frame_id="velodyne", seq=seq)
        result = process(points, lidar_params, trace=explain)
        clusters, _ = to_messages(result, header, lidar_params)
        image = frame.image()
        h, w = image.shape[:2]
        truth = frame_truth(frame, points, criteria)
        if isinstance(detect, Detectors):
            crops = guided_crops(detect, vision or VisionParams(), image, detect.detect(image),
                                 clusters, truth.calib)
        else:
            crops = Crops(detect(image), [], [])
        dets = Detections(header=header, image_width=w, image_height=h, detections=crops.detections,
                          quality=assess(image), crops=crops.windows, looks=crops.looks)
        yield FrameInputs(frame, truth.calib, clusters, dets, truth, points, result)


def camera_saw(target: Target, detections: Sequence[Detection]) -> tuple[str, bool]:
    """What the camera's boxes say of ``target`` (its label's 2D box): a sentence, and whether
    a box of its class covers it at :data:`SEEN_IOU`."""
    if not detections:
        return "camera missed it (no boxes)", False
    ious = iou_matrix(np.array([target.label.bbox]), np.array([d.box for d in detections]))[0]
    k = int(np.argmax(ious))
    d = detections[k]
    right = COCO_TO_KITTI.get(d.label) in (("Pedestrian", "Cyclist") if target.cls != "Car" else ("Car",))
    if ious[k] >= SEEN_IOU and right:
        return f"camera saw it: '{d.label}' {d.score:.2f} at IoU {ious[k]:.2f}", True
    if ious[k] <= 0:
        return "camera missed it (no box overlaps it)", False
    return f"camera missed it (best box '{d.label}' {d.score:.2f} at IoU {ious[k]:.2f})", False


def why_missed(fi: FrameInputs, modality: str, preds: Sequence[Prediction], criteria: Criteria,
               target: Target) -> str:
    """Why ``modality`` has no right-class prediction at ``target``: the LiDAR's side (what
    became of its points), the camera's (its boxes), the nearest prediction; and
    ``association failed`` when both sensors had it and the fusion still missed it."""
    parts = []
    saw = clustered = False
    if modality != "camera":
        parts.append("lidar: " + why_lost(target, fi.points, fi.calib, fi.lidar, FusionParams(),
                                          criteria.hit_distance))
        centres = np.array([c.center[:2] for c in fi.clusters.clusters]).reshape(-1, 2)
        clustered = bool(len(centres)) and float(
            np.linalg.norm(centres - target.xy, axis=1).min()) <= criteria.hit_distance
    if modality != "lidar":
        text, saw = camera_saw(target, fi.detections.detections)
        parts.append(text)
    if preds:
        dist = [float(np.linalg.norm(p.xy - target.xy)) for p in preds]
        k = int(np.argmin(dist))
        if dist[k] <= criteria.error_gate:
            p = preds[k]
            parts.append(f"nearest prediction {p.cls} [{p.source}] {p.what}, {dist[k]:.1f} m away")
    if modality == "camera+lidar" and saw and clustered:
        parts.append("association failed")
    return "; ".join(parts)


def evaluate(inputs: Iterable[FrameInputs], params: FusionParams | None = None,
             criteria: Criteria | None = None,
             explain: bool = False) -> dict[str, dict[str, ClassScore]]:
    """Scores per modality and group over the frames."""
    crit = criteria or Criteria()
    scores = {m: new_scores() for m in MODALITIES}
    for fi in inputs:
        ground = _camera_ground(fi.frame, fi.calib, fi.clusters.ground)
        empty = fi.clusters.model_copy(update={"clusters": [], "hazards": [], "ground": ground,
                                               "n_input_points": 0})
        runs = {
            "camera": (empty, fi.detections, None),
            "lidar": (fi.clusters.model_copy(update={"hazards": []}), None, None),
            "camera+lidar": (fi.clusters.model_copy(update={"hazards": []}), fi.detections,
                             fi.points[:, :3].astype(np.float64)),  # the raw scan: frustum search
        }
        for modality, (clusters, dets, raw) in runs.items():
            fusion = Fusion(DEFAULT_ROBOT_ID, params, fi.calib)
            result = fusion.fuse(clusters, dets, raw)
            assert result.objects is not None
            preds = predictions(result.objects.objects, fi.detections.detections)
            score_frame(
                fi.truth, preds, scores[modality], crit,
                why_missed=partial(why_missed, fi, modality, preds, crit) if explain else None,
                what_is=partial(what_was, fi.truth) if explain else None,
            )
    return scores


@dataclass
class LiveScores:
    """camera+lidar scores of what a live pipeline published (:func:`live_scores`)."""

    messages: dict[str, ClassScore]  # every message scored: a frame weighs as often as it was fused
    frames: dict[str, dict[str, float | None]]  # each frame's messages averaged: every frame weighs once
    frames_scored: int  # distinct frames among the messages
    frames_labelled: int  # labelled frames of the folder


def frame_mean(per_frame: Sequence[tuple[dict[str, ClassScore], int]]) -> dict[str, dict[str, float | None]]:
    """Per group (and ``overall``): n, hits and fp summed over frames, each frame's counts
    divided by its number of messages; accuracy and precision from those sums."""
    out: dict[str, dict[str, float | None]] = {}
    for g in [*GROUPS, "overall"]:
        n = hits = fp = 0.0
        for scores, m in per_frame:
            s = overall(scores) if g == "overall" else scores[g]
            n, hits, fp = n + s.n / m, hits + s.hits / m, fp + s.fp / m
        out[g] = {"n": round(n, 2), "hits": round(hits, 2), "fp": round(fp, 2),
                  "accuracy": round(hits / n, 4) if n else None,
                  "precision": round(hits / (hits + fp), 4) if hits + fp else None}
    return out


def live_scores(root: Path, published: Iterable[tuple[int, FusedObjects, Sequence[Detection]]],
                criteria: Criteria | None = None) -> LiveScores:
    """camera+lidar scores of what a live pipeline published while replaying ``root``.

    Each item is (the number of LiDAR points of the scan it was fused from, the
    FusedObjects, the frame's detections or none): KITTI scans differ in point count, which
    names the frame without trusting stamps. Scored as :func:`evaluate` scores its
    ``camera+lidar`` run, so the two are comparable (``bench/pipeline.py``: live = offline),
    once per message and per frame: a loop replays its frames unevenly (measured on
    kitti/more: 0.30 labelled persons per fused message against 0.45 per frame), so only
    :attr:`LiveScores.frames` weighs every frame once, as offline does."""
    crit = criteria or Criteria()
    frames: dict[int, FrameTruth] = {}
    for frame in iter_object_frames(root):
        if frame.label_path is not None:
            points = frame.points()
            frames[len(points)] = frame_truth(frame, points, crit)
    messages = new_scores()
    per_frame: dict[int, tuple[dict[str, ClassScore], int]] = {}
    for n_points, fused, dets in published:
        if n_points in frames:
            preds = predictions(fused.objects, dets)
            score_frame(frames[n_points], preds, messages, crit)
            one, m = per_frame.get(n_points, (new_scores(), 0))
            score_frame(frames[n_points], preds, one, crit)
            per_frame[n_points] = (one, m + 1)
    return LiveScores(messages, frame_mean(list(per_frame.values())), len(per_frame), len(frames))


def report(scores: dict[str, dict[str, ClassScore]], explain: bool = False) -> dict[str, Any]:
    return {"modalities": {
        m: {**{c: s.as_dict(explain) for c, s in per.items()}, "overall": overall(per).as_dict(explain)}
        for m, per in scores.items()
    }}


def main(argv: list[str] | None = None) -> int:
    """``sarbot eval fusion DIR... [--json] [--explain]``."""
    from services.vision.models import ModelError
    from services.vision.persons import build

    parser = argparse.ArgumentParser(prog="sarbot eval fusion", description=__doc__.splitlines()[0])
    parser.add_argument("dirs", type=Path, nargs="+",
                        help="KITTI object folders (velodyne/, image_2/, calib/, label_2/)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--explain", action="store_true",
                        help="list every missed object and every false prediction with the reason")
    parser.add_argument("--model", type=Path, default=None, help="ONNX model (default: installed)")
    parser.add_argument("--threads", type=int, default=2, help="onnxruntime threads")
    parser.add_argument("--person-model", action="store_true",
                        help="persons from the person model (services/vision/persons.py)")
    parser.add_argument("--no-crops", action="store_true",
                        help="no LiDAR-guided crops (services/vision/crops.py)")
    parser.add_argument("--frustum", action="store_true",
                        help="search camera persons no cluster explains in the raw scan "
                             "(services/fusion/frustum.py; with frustum_rematch)")
    args = parser.parse_args(argv)
    crit = Criteria()
    fparams = FusionParams(frustum_search=args.frustum, frustum_rematch=args.frustum)
    per_folder: dict[str, dict[str, dict[str, ClassScore]]] = {}
    try:
        vparams = VisionParams(threads=args.threads, person_model=args.person_model,
                               crops=not args.no_crops)
        detector = build(vparams, args.model)
        for d in args.dirs:
            per_folder[str(d)] = evaluate(frame_inputs(d, detector, crit, args.explain, vparams),
                                          fparams, criteria=crit, explain=args.explain)
    except (ModelError, DatasetError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    if len(per_folder) > 1:
        per_folder["pooled"] = {m: pooled([f[m] for f in per_folder.values()]) for m in MODALITIES}
    if args.json:
        print(json.dumps(folders_json({k: report(v, args.explain) for k, v in per_folder.items()})))
        return 0
    print(f"objects within {crit.max_range:.0f} m, in view, ≥ {crit.min_points} points; "
          f"found = right class within {crit.hit_distance} m; persons = Pedestrian + Cyclist + "
          "Person_sitting")
    print(f"{'folder, modality':<26}" + HEADER[26:])
    for name, scores in per_folder.items():
        for m, per in scores.items():
            print("\n".join(render(per, f"{short(name)} {m}")))
    if args.explain:
        last = next(reversed(per_folder.values()))
        for m, per in last.items():
            for g, s in per.items():
                print("\n".join([*(f"{m} missed {g}: {x}" for x in s.missed),
                                 *(f"{m} false {g}: {x}" for x in s.false)]))
    return 0
