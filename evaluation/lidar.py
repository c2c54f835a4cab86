"""``sarbot eval lidar DIR [--json]``: cluster recall and ground accuracy on KITTI frames.

An object counts if it is a Car, Pedestrian or Cyclist whose box centre is within
``--max-range`` (30 m, bird's-eye), projects into the image in front of the camera, and
holds at least ``--min-points`` (20) LiDAR points inside its 3D box. It is found if some
cluster's estimated box centre lies within ``--radius`` (1.0 m, bird's-eye) of the label's
box centre; the error is that distance, and the median is over found objects. The ground
plane is compared with KITTI's ``planes/`` files where present: the angle between normals
and the difference in sensor height, passing at ≤ 2° and ≤ 0.10 m.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.datasets import DatasetError
from common.datasets.calib import CalibrationError
from common.datasets.kitti import (
    EVAL_CLASSES,
    KittiObjectFrame,
    iter_object_frames,
    plane_in_velo,
)
from common.progress import track
from evaluation.kitti import Target, targets
from services.lidar.ground import PlaneFit
from services.lidar.params import LidarParams
from services.lidar.pipeline import process

CLASSES = EVAL_CLASSES
MAX_GROUND_ANGLE_DEG = 2.0
MAX_GROUND_HEIGHT_M = 0.10


@dataclass(frozen=True)
class Scored:
    """A counted object and its distance to the nearest cluster centre (None: no clusters)."""

    target: Target
    error_m: float | None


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
    radius: float
    targets: list[Scored] = field(default_factory=list)
    ground: list[GroundCheck] = field(default_factory=list)
    frames: int = 0

    def summary(self, cls: str | None = None) -> dict[str, float | int | None]:
        chosen = [t for t in self.targets if cls is None or t.target.cls == cls]
        hits = [t.error_m for t in chosen if t.error_m is not None and t.error_m <= self.radius]
        return {
            "n": len(chosen),
            "recall": round(len(hits) / len(chosen), 4) if chosen else None,
            "median_error_m": round(float(np.median(hits)), 4) if hits else None,
        }

    def as_json(self) -> dict[str, object]:
        return {"classes": {c: self.summary(c) for c in CLASSES}, "overall": self.summary()}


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


def score_frame(
    frame: KittiObjectFrame, cloud: np.ndarray, centres: np.ndarray, report: Report, *,
    max_range: float, min_points: int,
) -> None:
    """Add the frame's targets, each with its distance to the nearest of ``centres``."""
    for target in targets(frame, cloud, frame.calibration(), max_range=max_range,
                          min_points=min_points):
        err = float(np.linalg.norm(centres - target.xy, axis=1).min()) if len(centres) else None
        report.targets.append(Scored(target, err))
    report.frames += 1


def evaluate_frame(
    frame: KittiObjectFrame, params: LidarParams, *, max_range: float, min_points: int,
    report: Report,
) -> None:
    """Run the stage on one frame and add its targets (and ground check) to ``report``."""
    cloud = frame.points()
    result = process(cloud, params)
    centres = np.array([c.center[:2] for c in result.clusters]).reshape(-1, 2)
    score_frame(frame, cloud, centres, report, max_range=max_range, min_points=min_points)
    if frame.plane_path is not None:
        report.ground.append(
            check_ground(result.ground, frame, frame.calibration().T_cam_lidar3d)
        )


def evaluate(
    root: Path, params: LidarParams | None = None, *, max_range: float = 30.0,
    min_points: int = 20, radius: float = 1.0,
) -> Report:
    report = Report(radius=radius)
    for frame in track(list(iter_object_frames(root)), "sarbot eval lidar: frames"):
        evaluate_frame(frame, params or LidarParams(), max_range=max_range,
                       min_points=min_points, report=report)
    return report


def _fmt(v: float | int | None, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def render(report: Report) -> str:
    lines = [f"{'class':<12}{'n':>5}{'recall':>9}{'median m':>10}"]
    for name, s in [*((c, report.summary(c)) for c in CLASSES), ("overall", report.summary())]:
        lines.append(f"{name:<12}{s['n']:>5}{_fmt(s['recall'], '.3f'):>9}"
                     f"{_fmt(s['median_error_m'], '.3f'):>10}")
    lines.append(f"({report.frames} frames; found = box centre within {report.radius:.1f} m)")
    lines.append(ground_lines(report))
    return "\n".join(lines)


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
        prog="sarbot eval lidar", description="LiDAR cluster recall on a KITTI object folder."
    )
    parser.add_argument("dir", type=Path, help="KITTI object folder (or its training/)")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    parser.add_argument("--max-range", type=float, default=30.0)
    parser.add_argument("--min-points", type=int, default=20)
    parser.add_argument("--radius", type=float, default=1.0)
    parser.add_argument("--eps", type=float, default=None, help="override the DBSCAN radius")
    args = parser.parse_args(argv)
    params = LidarParams() if args.eps is None else LidarParams(eps=args.eps)
    try:
        report = evaluate(args.dir, params, max_range=args.max_range,
                          min_points=args.min_points, radius=args.radius)
    except (DatasetError, CalibrationError) as exc:
        print(f"sarbot eval lidar: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(report.as_json()))
        print(ground_lines(report), file=sys.stderr)
    else:
        print(render(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
