"""``sarbot replay`` as a real process through a real router: delivery, calibration, timing."""

from __future__ import annotations

import json
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh

from common import keys
from common.codec import decode
from common.config import NodeSettings
from common.messages import Calibration, Message
from common.node import Node, get
from common.playback.player import PlayOptions, replay
from services.replay.sources import open_recording
from tests.helpers import Proc, endpoint, python, wait_for

pytestmark = pytest.mark.slow


class Tap:
    """Every sample of a key expression: (arrival time, key, decoded message)."""

    def __init__(self, session: zenoh.Session, keyexpr: str) -> None:
        self.items: list[tuple[float, str, Message]] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(keyexpr, self._on)

    def _on(self, s: zenoh.Sample) -> None:
        msg = decode(s.payload.to_bytes())
        with self._lock:
            self.items.append((time.monotonic(), str(s.key_expr), msg))

    def count(self) -> int:
        with self._lock:
            return len(self.items)


def replay_cli(port: int, *args: str) -> list[str]:
    return python("services.replay.cli", *args, "--connect", endpoint(port), "--no-progress")


def summary_of(proc: Proc) -> dict[str, object]:
    return json.loads(next(ln for ln in proc.lines if ln.startswith("{")))


def test_kitti_object_replay_delivers_every_frame_and_serves_the_calibration(
        procs: Callable[..., Proc], router_port: int, session: zenoh.Session, data: Path) -> None:
    tap = Tap(session, "sar/r5/sensor/**")
    replay = procs(replay_cli(router_port, str(data / "kitti/object"), "--robot", "r5", "--speed", "0",
                              "--hold", "--json"))
    wait_for(lambda: tap.count() >= 16, 30, "16 messages of the KITTI replay")
    kinds = [(k, type(m).__name__) for _, k, m in tap.items]
    assert kinds == [("sar/r5/sensor/camera/front/image", "CompressedImage"),
                     ("sar/r5/sensor/lidar3d/top/points", "PointCloud")] * 8
    replies = get(session, keys.calib("r5"), Calibration, timeout=5)
    calib = next(r.value for r in replies if isinstance(r.value, Calibration))
    assert calib.header.robot_id == "r5" and calib.image_width == 1242  # frame 000009's
    assert calib.source.endswith("000009.txt")
    replay.kill(signal.SIGTERM)
    assert replay.p.wait(10) == 0, replay.output
    summary = summary_of(replay)
    assert summary["messages"] == 16 and summary["calibrations_served"] == 8


def test_bad_input_stops_the_replay_with_file_and_line(
        procs: Callable[..., Proc], router_port: int, session: zenoh.Session, data: Path) -> None:
    log = data / "laser2d/radish_intel/intel.clf.bz2"
    replay = procs(replay_cli(router_port, str(log), "--speed", "0"))
    assert replay.p.wait(30) == 1
    assert f"error: {log}:26: time jumps ahead" in replay.output and "--skip-bad" in replay.output
    skipping = procs(replay_cli(router_port, str(log), "--speed", "0", "--skip-bad", "--duration", "30",
                                "--json"))
    assert skipping.p.wait(30) == 0, skipping.output
    summary = summary_of(skipping)
    assert summary["skipped_count"] > 0 and summary["messages"] > 100  # type: ignore[operator]
    assert str(summary["skipped"][0]["where"]).endswith(":26")  # type: ignore[index]


def test_speed_2_halves_the_duration_and_keeps_the_order(
        procs: Callable[..., Proc], router_port: int, session: zenoh.Session, data: Path) -> None:
    log = str(data / "laser2d/radish_aces/aces.clf.bz2")

    def play(speed: str) -> tuple[float, list[tuple[str, float]]]:
        tap = Tap(session, "sar/r1/sensor/**")
        p = procs(python("services.replay", "--source", log, "--speed", speed, "--duration", "3",
                         "--connect", endpoint(router_port), "--no-progress"))
        assert p.p.wait(30) == 0, p.output
        time.sleep(0.3)
        got = list(tap.items)
        return got[-1][0] - got[0][0], [(k, m.header.stamp) for _, k, m in got]

    slow, order_slow = play("1")
    fast, order_fast = play("2")
    assert len(order_slow) > 25
    assert order_fast == order_slow  # same messages, same order
    assert 0.4 < fast / slow < 0.6, (fast, slow)


def test_library_entry_point_plays_a_source_through_a_node(
        router_port: int, session: zenoh.Session, data: Path) -> None:
    tap = Tap(session, "sar/r6/sensor/**")
    settings = NodeSettings.build({"connect": [endpoint(router_port)], "robot_id": "r6",
                                   "log_level": "WARNING"})
    with Node("replaylib", settings) as node:
        recording = open_recording(str(data / "kitti/object"), node.robot_id)
        summary = replay(recording, node, PlayOptions(speed=0))
        wait_for(lambda: tap.count() >= 16, 20, "the 16 messages")
    assert summary.messages == 16 and summary.keys["sar/r6/sensor/lidar3d/top/points"].messages == 8
