"""``sarbot eval lidar DIR... [--json] [--explain]``: the 3D LiDAR alone on KITTI frames.

An object counts if it is a Car, Pedestrian, Cyclist (or Person_sitting, in ``persons``)
whose box centre is within ``--max-range`` (30 m, bird's-eye), projects into the image in
front of the camera, and holds at least ``--min-points`` (20) LiDAR points inside its 3D
box. It is found if a cluster whose shape (:mod:`services.fusion.shapes`) says its class
has its estimated box centre within ``--radius`` (1.0 m, bird's-eye) of the label's box
centre; precision, false predictions and errors as in :mod:`evaluation.score3d`;
``clustered`` is the share with any cluster there, whatever its shape. Each folder is
reported, and with several the pooled figures too. The ground
plane is compared with KITTI's ``planes/`` files where present: the angle between normals
and the difference in sensor height, passing at ≤ 2° and ≤ 0.10 m.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from common.datasets import DatasetError
from common.datasets.calib import CalibrationError
from common.datasets.kitti import (
    EVAL_CLASSES,
    KittiObjectFrame,
    iter_object_frames,
    plane_in_velo,
)
from common.geometry import transform
from common.messages import Calibration, Cluster
from common.progress import track
from evaluation.kitti import Target, dontcare_boxes, labelled, points_in_box, targets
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
    score_frame,
    short,
    what_was,
)
from services.fusion.params import FusionParams
from services.fusion.shapes import classify_all
from services.fusion.victims import possible_victim
from services.lidar.ground import PlaneFit
from services.lidar.params import LidarParams
from services.lidar.pipeline import FATES, LidarResult, process

CLASSES = EVAL_CLASSES
MAX_GROUND_ANGLE_DEG = 2.0
MAX_GROUND_HEIGHT_M = 0.10


@dataclass(frozen=True)
class GroundCheck:
    frame: str
    angle_deg: float | None  # None: no ground found
    height_m: float | None

    @property
    def ok(self) -> bool:
        return (
            self.angle_deg is not None and self.height_m is not None
            and self.angle_deg <= MAX_GROUND_ANGLE_DEG and abs(self.height_m) <= MAX_GROUND_HEIGHT_M
        )


@dataclass
class Report:
    """One folder's (or the pooled) figures: class scores by shape, any-cluster recall, ground."""

    criteria: Criteria
    scores: dict[str, ClassScore] = field(default_factory=new_scores)
    clustered: dict[str, list[bool]] = field(default_factory=lambda: {g: [] for g in GROUPS})
    ground: list[GroundCheck] = field(default_factory=list)
    frames: int = 0

    def add(self, other: Report) -> None:
        for g in GROUPS:
            self.scores[g].add(other.scores[g])
            self.clustered[g] += other.clustered[g]
        self.ground += other.ground
        self.frames += other.frames

    def summary(self, group: str | None = None, explain: bool = False) -> dict[str, Any]:
        """A group's figures (None: every KITTI class) and ``clustered``: the share of its
        objects with any cluster centre within the hit distance, whatever its shape class."""
        if group is None:
            s = overall(self.scores)
            flags = [f for g, fl in self.clustered.items() if g != "persons" for f in fl]
        else:
            s, flags = self.scores[group], self.clustered[group]
        return {**s.as_dict(explain),
                "clustered": round(sum(flags) / len(flags), 4) if flags else None}

    def as_json(self, explain: bool = False) -> dict[str, object]:
        return {"classes": {g: self.summary(g, explain) for g in GROUPS},
                "overall": self.summary(None, explain), "frames": self.frames,
                "ground_agree": [sum(g.ok for g in self.ground), len(self.ground)]}


def check_ground(
    fit: PlaneFit | None, frame: KittiObjectFrame, t_cam_velo: np.ndarray
) -> GroundCheck:
    """Angle and sensor-height difference between our ground and KITTI's road plane."""
    ref_cam = frame.plane()
    if ref_cam is None:
        raise DatasetError(f"{frame.name}: no planes/ file")
    if fit is None:
        return GroundCheck(frame.name, None, None)
    ref = plane_in_velo(ref_cam, t_cam_velo)
    angle = math.degrees(math.acos(min(1.0, abs(float(fit.normal @ ref[:3])))))
    return GroundCheck(frame.name, angle, fit.d - float(ref[3]))


def shape_predictions(clusters: Sequence[Cluster], params: FusionParams) -> list[Prediction]:
    """Each cluster as the KITTI class its shape says (:mod:`services.fusion.shapes`); a
    person's only where the fusion would report it as a possible victim without a camera."""
    out = []
    for c, shape in zip(clusters, classify_all(clusters, params), strict=True):
        cls = SHAPE_TO_KITTI.get(shape.label)
        if cls in PERSON_CLASSES and not possible_victim(shape, params)[0]:
            continue  # too unsure for the fusion to report a person
        if cls is not None:
            out.append(Prediction(cls, np.array(c.center), "lidar3d", describe_cluster(c, shape.label)))
    return out


def describe_cluster(c: Cluster, shape: str) -> str:
    l, w, h = c.obb_size
    return (f"cluster {c.id} '{shape}' {l:.1f}×{w:.1f} m, {c.height:.1f} m high, "
            f"{c.n_points} points at {c.range:.1f} m")


def why_lost(target: Target, points: np.ndarray, calib: Calibration, result: LidarResult,
             params: FusionParams, hit_distance: float) -> str:
    """Why the LiDAR gave no right-class cluster for ``target``: what became of the points in
    its box (``process(trace=True)``), which cluster holds them, and its shape class."""
    inside = points_in_box(target.label, transform(calib.T_cam_lidar3d, points[:, :3]))
    assert result.fate is not None, "why_lost needs process(..., trace=True)"
    fates = np.bincount(result.fate[inside], minlength=len(FATES))
    order = [k for k in np.argsort(-fates, kind="stable") if fates[k]]
    parts = [f"{int(inside.sum())} points: " + ", ".join(f"{FATES[k]} {fates[k]}" for k in order)]
    pts = points[inside, :3]
    held = [int(np.all((pts >= np.array(c.aabb_min)) & (pts <= np.array(c.aabb_max)), axis=1).sum())
            for c in result.clusters]
    if not held or max(held) == 0:
        if fates[FATES.index("clustered")]:
            parts.append("its cluster was dropped by the box filters (points, length, height, range)")
        else:
            parts.append(f"removed by {FATES[order[0]]}" if order else "no points")
        return "; ".join(parts)
    k = int(np.argmax(held))
    c = result.clusters[k]
    shape = classify_all(result.clusters, params)[k].label
    d = float(np.linalg.norm(np.array(c.center[:2]) - target.xy))
    if d > hit_distance:
        parts.append(f"merged: {describe_cluster(c, shape)}, centre {d:.1f} m away")
    else:
        parts.append(f"shape class: {describe_cluster(c, shape)}")
    return "; ".join(parts)


def frame_truth(frame: KittiObjectFrame, points: np.ndarray, criteria: Criteria) -> FrameTruth:
    """The frame's counted targets, every labelled object and its DontCare regions."""
    calib = frame.calibration()
    return FrameTruth(frame.name, calib, targets(frame, points, calib, max_range=criteria.max_range,
                                                 min_points=criteria.min_points),
                      labelled(frame, calib), dontcare_boxes(frame))


def add_clustered(report: Report, truth: FrameTruth, centres: np.ndarray) -> None:
    """Record, per group, whether each target has any of ``centres`` (K×2) within the hit
    distance: the class-agnostic recall ``clustered`` (and the benchmark's baseline's)."""
    for g, (classes, _) in GROUPS.items():
        report.clustered[g] += [
            bool(len(centres))
            and float(np.linalg.norm(centres - t.xy, axis=1).min()) <= report.criteria.hit_distance
            for t in truth.targets if t.cls in classes]


def evaluate_frame(frame: KittiObjectFrame, params: LidarParams, report: Report,
                   explain: bool = False) -> None:
    """Run the stage on one frame and add its targets (and ground check) to ``report``."""
    crit = report.criteria
    cloud = frame.points()
    result = process(cloud, params, trace=explain)
    truth = frame_truth(frame, cloud, crit)
    fparams = FusionParams()
    add_clustered(report, truth, np.array([c.center[:2] for c in result.clusters]).reshape(-1, 2))
    score_frame(
        truth, shape_predictions(result.clusters, fparams), report.scores, crit,
        why_missed=(lambda t: why_lost(t, cloud, truth.calib, result, fparams, crit.hit_distance))
        if explain else None,
        what_is=partial(what_was, truth) if explain else None,
    )
    report.frames += 1
    if frame.plane_path is not None:
        report.ground.append(
            check_ground(result.ground, frame, truth.calib.T_cam_lidar3d)
        )


def evaluate(root: Path, params: LidarParams | None = None, criteria: Criteria | None = None,
             explain: bool = False) -> Report:
    """One folder's report."""
    report = Report(criteria or Criteria())
    for frame in track(list(iter_object_frames(root)), "sarbot eval lidar: frames"):
        evaluate_frame(frame, params or LidarParams(), report, explain)
    return report


def _fmt(v: float | int | None, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def render(reports: dict[str, Report], explain: bool = False) -> str:
    """The table of every folder and the pooled figures (and the explanations)."""
    lines = [HEADER + f"{'clustered':>11}"]
    for name, rep in reports.items():
        for g in [*GROUPS, None]:
            s = rep.summary(g)
            lines.append(f"{short(name):<26}{g or 'overall':<12}{s['n']:>4}{s['hits']:>6}"
                         f"{_fmt(s['accuracy'], '.3f'):>9}{_fmt(s['precision'], '.3f'):>10}"
                         f"{s['fp']:>5}{_fmt(s['median_error_m'], '.2f'):>10}"
                         f"{_fmt(s['clustered'], '.3f'):>11}")
    pooled_report = next(reversed(reports.values()))
    crit = pooled_report.criteria
    lines.append(f"(found = a cluster of the class, by shape, within {crit.hit_distance:.1f} m; "
                 "clustered = any cluster there)")
    if explain:
        lines += explain_lines(pooled_report.scores)
    lines.append(ground_lines(pooled_report))
    return "\n".join(lines)


def explain_lines(scores: dict[str, ClassScore]) -> list[str]:
    """Every missed object and every false prediction, with the reason."""
    out = []
    for g, s in scores.items():
        out += [f"missed {g}: {m}" for m in s.missed]
        out += [f"false {g}: {f}" for f in s.false]
    return out


def ground_lines(report: Report) -> str:
    if not report.ground:
        return "ground plane: no planes/ files to compare with"
    rows = [f"ground plane vs planes/ (pass: ≤ {MAX_GROUND_ANGLE_DEG:.0f}° and "
            f"≤ {MAX_GROUND_HEIGHT_M:.2f} m)"]
    for g in report.ground:
        state = "ok" if g.ok else "FAIL"
        rows.append(f"  {g.frame}  angle {_fmt(g.angle_deg, '5.2f')}°  "
                    f"height {_fmt(g.height_m, '+.3f')} m  {state}")
    passed = sum(g.ok for g in report.ground)
    rows.append(f"  {passed}/{len(report.ground)} frames agree")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="sarbot eval lidar",
        description="LiDAR cluster recall and precision on KITTI object folders, each and pooled.",
    )
    parser.add_argument("dirs", type=Path, nargs="+", help="KITTI object folders (or their training/)")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    parser.add_argument("--explain", action="store_true",
                        help="list every missed object and every false prediction with the reason")
    parser.add_argument("--max-range", type=float, default=30.0)
    parser.add_argument("--min-points", type=int, default=20)
    parser.add_argument("--radius", type=float, default=1.0)
    parser.add_argument("--eps", type=float, default=None, help="override the DBSCAN radius")
    args = parser.parse_args(argv)
    params = LidarParams() if args.eps is None else LidarParams(eps=args.eps)
    crit = Criteria(max_range=args.max_range, min_points=args.min_points, hit_distance=args.radius)
    reports: dict[str, Report] = {}
    try:
        for d in args.dirs:
            reports[str(d)] = evaluate(d, params, crit, args.explain)
    except (DatasetError, CalibrationError) as exc:
        print(f"sarbot eval lidar: {exc}", file=sys.stderr)
        return 2
    if len(reports) > 1:
        total = Report(crit)
        for rep in list(reports.values()):
            total.add(rep)
        reports["pooled"] = total
    if args.json:
        print(json.dumps(folders_json({k: r.as_json(args.explain) for k, r in reports.items()})))
        print(ground_lines(next(reversed(reports.values()))), file=sys.stderr)
    else:
        print(render(reports, args.explain))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
