"""Deterministic rendering of a scene along the robot's path: camera JPEGs, 3D and 2D LiDAR
scans, noisy odometry, and what each sensor saw (the frame's ground truth).

Every frame is a pure function of (scene, frame index): its noise comes from a generator
seeded with ``[scene.seed, stream, index]``, so frames can be rendered in any order, and
the same scene gives the same bytes. Odometry is integrated once for the whole path.

Frames (DESIGN §9): ``base`` is the 3D LiDAR frame (x forward, y left, z up) at
``sensors.lidar3d.height`` above the floor; the camera is optical (z forward, x right,
y down); the 2D LiDAR is x forward, y left, beam angle CCW from straight ahead.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from common import keys
from common.geometry import invert
from common.messages import (
    DEFAULT_ROBOT_ID,
    Calibration,
    CompressedImage,
    Header,
    LaserScan,
    Message,
    Odometry,
    PointCloud,
)
from services.sim.raycast import EDGES, RayIndex, cast, rotation, surface_normals
from services.sim.scene import Camera, Lidar2D, Lidar3D, Mount, RobotPath, Scene, SceneError
from services.sim.truth import (
    FLOOR_AHEAD_M,
    FrameTruth,
    GroundTruth,
    Occupancy,
    SeenDoor,
    SeenObject,
    build_ground_truth,
    to_geo,
)
from services.sim.world import BELOW, CEILING, FLOOR, SMOKE_OWNER, World, build_world

#: Noise streams: each sensor draws from its own generator per frame.
CAMERA, LIDAR3D, LIDAR2D, ODOMETRY = 1, 2, 3, 4

#: Optical axes in a forward-looking body frame: columns are camera x (right), y (down),
#: z (forward) expressed in (x forward, y left, z up).
_R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
_LIGHT = np.array([-0.35, 0.25, 1.0], dtype=np.float32) / np.linalg.norm([-0.35, 0.25, 1.0])
_NEAR = 0.05


def _rng(scene: Scene, stream: int, index: int) -> np.random.Generator:
    return np.random.default_rng([scene.seed, stream, index])


def _mount(m: Mount) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = rotation(*(math.radians(a) for a in (m.yaw_deg, m.pitch_deg, m.roll_deg)))
    t[:3, 3] = m.position
    return t


class Trajectory:
    """The path as timed knots: turn in place to each leg's heading (and for each look),
    then drive the leg; between knots the pose is linear in time."""

    def __init__(self, path: RobotPath) -> None:
        wps = np.asarray(path.waypoints, dtype=np.float64)
        first = wps[1] - wps[0]
        yaw = (math.radians(path.start_yaw_deg) if path.start_yaw_deg is not None
               else math.atan2(first[1], first[0]))
        self._turn = math.radians(path.turn_rate_deg)
        self._knots = [(0.0, wps[0, 0], wps[0, 1], yaw)]
        self.length = 0.0
        looks = {look.waypoint: look for look in path.looks}
        for i, b in enumerate(wps):
            if i > 0:
                d = b - wps[i - 1]
                self._turn_to(math.atan2(d[1], d[0]))
                leg = float(np.linalg.norm(d))
                self.length += leg
                self._knots.append((self._knots[-1][0] + leg / path.speed, b[0], b[1],
                                    self._knots[-1][3]))
            if i in looks:
                self._turn_to(math.radians(looks[i].yaw_deg))
                self._stay(looks[i].dwell_s)
        self._stay(path.dwell_s)
        self.knots = np.array(self._knots, dtype=np.float64)
        self.duration = float(self.knots[-1, 0])

    def _turn_to(self, heading: float) -> None:
        t, x, y, yaw = self._knots[-1]
        dyaw = (heading - yaw + math.pi) % (2 * math.pi) - math.pi
        if abs(dyaw) > 1e-9:
            self._knots.append((t + abs(dyaw) / self._turn, x, y, yaw + dyaw))

    def _stay(self, seconds: float) -> None:
        if seconds > 0:
            t, x, y, yaw = self._knots[-1]
            self._knots.append((t + seconds, x, y, yaw))

    def pose(self, t: np.ndarray) -> np.ndarray:
        """N×3 (x, y, yaw) at times ``t`` (s from the start); yaw is continuous (unwrapped)."""
        k = self.knots
        return np.stack([np.interp(t, k[:, 0], k[:, i]) for i in (1, 2, 3)], axis=-1)


def _dead_reckoning(scene: Scene, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Odometry integrated from noisy speed and yaw rate: N×3 poses and N×2 (v, ω)."""
    cfg = scene.sensors.odometry
    rng = _rng(scene, ODOMETRY, 0)
    dt = 1.0 / scene.rate_hz
    n = len(poses)
    v = np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1) / dt
    w = np.diff(poses[:, 2]) / dt
    bias = rng.normal(0.0, cfg.yaw_rate_bias_sigma)
    v_m = v * (1 + rng.normal(0.0, cfg.speed_sigma, n - 1))
    w_m = w + rng.normal(0.0, cfg.yaw_rate_sigma, n - 1) + bias
    est = np.empty_like(poses)
    est[0] = poses[0]
    for k in range(n - 1):
        mid = est[k, 2] + w_m[k] * dt / 2
        est[k + 1] = (est[k, 0] + v_m[k] * dt * math.cos(mid),
                      est[k, 1] + v_m[k] * dt * math.sin(mid), est[k, 2] + w_m[k] * dt)
    twist = np.zeros((n, 2))
    twist[1:, 0], twist[1:, 1] = v_m, w_m
    return est, twist


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _normals(world: World, points: np.ndarray, hit: np.ndarray) -> np.ndarray:
    """Unit normals at ``points`` for surface indices ``hit`` (solids and planes)."""
    n = surface_normals(world.prims, points, np.where(hit < world.n_solids, hit, -1))
    n[(hit == world.surface(FLOOR)) | (hit == world.surface(BELOW))] = (0.0, 0.0, 1.0)
    n[hit == world.surface(CEILING)] = (0.0, 0.0, -1.0)
    return n


def _texture(points: np.ndarray) -> np.ndarray:
    """A deterministic value in −0.5..0.5 per 3 cm cube of the site (surface grain)."""
    q = np.floor(np.nan_to_num(points, posinf=0.0, neginf=0.0) / 0.03).astype(np.int64)
    h = (q[..., 0] * 73856093) ^ (q[..., 1] * 19349663) ^ (q[..., 2] * 83492791)
    return ((h & 255).astype(np.float32) / 255.0) - 0.5


class CameraModel:
    """Pinhole camera rendered by ray casting at 1/``render_scale`` resolution."""

    def __init__(self, cfg: Camera) -> None:
        self.cfg = cfg
        w, h = cfg.width, cfg.height
        fx = cfg.fx if cfg.fx is not None else (w / 2) / math.tan(math.radians(cfg.hfov_deg) / 2)
        fy = cfg.fy if cfg.fy is not None else fx
        cx = cfg.cx if cfg.cx is not None else (w - 1) / 2
        cy = cfg.cy if cfg.cy is not None else (h - 1) / 2
        self.K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        self.hfov = math.atan2(cx + 0.5, fx) + math.atan2(w - cx - 0.5, fx)
        self.wr, self.hr = math.ceil(w / cfg.render_scale), math.ceil(h / cfg.render_scale)
        self.sx, self.sy = w / self.wr, h / self.hr
        self.Kr = np.array([[fx / self.sx, 0.0, (cx + 0.5) / self.sx - 0.5],
                            [0.0, fy / self.sy, (cy + 0.5) / self.sy - 0.5], [0.0, 0.0, 1.0]])
        uu, vv = np.meshgrid(np.arange(self.wr), np.arange(self.hr))
        d = np.stack([(uu - self.Kr[0, 2]) / self.Kr[0, 0], (vv - self.Kr[1, 2]) / self.Kr[1, 1],
                      np.ones_like(uu, dtype=np.float64)], axis=-1)
        self.dirs = (d / np.linalg.norm(d, axis=-1, keepdims=True)).astype(np.float32)
        self.T_base_cam = _mount(cfg.mount)
        self.T_base_cam[:3, :3] = self.T_base_cam[:3, :3] @ _R_BODY_OPTICAL

    def pixel_rects(self, corners_cam: np.ndarray) -> list[tuple[int, RayIndex]]:
        """Render-pixel rectangle each solid can cover: its bounding box clipped at the near
        plane and projected (exact for a convex solid's box)."""
        z = corners_cam[..., 2]
        za, zb = z[:, EDGES[:, 0]], z[:, EDGES[:, 1]]
        crosses = (za > _NEAR) != (zb > _NEAR)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(crosses, (_NEAR - za) / (zb - za), 0.0)
        pa, pb = corners_cam[:, EDGES[:, 0]], corners_cam[:, EDGES[:, 1]]
        clip = pa + s[..., None] * (pb - pa)
        pts = np.concatenate([corners_cam, clip], axis=1)
        ok = np.concatenate([z > _NEAR, crosses], axis=1)
        zz = np.where(ok, np.maximum(pts[..., 2], _NEAR), 1.0)
        u = self.Kr[0, 0] * pts[..., 0] / zz + self.Kr[0, 2]
        v = self.Kr[1, 1] * pts[..., 1] / zz + self.Kr[1, 2]
        c0 = np.floor(np.where(ok, u, np.inf).min(axis=1))
        c1 = np.ceil(np.where(ok, u, -np.inf).max(axis=1)) + 1
        r0 = np.floor(np.where(ok, v, np.inf).min(axis=1))
        r1 = np.ceil(np.where(ok, v, -np.inf).max(axis=1)) + 1
        out: list[tuple[int, RayIndex]] = []
        for i in np.flatnonzero(ok.any(axis=1)):
            a, b = int(max(c0[i], 0)), int(min(c1[i], self.wr))
            r, q = int(max(r0[i], 0)), int(min(r1[i], self.hr))
            if b > a and q > r:
                out.append((int(i), (slice(r, q), slice(a, b))))
        return out


@dataclass(frozen=True)
class Spinner:
    """A spinning LiDAR: rays on rings (elevations) × columns (azimuths), sensor frame."""

    dirs: np.ndarray  # rings × columns × 3
    az0: float
    step: float
    wraps: bool  # the columns go all the way round
    T_base_sensor: np.ndarray
    range_min: float
    range_max: float
    noise_sigma: float
    dropout: float

    @classmethod
    def of(cls, elevations: np.ndarray, n: int, fov: float, mount: np.ndarray,
           cfg: Lidar3D | Lidar2D) -> Spinner:
        wraps = fov >= 2 * math.pi - 1e-9
        step = 2 * math.pi / n if wraps else fov / (n - 1)
        az = -fov / 2 + step * np.arange(n)
        el = elevations[:, None]
        dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az),
                         np.broadcast_to(np.sin(el), (len(elevations), n))], axis=-1)
        return cls(dirs.astype(np.float32), -fov / 2, step, wraps, mount, cfg.range_min,
                   cfg.range_max, cfg.noise_sigma, cfg.dropout)

    @property
    def n(self) -> int:
        return self.dirs.shape[1]

    def columns(self, world: World, t_sensor_site: np.ndarray) -> list[tuple[int, RayIndex]]:
        """LiDAR columns each solid can cover (its azimuth span), skipping solids out of range
        or out of the rings' elevation band."""
        r, p = t_sensor_site[:3, :3].astype(np.float32), t_sensor_site[:3, 3].astype(np.float32)
        corners = world.corners @ r.T + p
        centers = world.prims.center @ r.T + p
        rad3 = np.linalg.norm(corners - centers[:, None], axis=-1).max(axis=1)
        rad_xy = np.linalg.norm(corners[..., :2] - centers[:, None, :2], axis=-1).max(axis=1)
        dist_xy = np.linalg.norm(centers[:, :2], axis=1)
        el = self.dirs[:, 0, 2]
        keep = np.linalg.norm(centers, axis=1) - rad3 <= self.range_max
        if el.max() <= 0:
            keep &= corners[..., 2].min(axis=1) <= 0
        if el.min() >= 0:
            keep &= corners[..., 2].max(axis=1) >= 0
        az_c = np.arctan2(centers[:, 1], centers[:, 0])
        rel = np.arctan2(corners[..., 1], corners[..., 0]) - az_c[:, None]
        rel = (rel + np.pi) % (2 * np.pi) - np.pi
        j0 = np.floor((az_c + rel.min(axis=1) - self.az0) / self.step).astype(int)
        j1 = np.ceil((az_c + rel.max(axis=1) - self.az0) / self.step).astype(int) + 1
        full = dist_xy <= rad_xy
        n = self.n
        out: list[tuple[int, RayIndex]] = []
        every = slice(None)
        for k in np.flatnonzero(keep):
            i = int(k)
            if full[i] or j1[i] - j0[i] >= n:
                out.append((i, (every, every)))
            elif self.wraps:
                a = int(j0[i] % n)
                b = a + int(j1[i] - j0[i])
                out.append((i, (every, slice(a, min(b, n)))))
                if b > n:
                    out.append((i, (every, slice(0, b - n))))
            else:
                a, b = max(int(j0[i]), 0), min(int(j1[i]), n)
                if b > a:
                    out.append((i, (every, slice(a, b))))
        return out

    def cast(self, world: World, t_site_sensor: np.ndarray, cull: bool = True
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(range, surface index, site-frame ray directions, origin) for every ray; beyond
        ``range_max`` a ray has no return (inf, −1)."""
        o = t_site_sensor[:3, 3].astype(np.float32)
        dirs = self.dirs @ t_site_sensor[:3, :3].T.astype(np.float32)
        t, hit = world.cast_planes(o, dirs)
        cands = self.columns(world, invert(t_site_sensor)) if cull else None
        cast(world.prims, o, dirs, t, hit, cands)
        far = t > self.range_max
        t[far], hit[far] = np.inf, -1
        return t, hit, dirs, o


def _smoke_returns(scene: Scene, rng: np.random.Generator, r: np.ndarray,
                   valid: np.ndarray) -> np.ndarray:
    """Rays that return from smoke particles before any surface; their ``r`` is replaced."""
    smoke = scene.conditions.smoke
    near, far = smoke.spurious_range
    rs = rng.uniform(near, far, r.shape).astype(np.float32)
    spurious = (rng.random(r.shape) < smoke.lidar_spurious_prob) & (rs < np.where(valid, r, np.inf))
    r[spurious] = rs[spurious]
    return spurious


@dataclass(frozen=True)
class SimFrame:
    """One time step: every stream's message, and what the sensors saw."""

    seq: int
    stamp: float
    image: CompressedImage
    points: PointCloud
    scan: LaserScan
    odom: Odometry
    truth: FrameTruth
    keys: tuple[str, ...]  # camera, lidar3d, lidar2d, odom
    render_ms: dict[str, float]

    def messages(self) -> list[tuple[str, Message]]:
        """(key expression, message) per stream, in the order a replay should put them."""
        return list(zip(self.keys, (self.image, self.points, self.scan, self.odom), strict=True))


class Simulator:
    """A scene ready to render: world, reachability, trajectory and sensors built once."""

    def __init__(self, scene: Scene, robot_id: str = DEFAULT_ROBOT_ID) -> None:
        keys.check_id(robot_id)
        self.scene = scene
        self.robot_id = robot_id
        self.world = build_world(scene)
        self.occupancy = Occupancy(self.world)
        problems = self.occupancy.path_problems(self.world)
        if problems:
            where = scene.source or scene.name
            raise SceneError("\n".join(f"{where}: {f}: {m}" for f, m in problems))
        self.trajectory = Trajectory(scene.path)
        self.n_frames = int(math.floor(self.trajectory.duration * scene.rate_hz + 1e-9)) + 1
        rel = np.arange(self.n_frames) / scene.rate_hz
        self.stamps = scene.start_time + rel
        self.poses = self.trajectory.pose(rel)
        self.odom_poses, self.odom_twist = _dead_reckoning(scene, self.poses)
        s = scene.sensors
        self.camera = CameraModel(s.camera)
        self._bgr = np.ascontiguousarray(self.world.color[:, ::-1])
        # sensor noise: each frame reads this bank at a seeded offset (drawing ~1 M normal
        # samples per frame would cost more than the rest of the camera)
        pixels = s.camera.width * s.camera.height * 3
        self._noise = _rng(scene, CAMERA, 2**32).standard_normal(pixels + pixels // 4, np.float32)
        lo, hi = s.lidar3d.vfov_deg  # one ring looks at the middle of the band
        el3 = np.radians(np.linspace(lo, hi, s.lidar3d.rings) if s.lidar3d.rings > 1
                         else np.array([(lo + hi) / 2]))
        n3 = max(int(round(360.0 / s.lidar3d.azimuth_step_deg)), 2)
        self.lidar3d = Spinner.of(el3, n3, 2 * math.pi, np.eye(4), s.lidar3d)
        self.lidar2d = Spinner.of(np.zeros(1), s.lidar2d.beams, math.radians(s.lidar2d.fov_deg),
                                  _mount(s.lidar2d.mount), s.lidar2d)
        #: camera, lidar3d, lidar2d, odom: the order of :meth:`SimFrame.messages`
        self.topics: tuple[keys.Topic[Any], ...] = (
            keys.CAMERA_IMAGE.bind(robot=robot_id, cam=s.camera.name),
            keys.LIDAR3D_POINTS.bind(robot=robot_id, lidar=s.lidar3d.name),
            keys.LIDAR2D_SCAN.bind(robot=robot_id, lidar=s.lidar2d.name), keys.ODOM.bind(robot=robot_id))
        self.keys = tuple(t.key() for t in self.topics)

    # --- poses ------------------------------------------------------------------------

    def T_site_base(self, i: int) -> np.ndarray:
        """True pose of ``base`` at frame ``i``."""
        x, y, yaw = self.poses[i]
        t = np.eye(4)
        t[:3, :3] = rotation(yaw)
        t[:3, 3] = (x, y, self.scene.sensors.lidar3d.height)
        return t

    def calibration(self) -> Calibration:
        cam = self.camera
        t_cam_base = invert(cam.T_base_cam)
        p = np.zeros((3, 4))
        p[:, :3] = cam.K
        return Calibration(
            header=Header(stamp=float(self.stamps[0]), frame_id="camera", robot_id=self.robot_id),
            camera=self.scene.sensors.camera.name, image_width=cam.cfg.width,
            image_height=cam.cfg.height, K=cam.K.copy(), P=p, T_cam_lidar3d=t_cam_base,
            T_cam_lidar2d=t_cam_base @ self.lidar2d.T_base_sensor, T_base_lidar3d=np.eye(4),
            camera_hfov=cam.hfov, robot_width=self.scene.robot.width,
            source=f"sim:{self.scene.source or self.scene.name}")

    # --- sensors ----------------------------------------------------------------------

    def render_camera(self, i: int, cull: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """BGR uint8 image, and at render resolution the owner index and depth per pixel.

        Shading: ambient, a light from above and a headlight term (surfaces facing the
        camera are brighter), dimmed with distance; smoke is Koschmieder's law
        ``I·e^(−βd) + A·(1 − e^(−βd))`` on the per-pixel depth.
        """
        scene, world, cam = self.scene, self.world, self.camera
        t_site_cam = self.T_site_base(i) @ cam.T_base_cam
        r_site_cam = t_site_cam[:3, :3].astype(np.float32)
        o = t_site_cam[:3, 3].astype(np.float32)
        dirs = cam.dirs @ r_site_cam.T
        t, hit = world.cast_planes(o, dirs)
        cands = cam.pixel_rects((world.corners - o) @ r_site_cam) if cull else None
        cast(world.prims, o, dirs, t, hit, cands)
        seen = hit >= 0
        h = np.where(seen, hit, 0)
        p = o + np.where(seen, t, 0.0)[..., None] * dirs
        n = _normals(world, p.reshape(-1, 3), hit.reshape(-1)).reshape(p.shape)
        shade = (0.18 + 0.55 * np.maximum(n @ _LIGHT, 0)
                 + 0.55 * np.maximum(-np.einsum("...i,...i->...", n, dirs), 0))
        rgb = self._bgr[h] * (1 + world.texture[h] * _texture(p))[..., None]
        rgb = rgb * (shade / (1 + 0.08 * np.where(seen, t, 0.0)))[..., None]
        rgb[~seen] = 0.0
        if scene.variant != "night" and len(world.light_rects):  # at night the power is out
            on_ceiling = hit == world.surface(CEILING)
            lit = np.zeros_like(on_ceiling)
            for x0, y0, x1, y1 in world.light_rects:
                lit |= (p[..., 0] >= x0) & (p[..., 0] <= x1) & (p[..., 1] >= y0) & (p[..., 1] <= y1)
            rgb[on_ceiling & lit] = 1.0
        if scene.variant == "smoke":
            smoke = scene.conditions.smoke
            tr = np.exp(-smoke.extinction * np.where(seen, t, 1e3))[..., None]
            rgb = rgb * tr + smoke.airlight * (1 - tr)
        rgb = rgb.astype(np.float32)
        if cam.cfg.render_scale > 1:
            rgb = cv2.resize(rgb, (cam.cfg.width, cam.cfg.height), interpolation=cv2.INTER_LINEAR)
        sigma = cam.cfg.noise_sigma
        if scene.variant == "night":
            rgb = rgb * scene.conditions.night.exposure
            sigma = scene.conditions.night.noise_sigma
        offset = int(_rng(scene, CAMERA, i).integers(0, len(self._noise) - rgb.size + 1))
        noise = self._noise[offset:offset + rgb.size].reshape(rgb.shape)
        img = rgb * np.float32(255.0) + noise * np.float32(sigma) + np.float32(0.5)
        np.clip(img, 0, 255, out=img)
        owner = np.where(seen, world.surface_owner[h], -1)
        return img.astype(np.uint8), owner, np.where(seen, t, np.inf)

    def floor_mask(self, i: int) -> np.ndarray:
        """H×W bool at camera resolution: the pixels of frame ``i`` that show the floor."""
        _, owner, _ = self.render_camera(i)
        floor = (owner == FLOOR).astype(np.uint8)
        size = (self.camera.cfg.width, self.camera.cfg.height)
        return cv2.resize(floor, size, interpolation=cv2.INTER_NEAREST).astype(bool)

    def render_lidar3d(self, i: int, cull: bool = True) -> tuple[np.ndarray, np.ndarray, int]:
        """N×4 float32 points (base frame), the owner of each point, and smoke returns."""
        spin = self.lidar3d
        t, hit, dirs, o = spin.cast(self.world, self.T_site_base(i), cull)
        rng = _rng(self.scene, LIDAR3D, i)
        valid = np.isfinite(t) & (rng.random(t.shape) >= spin.dropout)
        r = (t + rng.normal(0.0, spin.noise_sigma, t.shape)).astype(np.float32)
        spurious = (_smoke_returns(self.scene, rng, r, valid) if self.scene.variant == "smoke"
                    else np.zeros(t.shape, dtype=bool))
        valid = (valid | spurious) & (r >= spin.range_min)
        solid = valid & ~spurious
        n = _normals(self.world, o + t[solid][:, None] * dirs[solid], hit[solid])
        intensity = np.zeros(t.shape, dtype=np.float32)
        intensity[solid] = self.world.reflectivity[hit[solid]] * np.abs(
            np.einsum("ki,ki->k", n, dirs[solid]))
        intensity[spurious] = rng.uniform(0.0, 0.05, int(spurious.sum()))
        pts = np.empty((int(valid.sum()), 4), dtype=np.float32)
        pts[:, :3] = spin.dirs[valid] * r[valid][:, None]
        pts[:, 3] = np.clip(intensity[valid], 0.0, 1.0)
        owner = np.where(spurious, SMOKE_OWNER, self.world.surface_owner[np.maximum(hit, 0)])[valid]
        return pts, owner, int((spurious & valid).sum())

    def render_lidar2d(self, i: int, cull: bool = True) -> tuple[np.ndarray, np.ndarray, int]:
        """Ranges (inf = no return), owner per beam (−1 none) and smoke returns."""
        spin = self.lidar2d
        t, hit, _, _ = spin.cast(self.world, self.T_site_base(i) @ spin.T_base_sensor, cull)
        t, hit = t[0], hit[0]
        rng = _rng(self.scene, LIDAR2D, i)
        valid = np.isfinite(t) & (rng.random(t.shape) >= spin.dropout)
        r = (t + rng.normal(0.0, spin.noise_sigma, t.shape)).astype(np.float32)
        spurious = (_smoke_returns(self.scene, rng, r, valid) if self.scene.variant == "smoke"
                    else np.zeros(t.shape, dtype=bool))
        valid = (valid | spurious) & (r >= spin.range_min)
        owner = np.where(spurious, SMOKE_OWNER, self.world.surface_owner[np.maximum(hit, 0)])
        owner = np.where(valid, owner, -1)
        return np.where(valid, r, np.float32(np.inf)).astype(np.float32), owner, int(spurious.sum())

    def odometry(self, i: int) -> Odometry:
        x, y, yaw = self.odom_poses[i]
        z = self.scene.sensors.lidar3d.height
        origin = self.scene.site.origin
        geo: dict[str, float] = {}
        if origin is not None:
            lat, lon = to_geo(origin, float(x), float(y))
            geo = {"latitude": lat, "longitude": lon, "altitude": origin.altitude + z}
        return Odometry(header=self._header(i, "site"), x=float(x), y=float(y), z=z,
                        yaw=_wrap(float(yaw)), v_forward=float(self.odom_twist[i, 0]),
                        yaw_rate=float(self.odom_twist[i, 1]), **geo)

    def _header(self, i: int, frame_id: str) -> Header:
        return Header(stamp=float(self.stamps[i]), frame_id=frame_id, seq=i, robot_id=self.robot_id)

    # --- frames -----------------------------------------------------------------------

    def frame(self, i: int, cull: bool = True) -> SimFrame:
        """Render frame ``i`` (0 ≤ i < n_frames); ``cull=False`` ray-casts every ray against
        every solid (the slow reference)."""
        if not 0 <= i < self.n_frames:
            raise IndexError(f"frame {i} is outside 0..{self.n_frames - 1}")
        cfg = self.scene.sensors
        t0 = time.perf_counter()
        bgr, cam_owner, _ = self.render_camera(i, cull)
        ok, jpeg = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, cfg.camera.jpeg_quality])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        t1 = time.perf_counter()
        pts, pt_owner, spur3 = self.render_lidar3d(i, cull)
        t2 = time.perf_counter()
        ranges, beam_owner, spur2 = self.render_lidar2d(i, cull)
        t3 = time.perf_counter()
        spin = self.lidar2d
        image = CompressedImage(header=self._header(i, "camera"), format="jpeg",
                                width=cfg.camera.width, height=cfg.camera.height,
                                data=jpeg.tobytes())
        points = PointCloud(header=self._header(i, "base"), points=pts)
        scan = LaserScan(header=self._header(i, "lidar2d"), angle_min=spin.az0,
                         angle_increment=spin.step, range_min=spin.range_min,
                         range_max=spin.range_max, ranges=ranges)
        truth = self.frame_truth(i, cam_owner, pt_owner, beam_owner, ranges, spur3, spur2)
        t4 = time.perf_counter()
        ms = {"camera": (t1 - t0) * 1e3, "lidar3d": (t2 - t1) * 1e3, "lidar2d": (t3 - t2) * 1e3,
              "truth": (t4 - t3) * 1e3}
        return SimFrame(seq=i, stamp=float(self.stamps[i]), image=image, points=points, scan=scan,
                        odom=self.odometry(i), truth=truth, keys=self.keys, render_ms=ms)

    def frames(self, start: int = 0, stop: int | None = None) -> Iterator[SimFrame]:
        for i in range(max(start, 0), min(self.n_frames if stop is None else stop, self.n_frames)):
            yield self.frame(i)

    # --- ground truth -----------------------------------------------------------------

    def frame_truth(self, i: int, cam_owner: np.ndarray, pt_owner: np.ndarray,
                    beam_owner: np.ndarray, ranges: np.ndarray, spur3: int,
                    spur2: int) -> FrameTruth:
        """What frame ``i``'s sensors saw, from the owner of every pixel, point and beam."""
        world, cam = self.world, self.camera
        t_site_base = self.T_site_base(i)
        t_base_site = invert(t_site_base)
        n_own = len(world.owners)
        pixels = np.bincount(cam_owner[cam_owner >= 0], minlength=n_own)
        points = np.bincount(pt_owner[pt_owner >= 0], minlength=n_own)
        beams = np.bincount(beam_owner[beam_owner >= 0], minlength=n_own)
        lists: dict[str, list[SeenObject]] = {"person": [], "obstacle": [], "collapse": []}
        for obj in world.objects:
            k = obj.owner
            if obj.category != "person" and pixels[k] + points[k] + beams[k] == 0:
                continue
            box = None
            if pixels[k]:
                rows, cols = np.nonzero(cam_owner == k)
                box = (float(cols.min() * cam.sx), float(rows.min() * cam.sy),
                       float((cols.max() + 1) * cam.sx - 1), float((rows.max() + 1) * cam.sy - 1))
            c = t_base_site[:3, :3] @ np.array(obj.box[0]) + t_base_site[:3, 3]
            lists["obstacle" if obj.category == "debris" else obj.category].append(SeenObject(
                id=obj.id, kind=obj.kind, position_base=(float(c[0]), float(c[1]), float(c[2])),
                distance=float(math.hypot(c[0], c[1])), bearing=float(math.atan2(c[1], c[0])),
                pixels=int(pixels[k]), image_box=box, lidar3d_points=int(points[k]),
                lidar2d_beams=int(beams[k])))
        x, y, yaw = self.poses[i]
        free = self.occupancy.free_ahead(float(x), float(y), float(yaw))
        ox, oy, oyaw = self.odom_poses[i]
        return FrameTruth(
            seq=i, stamp=float(self.stamps[i]), pose=(float(x), float(y), _wrap(float(yaw))),
            odom=(float(ox), float(oy), _wrap(float(oyaw))),
            floor_ahead_accessible=free >= FLOOR_AHEAD_M, free_ahead_m=free,
            floor_fraction=float(pixels[FLOOR] / cam_owner.size), people=lists["person"],
            obstacles=lists["obstacle"], hazards=lists["collapse"],
            doors=self._seen_doors(t_site_base, ranges), lidar3d_spurious=spur3,
            lidar2d_spurious=spur2)

    def _seen_doors(self, t_site_base: np.ndarray, ranges: np.ndarray) -> list[SeenDoor]:
        """Doors in front of the 2D LiDAR and within its range, with their angular span."""
        spin, cam = self.lidar2d, self.camera
        t_l2d_site = invert(t_site_base @ spin.T_base_sensor)
        t_cam_site = invert(t_site_base @ cam.T_base_cam)
        angles = spin.az0 + spin.step * np.arange(spin.n)
        out = []
        for d in self.world.doors:
            jambs = np.array([[*d.jambs[0], 0.0], [*d.jambs[1], 0.0]])
            j = jambs @ t_l2d_site[:3, :3].T + t_l2d_site[:3, 3]
            mid = j.mean(axis=0)
            dist = float(math.hypot(mid[0], mid[1]))
            if mid[0] <= 0.1 or (j[:, 0] <= 0).any() or dist > spin.range_max:
                continue
            bearings = np.arctan2(j[:, 1], j[:, 0])
            left, right = float(bearings.max()), float(bearings.min())
            # beams across the doorway that reach its near face (nothing in front of it)
            inside = (angles >= right) & (angles <= left)
            a, edge = j[0, :2], j[1, :2] - j[0, :2]
            normal = np.array([-edge[1], edge[0]]) / np.linalg.norm(edge)
            offset = float(normal @ a)  # signed distance of the doorway's centre line
            dirs = np.stack([np.cos(angles[inside]), np.sin(angles[inside])], axis=1)
            with np.errstate(divide="ignore", invalid="ignore"):
                to_face = (abs(offset) - d.thickness / 2) / np.abs(dirs @ normal)
            clear = ranges[inside] >= to_face - 0.05
            corners = np.array([[*d.jambs[0], 0.0], [*d.jambs[1], 0.0],
                                [*d.jambs[0], d.height], [*d.jambs[1], d.height]])
            pc = corners @ t_cam_site[:3, :3].T + t_cam_site[:3, 3]
            box, in_fov = None, False
            if (pc[:, 2] > _NEAR).all():
                uv = pc @ cam.K.T
                u, v = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
                w, h = cam.cfg.width, cam.cfg.height
                in_fov = bool(((u[:2] >= 0) & (u[:2] <= w - 1)).all())
                x1, x2 = max(u.min(), 0.0), min(u.max(), w - 1.0)
                y1, y2 = max(v.min(), 0.0), min(v.max(), h - 1.0)
                if x2 > x1 and y2 > y1:
                    box = (float(x1), float(y1), float(x2), float(y2))
            out.append(SeenDoor(id=d.id, state="OPEN" if d.state == "OPEN" else "CLOSED",
                                width=d.width, distance=dist, bearing_left=left,
                                bearing_right=right, in_camera_fov=in_fov, image_box=box,
                                visible_share=float(clear.mean()) if clear.size else 0.0))
        return out

    def ground_truth(self, frames: list[FrameTruth] | None = None) -> GroundTruth:
        """The site's ground truth; pass the rendered frames' truth to include it."""
        return build_ground_truth(self.world, self.occupancy, self.n_frames,
                                  self.trajectory.duration, self.trajectory.length, frames)


def iter_frames(scene: Scene, robot_id: str = DEFAULT_ROBOT_ID, start: int = 0,
                stop: int | None = None) -> Iterator[SimFrame]:
    """Render ``scene`` frame by frame (``start``/``stop`` are frame indices)."""
    yield from Simulator(scene, robot_id).frames(start, stop)


def ground_truth(scene: Scene, frames: list[FrameTruth] | None = None) -> GroundTruth:
    """Ground truth of ``scene`` (without rendering unless ``frames`` are given)."""
    return Simulator(scene).ground_truth(frames)
