"""Reports for the control center: what they say, their ids, and the victim's picture.

A report id is ``<robot>:<run>:<kind>:<n>``: ``run`` is a random token drawn when the
service starts and ``n`` counts that run's reports of the kind, so ids never repeat, even
across restarts (the center stores a report once per id; a reused id would silently hide a
new victim), while re-sending the same report keeps its id.
"""

from __future__ import annotations

import uuid
from collections import deque

import cv2
import numpy as np

from common.messages import (
    MAX_VICTIM_IMAGE,
    Box2D,
    CompressedImage,
    FloorAssessment,
    FusedObject,
    Hazard,
    Header,
    Opening,
    Report,
    ReportKind,
    Vec3,
    VictimEvidence,
    VictimState,
)

#: How a victim's description names its sources.
SOURCE_NAMES = {"camera": "camera", "lidar3d": "3D LiDAR", "lidar2d": "2D LiDAR"}


class ImageBuffer:
    """The last few camera frames, to crop a victim from the frame its detection came from."""

    def __init__(self, size: int) -> None:
        self._frames: deque[CompressedImage] = deque(maxlen=size)

    def add(self, image: CompressedImage) -> None:
        self._frames.append(image)

    def nearest(self, stamp: float) -> CompressedImage | None:
        if not self._frames:
            return None
        return min(self._frames, key=lambda f: abs(f.header.stamp - stamp))


def crop_jpeg(image: CompressedImage, box: Box2D, box_size: tuple[int, int], margin: float,
              quality: int, max_side: int = 320, max_bytes: int = MAX_VICTIM_IMAGE) -> bytes | None:
    """JPEG of ``box`` (pixels of an image of ``box_size`` = (w, h)) cut from ``image``,
    enlarged by ``margin`` of its size each side, scaled down to ``max_side`` pixels and
    re-encoded at lower quality until it fits ``max_bytes`` (a report stays small on a thin
    link); None if the frame cannot be decoded or the crop cannot be made that small."""
    frame = cv2.imdecode(np.frombuffer(image.data, np.uint8), cv2.IMREAD_COLOR)
    if frame is None:
        return None
    h, w = frame.shape[:2]
    sx, sy = w / max(box_size[0], 1), h / max(box_size[1], 1)
    x1, y1, x2, y2 = box
    mx, my = (x2 - x1) * margin, (y2 - y1) * margin
    c0, c1 = int(max(0, (x1 - mx) * sx)), int(min(w, (x2 + mx) * sx + 1))
    r0, r1 = int(max(0, (y1 - my) * sy)), int(min(h, (y2 + my) * sy + 1))
    if c1 - c0 < 2 or r1 - r0 < 2:
        return None
    crop = frame[r0:r1, c0:c1]
    scale = max_side / max(crop.shape[:2])
    if scale < 1.0:
        crop = cv2.resize(crop, (max(2, round(crop.shape[1] * scale)), max(2, round(crop.shape[0] * scale))),
                          interpolation=cv2.INTER_AREA)
    for q in range(quality, 9, -15):
        ok, jpeg = cv2.imencode(".jpg", crop, [cv2.IMWRITE_JPEG_QUALITY, q])
        if ok and len(jpeg) <= max_bytes:
            return jpeg.tobytes()
    return None


class Reporter:
    """Builds :class:`Report` messages with unique ids for one robot's fusion run."""

    def __init__(self, robot_id: str, run_id: str | None = None) -> None:
        self.robot_id = robot_id
        self.run_id = run_id or uuid.uuid4().hex[:12]
        self._count: dict[str, int] = {}

    def next_id(self, kind: str) -> str:
        n = self._count.get(kind, 0) + 1
        self._count[kind] = n
        return f"{self.robot_id}:{self.run_id}:{kind}:{n}"

    def _report(self, kind: ReportKind, header: Header, **fields: object) -> Report:
        return Report(header=header, report_id=self.next_id(kind), kind=kind, **fields)

    def victim(self, obj: FusedObject, header: Header, state: VictimState, evidence: VictimEvidence,
               image: bytes | None) -> Report:
        """A victim's state with what it rests on; ``image`` is the best crop so far."""
        how = " + ".join(SOURCE_NAMES[s] for s in evidence.sources) or "nothing"
        conf = obj.victim_confidence or obj.confidence
        return self._report(
            "victim", header, label=obj.label, confidence=conf, position_site=obj.position_site,
            track_id=obj.track_id, image=image, state=state, evidence=evidence,
            description=(f"{state} person needing rescue ({how}; {evidence.person_sightings} of "
                         f"{evidence.sightings} scans, {evidence.viewpoints} viewpoints), "
                         f"{obj.distance:.1f} m from the robot"),
            details={"distance_m": round(obj.distance, 3), "sources": "+".join(evidence.sources),
                     "possible": obj.possible_victim},
        )

    def obstacle(self, obj: FusedObject, header: Header) -> Report:
        l, w, h = obj.box_size
        return self._report(
            "obstacle", header, label=obj.label, confidence=obj.confidence,
            position_site=obj.position_site, track_id=obj.track_id,
            description=f"{obj.label} {l:.1f}×{w:.1f}×{h:.1f} m, {obj.distance:.1f} m from the robot",
            details={"length_m": round(l, 3), "width_m": round(w, 3), "height_m": round(h, 3),
                     "distance_m": round(obj.distance, 3), "sources": "+".join(obj.sources)},
        )

    def opening(self, opening: Opening, header: Header) -> Report:
        return self._report(
            "opening", header, label=opening.kind, confidence=opening.confidence,
            position_site=opening.position_site, track_id=opening.track_id, state=opening.state,
            width=opening.width,
            description=(f"{opening.kind} {opening.state}, {opening.width:.2f} m wide, "
                         f"{'passable' if opening.passable else 'not passable'}"),
            details={"passable": opening.passable, "distance_m": round(opening.distance, 3)},
        )

    def inaccessible(self, floor: FloorAssessment, position_site: Vec3, header: Header) -> Report:
        return self._report(
            "inaccessible", header, label=floor.shape or "blocked", confidence=floor.confidence,
            position_site=position_site,
            description=f"area ahead not accessible ({floor.reason or floor.shape or 'floor'})",
            details={"floor_fraction": round(floor.floor_fraction, 3), "source": floor.source},
        )

    def hazard(self, hazard: Hazard, position_site: Vec3, track_id: int, header: Header) -> Report:
        details: dict[str, float | int | str | bool] = {"extent_m": round(hazard.extent, 3)}
        if hazard.clearance_m is not None:
            details["clearance_m"] = round(hazard.clearance_m, 3)
        return self._report(
            "hazard", header, label=hazard.kind, confidence=hazard.severity,
            position_site=position_site, track_id=track_id,
            description=hazard.description or hazard.kind.replace("_", " "), details=details,
        )
