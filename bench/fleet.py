"""Fleet scale: N robots against one control center, all on this machine.

Each robot is what a robot runs between its perception and the server: its own router
(connected to the server's), its uplink (on-disk outbox, deliveries to ``sar/center/ingest``)
and a report stream standing in for its fusion service: ``Report``s stamped with the
current time, published at ``--rate`` per second on ``sar/<robot>/report/<kind>`` (the
demo's fusion emits a few per second; the default offers several times that). The server
is one router and one center. For N = 1, 2, 4, 8 the run reports the rate the center
stored, the latency from the report's sensor stamp to its commit (p50/p99, read from the
center's database), and the CPU each robot's three processes used.

Why not full perception per robot: on 2 cores a single robot's lidar + vision + fusion
already uses most of the machine (see ``sarbot demo``), so N of them would measure CPU
starvation, not the fleet path.

    python bench/fleet.py [--rate 50] [--seconds 8] [--sizes 1,2,4,8]
"""

from __future__ import annotations

import argparse
import json
import os
import sqlite3
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from common import keys
from common.config import NodeSettings
from common.messages import REPORT_KINDS, Header, Report
from common.net import free_port
from common.node import Node

REPO = Path(__file__).resolve().parent.parent
TICK = os.sysconf("SC_CLK_TCK")



def ep(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process (s), from /proc."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / TICK


def role_source(robot: str, port: int, rate: float, seconds: float) -> None:
    """A robot's report stream: ``rate`` reports/s for ``seconds``, stamped now."""
    settings = NodeSettings.build({"robot_id": robot, "connect": [ep(port)], "log_level": "WARNING"})
    rng = np.random.default_rng(abs(hash(robot)) % 2**32)
    with Node("source", settings) as node:
        pubs = {k: node.publisher(keys.report(robot, k), Report, qos="events", history=1000)
                for k in REPORT_KINDS}
        node.wait(1.0)  # let the uplink's subscription reach this router
        period, t_next, n = 1.0 / rate, time.monotonic(), int(rate * seconds)
        for i in range(n):
            kind = REPORT_KINDS[i % len(REPORT_KINDS)]
            x, y = rng.uniform(0, 200, 2)
            pubs[kind].put(Report(
                header=Header(stamp=time.time(), seq=i, robot_id=robot, frame_id="site"),
                report_id=f"{robot}-{uuid.uuid4().hex}", kind=kind, label=kind,
                confidence=0.9, position_site=(float(x), float(y), 0.0)))
            t_next += period
            if node.wait(max(0.0, t_next - time.monotonic())):
                break
        print(json.dumps({"published": n}), flush=True)
        node.wait(2.0)


def start(args: list[str], log: Path) -> subprocess.Popen[bytes]:
    with log.open("ab") as f:
        return subprocess.Popen([sys.executable, *args], cwd=REPO, stdout=f, stderr=subprocess.STDOUT,
                                start_new_session=True)


def stored(db: Path, robots: list[str]) -> np.ndarray:
    """(stamp, received) of every stored report of ``robots``."""
    with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5) as conn:
        marks = ",".join("?" * len(robots))
        rows = conn.execute(f"SELECT stamp, received FROM reports WHERE robot IN ({marks})",
                            robots).fetchall()
    return np.array(rows, dtype=float).reshape(-1, 2)


def run_fleet(n: int, server_port: int, db: Path, work: Path, rate: float, seconds: float
              ) -> dict[str, Any]:
    robots = [f"n{n}r{i}" for i in range(n)]
    procs: dict[str, list[subprocess.Popen[bytes]]] = {r: [] for r in robots}
    log = work / f"fleet-{n}.log"
    try:
        for r in robots:
            port = free_port()
            procs[r].append(start(["-m", "services.router", "--listen", ep(port), "--connect",
                                   ep(server_port), "--robot-id", r, "--log-level", "WARNING"], log))
            procs[r].append(start(["-m", "services.uplink", "--connect", ep(port), "--robot-id", r,
                                   "--outbox-path", str(work / f"outbox-{r}.sqlite"),
                                   "--log-level", "WARNING"], log))
            procs[r].append(start([__file__, "--role", "source", "--robot", r, "--port", str(port),
                                   "--rate", str(rate), "--seconds", str(seconds)], log))
        expected = n * int(rate * seconds)
        deadline = time.monotonic() + seconds + 90

        def robot_cpu() -> float:
            return sum(cpu_seconds(p.pid) for plist in procs.values() for p in plist)

        # CPU is counted from the first stored report on, so start-up (imports) is left out.
        while time.monotonic() < deadline and len(stored(db, robots)) == 0:
            time.sleep(0.1)
        c0, t0 = robot_cpu(), time.monotonic()
        while time.monotonic() < deadline and len(stored(db, robots)) < expected:
            time.sleep(0.25)
        cpu_s, wall = robot_cpu() - c0, time.monotonic() - t0
    finally:
        for plist in procs.values():
            for p in plist:
                p.terminate()
        for plist in procs.values():
            for p in plist:
                try:
                    p.wait(5)
                except subprocess.TimeoutExpired:
                    p.kill()
    rows = stored(db, robots)
    latency_ms = (rows[:, 1] - rows[:, 0]) * 1e3
    span = float(rows[:, 1].max() - rows[:, 1].min()) if len(rows) > 1 else float("nan")
    return {
        "robots": n,
        "offered_per_s": n * rate,
        "expected": expected,
        "stored": int(len(rows)),
        "reports_per_s": len(rows) / span if span > 0 else float("nan"),
        "latency_p50_ms": float(np.percentile(latency_ms, 50)) if len(rows) else None,
        "latency_p99_ms": float(np.percentile(latency_ms, 99)) if len(rows) else None,
        "cpu_per_robot_pct": 100 * cpu_s / n / wall,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rate", type=float, default=50.0, help="reports/s each robot offers")
    p.add_argument("--seconds", type=float, default=8.0, help="how long each robot publishes")
    p.add_argument("--sizes", default="1,2,4,8", help="fleet sizes to run")
    p.add_argument("--role")
    p.add_argument("--robot")
    p.add_argument("--port", type=int)
    a = p.parse_args()
    if a.role == "source":
        return role_source(a.robot, a.port, a.rate, a.seconds)

    work = Path(tempfile.mkdtemp(prefix="sarbot-fleet-"))
    db = work / "center.sqlite"
    server_port = free_port()
    log = work / "server.log"
    server = [start(["-m", "services.router", "--listen", ep(server_port), "--scope", "center",
                     "--log-level", "WARNING"], log)]
    server.append(start(["-m", "services.center", "--connect", ep(server_port), "--db-path", str(db),
                         "--log-level", "WARNING"], log))
    results = []
    try:
        deadline = time.monotonic() + 30
        while not db.exists() and time.monotonic() < deadline:
            time.sleep(0.2)
        for n in (int(s) for s in a.sizes.split(",")):
            c0 = sum(cpu_seconds(pr.pid) for pr in server)
            t0 = time.monotonic()
            res = run_fleet(n, server_port, db, work, a.rate, a.seconds)
            res["server_cpu_pct"] = 100 * (sum(cpu_seconds(pr.pid) for pr in server) - c0) / (
                time.monotonic() - t0)
            results.append(res)
            print(f"N={n}: {res['stored']}/{res['expected']} stored, "
                  f"{res['reports_per_s']:.0f}/s, p50 {res['latency_p50_ms']:.1f} ms", file=sys.stderr)
    finally:
        for pr in server:
            pr.terminate()
            pr.wait(10)
    print(json.dumps({"benchmark": "fleet", "machine": f"{os.cpu_count()} cores",
                      "rate_per_robot": a.rate, "seconds": a.seconds, "results": results,
                      "logs": str(work)}, indent=2))


if __name__ == "__main__":
    main()
