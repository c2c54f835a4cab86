"""The synthetic disaster site as a typed scene loaded from YAML.

A scene is a 2D floor plan (corridors, rooms, wall segments, doors cut into walls) with
3D things on it (obstacles, seeded debris piles, people lying or standing, partly collapsed
ceilings, holes), a robot path and the robot's sensor models. Coordinates are metres in the
``site`` frame (x, y on the floor, z up); angles in YAML are degrees (``*_deg`` fields).

Every error — bad YAML, a bad value, a door in a wall that does not exist — is a
:class:`SceneError` whose message names the file and the field, e.g.
``bad.yaml: doors[0].width: Input should be greater than 0``.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from common.messages import ID_PATTERN

#: Scene files shipped with the project.
SCENES_DIR = Path(__file__).resolve().parent / "scenes"

Variant = Literal["day", "night", "smoke"]
VARIANTS: tuple[str, ...] = ("day", "night", "smoke")
Side = Literal["north", "south", "east", "west"]
ALL_SIDES: tuple[Side, ...] = ("north", "south", "east", "west")
Vec2 = tuple[float, float]

#: ``sarbot eval scenarios``: paper 000's Table 2 situations → (scene file, variant).
SCENARIOS: dict[str, tuple[str, Variant]] = {
    "day": ("default.yaml", "day"),
    "night": ("default.yaml", "night"),
    "smoke": ("default.yaml", "smoke"),
    "overlapping-obstacles": ("overlapping-obstacles.yaml", "day"),
    "collapsed-ceiling": ("collapsed-ceiling.yaml", "day"),
}


class SceneError(ValueError):
    """A scene file is unreadable or invalid; the message names the file and the field."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


def _check_rect(v: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    if not (v[0] < v[2] and v[1] < v[3]):
        raise ValueError("rect must be [x_min, y_min, x_max, y_max] with x_min < x_max and "
                         "y_min < y_max")
    return v


def _check_color(v: tuple[float, float, float]) -> tuple[float, float, float]:
    if not all(0.0 <= c <= 1.0 for c in v):
        raise ValueError("colour components must be in 0..1")
    return v


#: Axis-aligned rectangle on the floor plan: ``[x_min, y_min, x_max, y_max]``.
Rect = Annotated[tuple[float, float, float, float], AfterValidator(_check_rect)]
#: RGB, each 0..1.
Color = Annotated[tuple[float, float, float], AfterValidator(_check_color)]


class GeoOrigin(_Model):
    """Geographic position of the site origin; the site frame is then ENU (x east, y north)."""

    latitude: float = Field(ge=-90, le=90)
    longitude: float = Field(ge=-180, le=180)
    altitude: float = 0.0


class Site(_Model):
    ceiling_height: float = Field(default=2.6, gt=0.5, le=20)
    wall_thickness: float = Field(default=0.15, gt=0.01, le=2)
    origin: GeoOrigin | None = None


class Area(_Model):
    """A room or corridor: a rectangle, and the sides that get a wall (``<id>.<side>``).

    A wall shared with a neighbour is listed on one of the two areas only. Along a wall,
    ``offset`` (for doors) runs from its west end (north/south walls) or its south end
    (east/west walls).
    """

    id: str = Field(min_length=1)
    rect: Rect
    walls: list[Side] = Field(default_factory=lambda: list(ALL_SIDES))
    ceiling_height: float | None = Field(default=None, gt=0.5, le=20)


class Wall(_Model):
    """A straight wall from ``from`` to ``to`` (its centre line), full height by default."""

    model_config = ConfigDict(populate_by_name=True)
    id: str = Field(min_length=1)
    start: Vec2 = Field(alias="from")
    end: Vec2 = Field(alias="to")
    thickness: float | None = Field(default=None, gt=0.01, le=2)
    height: float | None = Field(default=None, gt=0.1, le=20)


class Door(_Model):
    """A doorway of ``width`` cut into ``wall`` at ``offset`` (m from the wall's start).

    The leaf hangs on the ``hinge`` jamb and opens by ``open_angle_deg`` toward ``opens``
    (the side of the wall, looking from its start to its end). Closed, it fills the doorway.
    """

    id: str = Field(min_length=1)
    wall: str
    offset: float = Field(ge=0)
    width: float = Field(gt=0.1, le=5)
    height: float = Field(default=2.0, gt=0.3, le=10)
    state: Literal["open", "closed"]
    hinge: Literal["start", "end"] = "start"
    opens: Literal["left", "right"] = "left"
    open_angle_deg: float = Field(default=90.0, ge=10, le=180)
    leaf_thickness: float = Field(default=0.04, gt=0.005, le=0.3)
    color: Color = (0.48, 0.32, 0.18)


class Obstacle(_Model):
    """A box on the floor (chair, desk, a locker knocked over, a slab of debris).

    ``size`` is length (along yaw), width, height before tilting; unless ``z`` is given the
    box rests on the floor (its lowest corner at z = 0).
    """

    id: str = Field(min_length=1)
    kind: str = "debris"
    center: Vec2
    z: float | None = None
    size: tuple[float, float, float]
    yaw_deg: float = 0.0
    roll_deg: float = 0.0
    pitch_deg: float = 0.0
    color: Color | None = None
    reflectivity: float = Field(default=0.5, ge=0, le=1)

    @field_validator("size")
    @classmethod
    def _positive(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if min(v) <= 0:
            raise ValueError("size components must be > 0")
        return v


class DebrisPile(_Model):
    """``count`` seeded, tilted, overlapping boxes within ``radius`` of ``center``."""

    id: str = Field(min_length=1)
    center: Vec2
    radius: float = Field(gt=0, le=10)
    count: int = Field(ge=1, le=200)
    size: tuple[float, float] = Field(default=(0.2, 0.7), description="min, max edge (m)")
    max_tilt_deg: float = Field(default=35.0, ge=0, le=90)

    @field_validator("size")
    @classmethod
    def _sizes(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not 0 < v[0] <= v[1]:
            raise ValueError("size must be [min, max] with 0 < min <= max")
        return v


class Person(_Model):
    """A person needing rescue; ``position`` is the middle of the body on the floor."""

    id: str = Field(min_length=1)
    pose: Literal["standing", "lying"]
    position: Vec2
    heading_deg: float = Field(default=0.0,
                               description="where the face (standing) or head (lying) points")
    height: float = Field(default=1.75, ge=0.8, le=2.2)
    shirt: Color | None = None
    trousers: Color | None = None


class Collapse(_Model):
    """A partly collapsed ceiling over ``rect``: a slab hanging from the ``hinge`` side at
    ceiling height down to ``clearance`` above the floor on the opposite side, with a seeded
    rubble pile under its low edge."""

    id: str = Field(min_length=1)
    rect: Rect
    hinge: Side = "west"
    clearance: float = Field(default=0.4, ge=0.0)
    thickness: float = Field(default=0.2, gt=0.02, le=1)
    rubble: int = Field(default=8, ge=0, le=200)


class Hole(_Model):
    """A hole in the floor over ``rect``; the floor below is ``depth`` lower."""

    id: str = Field(min_length=1)
    rect: Rect
    depth: float = Field(default=3.0, gt=0.1, le=50)


class Look(_Model):
    """On reaching ``waypoint``, turn to ``yaw_deg`` (site frame) and stay ``dwell_s``."""

    waypoint: int = Field(ge=0)
    yaw_deg: float
    dwell_s: float = Field(default=1.0, ge=0, le=3600)


class RobotPath(_Model):
    """Waypoints driven at ``speed``; the robot turns in place at ``turn_rate_deg`` to each
    leg's heading and for each look."""

    waypoints: list[Vec2] = Field(min_length=2)
    speed: float = Field(default=0.5, gt=0, le=5)
    turn_rate_deg: float = Field(default=45.0, gt=0, le=720)
    start_yaw_deg: float | None = None
    looks: list[Look] = Field(default_factory=list)
    dwell_s: float = Field(default=0.0, ge=0, le=3600, description="stay at the end")

    @model_validator(mode="after")
    def _looks(self) -> RobotPath:
        for look in self.looks:
            if look.waypoint >= len(self.waypoints):
                raise ValueError(f"a look at waypoint {look.waypoint}, but there are only "
                                 f"{len(self.waypoints)} waypoints")
        return self

    @field_validator("waypoints")
    @classmethod
    def _distinct(cls, v: list[Vec2]) -> list[Vec2]:
        for i in range(1, len(v)):
            if math.dist(v[i - 1], v[i]) < 1e-6:
                raise ValueError(f"waypoints {i - 1} and {i} are the same point")
        return v


class Robot(_Model):
    width: float = Field(default=0.5, gt=0.05, le=5)
    height: float = Field(default=0.65, gt=0.05, le=5)


class Mount(_Model):
    """Sensor pose on the robot, relative to ``base`` (the 3D LiDAR frame)."""

    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_deg: float = 0.0
    pitch_deg: float = Field(default=0.0, description="positive looks down")
    roll_deg: float = 0.0


class Camera(_Model):
    """Pinhole camera; intrinsics from ``fx, fy, cx, cy`` or else from ``hfov_deg``."""

    name: str = Field(default="front", pattern=ID_PATTERN)
    width: int = Field(default=640, ge=16, le=8192)
    height: int = Field(default=480, ge=16, le=8192)
    hfov_deg: float = Field(default=90.0, gt=5, lt=170)
    fx: float | None = Field(default=None, gt=0)
    fy: float | None = Field(default=None, gt=0)
    cx: float | None = None
    cy: float | None = None
    mount: Mount = Mount(position=(0.05, 0.0, -0.12), pitch_deg=10.0)
    render_scale: int = Field(default=2, ge=1, le=8, description="ray-cast at 1/scale, then resize")
    jpeg_quality: int = Field(default=90, ge=10, le=100)
    noise_sigma: float = Field(default=2.0, ge=0, le=50, description="sensor noise, 8-bit levels")


class Lidar3D(_Model):
    """A low-cost spinning 3D LiDAR; ``base`` is its frame, ``height`` its mount above the floor."""

    name: str = Field(default="top", pattern=ID_PATTERN)
    height: float = Field(default=0.55, gt=0.05, le=5)
    rings: int = Field(default=16, ge=1, le=256)
    vfov_deg: tuple[float, float] = (-15.0, 15.0)
    azimuth_step_deg: float = Field(default=0.4, gt=0.01, le=10)
    range_min: float = Field(default=0.3, ge=0)
    range_max: float = Field(default=20.0, gt=0.5, le=500)
    noise_sigma: float = Field(default=0.02, ge=0, le=1)
    dropout: float = Field(default=0.01, ge=0, lt=1)

    @model_validator(mode="after")
    def _ranges(self) -> Lidar3D:
        if not self.vfov_deg[0] < self.vfov_deg[1] or max(map(abs, self.vfov_deg)) >= 90:
            raise ValueError("vfov_deg must be [low, high] with -90 < low < high < 90")
        if self.range_min >= self.range_max:
            raise ValueError("range_min must be below range_max")
        return self


class Lidar2D(_Model):
    """A 2D scanning LiDAR (RPLidar-A2-like by default: 360°, 0.15–12 m)."""

    name: str = Field(default="front", pattern=ID_PATTERN)
    mount: Mount = Mount(position=(0.08, 0.0, -0.25))
    beams: int = Field(default=720, ge=2, le=100000)
    fov_deg: float = Field(default=360.0, gt=1, le=360)
    range_min: float = Field(default=0.15, ge=0)
    range_max: float = Field(default=12.0, gt=0.5, le=500)
    noise_sigma: float = Field(default=0.01, ge=0, le=1)
    dropout: float = Field(default=0.0, ge=0, lt=1)

    @model_validator(mode="after")
    def _ranges(self) -> Lidar2D:
        if self.range_min >= self.range_max:
            raise ValueError("range_min must be below range_max")
        return self


class OdometryNoise(_Model):
    """Wheel/gyro dead reckoning: relative speed noise, yaw-rate noise and a constant gyro bias."""

    speed_sigma: float = Field(default=0.02, ge=0, le=1, description="relative, per step")
    yaw_rate_sigma: float = Field(default=0.005, ge=0, le=1, description="rad/s, per step")
    yaw_rate_bias_sigma: float = Field(default=0.0005, ge=0, le=1, description="rad/s, per run")


class Sensors(_Model):
    camera: Camera = Camera()
    lidar3d: Lidar3D = Lidar3D()
    lidar2d: Lidar2D = Lidar2D()
    odometry: OdometryNoise = OdometryNoise()


class Night(_Model):
    exposure: float = Field(default=0.03, gt=0, le=1, description="light reaching the sensor")
    noise_sigma: float = Field(default=2.5, ge=0, le=50)


class Smoke(_Model):
    extinction: float = Field(default=0.6, gt=0, le=20, description="camera, 1/m (Koschmieder)")
    airlight: float = Field(default=0.78, ge=0, le=1)
    lidar_spurious_prob: float = Field(default=0.08, ge=0, le=1)
    spurious_range: tuple[float, float] = (0.3, 2.5)

    @field_validator("spurious_range")
    @classmethod
    def _order(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not 0 <= v[0] < v[1]:
            raise ValueError("spurious_range must be [near, far] with 0 <= near < far")
        return v


class Conditions(_Model):
    night: Night = Night()
    smoke: Smoke = Smoke()


class Scene(_Model):
    name: str = "scene"
    description: str = ""
    seed: int = Field(default=0, ge=0, lt=2**63)
    variant: Variant = "day"
    start_time: float = Field(default=1_700_000_000.0, ge=0, description="sensor time of frame 0")
    rate_hz: float = Field(default=10.0, gt=0, le=100)
    site: Site = Site()
    corridors: list[Area] = Field(default_factory=list)
    rooms: list[Area] = Field(default_factory=list)
    walls: list[Wall] = Field(default_factory=list)
    doors: list[Door] = Field(default_factory=list)
    obstacles: list[Obstacle] = Field(default_factory=list)
    debris: list[DebrisPile] = Field(default_factory=list)
    people: list[Person] = Field(default_factory=list)
    collapses: list[Collapse] = Field(default_factory=list)
    holes: list[Hole] = Field(default_factory=list)
    path: RobotPath
    robot: Robot = Robot()
    sensors: Sensors = Sensors()
    conditions: Conditions = Conditions()
    source: str = Field(default="", description="file it was loaded from (set by load_scene)")

    def with_variant(self, variant: str) -> Scene:
        """The same scene under other conditions (day, night or smoke)."""
        if variant not in VARIANTS:
            raise SceneError(f"{self.source or self.name}: variant: {variant!r} is not one of "
                             f"{', '.join(VARIANTS)}")
        return self.model_copy(update={"variant": variant})

    def areas(self) -> Iterator[tuple[str, Area]]:
        """Every area with its kind (``corridor`` or ``room``)."""
        for a in self.corridors:
            yield "corridor", a
        for a in self.rooms:
            yield "room", a

    def wall_segments(self) -> dict[str, tuple[Vec2, Vec2, float, float]]:
        """Every wall by id: (start, end, thickness, height), area walls included."""
        out: dict[str, tuple[Vec2, Vec2, float, float]] = {}
        th, h = self.site.wall_thickness, self.wall_height()
        for _, a in self.areas():
            x0, y0, x1, y1 = a.rect
            ends = {"south": ((x0, y0), (x1, y0)), "north": ((x0, y1), (x1, y1)),
                    "west": ((x0, y0), (x0, y1)), "east": ((x1, y0), (x1, y1))}
            for side in a.walls:
                out[f"{a.id}.{side}"] = (*ends[side], th, h)
        for w in self.walls:
            out[w.id] = (w.start, w.end, w.thickness or th, w.height or h)
        return out

    def wall_height(self) -> float:
        """Walls reach the highest ceiling of the site."""
        return max([self.site.ceiling_height] + [a.ceiling_height or 0.0 for _, a in self.areas()])


def _entity_ids(scene: Scene) -> Iterator[tuple[str, str]]:
    for field in ("corridors", "rooms", "walls", "doors", "obstacles", "debris", "people",
                  "collapses", "holes"):
        for i, item in enumerate(getattr(scene, field)):
            yield f"{field}[{i}].id", item.id


def check_scene(scene: Scene) -> list[tuple[str, str]]:
    """Consistency checks pydantic cannot do field by field: (field, problem) pairs."""
    problems: list[tuple[str, str]] = []
    seen: dict[str, str] = {}
    for field, ident in _entity_ids(scene):
        if ident in seen:
            problems.append((field, f"id {ident!r} is already used by {seen[ident]}"))
        else:
            seen[ident] = field
    walls = scene.wall_segments()
    spans: dict[str, list[tuple[float, float, str]]] = {}
    for i, d in enumerate(scene.doors):
        if d.wall not in walls:
            problems.append((f"doors[{i}].wall", f"no wall {d.wall!r}; walls are: "
                             f"{', '.join(sorted(walls)) or 'none'}"))
            continue
        start, end, _, height = walls[d.wall]
        length = math.dist(start, end)
        if d.offset + d.width > length + 1e-9:
            problems.append((f"doors[{i}].offset", f"door {d.id!r} ends at "
                             f"{d.offset + d.width:.2f} m, past the end of wall {d.wall!r} "
                             f"({length:.2f} m long)"))
        if d.height > height:
            problems.append((f"doors[{i}].height", f"door {d.id!r} is higher than its wall"))
        for a, b, other in spans.get(d.wall, []):
            if d.offset < b and a < d.offset + d.width:
                problems.append((f"doors[{i}].offset", f"door {d.id!r} overlaps door {other!r}"))
        spans.setdefault(d.wall, []).append((d.offset, d.offset + d.width, d.id))
    for i, c in enumerate(scene.collapses):
        if c.clearance >= scene.site.ceiling_height:
            problems.append((f"collapses[{i}].clearance", "clearance must be below the ceiling"))
    cam = scene.sensors.camera
    if (cam.fx is None) != (cam.fy is None):
        problems.append(("sensors.camera.fx", "give both fx and fy, or neither (then hfov_deg)"))
    return problems


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """Deep merge of mappings; any other value (lists included) in ``over`` replaces."""
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _read_yaml(path: Path, depth: int = 0) -> dict[str, Any]:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise SceneError(f"{path}: cannot read scene: {exc.strerror or exc}") from exc
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f":{mark.line + 1}:{mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise SceneError(f"{path}{where}: invalid YAML: {problem}") from exc
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise SceneError(f"{path}: a scene must be a mapping, not {type(data).__name__}")
    parent = data.pop("extends", None)
    if parent is None:
        return data
    if not isinstance(parent, str):
        raise SceneError(f"{path}: extends: must be a file name")
    if depth >= 8:
        raise SceneError(f"{path}: extends: nested more than 8 deep (a cycle?)")
    try:
        base = _read_yaml(path.parent / parent, depth + 1)
    except SceneError as exc:
        raise SceneError(f"{path}: extends: {exc}") from None
    return _merge(base, data)


def _field(loc: tuple[int | str, ...]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "(scene)"


def parse_scene(data: dict[str, Any], source: str) -> Scene:
    """Validate a scene mapping; ``source`` names it in error messages."""
    data = {"name": Path(source).stem or "scene", **data, "source": source}
    try:
        scene = Scene.model_validate(data)
    except ValidationError as exc:
        lines = [f"{source}: {_field(e['loc'])}: {e['msg']}" for e in exc.errors()]
        raise SceneError("\n".join(lines)) from None
    problems = check_scene(scene)
    if problems:
        raise SceneError("\n".join(f"{source}: {field}: {msg}" for field, msg in problems))
    return scene


def load_scene(path: str | Path, variant: str | None = None) -> Scene:
    """Read and validate a scene file (``extends:`` another file is merged first).

    A bare name such as ``default`` or ``default.yaml`` that is not a file here is looked
    up in :data:`SCENES_DIR`.
    """
    p = Path(path)
    if not p.exists() and not p.is_absolute() and len(p.parts) == 1:
        shipped = SCENES_DIR / (p.name if p.suffix else f"{p.name}.yaml")
        if shipped.exists():
            p = shipped
    scene = parse_scene(_read_yaml(p), str(p))
    return scene.with_variant(variant) if variant else scene


def scenario(name: str) -> Scene:
    """The scene of one of paper 000's Table 2 situations (:data:`SCENARIOS`)."""
    if name not in SCENARIOS:
        raise SceneError(f"unknown scenario {name!r}; known: {', '.join(SCENARIOS)}")
    file, variant = SCENARIOS[name]
    return load_scene(SCENES_DIR / file, variant)
