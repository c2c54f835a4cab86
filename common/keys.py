"""The key space (DESIGN §3): every sarbot key expression is built and parsed here.

Robot ids, sensor names and service names are single chunks matching ``[a-z0-9_-]+``;
anything else is refused with :class:`InvalidKey`, which says which part is wrong.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

ROOT = "sar"
CENTER = "center"
_CHUNK = re.compile(r"^[a-z0-9_-]+$")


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


# --- robot-side keys -----------------------------------------------------------------

def camera_image(robot: str, cam: str = "front") -> str:
    return f"{_robot(robot)}/sensor/camera/{_chunk(cam, 'camera name')}/image"


def lidar3d_points(robot: str, lidar: str = "top") -> str:
    return f"{_robot(robot)}/sensor/lidar3d/{_chunk(lidar, 'lidar name')}/points"


def lidar2d_scan(robot: str, lidar: str = "front") -> str:
    return f"{_robot(robot)}/sensor/lidar2d/{_chunk(lidar, 'lidar name')}/scan"


def odom(robot: str) -> str:
    return f"{_robot(robot)}/sensor/odom"


def calib(robot: str) -> str:
    return f"{_robot(robot)}/calib"


def detections(robot: str) -> str:
    return f"{_robot(robot)}/perception/vision/detections"


def floor(robot: str) -> str:
    return f"{_robot(robot)}/perception/vision/floor"


def vision_debug(robot: str) -> str:
    return f"{_robot(robot)}/debug/vision/overlay"


def clusters(robot: str) -> str:
    return f"{_robot(robot)}/perception/lidar/clusters"


def grid(robot: str) -> str:
    return f"{_robot(robot)}/perception/lidar/grid"


def fused_objects(robot: str) -> str:
    return f"{_robot(robot)}/fusion/objects"


def openings(robot: str) -> str:
    return f"{_robot(robot)}/fusion/openings"


def report(robot: str, kind: str) -> str:
    from common.messages import REPORT_KINDS

    if kind not in REPORT_KINDS:
        raise InvalidKey(f"invalid report kind {kind!r}; one of {', '.join(REPORT_KINDS)}")
    return f"{_robot(robot)}/report/{kind}"


def reports(robot: str = "*") -> str:
    """All reports of one robot (``*``: of every robot)."""
    return f"{_robot(robot)}/report/**"


def alive(robot: str, service: str) -> str:
    return f"{_robot(robot)}/alive/{_chunk(service, 'service name')}"


def stats(robot: str, service: str) -> str:
    return f"{_robot(robot)}/stats/{_chunk(service, 'service name')}"


def all_alive() -> str:
    return f"{ROOT}/*/alive/*"


def all_stats() -> str:
    return f"{ROOT}/*/stats/*"


# --- control center ------------------------------------------------------------------

CENTER_QUERIES = (
    "robots", "victims", "obstacles", "openings", "areas", "hazards", "incidents", "map", "stats",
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
    ("sar/{robot}/sensor/camera/{cam}/image", "CompressedImage", "camera driver, replay",
     "JPEG camera frame"),
    ("sar/{robot}/sensor/lidar3d/{lidar}/points", "PointCloud", "lidar3d driver, replay",
     "float32 N×4 scan (x y z intensity), sensor frame"),
    ("sar/{robot}/sensor/lidar2d/{lidar}/scan", "LaserScan", "lidar2d driver, replay",
     "2D range scan"),
    ("sar/{robot}/sensor/odom", "Odometry", "odom driver, replay", "pose of base in the site frame"),
    ("sar/{robot}/calib", "Calibration", "the robot's calibration owner (driver or replay), queryable",
     "intrinsics and sensor transforms"),
    ("sar/{robot}/perception/vision/detections", "Detections", "vision",
     "detector boxes with image quality"),
    ("sar/{robot}/perception/vision/floor", "FloorAssessment", "vision",
     "floor accessibility and obstacles on it"),
    ("sar/{robot}/debug/vision/overlay", "CompressedImage", "vision (when enabled)",
     "annotated overlay image"),
    ("sar/{robot}/perception/lidar/clusters", "Clusters", "lidar",
     "clusters with ground/ceiling planes and hazards"),
    ("sar/{robot}/perception/lidar/grid", "TraversabilityGrid", "lidar", "traversability grid"),
    ("sar/{robot}/fusion/objects", "FusedObjects", "fusion", "fused, tracked objects"),
    ("sar/{robot}/fusion/openings", "Openings", "fusion", "doors/windows: open or closed, width"),
    ("sar/{robot}/report/{kind}", "Report", "fusion → uplink",
     "victim, obstacle, inaccessible, opening or hazard report"),
    ("sar/{robot}/alive/{service}", "liveliness token", "every service", "present while the service runs"),
    ("sar/{robot}/stats/{service}", "ServiceStats", "every service (queryable)", "counters and timings"),
    ("sar/center/ingest/{robot}", "Report → IngestAck", "center (queryable)",
     "a robot's uplink delivers a report; the reply comes after the commit"),
    ("sar/center/alive/{service}", "liveliness token", "center services", "present while they run"),
    ("sar/center/service/{service}/stats", "ServiceStats", "center services (queryable)",
     "counters and timings"),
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
