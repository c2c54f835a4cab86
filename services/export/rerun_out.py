"""``sarbot export rerun IN.mcap -o OUT.rrd``: a recording as a Rerun recording (``rerun-sdk``).

Rerun places data by entity path: the frame tree of :mod:`services.export.scene` becomes
``site/base/<lidar3d>/<camera>`` and ``site/base/<lidar3d>/<lidar2d>``, each level a
``Transform3D`` (odometry for ``base``, the calibration below it). Logged there, on the
``stamp`` timeline (the header stamps):

- ``.../<lidar3d>/points``: ``Points3D`` (coloured by intensity); ``.../<lidar2d>/scan``:
  ``Points3D`` of the scan's finite returns in its plane;
- ``.../<camera>/image``: ``EncodedImage`` (the JPEG or PNG as recorded), under a ``Pinhole``
  from the calibration's intrinsics so it shows in 3D too;
- clusters, fused objects, openings, reports: ``Boxes3D`` with labels, in their frame.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import rerun as rr

from common.messages import (
    Calibration,
    CompressedImage,
    LaserScan,
    Message,
    Odometry,
    PointCloud,
)
from services.export.foxglove_out import ExportStats
from services.export.scene import (
    BASE,
    SITE,
    SensorFrames,
    Transform,
    boxes,
    calibration_transforms,
    decoded,
    odom_transform,
    sensor_frames,
)

TIMELINE = "stamp"


class FramePaths:
    """Entity path of each frame id: site, site/base and the sensors below the 3D LiDAR."""

    def __init__(self, frames: SensorFrames) -> None:
        base = f"{SITE}/{BASE}"
        lidar = base if frames.lidar3d == BASE else f"{base}/{frames.lidar3d}"
        self.frames = frames
        self.paths = {frames.lidar3d: lidar, frames.camera: f"{lidar}/{frames.camera}",
                      frames.lidar2d: f"{lidar}/{frames.lidar2d}", SITE: SITE, BASE: base}

    def __call__(self, frame_id: str) -> str:
        return self.paths.get(frame_id, f"{SITE}/{BASE}/{frame_id}")


def _transform(rec: rr.RecordingStream, paths: FramePaths, t: Transform) -> None:
    rec.log(paths(t.child), rr.Transform3D(translation=t.translation,
                                           quaternion=rr.Quaternion(xyzw=t.rotation)))


def log_message(rec: rr.RecordingStream, paths: FramePaths, key: str, msg: Message) -> str | None:
    """Log one message; returns what it was logged as, None for a kind not drawn."""
    rec.set_time(TIMELINE, timestamp=msg.header.stamp)
    if isinstance(msg, PointCloud):
        pts = msg.points
        intensity = np.clip(pts[:, 3], 0.0, 1.0) if len(pts) else pts[:, 3]
        colors = np.stack([intensity, 0.5 + 0.5 * intensity, 1.0 - intensity], axis=1)
        rec.log(f"{paths(msg.header.frame_id)}/points", rr.Points3D(pts[:, :3], colors=colors, radii=0.02))
        return "Points3D"
    if isinstance(msg, LaserScan):
        angles = msg.angle_min + msg.angle_increment * np.arange(len(msg.ranges))
        ok = np.isfinite(msg.ranges) & (msg.ranges >= msg.range_min) & (msg.ranges <= msg.range_max)
        r = msg.ranges[ok]
        xyz = np.stack([r * np.cos(angles[ok]), r * np.sin(angles[ok]), np.zeros_like(r)], axis=1)
        rec.log(f"{paths(msg.header.frame_id)}/scan", rr.Points3D(xyz, colors=(255, 80, 80), radii=0.03))
        return "Points3D"
    if isinstance(msg, CompressedImage):
        if "/debug/" in key:
            return None
        rec.log(f"{paths(msg.header.frame_id)}/image",
                rr.EncodedImage(contents=msg.data, media_type=f"image/{msg.format}"))
        return "EncodedImage"
    if isinstance(msg, Odometry):
        _transform(rec, paths, odom_transform(msg))
        return "Transform3D"
    if isinstance(msg, Calibration):
        for t in calibration_transforms(msg, paths.frames):
            _transform(rec, paths, t)
        rec.log(f"{paths(paths.frames.camera)}/image", rr.Pinhole(
            image_from_camera=msg.K, resolution=[msg.image_width, msg.image_height],
            camera_xyz=rr.ViewCoordinates.RDF), static=True)
        return "Pinhole"
    drawn = boxes(msg)
    if not drawn:
        return None
    by_frame: dict[str, list] = {}
    for b in drawn:
        by_frame.setdefault(b.frame, []).append(b)
    what = key.split("/", 2)[-1].replace("/", "_")
    for frame, group in by_frame.items():
        rec.log(f"{paths(frame)}/{what}", rr.Boxes3D(
            centers=[b.center for b in group], sizes=[b.size for b in group],
            quaternions=[rr.Quaternion(xyzw=b.rotation) for b in group],
            colors=[tuple(int(255 * c) for c in b.color) for b in group], labels=[b.label for b in group]))
    return "Boxes3D"


def export_rerun(files: list[Path], output: Path, application_id: str = "sarbot") -> ExportStats:
    """Write ``files`` as a Rerun recording (.rrd)."""
    stats = ExportStats()
    rec = rr.RecordingStream(application_id, recording_id=output.stem)
    rec.save(str(output))
    paths = FramePaths(sensor_frames(files))
    rec.log(SITE, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    logged: Counter[str] = Counter()
    for item, msg in decoded(files):
        what = log_message(rec, paths, item.key, msg)
        if what is None:
            stats.skipped[item.kind] += 1
        else:
            logged[what] += 1
            stats.written[item.key] += 1
    rec.flush()
    rec.disconnect()
    return stats
