"""The four driver services as real processes through a real router."""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh

from common import keys
from common.codec import decode
from common.messages import Calibration, CompressedImage, LaserScan, Message, Odometry, PointCloud
from common.node import get
from tests.helpers import Proc, endpoint, python, wait_for

pytestmark = pytest.mark.slow


def test_drivers_publish_their_streams_and_the_configured_calibration(
        procs: Callable[..., Proc], router_port: int, session: zenoh.Session, data: Path) -> None:
    got: dict[str, list[Message]] = {}
    lock = threading.Lock()

    def on(s: zenoh.Sample) -> None:
        with lock:
            got.setdefault(str(s.key_expr), []).append(decode(s.payload.to_bytes()))

    session.declare_subscriber("sar/r2/sensor/**", on)
    common = ["--robot-id", "r2", "--connect", endpoint(router_port)]
    drivers = [
        procs(python("services.camera", "--source", str(data / "kitti/object"), "--loop",
                     "--calib", str(data / "kitti/object/calib/000001.txt"), *common)),
        procs(python("services.lidar3d", "--source", str(data / "kitti/object"), "--loop", *common)),
        procs(python("services.lidar2d", "--source", str(data / "laser2d/radish_aces/aces.clf.bz2"),
                     *common)),
        procs(python("services.odom", "--source", "none", "--rate-hz", "20", *common)),
    ]
    expect = {keys.camera_image("r2"): CompressedImage, keys.lidar3d_points("r2"): PointCloud,
              keys.lidar2d_scan("r2"): LaserScan, keys.odom("r2"): Odometry}

    def all_streams() -> bool:
        with lock:
            return all(len(got.get(k, [])) >= 3 for k in expect)

    wait_for(all_streams, 40, "three messages on each driver's key")
    with lock:
        for key, kind in expect.items():
            assert all(isinstance(m, kind) and m.header.robot_id == "r2" for m in got[key])
            stamps = [m.header.stamp for m in got[key]]
            assert stamps == sorted(stamps)
    replies = get(session, keys.calib("r2"), Calibration, timeout=5)
    calib = [r.value for r in replies if isinstance(r.value, Calibration)]
    assert len(calib) == 1 and calib[0].source.endswith("000001.txt")  # only the camera was given one
    for d in drivers:
        d.kill(signal.SIGTERM)
    for d in drivers:
        assert d.p.wait(5) == 0, d.output


def test_a_driver_with_a_bad_source_exits_with_a_clear_error(procs: Callable[..., Proc],
                                                             tmp_path: Path) -> None:
    p = procs(python("services.lidar3d", "--source", str(tmp_path / "nowhere")))
    assert p.p.wait(20) == 2
    assert "no such LiDAR source" in p.output
