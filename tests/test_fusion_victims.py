"""Victims a commander can trust: candidate → confirmed → withdrawn, on synthetic sightings
and through the fusion stage (evidence, picture, indoor labels)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from common.messages import MAX_VICTIM_IMAGE, FusedObject, Header
from services.fusion.core import Fusion, sees_ceiling
from services.fusion.params import FusionParams
from services.fusion.reports import crop_jpeg
from services.fusion.victims import Sighting, VictimMap
from tests.test_fusion_core import CAL, at, frame_jpeg, scan3d
from tests.test_fusion_support import H, W, cluster, detections, image_box, person

P = FusionParams()


def seen(x: float, y: float, *, person: bool = True, shape: str = "person", height: float = 1.7,
         distance: float = 5.0, robot_x: float = 0.0, camera: bool = False,
         looked: float = math.nan, size: tuple[float, float] = (0.5, 0.4)) -> Sighting:
    """One scan's sighting at site (x, y) from a robot at (robot_x, 0)."""
    obj = FusedObject(track_id=1, label=shape if person else "obstacle",
                      role="victim" if person else "obstacle",
                      sources=["camera", "lidar3d"] if camera else ["lidar3d"], confidence=0.8,
                      position_base=(distance, 0.0, 0.0), position_site=(x, y, 0.5), distance=distance,
                      box_center=(x, y, 0.5), box_size=(*size, height))
    return Sighting(position=np.array([x, y, 0.5]), person=person, camera_agrees=camera,
                    clear_miss=False, sources=obj.sources, shape=shape, height=height,
                    detector_label="person" if camera else None, detector_score=0.8 if camera else None,
                    distance=distance, robot_xy=(robot_x, 0.0), obj=obj, looked=looked)


def states(m: VictimMap, scans: list[list[Sighting]]) -> list[str | None]:
    """The state of the (one) place after each scan."""
    out = []
    for scan in scans:
        m.update(scan)
        out.append(m.places[0].state(P) if m.places else None)
        if m.places and out[-1] is not None:
            m.places[0].reported = out[-1]  # type: ignore[assignment]
    return out


def test_a_person_seen_from_two_viewpoints_goes_candidate_then_confirmed() -> None:
    m = VictimMap(P)
    # the robot drives 0.1 m per scan toward a standing person at (8, 0)
    got = states(m, [[seen(8.0, 0.02 * (k % 3), robot_x=0.1 * k, distance=8.0 - 0.1 * k)]
                     for k in range(20)])
    assert got[:P.min_hits - 1] == [None] * (P.min_hits - 1)
    assert got[P.min_hits - 1] == "candidate"
    first = got.index("confirmed")
    # confirm_scans person sightings, and a second viewpoint (1 m on) reached after 11 scans
    assert first == max(P.confirm_scans, 11) - 1
    assert set(got[first:]) == {"confirmed"}
    e = m.places[0].evidence()
    assert e.sightings == 20 and e.person_sightings == 20 and e.viewpoints == 2
    assert e.sources == ["lidar3d"] and e.shape == "person" and e.detector_label is None


def test_a_person_box_with_a_cluster_behind_it_confirms_at_once() -> None:
    m = VictimMap(P)
    got = states(m, [[seen(8.0, 0.0, camera=True)] for _ in range(P.confirm_camera_hits + 1)])
    assert got[-1] == "confirmed"
    e = m.places[0].evidence()
    assert e.camera_agreements == P.confirm_camera_hits + 1 and e.sources == ["camera", "lidar3d"]
    assert e.detector_label == "person" and e.detector_score == pytest.approx(0.8)


def test_pieces_of_a_lying_body_seen_close_do_not_count_against_it() -> None:
    """upright-furniture at night, in small: a body seen lying from 7 m, then, within
    ``lying_close_range``, as a 0.7 m piece (the rest out of the LiDAR's view) in every
    other scan. A long flat box there (a knocked-over locker's 0.5 m high side) still
    contradicts it."""
    def approach(other: Sighting) -> list[str | None]:
        far = [[seen(9.6, 0.0, shape="person_lying", height=0.25, distance=7.0, robot_x=0.1 * k,
                     size=(1.7, 0.5))] for k in range(12)]
        near = [[seen(9.6, 0.0, shape="person_lying", height=0.25, distance=4.5 - 0.1 * k,
                      robot_x=5.0 + 0.1 * k, size=(1.7, 0.5))] if k % 2 else [other] for k in range(30)]
        return states(VictimMap(P), far + [[other]] * 8 + near)

    piece = seen(9.6, 0.0, person=False, shape="obstacle", height=0.2, distance=4.0, size=(0.7, 0.4))
    assert approach(piece)[-1] == "confirmed"
    box = seen(9.6, 0.0, person=False, shape="obstacle", height=0.5, distance=4.0, size=(1.7, 0.5))
    assert "confirmed" not in approach(box)


def test_far_sightings_alone_never_confirm() -> None:
    m = VictimMap(P)
    far = P.close_range + 2.0
    got = states(m, [[seen(20.0, 0.0, robot_x=0.1 * k, distance=far)] for k in range(30)])
    assert set(got[P.min_hits - 1:]) == {"candidate"}


def test_a_cabinet_seen_near_is_too_low_for_a_standing_person_and_is_withdrawn() -> None:
    m = VictimMap(P)
    # far, the sparse rings make it person-sized; near, its top stays at 1.1 m
    scans = [[seen(15.0, -0.8, height=1.6, distance=12.0, robot_x=0.1 * k)] for k in range(5)]
    scans += [[seen(15.0, -0.8, height=1.1, distance=8.0, robot_x=4.0 + 0.1 * k)]
              for k in range(P.withdraw_window)]
    got = states(m, scans)
    assert got[4] == "candidate"
    assert "confirmed" not in got and got[-1] == "withdrawn"
    assert m.places[0].evidence().contradictions == P.withdraw_window


def test_a_candidate_contradicted_by_recent_views_is_withdrawn_but_a_confirmed_one_stays() -> None:
    m = VictimMap(P)
    scans = [[seen(8.0, 0.0, distance=12.0)] for _ in range(P.min_hits)]
    scans += [[seen(8.0, 0.1, person=False, shape="obstacle")] for _ in range(P.withdraw_window)]
    got = states(m, scans)
    assert got[P.min_hits - 1] == "candidate" and got[-1] == "withdrawn"
    # comes back only with the evidence of a confirmation
    assert states(m, [[seen(8.0, 0.0, camera=True)] for _ in range(3)])[-1] != "candidate"

    sure = VictimMap(P)
    got = states(sure, [[seen(8.0, 0.0, camera=True)] for _ in range(P.min_hits)])
    assert got[-1] == "confirmed"
    got = states(sure, [[seen(8.0, 0.1, person=False, shape="obstacle")]
                        for _ in range(3 * P.withdraw_window)])
    assert set(got) == {"confirmed"}


def test_a_lying_shape_the_camera_looked_at_closely_many_times_and_never_saw_a_person_in_goes() -> None:
    """Rubble that the LiDAR confirms as a body: one look says little of a body on the
    floor, ``look_deny_min`` looks that are not person-like withdraw it, confirmed or not;
    a body that looks person-like in a fifth of them stays."""
    def scans(score: float | None, every: int = 1) -> list[list[Sighting]]:
        return [[seen(8.0, 0.0, shape="person_lying", height=0.3, distance=4.0, robot_x=0.1 * k,
                      looked=math.nan if score is None else (score if k % every == 0 else 0.02))]
                for k in range(40)]

    rubble = VictimMap(P)
    got = states(rubble, scans(None)[:12] + scans(0.02))
    assert got[11] == "confirmed"  # by the LiDAR alone, before the camera looked
    assert got[11 + P.look_deny_min] == "withdrawn"
    assert rubble.places[0].looks >= P.look_deny_min and rubble.places[0].look_hits == 0
    body = VictimMap(P)
    assert set(states(body, scans(None)[:12] + scans(0.4, every=5))[11:]) == {"confirmed"}
    boxed = VictimMap(P)  # a person box agreed once: the looks do not undo a confirmation
    got = states(boxed, [[seen(8.0, 0.0, camera=True)] for _ in range(P.min_hits)]
                 + [[seen(8.0, 0.0, looked=0.02)] for _ in range(40)])
    assert set(got[P.min_hits - 1:]) == {"confirmed"}


def test_many_person_boxes_from_two_places_confirm_a_body_that_falls_apart_near() -> None:
    """A body close by falls apart into obstacle-sized pieces in every other scan: the share
    stays below ``confirm_person_share``, the detector's boxes on its cluster confirm it."""
    def scans(agree: int, distance: float = 5.0) -> list[list[Sighting]]:
        out = []
        for k in range(2 * P.confirm_camera_many + 4):
            box = k % 2 == 0 and k // 2 < agree
            out.append([seen(8.0, 0.0, robot_x=0.1 * k, camera=box, distance=distance)] if k % 2 == 0
                       else [seen(8.1, 0.2, person=False, shape="obstacle", robot_x=0.1 * k)])
        return out

    m = VictimMap(P)
    got = states(m, scans(P.confirm_camera_many))
    e = m.places[0].evidence()
    assert e.camera_agreements == P.confirm_camera_many and e.viewpoints >= P.confirm_viewpoints
    assert P.confirm_camera_share <= m.places[0].share() < P.confirm_person_share
    assert got[-1] == "confirmed"
    # one box fewer, all from beyond close_range, or all from one place: a candidate
    assert states(VictimMap(P), scans(P.confirm_camera_many - 1))[-1] == "candidate"
    assert states(VictimMap(P), scans(P.confirm_camera_many, P.close_range + 1.0))[-1] == "candidate"
    one = P.model_copy(update={"viewpoint_spacing": 100.0})
    m = VictimMap(one)
    for scan in scans(P.confirm_camera_many):
        m.update(scan)
    assert m.places[0].state(one) == "candidate"


def test_places_keep_two_people_apart_and_one_body_in_two_pieces_together() -> None:
    m = VictimMap(P)
    for _ in range(5):
        # two people 1.2 m apart, and a lying body split into two clusters 0.5 m apart
        m.update([seen(16.9, -0.65, shape="person_lying", height=0.3), seen(17.2, 0.5),
                  seen(9.3, -0.7, shape="person_lying", height=0.25),
                  seen(9.8, -0.7, shape="person_lying", height=0.2)])
    assert len(m.places) == 3
    assert sorted(p.person for p in m.places) == [5, 5, 5]
    # something else right where a person was seen contradicts it; farther off it does not
    m.update([seen(9.4, -0.7, person=False, shape="obstacle"),
              seen(17.2 + P.contradict_gate + 0.1, 0.5, person=False, shape="structure")])
    by_x = {round(float(p.position[0])): p for p in m.places}
    assert by_x[9].contradictions == 1 and by_x[17].contradictions == 0


def test_the_victim_report_carries_state_evidence_and_a_small_picture() -> None:
    fusion = Fusion("r1", FusionParams(), CAL)
    fusion.add_odometry(at(0.0, 10.0, 5.0, math.pi / 2))
    fusion.add_odometry(at(100.0, 10.0, 5.0, math.pi / 2))
    body = cluster(5.0, 0.5, cid=0)
    box = image_box(CAL, body, grow=3)
    reports = []
    for k in range(6):
        t = 1.0 + 0.1 * k
        fusion.add_image(frame_jpeg(t))
        reports += fusion.fuse(scan3d(t, [body]), detections(t, [person(box)])).reports
    victims = [r for r in reports if r.kind == "victim"]
    assert [v.state for v in victims] == ["confirmed"]  # camera and LiDAR agreed from the start
    v = victims[0]
    assert v.evidence is not None and v.evidence.camera_agreements == P.min_hits
    assert v.evidence.sources == ["camera", "lidar3d"] and v.evidence.detector_label == "person"
    assert v.evidence.shape == "person" and v.evidence.image_score > 0
    assert v.image is not None and len(v.image) <= MAX_VICTIM_IMAGE
    assert "confirmed person needing rescue (camera + 3D LiDAR" in v.description


def test_crops_are_scaled_and_recompressed_to_fit() -> None:
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)  # the worst case for JPEG
    ok, data = cv2.imencode(".jpg", noise, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    from common.messages import CompressedImage
    frame = CompressedImage(header=Header(stamp=1.0), width=W, height=H, data=data.tobytes())
    crop = crop_jpeg(frame, (0.0, 0.0, float(W), float(H)), (W, H), 0.0, 95, max_side=320,
                     max_bytes=MAX_VICTIM_IMAGE)
    assert crop is not None and len(crop) <= MAX_VICTIM_IMAGE
    img = cv2.imdecode(np.frombuffer(crop, np.uint8), cv2.IMREAD_COLOR)
    assert max(img.shape[:2]) == 320
    assert crop_jpeg(frame, (0.0, 0.0, float(W), float(H)), (W, H), 0.0, 95, max_side=4096,
                     max_bytes=1024) is None  # cannot be made that small: no picture, not a big one


def test_a_car_or_cyclist_under_a_ceiling_is_an_obstacle_with_its_size() -> None:
    fusion = Fusion("r1", FusionParams(), CAL)
    car = cluster(6.0, 1.5, size=(3.5, 1.7, 1.5), cid=1)  # vehicle-sized
    # the top ring sweeping the ceiling: thin, long, 2.6 m up
    ring = cluster(7.0, 0.0, size=(2.0, 0.3, 0.03), z0=2.1, cid=2, height=2.6)
    outdoors = Fusion("r1", FusionParams(), CAL).fuse(scan3d(1.0, [car]), None).objects
    assert outdoors is not None and outdoors.objects[0].label == "vehicle"
    assert not sees_ceiling(scan3d(1.0, [car]), fusion.params)
    assert sees_ceiling(scan3d(1.1, [car, ring]), fusion.params)
    # the top beam grazing a sign 14 m away, 2.1° above the sensor's horizon: no roof
    sign = cluster(14.0, 0.0, size=(3.0, 0.3, 0.05), z0=0.5, cid=3, height=2.35)
    assert not sees_ceiling(scan3d(1.0, [car, sign]), fusion.params)
    reports = []
    need = fusion.params.ceiling_min_scans  # one overhead branch or sign is no roof
    for k in range(need + 3):
        r = fusion.fuse(scan3d(1.1 + 0.1 * k, [car, ring]), None)
        assert r.objects is not None
        labels = {o.label for o in r.objects.objects}
        assert ("vehicle" in labels) == (k < need - 1), (k, labels)
        reports += r.reports
    obstacle = next(r for r in reports if r.kind == "obstacle")
    assert obstacle.label == "obstacle" and obstacle.details["length_m"] == pytest.approx(3.5)
    assert fusion.counters["outdoor_labels_indoors"] == 4
    # long after the last ceiling, the size rule's label is back
    later = fusion.fuse(scan3d(1.1 + fusion.params.indoor_hold_s + 1.0, [car]), None).objects
    assert later is not None and later.objects[0].label == "vehicle"
