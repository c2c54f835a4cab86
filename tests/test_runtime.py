"""Multi-process tests of the runtime: real router, real service processes, loopback only."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable

import numpy as np
import pytest
import zenoh

from common import keys
from common.codec import decode, encode, encoding_of
from common.config import NodeSettings
from common.messages import Header, Odometry, PointCloud, ServiceStats
from common.node import get, open_session
from tests.helpers import Proc, endpoint, python, wait_for

pytestmark = pytest.mark.slow

IN_KEY = keys.lidar3d_points("r1", "top")
OUT_KEY = "sar/r1/test/relay/points"


def relay_args(port: int, *extra: str) -> list[str]:
    return python("tests.procs.relay", "--connect", endpoint(port), *extra)


def cloud(seq: int, n: int = 64) -> PointCloud:
    pts = np.arange(n * 4, dtype=np.float32).reshape(n, 4)
    return PointCloud(header=Header(stamp=1000.0 + seq, seq=seq, frame_id="velo"), points=pts)


class Collector:
    """Decoded PointClouds arriving on a key, collected from a zenoh callback."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.items: list[PointCloud] = []
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, s: zenoh.Sample) -> None:
        self.items.append(decode(s.payload.to_bytes(), PointCloud))


def publish_until(session: zenoh.Session, got: Callable[[], bool], seq: int = 1,
                  timeout: float = 15.0) -> None:
    """Publish on IN_KEY every 100 ms until ``got()``: the relay may still be subscribing."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        session.put(IN_KEY, encode(cloud(seq)), encoding=zenoh.Encoding(encoding_of(PointCloud)))
        end = time.monotonic() + 0.1
        while time.monotonic() < end:
            if got():
                return
            time.sleep(0.005)
    raise AssertionError("no relayed message arrived")


def stats_of(session: zenoh.Session, service: str = "relay") -> ServiceStats:
    replies = get(session, keys.stats("r1", service), ServiceStats, timeout=3)
    values = [r.value for r in replies if isinstance(r.value, ServiceStats)]
    assert values, f"no stats reply: {replies}"
    return values[0]


def token_watch(session: zenoh.Session) -> tuple[dict[str, bool], dict[str, float]]:
    state: dict[str, bool] = {}
    when: dict[str, float] = {}

    def on(s: zenoh.Sample) -> None:
        k = str(s.key_expr)
        state[k] = s.kind == zenoh.SampleKind.PUT
        when[k] = time.monotonic()

    session.liveliness().declare_subscriber(keys.all_alive(), on, history=True)
    return state, when


def test_typed_round_trip_between_processes(procs, router_port, session) -> None:
    procs(relay_args(router_port))
    out = Collector(session, OUT_KEY)
    publish_until(session, lambda: bool(out.items), seq=7)
    got = out.items[0]
    assert got.header.seq == 7 and got.header.frame_id == "velo"
    np.testing.assert_array_equal(got.points[:, :3], cloud(7).points[:, :3])
    np.testing.assert_array_equal(got.points[:, 3], cloud(7).points[:, 3] * 2)


def test_kill9_token_vanishes_within_1s(procs, router_port, session) -> None:
    state, when = token_watch(session)
    relay = procs(relay_args(router_port))
    token = keys.alive("r1", "relay")
    wait_for(lambda: state.get(token) is True, 15, "relay token")
    killed = time.monotonic()
    relay.kill(signal.SIGKILL)
    wait_for(lambda: state.get(token) is False, 1.0, "token to vanish after kill -9")
    assert when[token] - killed < 1.0


def test_router_restart_is_survived(procs, router, router_port, session) -> None:
    relay = procs(relay_args(router_port))
    out = Collector(session, OUT_KEY)
    publish_until(session, lambda: bool(out.items), seq=1)
    router.kill(signal.SIGKILL)
    router.p.wait(5)
    n_before = len(out.items)
    new_router = procs(python("services.router", "--listen", endpoint(router_port)))
    new_router.wait_line("listening")
    publish_until(session, lambda: len(out.items) > n_before, seq=2, timeout=20)
    assert relay.p.poll() is None, "the relay must not have been restarted"
    assert any(m.header.seq == 2 for m in out.items[n_before:])


def test_garbage_and_wrong_kind_are_counted_and_service_keeps_working(
    procs, router_port, session
) -> None:
    procs(relay_args(router_port))
    out = Collector(session, OUT_KEY)
    publish_until(session, lambda: bool(out.items), seq=1)
    odom = Odometry(header=Header(stamp=1.0), x=1.0, y=2.0)
    good = encode(cloud(3))
    bad = [
        (b"\x00garbage\xff" * 10, None),                                   # not msgpack
        (good[: len(good) // 2], encoding_of(PointCloud)),                  # truncated
        (encode(odom), encoding_of(Odometry)),                              # wrong kind, tagged
        (encode(odom), None),                                               # wrong kind, untagged
        (json.dumps({"points": [1, 2, 3]}).encode(), "application/json"),   # not ours at all
    ]
    for payload, enc in bad:
        kw = {"encoding": zenoh.Encoding(enc)} if enc else {}
        session.put(IN_KEY, payload, **kw)
    wait_for(lambda: stats_of(session).subscriptions[0].decode_errors >= len(bad), 10,
             "decode errors to be counted")
    n = len(out.items)
    publish_until(session, lambda: len(out.items) > n, seq=9)
    st = stats_of(session)
    sub = st.subscriptions[0]
    assert sub.decode_errors == len(bad)
    assert sub.handler_errors == 0
    assert sub.last_error and "decode_error" in sub.last_error
    assert sub.handled >= 2 and sub.handler_p99_ms >= sub.handler_p50_ms > 0


def test_sigterm_stops_cleanly_within_2s(procs, router_port, session) -> None:
    state, _ = token_watch(session)
    relay = procs(relay_args(router_port))
    wait_for(lambda: state.get(keys.alive("r1", "relay")) is True, 15, "relay token")
    relay.kill(signal.SIGTERM)
    try:
        rc = relay.p.wait(2.0)
    except subprocess.TimeoutExpired:
        pytest.fail("service did not exit within 2 s of SIGTERM")
    assert rc == 0
    wait_for(lambda: any("stopped" in ln for ln in relay.lines), 1, "stopped log line")


def test_service_started_before_router_joins_when_it_appears(procs, router_port) -> None:
    relay = procs(relay_args(router_port))
    relay.wait_line("waiting_for_router")
    assert relay.p.poll() is None
    r = procs(python("services.router", "--listen", endpoint(router_port)))
    r.wait_line("listening")
    s = open_session(NodeSettings.build({"connect": [endpoint(router_port)], "log_level": "WARNING"}))
    assert s is not None
    try:
        state, _ = token_watch(s)
        wait_for(lambda: state.get(keys.alive("r1", "relay")) is True, 15, "late relay token")
    finally:
        s.close()


def test_sigterm_while_waiting_for_router_exits(procs, router_port) -> None:
    relay = procs(relay_args(router_port))
    relay.wait_line("waiting_for_router")
    relay.kill(signal.SIGTERM)
    assert relay.p.wait(2.0) == 0


def test_cli_services_echo_and_get(procs, router_port, session) -> None:
    procs(relay_args(router_port))
    out = Collector(session, OUT_KEY)
    publish_until(session, lambda: bool(out.items), seq=1)
    cli = [sys.executable, "-m", "services.cli.main"]
    ep = ["--connect", endpoint(router_port)]
    res = subprocess.run([*cli, "services", *ep, "--json"], capture_output=True, text=True,
                         timeout=30, check=True)
    rows = json.loads(res.stdout)["services"]
    relay_row = next(r for r in rows if r["service"] == "relay")
    assert relay_row["stats"]["subscriptions"][0]["key"] == IN_KEY
    table = subprocess.run([*cli, "services", *ep], capture_output=True, text=True, timeout=30)
    assert "relay" in table.stdout and "SERVICE" in table.stdout

    echo = Proc([*cli, "echo", OUT_KEY, *ep, "--json", "-n", "1", "--timeout", "20"])
    done = threading.Event()

    def feed() -> None:
        seq = 100
        while not done.is_set():
            session.put(IN_KEY, encode(cloud(seq)))
            seq += 1
            time.sleep(0.1)

    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
    try:
        assert echo.p.wait(25) == 0, echo.output
    finally:
        done.set()
    line = json.loads(next(ln for ln in echo.lines if ln.startswith("{")))
    assert line["kind"] == "PointCloud" and line["points"]["shape"] == [64, 4]

    res = subprocess.run([*cli, "get", keys.stats("r1", "relay"), *ep, "--json"],
                         capture_output=True, text=True, timeout=30, check=True)
    assert json.loads(res.stdout.splitlines()[0])["kind"] == "ServiceStats"

    done.clear()
    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
    try:
        res = subprocess.run([*cli, "hz", OUT_KEY, *ep, "--duration", "3", "--json"],
                             capture_output=True, text=True, timeout=30, check=True)
    finally:
        done.set()
    rate = json.loads(res.stdout)["keys"][OUT_KEY]
    assert rate["messages"] >= 5 and rate["msg_per_s"] > 1 and rate["mb_per_s"] > 0
