"""Ground and ceiling planes: normal constraint, envelopes, determinism, KITTI road planes."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from common.datasets.kitti import iter_object_frames
from evaluation.lidar import MAX_GROUND_ANGLE_DEG, MAX_GROUND_HEIGHT_M, check_ground
from services.lidar.ground import envelope, find_ceiling
from services.lidar.params import LidarParams
from services.lidar.pipeline import process
from tests.lidar_scenes import Box, Scene, scan


def _pitch(points: np.ndarray, deg: float) -> np.ndarray:
    """The scan of a sensor pitched by ``deg`` (the floor appears tilted by as much)."""
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    out = points.copy()
    out[:, [0, 2]] = points[:, [0, 2]] @ np.array([[c, -s], [s, c]])
    return out


def test_floor_below_the_sensor_is_the_ground() -> None:
    r = process(scan(Scene(floor_z=-0.6)))
    assert r.ground is not None
    assert r.ground.d == pytest.approx(0.6, abs=0.02)
    assert r.ground.tilt_deg() < 0.5
    assert r.ceiling is None


def test_a_tilted_floor_within_the_constraint_is_found_with_its_tilt() -> None:
    r = process(_pitch(scan(Scene(floor_z=-0.6)), 8.0))
    assert r.ground is not None
    assert r.ground.tilt_deg() == pytest.approx(8.0, abs=0.5)


def test_a_floor_steeper_than_the_normal_constraint_is_no_ground() -> None:
    r = process(_pitch(scan(Scene(floor_z=-0.6)), 30.0))
    assert r.ground is None
    assert not r.hazards_known and r.clusters == []


def test_room_ceiling_is_found_and_roofs_are_not_a_ceiling() -> None:
    room = process(scan(Scene(floor_z=-0.5, ceiling_z=1.6)))
    assert room.ceiling is not None
    assert room.ceiling.d == pytest.approx(-1.6, abs=0.03)
    roofs = [Box((x, y, -0.5), (x + 4, y + 1.8, 1.0)) for x in (6, 14, 22) for y in (-8, 5)]
    outdoors = process(scan(Scene(floor_z=-0.5, boxes=roofs)))
    assert outdoors.ground is not None and outdoors.ceiling is None


def test_planes_are_repeatable() -> None:
    cloud = scan(Scene(floor_z=-0.5, ceiling_z=1.5, boxes=[Box((5, -1, -0.5), (6, 1, 0.5))]))
    a, b = process(cloud), process(cloud)
    assert a.ground is not None and b.ground is not None
    assert a.ground.normal.tolist() == b.ground.normal.tolist() and a.ground.d == b.ground.d
    assert [c.center for c in a.clusters] == [c.center for c in b.clusters]


def test_envelope_picks_the_lowest_and_highest_point_per_cell() -> None:
    rng = np.random.default_rng(5)
    xyz = rng.uniform(0, 4, (3000, 3))
    for lowest in (True, False):
        got = envelope(xyz, 1.0, lowest)
        cells = np.floor(xyz[:, :2]).astype(int)
        want = set()
        for cell in {tuple(c) for c in cells}:
            idx = np.flatnonzero((cells == cell).all(axis=1))
            want.add(int(idx[np.argmin(xyz[idx, 2]) if lowest else np.argmax(xyz[idx, 2])]))
        assert set(got.tolist()) == want


def test_ground_agrees_with_kitti_road_planes(data: Path) -> None:
    frames = list(iter_object_frames(data / "kitti" / "object"))
    assert len(frames) == 8
    for frame in frames:
        fit = process(frame.points(), LidarParams()).ground
        check = check_ground(fit, frame, frame.calibration().T_cam_lidar3d)
        assert check.angle_deg is not None and check.height_m is not None, frame.name
        assert check.angle_deg <= MAX_GROUND_ANGLE_DEG, (frame.name, check)
        assert abs(check.height_m) <= MAX_GROUND_HEIGHT_M, (frame.name, check)


def test_a_street_has_no_ceiling(data: Path) -> None:
    """KITTI's top beam (+2°) grazing walls and cars fit a 'plane' 0.2–0.6 m above the sensor
    on 4 of these 28 frames before the elevation test (services/lidar/ground.py)."""
    for folder in ("object", "more"):
        for frame in iter_object_frames(data / "kitti" / folder):
            assert process(frame.points(), LidarParams()).ceiling is None, (folder, frame.name)


def test_a_ceiling_seen_only_at_the_horizon_is_no_ceiling() -> None:
    """A level patch 0.4 m above the sensor and 10–20 m away (seen at 1–2.3°) is no
    ceiling; the same patch 1.6 m up and 5–10 m away (9–18°) is one."""
    rng = np.random.default_rng(3)

    def patch(z: float, r0: float, r1: float) -> np.ndarray:
        r, a = rng.uniform(r0, r1, 4000), rng.uniform(-np.pi, np.pi, 4000)
        return np.stack([r * np.cos(a), r * np.sin(a), np.full(4000, z)], axis=1)

    kw = dict(cell=0.5, threshold=0.1, iterations=100, max_tilt_deg=15.0, min_inliers=20,
              min_extent=2.0, seed=0)
    low, high = patch(0.4, 10.0, 20.0), patch(1.6, 5.0, 10.0)
    level = np.ones(4000, dtype=bool)
    assert find_ceiling(low, level, None, min_elevation_deg=0.0, **kw) is not None
    assert find_ceiling(low, level, None, min_elevation_deg=4.0, **kw) is None
    fit = find_ceiling(high, level, None, min_elevation_deg=4.0, **kw)
    assert fit is not None and fit.d == pytest.approx(-1.6, abs=0.02)
