"""The key space (DESIGN §3): every sarbot key expression is built and parsed here.

Robot ids, sensor names and service names are single chunks matching ``[a-z0-9_-]+``;
anything else is refused with :class:`InvalidKey`, which says which part is wrong.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, replace
from typing import Generic, Literal, TypeVar

from common.messages import (
    ID_PATTERN,
    REPORT_KINDS,
    Calibration,
    Clusters,
    CompressedImage,
    Detections,
    FloorAssessment,
    FusedObjects,
    LaserScan,
    Message,
    Odometry,
    Openings,
    PointCloud,
    Report,
    ServiceStats,
    StoreChanged,
    TraversabilityGrid,
)

ROOT = "sar"
CENTER = "center"
_CHUNK = re.compile(ID_PATTERN)
M = TypeVar("M", bound=Message)
#: ``sensor``: drop under congestion, express; ``state``: the same for small sensor streams
#: (odometry, 2D scans), one priority above the bulk ones so a point cloud or an image filling
#: the transmit queue never pushes them out; ``events``: block, reliable (see common.node).
QoS = Literal["sensor", "state", "events"]


class InvalidKey(ValueError):
    """A robot id, name or key does not fit the key space."""


def check_id(value: str, what: str = "robot id") -> str:
    """Return ``value`` if it is a valid single chunk, else raise :class:`InvalidKey`."""
    if not isinstance(value, str) or not _CHUNK.match(value):
        raise InvalidKey(
            f"invalid {what} {value!r}: use lower-case letters, digits, '_' or '-' "
            "(one key chunk, no '/', '*', '$', '?' or spaces)"
        )
    if value == CENTER and what == "robot id":
        raise InvalidKey("'center' is reserved for the control center and cannot be a robot id")
    return value


def _chunk(value: str, what: str) -> str:
    """A chunk for a key builder: a valid id, or ``*`` to subscribe to all of them."""
    return value if value == "*" else check_id(value, what)


def _robot(robot: str) -> str:
    return f"{ROOT}/{_chunk(robot, 'robot id')}"


# --- typed topics ------------------------------------------------------------------

#: What each ``{name}`` chunk of a pattern is, for error messages.
_PART_NAMES = {"robot": "robot id", "cam": "camera name", "lidar": "lidar name",
               "service": "service name", "kind": "report kind"}


@dataclass(frozen=True)
class Topic(Generic[M]):
    """One typed key of the space: its pattern and message kind, declared once (KEY_TABLE).

    ``key(robot=..., cam=...)`` fills the pattern's ``{name}`` chunks (``*`` subscribes to
    all of them); services declare publishers and subscriptions with topics, so a key and
    the kind it carries never drift apart. ``qos`` is how the topic is published.
    """

    pattern: str
    kind: type[M]
    producer: str
    doc: str
    qos: QoS = "sensor"

    @property
    def parts(self) -> tuple[str, ...]:
        return tuple(c[1:-1] for c in self.pattern.split("/") if c.startswith("{"))

    def bind(self, **parts: str) -> Topic[M]:
        """This topic with some ``{name}`` chunks filled (``bind(lidar="*")``)."""
        unknown = sorted(set(parts) - set(self.parts))
        if unknown:
            raise InvalidKey(f"{self.pattern}: unknown part(s) {', '.join(unknown)}")
        out = []
        for chunk in self.pattern.split("/"):
            name = chunk[1:-1]
            if chunk.startswith("{") and name in parts:
                what = _PART_NAMES.get(name, name)
                chunk = _report_kind(parts[name]) if name == "kind" else _chunk(parts[name], what)
            out.append(chunk)
        return replace(self, pattern="/".join(out))

    def key(self, **parts: str) -> str:
        """The key expression with every ``{name}`` filled; InvalidKey names a bad part."""
        bound = self.bind(**parts)
        if bound.parts:
            raise InvalidKey(f"{self.pattern}: missing part(s) {', '.join(bound.parts)}")
        return bound.pattern

    def row(self) -> tuple[str, str, str, str]:
        """This topic's KEY_TABLE row."""
        return self.pattern, self.kind.KIND, self.producer, self.doc


def _report_kind(kind: str) -> str:
    if kind != "*" and kind not in REPORT_KINDS:
        raise InvalidKey(f"invalid report kind {kind!r}; one of {', '.join(REPORT_KINDS)}")
    return kind


CAMERA_IMAGE = Topic("sar/{robot}/sensor/camera/{cam}/image", CompressedImage,
                     "camera driver, replay", "JPEG camera frame")
LIDAR3D_POINTS = Topic("sar/{robot}/sensor/lidar3d/{lidar}/points", PointCloud,
                       "lidar3d driver, replay", "float32 N×4 scan (x y z intensity), sensor frame")
LIDAR2D_SCAN = Topic("sar/{robot}/sensor/lidar2d/{lidar}/scan", LaserScan,
                     "lidar2d driver, replay", "2D range scan", qos="state")
ODOM = Topic("sar/{robot}/sensor/odom", Odometry, "odom driver, replay",
             "pose of base in the site frame", qos="state")
#: How each sensor kind is published (replay publishes recordings the way the drivers do).
SENSOR_QOS: dict[type[Message], QoS] = {
    t.kind: t.qos for t in (CAMERA_IMAGE, LIDAR3D_POINTS, LIDAR2D_SCAN, ODOM)}
CALIB = Topic("sar/{robot}/calib", Calibration,
              "the robot's calibration owner (driver or replay), queryable",
              "intrinsics and sensor transforms")
DETECTIONS = Topic("sar/{robot}/perception/vision/detections", Detections, "vision",
                   "detector boxes with image quality")
FLOOR = Topic("sar/{robot}/perception/vision/floor", FloorAssessment, "vision",
              "floor accessibility and obstacles on it")
VISION_DEBUG = Topic("sar/{robot}/debug/vision/overlay", CompressedImage, "vision (when enabled)",
                     "annotated overlay image")
CLUSTERS = Topic("sar/{robot}/perception/lidar/clusters", Clusters, "lidar",
                 "clusters with ground/ceiling planes and hazards")
GRID = Topic("sar/{robot}/perception/lidar/grid", TraversabilityGrid, "lidar", "traversability grid")
FUSED_OBJECTS = Topic("sar/{robot}/fusion/objects", FusedObjects, "fusion", "fused, tracked objects")
OPENINGS = Topic("sar/{robot}/fusion/openings", Openings, "fusion",
                 "doors/windows: open or closed, width")
REPORT = Topic("sar/{robot}/report/{kind}", Report, "fusion → uplink",
               "victim, obstacle, inaccessible, opening or hazard report", qos="events")
STATS = Topic("sar/{robot}/stats/{service}", ServiceStats, "every service (queryable)",
              "counters and timings")
CENTER_EVENTS = Topic("sar/center/events", StoreChanged, "center",
                      "what the center answers changed (a commit, a robot's path)", qos="events")


# --- robot-side keys -----------------------------------------------------------------

def camera_image(robot: str, cam: str = "front") -> str:
    return CAMERA_IMAGE.key(robot=robot, cam=cam)


def lidar3d_points(robot: str, lidar: str = "top") -> str:
    return LIDAR3D_POINTS.key(robot=robot, lidar=lidar)


def lidar2d_scan(robot: str, lidar: str = "front") -> str:
    return LIDAR2D_SCAN.key(robot=robot, lidar=lidar)


def odom(robot: str) -> str:
    return ODOM.key(robot=robot)


def calib(robot: str) -> str:
    return CALIB.key(robot=robot)


def detections(robot: str) -> str:
    return DETECTIONS.key(robot=robot)


def floor(robot: str) -> str:
    return FLOOR.key(robot=robot)


def vision_debug(robot: str) -> str:
    return VISION_DEBUG.key(robot=robot)


def clusters(robot: str) -> str:
    return CLUSTERS.key(robot=robot)


def grid(robot: str) -> str:
    return GRID.key(robot=robot)


def fused_objects(robot: str) -> str:
    return FUSED_OBJECTS.key(robot=robot)


def openings(robot: str) -> str:
    return OPENINGS.key(robot=robot)


def report(robot: str, kind: str) -> str:
    if kind == "*":
        raise InvalidKey(f"invalid report kind {kind!r}; one of {', '.join(REPORT_KINDS)}")
    return REPORT.key(robot=robot, kind=kind)


def reports(robot: str = "*") -> str:
    """All reports of one robot (``*``: of every robot)."""
    return f"{_robot(robot)}/report/**"


def alive(robot: str, service: str) -> str:
    return f"{_robot(robot)}/alive/{_chunk(service, 'service name')}"


def stats(robot: str, service: str) -> str:
    return STATS.key(robot=robot, service=service)


def all_alive() -> str:
    return f"{ROOT}/*/alive/*"


# --- control center ------------------------------------------------------------------

CENTER_QUERIES = (
    "robots", "victims", "obstacles", "openings", "areas", "hazards", "incidents", "map", "stats",
    "tracks",
)


def center(name: str, *rest: str) -> str:
    """``sar/center/<name>[/<rest>...]``, e.g. ``center("robots", "r1")``."""
    if name not in CENTER_QUERIES and name not in ("ingest", "alive", "service"):
        raise InvalidKey(f"unknown center key {name!r}; one of {', '.join(CENTER_QUERIES)}")
    parts = [check_id(p, "center key part") for p in rest]
    return "/".join([ROOT, CENTER, name, *parts])


def center_ingest(robot: str = "*") -> str:
    """Where a robot's uplink delivers its reports: one key per robot, so the server's access
    control lets a robot deliver only as itself (``*``: the center's queryable)."""
    return f"{ROOT}/{CENTER}/ingest/{_chunk(robot, 'robot id')}"


def center_alive(service: str = "center") -> str:
    return f"{ROOT}/{CENTER}/alive/{_chunk(service, 'service name')}"


def center_stats(service: str = "center") -> str:
    return f"{ROOT}/{CENTER}/service/{_chunk(service, 'service name')}/stats"


# --- parsing -------------------------------------------------------------------------


@dataclass(frozen=True)
class ParsedKey:
    """What a concrete key names: the robot (or ``center``), the key's pattern, and its parts."""

    robot: str
    pattern: str
    parts: dict[str, str]


#: Every key of the space: pattern (``{name}`` marks a chunk), message kind, producer, doc.
#: ``docs/key-space.md`` is checked against this table by the tests.
KEY_TABLE: tuple[tuple[str, str, str, str], ...] = (
    *(t.row() for t in (CAMERA_IMAGE, LIDAR3D_POINTS, LIDAR2D_SCAN, ODOM, CALIB, DETECTIONS,
                        FLOOR, VISION_DEBUG, CLUSTERS, GRID, FUSED_OBJECTS, OPENINGS, REPORT)),
    ("sar/{robot}/alive/{service}", "liveliness token", "every service", "present while the service runs"),
    STATS.row(),
    ("sar/center/ingest/{robot}", "Report → IngestAck", "center (queryable)",
     "a robot's uplink delivers a report; the reply comes after the commit"),
    ("sar/center/alive/{service}", "liveliness token", "center services", "present while they run"),
    ("sar/center/service/{service}/stats", "ServiceStats", "center services (queryable)",
     "counters and timings"),
    CENTER_EVENTS.row(),
    *(
        (f"sar/center/{name}", "JSON", "center (queryable)", f"control-center query: {name}")
        for name in CENTER_QUERIES
    ),
    ("sar/center/robots/{robot}", "JSON", "center (queryable)", "one robot's state"),
)


def _pattern_regex(pattern: str) -> re.Pattern[str]:
    out = "^"
    for chunk in pattern.split("/"):
        if chunk.startswith("{"):
            out += f"(?P<{chunk[1:-1]}>[a-z0-9_-]+)/"
        else:
            out += re.escape(chunk) + "/"
    return re.compile(out[:-1] + "$")


_PARSERS = [(p, _pattern_regex(p)) for p, *_ in KEY_TABLE]


def parse(key: str) -> ParsedKey:
    """Identify a concrete key; raises :class:`InvalidKey` for keys outside the space."""
    for pattern, rx in _PARSERS:
        m = rx.match(key)
        if m:
            parts = m.groupdict()
            robot = parts.get("robot", CENTER if key.startswith(f"{ROOT}/{CENTER}/") else "")
            if robot != CENTER:
                check_id(robot)
            return ParsedKey(robot=robot, pattern=pattern, parts=parts)
    raise InvalidKey(f"{key!r} is not a sarbot key (see docs/key-space.md)")


def kind_for(key: str) -> str | None:
    """The message kind a concrete key carries, or None for tokens and JSON queries."""
    pattern = parse(key).pattern
    for p, kind, *_ in KEY_TABLE:
        if p == pattern:
            return kind if kind[0].isupper() and " " not in kind and kind != "JSON" else None
    return None
