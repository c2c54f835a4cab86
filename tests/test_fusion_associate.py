"""Projection of cluster boxes, one-to-one matching, ground back-projection, shapes."""

from __future__ import annotations

import numpy as np
import pytest

from common.geometry import invert, iou_matrix, project
from common.messages import Plane
from services.fusion import associate as assoc
from services.fusion.params import FusionParams
from services.fusion.shapes import classify
from tests.test_fusion_support import F, H, W, calibration, cluster


def test_box_corners_follow_yaw() -> None:
    c = cluster(5.0, 0.0, size=(2.0, 1.0, 1.0), yaw=np.pi / 2)
    corners = assoc.box_corners([c])[0]
    assert np.ptp(corners[:, 0]) == pytest.approx(1.0)  # length now along y
    assert np.ptp(corners[:, 1]) == pytest.approx(2.0)
    assert np.ptp(corners[:, 2]) == pytest.approx(1.0)


def test_projection_in_front_behind_and_straddling() -> None:
    cal = calibration()
    ahead = cluster(5.0, 0.0, size=(0.4, 0.4, 1.0), z0=-0.5)
    behind = cluster(-5.0, 0.0)
    straddle = cluster(0.0, 0.0, size=(2.0, 0.4, 1.0))
    proj = assoc.project_boxes(assoc.box_corners([ahead, behind, straddle]), cal.P, cal.T_cam_lidar3d, W, H)
    # the front face (x = 4.8) spans ±0.2 m and ±0.5 m: f·0.2/4.8 = 16.7 px, f·0.5/4.8 = 41.7 px
    x1, y1, x2, y2 = proj.boxes[0]
    assert (x1, x2) == pytest.approx((W / 2 - F * 0.2 / 4.8, W / 2 + F * 0.2 / 4.8))
    assert (y1, y2) == pytest.approx((H / 2 - F * 0.5 / 4.8, H / 2 + F * 0.5 / 4.8))
    assert proj.visible.tolist() == [True, False, True]
    assert proj.behind.tolist() == [False, True, False]
    # a box reaching behind the camera is clipped at the near plane, not wrapped around
    assert proj.boxes[2][0] == pytest.approx(0.0) and proj.boxes[2][2] == pytest.approx(W)


def test_projection_agrees_with_common_geometry_on_kitti_like_offsets() -> None:
    cal = calibration(cam_height=0.3)
    c = cluster(8.0, 1.0, size=(0.6, 0.5, 1.8))
    corners = assoc.box_corners([c])[0]
    uv, depth = project(cal.P, cal.T_cam_lidar3d, corners)
    assert (depth > 0).all()
    box = assoc.project_boxes(corners[None], cal.P, cal.T_cam_lidar3d, W, H).boxes[0]
    np.testing.assert_allclose(box, [uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])


def test_match_is_one_to_one_and_respects_min_iou() -> None:
    a = np.array([[0, 0, 10, 10], [20, 0, 30, 10], [100, 100, 110, 110]], dtype=float)
    b = np.array([[21, 0, 31, 10], [1, 0, 11, 10], [200, 200, 210, 210]], dtype=float)
    m = assoc.match(a, np.ones(3, bool), b, min_iou=0.2, centre_weight=0.05)
    assert sorted((x.cluster, x.detection) for x in m) == [(0, 1), (1, 0)]
    none = assoc.match(a, np.array([False, False, True]), b, 0.2, 0.05)
    assert none == []  # clusters outside the image never match


def test_nearest_to_centre_breaks_an_iou_tie() -> None:
    det = np.array([[40, 0, 60, 100]], dtype=float)
    # both clusters overlap the box by the same IoU; the second is centred on it
    left = [30, 0, 50, 100]
    centred = [45, -50, 55, 150]
    boxes = np.array([left, centred], dtype=float)
    iou = iou_matrix(boxes, det)[:, 0]
    assert iou[0] == pytest.approx(iou[1])
    m = assoc.match(boxes, np.ones(2, bool), det, min_iou=0.1, centre_weight=0.05)
    assert [(x.cluster, x.detection) for x in m] == [(1, 0)]


def test_ground_back_projection_of_a_foot_pixel() -> None:
    cal = calibration(cam_height=0.5)
    plane = Plane(normal=(0.0, 0.0, 1.0), d=0.5)  # floor 0.5 m below base
    n_cam, d_cam = assoc.plane_in(plane, invert(cal.T_cam_lidar3d))
    foot = (W / 2, H / 2 + F * 1.0 / 4.0)  # 1 m below the camera axis at 4 m
    pts = assoc.ground_points(np.array([foot, [W / 2, H / 2 - 10]]), cal.P, n_cam, d_cam)
    base = (invert(cal.T_cam_lidar3d) @ np.append(pts[0], 1.0))[:3]
    np.testing.assert_allclose(base, [4.0, 0.0, -0.5], atol=1e-9)
    assert np.isnan(pts[1]).all()  # above the horizon: never meets the floor


@pytest.mark.parametrize(("size", "height", "label"), [
    ((0.5, 0.4, 1.7), None, "person"),
    ((1.8, 0.5, 0.3), 0.3, "person_lying"),
    ((4.0, 1.8, 1.5), None, "vehicle"),
    ((1.8, 0.6, 1.8), None, "cyclist"),
    ((6.0, 0.2, 2.6), None, "structure"),
    ((0.8, 0.8, 0.6), None, "obstacle"),
])
def test_shapes(size: tuple[float, float, float], height: float | None, label: str) -> None:
    shape = classify(cluster(5, 0, size=size, height=height), FusionParams())
    assert shape.label == label
    assert 0 < shape.confidence <= 1


def test_what_hangs_overhead_and_vertical_edges_are_structure() -> None:
    p = FusionParams()
    ring = cluster(5, 0, size=(2.0, 0.4, 0.2), z0=1.9, height=2.4)  # a ceiling ring's returns
    jamb = cluster(5, 0, size=(0.06, 0.04, 1.3))  # a door jamb seen edge-on
    panel = cluster(5, 0, size=(0.6, 0.04, 0.3))  # a low panel stays an obstacle
    assert classify(ring, p).label == "structure"
    assert classify(jamb, p).label == "structure"
    assert classify(panel, p).label == "obstacle"


def test_a_knocked_over_locker_is_no_lying_person() -> None:
    locker = cluster(5, 0, size=(1.8, 0.45, 0.4), height=0.5)
    assert classify(locker, FusionParams()).label != "person_lying"


def test_sparse_cluster_is_unknown() -> None:
    assert classify(cluster(5, 0, n=5), FusionParams()).label == "unknown"


def test_a_cluster_behind_where_a_box_stands() -> None:
    cal = calibration(cam_height=0.5)
    plane = Plane(normal=(0.0, 0.0, 1.0), d=0.5)  # floor 0.5 m below base, 1 m below the camera
    feet_row = H / 2 + F * 1.0 / 2.5  # the box's bottom edge meets the floor 2.5 m ahead
    boxes = np.array([[300, 50, 340, feet_row], [300, 50, 340, H / 2 - 5]], dtype=float)
    closest = np.array([[2.4, 0.0, 0.0], [3.3, 0.0, 0.0], [4.4, 0.0, 0.0]])
    behind = assoc.behind_feet(closest, boxes, cal.P, cal.T_cam_lidar3d, plane, tol_m=1.0, tol_share=0.3)
    # nearer than the feet, or within 1 m of them: its object; 1.9 m deeper: another one behind it
    assert behind[:, 0].tolist() == [False, False, True]
    assert not behind[:, 1].any()  # a bottom edge above the horizon says nothing of depth
    wide = assoc.behind_feet(closest, boxes, cal.P, cal.T_cam_lidar3d, plane, tol_m=1.0, tol_share=0.8)
    assert not wide[:, 0].any()  # 0.8 × 2.5 m = 2 m of tolerance
    assert not assoc.behind_feet(closest, boxes, cal.P, cal.T_cam_lidar3d, None, 1.0, 0.3).any()
    vetoed = assoc.match(np.array([[300, 50, 340, feet_row]] * 3, dtype=float), np.ones(3, bool), boxes[:1],
                         min_iou=0.1, centre_weight=0.05, allowed=np.array([[False], [True], [False]]))
    assert [(m.cluster, m.detection) for m in vetoed] == [(1, 0)]
