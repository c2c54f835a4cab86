"""Ground truth of a synthetic site: what is where, what the robot can reach, and per frame
what each sensor actually saw.

Reachability is computed, not declared: solids are rasterised into a floor grid by casting
a vertical ray up from every cell (anything below the robot's height blocks it; holes block
too), the grid is inflated by half the robot's width and flood-filled from the start of the
path. A door is accessible when it is open, wider than the robot and its doorway is in the
reached region; an area is accessible when most of its free floor is reached.
"""

from __future__ import annotations

import math
from typing import Any, Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator
from scipy import ndimage

from services.sim.raycast import cast
from services.sim.scene import GeoOrigin, Scene
from services.sim.world import World

Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]

#: Per-frame "floor ahead accessible": the robot can drive this far straight ahead.
FLOOR_AHEAD_M = 2.0
#: Free distance ahead is searched up to this far.
FREE_AHEAD_MAX_M = 8.0
#: An area is accessible when at least this share of its free floor is reached.
AREA_REACHED_SHARE = 0.5

_WGS84_A = 6378137.0
_WGS84_E2 = 6.69437999014e-3


def to_geo(origin: GeoOrigin, x: float, y: float) -> tuple[float, float]:
    """Latitude/longitude of site point (x east, y north of ``origin``), WGS84 local tangent."""
    lat0 = math.radians(origin.latitude)
    s = 1 - _WGS84_E2 * math.sin(lat0) ** 2
    r_meridian = _WGS84_A * (1 - _WGS84_E2) / s**1.5
    r_normal = _WGS84_A / math.sqrt(s)
    lat = origin.latitude + math.degrees(y / r_meridian)
    lon = origin.longitude + math.degrees(x / (r_normal * math.cos(lat0)))
    return lat, lon


def _round(v: Any) -> Any:
    if isinstance(v, float):
        return round(v, 4)
    if isinstance(v, tuple | list):
        return type(v)(_round(x) for x in v)
    return v


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    @field_validator("*", mode="after")
    @classmethod
    def _rounded(cls, v: Any) -> Any:
        """Truth is kept to 0.1 mm / 0.1 mrad: readable JSON, no false precision."""
        return _round(v)


class TruthBox(_Model):
    """A box in the site frame: centre, (length along yaw, width, height), yaw (rad)."""

    center: Vec3
    size: Vec3
    yaw: float


class TruthPerson(_Model):
    id: str
    pose: Literal["standing", "lying"]
    position_site: Vec3 = Field(description="centre of the body's box")
    heading: float = Field(description="rad; face (standing) or head (lying) direction")
    height: float
    box: TruthBox
    needs_rescue: bool = True
    latitude: float | None = None
    longitude: float | None = None


class TruthObstacle(_Model):
    id: str
    kind: str = Field(description="chair, locker, desk, ..., debris_pile, rubble")
    position_site: Vec3
    box: TruthBox
    top_height: float = Field(description="highest point above the floor (m)")
    parts: int = Field(description="solids it is made of; > 1 for overlapping debris")
    latitude: float | None = None
    longitude: float | None = None


class TruthDoor(_Model):
    id: str
    wall: str
    state: Literal["OPEN", "CLOSED"]
    width: float = Field(description="doorway width between the jambs (m)")
    clear_width: float = Field(description="free width left by the open leaf (m); 0 closed")
    height: float
    position_site: Vec3 = Field(description="middle of the doorway on the floor")
    jambs: tuple[Vec2, Vec2]
    accessible: bool = Field(description="open, clear width ≥ robot width, and reached")
    latitude: float | None = None
    longitude: float | None = None


class TruthArea(_Model):
    id: str
    kind: Literal["corridor", "room"]
    rect: tuple[float, float, float, float]
    ceiling_height: float
    accessible: bool
    reached_share: float


class TruthHazard(_Model):
    id: str
    kind: Literal["collapsed_ceiling", "hole"]
    position_site: Vec3
    rect: tuple[float, float, float, float]
    extent: float = Field(description="half diagonal of rect (m)")
    clearance_m: float | None = None
    description: str = ""


class TruthInaccessible(_Model):
    id: str
    reason: str
    rect: tuple[float, float, float, float]
    position_site: Vec3


class TruthPath(_Model):
    waypoints: list[Vec2]
    speed: float
    length_m: float
    duration_s: float


class SeenObject(_Model):
    """One object as the sensors saw it in one frame (counts are of its own returns)."""

    id: str
    kind: str
    position_base: Vec3 = Field(description="centre of its box in the base (lidar3d) frame")
    distance: float = Field(description="horizontal distance from base to the box centre")
    bearing: float = Field(description="rad, base frame, CCW from straight ahead")
    pixels: int = Field(description="camera pixels showing it (occlusion included)")
    image_box: tuple[float, float, float, float] | None = Field(
        default=None, description="box of those pixels (x1, y1, x2, y2) at camera resolution")
    lidar3d_points: int = 0
    lidar2d_beams: int = 0


class SeenDoor(_Model):
    id: str
    state: Literal["OPEN", "CLOSED"]
    width: float
    distance: float = Field(description="lidar2d origin to the doorway middle (m)")
    bearing_left: float = Field(description="rad, lidar2d frame (the larger angle)")
    bearing_right: float
    in_camera_fov: bool
    image_box: tuple[float, float, float, float] | None = None
    visible_share: float = Field(
        description="share of 2D beams across the doorway not blocked before it")


class FrameTruth(_Model):
    seq: int
    stamp: float
    pose: Vec3 = Field(description="true x, y, yaw of base in the site frame")
    odom: Vec3 = Field(description="x, y, yaw the odometry message reports")
    floor_ahead_accessible: bool
    free_ahead_m: float
    floor_fraction: float = Field(description="share of the image showing floor")
    people: list[SeenObject] = Field(default_factory=list)
    obstacles: list[SeenObject] = Field(default_factory=list)
    hazards: list[SeenObject] = Field(default_factory=list)
    doors: list[SeenDoor] = Field(default_factory=list)
    lidar3d_spurious: int = Field(default=0, description="smoke returns in the 3D scan")
    lidar2d_spurious: int = 0


class GroundTruth(_Model):
    scene: str
    source: str
    seed: int
    variant: str
    start_time: float
    rate_hz: float
    n_frames: int
    duration_s: float
    robot_width: float
    robot_height: float
    ceiling_height: float
    site_origin: GeoOrigin | None = None
    floor_ahead_m: float = FLOOR_AHEAD_M
    areas: list[TruthArea]
    people: list[TruthPerson]
    obstacles: list[TruthObstacle]
    doors: list[TruthDoor]
    hazards: list[TruthHazard]
    inaccessible_areas: list[TruthInaccessible]
    path: TruthPath
    frames: list[FrameTruth] = Field(default_factory=list)


class Occupancy:
    """Floor grid of what blocks the robot, and what it can reach from the path's start."""

    def __init__(self, world: World, resolution: float = 0.05) -> None:
        scene = world.scene
        self.resolution = resolution
        xy = np.concatenate([world.corners[..., :2].reshape(-1, 2),
                             np.asarray(scene.path.waypoints, dtype=np.float32)])
        lo, hi = xy.min(axis=0) - 0.5, xy.max(axis=0) + 0.5
        self.x0, self.y0 = float(lo[0]), float(lo[1])
        self.nx = int(math.ceil((hi[0] - lo[0]) / resolution))
        self.ny = int(math.ceil((hi[1] - lo[1]) / resolution))
        xs = self.x0 + (np.arange(self.nx) + 0.5) * resolution
        ys = self.y0 + (np.arange(self.ny) + 0.5) * resolution
        gx, gy = np.meshgrid(xs, ys)
        origins = np.stack([gx, gy, np.full_like(gx, 0.02)], axis=-1).astype(np.float32)
        up = np.broadcast_to(np.array([0, 0, 1], dtype=np.float32), origins.shape)
        t = np.full((self.ny, self.nx), np.inf, dtype=np.float32)
        hit = np.full((self.ny, self.nx), -1, dtype=np.int32)
        cast(world.prims, origins, up, t, hit, self._footprints(world.corners))
        self.blocked = t < scene.robot.height - 0.02
        self.owner = np.where(self.blocked, world.surface_owner[np.maximum(hit, 0)], -1)
        for rect in world.hole_rects:
            self.blocked |= self._rect_mask(rect)
        for rect, height in zip(world.ceiling_rects, world.ceiling_heights, strict=True):
            if height < scene.robot.height:
                self.blocked |= self._rect_mask(rect)
        self.robot_radius = scene.robot.width / 2
        self.inflated = self._inflate(self.robot_radius)
        self.start = self.cell(*scene.path.waypoints[0])
        labels, _ = ndimage.label(~self.inflated)
        start_label = labels[self.start] if self.start is not None else 0
        self.reach = (labels == start_label) & (start_label > 0)

    def _footprints(self, corners: np.ndarray) -> list[tuple[int, tuple[slice, slice]]]:
        lo = np.floor((corners[..., :2].min(axis=1) - (self.x0, self.y0)) / self.resolution)
        hi = np.ceil((corners[..., :2].max(axis=1) - (self.x0, self.y0)) / self.resolution) + 1
        out = []
        for i, (a, b) in enumerate(zip(lo.astype(int), hi.astype(int), strict=True)):
            c0, r0 = max(a[0], 0), max(a[1], 0)
            c1, r1 = min(b[0], self.nx), min(b[1], self.ny)
            if c1 > c0 and r1 > r0:
                out.append((i, (slice(r0, r1), slice(c0, c1))))
        return out

    def _rect_mask(self, rect: np.ndarray) -> np.ndarray:
        xs = self.x0 + (np.arange(self.nx) + 0.5) * self.resolution
        ys = self.y0 + (np.arange(self.ny) + 0.5) * self.resolution
        return ((ys[:, None] >= rect[1]) & (ys[:, None] <= rect[3])
                & (xs[None, :] >= rect[0]) & (xs[None, :] <= rect[2]))

    def _inflate(self, radius: float) -> np.ndarray:
        """Cells whose centre is within ``radius`` of a blocked cell's centre."""
        n = int(math.floor(radius / self.resolution))
        yy, xx = np.mgrid[-n:n + 1, -n:n + 1]
        disk = ((xx**2 + yy**2) * self.resolution**2 <= radius**2 + 1e-9).astype(np.uint8)
        return cv2.dilate(self.blocked.astype(np.uint8), disk).astype(bool)

    def cell(self, x: float, y: float) -> tuple[int, int] | None:
        """(row, col) of the cell holding site point (x, y), None outside the grid."""
        c = int(math.floor((x - self.x0) / self.resolution))
        r = int(math.floor((y - self.y0) / self.resolution))
        return (r, c) if 0 <= r < self.ny and 0 <= c < self.nx else None

    def reached(self, x: float, y: float) -> bool:
        rc = self.cell(x, y)
        return rc is not None and bool(self.reach[rc])

    def free_ahead(self, x: float, y: float, yaw: float) -> float:
        """How far the robot's centre can drive straight ahead inside the reached region."""
        step = self.resolution / 2
        for k in range(1, int(FREE_AHEAD_MAX_M / step) + 1):
            d = k * step
            if not self.reached(x + d * math.cos(yaw), y + d * math.sin(yaw)):
                return d - step
        return FREE_AHEAD_MAX_M

    def rect_share_reached(self, rect: tuple[float, float, float, float]) -> float:
        mask = self._rect_mask(np.asarray(rect)) & ~self.inflated
        return float((mask & self.reach).sum() / mask.sum()) if mask.any() else 0.0

    def path_problems(self, world: World) -> list[tuple[str, str]]:
        """Where the robot, driving its path, would touch a solid or fall into a hole."""
        tight = self._inflate(max(self.robot_radius - self.resolution, 0.0))
        nearest: np.ndarray | None = None
        wps = world.scene.path.waypoints
        problems = []
        for i in range(len(wps) - 1):
            (xa, ya), (xb, yb) = wps[i], wps[i + 1]
            n = max(int(math.dist(wps[i], wps[i + 1]) / (self.resolution / 2)), 1)
            for k in range(n + 1):
                x, y = xa + (xb - xa) * k / n, ya + (yb - ya) * k / n
                rc = self.cell(x, y)
                if rc is not None and not tight[rc]:
                    continue
                what = "leaves the site"
                if rc is not None:
                    if nearest is None:
                        nearest = ndimage.distance_transform_edt(
                            ~self.blocked, return_distances=False, return_indices=True)
                    owner = int(self.owner[nearest[0][rc], nearest[1][rc]])
                    name = world.owners[owner].id if owner >= 0 else "a hole"
                    what = f"brings the robot (width {world.scene.robot.width:g} m) into {name!r}"
                problems.append((f"path.waypoints[{i}]",
                                 f"the leg to waypoint {i + 1} {what} at ({x:.2f}, {y:.2f})"))
                break
        return problems


def _geo(scene: Scene, x: float, y: float) -> dict[str, float]:
    if scene.site.origin is None:
        return {}
    lat, lon = to_geo(scene.site.origin, x, y)
    return {"latitude": lat, "longitude": lon}


def _half_diagonal(rect: tuple[float, float, float, float]) -> float:
    return math.hypot(rect[2] - rect[0], rect[3] - rect[1]) / 2


def _area_reason(world: World, occ: Occupancy, rect: tuple[float, float, float, float]) -> str:
    """Why an area the robot does not reach is out of reach, from the doors on its border."""
    m = world.scene.site.wall_thickness
    doors = [d for d in world.doors if rect[0] - m <= d.center[0] <= rect[2] + m
             and rect[1] - m <= d.center[1] <= rect[3] + m]
    if not doors:
        return "no opening leads in"
    if all(d.state == "CLOSED" for d in doors):
        return "behind a closed door"
    if all(d.state == "CLOSED" or d.clear_width < world.scene.robot.width for d in doors):
        return "its opening is narrower than the robot"
    return "blocked by debris"


def build_ground_truth(world: World, occ: Occupancy, n_frames: int, duration: float,
                       path_length: float, frames: list[FrameTruth] | None = None) -> GroundTruth:
    """The site's ground truth; ``frames`` (from rendering) adds what was seen per frame."""
    scene = world.scene
    areas = []
    inaccessible = []
    for kind, a in scene.areas():
        share = occ.rect_share_reached(a.rect)
        ok = share >= AREA_REACHED_SHARE
        areas.append(TruthArea(id=a.id, kind=kind, rect=a.rect, accessible=ok,
                               ceiling_height=a.ceiling_height or scene.site.ceiling_height,
                               reached_share=share))
        if not ok:
            cx, cy = (a.rect[0] + a.rect[2]) / 2, (a.rect[1] + a.rect[3]) / 2
            inaccessible.append(TruthInaccessible(id=a.id, reason=_area_reason(world, occ, a.rect),
                                                  rect=a.rect, position_site=(cx, cy, 0.0)))
    hazards = []
    for c in scene.collapses:
        cx, cy = (c.rect[0] + c.rect[2]) / 2, (c.rect[1] + c.rect[3]) / 2
        mid_z = (scene.site.ceiling_height + c.clearance) / 2
        hazards.append(TruthHazard(
            id=c.id, kind="collapsed_ceiling", position_site=(cx, cy, mid_z), rect=c.rect,
            extent=_half_diagonal(c.rect), clearance_m=c.clearance,
            description=f"ceiling slab down to {c.clearance:.2f} m on its {c.hinge} side's "
                        "opposite edge, rubble below"))
        if occ.rect_share_reached(c.rect) < AREA_REACHED_SHARE:
            inaccessible.append(TruthInaccessible(
                id=c.id, reason=f"collapsed ceiling (clearance down to {c.clearance:.2f} m)",
                rect=c.rect, position_site=(cx, cy, 0.0)))
    for h in scene.holes:
        cx, cy = (h.rect[0] + h.rect[2]) / 2, (h.rect[1] + h.rect[3]) / 2
        hazards.append(TruthHazard(id=h.id, kind="hole", position_site=(cx, cy, 0.0), rect=h.rect,
                                   extent=_half_diagonal(h.rect),
                                   description=f"hole in the floor, {h.depth:.1f} m deep"))
        inaccessible.append(TruthInaccessible(id=h.id, reason="hole in the floor", rect=h.rect,
                                              position_site=(cx, cy, 0.0)))
    people, obstacles = [], []
    for o in world.objects:
        (cx, cy, cz), size, yaw = o.box
        box = TruthBox(center=(cx, cy, cz), size=size, yaw=yaw)
        if o.category == "person":
            p = next(p for p in scene.people if p.id == o.id)
            people.append(TruthPerson(id=o.id, pose=p.pose, position_site=(cx, cy, cz),
                                      heading=math.radians(p.heading_deg), height=p.height, box=box,
                                      **_geo(scene, cx, cy)))
        elif o.category in ("obstacle", "debris"):
            obstacles.append(TruthObstacle(id=o.id, kind=o.kind, position_site=(cx, cy, cz),
                                           box=box, top_height=cz + size[2] / 2, parts=o.parts,
                                           **_geo(scene, cx, cy)))
    doors = [TruthDoor(id=d.id, wall=d.wall, state="OPEN" if d.state == "OPEN" else "CLOSED",
                       width=d.width, clear_width=d.clear_width, height=d.height,
                       position_site=(d.center[0], d.center[1], 0.0), jambs=d.jambs,
                       accessible=(d.state == "OPEN" and d.clear_width >= scene.robot.width
                                   and occ.reached(*d.center)),
                       **_geo(scene, *d.center))
             for d in world.doors]
    return GroundTruth(
        scene=scene.name, source=scene.source, seed=scene.seed, variant=scene.variant,
        start_time=scene.start_time, rate_hz=scene.rate_hz, n_frames=n_frames,
        duration_s=duration, robot_width=scene.robot.width, robot_height=scene.robot.height,
        ceiling_height=scene.site.ceiling_height, site_origin=scene.site.origin,
        areas=areas, people=people, obstacles=obstacles, doors=doors, hazards=hazards,
        inaccessible_areas=inaccessible,
        path=TruthPath(waypoints=list(scene.path.waypoints), speed=scene.path.speed,
                       length_m=path_length, duration_s=duration),
        frames=frames or [],
    )
