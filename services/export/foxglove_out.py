"""sarbot messages as Foxglove's well-known schemas (protobuf, from ``foxglove-sdk``).

``sarbot export foxglove IN.mcap -o OUT.mcap`` writes them with the ``mcap`` writer (log and
publish times kept from the recording); ``sarbot foxglove`` (:mod:`services.export.live`)
sends the same messages live. Each sarbot key keeps its name as the topic; what a key
becomes:

| sarbot | Foxglove |
|---|---|
| CompressedImage | ``foxglove.CompressedImage`` |
| PointCloud | ``foxglove.PointCloud`` (x, y, z, intensity float32) |
| LaserScan | ``foxglove.LaserScan`` |
| Odometry | ``foxglove.FrameTransform`` site → base on ``/tf``; a fix also ``foxglove.LocationFix`` |
| Calibration | ``foxglove.FrameTransform`` base → sensors on ``/tf`` |
| Clusters, FusedObjects, Openings, Report | ``foxglove.SceneUpdate`` (boxes with a label) |

Other kinds (stats, grids, detections) are left out and counted.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import foxglove.messages as fg
import numpy as np
from mcap.writer import CompressionType, Writer

from common.messages import (
    Calibration,
    CompressedImage,
    LaserScan,
    Message,
    Odometry,
    PointCloud,
    Report,
)
from services.export.scene import (
    Box,
    SensorFrames,
    Transform,
    boxes,
    calibration_transforms,
    decoded,
    odom_transform,
    sensor_frames,
)

TF_TOPIC = "/tf"
#: a LocationFix per robot, on ``sar/<robot>/geo/fix``
FIX_SUFFIX = "/geo/fix"
_F32 = fg.PackedElementFieldNumericType.Float32


def stamp(seconds: float) -> fg.Timestamp:
    sec = int(np.floor(seconds))
    return fg.Timestamp(sec=sec, nsec=min(999_999_999, int(round((seconds - sec) * 1e9))))


def frame_transform(t: Transform, seconds: float) -> fg.FrameTransform:
    return fg.FrameTransform(
        timestamp=stamp(seconds), parent_frame_id=t.parent, child_frame_id=t.child,
        translation=fg.Vector3(x=t.translation[0], y=t.translation[1], z=t.translation[2]),
        rotation=fg.Quaternion(x=t.rotation[0], y=t.rotation[1], z=t.rotation[2], w=t.rotation[3]))


def _entity(b: Box, seconds: float) -> fg.SceneEntity:
    r, g, bl, a = b.color
    pose = fg.Pose(position=fg.Vector3(x=b.center[0], y=b.center[1], z=b.center[2]),
                   orientation=fg.Quaternion(x=b.rotation[0], y=b.rotation[1], z=b.rotation[2],
                                             w=b.rotation[3]))
    above = fg.Pose(position=fg.Vector3(x=b.center[0], y=b.center[1], z=b.center[2] + b.size[2] / 2 + 0.2),
                    orientation=fg.Quaternion(w=1.0))
    return fg.SceneEntity(
        timestamp=stamp(seconds), frame_id=b.frame, id=b.id, frame_locked=False,
        lifetime=fg.Duration(sec=1, nsec=0) if not b.id.startswith("report-") else None,
        metadata=[fg.KeyValuePair(key="kind", value=b.kind)],
        cubes=[fg.CubePrimitive(pose=pose, size=fg.Vector3(x=b.size[0], y=b.size[1], z=b.size[2]),
                                color=fg.Color(r=r, g=g, b=bl, a=a))],
        texts=[fg.TextPrimitive(pose=above, billboard=True, font_size=14.0, scale_invariant=True,
                                color=fg.Color(r=1.0, g=1.0, b=1.0, a=1.0), text=b.label)])


def convert(key: str, msg: Message, frames: SensorFrames) -> list[tuple[str, Any]]:
    """(topic, Foxglove message) pairs for one sarbot message; [] for a kind not drawn."""
    t = msg.header.stamp
    if isinstance(msg, CompressedImage):
        return [(key, fg.CompressedImage(timestamp=stamp(t), frame_id=msg.header.frame_id,
                                         data=msg.data, format=msg.format))]
    if isinstance(msg, PointCloud):
        pts = np.ascontiguousarray(msg.points, dtype="<f4")
        return [(key, fg.PointCloud(
            timestamp=stamp(t), frame_id=msg.header.frame_id, pose=fg.Pose(
                position=fg.Vector3(), orientation=fg.Quaternion(w=1.0)),
            point_stride=16, data=pts.tobytes(),
            fields=[fg.PackedElementField(name=n, offset=4 * i, type=_F32)
                    for i, n in enumerate(("x", "y", "z", "intensity"))]))]
    if isinstance(msg, LaserScan):
        n = len(msg.ranges)
        ranges = np.where(np.isfinite(msg.ranges), msg.ranges, np.inf).astype(float)
        return [(key, fg.LaserScan(
            timestamp=stamp(t), frame_id=msg.header.frame_id,
            pose=fg.Pose(position=fg.Vector3(), orientation=fg.Quaternion(w=1.0)),
            start_angle=msg.angle_min, end_angle=msg.angle_min + msg.angle_increment * max(n - 1, 0),
            ranges=ranges.tolist()))]
    if isinstance(msg, Odometry):
        out: list[tuple[str, Any]] = [(TF_TOPIC, frame_transform(odom_transform(msg), t))]
        if msg.latitude is not None and msg.longitude is not None:
            out.append((key.rsplit("/sensor/", 1)[0] + FIX_SUFFIX, fg.LocationFix(
                timestamp=stamp(t), frame_id="base", latitude=msg.latitude, longitude=msg.longitude,
                altitude=msg.altitude or 0.0)))
        return out
    if isinstance(msg, Calibration):
        return [(TF_TOPIC, frame_transform(tr, t)) for tr in calibration_transforms(msg, frames)]
    drawn = boxes(msg)
    if drawn or type(msg).__name__ in ("Clusters", "FusedObjects", "Openings"):
        out = [(key, fg.SceneUpdate(entities=[_entity(b, t) for b in drawn]))]
        if isinstance(msg, Report) and msg.latitude is not None and msg.longitude is not None:
            out.append((key + FIX_SUFFIX, fg.LocationFix(timestamp=stamp(t), frame_id="site",
                                                         latitude=msg.latitude, longitude=msg.longitude)))
        return out
    return []


@dataclass
class ExportStats:
    """What an export wrote (per target topic) and left out (per sarbot kind)."""

    written: Counter[str] = field(default_factory=Counter)
    skipped: Counter[str] = field(default_factory=Counter)

    def to_dict(self) -> dict[str, Any]:
        return {"written": dict(self.written), "skipped": dict(self.skipped),
                "messages": sum(self.written.values())}


def foxglove_messages(files: list[Path]) -> Iterator[tuple[int, int, str, Any, str]]:
    """(log_time, publish_time, topic, Foxglove message, sarbot kind) in recorded order."""
    frames = sensor_frames(files)
    for rec, msg in decoded(files):
        converted = convert(rec.key, msg, frames)
        if not converted:
            yield rec.log_time, rec.publish_time, "", None, rec.kind
        for topic, out in converted:
            yield rec.log_time, rec.publish_time, topic, out, rec.kind


def export_foxglove(files: list[Path], output: Path) -> ExportStats:
    """Write ``files`` as an MCAP of Foxglove schemas (protobuf), zstd-compressed."""
    stats = ExportStats()
    channels: dict[str, int] = {}
    schemas: dict[str, int] = {}
    seq: Counter[str] = Counter()
    with output.open("wb") as stream:
        writer = Writer(stream, compression=CompressionType.ZSTD)
        writer.start(profile="", library="sarbot export foxglove")
        for log_time, publish_time, topic, out, kind in foxglove_messages(files):
            if out is None:
                stats.skipped[kind] += 1
                continue
            schema = type(out).get_schema()
            if topic not in channels:
                if schema.name not in schemas:
                    schemas[schema.name] = writer.register_schema(schema.name, schema.encoding, schema.data)
                channels[topic] = writer.register_channel(topic, "protobuf", schemas[schema.name])
            writer.add_message(channels[topic], log_time=log_time, publish_time=publish_time,
                               data=out.encode(), sequence=seq[topic] & 0xFFFFFFFF)
            seq[topic] += 1
            stats.written[topic] += 1
        writer.finish()
    return stats
