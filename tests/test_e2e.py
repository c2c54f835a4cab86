"""End to end: ``sarbot up all`` with every service as its own process, on loopback.

KITTI frames are replayed through camera, 3D LiDAR, vision, lidar, fusion, uplink and
center; the labelled pedestrian must end up in ``sar/center/victims`` within 1 m of its
label. Killing fusion (the launcher restarts it) and the center (nothing is lost) are
checked on the same running system.
"""

from __future__ import annotations

import json
import math
import signal
import sqlite3
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from common.datasets.kitti import iter_object_frames
from common.net import free_port
from tests.helpers import Proc, endpoint, wait_for

pytestmark = pytest.mark.slow
SARBOT = [sys.executable, "-m", "services.cli.main"]


def query(port: int, selector: str) -> dict[str, Any] | None:
    res = subprocess.run([*SARBOT, "query", selector, "--json", "--connect", endpoint(port),
                          "--timeout", "3"], capture_output=True, text=True, timeout=30)
    if res.returncode != 0:
        return None
    data: dict[str, Any] = json.loads(res.stdout)
    return data


def pid_of(up: Proc, name: str) -> int:
    """The pid of a launcher child, from the launcher's own process tree."""
    out = subprocess.run(["ps", "-o", "pid=,args=", "--ppid", str(up.p.pid)], capture_output=True,
                         text=True).stdout
    for line in out.splitlines():
        pid, _, args = line.strip().partition(" ")
        if f"-m services.{name} " in args + " ":
            return int(pid)
    raise AssertionError(f"no {name} child in:\n{out}")


def test_kitti_through_the_whole_system(procs, data: Path, tmp_path: Path) -> None:
    frames = list(iter_object_frames(data / "kitti" / "object"))
    first = frames[0]
    ped = next(lb for lb in first.labels() if lb.type == "Pedestrian")
    truth = first.label_center_velo(ped)  # no odometry: the site frame is the robot's start
    server_port, robot_port = free_port(), free_port()
    up = procs([*SARBOT, "up", "all", "--robot-port", str(robot_port), "--server-port", str(server_port),
                "--state-dir", str(tmp_path), "--source", str(data / "kitti" / "object"),
                "--replay-args=--loop", "--log-level", "INFO"])

    def victim_near() -> bool:
        body = query(server_port, "sar/center/victims?limit=100")
        if not body:
            return False
        return any(v.get("position") and math.dist(v["position"][:2], truth[:2]) <= 1.0
                   for v in body["items"])

    wait_for(victim_near, 150, "the labelled pedestrian in sar/center/victims", step=2.0)

    # kill -9 fusion: the launcher restarts it and reports flow again
    before = (query(server_port, "sar/center/stats") or {}).get("center", {}).get("stored", 0)
    fusion = pid_of(up, "fusion")
    subprocess.run(["kill", "-9", str(fusion)], check=True)
    wait_for(lambda: any("fusion" in ln and "restarted" in ln for ln in up.lines), 30,
             "the launcher to restart fusion")
    assert pid_of(up, "fusion") != fusion

    def more_reports() -> bool:
        stats = query(server_port, "sar/center/stats") or {}
        return int(stats.get("center", {}).get("stored", 0)) > before

    wait_for(more_reports, 120, "reports after fusion's restart", step=2.0)

    # kill -9 the center: after its restart, every report in the uplink's outbox is stored once
    center = pid_of(up, "center")
    subprocess.run(["kill", "-9", str(center)], check=True)
    wait_for(lambda: any("center" in ln and "restarted" in ln for ln in up.lines), 30,
             "the launcher to restart the center")
    outbox = tmp_path / "outbox-r1.sqlite"
    db = tmp_path / "center.sqlite"

    def ids(path: Path, table: str, where: str = "") -> list[str]:
        with sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=5) as conn:
            return [r[0] for r in conn.execute(f"SELECT report_id FROM {table} {where}")]

    def everything_stored() -> bool:
        sent = set(ids(outbox, "outbox"))
        return bool(sent) and sent <= set(ids(db, "reports"))

    wait_for(everything_stored, 60, "every report of the outbox to be in the restarted center")
    up.kill(signal.SIGINT)
    up.p.wait(30)
    stored = ids(db, "reports")
    assert len(stored) == len(set(stored)), "a report was stored twice"
    # Reports fusion made while everything shut down may still be pending: they stay in the
    # outbox for the next run. Every report the center acknowledged is stored.
    assert set(ids(outbox, "outbox", "WHERE delivered IS NOT NULL")) <= set(stored)


def test_demo_reports_the_synthetic_sites_people_openings_and_hazards(tmp_path: Path) -> None:
    # Half speed: the services keep up with every scan even on a loaded machine, so this
    # checks what the pipeline concludes, not the machine's speed (bench/pipeline.py does).
    res = subprocess.run([*SARBOT, "demo", "--json", "--speed", "0.5", "--state-dir", str(tmp_path)],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout)
    assert out["ok"] and all(c["found"] for c in out["people_check"])
    from services.sim.render import Simulator
    from services.sim.scene import load_scene

    truth = Simulator(load_scene("default")).ground_truth()
    for door in truth.doors:  # open, too narrow, closed: each arrives with its state
        near = [o for o in out["openings"] if o.get("position")
                and math.dist(o["position"][:2], door.position_site[:2]) <= 0.6]
        assert any(o["state"] == door.state for o in near), (door, out["openings"])
        if door.clear_width > 0:
            assert any(abs(o["width"] - door.clear_width) <= 0.1 for o in near), (door, near)
    assert any(h["label"] in ("collapsed_ceiling", "low_clearance") for h in out["hazards"])
    assert np.isfinite([v["position"][0] for v in out["victims"]]).all()
    pipe = out["pipeline"]  # the real-time figures, measured while the site played
    assert pipe["fused_messages"] > 0 and 0.0 <= pipe["camera_share"] <= 1.0
    assert pipe["latency_objects_ms"]["p50"] > 0
    assert set(pipe["services"]) == {"lidar", "vision", "fusion", "uplink", "center"}
    assert all(s["cpu_percent"] is not None and s["peak_rss_mib"] > 0 for s in pipe["services"].values())
