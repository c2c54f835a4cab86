"""The center as a real process: ingest acks, refusals, the query keys, liveliness, kill -9.

Every process is started on 127.0.0.1 at a free port and killed at teardown (``procs``).
"""

from __future__ import annotations

import contextlib
import json
import sqlite3
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgpack
import pytest
import zenoh
import zenoh.ext

from common import keys
from common.codec import encode
from common.config import NodeSettings
from common.messages import Header, IngestAck, Report
from common.net import free_port
from common.node import GetReply, get, open_session
from services.center.cli import main as query_cli
from tests.helpers import Proc, endpoint, python, wait_for

pytestmark = pytest.mark.slow


# --- helpers shared with test_uplink_system -------------------------------------------


def session(port: int) -> zenoh.Session:
    s = open_session(NodeSettings.build({"connect": [endpoint(port)], "log_level": "WARNING"}))
    assert s is not None
    return s


def start_router(procs: Callable[..., Proc], port: int, *extra: str) -> Proc:
    r = procs(python("services.router", "--listen", endpoint(port), *extra))
    r.wait_line("listening")
    return r


def start_center(procs: Callable[..., Proc], port: int, db: Path) -> Proc:
    c = procs(python("services.center", "--connect", endpoint(port), "--db-path", str(db),
                     "--liveliness-debounce-s", "0.1"))
    c.wait_line("center_ready")
    return c


def start_uplink(procs: Callable[..., Proc], port: int, outbox: Path, *extra: str) -> Proc:
    u = procs(python("services.uplink", "--connect", endpoint(port), "--robot-id", "r1",
                     "--outbox-path", str(outbox), "--ack-timeout-s", "2",
                     "--backoff-initial-s", "0.1", "--backoff-max-s", "1", *extra))
    u.wait_line("uplink_ready")
    return u


def stored_ids(db: Path) -> set[str]:
    """Report ids in the center's database, read directly (the WAL lets us read alongside)."""
    if not db.exists():
        return set()
    with contextlib.closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=10)) as c:
        try:
            return {rid for (rid,) in c.execute("SELECT report_id FROM reports")}
        except sqlite3.OperationalError:  # schema not created yet
            return set()


def total_sightings(db: Path) -> int:
    with contextlib.closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=10)) as c:
        return int(c.execute("SELECT total(sightings) FROM objects").fetchone()[0])


def make_report(robot: str, i: int) -> Report:
    # 3 m apart: every report is its own victim, so sightings count reports exactly
    return Report(header=Header(stamp=time.time(), robot_id=robot), report_id=f"{robot}-{i:08d}",
                  kind="victim", position_site=(3.0 * (i % 100), 3.0 * (i // 100), 0.0),
                  confidence=0.9)


class ReportStream:
    """Publishes reports like fusion would, through a caching (advanced) publisher."""

    def __init__(self, port: int, robot: str, n: int, pace_s: float) -> None:
        self.robot, self.n, self.pace_s = robot, n, pace_s
        self.ids = [f"{robot}-{i:08d}" for i in range(n)]
        self.sent = 0
        self._session = session(port)
        self._pub = zenoh.ext.declare_advanced_publisher(
            self._session, keys.report(robot, "victim"),
            cache=zenoh.ext.CacheConfig(max_samples=n),
            sample_miss_detection=zenoh.ext.MissDetectionConfig(heartbeat=0.5, sporadic_heartbeat=None),
            publisher_detection=True,
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )
        self._range = (0, n)
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self, first: int = 0, last: int | None = None) -> ReportStream:
        self._range = (first, self.n if last is None else last)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        for i in range(*self._range):
            self._pub.put(encode(make_report(self.robot, i)))
            self.sent += 1
            time.sleep(self.pace_s)

    def join(self, timeout: float = 60) -> None:
        self._thread.join(timeout)
        assert not self._thread.is_alive(), "publisher did not finish"

    def close(self) -> None:
        self._pub.undeclare()
        self._session.close()


@contextlib.contextmanager
def report_stream(port: int, robot: str, n: int, pace_s: float = 0.003) -> Iterator[ReportStream]:
    s = ReportStream(port, robot, n, pace_s)
    try:
        yield s
    finally:
        s.close()


# --- a running center ------------------------------------------------------------------


@pytest.fixture
def server(procs: Callable[..., Proc], tmp_path: Path) -> Iterator[tuple[int, Path, zenoh.Session]]:
    port = free_port()
    start_router(procs, port, "--scope", "center")
    db = tmp_path / "center.db"
    start_center(procs, port, db)
    with session(port) as s:
        yield port, db, s


def ingest(s: zenoh.Session, payload: bytes | None, robot: str = "r1") -> list[GetReply]:
    return get(s, keys.center_ingest(robot), IngestAck, payload, timeout=5)


def error_of(replies: list[GetReply]) -> str:
    assert len(replies) == 1 and replies[0].key is None, replies
    return str(json.loads(replies[0].payload)["error"])


def test_ingest_acks_after_commit_and_refuses_corrupt_payloads(server: Any) -> None:
    _, db, s = server
    good = make_report("r1", 1)
    assert "not msgpack" in error_of(ingest(s, b"\x00garbage"))
    assert "wrong kind IngestAck" in error_of(
        ingest(s, encode(IngestAck(header=Header(stamp=1.0), report_id="x", stored=True))))
    body = good.model_dump(mode="python")
    body["confidence"] = 5.0
    forged = msgpack.packb(["sb", "Report", 1, body], use_bin_type=True)
    assert "invalid field confidence" in error_of(ingest(s, forged))
    assert "needs an encoded Report" in error_of(ingest(s, None))
    assert "delivered on 'r2'" in error_of(ingest(s, encode(good), robot="r2"))
    assert stored_ids(db) == set(), "nothing refused reaches the store"

    (ack,) = ingest(s, encode(good))
    assert isinstance(ack.value, IngestAck) and ack.value.report_id == good.report_id
    assert ack.value.stored and not ack.value.duplicate
    assert stored_ids(db) == {good.report_id}, "the ack comes after the commit"
    (again,) = ingest(s, encode(good))
    assert isinstance(again.value, IngestAck) and again.value.duplicate
    assert total_sightings(db) == 1


def reply_json(s: zenoh.Session, selector: str) -> Any:
    (r,) = get(s, selector, timeout=5)
    assert r.key is not None, r.error
    assert r.encoding == "application/json"
    return json.loads(r.payload)


def test_query_keys_answer_json_msgpack_and_errors(server: Any, capsys: pytest.CaptureFixture[str]) -> None:
    port, _, s = server
    for i, (kind, extra) in enumerate([
        ("victim", {}), ("obstacle", {"label": "debris"}), ("opening", {"state": "OPEN", "width": 0.9}),
        ("inaccessible", {}), ("hazard", {"label": "collapsed_ceiling"}),
    ]):
        r = Report(header=Header(stamp=time.time(), robot_id="r2"), report_id=f"r2-kinds-{i:04d}",
                   kind=kind, position_site=(10.0 * i, 1.0, 0.0), **extra)  # type: ignore[arg-type]
        assert ingest(s, encode(r), robot="r2")[0].value is not None
    for name in ("victims", "obstacles", "openings", "areas", "hazards"):
        body = reply_json(s, f"sar/center/{name}?robot=r2;since=600")
        assert body["count"] == 1 and body["key"] == f"sar/center/{name}", name
    assert reply_json(s, "sar/center/openings")["items"][0]["state"] == "OPEN"
    assert reply_json(s, "sar/center/victims?bbox=5,0,50,5")["count"] == 0
    fc = reply_json(s, "sar/center/map")
    assert fc["type"] == "FeatureCollection" and len(fc["features"]) == 5
    assert reply_json(s, "sar/center/stats")["store"]["reports"] == 5
    assert [i["kind"] for i in reply_json(s, "sar/center/incidents?kind=hazard_found")["items"]] == [
        "hazard_found"]

    (packed,) = get(s, "sar/center/victims?format=msgpack", timeout=5)
    assert packed.encoding == "application/msgpack"
    assert msgpack.unpackb(packed.payload)["items"][0]["robots"] == ["r2"]

    bad = get(s, "sar/center/victims?limit=0", timeout=5)
    assert "limit=0: must be from 1" in error_of(bad)
    assert "unknown robot 'r9'" in error_of(get(s, "sar/center/robots/r9", timeout=5))

    every = get(s, "sar/center/*", timeout=5)
    names = {r.key for r in every}
    assert names == {keys.center(n) for n in keys.CENTER_QUERIES}, "each reply on its own key"

    assert query_cli(["sar/center/victims", "--connect", endpoint(port)]) == 0
    out = capsys.readouterr().out
    assert "sar/center/victims: 1 victims" in out and "(0.00, 1.00, 0.00)" in out
    assert query_cli(["sar/center/hazards?limit=1", "--json", "--connect", endpoint(port)]) == 0
    assert json.loads(capsys.readouterr().out)["items"][0]["label"] == "collapsed_ceiling"
    assert query_cli(["sar/center/victims?since=soon", "--connect", endpoint(port)]) == 1
    assert "since='soon'" in capsys.readouterr().err


def test_replies_are_reused_until_the_next_commit(server: Any) -> None:
    _, _, s = server

    def hits() -> int:
        return int(reply_json(s, "sar/center/stats")["center"].get("reply_cache_hits", 0))

    assert ingest(s, encode(make_report("r1", 1)))[0].value is not None
    first = reply_json(s, "sar/center/victims")
    n = hits()
    assert reply_json(s, "sar/center/victims") == first and hits() == n + 1
    fc = reply_json(s, "sar/center/map")
    assert reply_json(s, "sar/center/map") == fc and hits() == n + 2
    assert ingest(s, encode(make_report("r1", 2)))[0].value is not None  # a commit: all stale
    assert reply_json(s, "sar/center/victims")["count"] == 2 and hits() == n + 2
    assert len(reply_json(s, "sar/center/map")["features"]) == 2
    for _ in range(2):  # "600 s ago" is another time at every call
        assert reply_json(s, "sar/center/victims?since=600")["count"] == 2
    assert hits() == n + 2


def robot_state(s: zenoh.Session, robot: str) -> dict[str, Any]:
    """``sar/center/robots/<robot>``, or {} while the center does not know it."""
    replies = get(s, f"sar/center/robots/{robot}", timeout=5)
    return json.loads(replies[0].payload) if replies and replies[0].key else {}


def test_robots_online_state_follows_liveliness(server: Any) -> None:
    _, _, s = server
    token = s.liveliness().declare_token(keys.alive("r5", "lidar"))
    other = s.liveliness().declare_token(keys.alive("r5", "vision"))

    def robot() -> dict[str, Any]:
        return robot_state(s, "r5")

    wait_for(lambda: robot().get("services") == ["lidar", "vision"], 10, "r5 online")
    assert robot()["online"] is True
    other.undeclare()
    wait_for(lambda: robot().get("services") == ["lidar"], 10, "vision gone")
    token.undeclare()
    wait_for(lambda: robot().get("online") is False, 10, "r5 offline")
    r5 = robot()
    assert r5["offline_since"] >= r5["online_since"]
    kinds = [i["kind"] for i in r5["incidents"]]
    assert kinds[:3] == ["robot_offline", "service_down", "robot_online"]
    online = reply_json(s, "sar/center/robots?kind=online")
    assert "r5" not in [r["robot"] for r in online["items"]]


def test_center_killed_mid_stream_loses_and_duplicates_nothing(procs: Callable[..., Proc],
                                                               tmp_path: Path) -> None:
    port = free_port()
    start_router(procs, port, "--scope", "center")
    db = tmp_path / "center.db"
    center = start_center(procs, port, db)
    start_uplink(procs, port, tmp_path / "outbox.db")
    with report_stream(port, "r1", 1000) as stream, session(port) as s:
        token = s.liveliness().declare_token(keys.alive("r7", "lidar"))
        wait_for(lambda: robot_state(s, "r7").get("online") is True, 10, "r7 online")
        stream.start()
        wait_for(lambda: len(stored_ids(db)) >= 200, 30, "200 reports at the center")
        center.kill()  # SIGKILL: no chance to flush anything
        center.p.wait(5)
        at_kill = len(stored_ids(db))
        assert at_kill < 1000, "the kill must land in the middle of the stream"
        token.undeclare()  # r7 goes away while the center is down
        start_center(procs, port, db)
        stream.join()
        wait_for(lambda: len(stored_ids(db)) >= 1000, 60, "all 1000 reports at the center")
        assert stream.sent == 1000
        # after the restart: r1 (its uplink alive) confirmed online, r7 found offline
        wait_for(lambda: robot_state(s, "r7").get("online") is False, 10, "r7 offline")
        assert robot_state(s, "r1")["online"] is True
        assert "uplink" in robot_state(s, "r1")["services"]
    assert stored_ids(db) == set(stream.ids)
    assert total_sightings(db) == 1000, "each report merged exactly once"


def test_victims_reply_states_evidence_and_pictures(server: Any, capsys: pytest.CaptureFixture[str]) -> None:
    import cv2
    import numpy as np

    from common.messages import VictimEvidence
    port, _, s = server
    ok, jpeg = cv2.imencode(".jpg", np.full((40, 20, 3), 120, np.uint8))
    assert ok
    for i, (state, image) in enumerate([("confirmed", jpeg.tobytes()), ("candidate", None),
                                        ("withdrawn", None)]):
        r = Report(header=Header(stamp=time.time(), robot_id="r3"), report_id=f"r3:run:victim:{i}",
                   kind="victim", position_site=(5.0 * i, 0.0, 0.5), track_id=i, state=state, image=image,
                   evidence=VictimEvidence(sources=["camera", "lidar3d"], sightings=9, person_sightings=8,
                                           camera_agreements=3, viewpoints=2, shape="person",
                                           detector_label="person", detector_score=0.8, image_score=5.0))
        assert ingest(s, encode(r), robot="r3")[0].value is not None
    every = reply_json(s, "sar/center/victims")["items"]
    assert sorted(v["state"] for v in every) == ["candidate", "confirmed", "withdrawn"]
    (sure,) = reply_json(s, "sar/center/victims?state=confirmed")["items"]
    assert sure["image"] is True and sure["evidence"]["detector_label"] == "person"
    assert all(v["image"] is False for v in every if v["id"] != sure["id"])
    (pic,) = get(s, f"sar/center/victims/{sure['id']}/image", timeout=5)
    assert pic.key == f"sar/center/victims/{sure['id']}/image" and pic.encoding == "image/jpeg"
    assert pic.payload == jpeg.tobytes()
    other = next(v["id"] for v in every if v["id"] != sure["id"])
    assert "no picture" in error_of(get(s, f"sar/center/victims/{other}/image", timeout=5))
    assert "a number" in error_of(get(s, "sar/center/victims/abc/image", timeout=5))
    assert "state='maybe'" in error_of(get(s, "sar/center/victims?state=maybe", timeout=5))
    assert "unknown parameter" in error_of(get(s, "sar/center/obstacles?state=confirmed", timeout=5))
    assert query_cli(["sar/center/victims", "--connect", endpoint(port)]) == 0
    out = capsys.readouterr().out
    assert "state" in out and "confirmed" in out and "withdrawn" in out
