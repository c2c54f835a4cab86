"""Floor accessibility and obstacles on synthetic corridors, plus real KITTI geometry."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from common.data import data_root
from common.messages import FloorObstacle
from evaluation.floor import FloorTruth, score_floor
from services.vision.floor import (
    FloorConfig,
    FloorPlane,
    FloorResult,
    assess_floor,
    expected_floor,
    free_ahead,
    lidar_floor_mask,
)
from tests.helpers import require

W, H = 640, 480
FLOOR = (70, 100, 140)  # BGR, a brown floor


def corridor(seed: int = 0, boxes: tuple[tuple[int, int, int, int, tuple[int, int, int]], ...] = (),
             tiles: bool = True) -> np.ndarray:
    """A corridor in perspective: floor trapezoid narrowing to the far wall, two side walls,
    a ceiling, transverse floor seams, noise; ``boxes`` (x1, y1, x2, y2, colour) stand on it."""
    rng = np.random.default_rng(seed)
    img = np.zeros((H, W, 3), np.uint8)
    far = (W // 2 - 60, 200, W // 2 + 60, 250)  # the far wall, x1 y1 x2 y2
    img[:] = (225, 225, 225)
    cv2.fillPoly(img, [np.array([(0, 0), (far[0], far[1]), (far[0], far[3]), (0, H)])],
                 (190, 195, 200))
    cv2.fillPoly(img, [np.array([(W, 0), (far[2], far[1]), (far[2], far[3]), (W, H)])],
                 (175, 180, 185))
    cv2.rectangle(img, far[:2], far[2:], (150, 160, 165), -1)
    floor = np.array([(0, H), (W, H), (far[2], far[3]), (far[0], far[3])])
    cv2.fillPoly(img, [floor], FLOOR)
    if tiles:
        for k in range(1, 8):  # seams get closer towards the far wall
            y = int(far[3] + (H - far[3]) * (k / 8) ** 2)
            half = (W / 2 - 60) * (y - far[3]) / (H - far[3]) + 60
            cv2.line(img, (int(W / 2 - half), y), (int(W / 2 + half), y), (60, 88, 125), 1)
    for x1, y1, x2, y2, colour in boxes:
        cv2.rectangle(img, (x1, y1), (x2, y2), colour, -1)
        cv2.rectangle(img, (x1, y1), (x2, y2), tuple(int(v * 0.6) for v in colour), 2)
    noise = rng.normal(0, 4, img.shape)
    return np.clip(img + noise, 0, 255).astype(np.uint8)


def test_open_corridor_is_accessible_and_triangular() -> None:
    result = assess_floor(corridor())
    assert result.accessible, result.reason
    assert result.shape == "triangle" and result.source == "image"
    assert result.obstacles == []
    assert 0.2 < result.floor_fraction < 0.5
    # the polygon narrows towards the far wall: its top is near y = 250
    assert abs(result.polygon[:, 1].min() - 250) < 15


def test_corridor_blocked_by_debris_is_not_accessible() -> None:
    blocked = corridor(boxes=((20, 330, 620, 430, (60, 60, 80)),))
    result = assess_floor(blocked)
    assert not result.accessible and result.shape == "blocked", result.reason
    assert result.obstacles == []


def test_obstacle_on_the_floor_is_found_with_its_top() -> None:
    box = (270, 300, 350, 390)
    result = assess_floor(corridor(boxes=((*box, (40, 140, 50)),)))
    assert result.accessible, result.reason
    assert len(result.obstacles) == 1
    found = result.obstacles[0]
    assert abs(found.box[0] - box[0]) < 12 and abs(found.box[2] - box[2]) < 12
    assert abs(found.box[3] - box[3]) < 12
    assert abs(found.top[1] - box[1]) < 10


def test_tall_obstacle_top_comes_from_the_segments_above_the_floor() -> None:
    box = (280, 120, 340, 380)  # rises far above the floor's apex (y = 250)
    result = assess_floor(corridor(boxes=((*box, (40, 40, 150)),)))
    assert result.accessible, result.reason
    assert len(result.obstacles) == 1
    assert abs(result.obstacles[0].top[1] - box[1]) < 12


def test_height_in_metres_from_the_floor_plane() -> None:
    # camera 1.2 m above a level floor, fx = fy = 500: an object 4 m ahead, 0.8 m tall
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    plane = FloorPlane.make((0, -1, 0), 1.2, K)
    bottom_v = 240 + 500 * 1.2 / 4
    top_v = 240 + 500 * (1.2 - 0.8) / 4
    assert plane.height((320, bottom_v), top_v) == pytest.approx(0.8, abs=1e-9)
    assert plane.height((320, 100), 50) is None  # above the horizon: not on the floor
    box = (270, 300, 350, 390)
    result = assess_floor(corridor(boxes=((*box, (40, 140, 50)),)), plane=plane)
    obs = result.obstacles[0]
    expected = plane.height(((obs.box[0] + obs.box[2]) / 2, obs.box[3]), obs.top[1])
    assert obs.height_m is not None and obs.height_m == pytest.approx(expected)
    assert obs.height_m > 0


def test_score_floor_on_drawn_ground_truth() -> None:
    obstacle = (270, 300, 350, 390)
    samples = [
        (corridor(seed=1), FloorTruth(True)),
        (corridor(seed=2, boxes=((*obstacle, (40, 140, 50)),)), FloorTruth(True, (obstacle,))),
        (corridor(seed=3, boxes=((20, 330, 620, 430, (60, 60, 80)),)), FloorTruth(False)),
        (corridor(seed=4, boxes=((0, 280, 640, 480, (90, 90, 90)),)), FloorTruth(False)),
    ]
    score = score_floor(samples)
    assert score.frames == 4 and score.accuracy == 1.0
    assert score.obstacle_recall == 1.0 and score.obstacle_precision == 1.0
    # a wrong truth is counted as wrong: the scorer can fail
    wrong = score_floor([(corridor(seed=1), FloorTruth(False))])
    assert wrong.accuracy == 0.0


def test_lidar_floor_replaces_a_dark_camera() -> None:
    """KITTI 000000: velodyne ground points through the real calibration give the road."""
    from common.datasets.kitti import iter_object_frames, plane_in_velo

    root = require(data_root() / "kitti" / "object")
    frame = next(iter_object_frames(root))
    calib = frame.calibration()
    road = frame.plane()
    assert road is not None
    plane_v = plane_in_velo(road, calib.T_cam_lidar3d)
    size = frame.image_size()
    mask = lidar_floor_mask(frame.points(), calib, (plane_v[:3], float(plane_v[3])), size)
    assert mask.shape[1] == FloorConfig().work_width
    result = assess_floor(None, size, lidar_mask=mask)
    assert result.source == "lidar"
    assert result.accessible, result.reason  # the road ahead is open
    rows = np.where(mask.any(axis=1))[0]
    assert rows.min() > mask.shape[0] * 0.4  # the ground lies below the horizon


def test_kitti_car_height_from_the_road_plane() -> None:
    """Label boxes + the AVOD road plane: the pixel height of cars gives ≈ their real height."""
    from common.datasets.kitti import iter_object_frames

    root = require(data_root() / "kitti" / "object")
    checked = 0
    for frame in iter_object_frames(root):
        plane_cam = frame.plane()
        assert plane_cam is not None
        calib = frame.calibration()
        plane = FloorPlane.make(plane_cam[:3], float(plane_cam[3]), calib.K)
        for lab in frame.labels():
            if lab.type != "Car" or lab.occluded > 0 or lab.truncated > 0.1:
                continue
            x1, y1, x2, y2 = lab.bbox
            h = plane.height(((x1 + x2) / 2, y2), y1)
            assert h is not None
            assert h == pytest.approx(lab.dimensions[0], rel=0.35), (frame.name, lab.bbox)
            checked += 1
    assert checked >= 5


def test_dark_frame_without_lidar_says_why() -> None:
    dark = np.zeros((H, W, 3), np.uint8)
    result = assess_floor(dark, use_image=False)
    assert not result.accessible and result.shape == "none"
    assert "no usable floor source" in result.reason
    m = cv2.cvtColor(np.zeros((10, 10), np.uint8), cv2.COLOR_GRAY2BGR)
    assert not assess_floor(m).accessible


# --- the floor plane: prior, vanishing point, the way ahead ------------------------------

# A camera 0.5 m above a level floor, pitched 10° down, fx = fy = 320 on 640×480.
PITCH = np.radians(10.0)
K_SIM = np.array([[320.0, 0, 319.5], [0, 320.0, 239.5], [0, 0, 1]])
PLANE = FloorPlane.make((0.0, -np.cos(PITCH), -np.sin(PITCH)), 0.5, K_SIM)


def floor_row(distance: float) -> float:
    """Image row (full frame) of the floor ``distance`` m ahead of the camera."""
    return 239.5 + 320.0 * np.tan(np.arctan2(0.5, distance) - PITCH)


def test_prior_is_the_floor_below_the_horizon_within_range() -> None:
    c = FloorConfig(max_range_m=10.0)
    prior = PLANE.prior((640, 480), c) > 0
    assert prior.shape == (240, 320)
    horizon = 239.5 - 320.0 * np.tan(PITCH)  # ≈ 183
    rows = np.flatnonzero(prior[:, 160])
    assert rows.max() == 239  # the near floor is in
    # the topmost prior row looks at the floor about 10 m away, below the horizon
    assert abs((rows.min() + 0.5) * 2 - 0.5 - floor_row(10.0)) <= 2.5
    assert rows.min() * 2 > horizon
    assert not prior[: int(horizon / 2)].any()


def test_vanishing_point_is_on_the_horizon_above_the_apex() -> None:
    floor = np.zeros((240, 320), np.uint8)
    cv2.fillPoly(floor, [np.array([(0, 239), (319, 239), (200, 110), (190, 110)])], 255)
    u, v = PLANE.vanishing(floor, (640, 480)) or (0.0, 0.0)
    assert abs(u - 195) <= 1  # the apex's column
    assert abs((v + 0.5) * 2 - 0.5 - (239.5 - 320.0 * np.tan(PITCH))) < 1e-6


def test_free_ahead_follows_the_strip_in_front_of_the_robot() -> None:
    c = FloorConfig()
    strip = PLANE.strip((640, 480), c)
    full = np.full((240, 320), 255, np.uint8)
    assert free_ahead(full, strip) == pytest.approx(c.ahead_m + c.robot_width_m / 2)
    blocked = full.copy()
    y = int(floor_row(1.2) / 2)
    blocked[y - 4 : y, 150:170] = 0  # something 1.2 m ahead, inside the robot's width
    assert free_ahead(blocked, strip) == pytest.approx(1.1, abs=0.15)
    aside = full.copy()
    aside[y - 4 : y, 0:60] = 0  # far to the left of the way ahead: not in the way
    assert free_ahead(aside, strip) == pytest.approx(c.ahead_m + c.robot_width_m / 2)
    high = FloorPlane.make((0.0, -1.0, 0.0), 5.0, K_SIM)  # floor seen only from ~6 m on
    assert free_ahead(full, high.strip((640, 480), c)) is None


# --- the expected floor: the walls' lines to the vanishing point -------------------------

VP = (160.0, 90.0)


def corridor_mask() -> np.ndarray:
    """Working-resolution floor of a corridor: its sides run to VP and leave the frame."""
    floor = np.zeros((240, 320), np.uint8)
    cv2.fillPoly(floor, [np.array([(0, 239), (0, 180), (150, 96), (170, 96), (319, 180), (319, 239)])],
                 255)
    return floor


def test_expected_floor_holds_an_obstacle_along_a_wall_but_not_a_doorway() -> None:
    floor = corridor_mask()
    # a box along the right wall: the floor's boundary runs along its inner face
    box = np.array([(250, 140), (290, 163), (280, 175), (240, 152)])
    cv2.fillPoly(floor, [box], 0)
    # a doorway on the left: floor reaching out beyond the wall's line
    cv2.fillPoly(floor, [np.array([(30, 160), (60, 143), (45, 125), (15, 142)])], 255)
    extent = expected_floor(floor, FloorConfig(), VP) > 0
    inside = np.zeros_like(floor)
    cv2.fillPoly(inside, [box], 255)
    assert extent[inside > 0].mean() > 0.9  # the box is where the floor would be
    door = np.zeros_like(floor)
    cv2.fillPoly(door, [np.array([(30, 160), (60, 143), (45, 125), (15, 142)])], 255)
    beyond = (door > 0) & (floor > 0)
    wall_beside = np.zeros_like(floor, dtype=bool)
    wall_beside[118:132, 40:70] = True  # wall above the doorway's floor
    assert not (extent & wall_beside & (floor == 0)).any()
    assert beyond.any()
    # the convex hull alone (no vanishing point) spans the wall beside the doorway
    hull = expected_floor(floor, FloorConfig()) > 0
    assert (hull & wall_beside & (floor == 0)).any()


# --- scoring -------------------------------------------------------------------------------


def result_with(*boxes: tuple[float, float, float, float]) -> FloorResult:
    obs = [FloorObstacle(box=b, top=(b[0], b[1])) for b in boxes]
    return FloorResult(True, 1.0, 0.5, "triangle", np.zeros((0, 2)), obs, "image", "",
                       np.zeros((240, 320), np.uint8))


def test_score_counts_ignored_objects_as_neither_found_nor_false(monkeypatch: pytest.MonkeyPatch
                                                                ) -> None:
    import evaluation.floor as floor_mod

    found, person, wall = (100, 100, 200, 200), (300, 100, 340, 260), (500, 0, 639, 300)
    monkeypatch.setattr(floor_mod, "assess_floor",
                        lambda *a, **k: result_with(found, person, wall, found))
    truth = FloorTruth(True, obstacles=[(105, 95, 210, 205), (10, 300, 60, 350)], heights=[0.5, None],
                       ignore=[(295, 90, 345, 270)])
    score = floor_mod.score_floor([(np.zeros((480, 640, 3), np.uint8), truth)])
    assert score.obstacles == 2 and score.found == 1  # one to one: the duplicate is false
    assert score.reported == 4 and score.ignored == 1 and score.false == 2
    assert score.obstacle_recall == 0.5 and score.obstacle_precision == pytest.approx(1 / 3)
