"""The fusion service as a process: waits for the calibration, fuses, tracks, reports."""

from __future__ import annotations

import time

import pytest
import zenoh

from common import keys
from common.codec import decode, encode, encoding_of
from common.messages import (
    Calibration,
    Clusters,
    FusedObjects,
    Header,
    Message,
    Plane,
    Report,
    ServiceStats,
)
from common.node import get
from tests.helpers import endpoint, python, wait_for
from tests.test_fusion_support import calibration, cluster, detections, image_box, person

pytestmark = pytest.mark.slow

CAL = calibration()
PERSON = cluster(5.0, 0.5)


def put(session: zenoh.Session, key: str, msg: Message) -> None:
    session.put(key, encode(msg), encoding=zenoh.Encoding(encoding_of(msg)))


class Inbox:
    """Decoded messages of one kind arriving on a key expression."""

    def __init__(self, session: zenoh.Session, key: str, kind: type[Message]) -> None:
        self.items: list = []
        self._sub = session.declare_subscriber(
            key, lambda s: self.items.append(decode(s.payload.to_bytes(), kind)))


def scan3d(stamp: float) -> Clusters:
    return Clusters(header=Header(stamp=stamp, frame_id="velodyne"),
                    ground=Plane(normal=(0.0, 0.0, 1.0), d=0.5), clusters=[PERSON])


def test_service_waits_for_calibration_then_fuses_and_reports(procs, router_port, session) -> None:
    fusion = procs(python("services.fusion", "--connect", endpoint(router_port), "--min-hits", "3",
                          "--calib-retry-s", "0.3"))
    fusion.wait_line("waiting_for_calibration")
    assert fusion.p.poll() is None  # it waits, it does not crash
    calib_q = session.declare_queryable(
        keys.calib("r1"), lambda q: q.reply(keys.calib("r1"), encode(CAL),
                                            encoding=zenoh.Encoding(encoding_of(Calibration))))
    fusion.wait_line("fusing")
    objects = Inbox(session, keys.fused_objects("r1"), FusedObjects)
    reports = Inbox(session, keys.reports("r1"), Report)

    # the camera is silent: after the sync timeout the scans are fused without it
    t = time.time()
    deadline = time.monotonic() + 15
    while not objects.items and time.monotonic() < deadline:
        put(session, keys.clusters("r1"), scan3d(t))
        t += 0.1
        time.sleep(0.1)
    wait_for(lambda: bool(objects.items), 5, "LiDAR-only FusedObjects")
    first = objects.items[0]
    assert not first.camera_used and first.camera_state == "no_frame"
    assert first.objects[0].sources == ["lidar3d"] and first.objects[0].possible_victim

    # camera and LiDAR together: a fused person, confirmed, reported once
    box = image_box(CAL, PERSON, grow=3)
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline and not any(
            r.kind == "victim" and r.details.get("sources") == "camera+lidar3d" for r in reports.items):
        put(session, keys.detections("r1"), detections(t, [person(box)]))
        put(session, keys.clusters("r1"), scan3d(t))
        t += 0.1
        time.sleep(0.1)
    fused = [m for m in objects.items if m.camera_used]
    assert fused, fusion.output
    o = fused[-1].objects[0]
    assert o.sources == ["camera", "lidar3d"] and o.label == "person" and o.role == "victim"
    victims = [r for r in reports.items if r.kind == "victim"]
    # first a possible victim from the LiDAR alone, then the camera confirms the same track
    assert [v.details["possible"] for v in victims] == [True, False], fusion.output
    assert victims[0].track_id == victims[1].track_id and victims[1].image is None  # no frames sent
    assert len({r.report_id for r in reports.items}) == len(reports.items)

    # bad input is counted in the stats, and the service keeps running
    put(session, keys.detections("r1"), detections(t, [person(box)], size=(CAL.image_width, 100)))
    put(session, keys.clusters("r1"), scan3d(t))

    def stats() -> ServiceStats | None:
        replies = get(session, keys.stats("r1", "fusion"), ServiceStats, timeout=3)
        values = [r.value for r in replies if isinstance(r.value, ServiceStats)]
        return values[0] if values else None

    wait_for(lambda: (s := stats()) is not None and s.extra.get("detections_size_mismatch", 0) >= 1, 10,
             "the size mismatch to be counted")
    st = stats()
    assert st is not None
    assert st.extra["pairs_matched"] >= 1 and st.extra.get("reports_victim", 0) >= 1
    assert st.extra["fuse_ms_p50"] > 0
    assert fusion.p.poll() is None
    calib_q.undeclare()
