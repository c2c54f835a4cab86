"""The secured robot ↔ server link on loopback: real router processes with the configs that
``sarbot certs`` renders (TLS, user/password, access control), and real zenoh clients.

Absence is proven by order where it can be: samples on one path arrive in the order they
were sent, so once a later allowed sample has arrived, an earlier forbidden one would have.
"""

from __future__ import annotations

import contextlib
import json
import os
import sqlite3
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import zenoh

from common import keys
from common.codec import decode, encode
from common.config import NodeSettings
from common.messages import Header, Report, ServiceStats
from common.net import free_port
from common.node import open_session
from services.cli import certs
from tests.helpers import REPO, Proc, python, wait_for

pytestmark = pytest.mark.slow
ROBOTS = ["r1", "r2"]


@dataclass
class Link:
    out: Path
    tls: int
    internal: int
    robot: int

    @property
    def server(self) -> Path:
        return self.out / "server"

    def bundle(self, robot: str = "r1") -> Path:
        return self.out / "robots" / robot

    def login(self, user: str) -> str:
        return certs.read_dictionary(self.server / "usrpwd.txt")[user]


def session(config: Path, endpoint: str) -> zenoh.Session:
    """A client through a rendered service config, the way a sarbot service opens one."""
    s = open_session(NodeSettings.build({"zenoh_config": config, "connect": [endpoint],
                                         "log_level": "WARNING"}))
    assert s is not None
    return s


def center(link: Link) -> zenoh.Session:
    return session(link.server / "center-service.json5", f"tcp/127.0.0.1:{link.internal}")


def robot(link: Link) -> zenoh.Session:
    return session(link.bundle() / "robot-service.json5", f"tcp/127.0.0.1:{link.robot}")


def raw_config(endpoint: str, mode: str = "client", user: str | None = None,
               password: str | None = None, root_ca: Path | None = None) -> zenoh.Config:
    """A bare client config; a refused login keeps retrying until ``connect/timeout_ms``
    (the right login opens in tens of ms here, see the control in the password test)."""
    c = zenoh.Config()
    for key, value in (("mode", mode), ("connect/endpoints", [endpoint]),
                       ("scouting/multicast/enabled", False), ("connect/timeout_ms", 1500)):
        c.insert_json5(key, json.dumps(value))
    if user is not None:
        c.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        c.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    if root_ca is not None:
        c.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(root_ca)))
    return c


def assert_refused(conf: zenoh.Config) -> None:
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(conf).close()


def start_router(args: list[str], what: str) -> Proc:
    proc = Proc(python("services.router", *args))
    try:
        proc.wait_line("listening", timeout=20)
    except AssertionError as exc:
        proc.kill()
        raise AssertionError(f"the secured {what} router did not start; if the error names TLS, "
                             f"usrpwd or access_control, this zenoh build lacks it:\n{exc}") from None
    return proc


@pytest.fixture(scope="module")
def link(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Link]:
    """A bundle for r1 and r2, the server's router (TLS + internal TCP) and r1's router."""
    ports = certs.Ports(tls=free_port(), internal=free_port(), robot=free_port())
    out = tmp_path_factory.mktemp("secure")
    certs.generate(out, ROBOTS, ["localhost"], ports)
    link = Link(out, ports.tls, ports.internal, ports.robot)
    procs = [start_router(["--zenoh-config", str(link.server / "server-router.json5"), "--scope", "center",
                           "--listen", f"tls/127.0.0.1:{ports.tls},tcp/127.0.0.1:{ports.internal}"],
                          "server")]
    try:
        # Its connect endpoint (tls/localhost:PORT) comes from the rendered file.
        procs.append(start_router(["--zenoh-config", str(link.bundle() / "robot-router.json5"),
                                   "--robot-id", "r1", "--listen", f"tcp/127.0.0.1:{ports.robot}"],
                                  "robot"))
        with center(link) as s:
            wait_for(lambda: any(r.ok is not None for r in s.liveliness().get(
                keys.alive("r1", "router"), timeout=1)), 20, "r1's router to log in at the server")
        yield link
    finally:
        for p in procs:
            p.kill()
            p.p.wait(5)


# --- the bundle ------------------------------------------------------------------------------


def test_bundle_is_complete_private_and_rerun_keeps_logins(tmp_path: Path) -> None:
    certs.generate(tmp_path, ["r1", "r2"], ["sar.example.org", "10.0.0.5"])
    ca = (tmp_path / "ca" / "ca.pem").read_bytes()
    server = tmp_path / "server"
    verify = subprocess.run(["openssl", "verify", "-CAfile", str(tmp_path / "ca" / "ca.pem"),
                             str(server / "server.pem")], capture_output=True, text=True, check=False)
    assert verify.returncode == 0, verify.stderr
    assert certs.certificate_names(server / "server.pem") == [
        "DNS:localhost", "IP:127.0.0.1", "DNS:server-router", "DNS:sar.example.org", "IP:10.0.0.5"]
    logins = certs.read_dictionary(server / "usrpwd.txt")
    assert set(logins) == {"center", "r1", "r2"} and len(set(logins.values())) == 3
    assert all(len(p) >= 32 for p in logins.values())
    secrets = [tmp_path / "ca" / "ca.key", server / "server.key", server / "usrpwd.txt",
               server / "center-service.json5", tmp_path / "robots" / "r1" / "robot-router.json5",
               tmp_path / "robots" / "r1" / "local-usrpwd.txt"]
    for path in secrets:
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path
    assert (tmp_path / ".gitignore").read_text().splitlines()[-1] == "*"
    for config in tmp_path.rglob("*.json5"):
        parsed = json.loads(str(zenoh.Config.from_file(str(config))))
        assert parsed["transport"]["shared_memory"]["enabled"] is False, config
    robot = json.loads(str(zenoh.Config.from_file(str(tmp_path / "robots" / "r2" / "robot-router.json5"))))
    assert robot["connect"]["endpoints"] == ["tls/sar.example.org:7447"]
    assert robot["transport"]["auth"]["usrpwd"]["user"] == "r2"
    assert robot["transport"]["auth"]["usrpwd"]["password"] == logins["r2"]

    summary = certs.generate(tmp_path, ["r1", "r3"], ["sar.example.org", "10.0.0.5"])
    assert summary["kept"] == ["ca", "server certificate"] and summary["revoked"] == ["r2"]
    again = certs.read_dictionary(server / "usrpwd.txt")
    assert set(again) == {"center", "r1", "r3"}
    assert again["r1"] == logins["r1"] and again["center"] == logins["center"]
    acl = json.loads(str(zenoh.Config.from_file(str(server / "server-router.json5"))))["access_control"]
    assert [s["id"] for s in acl["subjects"]] == ["center", "r1", "r3"]

    summary = certs.generate(tmp_path, ["r1"], ["sar2.example.org"], mount_dir="/etc/sarbot/secure")
    assert "server certificate" in summary["made"] and (tmp_path / "ca" / "ca.pem").read_bytes() == ca
    assert "DNS:sar2.example.org" in certs.certificate_names(server / "server.pem")
    rendered = json.loads(str(zenoh.Config.from_file(str(server / "server-router.json5"))))
    assert rendered["transport"]["link"]["tls"]["listen_certificate"] == "/etc/sarbot/secure/server.pem"


def test_certs_cli_rejects_a_bad_robot_id(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert certs.main(["--out", str(tmp_path), "--robots", "r1,Bad/Id"]) == 1
    assert "robot id" in capsys.readouterr().err
    assert not (tmp_path / "server").exists()


# --- who may connect -------------------------------------------------------------------------


def test_unauthenticated_client_and_peer_are_refused(link: Link) -> None:
    tls = f"tls/localhost:{link.tls}"
    assert_refused(raw_config(tls, root_ca=link.bundle() / "ca.pem"))
    assert_refused(raw_config(f"tcp/127.0.0.1:{link.internal}"))
    # A peer opens anyway and keeps retrying in the background; it must never get a router.
    with zenoh.open(raw_config(tls, mode="peer", root_ca=link.bundle() / "ca.pem")) as peer:
        deadline = time.monotonic() + 2
        while time.monotonic() < deadline:
            assert list(peer.info.routers_zid()) == [], "an unauthenticated peer reached the router"
            time.sleep(0.1)


def test_wrong_password_is_refused(link: Link) -> None:
    tls = f"tls/localhost:{link.tls}"
    ca = link.bundle() / "ca.pem"
    assert_refused(raw_config(tls, user="r1", password=link.login("r2"), root_ca=ca))
    assert_refused(raw_config(tls, user="center", password="not-the-password", root_ca=ca))
    assert_refused(raw_config(f"tcp/127.0.0.1:{link.robot}", user="services", password="wrong"))
    with zenoh.open(raw_config(tls, user="r1", password=link.login("r1"), root_ca=ca)) as ok:
        assert list(ok.info.routers_zid()), "the right password opens (control)"


def test_plain_tcp_to_the_tls_port_is_refused(link: Link) -> None:
    assert_refused(raw_config(f"tcp/127.0.0.1:{link.tls}", user="r1", password=link.login("r1")))


def test_server_certificate_must_be_trusted(link: Link) -> None:
    """Without the fleet's CA the client refuses the server (no silent downgrade)."""
    assert_refused(raw_config(f"tls/localhost:{link.tls}", user="r1", password=link.login("r1")))


# --- what an authenticated robot may do ------------------------------------------------------


def answers(s: zenoh.Session, selector: str, timeout: float = 2.0) -> list[bytes]:
    return [r.ok.payload.to_bytes() for r in s.get(selector, timeout=timeout) if r.ok is not None]


def collect(s: zenoh.Session, keyexpr: str) -> tuple[list[tuple[str, bytes]], Any]:
    got: list[tuple[str, bytes]] = []
    lock = threading.Lock()

    def on(sample: zenoh.Sample) -> None:
        with lock:
            got.append((str(sample.key_expr), sample.payload.to_bytes()))

    return got, s.declare_subscriber(keyexpr, on)


def test_robot_reports_arrive_and_other_robots_keys_are_dropped(link: Link) -> None:
    with center(link) as at_center, robot(link) as at_robot:
        got, _sub = collect(at_center, "sar/**")
        pub_own = at_robot.declare_publisher(keys.report("r1", "victim"),
                                             congestion_control=zenoh.CongestionControl.BLOCK)
        pub_forged = at_robot.declare_publisher(keys.report("r2", "victim"),
                                                congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.monotonic() + 15
        i = 0
        while not any(k == keys.report("r1", "victim") for k, _ in got) and time.monotonic() < deadline:
            pub_forged.put(f"forged-{i}".encode())  # sent first: would arrive first
            pub_own.put(f"own-{i}".encode())
            i += 1
            time.sleep(0.05)
        keys_seen = {k for k, _ in got}
        assert keys.report("r1", "victim") in keys_seen, "r1's own report must reach the center"
        assert keys.report("r2", "victim") not in keys_seen, f"r1 published as r2: {got}"


def test_robot_cannot_receive_other_robots_data(link: Link) -> None:
    with center(link) as at_center, robot(link) as at_robot:
        got, _sub = collect(at_robot, "sar/r2/**")
        got_any, _sub_any = collect(at_robot, "sar/**/from-center")
        at_center.declare_queryable("sar/center/stats", lambda q: q.reply("sar/center/stats", b"pong"))
        wait_for(lambda: answers(at_robot, "sar/center/stats") == [b"pong"], 10, "the probe")
        for _ in range(20):
            at_center.put("sar/r2/report/victim", b"secret")
            at_center.put("sar/r1/cmd/from-center", b"anything")
        # The reply travels the same server → robot link after the puts.
        assert answers(at_robot, "sar/center/stats", timeout=5) == [b"pong"]
        time.sleep(0.2)
        assert got == [] and got_any == [], "the server must put nothing to a robot"


def test_liveliness_tokens_only_under_the_robots_own_keys(link: Link) -> None:
    def alive_at_center(s: zenoh.Session) -> set[str]:
        return {str(r.ok.key_expr) for r in s.liveliness().get("sar/*/alive/*", timeout=2)
                if r.ok is not None}

    with center(link) as at_center, robot(link) as at_robot:
        forged = at_robot.liveliness().declare_token(keys.alive("r2", "probe"))
        own = at_robot.liveliness().declare_token(keys.alive("r1", "probe"))
        wait_for(lambda: keys.alive("r1", "probe") in alive_at_center(at_center), 10, "r1's token")
        assert keys.alive("r2", "probe") not in alive_at_center(at_center)
        # The center watches with history=True: tokens declared before it subscribed arrive.
        history: list[str] = []
        at_center.liveliness().declare_subscriber(keys.all_alive(), lambda s: history.append(
            str(s.key_expr)), history=True)
        wait_for(lambda: keys.alive("r1", "probe") in history, 10, "r1's token in the history")
        assert keys.alive("r2", "probe") not in history
        own.undeclare()
        wait_for(lambda: keys.alive("r1", "probe") not in alive_at_center(at_center), 10,
                 "r1's token to vanish")
        forged.undeclare()


def test_robot_may_query_the_center_and_nothing_else(link: Link) -> None:
    with center(link) as at_center, robot(link) as at_robot:
        at_center.declare_queryable("sar/center/stats", lambda q: q.reply("sar/center/stats", b"pong"))
        at_center.declare_queryable("sar/r2/stats/x", lambda q: q.reply("sar/r2/stats/x", b"r2's"))
        wait_for(lambda: answers(at_robot, "sar/center/stats") == [b"pong"], 10, "the center's reply")
        assert answers(at_robot, "sar/r2/stats/x") == []
        # r1 delivers only on its own ingest key: r2's is refused by the server's router
        at_center.declare_queryable(keys.center_ingest("*"),
                                    lambda q: q.reply(str(q.key_expr), b"stored"))
        wait_for(lambda: answers(at_robot, keys.center_ingest("r1")) == [b"stored"], 10, "r1's ingest")
        assert answers(at_robot, keys.center_ingest("r2")) == []
        # The robot's own router answers sar/r1/stats/router locally; the server nothing.
        from_server = {b"pong", b"r2's"} & set(answers(at_robot, "sar/**"))
        assert not from_server, "a wildcard query is not a query of the center"


def test_center_can_query_a_robots_stats(link: Link) -> None:
    with center(link) as at_center:
        replies = answers(at_center, keys.stats("r1", "router"), timeout=5)
        assert replies, "the center must reach sar/r1/stats/router through the access control"
        stats = decode(replies[0], ServiceStats)
        assert isinstance(stats, ServiceStats) and stats.service == "router"


def test_uplink_delivers_reports_to_the_center_through_the_link(
        link: Link, procs: Callable[..., Proc], tmp_path: Path) -> None:
    """The real flow: reports → uplink (robot side) → ``sar/center/ingest`` → center's DB,
    with each side's services logging in through their rendered configs."""
    db = tmp_path / "center.db"
    center_proc = procs(python("services.center", "--connect", f"tcp/127.0.0.1:{link.internal}",
                               "--db-path", str(db), "--liveliness-debounce-s", "0.1"),
                        env={"SARBOT_ZENOH_CONFIG": str(link.server / "center-service.json5")})
    center_proc.wait_line("center_ready", timeout=30)
    uplink = procs(python("services.uplink", "--connect", f"tcp/127.0.0.1:{link.robot}", "--robot-id", "r1",
                          "--outbox-path", str(tmp_path / "outbox.db"), "--ack-timeout-s", "2",
                          "--backoff-initial-s", "0.1", "--backoff-max-s", "1"),
                   env={"SARBOT_ZENOH_CONFIG": str(link.bundle() / "robot-service.json5")})
    uplink.wait_line("uplink_ready", timeout=30)
    ids = [f"r1-secure-{i:04d}" for i in range(20)]
    with robot(link) as at_robot, center(link) as at_center:
        pub = at_robot.declare_publisher(keys.report("r1", "victim"),
                                         congestion_control=zenoh.CongestionControl.BLOCK)
        for i, rid in enumerate(ids):
            pub.put(encode(Report(header=Header(stamp=time.time(), robot_id="r1"), report_id=rid,
                                  kind="victim", position_site=(3.0 * i, 0.0, 0.0), confidence=0.9)))

        def stored() -> set[str]:
            with contextlib.closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=10)) as c:
                try:
                    return {rid for (rid,) in c.execute("SELECT report_id FROM reports")}
                except sqlite3.OperationalError:  # schema not created yet
                    return set()

        wait_for(lambda: db.exists() and stored() >= set(ids), 30, "the reports in the center's DB")
        assert answers(at_center, keys.center("victims"), timeout=5), "the center answers its queries"


# --- the compose healthchecks against these routers -----------------------------------------


def run_healthcheck(test: list[str], env: dict[str, str], localize: Callable[[str], str]) -> int:
    """Run a compose healthcheck (``CMD [env VAR=V ...] sarbot ...``) here, paths and
    endpoints mapped from the container's to this machine's."""
    args = [localize(a) for a in test[1:]]
    extra = dict(env)
    if args[0] == "env":
        args.pop(0)
        while "=" in args[0]:
            name, _, value = args.pop(0).partition("=")
            extra[name] = value
    assert args[0] == "sarbot", test
    child_env = {**os.environ, **{k: localize(v) for k, v in extra.items()}}
    proc = subprocess.run([sys.executable, "-m", "services.cli.main", *args[1:]], cwd=REPO,
                          env=child_env, capture_output=True, text=True, timeout=60, check=False)
    return proc.returncode


def test_compose_healthchecks_pass_on_live_routers_and_fail_without_the_service(link: Link) -> None:
    from tests.test_deploy_compose import compose_config

    services = compose_config("robot", "server")["services"]

    def localize_for(bundle: Path) -> Callable[[str], str]:
        def localize(value: str) -> str:
            for container, here in (("/etc/sarbot/secure", str(bundle)),
                                    ("tcp/robot-router:7447", f"tcp/127.0.0.1:{link.robot}"),
                                    ("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{link.robot}"),
                                    ("tcp/server-router:7448", f"tcp/127.0.0.1:{link.internal}"),
                                    ("tcp/127.0.0.1:7448", f"tcp/127.0.0.1:{link.internal}")):
                value = value.replace(container, here)
            return value
        return localize

    robot_side, server_side = localize_for(link.bundle()), localize_for(link.server)
    for name, localize, expect in (("robot-router", robot_side, 0), ("server-router", server_side, 0),
                                   ("lidar", robot_side, 1), ("center", server_side, 1)):
        s = services[name]
        env = {} if name.endswith("router") else s["environment"]
        rc = run_healthcheck(s["healthcheck"]["test"], env, localize)
        assert (rc == 0) == (expect == 0), f"{name}: healthcheck exited {rc}"
