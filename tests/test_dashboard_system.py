"""The dashboard as a real process beside a router and a center: its API over the center's
keys, live change events, robots going offline, /metrics, read-only routes, and auth/TLS.

Every process listens on 127.0.0.1 at a free port and is killed at teardown (``procs``).
"""

from __future__ import annotations

import base64
import contextlib
import http.client
import json
import queue
import ssl
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import zenoh

from common import keys
from common.messages import Header, Report
from common.net import free_port
from tests.helpers import REPO, Proc, endpoint, python
from tests.site_store import deliver, site_reports

pytestmark = pytest.mark.slow


def start_dashboard(procs: Callable[..., Proc], port: int, *extra: str) -> int:
    http_port = free_port()
    procs(python("services.dashboard", "--connect", endpoint(port), "--port", str(http_port),
                 *extra)).wait_line("dashboard_ready")
    return http_port


def fetch(url: str, headers: dict[str, str] | None = None, method: str = "GET",
          context: ssl.SSLContext | None = None) -> tuple[int, bytes, Any]:
    req = urllib.request.Request(url, headers=headers or {}, method=method)
    try:
        with urllib.request.urlopen(req, timeout=10, context=context) as r:
            return r.status, r.read(), r.headers
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read(), exc.headers


class EventStream:
    """The page's view of /events: each ``change`` event with the time it arrived."""

    def __init__(self, port: int) -> None:
        self.events: queue.Queue[tuple[float, dict[str, Any]]] = queue.Queue()
        self.hello = threading.Event()
        self._conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
        self._conn.request("GET", "/events")
        self._resp = self._conn.getresponse()
        assert self._resp.status == 200
        assert self._resp.headers["content-type"].startswith("text/event-stream")
        threading.Thread(target=self._read, daemon=True).start()
        assert self.hello.wait(10), "no hello event"

    def _read(self) -> None:
        with contextlib.suppress(OSError, AttributeError, ValueError):  # closed by the test
            self._lines()

    def _lines(self) -> None:
        kind = None
        for raw in self._resp:
            line = raw.decode().rstrip("\n")
            if line.startswith("event: "):
                kind = line[7:]
                if kind == "hello":
                    self.hello.set()
            elif line.startswith("data: ") and kind == "change":
                self.events.put((time.monotonic(), json.loads(line[6:])))

    def next(self, timeout: float = 5.0) -> tuple[float, dict[str, Any]]:
        return self.events.get(timeout=timeout)

    def close(self) -> None:
        self._conn.close()


def test_api_live_events_offline_robot_and_metrics(procs: Callable[..., Proc], tmp_path: Path,
                                                   session: zenoh.Session, router_port: int) -> None:
    # the conftest router is this test's router: start the center and dashboard on it
    procs(python("services.center", "--connect", endpoint(router_port), "--db-path",
                 str(tmp_path / "c.db"), "--liveliness-debounce-s", "0.1")).wait_line("center_ready")
    port = start_dashboard(procs, router_port)
    base = f"http://127.0.0.1:{port}"
    truth, reports = site_reports("r1")
    deliver(session, reports)

    status, body, _ = fetch(f"{base}/api/victims?limit=100")
    victims = json.loads(body)["items"]
    assert status == 200 and len(victims) == len(truth.people)
    status, body, _ = fetch(f"{base}/api/openings")
    assert {o["state"] for o in json.loads(body)["items"]} == {d.state for d in truth.doors}
    status, body, _ = fetch(f"{base}/api/victims?limit=0")  # the center's own check, passed on
    assert status == 400 and "limit=0" in json.loads(body)["error"]
    status, body, _ = fetch(f"{base}/api/victims?kind=a;limit=1")
    assert status == 400
    status, body, _ = fetch(f"{base}/api/nothing")
    assert status == 404
    for path in ("/api/victims", "/events", "/metrics", "/"):  # read-only: no route takes a write
        assert fetch(base + path, method="POST")[0] == 405

    # a report stored at the center reaches an open page as a change event
    events = EventStream(port)
    new = Report(header=Header(stamp=time.time(), robot_id="r1"), report_id="r1:live:victim:1",
                 kind="victim", label="person", confidence=0.7, position_site=(3.0, -2.0, 0.0))
    t0 = time.monotonic()
    deliver(session, [new])
    arrived, event = events.next()
    print(f"change event {1e3 * (arrived - t0):.1f} ms after the ingest query was sent")
    assert event["reports"] == 1 and event["kinds"] == ["victim"] and event["robots"] == ["r1"]
    assert len(json.loads(fetch(f"{base}/api/victims")[1])["items"]) == len(truth.people) + 1
    deliver(session, [new])  # a duplicate changes nothing and announces nothing
    with pytest.raises(queue.Empty):
        events.next(timeout=0.5)

    # a robot going offline: its services' tokens vanish, the page hears it
    token = session.liveliness().declare_token(keys.alive("r2", "lidar"))
    _, event = events.next()
    assert event["incidents"] == ["robot_online"] and event["robots"] == ["r2"]
    token.undeclare()
    _, event = events.next()
    assert event["incidents"] == ["robot_offline"] and event["robots"] == ["r2"]
    robots = {r["robot"]: r for r in json.loads(fetch(f"{base}/api/robots")[1])["items"]}
    assert robots["r2"]["online"] is False
    events.close()

    status, body, headers = fetch(f"{base}/metrics")
    text = body.decode()
    assert status == 200 and headers["content-type"].startswith("text/plain")
    assert 'sarbot_service_up{robot="center",service="center"} 1.0' in text
    assert 'sarbot_service_up{robot="center",service="dashboard"} 1.0' in text
    assert f'sarbot_center_reports_total{{kind="victim"}} {len(truth.people) + 1}.0' in text
    assert 'sarbot_robot_online{robot="r2"} 0.0' in text
    assert "sarbot_center_ingest_backlog 0.0" in text
    assert 'sarbot_center_timing{name="batch_ms",quantile="0.99"}' in text


def _certs(tmp_path: Path) -> Path:
    out = tmp_path / "secrets"
    subprocess.run([sys.executable, "-m", "services.cli.main", "certs", "--out", str(out),
                    "--robots", "r1"], cwd=REPO, check=True, capture_output=True, timeout=60)
    return out


def test_credentials_are_required_and_tls_is_served(procs: Callable[..., Proc], router: Proc,
                                                    router_port: int, tmp_path: Path) -> None:
    certs = _certs(tmp_path)
    tls = ["--tls-cert", str(certs / "server" / "server.pem"),
           "--tls-key", str(certs / "server" / "server.key")]
    token_port = start_dashboard(procs, router_port, "--token", "s3cret-token", *tls)
    ca = ssl.create_default_context(cafile=str(certs / "ca" / "ca.pem"))
    base = f"https://localhost:{token_port}"
    for path in ("/", "/api/victims", "/events", "/metrics", "/static/app.js"):
        status, _, headers = fetch(base + path, context=ca)
        assert status == 401, path
        assert headers["www-authenticate"].startswith("Bearer")
    assert fetch(f"{base}/api/stats", {"Authorization": "Bearer wrong"}, context=ca)[0] == 401
    assert fetch(f"{base}/metrics", {"Authorization": "Bearer s3cret-token"}, context=ca)[0] == 200
    # a browser opens /?token= once; the cookie carries it after that
    status, _, headers = fetch(f"{base}/?token=s3cret-token", context=ca)
    cookie = headers["set-cookie"]
    assert status == 200 and "HttpOnly" in cookie and "Secure" in cookie
    jar = cookie.split(";")[0]
    assert fetch(f"{base}/static/app.js", {"Cookie": jar}, context=ca)[0] == 200
    # plain HTTP is not spoken on the TLS port
    with pytest.raises((urllib.error.URLError, http.client.HTTPException, ConnectionError)):
        urllib.request.urlopen(f"http://127.0.0.1:{token_port}/", timeout=5)

    basic_port = start_dashboard(procs, router_port, "--user", "commander", "--password", "pw-1")
    url = f"http://127.0.0.1:{basic_port}/metrics"
    status, _, headers = fetch(url)
    assert status == 401 and headers["www-authenticate"].startswith("Basic")
    wrong = base64.b64encode(b"commander:nope").decode()
    assert fetch(url, {"Authorization": f"Basic {wrong}"})[0] == 401
    right = base64.b64encode(b"commander:pw-1").decode()
    assert fetch(url, {"Authorization": f"Basic {right}"})[0] == 200


def test_refuses_to_serve_other_machines_without_credentials(router: Proc, router_port: int) -> None:
    proc = subprocess.run(python("services.dashboard", "--connect", endpoint(router_port),
                                 "--host", "0.0.0.0"), cwd=REPO, capture_output=True, text=True,
                          timeout=30)
    assert proc.returncode != 0
    assert "set a token or a user and password" in proc.stderr
