"""The center's store without zenoh: idempotency, merging, state, timeline and queries."""

from __future__ import annotations

import json
import math
import random
import sqlite3
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from common.messages import Header, Report
from common.node import QueryError
from services.center.geo import GeoOrigin
from services.center.selector import Selector, parse_selector
from services.center.store import Store

T0 = 1_700_000_000.0
_n = 0


def report(kind: str = "victim", pos: tuple[float, float, float] | None = (1.0, 2.0, 0.0),
           robot: str = "r1", rid: str | None = None, stamp: float = T0, **kw: Any) -> Report:
    global _n
    _n += 1
    return Report(header=Header(stamp=stamp, robot_id=robot),
                  report_id=rid or f"{robot}-test-{_n:06d}", kind=kind, position_site=pos, **kw)


@pytest.fixture
def store(tmp_path: Path) -> Iterator[Store]:
    s = Store(tmp_path / "center.db")
    yield s
    s.close()


def q(**raw: str) -> Selector:
    return parse_selector(raw, key="test", now=T0 + 1000)


def test_a_retried_report_is_stored_once_and_marked_duplicate(store: Store) -> None:
    r = report()
    first = store.ingest([r], now=T0)
    again = store.ingest([r, r], now=T0 + 1)
    assert [i.duplicate for i in first + again] == [False, True, True]
    assert store.report_ids() == {r.report_id}
    stats = store.stats()
    assert stats["reports"] == 1 and stats["duplicates"] == 2
    assert store.objects("victims", q())[0]["sightings"] == 1, "a duplicate is not a sighting"


def test_victims_within_merge_distance_merge_across_and_within_robots(store: Store) -> None:
    results = store.ingest([
        report(pos=(10.0, 10.0, 0.0), robot="r1", confidence=0.6),
        report(pos=(10.6, 10.0, 0.0), robot="r1", confidence=0.9),   # same robot, 0.6 m
        report(pos=(10.0, 10.8, 0.0), robot="r2", confidence=0.3),   # other robot, 0.8 m
        report(pos=(13.0, 10.0, 0.0), robot="r2", confidence=0.5),   # 3 m away: another one
    ], now=T0)
    assert len({r.object_id for r in results[:3]}) == 1
    assert results[3].object_id != results[0].object_id
    victims = sorted(store.objects("victims", q()), key=lambda v: v["id"])
    assert len(victims) == 2
    v = victims[0]
    assert v["sightings"] == 3 and v["robots"] == ["r1", "r2"]
    assert v["confidence"] == 0.9, "the best confidence is kept"
    # confidence-weighted mean of the three sightings
    assert v["position"][0] == pytest.approx((10 * 0.6 + 10.6 * 0.9 + 10 * 0.3) / 1.8, abs=1e-3)
    assert v["position"][1] == pytest.approx((10 * 0.6 + 10 * 0.9 + 10.8 * 0.3) / 1.8, abs=1e-3)
    kinds = [i["kind"] for i in store.incidents(q())]
    # a report without a state claims a victim outright: found, confirmed, no state change
    assert kinds.count("victim_found") == 2 and "victim_confirmed" not in kinds
    assert v["state"] == "confirmed" and v["image"] is False


def test_merge_distance_is_a_setting_and_is_3d(tmp_path: Path) -> None:
    s = Store(tmp_path / "c.db", merge_m=0.5)
    s.ingest([report(pos=(0, 0, 0)), report(pos=(0.7, 0, 0)), report(pos=(0, 0, 0.4)),
              report(pos=(0, 0, 1.2))], now=T0)
    assert len(s.objects("victims", q())) == 3, "0.7 m apart and 1.2 m above are other victims"
    s.close()
    wide = Store(tmp_path / "c.db", merge_m=2.0)  # re-opened with another distance: re-celled
    wide.ingest([report(pos=(1.6, 0, 0))], now=T0 + 1)
    assert len(wide.objects("victims", q())) == 3
    # the nearest object within 2 m takes it: the one at 0.7 m (0.9 m away), not the origin
    merged = max(wide.objects("victims", q()), key=lambda v: v["last_seen"])
    assert merged["sightings"] == 2 and merged["position"][0] == pytest.approx(1.15)
    wide.close()


def test_kinds_do_not_merge_with_each_other_and_hazards_merge_per_label(store: Store) -> None:
    store.ingest([
        report("victim"), report("obstacle"),
        report("hazard", label="collapsed_ceiling"), report("hazard", label="collapsed_ceiling"),
        report("hazard", label="hole"),
    ], now=T0)
    assert len(store.objects("victims", q())) == 1
    assert len(store.objects("obstacles", q())) == 1
    hazards = store.objects("hazards", q())
    assert sorted((h["label"], h["sightings"]) for h in hazards) == [("collapsed_ceiling", 2), ("hole", 1)]
    assert [h["label"] for h in store.objects("hazards", q(kind="hole"))] == ["hole"]


def test_reports_without_a_position_stay_separate(store: Store) -> None:
    store.ingest([report("inaccessible", pos=None, description="stairs blocked"),
                  report("inaccessible", pos=None)], now=T0)
    areas = store.objects("areas", q())
    assert len(areas) == 2 and all(a["position"] is None for a in areas)
    assert store.map(q())["features"] == [], "nothing without a position is on the map"


def test_an_opening_keeps_its_latest_state_and_changes_are_incidents(store: Store) -> None:
    store.ingest([report("opening", pos=(5, 5, 0), label="door", state="OPEN", width=0.9,
                         details={"passable": True})], now=T0)
    store.ingest([report("opening", pos=(5.2, 5, 0), label="door", state="CLOSED", robot="r2",
                         details={"passable": False})], now=T0 + 10)
    store.ingest([report("opening", pos=(5.1, 5, 0), label="door", state="CLOSED")], now=T0 + 20)
    (door,) = store.objects("openings", q())
    assert door["state"] == "CLOSED" and door["passable"] is False and door["width"] == 0.9
    assert door["sightings"] == 3 and door["last_seen"] == T0 + 20
    changes = store.incidents(q(kind="opening_changed"))
    assert len(changes) == 1 and "OPEN → CLOSED" in changes[0]["summary"]
    assert changes[0]["robot"] == "r2"


def test_an_opening_state_seen_earlier_but_delivered_later_does_not_overwrite(store: Store) -> None:
    """Reports recovered from a cache or retried arrive out of order: the robots' clocks,
    not the arrival, say which state is the latest."""
    store.ingest([report("opening", pos=(5, 5, 0), label="door", state="OPEN", width=0.9,
                         stamp=T0 + 10, details={"passable": True})], now=T0 + 11)
    store.ingest([report("opening", pos=(5.1, 5, 0), label="door", state="CLOSED", width=0.7,
                         stamp=T0 + 5, details={"passable": False})], now=T0 + 12)
    (door,) = store.objects("openings", q())
    assert door["state"] == "OPEN" and door["passable"] is True and door["width"] == 0.9
    assert door["sightings"] == 2
    assert store.incidents(q(kind="opening_changed")) == []
    store.ingest([report("opening", pos=(5, 5.1, 0), label="door", state="CLOSED",
                         stamp=T0 + 20)], now=T0 + 21)
    (door,) = store.objects("openings", q())
    assert door["state"] == "CLOSED"
    assert len(store.incidents(q(kind="opening_changed"))) == 1


def test_a_store_from_before_opening_stamps_opens_and_keeps_its_data(tmp_path: Path) -> None:
    s = Store(tmp_path / "c.db")
    s.ingest([report("opening", pos=(5, 5, 0), label="door", state="OPEN")], now=T0)
    s.close()
    with sqlite3.connect(tmp_path / "c.db") as db:
        db.execute("ALTER TABLE objects DROP COLUMN state_stamp")
    again = Store(tmp_path / "c.db")
    again.ingest([report("opening", pos=(5, 5, 0), label="door", state="CLOSED")], now=T0 + 1)
    (door,) = again.objects("openings", q())
    assert door["state"] == "CLOSED" and door["sightings"] == 2
    again.close()


def test_robot_online_state_from_liveliness(store: Store) -> None:
    assert store.set_services("r1", ["lidar", "uplink"], now=T0) == ["robot_online"]
    assert store.set_services("r1", ["uplink"], now=T0 + 1) == ["service_down"]
    assert store.set_services("r1", ["uplink", "vision"], now=T0 + 2) == ["service_up"]
    assert store.set_services("r1", ["uplink", "vision"], now=T0 + 3) == []
    assert store.set_services("r1", [], now=T0 + 4) == ["robot_offline"]
    store.ingest([report(robot="r1")], now=T0 + 5)
    (r1,) = store.robots(q())
    assert r1["online"] is False and r1["offline_since"] == T0 + 4 and r1["online_since"] == T0
    assert r1["services"] == [] and r1["last_report"] == T0 + 5 and r1["reports"] == 1
    assert r1["reports_by_kind"] == {"victim": 1}
    one = store.robot("r1")
    assert [i["kind"] for i in one["incidents"]][:2] == ["victim_found", "robot_offline"]
    with pytest.raises(QueryError, match="unknown robot 'r9'"):
        store.robot("r9")


def test_robots_filtered_by_online_state(store: Store) -> None:
    store.set_services("r1", ["uplink"], now=T0)
    store.set_services("r2", ["uplink"], now=T0)
    store.set_services("r2", [], now=T0 + 1)
    assert [r["robot"] for r in store.robots(q(kind="online"))] == ["r1"]
    assert [r["robot"] for r in store.robots(q(kind="offline"))] == ["r2"]
    assert store.stats()["robots_online"] == 1


def test_time_robot_limit_filters(store: Store) -> None:
    for i in range(10):
        store.ingest([report(pos=(i * 5.0, 0, 0), robot="r1" if i % 2 else "r2")], now=T0 + i * 100)
    now = T0 + 1000
    newest = store.objects("victims", parse_selector({"since": "350"}, key="k", now=now))
    assert [v["last_seen"] for v in newest] == [T0 + 900, T0 + 800, T0 + 700]
    window = store.objects("victims", parse_selector({"since": "500", "until": "250"}, key="k", now=now))
    assert [v["last_seen"] for v in window] == [T0 + 700, T0 + 600, T0 + 500]
    by_r1 = store.objects("victims", q(robot="r1"))
    assert len(by_r1) == 5 and all(v["robots"] == ["r1"] for v in by_r1)
    assert len(store.objects("victims", q(limit="3"))) == 3
    assert [i["robot"] for i in store.incidents(q(robot="r2", limit="2"))] == ["r2", "r2"]


def test_robot_filter_uses_that_robots_sightings(store: Store) -> None:
    store.ingest([report(pos=(0, 0, 0), robot="r1")], now=T0)
    store.ingest([report(pos=(0.1, 0, 0), robot="r2")], now=T0 + 500)
    now = T0 + 1000
    recent_r1 = store.objects("victims", parse_selector({"since": "600", "robot": "r1"}, key="k", now=now))
    assert recent_r1 == [], "r1 saw it 1000 s ago, even if r2 saw it since"
    assert len(store.objects("victims", parse_selector({"since": "600", "robot": "r2"}, key="k",
                                                     now=now))) == 1


def test_bbox_matches_a_brute_force_filter_with_either_index(store: Store) -> None:
    rng = random.Random(7)
    store.ingest([report("obstacle", pos=(rng.uniform(0, 100), rng.uniform(0, 100), 0.0))
                  for _ in range(3000)], now=T0)
    every = store.objects("obstacles", q(limit="10000"))
    assert len(every) > 2000
    for box in [(50.3, 50.3, 53.7, 53.7), (10.5, 10.5, 30.5, 30.5), (-5, -5, 200, 200),
                (0.25, 0.25, 1.75, 99.5)]:
        want = {o["id"] for o in every
                if box[0] <= o["position"][0] <= box[2] and box[1] <= o["position"][1] <= box[3]}
        p = q(limit="10000", bbox=",".join(map(str, box)))
        got = {o["id"] for o in store.objects("obstacles", p)}
        assert got == want, box
    small, large = q(bbox="50,50,52,52"), q(bbox="-5,-5,200,200")
    assert store._plan("obstacle", small, "objects_seen") == "objects_xy"
    assert store._plan("obstacle", large, "objects_seen") == "objects_seen"
    for box in [(50.3, 50.3, 53.7, 53.7), (-5, -5, 200, 200)]:  # the map takes the same paths
        p = q(limit="10000", bbox=",".join(map(str, box)))
        want = {o["id"] for o in store.objects("obstacles", p)}
        assert {f["properties"]["id"] for f in store.map(p)["features"]} == want


def test_map_is_geojson_in_the_site_frame_without_a_geo_origin(store: Store) -> None:
    store.ingest([report("victim", pos=(3, 4, 0.5)), report("hazard", pos=(9, 9, 2), label="hole")],
                 now=T0)
    fc = store.map(q())
    # RFC 7946: no crs member; null geometry, so no web map reads site metres as lon/lat
    assert fc["type"] == "FeatureCollection" and "crs" not in fc and fc["frame"] == "site"
    assert all(f["geometry"] is None and f["type"] == "Feature" for f in fc["features"])
    coords = sorted(f["properties"]["site"] for f in fc["features"])
    assert coords == [[3.0, 4.0, 0.5], [9.0, 9.0, 2.0]]
    assert [f["properties"]["kind"] for f in store.map(q(kind="hazard"))["features"]] == ["hazard"]
    json.dumps(fc, allow_nan=False)


def test_map_uses_lon_lat_with_a_configured_geo_origin(tmp_path: Path) -> None:
    origin = GeoOrigin(47.0, 8.0)
    s = Store(tmp_path / "c.db", geo_origin=origin)
    s.ingest([report(pos=(100.0, 200.0, 0.0))], now=T0)
    (f,) = s.map(q())["features"]
    lon, lat, _ = f["geometry"]["coordinates"]
    # 200 m north ≈ 0.0018 deg; 100 m east at 47° ≈ 0.00131 deg
    assert lat == pytest.approx(47.0 + 200 / 111_180, abs=2e-5)
    assert lon == pytest.approx(8.0 + 100 / (111_320 * math.cos(math.radians(47))), abs=2e-5)
    assert s.map(q())["geo_origin"] == [47.0, 8.0] and s.map(q())["frame"] == "wgs84"
    assert "site" not in f["properties"] and "crs" not in s.map(q())
    s.close()


def test_geo_origin_is_learnt_from_a_report_with_both_frames_and_kept(tmp_path: Path) -> None:
    s = Store(tmp_path / "c.db")
    s.ingest([report(pos=(30.0, -40.0, 0.0), latitude=45.0, longitude=7.0)], now=T0)
    assert s.geo is not None
    assert s.geo.to_site(45.0, 7.0) == pytest.approx((30.0, -40.0), abs=1e-3)
    # a later report with only a fix is placed in the site frame
    x, y = 12.0, 5.0
    lat, lon = s.geo.to_geo(x, y)
    s.ingest([report(pos=None, latitude=lat, longitude=lon)], now=T0 + 1)
    positions = sorted(v["position"] for v in s.objects("victims", q()))
    assert positions[0] == pytest.approx([x, y, 0.0], abs=1e-3)
    s.close()
    again = Store(tmp_path / "c.db")
    assert again.geo == s.geo, "the learnt origin is stored"
    again.close()


def test_kept_json_follows_every_change_and_the_generation_moves(tmp_path: Path) -> None:
    """The map's Features and the lists' items are kept between replies: after each change
    they must still be exactly what a store that kept nothing (opened afresh) answers."""
    s = Store(tmp_path / "c.db")

    def check() -> str:
        fresh = Store(tmp_path / "c.db")
        try:
            for p in (q(), q(bbox="0,0,10,10"), q(kind="victim", limit="1")):
                assert s.map_json(p) == fresh.map_json(p)
            for name, p in (("victims", q()), ("victims", q(robot="r2")), ("hazards", q(kind="hole"))):
                want = [json.dumps(o, separators=(",", ":")) for o in fresh.objects(name, p)]
                assert s.objects_json(name, p) == want, name
        finally:
            fresh.close()
        return s.map_json(q())

    gen = s.generation
    s.ingest([report(pos=(1.0, 1.0, 0.0), confidence=0.5),
              report("hazard", pos=(5.0, 5.0, 1.0), label="hole")], now=T0)
    assert s.generation > gen
    before = check()
    s.ingest([report(pos=(1.4, 1.0, 0.0), robot="r2", confidence=0.9, description="moving")],
             now=T0 + 5)  # a re-sighting: position, confidence, robots, description change
    moved = check()
    assert moved != before and '"robots":["r1","r2"]' in moved
    gen = s.generation
    s.set_services("r2", ["fusion"], now=T0 + 6)  # no object changes, but a commit
    assert s.generation > gen
    s.ingest([report(pos=(30.0, -40.0, 0.0), latitude=45.0, longitude=7.0)], now=T0 + 7)
    assert '"geo_origin"' in check(), "an origin learnt later re-places every Feature"
    s.close()


def test_everything_survives_reopening(tmp_path: Path) -> None:
    s = Store(tmp_path / "c.db", synchronous="NORMAL")
    batch = [report(pos=(i, 0, 0)) for i in range(0, 20, 2)]
    ids = [r.report_id for r in batch]
    s.ingest(batch, now=T0)
    s.close()
    again = Store(tmp_path / "c.db")
    assert again.report_ids() == set(ids)
    assert again.stats()["objects"]["victims"] == 10
    assert again.ingest([batch[0]], now=T0 + 1)[0].duplicate
    again.close()


def test_a_failed_batch_leaves_nothing_behind(store: Store, monkeypatch: pytest.MonkeyPatch) -> None:
    good = report()
    bad = report()
    original = store._merge

    def failing(r: Report, *args: Any) -> int:
        if r.report_id == bad.report_id:
            raise sqlite3.OperationalError("disk I/O error")
        return original(r, *args)

    monkeypatch.setattr(store, "_merge", failing)
    with pytest.raises(sqlite3.OperationalError):
        store.ingest([good, bad], now=T0)
    assert store.report_ids() == set() and store.stats()["reports"] == 0
    assert store.ingest([good], now=T0)[0].duplicate is False


def test_wal_and_synchronous_settings(tmp_path: Path) -> None:
    s = Store(tmp_path / "c.db")
    assert s._w.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert s._w.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
    s.close()
    with pytest.raises(ValueError, match="synchronous"):
        Store(tmp_path / "d.db", synchronous="OFF")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="merge distance"):
        Store(tmp_path / "d.db", merge_m=0)


def test_geo_origin_parsing_and_round_trip() -> None:
    o = GeoOrigin.parse("47.5,8.25")
    assert (o.lat, o.lon) == (47.5, 8.25)
    for x, y in [(0, 0), (350.0, -120.0), (-1000.0, 800.0)]:
        assert o.to_site(*o.to_geo(x, y)) == pytest.approx((x, y), abs=1e-6)
    with pytest.raises(ValueError, match="lat,lon"):
        GeoOrigin.parse("47.5")
    with pytest.raises(ValueError, match="not a latitude"):
        GeoOrigin(95.0, 0.0)


def victim(state: str, pos: tuple[float, float, float], *, run: str = "run1", track: int = 1,
           robot: str = "r1", stamp: float = T0, image: bytes | None = None, score: float = 0.0) -> Report:
    """A victim report as fusion sends it: ``<robot>:<run>:victim:<n>`` id, a track, a state."""
    from common.messages import VictimEvidence
    global _n
    _n += 1
    return report(pos=pos, robot=robot, rid=f"{robot}:{run}:victim:{_n}", stamp=stamp, state=state,
                  track_id=track, image=image,
                  evidence=VictimEvidence(sources=["lidar3d"], sightings=12, person_sightings=10,
                                          viewpoints=2, shape="person", image_score=score))


def test_victim_states_follow_their_tracks_with_incidents(store: Store) -> None:
    store.ingest([victim("candidate", (5.0, 0.0, 0.5), track=1),
                  victim("candidate", (12.0, 0.0, 0.5), track=2)], now=T0)
    # the track drifts 1.4 m (beyond merge_m): still the same victim, now confirmed
    store.ingest([victim("confirmed", (6.4, 0.0, 0.5), track=1, stamp=T0 + 5),
                  victim("withdrawn", (12.0, 0.2, 0.5), track=2, stamp=T0 + 5)], now=T0 + 5)
    by_x = {round(v["position"][0]): v for v in store.objects("victims", q())}
    assert len(by_x) == 2
    assert by_x[6]["state"] == "confirmed" and by_x[12]["state"] == "withdrawn"
    assert by_x[6]["evidence"]["viewpoints"] == 2 and by_x[6]["evidence"]["shape"] == "person"
    assert [v["state"] for v in store.objects("victims", q(state="confirmed"))] == ["confirmed"]
    assert [v["state"] for v in store.objects("victims", q(state="withdrawn"))] == ["withdrawn"]
    assert store.objects("victims", q(state="candidate")) == []
    kinds = [i["kind"] for i in store.incidents(q())]
    assert kinds.count("victim_confirmed") == 1 and kinds.count("victim_withdrawn") == 1
    # a second robot's candidate does not lower a confirmed victim; one's withdrawal does not
    # withdraw what another track confirmed
    store.ingest([victim("withdrawn", (6.4, 0.1, 0.5), robot="r2", run="run9", track=4)], now=T0 + 6)
    near = [v["state"] for v in store.objects("victims", q()) if round(v["position"][0]) == 6]
    assert set(near) == {"confirmed"}
    # a late, older report of a track does not undo its newer state
    store.ingest([victim("candidate", (6.4, 0.0, 0.5), track=1, stamp=T0 + 1)], now=T0 + 7)
    assert {v["state"] for v in store.objects("victims", q(state="confirmed"))} == {"confirmed"}


def test_a_victim_keeps_one_picture_the_best(store: Store) -> None:
    first = store.ingest([victim("candidate", (5.0, 0.0, 0.5), image=b"\xff\xd8small", score=100.0)],
                         now=T0)[0]
    assert first.object_id is not None
    store.ingest([victim("confirmed", (5.1, 0.0, 0.5), image=b"\xff\xd8better", score=900.0),
                  victim("confirmed", (5.1, 0.0, 0.5), image=b"\xff\xd8worse", score=50.0)], now=T0 + 1)
    assert store.victim_image(first.object_id) == b"\xff\xd8better"
    (v,) = store.objects("victims", q())
    assert v["image"] is True
    assert store.victim_image(first.object_id + 100) is None
    stored = store._reader().execute("SELECT count(*) FROM victim_images").fetchone()[0]
    assert stored == 1


def test_a_victim_state_must_be_known() -> None:
    with pytest.raises(ValueError, match="state"):
        victim("maybe", (1.0, 1.0, 0.0))
