"""The fusion stage end to end on synthetic messages: labels, fallbacks, reports, bad input."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from common.geometry import iou_matrix
from common.messages import (
    Clusters,
    CompressedImage,
    Detection,
    FloorAssessment,
    FloorObstacle,
    FusedObject,
    Hazard,
    Header,
    Look,
    Odometry,
    Plane,
)
from services.fusion.core import Fusion
from services.fusion.params import FusionParams
from tests.test_fusion_openings import DOOR, corridor_wall
from tests.test_fusion_support import (
    H,
    W,
    calibration,
    cluster,
    detections,
    door,
    door_box,
    image_box,
    person,
    ray_scan,
)

FLOOR = Plane(normal=(0.0, 0.0, 1.0), d=0.5)  # the floor 0.5 m below base
CAL = calibration()


def scan3d(stamp: float, clusters: list, hazards: list | None = None) -> Clusters:
    return Clusters(header=Header(stamp=stamp, frame_id="velodyne"), ground=FLOOR, clusters=clusters,
                    hazards=hazards or [])


def frame_jpeg(stamp: float) -> CompressedImage:
    ok, data = cv2.imencode(".jpg", np.full((H, W, 3), 90, np.uint8))
    assert ok
    return CompressedImage(header=Header(stamp=stamp), width=W, height=H, data=data.tobytes())


def at(stamp: float, x: float, y: float, yaw: float) -> Odometry:
    return Odometry(header=Header(stamp=stamp, frame_id="site"), x=x, y=y, yaw=yaw)


@pytest.fixture
def fusion() -> Fusion:
    f = Fusion("r1", FusionParams(), CAL)
    f.add_odometry(at(0.0, 10.0, 5.0, math.pi / 2))
    f.add_odometry(at(100.0, 10.0, 5.0, math.pi / 2))
    return f


PERSON = cluster(5.0, 0.5, cid=0)
WALL = cluster(8.0, -3.0, size=(6.0, 0.2, 2.6), cid=1)


def test_person_is_fused_tracked_and_reported_once_with_a_crop(fusion: Fusion) -> None:
    box = image_box(CAL, PERSON, grow=3)
    reports = []
    track_ids = set()
    for k in range(10):
        t = 1.0 + 0.1 * k
        fusion.add_image(frame_jpeg(t))
        r = fusion.fuse(scan3d(t, [PERSON, WALL]), detections(t, [person(box)]))
        assert r.objects is not None and r.objects.camera_used and r.objects.camera_state == "ok"
        p = next(o for o in r.objects.objects if o.label == "person")
        assert p.sources == ["camera", "lidar3d"] and p.role == "victim" and not p.possible_victim
        assert p.distance == pytest.approx(PERSON.range)
        assert p.position_base[:2] == pytest.approx((5.0, 0.5))
        assert p.position_site[:2] == pytest.approx((9.5, 10.0))  # robot at (10, 5) facing +y
        assert p.image_box == pytest.approx(box)
        assert p.box_size == pytest.approx(PERSON.obb_size)
        track_ids.add(p.track_id)
        reports += r.reports
    assert len(track_ids) == 1
    victims = [r for r in reports if r.kind == "victim"]
    assert len(victims) == 1 and victims[0].track_id in track_ids
    assert victims[0].details["possible"] is False
    crop = cv2.imdecode(np.frombuffer(victims[0].image or b"", np.uint8), cv2.IMREAD_COLOR)
    assert crop is not None and crop.shape[0] > crop.shape[1]  # a standing person: tall crop
    obstacles = [r for r in reports if r.kind == "obstacle"]
    assert obstacles == []  # the wall is structure, not an obstacle
    assert len({r.report_id for r in reports}) == len(reports)


@pytest.mark.parametrize("reason", ["dark", "smoke", None])
def test_blind_camera_gives_lidar_only_possible_victims(fusion: Fusion, reason: str | None) -> None:
    lying = cluster(4.0, -1.0, size=(1.8, 0.5, 0.35), cid=1)
    crate = cluster(6.0, 1.5, size=(1.0, 1.0, 0.8), cid=2)
    reports = []
    for k in range(4):
        t = 1.0 + 0.1 * k
        # a hallucinated box in a dark frame must not label anything
        dets = None if reason is None else detections(t, [person(image_box(CAL, crate))],
                                                      reason=reason)
        r = fusion.fuse(scan3d(t, [PERSON, lying, crate]), dets)
        assert r.objects is not None
        assert not r.objects.camera_used and r.objects.camera_state == (reason or "no_frame")
        reports += r.reports
    assert r.objects is not None
    by_label = {o.label: o for o in r.objects.objects}
    for label in ("person", "person_lying"):
        o = by_label[label]
        assert o.possible_victim and o.role == "victim" and o.sources == ["lidar3d"]
        assert 0.5 <= o.victim_confidence <= 1
    assert not by_label["obstacle"].possible_victim and by_label["obstacle"].role == "obstacle"
    victims = [r for r in reports if r.kind == "victim"]
    assert len(victims) == 2 and all(v.details["possible"] for v in victims)
    assert [r.kind for r in reports].count("obstacle") == 1
    key = "frames_without_camera" if reason is None else f"frames_{reason}"
    assert fusion.counters[key] == 4


def test_camera_sees_no_person_where_the_shape_fits_one(fusion: Fusion) -> None:
    behind = cluster(-3.0, 0.0, cid=1)  # out of the camera's view
    r = fusion.fuse(scan3d(1.0, [PERSON, behind]), detections(1.0, []))
    assert r.objects is not None
    ahead, back = r.objects.objects
    # still a possible victim (detectors miss people), with less confidence than unseen
    assert ahead.possible_victim and back.possible_victim
    assert ahead.victim_confidence == pytest.approx(0.6 * back.victim_confidence)
    assert fusion.counters["clusters_behind_camera"] == 1
    paper = Fusion("r1", FusionParams(unconfirmed_victim_factor=0.0), CAL)  # paper 000's rule
    r = paper.fuse(scan3d(1.0, [PERSON, behind]), detections(1.0, []))
    assert r.objects is not None
    ahead, back = r.objects.objects
    assert not ahead.possible_victim and ahead.role == "obstacle" and back.possible_victim


def test_a_person_shape_the_camera_looked_at_closely_and_saw_no_one_in_is_no_victim(fusion: Fusion) -> None:
    box = image_box(CAL, PERSON)

    def fused(score: float | None, reason: str | None = None, at: tuple[float, ...] = box) -> FusedObject:
        det = detections(1.0, [], reason)
        if score is not None:
            det.looks = [Look(box=(at[0], at[1], at[2], at[3]), score=score)]
        r = fusion.fuse(scan3d(1.0, [PERSON]), det)
        assert r.objects is not None
        return r.objects.objects[0]

    nobody = fused(0.02)  # the person model, on the cluster's crop, found nothing person-like
    assert nobody.role == "obstacle" and nobody.label == "obstacle" and not nobody.possible_victim
    assert fusion.counters["persons_the_camera_contradicts"] == 1
    assert fused(0.3).possible_victim  # person-like, below the detection threshold: still a victim
    assert fused(None).possible_victim  # the camera did not look closely
    assert fused(0.02, "dark").possible_victim  # nor can it in the dark
    assert fused(0.02, at=(0.0, 0.0, 20.0, 20.0)).possible_victim  # a look at something else
    lying = cluster(4.0, -1.0, size=(1.8, 0.5, 0.35), cid=2)
    det = detections(2.0, []).model_copy(update={"looks": [Look(box=image_box(CAL, lying), score=0.0)]})
    r = fusion.fuse(scan3d(2.0, [lying]), det)  # a body on the floor stays one: the model is surest upright
    assert r.objects is not None and r.objects.objects[0].label == "person_lying"
    assert r.objects.objects[0].possible_victim
    off = Fusion("r1", FusionParams(look_max_score=None), CAL)
    r = off.fuse(scan3d(1.0, [PERSON]), detections(1.0, []).model_copy(
        update={"looks": [Look(box=box, score=0.0)]}))
    assert r.objects is not None and r.objects.objects[0].possible_victim


def test_a_close_look_that_saw_no_one_holds_for_the_track_a_while() -> None:
    box = image_box(CAL, PERSON)

    def victim(f: Fusion, stamp: float, score: float | None) -> bool:
        det = detections(stamp, [])
        if score is not None:
            det.looks = [Look(box=box, score=score)]
        r = f.fuse(scan3d(stamp, [PERSON]), det)
        assert r.objects is not None
        return r.objects.objects[0].possible_victim

    f = Fusion("r1", FusionParams(), CAL)
    assert not victim(f, 1.0, 0.02)  # looked at closely: no one
    assert not victim(f, 1.1, None) and not victim(f, 1.9, None)  # no crop this frame: the look holds
    assert f.counters["persons_a_recent_look_contradicts"] == 2
    assert victim(f, 2.2, None)  # more than look_keep_s later: the LiDAR's word again
    assert victim(f, 2.3, 0.6) and victim(f, 2.4, None)  # the newest look saw a person
    once = Fusion("r1", FusionParams(look_keep_s=0.0), CAL)
    assert not victim(once, 1.0, 0.02) and victim(once, 1.1, None)


def test_flat_clusters_are_walls_when_they_line_up_and_never_victims(fusion: Fusion) -> None:
    leaf = cluster(4.0, 1.0, size=(0.9, 0.04, 1.9), cid=0)  # an open door leaf, alone
    # a wall cut into person-sized pieces by a sparse LiDAR: 0.8 m pieces 0.3 m apart
    wall = [cluster(2.0 + 1.1 * k, -1.2, size=(0.8, 0.03, 1.3), cid=1 + k) for k in range(5)]
    r = fusion.fuse(scan3d(1.0, [leaf, *wall]), None)
    assert r.objects is not None
    leaf_obj, *pieces = r.objects.objects
    assert leaf_obj.label == "obstacle" and leaf_obj.role == "obstacle" and not leaf_obj.possible_victim
    assert all(p.label == "structure" and p.role == "unknown" for p in pieces)
    short = fusion.fuse(scan3d(1.1, wall[:2]), None).objects  # 1.9 m of pieces: not a wall yet
    assert short is not None and all(p.label == "obstacle" for p in short.objects)


def test_detections_for_another_image_size(fusion: Fusion) -> None:
    box = image_box(CAL, PERSON, grow=3)
    half = (box[0] / 2, box[1] / 2, box[2] / 2, box[3] / 2)
    r = fusion.fuse(scan3d(1.0, [PERSON]), detections(1.0, [person(half)], size=(W // 2, H // 2)))
    assert r.objects is not None and r.objects.objects[0].sources == ["camera", "lidar3d"]
    assert r.objects.objects[0].image_box == pytest.approx(box)
    assert fusion.counters["detections_rescaled"] == 1
    r = fusion.fuse(scan3d(1.1, [PERSON]), detections(1.1, [person(box)], size=(W, 360)))
    assert r.objects is not None and r.objects.objects[0].sources == ["lidar3d"]
    assert r.objects.camera_state == "size_mismatch" and not r.objects.camera_used
    assert fusion.counters["detections_size_mismatch"] == 1


def test_a_person_box_is_hers_not_what_stands_behind_her() -> None:
    """The synthetic close-pair scene, in small: a person 2.6 m away whose cluster took in
    the debris pile behind her (wide and low in the image), and rubble 2 m behind her,
    person-sized, whose image box lies inside hers and overlaps it more."""
    woman = cluster(2.6, 0.0, size=(0.5, 0.4, 1.7))
    box = image_box(CAL, woman)  # her feet on the floor 2.6 m away
    near = cluster(3.6, 0.5, size=(2.2, 1.8, 0.9), cid=0)  # closest point 2.5 m away
    rubble = cluster(4.6, 0.0, size=(0.7, 0.7, 1.5), z0=-0.3, cid=1)
    ious = iou_matrix(np.array([image_box(CAL, near), image_box(CAL, rubble)]), np.array([box]))[:, 0]
    assert ious[1] > ious[0] > FusionParams().min_iou  # IoU alone gives her box to the rubble

    def labelled(params: FusionParams) -> list[tuple[int, str]]:
        f = Fusion("r1", params, CAL)
        r = f.fuse(scan3d(1.0, [near, rubble]), detections(1.0, [person(box)]))
        assert r.objects is not None
        boxed = [o for o in r.objects.objects if "camera" in o.sources]
        return sorted((round(o.position_base[0]), o.label) for o in boxed)

    assert labelled(FusionParams()) == [(4, "person")]  # the near cluster (centre 3.6 m) is hers
    assert labelled(FusionParams(behind_tol_m=5.0)) == [(5, "person")]  # without the depth check


def test_camera_only_box_is_placed_on_the_ground(fusion: Fusion) -> None:
    # feet 0.5 m below the camera at 4 m: v = cy + f·0.5/4
    box = (300.0, 100.0, 340.0, H / 2 + 400.0 * 0.5 / 4.0)
    r = fusion.fuse(scan3d(1.0, []), detections(1.0, [person(box)]))
    assert r.objects is not None
    (o,) = r.objects.objects
    assert o.sources == ["camera"] and o.role == "victim"
    assert o.position_base[0] == pytest.approx(4.0 + 0.2, abs=1e-6)  # + a person's half depth
    assert o.position_base[1] == pytest.approx(0.0, abs=1e-6)
    no_ground = scan3d(1.1, []).model_copy(update={"ground": None})
    r = fusion.fuse(no_ground, detections(1.1, [person(box)]))
    assert r.objects is not None and r.objects.objects == []
    assert fusion.counters["camera_only_without_ground"] == 1


def test_hazard_reported_once_when_confirmed(fusion: Fusion) -> None:
    hz = Hazard(kind="collapsed_ceiling", position=(3.0, 0.0, 1.0), extent=2.0, clearance_m=0.6)
    kinds = []
    for k in range(5):
        kinds += [(r.kind, r.position_site) for r in fusion.fuse(scan3d(1 + 0.1 * k, [], [hz]), None).reports]
    assert len(kinds) == 1 and kinds[0][0] == "hazard"
    assert kinds[0][1] == pytest.approx((10.0, 8.0, 1.0))


def floor(stamp: float, accessible: bool) -> FloorAssessment:
    return FloorAssessment(header=Header(stamp=stamp), image_width=W, image_height=H,
                           accessible=accessible, confidence=0.9, floor_fraction=0.05, shape="blocked")


def test_inaccessible_area_is_reported_at_once_and_again_after_moving() -> None:
    f = Fusion("r1", FusionParams(), calibration())
    for k in range(40):
        f.add_odometry(at(k * 0.1, k * 0.1, 0.0, 0.0))  # 1 m/s along x
    first = f.add_floor(floor(0.0, False))
    assert [r.kind for r in first] == ["inaccessible"]
    assert first[0].position_site == pytest.approx((1.5, 0.0, 0.0))  # 1.5 m ahead of the robot
    assert f.add_floor(floor(1.0, False)) == []  # 1 m on: the same area
    assert len(f.add_floor(floor(2.5, False))) == 1  # 2.5 m on: a new one
    assert f.add_floor(floor(2.6, True)) == []
    assert len(f.add_floor(floor(2.7, False))) == 1  # blocked again after being clear


def test_opening_reports_on_confirmation_and_on_change() -> None:
    f = Fusion("r1", FusionParams(), calibration())
    box = door_box(CAL, (3.0, DOOR / 2), (3.0, -DOOR / 2))
    states = []
    for k, open_ in enumerate([True] * 4 + [False] * 3):
        t = 1.0 + 0.1 * k
        scan = ray_scan(corridor_wall(open_), stamp=t)
        r = scan.ranges.copy()
        r[::50] = np.nan
        res = f.openings_for(scan.model_copy(update={"ranges": r}), detections(t, [door(box)]))
        assert res.openings is not None and len(res.openings.openings) == 1
        o = res.openings.openings[0]
        assert o.track_id is not None and o.kind == "door"
        assert o.position_site[0] == pytest.approx(3.0, abs=0.1)  # no odometry: site = start pose
        states += [(rep.state, rep.width is not None and abs(rep.width - DOOR) <= 0.1) for rep in res.reports]
    assert states == [("OPEN", True), ("CLOSED", True)]
    assert f.counters["scan_invalid_ranges"] == 7 * len(range(0, 720, 50))
    assert f.counters["odometry_none"] > 0


def test_odometry_jumps_and_missing_calibration_are_counted() -> None:
    f = Fusion("r1", FusionParams(), None)
    assert f.fuse(scan3d(1.0, [PERSON]), None).objects is None
    assert f.counters["no_calibration"] == 1
    f.add_odometry(at(0.0, 0.0, 0.0, 0.0))
    f.add_odometry(at(0.1, 9.0, 0.0, 0.0))
    f.add_odometry(at(0.2, 9.1, 0.0, 0.0))
    assert f.counters["odometry_jumps"] == 1


def test_floor_obstacles_label_clusters_and_alone_only_without_a_3d_scan(fusion: Fusion) -> None:
    crate = cluster(4.0, 0.0, size=(0.8, 0.8, 0.6), cid=0)
    ghost = (500.0, 300.0, 560.0, H / 2 + 400.0 * 0.5 / 3.0)  # on the floor 3 m ahead, nothing there
    fl = FloorAssessment(header=Header(stamp=1.0), image_width=W, image_height=H, accessible=True,
                         confidence=0.7, floor_fraction=0.4,
                         obstacles=[FloorObstacle(box=image_box(CAL, crate), top=(320.0, 200.0)),
                                    FloorObstacle(box=ghost, top=(530.0, 300.0))])
    assert fusion.add_floor(fl) == []
    scan = scan3d(1.0, [crate]).model_copy(update={"n_input_points": 5000})
    r = fusion.fuse(scan, detections(1.0, []))
    assert r.objects is not None
    (o,) = r.objects.objects  # the ghost box is not corroborated by the 3D scan: dropped
    assert o.label == "floor_obstacle" and o.role == "obstacle" and o.sources == ["camera", "lidar3d"]
    camera_only = fusion.fuse(scan3d(1.0, []), detections(1.0, [])).objects  # no 3D scan at all
    assert camera_only is not None and len(camera_only.objects) == 2
    assert all(x.sources == ["camera"] for x in camera_only.objects)


LYING = cluster(4.0, -1.0, size=(1.8, 0.5, 0.35), cid=2)  # a person-sized cluster lying on the floor
#: The share of confidence a lying, unoccluded, well-resolved person shape keeps when no person
#: box came: COCO's person class seldom finds lying bodies, so their absence says little.
LYING_FACTOR = 1.0 - (1.0 - 0.6) * 0.3


def floor_with(stamp: float, *boxes: tuple[float, float, float, float]) -> FloorAssessment:
    return FloorAssessment(header=Header(stamp=stamp), image_width=W, image_height=H, accessible=True,
                           confidence=0.7, floor_fraction=0.4,
                           obstacles=[FloorObstacle(box=b, top=(b[0], b[1])) for b in boxes])


def test_a_floor_obstacle_on_a_lying_person_shape_keeps_it_a_possible_victim(fusion: Fusion) -> None:
    crate = cluster(6.0, 1.5, size=(1.0, 1.0, 0.8), cid=1)
    fusion.add_floor(floor_with(1.0, image_box(CAL, LYING), image_box(CAL, crate)))
    scan = scan3d(1.0, [crate, LYING]).model_copy(update={"n_input_points": 5000})
    r = fusion.fuse(scan, detections(1.0, []))
    lidar = Fusion("r1", FusionParams(), CAL).fuse(scan, None)  # the 3D LiDAR alone
    assert r.objects is not None and lidar.objects is not None
    box, body = r.objects.objects
    assert box.label == "floor_obstacle" and box.role == "obstacle"  # no person shape: the floor's label
    # "something lies on the floor here" is what a lying person is: no evidence against the shape
    assert body.label == "person_lying" and body.role == "victim" and body.possible_victim
    assert body.sources == ["camera", "lidar3d"] and body.image_box == pytest.approx(image_box(CAL, LYING))
    alone = lidar.objects.objects[1]
    assert body.victim_confidence == pytest.approx(LYING_FACTOR * alone.victim_confidence)
    assert len(r.objects.objects) == 2  # the floor box was used up by the body, not placed again



def victim_confidence(fusion: Fusion, clusters: list, which: int) -> tuple[float, float]:
    """(with a camera that saw no one, without a camera) of cluster ``which``."""
    seen = fusion.fuse(scan3d(1.0, clusters), detections(1.0, [])).objects
    blind = Fusion("r1", FusionParams(), CAL).fuse(scan3d(1.0, clusters), None).objects
    assert seen is not None and blind is not None
    return seen.objects[which].victim_confidence, blind.objects[which].victim_confidence


def test_no_person_box_weighs_by_what_the_camera_could_have_seen(fusion: Fusion) -> None:
    seen, blind = victim_confidence(fusion, [PERSON], 0)  # standing, whole, near, in the clear
    assert seen == pytest.approx(0.6 * blind)
    seen, blind = victim_confidence(fusion, [LYING], 0)
    assert seen == pytest.approx(LYING_FACTOR * blind)
    pile = cluster(3.0, 0.5, size=(0.8, 0.8, 1.2), cid=1)  # in front of the person, hiding it
    seen, blind = victim_confidence(fusion, [PERSON, pile], 0)
    assert seen == pytest.approx(blind)
    far = cluster(30.0, 0.0, cid=0)  # ~23 px tall: too small for the detector to be sure of
    seen, blind = victim_confidence(fusion, [far], 0)
    assert 0.95 * blind < seen < blind
    edge = cluster(4.0, 3.15, cid=0)  # partly outside the image's left edge
    seen, blind = victim_confidence(fusion, [edge], 0)
    assert 0.6 * blind < seen < blind


def test_a_vehicle_shape_overrules_a_weak_camera_label_but_never_a_person_box() -> None:
    car = cluster(12.0, 0.0, size=(4.0, 1.7, 1.5), cid=1)  # vehicle-sized
    box = image_box(CAL, car)

    def label_of(det: Detection) -> tuple[str, list[str]]:
        f = Fusion("r1", FusionParams(), CAL)
        r = f.fuse(scan3d(1.0, [car]), detections(1.0, [det]))
        assert r.objects is not None
        (obj,) = r.objects.objects
        return obj.label, obj.sources

    bench = Detection(class_id=13, label="bench", role="obstacle", score=0.44, box=box)
    assert label_of(bench) == ("vehicle", ["camera", "lidar3d"])  # a car called a bench
    truck = Detection(class_id=7, label="truck", role="obstacle", score=0.44, box=box)
    assert label_of(truck)[0] == "truck"  # the camera's vehicle class stays
    assert label_of(person(box, 0.3))[0] == "person"  # a person box is never overruled


def test_hidden_share_counts_what_nearer_boxes_cover() -> None:
    from services.fusion.core import hidden_share

    boxes = np.array([[0.0, 0.0, 100.0, 100.0],  # far, its left half behind the next one
                      [0.0, 0.0, 50.0, 100.0],  # near
                      [200.0, 0.0, 300.0, 100.0],  # alone
                      [0.0, 0.0, 100.0, 100.0]])  # behind everything, but not in view
    visible = np.array([True, True, True, False])
    ranges = np.array([10.0, 5.0, 10.0, 20.0])
    assert hidden_share(boxes, visible, ranges).tolist() == [0.5, 0.0, 0.0, 0.0]
    assert hidden_share(boxes[:1], visible[:1], ranges[:1]).tolist() == [0.0]
