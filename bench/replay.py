"""Replay throughput: KITTI object frames (JPEG image + point cloud) as fast as possible.

The replay (the library entry point, ``--speed 0 --loop``) publishes through a real router to
a subscriber process that decodes and validates every message (typed subscriptions, policy
``all``); a frame counts when both its image and its cloud arrived. Figures are measured at
the subscriber, first to last arrival, medians over the rounds. In the same run:

- ``cached``: what ``sarbot replay`` does, each PNG decoded and JPEG-encoded once, the JPEG
  bytes kept (:class:`JpegCache`), clouds read from the ``.bin`` files every time;
- ``naive`` (baseline): decode the PNG and encode the JPEG again for every frame;
- ``raw_zenoh`` (reference): the same payloads, pre-encoded, put with plain zenoh.

    python bench/replay.py [--frames 400] [--rounds 3]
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

import zenoh

from common import keys
from common.config import NodeSettings
from common.data import data_root
from common.datasets.images import JpegCache
from common.messages import Calibration, CompressedImage, Message, PointCloud
from common.net import free_port
from common.node import Node, open_session
from common.playback.player import NodeSink, PlayOptions, play
from services.replay.sources import Names, kitti_object_recording

REPO = Path(__file__).resolve().parent.parent

ROBOT = "bench"
IMAGE_KEY = keys.camera_image(ROBOT, "front")
POINTS_KEY = keys.lidar3d_points(ROBOT, "top")


def settings(port: int) -> NodeSettings:
    return NodeSettings.build({"connect": [f"tcp/127.0.0.1:{port}"], "robot_id": ROBOT,
                               "log_level": "WARNING"})


# --- subscriber process ---------------------------------------------------------------------


def role_sub(port: int, frames: int) -> None:
    lock = threading.Lock()
    got = {IMAGE_KEY: 0, POINTS_KEY: 0}
    nbytes = [0]
    times: list[float] = []
    done = threading.Event()

    def arrived(key: str, n: int) -> None:
        with lock:
            got[key] += 1
            nbytes[0] += n
            times.append(time.perf_counter())
            if min(got.values()) >= frames:
                done.set()

    with Node("benchsub", settings(port)) as node:
        @node.subscribe(IMAGE_KEY, policy="all")
        def on_image(msg: CompressedImage) -> None:
            arrived(IMAGE_KEY, len(msg.data))

        @node.subscribe(POINTS_KEY, policy="all")
        def on_points(msg: PointCloud) -> None:
            arrived(POINTS_KEY, msg.points.nbytes)

        print("ready", flush=True)
        done.wait(120)
    elapsed = times[-1] - times[0] if len(times) > 1 else float("nan")
    complete = min(got.values())
    print(json.dumps({"frames": complete, "elapsed_s": elapsed, "frames_per_s": (complete - 1) / elapsed,
                      "mb_per_s": nbytes[0] / elapsed / 1e6}), flush=True)


# --- publishers -----------------------------------------------------------------------------


class CountingSink(NodeSink):
    """Stops the play after ``frames`` frames (image + cloud) were published."""

    def __init__(self, node: Node, frames: int) -> None:
        super().__init__(node)
        self.left = 2 * frames

    def publish(self, key: str, kind: type[Message], payload: bytes, qos: keys.QoS) -> None:
        super().publish(key, kind, payload, qos)
        self.left -= 1


def publish_replay(port: int, frames: int, cache: JpegCache) -> None:
    recording = kitti_object_recording(data_root() / "kitti" / "object", ROBOT, Names(), cache)
    with Node("benchpub", settings(port)) as node:
        sink = CountingSink(node, frames)
        time.sleep(0.3)  # let the subscriber's interest reach the publisher's router
        play(recording, sink, PlayOptions(speed=0, loop=True),
             lambda s: sink.left <= 0 or node.wait(s))
        time.sleep(0.5)


def publish_raw(port: int, frames: int, payloads: list[tuple[str, bytes]]) -> None:
    session = open_session(settings(port))
    assert session is not None
    with session:
        pubs = {k: session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK)
                for k in (IMAGE_KEY, POINTS_KEY)}
        time.sleep(0.3)
        for i in range(2 * frames):
            key, payload = payloads[i % len(payloads)]
            pubs[key].put(payload)
        time.sleep(0.5)


def pre_encoded(cache: JpegCache) -> list[tuple[str, bytes]]:
    """The payloads a replay publishes for one pass, in order (for the raw reference)."""
    keep = Keep()
    recording = kitti_object_recording(data_root() / "kitti" / "object", ROBOT, Names(), cache)
    play(recording, keep, PlayOptions(speed=0), lambda s: False)
    return keep.payloads


class Keep:
    """A sink that keeps the payloads."""

    def __init__(self) -> None:
        self.payloads: list[tuple[str, bytes]] = []

    def publish(self, key: str, kind: type[Message], payload: bytes, qos: keys.QoS) -> None:
        self.payloads.append((key, payload))

    def calibration(self, key: str, calib: Calibration) -> None:
        pass


# --- orchestration --------------------------------------------------------------------------


def measure(port: int, frames: int, publish: Any) -> dict[str, float]:
    sub = subprocess.Popen([sys.executable, __file__, "--role", "sub", "--port", str(port),
                            "--frames", str(frames)], cwd=REPO, stdout=subprocess.PIPE, text=True)
    assert sub.stdout is not None
    if "ready" not in sub.stdout.readline():
        raise RuntimeError("subscriber failed to start")
    publish()
    out, _ = sub.communicate(timeout=150)
    result = json.loads([ln for ln in out.splitlines() if ln.startswith("{")][-1])
    if result["frames"] < frames:
        raise RuntimeError(f"only {result['frames']} of {frames} frames arrived")
    return result



def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--frames", type=int, default=400, help="frames per measurement")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--role")
    p.add_argument("--port", type=int, default=0)
    a = p.parse_args()
    if a.role == "sub":
        return role_sub(a.port, a.frames)

    cache = JpegCache(90)
    t0 = time.perf_counter()
    payloads = pre_encoded(cache)  # fills the cache: the JPEGs are encoded once
    warm_s = time.perf_counter() - t0
    port = free_port()
    router = subprocess.Popen([sys.executable, "-m", "services.router", "--listen",
                               f"tcp/127.0.0.1:{port}", "--log-level", "WARNING"], cwd=REPO)
    runs: dict[str, list[dict[str, float]]] = {"cached": [], "naive": [], "raw_zenoh": []}
    naive_frames = max(a.frames // 8, 40)  # the baseline is slow: fewer frames keep the run short
    try:
        time.sleep(1.0)
        for r in range(a.rounds):
            runs["cached"].append(measure(port, a.frames, lambda: publish_replay(port, a.frames, cache)))
            runs["naive"].append(measure(port, naive_frames, lambda: publish_replay(
                port, naive_frames, JpegCache(90, max_bytes=0))))
            runs["raw_zenoh"].append(measure(port, a.frames, lambda: publish_raw(port, a.frames, payloads)))
            print(f"round {r + 1}/{a.rounds} done", file=sys.stderr)
    finally:
        router.terminate()
        router.wait(10)
    med = {name: {k: statistics.median(r[k] for r in rs) for k in ("frames_per_s", "mb_per_s")}
           for name, rs in runs.items()}
    frame_bytes = sum(len(p) for _, p in payloads) / (len(payloads) / 2)
    print(json.dumps({
        "benchmark": "replay",
        "machine": f"{os.cpu_count()} cores",
        "data": "KITTI object, 8 frames looped (1242x375 JPEG q90 + ~120k-point cloud)",
        "frames": a.frames, "rounds": a.rounds,
        "frame_mb": round(frame_bytes / 1e6, 3),
        "jpeg_cache_fill_s": round(warm_s, 3),
        "frames_per_s": round(med["cached"]["frames_per_s"], 1),
        "mb_per_s": round(med["cached"]["mb_per_s"], 1),
        "baseline_naive_reencode": {k: round(v, 1) for k, v in med["naive"].items()},
        "reference_raw_zenoh": {k: round(v, 1) for k, v in med["raw_zenoh"].items()},
        "speedup_vs_naive": round(med["cached"]["frames_per_s"] / med["naive"]["frames_per_s"], 2),
        "target": {"frames_per_s": ">= 50"},
    }, indent=2))


if __name__ == "__main__":
    main()
