"""``sarbot demo``: the main job, everything on this machine.

Starts a server side (router, center) and a robot side (router, lidar, vision, fusion,
uplink, and a replay of the synthetic disaster site standing in for the drivers), each
service its own OS process talking only through zenoh; shows progress while the site is
replayed; then prints what the control center knows and checks it against the scene's
ground truth. Exits 0 only if the center got every person of the scene. ``--json`` adds a
``pipeline`` block: the real-time figures of :mod:`services.launcher.probe`, measured from
the first fused scan to the end of the replay.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from common import keys
from common.config import NodeSettings
from common.messages import DEFAULT_ROBOT_ID
from common.net import free_port
from common.node import get, open_session
from services.launcher.cli import UpSettings, endpoint, plan
from services.launcher.probe import PipelineProbe
from services.launcher.supervisor import Supervisor

#: A victim within this distance (m, site frame) of a person of the scene counts as found.
FOUND_WITHIN_M = 1.5
DEFAULT_SCENE = "deploy/scenes/default.yaml"



def query(session: zenoh.Session, selector: str, timeout: float = 5.0) -> dict[str, Any] | None:
    for reply in get(session, selector, timeout=timeout):
        if reply.key is not None and "json" in reply.encoding:
            data: dict[str, Any] = json.loads(reply.payload)
            return data
    return None


def bar(done: float, total: float, width: int = 30) -> str:
    share = 0.0 if total <= 0 else min(1.0, max(0.0, done / total))
    filled = int(share * width)
    return "[" + "#" * filled + "." * (width - filled) + f"] {share * 100:5.1f}%"


def _fmt_pos(p: Any) -> str:
    return "-" if not p else "(" + ", ".join(f"{v:6.2f}" for v in p[:2]) + ")"


def table(title: str, items: list[dict[str, Any]], cols: list[tuple[str, str]]) -> str:
    """A plain-text table: ``cols`` are (header, field) pairs."""
    rows = [[h for h, _ in cols]]
    for it in items:
        row = []
        for _, f in cols:
            v = it.get(f)
            if f == "position":
                row.append(_fmt_pos(v))
            elif isinstance(v, float):
                row.append(f"{v:.2f}")
            elif isinstance(v, list):
                row.append(",".join(map(str, v)))
            else:
                row.append("-" if v is None else str(v))
        rows.append(row)
    widths = [max(len(r[i]) for r in rows) for i in range(len(cols))]
    lines = [f"{title} ({len(items)})"]
    lines += ["  " + "  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    return "\n".join(lines)


VIEWS: dict[str, list[tuple[str, str]]] = {
    "victims": [("id", "id"), ("label", "label"), ("position", "position"),
                ("confidence", "confidence"), ("sightings", "sightings"), ("robots", "robots")],
    "obstacles": [("id", "id"), ("label", "label"), ("position", "position"),
                  ("confidence", "confidence"), ("sightings", "sightings")],
    "openings": [("id", "id"), ("label", "label"), ("position", "position"), ("state", "state"),
                 ("width m", "width"), ("passable", "passable")],
    "areas": [("id", "id"), ("position", "position"), ("description", "description")],
    "hazards": [("id", "id"), ("kind", "label"), ("position", "position"),
                ("description", "description")],
}


def check_people(truth: Any, victims: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """For each person of the scene: the nearest reported victim and whether it is close enough."""
    out = []
    for person in truth.people:
        px, py = person.position_site[:2]
        best = min((math.dist((px, py), v["position"][:2]) for v in victims if v.get("position")),
                   default=math.inf)
        out.append({"person": person.id, "pose": person.pose, "position": list(person.position_site),
                    "nearest_victim_m": None if math.isinf(best) else round(best, 2),
                    "found": best <= FOUND_WITHIN_M})
    return out


def keep_serving(sup: Supervisor, stop: threading.Event, url: str) -> None:
    """``--dashboard``: everything keeps running (the replay has ended) until Ctrl-C."""
    print(f"\nThe dashboard: {url}  (the server side keeps running; Ctrl-C stops it)", flush=True)
    while not stop.wait(0.5):
        sup.poll()
    sup.stop()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="sarbot demo", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", default=DEFAULT_SCENE, help="synthetic site scene (YAML)")
    p.add_argument("--variant", choices=["day", "night", "smoke"], help="override the scene's variant")
    p.add_argument("--speed", type=float, default=1.0, help="replay speed (1 = real time)")
    p.add_argument("--robot-id", default=DEFAULT_ROBOT_ID)
    p.add_argument("--state-dir", type=Path, help="keep databases and logs here (default: a temp dir)")
    p.add_argument("--timeout", type=float, default=110.0, help="give up after S seconds")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--dashboard", action="store_true",
                   help="keep the server side and the dashboard running after the replay (Ctrl-C ends)")
    p.add_argument("--dashboard-port", type=int, default=8080, help="the dashboard's port on 127.0.0.1")
    args = p.parse_args(argv)

    from services.sim.render import Simulator
    from services.sim.scene import SceneError, load_scene

    try:
        scene = load_scene(args.scene, args.variant)
        truth = Simulator(scene, args.robot_id).ground_truth()
    except SceneError as exc:
        print(f"sarbot demo: {exc}", file=sys.stderr)
        return 2
    state = args.state_dir or Path(tempfile.mkdtemp(prefix="sarbot-demo-"))
    state.mkdir(parents=True, exist_ok=True)
    source = f"sim:{args.scene}" + (f"?variant={args.variant}" if args.variant else "")
    settings = UpSettings.build({
        "robot_id": args.robot_id, "robot_port": free_port(), "server_port": free_port(),
        "state_dir": state, "source": source, "log_level": "INFO",
        "replay_args": ["--speed", str(args.speed), "--no-progress"],
        "dashboard": args.dashboard, "dashboard_port": args.dashboard_port,
    })
    log_path = state / "demo.log"
    log = log_path.open("w")
    sup = Supervisor(plan("all", settings, None), out=log, color=False)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    expected_s = truth.duration_s / max(args.speed, 1e-6) if args.speed > 0 else 5.0
    err = sys.stderr
    print(f"sarbot demo: scene {truth.scene} ({truth.duration_s:.0f} s, {len(truth.people)} people, "
          f"{len(truth.doors)} doors); logs in {log_path}", file=err, flush=True)
    t0 = time.monotonic()
    sup.start()
    session = open_session(NodeSettings.build({
        "connect": [endpoint(settings.router_host, settings.server_port)], "log_level": "ERROR"}), stop)
    result: dict[str, Any] = {}
    try:
        if session is None:
            return 130
        replay = sup.child("replay")
        probe = PipelineProbe(session, args.robot_id, {
            n: pid for n in (*settings.robot_services, *settings.server_services)
            if (pid := sup.pid(n)) is not None})
        measuring = False
        stats: dict[str, Any] | None = None
        last_change, last_count = time.monotonic(), -1
        while not stop.is_set():
            sup.poll()
            now = time.monotonic()
            if now - t0 > args.timeout:
                print("\nsarbot demo: timed out", file=err)
                break
            stats = query(session, keys.center("stats"), timeout=2.0) or stats
            stored = (stats or {}).get("center", {}).get("stored", 0)
            if stored != last_count:
                last_change, last_count = now, stored
            elapsed = now - t0
            if not measuring and replay.state == "running" and probe.fused_seen():
                probe.start()  # from the first fused scan to the end of the replay
                measuring = True
            elif measuring and replay.state != "running" and "pipeline" not in result:
                result["pipeline"] = probe.stop()
            if replay.state == "running":
                msg = f"replaying the site {bar(elapsed, expected_s + 8)}  reports at center: {stored}"
            else:
                msg = f"draining the pipeline ...               reports at center: {stored}"
            print("\r" + msg, end="", file=err, flush=True)
            if replay.state == "exited" and now - last_change > 4.0:
                break
            stop.wait(0.5)
        print(file=err)
        if measuring and "pipeline" not in result:
            result["pipeline"] = probe.stop()
        for name in VIEWS:
            data = query(session, keys.center(name) + "?limit=1000") or {"items": []}
            result[name] = data.get("items", [])
        result["people_check"] = check_people(truth, result["victims"])
        result["elapsed_s"] = round(time.monotonic() - t0, 1)
        result["replay_exit_code"] = replay.last_rc
    finally:
        if session is not None:
            session.close()
        if not args.dashboard or stop.is_set():
            sup.stop()
            log.close()
    found = all(c["found"] for c in result.get("people_check", [])) and bool(truth.people)
    result["ok"] = found
    if args.json:
        print(json.dumps(result, indent=2, default=str))
    else:
        print("\nWhat the control center knows:\n")
        for name, cols in VIEWS.items():
            print(table(name, result.get(name, []), cols) + "\n")
        print("Check against the scene's ground truth:")
        for c in result.get("people_check", []):
            mark = "found" if c["found"] else "MISSED"
            print(f"  {c['person']:<12} {c['pose']:<9} at {_fmt_pos(c['position'])}: {mark} "
                  f"(nearest victim {c['nearest_victim_m']} m)")
        print(f"\n{'OK' if found else 'FAILED'}: {sum(c['found'] for c in result.get('people_check', []))}"
              f" of {len(truth.people)} people reported, in {result.get('elapsed_s')} s")
    if args.dashboard and not stop.is_set():
        keep_serving(sup, stop, f"http://127.0.0.1:{args.dashboard_port}/")
        log.close()
    if not args.state_dir and found:
        shutil.rmtree(state, ignore_errors=True)
    return 0 if found else 1
