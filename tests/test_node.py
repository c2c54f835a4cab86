"""The runtime's pieces on an in-process session (``Node(local=True)``): no router, no network.

The multi-process behaviour (signals, kill -9, router restarts) is tests/test_runtime.py's.
"""

from __future__ import annotations

import random
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
import zenoh

from common import keys
from common.codec import decode, encode, encoding_of
from common.config import NodeSettings
from common.messages import (
    Calibration,
    Clusters,
    Header,
    IngestAck,
    PointCloud,
    Report,
    ServiceStats,
    TraversabilityGrid,
)
from common.node import Incoming, IncomingQuery, Metrics, Node, QueryError
from tests.helpers import wait_for


@pytest.fixture
def node() -> Iterator[Node]:
    with Node("tester", NodeSettings.build({"log_level": "WARNING"}), local=True) as n:
        yield n


def cloud(seq: int) -> PointCloud:
    return PointCloud(header=Header(stamp=float(seq), seq=seq), points=np.zeros((4, 4), np.float32))


def calibration(source: str) -> Calibration:
    return Calibration(header=Header(stamp=0.0), image_width=64, image_height=48, K=np.eye(3),
                       P=np.eye(3, 4), T_cam_lidar3d=np.eye(4), source=source)


def collect(node: Node, key: str, kind: type) -> list:
    got: list = []
    node.session.declare_subscriber(key, lambda s: got.append(decode(s.payload.to_bytes(), kind)))
    return got


def stats(node: Node) -> ServiceStats:
    replies = node.get(node.stats_key, ServiceStats, timeout=2)
    value = replies[0].value
    assert isinstance(value, ServiceStats)
    return value


def test_topics_fill_the_robot_and_refuse_bad_parts() -> None:
    assert keys.LIDAR3D_POINTS.key(robot="r2", lidar="*") == "sar/r2/sensor/lidar3d/*/points"
    assert keys.REPORT.bind(kind="*").key(robot="r1") == "sar/r1/report/*"
    assert keys.REPORT.qos == "events" and keys.CLUSTERS.kind is Clusters
    with pytest.raises(keys.InvalidKey, match="camera name"):
        keys.CAMERA_IMAGE.key(robot="r1", cam="Front")
    with pytest.raises(keys.InvalidKey, match="missing part"):
        keys.CAMERA_IMAGE.key(robot="r1")


def test_a_handler_returns_what_it_publishes_routed_by_kind(node: Node) -> None:
    clusters, grid = node.publisher(keys.CLUSTERS), node.publisher(keys.GRID)
    assert clusters.key == "sar/r1/perception/lidar/clusters" and grid.kind is TraversabilityGrid
    got_c = collect(node, clusters.key, Clusters)
    got_g = collect(node, grid.key, TraversabilityGrid)

    @node.subscribe(keys.LIDAR3D_POINTS.bind(lidar="*"), publish=(clusters, grid))
    def on_points(msg: PointCloud, key: str) -> tuple[Clusters, None]:
        assert key == "sar/r1/sensor/lidar3d/top/points"
        return Clusters(header=msg.header), None

    src = node.publisher(keys.LIDAR3D_POINTS.bind(lidar="top"))
    src.put(cloud(3))
    wait_for(lambda: got_c, 5, "clusters")
    assert got_c[0].header.seq == 3 and got_g == []


def test_a_wrong_return_kind_is_a_counted_handler_error(node: Node) -> None:
    grid = node.publisher(keys.GRID)

    @node.subscribe(keys.LIDAR3D_POINTS.bind(lidar="top"), publish=grid)
    def on_points(msg: PointCloud) -> Clusters:
        return Clusters(header=msg.header)

    node.publisher(keys.LIDAR3D_POINTS.bind(lidar="top")).put(cloud(1))
    wait_for(lambda: stats(node).subscriptions[0].handler_errors == 1, 5, "the handler error")
    assert "TraversabilityGrid" in (stats(node).subscriptions[0].last_error or "")


def test_serial_handlers_never_overlap_and_timers_share_the_executor(node: Node) -> None:
    serial = node.serial()
    inside, overlaps, calls = [0], [0], []

    def enter(tag: str) -> None:
        inside[0] += 1
        overlaps[0] += inside[0] > 1
        time.sleep(0.002)
        calls.append(tag)
        inside[0] -= 1

    for lidar in ("a", "b", "c"):
        node.subscribe(keys.LIDAR3D_POINTS.bind(lidar=lidar), policy="all", executor=serial)(
            lambda msg, tag=lidar: enter(tag))
    node.timer(0.001, lambda: enter("tick"), executor=serial)
    pubs = [node.publisher(keys.LIDAR3D_POINTS.bind(lidar=x)) for x in "abc"]
    for i in range(20):
        for p in pubs:
            p.put(cloud(i))
    wait_for(lambda: sum(c != "tick" for c in calls) == 60, 10, "all samples handled")
    assert overlaps[0] == 0 and "tick" in calls


def test_a_failing_timer_is_counted_logged_and_keeps_ticking(node: Node) -> None:
    ticks = []

    def tick() -> None:
        ticks.append(1)
        raise RuntimeError("boom")

    node.timer(0.01, tick, name="tick")
    wait_for(lambda: len(ticks) >= 3, 5, "three ticks")
    st = stats(node)
    assert st.extra["tick_errors"] >= 2 and "boom" in (st.last_error or "")


def test_metrics_include_counters_kept_elsewhere_and_quantiles_are_numpys() -> None:
    m = Metrics(size=64)
    own: dict[str, float] = {"frames": 2}
    m.include(own)
    m.count("frames")
    own["frames"] = 5
    rng = random.Random(7)
    values = [rng.expovariate(1.0) for _ in range(200)]
    for v in values:
        m.timing("q_ms", v)
    want = np.percentile(values[-64:], [50, 99])
    assert m.snapshot() == {"frames": 6, "q_ms": {"p50": round(float(want[0]), 3),
                                                  "p99": round(float(want[1]), 3), "n": 200}}
    assert m.extra()["q_ms_p99"] == pytest.approx(want[1]) and m.extra()["frames"] == 6
    assert Metrics().snapshot() == {}


def test_queryables_reply_error_and_always_finish(node: Node) -> None:
    def answer(q: IncomingQuery) -> dict[str, str]:
        if "bad" in q.parameters:
            raise QueryError("bad=1: no such thing")
        if "bug" in q.parameters:
            raise KeyError("oops")
        return {"asked": q.key}

    pool = node.query_pool("test-pool", 2)
    node.queryable("sar/center/victims", answer, pool=pool)
    ok = node.get("sar/center/victims", timeout=2)
    assert ok[0].key == "sar/center/victims" and b'"asked"' in ok[0].payload
    t0 = time.monotonic()
    bad = node.get("sar/center/victims?bad=1", timeout=5)
    bug = node.get("sar/center/victims?bug=1", timeout=5)
    assert time.monotonic() - t0 < 2, "an error reply finishes the query at once"
    assert bad[0].error == '{"error": "bad=1: no such thing"}'
    assert bug[0].error == '{"error": "internal error: KeyError"}'
    assert stats(node).query_errors == 2


def test_a_batch_queryable_replies_after_its_batch_and_finishes_the_rest(node: Node) -> None:
    batches: list[int] = []

    def ingest(queries: list[IncomingQuery]) -> None:
        batches.append(len(queries))
        for q in queries:
            if q.payload == b"fail":
                raise RuntimeError("store down")
        for q in queries:
            rid = q.payload.decode() if q.payload else ""
            ack = IngestAck(header=Header(stamp=0.0), report_id=rid, stored=True)
            q.reply(q.key, encode(ack), zenoh.Encoding(encoding_of(ack)))

    node.batch_queryable("sar/center/ingest/*", ingest, max_batch=8, window_s=0.05)
    replies: list = []
    threads = [threading.Thread(target=lambda i=i: replies.extend(
        node.get("sar/center/ingest/r1", IngestAck, payload=f"id{i}".encode(), timeout=5)))
        for i in range(5)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(r.value.report_id for r in replies) == [f"id{i}" for i in range(5)]
    assert max(batches) > 1, "queries that came together are one batch"
    failed = node.get("sar/center/ingest/r1", payload=b"fail", timeout=5)
    assert failed[0].error == '{"error": "internal error: RuntimeError"}'


def test_calibration_is_asked_for_until_answered_then_followed(node: Node) -> None:
    seen: list[str] = []
    calib = node.calibration(0.05, follow=True, on_update=lambda c: seen.append(c.source))
    assert calib.value is None
    first = calibration("file")
    node.queryable(keys.calib("r1"), lambda q: first)
    got = calib.wait()
    assert got is not None and got.source == "file"
    node.publisher(keys.CALIB).put(calibration("replay"))
    wait_for(lambda: seen == ["file", "replay"], 5, "the published calibration")
    assert calib.value is not None and calib.value.source == "replay"


def test_history_subscription_takes_what_was_published_before_it(node: Node) -> None:
    pub = node.publisher(keys.REPORT.bind(kind="victim"), history=100)
    ids = [f"report-{i:03d}" for i in range(10)]
    for rid in ids[:6]:
        pub.put(Report(header=Header(stamp=0.0), report_id=rid, kind="victim"))
    got: list[bytes] = []

    @node.subscribe(keys.REPORT.bind(kind="*"), policy="all", history="all", raw=True)
    def take(sample: Incoming) -> None:
        got.append(sample.payload)

    time.sleep(0.2)
    for rid in ids[6:]:
        pub.put(Report(header=Header(stamp=0.0), report_id=rid, kind="victim"))
    wait_for(lambda: {decode(p, Report).report_id for p in got} == set(ids), 10,
             "every report, the early ones from the cache")
    assert stats(node).extra["cache_fetched"] >= 6
