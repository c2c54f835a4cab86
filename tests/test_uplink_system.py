"""The uplink as a real process: killed mid-stream, and a server gone for 30 s.

Reports come from a caching (advanced) publisher, as fusion's should: what it published
while the uplink was down is fetched again from that cache by the restarted uplink.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from common.net import free_port
from services.uplink.cli import main as outbox_cli
from tests.helpers import Proc, endpoint, wait_for
from tests.test_center_system import (
    report_stream,
    start_center,
    start_router,
    start_uplink,
    stored_ids,
    total_sightings,
)

pytestmark = pytest.mark.slow
OUTAGE_S = 30.0


def outbox_counts(path: Path, capsys: pytest.CaptureFixture[str]) -> dict[str, int]:
    assert outbox_cli(["--path", str(path), "--json"]) == 0
    out: dict[str, int] = json.loads(capsys.readouterr().out)
    return out


def test_uplink_killed_mid_stream_and_restarted(procs: Callable[..., Proc], tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    port = free_port()
    start_router(procs, port, "--scope", "center")
    db, outbox = tmp_path / "center.db", tmp_path / "outbox.db"
    start_center(procs, port, db)
    uplink = start_uplink(procs, port, outbox)
    with report_stream(port, "r1", 1000, pace_s=0.004) as stream:
        stream.start()
        wait_for(lambda: len(stored_ids(db)) >= 200, 30, "200 reports at the center")
        uplink.kill()
        uplink.p.wait(5)
        assert len(stored_ids(db)) < 1000, "the kill must land in the middle of the stream"
        start_uplink(procs, port, outbox)
        stream.join()
        wait_for(lambda: len(stored_ids(db)) >= 1000, 60, "all 1000 reports at the center")
        wait_for(lambda: outbox_counts(outbox, capsys)["pending"] == 0, 30, "outbox drained")
    assert stored_ids(db) == set(stream.ids)
    assert total_sightings(db) == 1000
    assert outbox_counts(outbox, capsys)["delivered"] == 1000


def test_outbox_alone_carries_reports_across_a_restart(
        procs: Callable[..., Proc], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """No center, uplink killed, restarted without history: the outbox has them all."""
    port = free_port()
    start_router(procs, port, "--scope", "center")
    db, outbox = tmp_path / "center.db", tmp_path / "outbox.db"
    uplink = start_uplink(procs, port, outbox)
    with report_stream(port, "r1", 50, pace_s=0.001) as stream:
        stream.start()
        stream.join()
        wait_for(lambda: outbox_counts(outbox, capsys)["pending"] == 50, 20, "50 in the outbox")
    uplink.kill()
    uplink.p.wait(5)
    start_center(procs, port, db)
    restarted = start_uplink(procs, port, outbox, "--no-history")
    restarted.wait_line("resuming pending=50")
    wait_for(lambda: len(stored_ids(db)) == 50, 30, "the 50 reports at the center")
    assert stored_ids(db) == set(stream.ids)


def test_server_unreachable_for_30_s_then_everything_arrives(
        procs: Callable[..., Proc], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    server_port, robot_port = free_port(), free_port()
    db, outbox = tmp_path / "center.db", tmp_path / "outbox.db"
    server = start_router(procs, server_port, "--scope", "center")
    center = start_center(procs, server_port, db)
    start_router(procs, robot_port, "--connect", endpoint(server_port))
    start_uplink(procs, robot_port, outbox)
    with report_stream(robot_port, "r1", 300, pace_s=0.002) as stream:
        stream.start(0, 100)
        wait_for(lambda: len(stored_ids(db)) == 100, 30, "the first 100 reports at the center")
        stream.join()
        for p in (center, server):
            p.kill()
            p.p.wait(5)
        down_at = time.monotonic()
        stream.start(100, 300)  # reports keep coming while the server is away
        stream.join()
        # every report is in the outbox; pending are the 200 sent while the server is down,
        # plus any of the first 100 whose ack the kill cut off (stored, but not known to be)
        wait_for(lambda: sum(outbox_counts(outbox, capsys)[k] for k in ("pending", "delivered"))
                 == 300, 20, "all 300 in the outbox")
        assert outbox_counts(outbox, capsys)["pending"] >= 200
        time.sleep(max(0.0, OUTAGE_S - (time.monotonic() - down_at)))  # the outage itself
        assert len(stored_ids(db)) == 100
        start_router(procs, server_port, "--scope", "center")
        start_center(procs, server_port, db)
        wait_for(lambda: len(stored_ids(db)) == 300, 60, "all 300 reports after the outage")
    assert stored_ids(db) == set(stream.ids)
    assert total_sightings(db) == 300
    wait_for(lambda: outbox_counts(outbox, capsys)["pending"] == 0, 30, "outbox drained")
