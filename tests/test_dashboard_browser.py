"""The dashboard in a real browser: Playwright for Python driving Debian's Chromium.

A router, a center whose store is made from the synthetic site (one report per thing of the
scene, through the real ingest key) and the dashboard, on 127.0.0.1 at free ports. Without a
browser (no ``playwright`` module or no Chromium) the tests skip, except under CI=true.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import zenoh

from common import keys
from common.codec import encode
from common.config import NodeSettings
from common.messages import Header, Odometry, Report
from common.net import free_port
from common.node import get, open_session
from tests.helpers import CI, Proc, endpoint, python, wait_for
from tests.site_store import deliver, site_reports

pytestmark = pytest.mark.slow

CHROMIUM = os.environ.get("SARBOT_CHROMIUM", "/usr/bin/chromium")
#: Chromium as root in a sandbox with no network: no sandbox, no GPU, no calls home.
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
#: A report stored at the center must show on the open page within this (issue 18: 2 s).
LIVE_WITHIN_S = 2.0


def _no_browser(reason: str) -> None:
    if CI:
        pytest.fail(f"{reason} (CI=true: .ci/run installs Debian's chromium)")
    pytest.skip(reason)


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        _no_browser("playwright is not installed (pip install -e '.[dev]')")
    if not (Path(CHROMIUM).is_file() or shutil.which(CHROMIUM)):
        _no_browser(f"no Chromium at {CHROMIUM} (apt-get install chromium, or set SARBOT_CHROMIUM)")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        yield b
        b.close()


@dataclass
class Site:
    url: str
    session: zenoh.Session
    people: int
    obstacles: int


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Site]:
    """Router, center (store from the synthetic site) and dashboard; all killed at the end."""
    tmp = tmp_path_factory.mktemp("dashboard")
    port, http_port = free_port(), free_port()
    started: list[Proc] = []
    session = None
    try:
        for args, ready in (
            (python("services.router", "--listen", endpoint(port)), "listening"),
            (python("services.center", "--connect", endpoint(port), "--db-path", str(tmp / "c.db"),
                    "--liveliness-debounce-s", "0.1"), "center_ready"),
            (python("services.dashboard", "--connect", endpoint(port), "--port", str(http_port)),
             "dashboard_ready"),
        ):
            started.append(Proc(args))
            started[-1].wait_line(ready)
        session = open_session(NodeSettings.build({"connect": [endpoint(port)], "log_level": "WARNING"}))
        assert session is not None
        truth, reports = site_reports("r1")
        deliver(session, reports)
        yield Site(f"http://127.0.0.1:{http_port}/", session, len(truth.people), len(truth.obstacles))
    finally:
        if session is not None:
            session.close()
        for proc in reversed(started):
            proc.stop()


def _page(browser: Any, url: str) -> Any:
    page = browser.new_page(viewport={"width": 1280, "height": 900})
    page.goto(url)
    page.wait_for_selector("#live.on", timeout=10_000)  # the event stream is open
    return page


def test_victims_live_reports_and_filters(browser: Any, site: Site, tmp_path: Path) -> None:
    page = _page(browser, site.url)
    victims_on_map = page.locator("#map .marker.victim")
    victim_rows = page.locator("#list-victim tbody tr")
    wait_for(lambda: victims_on_map.count() == site.people, 10, "the site's victims on the map")
    assert victim_rows.count() == site.people
    assert page.locator("#map .marker.obstacle").count() == site.obstacles

    # a report stored during the test shows without a reload
    report = Report(header=Header(stamp=time.time(), robot_id="r2"), report_id="r2:live:victim:1",
                    kind="victim", label="person", confidence=0.8, position_site=(4.0, -3.0, 0.0))
    t0 = time.monotonic()
    deliver(site.session, [report])
    wait_for(lambda: victim_rows.count() == site.people + 1, LIVE_WITHIN_S,
             "the new victim in the list without a reload")
    print(f"new report on the page {1e3 * (time.monotonic() - t0):.0f} ms after ingest")
    assert victims_on_map.count() == site.people + 1

    # filters hide what they should
    page.select_option("#f-kind", "obstacle")
    wait_for(lambda: victims_on_map.count() == 0, 5, "victims hidden by kind=obstacle")
    assert page.locator("#map .marker.obstacle").count() == site.obstacles
    assert page.locator("#list-victim").count() == 0
    page.select_option("#f-kind", "")
    page.select_option("#f-robot", "r2")
    wait_for(lambda: victim_rows.count() == 1, 5, "only r2's victim with robot=r2")
    assert page.locator("#map .marker.obstacle").count() == 0
    page.select_option("#f-robot", "")
    wait_for(lambda: victim_rows.count() == site.people + 1, 5, "every victim again")

    # a robot's odometry draws it and its path; it turns offline when its services go
    token = site.session.liveliness().declare_token(keys.alive("r3", "odom"))
    for i in range(6):
        site.session.put(keys.odom("r3"), encode(Odometry(header=Header(stamp=100.0 + i, robot_id="r3"),
                                                          x=2.0 + i, y=-4.0, yaw=0.0)))
        time.sleep(0.05)
    robot = page.locator('#map .marker.robot[data-id="r3"]')
    wait_for(lambda: robot.count() == 1 and "online" in (robot.get_attribute("class") or ""), 5,
             "robot r3 on the map, online")
    wait_for(lambda: len((page.locator("#map polyline.path").first.get_attribute("points") or "")
                         .split()) == 6, 5, "r3's path of 6 poses, 1 m apart")
    token.undeclare()
    wait_for(lambda: "offline" in (robot.get_attribute("class") or ""), 5, "r3 shown offline")
    assert "offline" in (page.locator('#robots tr[data-robot="r3"]').get_attribute("class") or "")

    # details of a victim on click
    page.locator("#list-victim tbody tr").first.click()
    page.wait_for_selector("#details dl")
    assert "victim" in page.inner_text("#details")
    page.screenshot(path=str(tmp_path / "dashboard.png"), full_page=True)
    page.close()


def test_a_victims_image_opens(browser: Any, site: Site, tmp_path: Path) -> None:
    items = json.loads(get(site.session, keys.center("victims"))[0].payload)["items"]
    with_image = [v for v in items if v.get("image")]
    probe = get(site.session, keys.center("victims", str(items[0]["id"]), "image"), timeout=3)
    if not probe or "image" not in items[0]:
        pytest.skip("the center does not serve victims' evidence images yet "
                    "(sar/center/victims/<id>/image and the victims' 'image' field: issue 15)")
    assert with_image, "the site's victims were reported with images"
    page = _page(browser, site.url)
    victim = with_image[0]["id"]
    page.click(f'#map .marker.victim[data-id="{victim}"]')
    image = page.locator("#details img.evidence")
    image.wait_for(timeout=5_000)
    wait_for(lambda: image.evaluate("i => i.complete && i.naturalWidth > 0"), 5, "the image loaded")
    image.click()
    page.wait_for_selector("#viewer img")
    assert page.locator("#viewer img").evaluate("i => i.naturalWidth") > 0
    page.screenshot(path=str(tmp_path / "victim-image.png"))
    page.close()
