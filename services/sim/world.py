"""The scene turned into solids: walls cut by doors, door leaves, obstacles, seeded debris,
people made of ellipsoids, collapsed-ceiling slabs and rubble, plus the floor and ceiling
planes (with holes).

Every solid belongs to an *owner* (one wall, door, obstacle, pile, person, collapse) so a
sensor ray that hits something can be traced back to a ground-truth object.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, field

import numpy as np

from services.sim.raycast import BOX, ELLIPSOID, Primitives, rotation
from services.sim.scene import Collapse, Door, Person, Scene

#: Surfaces that are not solids: the floor, the ceiling and the floor below a hole. Their
#: surface index is M + this (after the M solids); they are also owners 0, 1 and 2.
FLOOR, CEILING, BELOW = 0, 1, 2
#: Owner index of a LiDAR return from smoke (not an object).
SMOKE_OWNER = -2

Box = tuple[tuple[float, float, float], tuple[float, float, float], float]  # centre, size, yaw

_SKIN = (0.87, 0.66, 0.52)
_SHIRTS = [(0.75, 0.12, 0.10), (0.12, 0.30, 0.65), (0.15, 0.50, 0.22), (0.85, 0.70, 0.15),
           (0.55, 0.55, 0.58), (0.90, 0.45, 0.10)]
_TROUSERS = [(0.10, 0.12, 0.25), (0.20, 0.20, 0.22), (0.35, 0.28, 0.18), (0.15, 0.25, 0.40)]
_KIND_COLORS = {"locker": (0.36, 0.43, 0.52), "chair": (0.22, 0.22, 0.25),
                "desk": (0.60, 0.45, 0.30), "sofa": (0.45, 0.20, 0.18),
                "cabinet": (0.70, 0.68, 0.62), "debris": (0.56, 0.54, 0.50)}

#: Standing person, local frame (x forward, y left, z up, feet at z = 0) for a 1.75 m body:
#: kind, centre, half extents, colour slot (skin, shirt, trousers, shoes).
_BODY: list[tuple[int, tuple[float, float, float], tuple[float, float, float], str]] = [
    (ELLIPSOID, (0.0, 0.0, 1.62), (0.095, 0.085, 0.115), "skin"),
    (ELLIPSOID, (0.0, 0.0, 1.25), (0.12, 0.19, 0.29), "shirt"),
    (ELLIPSOID, (0.0, 0.0, 0.93), (0.11, 0.17, 0.12), "trousers"),
    (ELLIPSOID, (0.0, 0.095, 0.47), (0.075, 0.075, 0.46), "trousers"),
    (ELLIPSOID, (0.0, -0.095, 0.47), (0.075, 0.075, 0.46), "trousers"),
    (ELLIPSOID, (0.0, 0.245, 1.20), (0.055, 0.055, 0.31), "shirt"),
    (ELLIPSOID, (0.0, -0.245, 1.20), (0.055, 0.055, 0.31), "shirt"),
    (ELLIPSOID, (0.0, 0.25, 0.84), (0.045, 0.04, 0.07), "skin"),
    (ELLIPSOID, (0.0, -0.25, 0.84), (0.045, 0.04, 0.07), "skin"),
    (BOX, (0.04, 0.095, 0.035), (0.11, 0.045, 0.035), "shoes"),
    (BOX, (0.04, -0.095, 0.035), (0.11, 0.045, 0.035), "shoes"),
]
_BODY_HEIGHT = 1.75
_BODY_MID = 0.87  # feet → middle of the body along its length
_BODY_BACK = 0.12  # torso half depth: how high a lying body's axis is above the floor


@dataclass(frozen=True)
class Owner:
    id: str
    category: str  # wall, door, obstacle, debris, person, collapse, floor, ceiling, hole


@dataclass(frozen=True)
class DoorGeometry:
    id: str
    wall: str
    state: str  # OPEN / CLOSED
    width: float
    clear_width: float
    height: float
    jambs: tuple[tuple[float, float], tuple[float, float]]
    center: tuple[float, float]
    thickness: float  # of its wall


@dataclass(frozen=True)
class ObjectGeometry:
    """A ground-truth object: its owner index and the box around all its solids."""

    id: str
    category: str
    kind: str
    owner: int
    box: Box
    parts: int


@dataclass
class _Builder:
    kinds: list[int] = field(default_factory=list)
    centers: list[np.ndarray] = field(default_factory=list)
    halves: list[np.ndarray] = field(default_factory=list)
    rots: list[np.ndarray] = field(default_factory=list)
    colors: list[tuple[float, float, float]] = field(default_factory=list)
    refl: list[float] = field(default_factory=list)
    texture: list[float] = field(default_factory=list)
    owner_of: list[int] = field(default_factory=list)
    owners: list[Owner] = field(default_factory=lambda: [
        Owner("floor", "floor"), Owner("ceiling", "ceiling"), Owner("hole-floor", "hole")])

    def owner(self, ident: str, category: str) -> int:
        self.owners.append(Owner(ident, category))
        return len(self.owners) - 1

    def add(self, owner: int, kind: int, center: np.ndarray, half: np.ndarray, rot: np.ndarray,
            color: tuple[float, float, float], refl: float, texture: float = 0.0) -> int:
        self.kinds.append(kind)
        self.centers.append(np.asarray(center, dtype=np.float64))
        self.halves.append(np.asarray(half, dtype=np.float64))
        self.rots.append(np.asarray(rot, dtype=np.float64))
        self.colors.append(color)
        self.refl.append(refl)
        self.texture.append(texture)
        self.owner_of.append(owner)
        return len(self.kinds) - 1


def _rng(scene: Scene, ident: str) -> np.random.Generator:
    """A generator for one entity, stable under edits to the rest of the scene."""
    return np.random.default_rng([scene.seed, zlib.crc32(ident.encode())])


def _box_resting(size: tuple[float, float, float], rot: np.ndarray) -> float:
    """Height of a box centre whose lowest corner touches the floor."""
    return float(np.abs(rot[2, :]) @ (np.asarray(size) / 2))


def _yaw_bounds(prims: Primitives, rows: list[int], yaw: float) -> Box:
    """The box, aligned with ``yaw``, around solids ``rows`` (exact for boxes and ellipsoids)."""
    axes = np.array([[math.cos(yaw), math.sin(yaw), 0.0], [-math.sin(yaw), math.cos(yaw), 0.0],
                     [0.0, 0.0, 1.0]], dtype=np.float32)
    sub = Primitives(prims.kind[rows], prims.center[rows], prims.half[rows], prims.rot[rows])
    ext = sub.extent_along(axes)
    mid = sub.center @ axes.T
    lo, hi = (mid - ext).min(axis=0), (mid + ext).max(axis=0)
    center = axes.T @ ((lo + hi) / 2)
    size = hi - lo
    return ((float(center[0]), float(center[1]), float(center[2])),
            (float(size[0]), float(size[1]), float(size[2])), yaw)


def _add_walls(b: _Builder, scene: Scene) -> dict[str, int]:
    """Wall boxes, split around their doors, with a lintel above each door."""
    doors_by_wall: dict[str, list[Door]] = {}
    for d in scene.doors:
        doors_by_wall.setdefault(d.wall, []).append(d)
    owners: dict[str, int] = {}
    for wid, (start, end, th, height) in scene.wall_segments().items():
        a, e = np.array(start), np.array(end)
        length = float(np.linalg.norm(e - a))
        u = (e - a) / length
        rot = rotation(math.atan2(u[1], u[0]))
        owner = owners[wid] = b.owner(wid, "wall")
        # pieces along the wall: (s0, s1, z0, z1); walls overlap by th/2 at their ends
        pieces: list[tuple[float, float, float, float]] = []
        s = -th / 2
        for d in sorted(doors_by_wall.get(wid, []), key=lambda d: d.offset):
            pieces.append((s, d.offset, 0.0, height))
            if d.height < height - 1e-3:
                pieces.append((d.offset, d.offset + d.width, d.height, height))
            s = d.offset + d.width
        pieces.append((s, length + th / 2, 0.0, height))
        for s0, s1, z0, z1 in pieces:
            if s1 - s0 < 1e-3:
                continue
            mid = a + u * (s0 + s1) / 2
            b.add(owner, BOX, np.array([mid[0], mid[1], (z0 + z1) / 2]),
                  np.array([(s1 - s0) / 2, th / 2, (z1 - z0) / 2]), rot,
                  (0.66, 0.74, 0.66), 0.6, 0.10)
    return owners


def _add_door(b: _Builder, scene: Scene, d: Door) -> DoorGeometry:
    start, end, th, _ = scene.wall_segments()[d.wall]
    a, e = np.array(start), np.array(end)
    u = (e - a) / np.linalg.norm(e - a)
    left = np.array([-u[1], u[0]])
    side = left if d.opens == "left" else -left
    j0, j1 = a + u * d.offset, a + u * (d.offset + d.width)
    hinge, close_dir = (j0, u) if d.hinge == "start" else (j1, -u)
    is_open = d.state == "open"
    theta = math.radians(d.open_angle_deg) if is_open else 0.0
    leaf_dir = close_dir * math.cos(theta) + side * math.sin(theta)
    pivot = hinge + side * (th / 2 + d.leaf_thickness / 2) * is_open
    leaf_len = d.width - 0.01
    center = pivot + leaf_dir * (leaf_len / 2 + 0.005)
    owner = b.owner(d.id, "door")
    b.add(owner, BOX, np.array([center[0], center[1], d.height / 2]),
          np.array([leaf_len / 2, d.leaf_thickness / 2, (d.height - 0.01) / 2]),
          rotation(math.atan2(leaf_dir[1], leaf_dir[0])), d.color, 0.5, 0.03)
    # free width: the doorway less the open leaf's projection onto it
    clear = (d.width - leaf_len * max(math.cos(theta), 0.0) - d.leaf_thickness / 2
             if is_open else 0.0)
    mid = (j0 + j1) / 2
    return DoorGeometry(d.id, d.wall, "OPEN" if is_open else "CLOSED", d.width, max(clear, 0.0),
                        d.height, ((float(j0[0]), float(j0[1])), (float(j1[0]), float(j1[1]))),
                        (float(mid[0]), float(mid[1])), th)


def _body_frame(p: Person) -> tuple[np.ndarray, np.ndarray]:
    """Rotation and origin (feet) of a person's local standing frame in the site frame."""
    h = math.radians(p.heading_deg)
    fwd = np.array([math.cos(h), math.sin(h), 0.0])
    s = p.height / _BODY_HEIGHT
    if p.pose == "standing":
        return rotation(h), np.array([p.position[0], p.position[1], 0.0])
    up = np.array([0.0, 0.0, 1.0])
    rot = np.column_stack([up, np.cross(fwd, up), fwd])  # on the back, head toward heading
    origin = np.array([p.position[0], p.position[1], 0.0]) + (up * _BODY_BACK - fwd * _BODY_MID) * s
    return rot, origin


def _add_person(b: _Builder, scene: Scene, p: Person) -> tuple[int, list[int]]:
    rng = _rng(scene, p.id)
    colors = {"skin": _SKIN, "shoes": (0.08, 0.08, 0.08),
              "shirt": p.shirt or _SHIRTS[int(rng.integers(len(_SHIRTS)))],
              "trousers": p.trousers or _TROUSERS[int(rng.integers(len(_TROUSERS)))]}
    rot, origin = _body_frame(p)
    s = p.height / _BODY_HEIGHT
    owner = b.owner(p.id, "person")
    rows = [b.add(owner, kind, origin + rot @ (np.array(c) * s), np.array(h) * s, rot,
                  colors[slot], 0.45 if slot == "skin" else 0.35)
            for kind, c, h, slot in _BODY]
    return owner, rows


def _tilted_box(rng: np.random.Generator, lo: float, hi: float,
                max_tilt: float) -> tuple[np.ndarray, np.ndarray]:
    size = rng.uniform(lo, hi, 3) * np.array([1.0, 1.0, 0.6])
    rot = rotation(rng.uniform(0, 2 * math.pi), rng.uniform(-max_tilt, max_tilt),
                   rng.uniform(-max_tilt, max_tilt))
    return size, rot


def _gray(rng: np.random.Generator) -> tuple[float, float, float]:
    g = float(rng.uniform(0.42, 0.66))
    tint = rng.uniform(-0.03, 0.03, 3)
    r, gg, bb = (np.clip(g + tint, 0, 1)).tolist()
    return (r, gg, bb)


#: (id, category, kind, owner, solid rows, yaw of its truth box)
_Group = tuple[str, str, str, int, list[int], float]


def _add_collapse(b: _Builder, scene: Scene, c: Collapse) -> list[_Group]:
    """A ceiling slab hinged at one side of ``rect`` and dropping to ``clearance``, and its
    rubble (a separate obstacle, ``<id>-rubble``)."""
    x0, y0, x1, y1 = c.rect
    yaw, span, width = {"west": (0.0, x1 - x0, y1 - y0), "east": (math.pi, x1 - x0, y1 - y0),
                        "south": (math.pi / 2, y1 - y0, x1 - x0),
                        "north": (-math.pi / 2, y1 - y0, x1 - x0)}[c.hinge]
    ceiling = scene.site.ceiling_height
    drop = ceiling - c.clearance
    pitch = math.atan2(drop, span)
    rot = rotation(yaw, pitch)
    fwd = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    mid = np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])
    hinge_mid = mid - fwd * span / 2 + np.array([0.0, 0.0, ceiling])
    length = math.hypot(span, drop)
    center = hinge_mid + rot[:, 0] * length / 2 + rot[:, 2] * c.thickness / 2
    owner = b.owner(c.id, "collapse")
    slab = b.add(owner, BOX, center, np.array([length / 2, width / 2, c.thickness / 2]), rot,
                 (0.62, 0.60, 0.56), 0.45, 0.10)
    groups: list[_Group] = [(c.id, "collapse", "collapsed_ceiling", owner, [slab], 0.0)]
    if not c.rubble:
        return groups
    rubble = b.owner(f"{c.id}-rubble", "debris")
    rows = []
    rng = _rng(scene, c.id)
    side = np.array([-fwd[1], fwd[0], 0.0])
    for _ in range(c.rubble):
        size, r = _tilted_box(rng, 0.15, 0.5, math.radians(35))
        along = span / 2 - rng.uniform(-0.3, 0.35 * span)
        p = mid + fwd * along + side * rng.uniform(-0.45, 0.45) * width
        p[2] = _box_resting(tuple(size), r)
        rows.append(b.add(rubble, BOX, p, size / 2, r, _gray(rng), 0.4, 0.08))
    groups.append((f"{c.id}-rubble", "debris", "rubble", rubble, rows, 0.0))
    return groups


@dataclass(frozen=True)
class World:
    """Solids and planes of one scene, with what each belongs to."""

    scene: Scene
    prims: Primitives
    corners: np.ndarray  # M×8×3
    owners: list[Owner]
    surface_owner: np.ndarray  # (M + 3,): owner of each solid, then floor, ceiling, below
    color: np.ndarray  # (M + 3)×3 RGB 0..1
    reflectivity: np.ndarray  # (M + 3,)
    texture: np.ndarray  # (M + 3,) relative albedo variation
    ceiling_rects: np.ndarray  # A×4 areas with their own ceiling
    ceiling_heights: np.ndarray  # (A,)
    hole_rects: np.ndarray  # H×4
    hole_depths: np.ndarray  # (H,)
    light_rects: np.ndarray  # K×4 ceiling light panels (they glow unless the power is out)
    doors: list[DoorGeometry]
    objects: list[ObjectGeometry]  # people, obstacles, piles, collapses

    @property
    def n_solids(self) -> int:
        return len(self.prims)

    def surface(self, which: int) -> int:
        """Surface index of FLOOR, CEILING or BELOW."""
        return self.n_solids + which

    def cast_planes(self, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance to the floor (or the floor below a hole) and the ceiling along ``dirs``."""
        o = np.asarray(origin, dtype=np.float32)
        dx, dy, dz = dirs[..., 0], dirs[..., 1], dirs[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            down, up = dz < -1e-9, dz > 1e-9
            t = np.where(down, -o[2] / dz, np.inf).astype(np.float32)
            hit = np.where(down, self.surface(FLOOR), -1).astype(np.int32)
            for rect, depth in zip(self.hole_rects, self.hole_depths, strict=True):
                # into the hole: out through its bottom or one of its sides
                in_hole = down & _inside(o[0] + t * dx, o[1] + t * dy, rect)
                exits = [(np.maximum((rect[0] - o[0]) / dx, (rect[2] - o[0]) / dx)),
                         (np.maximum((rect[1] - o[1]) / dy, (rect[3] - o[1]) / dy)),
                         (-depth - o[2]) / dz]
                t_out = np.fmin(np.fmin(exits[0], exits[1]), exits[2])
                t = np.where(in_hole, t_out, t).astype(np.float32)
                hit[in_hole] = self.surface(BELOW)
            # the site ceiling, except over areas that have their own
            tc = np.where(up, (self.scene.site.ceiling_height - o[2]) / dz, np.inf)
            for rect in self.ceiling_rects:
                tc = np.where(_inside(o[0] + tc * dx, o[1] + tc * dy, rect), np.inf, tc)
            for rect, height in zip(self.ceiling_rects, self.ceiling_heights, strict=True):
                ta = np.where(up, (height - o[2]) / dz, np.inf)
                tc = np.where(_inside(o[0] + ta * dx, o[1] + ta * dy, rect), np.minimum(tc, ta), tc)
        ceiling = up & (tc > 0) & np.isfinite(tc)
        t = np.where(ceiling, tc, t).astype(np.float32)
        hit[ceiling] = self.surface(CEILING)
        return t, hit


def _inside(px: np.ndarray, py: np.ndarray, rect: np.ndarray) -> np.ndarray:
    """Is point (px, py) inside ``rect`` = [x_min, y_min, x_max, y_max]."""
    return (px >= rect[0]) & (px <= rect[2]) & (py >= rect[1]) & (py <= rect[3])


def _lights(scene: Scene) -> np.ndarray:
    """Ceiling panels (1.2 × 0.3 m) every 2.5 m along the middle of each area's long axis."""
    rects = []
    for _, a in scene.areas():
        x0, y0, x1, y1 = a.rect
        along_x = x1 - x0 >= y1 - y0
        lo, hi, mid = (x0, x1, (y0 + y1) / 2) if along_x else (y0, y1, (x0 + x1) / 2)
        n = max(int((hi - lo) // 2.5), 1)
        for c in lo + (hi - lo) * (np.arange(n) + 0.5) / n:
            r = (c - 0.6, mid - 0.15, c + 0.6, mid + 0.15)
            rects.append(r if along_x else (r[1], r[0], r[3], r[2]))
    return np.array(rects, dtype=np.float32).reshape(-1, 4)


def build_world(scene: Scene) -> World:
    """All solids of ``scene``; deterministic in ``scene.seed``."""
    b = _Builder()
    _add_walls(b, scene)
    doors = [_add_door(b, scene, d) for d in scene.doors]
    groups: list[_Group] = []
    for o in scene.obstacles:
        rot = rotation(math.radians(o.yaw_deg), math.radians(o.pitch_deg), math.radians(o.roll_deg))
        z = o.z if o.z is not None else _box_resting(o.size, rot)
        color = o.color or _KIND_COLORS.get(o.kind, (0.5, 0.5, 0.5))
        owner = b.owner(o.id, "obstacle")
        row = b.add(owner, BOX, np.array([o.center[0], o.center[1], z]), np.array(o.size) / 2, rot,
                    color, o.reflectivity, 0.04)
        groups.append((o.id, "obstacle", o.kind, owner, [row], math.radians(o.yaw_deg)))
    for pile in scene.debris:
        rng = _rng(scene, pile.id)
        owner = b.owner(pile.id, "debris")
        rows = []
        for _ in range(pile.count):
            size, rot = _tilted_box(rng, *pile.size, math.radians(pile.max_tilt_deg))
            r, a = pile.radius * math.sqrt(rng.uniform()), rng.uniform(0, 2 * math.pi)
            p = np.array([pile.center[0] + r * math.cos(a), pile.center[1] + r * math.sin(a),
                          _box_resting(tuple(size), rot)])
            rows.append(b.add(owner, BOX, p, size / 2, rot, _gray(rng), 0.4, 0.08))
        groups.append((pile.id, "debris", "debris_pile", owner, rows, 0.0))
    for person in scene.people:
        owner, rows = _add_person(b, scene, person)
        heading = math.radians(person.heading_deg)
        groups.append((person.id, "person", person.pose, owner, rows, heading))
    for c in scene.collapses:
        groups += _add_collapse(b, scene, c)

    prims = Primitives.stack(b.kinds, b.centers, b.halves, b.rots)
    objects = [ObjectGeometry(ident, cat, kind, owner, _yaw_bounds(prims, rows, yaw), len(rows))
               for ident, cat, kind, owner, rows, yaw in groups]
    planes = [((0.44, 0.31, 0.24), 0.3, 0.12), ((0.92, 0.92, 0.90), 0.6, 0.03),
              ((0.25, 0.23, 0.22), 0.2, 0.08)]
    ceil = [(a.rect, a.ceiling_height) for _, a in scene.areas() if a.ceiling_height is not None]
    return World(
        scene=scene,
        prims=prims,
        corners=prims.corners().astype(np.float32),
        owners=b.owners,
        surface_owner=np.array(b.owner_of + [FLOOR, CEILING, BELOW], dtype=np.int32),
        color=np.array(b.colors + [p[0] for p in planes], dtype=np.float32).reshape(-1, 3),
        reflectivity=np.array(b.refl + [p[1] for p in planes], dtype=np.float32),
        texture=np.array(b.texture + [p[2] for p in planes], dtype=np.float32),
        ceiling_rects=np.array([r for r, _ in ceil], dtype=np.float32).reshape(-1, 4),
        ceiling_heights=np.array([h for _, h in ceil], dtype=np.float32),
        hole_rects=np.array([h.rect for h in scene.holes], dtype=np.float32).reshape(-1, 4),
        hole_depths=np.array([h.depth for h in scene.holes], dtype=np.float32),
        light_rects=_lights(scene),
        doors=doors,
        objects=objects,
    )
