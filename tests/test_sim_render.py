"""Rendering: determinism, LiDAR geometry, doors in the 2D scan, night and smoke, camera ↔
LiDAR consistency through the calibration, odometry, and culling against brute force."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from common import codec
from common.geometry import project, transform
from common.messages import Calibration, CompressedImage, LaserScan, Odometry, PointCloud
from services.sim.render import Simulator, iter_frames
from services.sim.scene import load_scene
from tests.test_sim_scene import small_scene

WALL_FACE_SOUTH = -1.2 + 0.15 / 2  # the small site's corridor wall, robot side
WALL_FACE_ROOM_NORTH = 3.5 - 0.15 / 2


def _decode(img: CompressedImage, flags: int = cv2.IMREAD_COLOR) -> np.ndarray:
    out = cv2.imdecode(np.frombuffer(img.data, np.uint8), flags)
    assert out is not None
    return np.asarray(out)


def _gray(img: CompressedImage) -> np.ndarray:
    return _decode(img, cv2.IMREAD_GRAYSCALE) / 255.0


def _site_points(sim: Simulator, i: int, pts: np.ndarray) -> np.ndarray:
    return transform(sim.T_site_base(i), pts[:, :3])


@pytest.fixture(scope="module")
def default_sim() -> Simulator:
    return Simulator(load_scene("default"))


def test_same_seed_gives_identical_bytes_and_other_seed_differs() -> None:
    a, b = Simulator(small_scene()), Simulator(small_scene())
    c = Simulator(small_scene(seed=8))
    for i in (0, 5):
        fa, fb, fc = a.frame(i), b.frame(i), c.frame(i)
        for (ka, ma), (kb, mb) in zip(fa.messages(), fb.messages(), strict=True):
            assert ka == kb and codec.encode(ma) == codec.encode(mb)
        assert fa.truth == fb.truth
        assert fa.image.data != fc.image.data
        assert not np.array_equal(fa.scan.ranges, fc.scan.ranges)
    assert a.ground_truth().model_dump_json() == b.ground_truth().model_dump_json()


def test_frames_are_independent_of_render_order() -> None:
    sim = Simulator(small_scene())
    late = sim.frame(7)
    sim.frame(2)
    assert codec.encode(sim.frame(7).points) == codec.encode(late.points)
    assert [f.seq for f in iter_frames(small_scene(), start=3, stop=6)] == [3, 4, 5]


def test_message_types_frames_and_keys() -> None:
    sim = Simulator(small_scene(), robot_id="r7")
    f = sim.frame(0)
    assert isinstance(f.image, CompressedImage) and f.image.format == "jpeg"
    assert (f.image.width, f.image.height) == (640, 480)
    assert _gray(f.image).shape == (480, 640)
    assert isinstance(f.points, PointCloud) and f.points.points.dtype == np.float32
    assert f.points.header.frame_id == "base" and f.image.header.frame_id == "camera"
    assert isinstance(f.scan, LaserScan) and len(f.scan.ranges) == 720
    assert isinstance(f.odom, Odometry) and f.odom.header.frame_id == "site"
    assert {m.header.stamp for _, m in f.messages()} == {f.stamp}
    assert [k for k, _ in f.messages()] == [
        "sar/r7/sensor/camera/front/image", "sar/r7/sensor/lidar3d/top/points",
        "sar/r7/sensor/lidar2d/front/scan", "sar/r7/sensor/odom"]
    stamps = sim.stamps
    assert np.allclose(np.diff(stamps), 0.1)


def test_lidar3d_returns_land_on_walls_floor_and_the_person() -> None:
    sim = Simulator(small_scene())
    f = sim.frame(0)
    p = _site_points(sim, 0, f.points.points)
    noise = 5 * sim.scene.sensors.lidar3d.noise_sigma
    interior_x = (p[:, 0] > -0.8) & (p[:, 0] < 7.8)  # away from the corridor's end walls
    interior = (np.abs(p[:, 1]) < 0.95) & interior_x
    floor = (p[:, 2] < 0.1) & interior & (np.hypot(p[:, 0] - 6.5, p[:, 1]) > 0.5)
    assert floor.sum() > 500 and np.abs(p[floor, 2]).max() < noise
    wall = (p[:, 1] < WALL_FACE_SOUTH + 0.2) & (p[:, 2] > 0.2) & (p[:, 2] < 2.4) & interior_x
    assert wall.sum() > 200 and np.abs(p[wall, 1] - WALL_FACE_SOUTH).max() < noise
    # the standing person at (6.5, 0), 3.1 m away: a column of points from the shoes up to
    # where the top ring (+15°, mounted at 0.55 m) reaches, 0.55 + 3.1·tan 15° ≈ 1.38 m
    pts, owner, _ = sim.render_lidar3d(0)
    assert np.array_equal(pts, f.points.points)
    (obj,) = [o for o in sim.world.objects if o.id == "p1"]
    person = owner == obj.owner
    assert person.sum() >= 20
    assert f.truth.people[0].lidar3d_points == person.sum()
    (cx, cy, cz), (length, width, height), _ = obj.box
    q = p[person]
    assert (np.abs(q[:, 0] - cx) < length / 2 + noise).all()
    assert (np.abs(q[:, 1] - cy) < width / 2 + noise).all()
    assert q[:, 2].min() < 0.1 and 1.3 < q[:, 2].max() < 1.45
    # nothing returns from beyond the room's walls or below the floor
    assert p[:, 1].max() < WALL_FACE_ROOM_NORTH + noise and p[:, 2].min() > -noise


def test_lidar2d_ranges_match_the_walls() -> None:
    sim = Simulator(small_scene())
    f = sim.frame(0)
    scan = f.scan
    angles = scan.angles()
    mount = sim.lidar2d.T_base_sensor[:3, 3]
    # facing north from (3.45, -0.5); the 2D LiDAR sits 0.08 m ahead of base
    y0 = -0.5 + mount[0]
    back = np.abs(np.abs(angles) - math.pi) < 0.02
    assert np.allclose(scan.ranges[back], y0 - WALL_FACE_SOUTH, atol=0.04)
    ahead = np.abs(angles) < 0.02  # through the open doorway to the room's far wall
    assert np.allclose(scan.ranges[ahead], WALL_FACE_ROOM_NORTH - y0, atol=0.04)


def _paper001(scan: LaserScan, left: float, right: float) -> tuple[float, float, float]:
    """Mean range in a door's span and in the spans of half its width on either side."""
    angles = scan.angles()
    r = np.where(np.isfinite(scan.ranges), scan.ranges, scan.range_max)
    half = (left - right) / 2

    def mean(lo: float, hi: float) -> float:
        sel = (angles >= lo) & (angles <= hi)
        assert sel.sum() >= 5
        return float(r[sel].mean())

    return mean(right, left), mean(left, left + half), mean(right - half, right)


@pytest.mark.parametrize("state", ["open", "closed"])
def test_door_state_is_visible_in_the_2d_scan(state: str) -> None:
    sim = Simulator(small_scene(door_state=state))
    f = sim.frame(0)
    (door,) = f.truth.doors
    assert door.state == state.upper() and door.in_camera_fov and door.visible_share == 1.0
    inside, left, right = _paper001(f.scan, door.bearing_left, door.bearing_right)
    if state == "open":
        assert inside - left > 0.4 and inside - right > 0.4
    else:
        assert abs(inside - left) <= 0.4 and abs(inside - right) <= 0.4


def test_default_scene_doors_read_right_when_faced(default_sim: Simulator) -> None:
    """The default path stops to face door A (open) and door C (closed)."""
    states: dict[str, set[str]] = {}
    for i in range(default_sim.n_frames):
        x, y, yaw = default_sim.poses[i]
        if abs(math.sin(yaw)) < 0.999:  # facing north or south only
            continue
        frame = default_sim.frame(i)
        for d in frame.truth.doors:
            if d.distance < 1.5:
                inside, left, right = _paper001(frame.scan, d.bearing_left, d.bearing_right)
                is_open = max(abs(inside - left), abs(inside - right)) > 0.4
                states.setdefault(d.id, set()).add("OPEN" if is_open else "CLOSED")
    assert states == {"door-a": {"OPEN"}, "door-c": {"CLOSED"}}


def test_night_is_dark_and_smoke_is_hazed() -> None:
    frames = {v: Simulator(small_scene(variant=v)).frame(0) for v in ("day", "night", "smoke")}
    day, night, smoke = (_gray(frames[v].image) for v in ("day", "night", "smoke"))
    assert day.mean() > 0.2 and night.mean() < 0.05
    # dark channel prior: haze lifts the darkest channel everywhere
    def dark_channel(img: CompressedImage) -> float:
        bgr = _decode(img) / 255.0
        return float(cv2.erode(bgr.min(axis=2), np.ones((15, 15))).mean())
    assert dark_channel(frames["smoke"].image) > dark_channel(frames["day"].image) + 0.2
    assert smoke.mean() > day.mean() + 0.15


def test_smoke_gives_spurious_near_lidar_returns() -> None:
    near = 0.55  # nothing solid is this close to either LiDAR at frame 0
    counts = {}
    for v in ("day", "smoke"):
        f = Simulator(small_scene(variant=v)).frame(0)
        r3 = np.linalg.norm(f.points.points[:, :3], axis=1)
        counts[v] = (int((r3 < near).sum()), int((f.scan.ranges < near).sum()),
                     f.truth.lidar3d_spurious)
    assert counts["day"] == (0, 0, 0)
    n3, n2, spurious = counts["smoke"]
    assert n3 > 30 and n2 >= 1 and spurious >= n3


def test_camera_and_lidar_agree_through_the_calibration(default_sim: Simulator) -> None:
    """LiDAR points on the standing person project into its rendered pixels' box."""
    calib = default_sim.calibration()
    assert isinstance(calib, Calibration)
    assert math.isclose(calib.hfov(), math.radians(90), rel_tol=1e-6)
    i = default_sim.n_frames - 1
    pts, owner, _ = default_sim.render_lidar3d(i)
    person = default_sim.world.objects[[o.id for o in default_sim.world.objects]
                                       .index("victim-standing")]
    mine = pts[owner == person.owner, :3]
    assert len(mine) > 50
    uv, depth = project(calib.P, calib.T_cam_lidar3d, mine)
    seen = next(s for s in default_sim.frame(i).truth.people if s.id == "victim-standing")
    assert seen.image_box is not None
    x1, y1, x2, y2 = seen.image_box
    inside = ((uv[:, 0] >= x1 - 3) & (uv[:, 0] <= x2 + 3) & (uv[:, 1] >= y1 - 3)
              & (uv[:, 1] <= y2 + 3) & (depth > 0))
    assert inside.mean() > 0.95
    # and the person's pixels are where the image is red (the shirt)
    bgr = _decode(default_sim.frame(i).image)
    crop = bgr[int(y1):int(y2) + 1, int(x1):int(x2) + 1].astype(int)
    assert ((crop[..., 2] - crop[..., 1]) > 60).mean() > 0.1


def test_odometry_drifts_a_little_and_is_exact_without_noise() -> None:
    noiseless = small_scene().model_copy(deep=True)
    odo = noiseless.sensors.odometry.model_copy(
        update={"speed_sigma": 0.0, "yaw_rate_sigma": 0.0, "yaw_rate_bias_sigma": 0.0})
    sensors = noiseless.sensors.model_copy(update={"odometry": odo})
    exact = Simulator(noiseless.model_copy(update={"sensors": sensors}))
    assert np.allclose(exact.odom_poses, exact.poses, atol=1e-9)
    sim = Simulator(load_scene("default"))
    err = np.hypot(*(sim.odom_poses[:, :2] - sim.poses[:, :2]).T)
    assert 0 < err[-1] < 0.5
    last = sim.odometry(sim.n_frames - 1)
    assert last.latitude is not None and last.longitude is not None
    moving = sim.odometry(50)
    assert moving.v_forward is not None and abs(moving.v_forward - 0.5) < 0.1


@pytest.mark.parametrize("i", [0, 140, 300])
def test_culling_matches_brute_force(default_sim: Simulator, i: int) -> None:
    culled = default_sim.render_camera(i)
    brute = default_sim.render_camera(i, cull=False)
    assert np.array_equal(culled[0], brute[0]) and np.array_equal(culled[1], brute[1])
    for spin, pose in ((default_sim.lidar3d, default_sim.T_site_base(i)),
                       (default_sim.lidar2d,
                        default_sim.T_site_base(i) @ default_sim.lidar2d.T_base_sensor)):
        t1, h1, _, _ = spin.cast(default_sim.world, pose)
        t2, h2, _, _ = spin.cast(default_sim.world, pose, cull=False)
        assert np.array_equal(t1, t2) and np.array_equal(h1, h2)


def test_floor_mask_matches_the_frame_truth(default_sim: Simulator) -> None:
    mask = default_sim.floor_mask(40)
    truth = default_sim.frame(40).truth
    assert mask.shape == (480, 640)
    assert abs(mask.mean() - truth.floor_fraction) < 0.01
    # a corridor seen from its middle: floor fills the bottom rows, never the top ones
    assert mask[-20:].mean() > 0.95 and mask[:100].mean() == 0
