"""Position scoring of class predictions against KITTI's 3D labels, for ``sarbot eval lidar``
and ``fusion`` alike.

Per group (each KITTI class and ``persons``: Pedestrian + Cyclist + Person_sitting, since
to a rescuer a cyclist is a person), the frame's counted targets (:mod:`evaluation.kitti`)
and the predictions of the group's classes are matched one to one (Hungarian on bird's-eye
distance). A target is a hit when its match lies within ``hit_distance``; the error is the
match distance, and ``median_error_m`` is over matches within ``error_gate``. A prediction
is **false** when no labelled object of the group's types (counted or not: :data:`EXCUSED_BY`)
lies within ``hit_distance`` of it, unless it is outside the counted range or view, or
projects into a DontCare region: there nobody labelled what is there.
``precision`` = hits / (hits + false).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from common.geometry import project
from common.messages import Calibration
from evaluation.kitti import SITTING, Labelled, Target, in_view

PERSON_CLASSES = ("Pedestrian", "Cyclist")
#: Group → the target classes it counts and the predicted classes it takes.
GROUPS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "Car": (("Car",), ("Car",)),
    "Pedestrian": (("Pedestrian",), ("Pedestrian",)),
    "Cyclist": (("Cyclist",), ("Cyclist",)),
    "persons": ((*PERSON_CLASSES, SITTING), PERSON_CLASSES),
}
#: Group → labelled types near which its prediction is not false (a car on a van is no error).
EXCUSED_BY: dict[str, tuple[str, ...]] = {
    "Car": ("Car", "Van", "Truck", "Tram"),
    "Pedestrian": ("Pedestrian", SITTING),
    "Cyclist": ("Cyclist",),
    "persons": (*PERSON_CLASSES, SITTING),
}


#: Shape class of a LiDAR-only cluster (services.fusion.shapes) → KITTI class.
SHAPE_TO_KITTI = {"person": "Pedestrian", "person_lying": "Pedestrian", "vehicle": "Car",
                  "cyclist": "Cyclist"}


@dataclass(frozen=True)
class Criteria:
    max_range: float = 30.0
    min_points: int = 20
    hit_distance: float = 1.0
    error_gate: float = 3.0


@dataclass(frozen=True)
class Prediction:
    """One class prediction in the velodyne frame; ``what`` says what made it (``--explain``)."""

    cls: str
    xyz: np.ndarray
    source: str  # which sensors: "camera", "lidar3d", "camera+lidar3d"
    what: str = ""

    @property
    def xy(self) -> np.ndarray:
        return self.xyz[:2]


@dataclass(frozen=True)
class FrameTruth:
    """What one frame's predictions are scored against."""

    name: str
    calib: Calibration
    targets: list[Target]
    labelled: list[Labelled]
    dontcare: np.ndarray  # K×4 image boxes


@dataclass
class ClassScore:
    """Counts of one group over a data set; ``missed`` and ``false`` are ``--explain`` lines."""

    n: int = 0
    hits: int = 0
    fp: int = 0
    errors: list[float] = field(default_factory=list)
    by_source: dict[str, int] = field(default_factory=dict)
    missed: list[str] = field(default_factory=list)
    false: list[str] = field(default_factory=list)

    def add(self, other: ClassScore) -> None:
        """Pool ``other`` into this score."""
        self.n += other.n
        self.hits += other.hits
        self.fp += other.fp
        self.errors += other.errors
        for k, v in other.by_source.items():
            self.by_source[k] = self.by_source.get(k, 0) + v
        self.missed += other.missed
        self.false += other.false

    def as_dict(self, explain: bool = False) -> dict[str, Any]:
        out: dict[str, Any] = {
            "n": self.n, "hits": self.hits,
            "accuracy": round(self.hits / self.n, 4) if self.n else None,
            "precision": round(self.hits / (self.hits + self.fp), 4) if self.hits + self.fp else None,
            "fp": self.fp,
            "median_error_m": round(float(np.median(self.errors)), 3) if self.errors else None,
            "hits_by_source": dict(sorted(self.by_source.items())),
        }
        if explain:
            out["missed"] = list(self.missed)
            out["false"] = list(self.false)
        return out


def new_scores() -> dict[str, ClassScore]:
    return {g: ClassScore() for g in GROUPS}


def pooled(per_folder: Sequence[dict[str, ClassScore]]) -> dict[str, ClassScore]:
    """The groups' scores over every folder."""
    out = new_scores()
    for scores in per_folder:
        for g, s in scores.items():
            out[g].add(s)
    return out


def overall(scores: dict[str, ClassScore]) -> ClassScore:
    """All KITTI classes together (``persons`` overlaps them, so it is left out)."""
    total = ClassScore()
    for g, s in scores.items():
        if g != "persons":
            total.add(s)
    return total


def counted_region(truth: FrameTruth, xyz: np.ndarray, max_range: float) -> bool:
    """Whether a prediction there can be false: in the counted range and view, not DontCare."""
    if not in_view(truth.calib, xyz, max_range):
        return False
    if not len(truth.dontcare):
        return True
    uv, _ = project(truth.calib.P, truth.calib.T_cam_lidar3d, np.asarray(xyz)[None, :3])
    u, v = uv[0]
    d = truth.dontcare
    return not bool(((d[:, 0] <= u) & (u <= d[:, 2]) & (d[:, 1] <= v) & (v <= d[:, 3])).any())


def score_frame(
    truth: FrameTruth, preds: Sequence[Prediction], scores: dict[str, ClassScore],
    criteria: Criteria, *, why_missed: Callable[[Target], str] | None = None,
    what_is: Callable[[Prediction], str] | None = None,
) -> None:
    """Add one frame to every group's score; with the callbacks, the ``--explain`` lines."""
    for group, (target_classes, pred_classes) in GROUPS.items():
        tg = [t for t in truth.targets if t.cls in target_classes]
        pr = [p for p in preds if p.cls in pred_classes]
        s = scores[group]
        s.n += len(tg)
        hit = np.zeros(len(tg), dtype=bool)
        if tg and pr:
            dist = np.linalg.norm(np.array([t.xy for t in tg])[:, None]
                                  - np.array([p.xy for p in pr])[None], axis=2)
            rows, cols = linear_sum_assignment(np.where(dist <= criteria.error_gate, dist, 1e6))
            for r, c in zip(rows, cols, strict=True):
                if dist[r, c] <= criteria.error_gate:
                    s.errors.append(float(dist[r, c]))
                if dist[r, c] <= criteria.hit_distance:
                    hit[r] = True
                    s.hits += 1
                    s.by_source[pr[c].source] = s.by_source.get(pr[c].source, 0) + 1
        for t, h in zip(tg, hit, strict=True):
            if not h:
                line = f"{t.frame}:{t.cls}@({t.xy[0]:.1f},{t.xy[1]:.1f})"
                s.missed.append(f"{line}: {why_missed(t)}" if why_missed else line)
        excusing = np.array([lab.xy for lab in truth.labelled if lab.type in EXCUSED_BY[group]])
        for p in pr:
            if len(excusing) and np.linalg.norm(excusing - p.xy, axis=1).min() <= criteria.hit_distance:
                continue
            if not counted_region(truth, p.xyz, criteria.max_range):
                continue
            s.fp += 1
            line = f"{truth.name}:{p.cls}@({p.xy[0]:.1f},{p.xy[1]:.1f}) [{p.source}]"
            s.false.append(f"{line}: {what_is(p)}" if what_is else line)


def what_was(truth: FrameTruth, pred: Prediction, gate: float = 3.0) -> str:
    """A false prediction's explanation: what made it and what is labelled nearest to it."""
    d = [float(np.linalg.norm(lab.xy - pred.xy)) for lab in truth.labelled]
    k = int(np.argmin(d)) if d else -1
    near = (f"nearest label {truth.labelled[k].type} {d[k]:.1f} m away" if d and d[k] <= gate
            else f"no labelled object within {gate:.0f} m")
    return f"{pred.what}; {near}"


def short(folder: str) -> str:
    """A folder's name for a table: its last two path parts (``kitti/more``)."""
    return "/".join(Path(folder).parts[-2:])[:21]


def render(scores: dict[str, ClassScore], title: str) -> list[str]:
    """Table rows of one score set (one folder, one modality, or pooled)."""
    lines = []
    for g, s in [*scores.items(), ("overall", overall(scores))]:
        d = s.as_dict()
        acc = "-" if d["accuracy"] is None else f"{d['accuracy']:.3f}"
        prec = "-" if d["precision"] is None else f"{d['precision']:.3f}"
        err = "-" if d["median_error_m"] is None else f"{d['median_error_m']:.2f}"
        lines.append(f"{title:<26}{g:<12}{s.n:>4}{s.hits:>6}{acc:>9}{prec:>10}{s.fp:>5}{err:>10}")
    return lines


HEADER = f"{'':<26}{'class':<12}{'n':>4}{'hits':>6}{'recall':>9}{'precision':>10}{'fp':>5}{'median m':>10}"


def folders_json(reports: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """One folder's JSON as it is; several: the pooled figures at the top (as for one folder)
    and each folder's under ``folders``."""
    if len(reports) == 1:
        return next(iter(reports.values()))
    folders = {k: v for k, v in reports.items() if k != "pooled"}
    return {**reports["pooled"], "folders": folders}
