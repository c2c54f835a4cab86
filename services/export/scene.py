"""What every export draws, independent of the target format: frames, transforms and boxes.

Frames: ``site`` (the fixed world), ``base`` (the robot, placed by odometry) and the sensors'
own ``frame_id`` s, placed under ``base`` by the calibration (``T_base_lidar3d``, then the
camera and the 2D LiDAR from ``T_cam_lidar3d`` and ``T_cam_lidar2d``). A recording's sensor
frame ids are read first (:func:`sensor_frames`) so the calibration's transforms name them.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from common.codec import DecodeError, decode
from common.datasets.mcapio import Recorded, iter_recording
from common.datasets.textlog import Bad
from common.geometry import invert, rpy_matrix
from common.messages import (
    Calibration,
    Clusters,
    CompressedImage,
    FusedObjects,
    LaserScan,
    Message,
    Odometry,
    Openings,
    PointCloud,
    Report,
)

SITE = "site"
BASE = "base"
#: RGBA of each drawn thing (victims red, so they stand out).
COLORS: dict[str, tuple[float, float, float, float]] = {
    "cluster": (0.2, 0.6, 1.0, 0.5), "object": (1.0, 0.8, 0.1, 0.6), "victim": (1.0, 0.1, 0.1, 0.9),
    "opening": (0.1, 0.9, 0.3, 0.7), "hazard": (1.0, 0.4, 0.0, 0.8), "obstacle": (0.6, 0.6, 0.6, 0.7),
    "inaccessible": (0.5, 0.0, 0.5, 0.7),
}


@dataclass(frozen=True, slots=True)
class Transform:
    """The pose of ``child`` in ``parent`` (ROS's and Foxglove's parent → child)."""

    parent: str
    child: str
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]  # quaternion x, y, z, w

    @classmethod
    def of(cls, parent: str, child: str, t: np.ndarray) -> Transform:
        x, y, z, w = Rotation.from_matrix(t[:3, :3]).as_quat()
        tx, ty, tz = (float(v) for v in t[:3, 3])
        return cls(parent, child, (tx, ty, tz), (float(x), float(y), float(z), float(w)))


@dataclass(frozen=True, slots=True)
class Box:
    """An oriented box (yaw about z) in ``frame``; ``kind`` picks its colour."""

    id: str
    frame: str
    kind: str
    center: tuple[float, float, float]
    size: tuple[float, float, float]
    yaw: float
    label: str

    @property
    def color(self) -> tuple[float, float, float, float]:
        return COLORS.get(self.kind, COLORS["object"])

    @property
    def rotation(self) -> tuple[float, float, float, float]:
        return (0.0, 0.0, float(np.sin(self.yaw / 2)), float(np.cos(self.yaw / 2)))


@dataclass(frozen=True, slots=True)
class SensorFrames:
    camera: str = "camera"
    lidar3d: str = "lidar3d"
    lidar2d: str = "lidar2d"


def decoded(files: list[Path]) -> Iterator[tuple[Recorded, Message]]:
    """Every message of a recording, decoded; a corrupt file or payload stops with a clear error."""
    for item in iter_recording(files):
        if isinstance(item, Bad):
            raise ValueError(f"{item.where}: {item.reason}")
        try:
            yield item, decode(item.payload)
        except DecodeError as exc:
            raise ValueError(f"{item.where} ({item.key}): {exc}") from None


def sensor_frames(files: list[Path]) -> SensorFrames:
    """The frame ids the recording's camera, 3D and 2D LiDAR messages carry (first of each)."""
    found: dict[str, str] = {}
    names = {CompressedImage: "camera", PointCloud: "lidar3d", LaserScan: "lidar2d"}
    for rec, msg in decoded(files):
        name = names.get(type(msg))
        if name and name not in found and "/debug/" not in rec.key:
            found[name] = msg.header.frame_id
        if len(found) == len(names):
            break
    return SensorFrames(**found)


def odom_transform(msg: Odometry) -> Transform:
    t = np.eye(4)
    t[:3, :3] = rpy_matrix(msg.roll, msg.pitch, msg.yaw)
    t[:3, 3] = (msg.x, msg.y, msg.z)
    return Transform.of(SITE, BASE, t)


def calibration_transforms(msg: Calibration, frames: SensorFrames) -> list[Transform]:
    """base → 3D LiDAR, 3D LiDAR → camera and → 2D LiDAR, from the calibration's matrices."""
    t_lidar_cam = invert(msg.T_cam_lidar3d)
    out = [Transform.of(BASE, frames.lidar3d, msg.T_base_lidar3d),
           Transform.of(frames.lidar3d, frames.camera, t_lidar_cam),
           Transform.of(frames.lidar3d, frames.lidar2d, t_lidar_cam @ msg.T_cam_lidar2d)]
    return [t for t in out if t.parent != t.child]  # a sensor that reports in ``base`` itself


def _vec(v: Iterable[float]) -> tuple[float, float, float]:
    x, y, z = (float(a) for a in v)
    return x, y, z


def boxes(msg: Message) -> list[Box]:
    """Clusters (with hazards), fused objects, openings and reports as boxes; [] for others."""
    if isinstance(msg, Clusters):
        f = msg.header.frame_id
        out = [Box(f"cluster-{c.id}", f, "cluster", _vec(c.obb_center), _vec(c.obb_size), c.obb_yaw,
                   f"cluster {c.id} ({c.n_points} pts)") for c in msg.clusters]
        return out + [Box(f"hazard-{i}", f, "hazard", _vec(h.position), (max(h.extent, 0.3),) * 2 + (0.1,),
                          0.0, h.kind) for i, h in enumerate(msg.hazards)]
    if isinstance(msg, FusedObjects):
        return [Box(f"track-{o.track_id}", msg.header.frame_id, "victim" if o.possible_victim else "object",
                    _vec(o.box_center), _vec(o.box_size), o.box_yaw, f"{o.label} {o.confidence:.2f}")
                for o in msg.objects]
    if isinstance(msg, Openings):
        return [Box(f"opening-{i}", msg.header.frame_id, "opening", _vec(o.position_base),
                    (0.1, max(o.width, 0.1), 2.0), (o.bearing_left + o.bearing_right) / 2,
                    f"{o.kind} {o.state} {o.width:.2f} m") for i, o in enumerate(msg.openings)]
    if isinstance(msg, Report) and msg.position_site is not None:
        return [Box(f"report-{msg.report_id}", SITE, msg.kind, _vec(msg.position_site), (0.5, 0.5, 0.5),
                    0.0, f"{msg.kind}: {msg.label}".rstrip(": "))]
    return []
