"""Typed layer vs raw zenoh-python, between OS processes through a real router.

Throughput: one publisher process → one subscriber process, congestion control BLOCK,
for 1 KiB and 2 MiB (a KITTI-sized point cloud) payloads. Round trip: ping-pong of 1 KiB.
The typed side pays for everything a service pays: encode, zenoh, the callback → worker
hand-off, decode and validation. The raw side copies the payload out of zenoh
(``to_bytes``), the least any Python consumer must do. Rounds alternate raw/typed and the
medians are reported, since this machine is noisy.

    python bench/transport.py [--rounds 3] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from common.codec import encode
from common.config import NodeSettings
from common.messages import Header, PointCloud
from common.net import free_port
from common.node import Node, open_session

REPO = Path(__file__).resolve().parent.parent

KEY = "sar/bench/sensor/lidar3d/top/points"
BACK = "sar/bench/bench/pong"
SIZES = {"1kib": 1024, "2mib": 2 * 1024 * 1024}


def cloud(nbytes: int, seq: int = 0) -> PointCloud:
    n = nbytes // 16
    pts = np.random.default_rng(seq).random((n, 4), dtype=np.float32)
    return PointCloud(header=Header(stamp=time.time(), seq=seq, robot_id="bench"), points=pts)


def settings(port: int) -> NodeSettings:
    return NodeSettings.build({"connect": [f"tcp/127.0.0.1:{port}"], "robot_id": "bench",
                               "log_level": "WARNING"})


def raw_session(port: int) -> zenoh.Session:
    s = open_session(settings(port))
    assert s is not None
    return s


# --- child roles ---------------------------------------------------------------------------


def role_sub(mode: str, port: int, count: int) -> None:
    done = threading.Event()
    times: list[float] = []

    def arrived() -> None:
        times.append(time.perf_counter())
        if len(times) >= count:
            done.set()

    if mode == "raw":
        with raw_session(port) as s:
            def on_raw(smp: zenoh.Sample) -> None:
                smp.payload.to_bytes()
                arrived()

            s.declare_subscriber(KEY, on_raw)
            print("ready", flush=True)
            done.wait(120)
    else:
        with Node("benchsub", settings(port)) as node:
            @node.subscribe(KEY, policy="all")
            def on(msg: PointCloud) -> None:
                arrived()

            print("ready", flush=True)
            done.wait(120)
    elapsed = times[-1] - times[0] if len(times) > 1 else float("nan")
    print(json.dumps({"received": len(times), "msg_per_s": (len(times) - 1) / elapsed}), flush=True)


def role_pub(mode: str, port: int, count: int, nbytes: int) -> None:
    msg = cloud(nbytes)
    if mode == "raw":
        payload = encode(msg)
        with raw_session(port) as s:
            pub = s.declare_publisher(KEY, congestion_control=zenoh.CongestionControl.BLOCK)
            time.sleep(0.3)
            for _ in range(count):
                pub.put(payload)
            time.sleep(0.5)
    else:
        with Node("benchpub", settings(port)) as node:
            tpub = node.publisher(KEY, PointCloud, qos="events")
            time.sleep(0.3)
            for _ in range(count):
                tpub.put(msg)
            time.sleep(0.5)


def role_pong(mode: str, port: int) -> None:
    if mode == "raw":
        with raw_session(port) as s:
            raw_pub = s.declare_publisher(BACK, congestion_control=zenoh.CongestionControl.BLOCK)
            s.declare_subscriber(KEY, lambda smp: raw_pub.put(smp.payload.to_bytes()))
            print("ready", flush=True)
            sys.stdin.read()
    else:
        with Node("benchpong", settings(port)) as node:
            pub = node.publisher(BACK, PointCloud, qos="events")

            @node.subscribe(KEY, policy="all", publish=pub)
            def on(msg: PointCloud) -> PointCloud:
                return msg

            print("ready", flush=True)
            def stop_on_eof() -> None:
                sys.stdin.read()
                node.stop()

            threading.Thread(target=stop_on_eof, daemon=True).start()
            node.run()


def role_ping(mode: str, port: int, count: int) -> None:
    got = threading.Event()
    rtts: list[float] = []
    msg = cloud(1024)
    if mode == "raw":
        payload = encode(msg)
        with raw_session(port) as s:
            def on_pong(smp: zenoh.Sample) -> None:
                smp.payload.to_bytes()
                got.set()

            s.declare_subscriber(BACK, on_pong)
            pub = s.declare_publisher(KEY, congestion_control=zenoh.CongestionControl.BLOCK)
            _ping_loop(lambda: pub.put(payload), got, rtts, count)
    else:
        with Node("benchping", settings(port)) as node:
            tpub = node.publisher(KEY, PointCloud, qos="events")

            @node.subscribe(BACK, policy="all")
            def on(reply: PointCloud) -> None:
                got.set()

            _ping_loop(lambda: tpub.put(msg), got, rtts, count)
    p50, p99 = np.percentile(rtts, [50, 99]) if rtts else (float("nan"), float("nan"))
    print(json.dumps({"n": len(rtts), "p50_ms": p50, "p99_ms": p99}), flush=True)


def _ping_loop(send: Any, got: threading.Event, rtts: list[float], count: int) -> None:
    # warm up until the path exists, then measure
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        got.clear()
        send()
        if got.wait(0.2):
            break
    for _ in range(count):
        got.clear()
        t0 = time.perf_counter()
        send()
        if got.wait(2.0):
            rtts.append((time.perf_counter() - t0) * 1e3)


# --- orchestration ----------------------------------------------------------------------------


def child(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, __file__, *args], cwd=REPO, stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)


def wait_ready(p: subprocess.Popen[str]) -> None:
    assert p.stdout is not None
    line = p.stdout.readline()
    if "ready" not in line:
        raise RuntimeError(f"child failed to start: {line!r}")


def last_json(p: subprocess.Popen[str], timeout: float = 180) -> dict[str, Any]:
    out, _ = p.communicate(timeout=timeout)
    lines = [ln for ln in out.splitlines() if ln.startswith("{")]
    return json.loads(lines[-1])


def throughput(mode: str, port: int, size: str, count: int) -> float:
    sub = child("--role", "sub", "--mode", mode, "--port", str(port), "--count", str(count))
    wait_ready(sub)
    pub = child("--role", "pub", "--mode", mode, "--port", str(port), "--count", str(count),
                "--size", str(SIZES[size]))
    result = last_json(sub)
    pub.wait(60)
    if result["received"] < count:
        raise RuntimeError(f"{mode} {size}: only {result['received']} of {count} arrived")
    return float(result["msg_per_s"])


def round_trip(mode: str, port: int, count: int) -> dict[str, float]:
    pong = child("--role", "pong", "--mode", mode, "--port", str(port))
    wait_ready(pong)
    ping = child("--role", "ping", "--mode", mode, "--port", str(port), "--count", str(count))
    result = last_json(ping)
    assert pong.stdin is not None
    pong.stdin.close()
    pong.wait(10)
    return result



def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--quick", action="store_true", help="fewer messages (smoke test)")
    p.add_argument("--role")
    p.add_argument("--mode", default="raw")
    p.add_argument("--port", type=int, default=0)
    p.add_argument("--count", type=int, default=0)
    p.add_argument("--size", type=int, default=1024)
    a = p.parse_args()
    if a.role == "sub":
        return role_sub(a.mode, a.port, a.count)
    if a.role == "pub":
        return role_pub(a.mode, a.port, a.count, a.size)
    if a.role == "pong":
        return role_pong(a.mode, a.port)
    if a.role == "ping":
        return role_ping(a.mode, a.port, a.count)

    counts = {"1kib": 5000 if a.quick else 50000, "2mib": 200 if a.quick else 2000}
    pings = 200 if a.quick else 2000
    port = free_port()
    router = subprocess.Popen([sys.executable, "-m", "services.router", "--listen",
                               f"tcp/127.0.0.1:{port}", "--log-level", "WARNING"], cwd=REPO)
    results: dict[str, dict[str, list[float]]] = {m: {} for m in ("raw", "typed")}
    try:
        time.sleep(1.0)
        for r in range(a.rounds):
            for mode in ("raw", "typed"):
                for size, count in counts.items():
                    results[mode].setdefault(f"msg_per_s_{size}", []).append(
                        throughput(mode, port, size, count))
                rt = round_trip(mode, port, pings)
                results[mode].setdefault("rtt_p50_ms", []).append(rt["p50_ms"])
                results[mode].setdefault("rtt_p99_ms", []).append(rt["p99_ms"])
            print(f"round {r + 1}/{a.rounds} done", file=sys.stderr)
    finally:
        router.terminate()
        router.wait(10)
    med = {m: {k: statistics.median(v) for k, v in d.items()} for m, d in results.items()}
    out = {
        "benchmark": "transport",
        "machine": f"{os.cpu_count()} cores",
        "rounds": a.rounds,
        "raw": med["raw"],
        "typed": med["typed"],
        "typed_vs_raw_throughput_2mib": med["typed"]["msg_per_s_2mib"] / med["raw"]["msg_per_s_2mib"],
        "typed_vs_raw_throughput_1kib": med["typed"]["msg_per_s_1kib"] / med["raw"]["msg_per_s_1kib"],
        "added_p50_ms": med["typed"]["rtt_p50_ms"] - med["raw"]["rtt_p50_ms"],
        "targets": {"typed_vs_raw_throughput_2mib": ">= 0.9", "added_p50_ms": "<= 0.2"},
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
