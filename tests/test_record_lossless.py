"""Requirement: every message published during a recording is in the file, and true losses
(upstream of the recorder) are counted from the headers' sequence numbers, per key: file +
counted losses == published, exactly, on every key; the recorder drops nothing itself.
Known sequences on every sensor kind at their real rates and sizes (camera 10 Hz JPEG, 3D
LiDAR 10 Hz 120k points, 2D LiDAR 40 Hz, odometry 50 Hz), published as the drivers do
(their topics' QoS), through a real router into a real ``sarbot record --foxglove``; then the file,
and its Foxglove copy, are counted key by key."""

from __future__ import annotations

import json
import signal
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from mcap.reader import make_reader

from common import keys
from common.config import NodeSettings
from common.datasets.mcapio import iter_recording, mcap_files
from common.messages import CompressedImage, Header, LaserScan, Message, Odometry, PointCloud
from common.node import Node
from tests.helpers import Proc, endpoint, python, wait_for

ROBOT = "r9"
SECONDS = 4.0


def streams() -> dict[str, tuple[float, Any]]:
    """key → (rate Hz, make(seq) → message) for every sensor kind, at real sizes."""
    rng = np.random.default_rng(0)
    ok, jpg = cv2.imencode(".jpg", rng.integers(0, 255, (480, 640, 3), dtype=np.uint8),
                           [cv2.IMWRITE_JPEG_QUALITY, 80])
    assert ok
    jpeg = jpg.tobytes()
    cloud = rng.normal(size=(120_000, 4)).astype(np.float32)
    ranges = rng.uniform(0.2, 20, 1081).astype(np.float32)

    def h(seq: int, frame: str) -> Header:
        return Header(stamp=time.time(), frame_id=frame, seq=seq, robot_id=ROBOT)

    return {
        keys.camera_image(ROBOT): (10.0, lambda s: CompressedImage(header=h(s, "camera"), width=640,
                                                                   height=480, data=jpeg)),
        keys.lidar3d_points(ROBOT): (10.0, lambda s: PointCloud(header=h(s, "lidar3d"), points=cloud)),
        keys.lidar2d_scan(ROBOT): (40.0, lambda s: LaserScan(header=h(s, "lidar2d"), angle_min=-2.35,
                                                             angle_increment=0.00436, range_max=30.0,
                                                             ranges=ranges)),
        keys.odom(ROBOT): (50.0, lambda s: Odometry(header=h(s, "site"), x=0.01 * s, y=0.0)),
    }


def publish(node: Node, key: str, rate: float, make: Any, sent: Counter[str], stop: float) -> None:
    """Publish seq 0, 1, 2 ... at ``rate`` until ``stop`` (monotonic), as a driver does (its
    topic's QoS: dropped under congestion, the small streams one priority up). The first and
    the last go reliably, so that any true loss lies between two received seqs, where the
    recorder must count it."""
    msg0: Message = make(0)
    pub = node.publisher(key, type(msg0), qos=keys.SENSOR_QOS[type(msg0)])
    fence = node.publisher(key, type(msg0), qos="events")
    fence.put(msg0)
    sent[key] += 1
    period, seq, t = 1.0 / rate, 1, time.monotonic()
    while t < stop:
        pub.put(make(seq))
        sent[key] += 1
        seq += 1
        t += period
        time.sleep(max(0.0, t - time.monotonic()))
    fence.put(make(seq))
    sent[key] += 1


def test_every_published_message_is_recorded_and_losses_are_counted_per_key(
        procs: Any, router: Proc, router_port: int, tmp_path: Path) -> None:
    out = tmp_path / "rec.mcap"
    rec: Proc = procs(python("services.cli.main", "record", f"sar/{ROBOT}/sensor/**", "-o", str(out),
                             "--connect", endpoint(router_port), "--json", "--no-calib", "--wait", "20",
                             "--foxglove"))
    rec.wait_line("recording", timeout=30)
    settings = NodeSettings.build({"connect": [endpoint(router_port)], "log_level": "WARNING",
                                   "robot_id": ROBOT})
    sent: Counter[str] = Counter()
    with Node("publisher", settings) as node:
        probe = node.session.declare_publisher(f"sar/{ROBOT}/sensor/odom")
        wait_for(lambda: probe.matching_status.matching, 15, "the recorder's subscription")
        probe.undeclare()
        stop = time.monotonic() + SECONDS
        threads = [threading.Thread(target=publish, args=(node, key, rate, make, sent, stop))
                   for key, (rate, make) in streams().items()]
        for th in threads:
            th.start()
        for th in threads:
            th.join(SECONDS + 30)
        time.sleep(1.0)  # the last samples reach the recorder
    rec.kill(signal.SIGINT)
    rec.p.wait(30)
    summary = json.loads(next(line for line in reversed(rec.lines) if line.startswith("{")))
    stored = Counter(item.key for item in iter_recording(mcap_files(out)))  # type: ignore[union-attr]
    lost = {k: v["lost"] for k, v in summary["lost_by_key"].items()}
    for key, n in sent.items():  # what is not in the file is counted, on its key
        assert stored[key] + lost.get(key, 0) == n, (key, stored[key], lost.get(key, 0), n)
    assert summary["dropped"] == 0, "the recorder itself dropped nothing"
    assert summary["lost"] == sum(lost.values()) and not any(
        v["restarts"] for v in summary["lost_by_key"].values())
    print(f"published {dict(sent)}, stored {dict(stored)}, lost upstream {lost}")
    # odometry and 2D scans ride their own priority queue: the bulk streams never push them out
    assert not lost.get(keys.odom(ROBOT)) and not lost.get(keys.lidar2d_scan(ROBOT)), lost
    # --foxglove: the same messages with Foxglove's schemas beside the recording
    with (tmp_path / "rec.foxglove.mcap").open("rb") as f:
        summary_fg = make_reader(f).get_summary()
    assert summary_fg is not None and summary_fg.statistics is not None
    counts = summary_fg.statistics.channel_message_counts
    by_topic = {summary_fg.channels[c].topic: n for c, n in counts.items()}
    for key in (keys.camera_image(ROBOT), keys.lidar3d_points(ROBOT), keys.lidar2d_scan(ROBOT)):
        assert by_topic[key] == stored[key]
    assert by_topic["/tf"] == stored[keys.odom(ROBOT)]
