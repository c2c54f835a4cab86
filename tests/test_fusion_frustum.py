"""And back: a camera person box no cluster explains, searched in the raw scan."""

from __future__ import annotations

import numpy as np

from common.messages import Clusters, Header, Plane
from services.fusion import frustum
from services.fusion.core import Fusion
from services.fusion.params import FusionParams
from tests.lidar_scenes import Box, Scene, scan
from tests.test_fusion_support import calibration, cluster, detections, image_box, person

FLOOR = Plane(normal=(0.0, 0.0, 1.0), d=0.5)  # the floor at z = -0.5 (base = LiDAR = camera here)
#: 1.7 m tall, 8 m ahead; a chest 0.12 m proud of the body (a LiDAR sees a body's front as
#: rounded, not as one flat face, which the shapes take for a panel)
PERSON = [Box((7.8, -0.2, -0.5), (8.2, 0.2, 1.2)), Box((7.68, -0.06, 0.4), (7.8, 0.06, 1.0))]
WALL = Box((12.0, -6.0, -0.5), (12.3, 6.0, 2.5))  # behind it, 3 m tall
SCENE = Scene(floor_z=-0.5, boxes=[*PERSON, WALL])


def person_box() -> tuple[float, float, float, float]:
    return image_box(calibration(), cluster(8.0, 0.0, size=(0.4, 0.4, 1.7)))


def test_depth_groups_split_along_the_ray_nearest_first() -> None:
    groups = frustum.depth_groups(np.array([8.1, 12.0, 8.0, 12.2, 8.3]), gap=0.5)
    assert [sorted(g.tolist()) for g in groups] == [[0, 2, 4], [1, 3]]
    assert frustum.depth_groups(np.zeros(0), 0.5) == []


def test_the_person_behind_a_box_is_found_in_the_raw_points_and_the_wall_is_not_taken() -> None:
    calib = calibration()
    points = scan(SCENE, rings=64, azimuths=2048)[:, :3].astype(np.float64)
    ground = (np.array(FLOOR.normal), FLOOR.d)
    params = FusionParams()
    found = frustum.search(points, person_box(), calib.P, calib.T_cam_lidar3d, ground, params)
    assert found is not None
    assert abs(found.center[0] - 8.0) < 0.3 and abs(found.center[1]) < 0.3
    assert 1.5 < found.height < 1.9 and found.n_points >= params.min_points
    # inside a too-big cluster elsewhere: not this group
    assert frustum.search(points, person_box(), calib.P, calib.T_cam_lidar3d, ground, params,
                          within=(np.array([8.0, 2.0, 0.0]), 1.0)) is None
    assert frustum.search(points, person_box(), calib.P, calib.T_cam_lidar3d, ground, params,
                          within=(np.array([8.3, 0.5, 0.0]), 1.0)) is not None
    # a box where only the wall stands behind: nothing person-shaped there
    beside = image_box(calib, cluster(8.0, -3.0, size=(0.4, 0.4, 1.7)))
    assert frustum.search(points, beside, calib.P, calib.T_cam_lidar3d, ground, params) is None
    mask = frustum.in_frustum(points, person_box(), calib.P, calib.T_cam_lidar3d)
    assert mask.any() and (points[mask, 0] > 7.5).all()  # nothing behind the camera or beside


def test_fusion_places_an_unexplained_person_box_where_the_raw_scan_shows_it() -> None:
    calib = calibration()
    points = scan(SCENE, rings=64, azimuths=2048)[:, :3].astype(np.float64)
    clusters = Clusters(header=Header(stamp=1.0, frame_id="base"), clusters=[], ground=FLOOR,
                        n_input_points=len(points))
    dets = detections(1.0, [person(person_box())])
    on = Fusion("r1", FusionParams(frustum_search=True), calib)
    (obj,) = on.fuse(clusters, dets, points).objects.objects  # type: ignore[union-attr]
    assert obj.sources == ["camera", "lidar3d"] and obj.role == "victim"
    assert abs(obj.position_base[0] - 8.0) < 0.3
    assert on.counters["frustum_found"] == 1
    off = Fusion("r1", FusionParams(), calib)  # the default: camera only, on the ground
    (alone,) = off.fuse(clusters, dets, points).objects.objects  # type: ignore[union-attr]
    assert alone.sources == ["camera"]


def test_two_people_merged_into_one_cluster_are_each_placed_with_rematch() -> None:
    calib = calibration()
    pair = [Box((7.8, y - 0.2, -0.5), (8.2, y + 0.2, 1.2)) for y in (-0.45, 0.45)]
    chests = [Box((7.68, y - 0.06, 0.4), (7.8, y + 0.06, 1.0)) for y in (-0.45, 0.45)]
    points = scan(Scene(floor_z=-0.5, boxes=[*pair, *chests, WALL]), rings=64, azimuths=2048)
    points = points[:, :3].astype(np.float64)
    merged = cluster(8.0, 0.0, size=(0.4, 1.3, 1.7))
    clusters = Clusters(header=Header(stamp=1.0, frame_id="base"), clusters=[merged], ground=FLOOR,
                        n_input_points=len(points))
    boxes = [image_box(calib, cluster(8.0, y, size=(0.4, 0.4, 1.7))) for y in (-0.45, 0.45)]
    dets = detections(1.0, [person(b) for b in boxes])
    fusion = Fusion("r1", FusionParams(frustum_search=True, frustum_rematch=True), calib)
    objs = fusion.fuse(clusters, dets, points).objects.objects  # type: ignore[union-attr]
    placed = sorted(o.position_base[1] for o in objs if o.sources == ["camera", "lidar3d"])
    assert len(placed) == 2 and abs(placed[0] + 0.45) < 0.2 and abs(placed[1] - 0.45) < 0.2
    assert fusion.counters["frustum_found"] == 2
