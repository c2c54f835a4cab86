"""Which KITTI labels count, shared by the LiDAR, vision and fusion evaluations.

**3D** (``sarbot eval lidar`` and ``fusion``): a labelled Car, Pedestrian, Cyclist or
Person_sitting (the last counted only in the ``persons`` group) counts when its box centre
is within ``max_range`` (bird's eye), projects into the image in front of the camera, and
its 3D box holds at least ``min_points`` LiDAR points. Every other labelled object (too
far, too few points, a Van, Misc…) is kept as a :class:`Labelled` object, so a prediction on
it is told apart from a false one; DontCare regions are kept as image boxes.

**2D** (``sarbot eval vision``): per evaluated class, the boxes of the label types counted
for it that are at least ``min_height`` pixels tall with occlusion ≤ ``max_occlusion``;
the rest of those, and every label of :data:`IGNORED_TYPES`, are boxes a detection may
overlap without being a false positive.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from common.datasets.kitti import KittiLabel, KittiObjectFrame, eval_class
from common.geometry import project, transform
from common.messages import Calibration

#: Evaluated 2D class → KITTI label types counted for it.
GT_TYPES = {"Pedestrian": ("Pedestrian", "Cyclist"), "Car": ("Car",),
            "persons": ("Pedestrian", "Cyclist", "Person_sitting")}
#: Label types that neither count nor make a detection a false positive.
IGNORED_TYPES = ("Van", "Truck", "Tram", "Person_sitting", "Misc", "DontCare")


#: 3D label type counted only in the persons group (a rescuer's person, not a KITTI class).
SITTING = "Person_sitting"


@dataclass(frozen=True)
class Labelled:
    """Any labelled 3D object of a frame, counted or not."""

    type: str
    centre: np.ndarray  # box centre, velodyne frame

    @property
    def xy(self) -> np.ndarray:
        return self.centre[:2]


@dataclass(frozen=True)
class Target:
    """A labelled object that counts (module docstring)."""

    frame: str
    cls: str
    centre: np.ndarray  # box centre, velodyne frame
    n_points: int
    label: KittiLabel

    @property
    def xy(self) -> np.ndarray:
        """The box centre in bird's eye (velodyne x, y)."""
        return self.centre[:2]


def points_in_box(label: KittiLabel, cam_points: np.ndarray) -> np.ndarray:
    """Mask of the points (rectified camera frame, N×3) inside the label's 3D box."""
    d = cam_points - np.asarray(label.location)
    h, w, length = label.dimensions
    c, s = math.cos(label.rotation_y), math.sin(label.rotation_y)
    along = c * d[:, 0] - s * d[:, 2]  # into the box frame (rotation about y by -ry)
    across = s * d[:, 0] + c * d[:, 2]
    return (
        (np.abs(along) <= length / 2) & (np.abs(across) <= w / 2)
        & (d[:, 1] <= 0) & (d[:, 1] >= -h)
    )


def in_view(calib: Calibration, xyz: np.ndarray, max_range: float) -> bool:
    """Whether a point (velodyne frame) is within ``max_range`` (bird's eye) and projects
    into the image in front of the camera: where the evaluations count objects."""
    if math.hypot(xyz[0], xyz[1]) > max_range:
        return False
    uv, depth = project(calib.P, calib.T_cam_lidar3d, np.asarray(xyz, dtype=np.float64)[None, :3])
    return bool(depth[0] > 0 and 0 <= uv[0, 0] < calib.image_width
                and 0 <= uv[0, 1] < calib.image_height)


def labelled(frame: KittiObjectFrame, calib: Calibration) -> list[Labelled]:
    """Every 3D-labelled object of the frame (DontCare has no 3D box)."""
    t_velo_cam = np.linalg.inv(calib.T_cam_lidar3d)
    return [Labelled(lab.type, (t_velo_cam @ np.append(lab.center_cam(), 1.0))[:3])
            for lab in frame.labels() if lab.type != "DontCare"]


def dontcare_boxes(frame: KittiObjectFrame) -> np.ndarray:
    """The frame's DontCare regions, K×4 xyxy image boxes."""
    return np.array([lab.bbox for lab in frame.labels() if lab.type == "DontCare"],
                    dtype=np.float64).reshape(-1, 4)


def targets(frame: KittiObjectFrame, points: np.ndarray, calib: Calibration, *,
            max_range: float, min_points: int) -> list[Target]:
    """The frame's labelled objects that count, given its LiDAR ``points`` (N×≥3)."""
    t_cam_velo = calib.T_cam_lidar3d
    t_velo_cam = np.linalg.inv(t_cam_velo)
    cam_points = transform(t_cam_velo, points[:, :3])
    out = []
    for label in frame.labels():
        cls = SITTING if label.type == SITTING else eval_class(label.type)
        if cls is None:
            continue
        centre = (t_velo_cam @ np.append(label.center_cam(), 1.0))[:3]
        if not in_view(calib, centre, max_range):
            continue
        n_points = int(points_in_box(label, cam_points).sum())
        if n_points >= min_points:
            out.append(Target(frame.name, cls, centre, n_points, label))
    return out


def counts(lab: KittiLabel, cls: str, min_height: float, max_occlusion: int) -> bool:
    """Whether a label is a counted object of 2D class ``cls``."""
    return (lab.type in GT_TYPES[cls] and lab.bbox[3] - lab.bbox[1] >= min_height
            and lab.occluded <= max_occlusion)


def split_labels(
    labels: Sequence[KittiLabel], cls: str, min_height: float, max_occlusion: int
) -> tuple[np.ndarray, np.ndarray]:
    """(counted boxes, ignored boxes), each K×4 xyxy, of one frame for 2D class ``cls``;
    the counted ones in the order of ``labels`` (:func:`counts`)."""
    counted: list[tuple[float, float, float, float]] = []
    ignored: list[tuple[float, float, float, float]] = []
    for lab in labels:
        if counts(lab, cls, min_height, max_occlusion):
            counted.append(lab.bbox)
        elif lab.type in GT_TYPES[cls] or lab.type in IGNORED_TYPES:
            ignored.append(lab.bbox)
    return (np.array(counted, dtype=np.float64).reshape(-1, 4),
            np.array(ignored, dtype=np.float64).reshape(-1, 4))


def coverage_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Fraction of each box in ``a`` (N×4 xyxy) that lies inside each box in ``b`` (M×4)."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), axis=2)
    return inter / np.maximum(np.prod(a[:, 2:] - a[:, :2], axis=1)[:, None], 1e-9)
