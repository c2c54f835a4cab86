"""Pairing detections with scans by stamp, and odometry interpolated to any stamp."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.messages import Clusters, Header, Odometry
from services.fusion.sync import FrameSync, OdometryBuffer
from tests.test_fusion_support import detections


def scan(stamp: float) -> Clusters:
    return Clusters(header=Header(stamp=stamp))


def sync() -> FrameSync[Clusters]:
    return FrameSync(slop=0.05, timeout=0.3)


def test_scan_waits_for_a_frame_at_or_after_its_stamp_then_takes_the_nearest() -> None:
    s = sync()
    assert s.add_scan(scan(10.00), now=0.0) == []
    assert s.add_detections(detections(9.97, [])) == []  # a closer frame may still come
    pairs = s.add_detections(detections(10.02, []))
    assert len(pairs) == 1 and pairs[0].reason == "matched"
    assert pairs[0].detections is not None and pairs[0].detections.header.stamp == pytest.approx(10.02)


def test_frame_first_then_scan_pairs_at_once() -> None:
    s = sync()
    s.add_detections(detections(5.01, []))
    pairs = s.add_scan(scan(5.0), now=0.0)
    assert [p.reason for p in pairs] == ["matched"]


def test_frame_beyond_the_slop_releases_the_scan_without_camera() -> None:
    s = sync()
    s.add_scan(scan(1.0), now=0.0)
    pairs = s.add_detections(detections(1.2, []))
    assert [(p.reason, p.detections) for p in pairs] == [("no_frame", None)]


def test_timeout_fuses_without_the_camera_and_keeps_order() -> None:
    s = sync()
    s.add_scan(scan(1.0), now=0.0)
    s.add_scan(scan(1.1), now=0.1)
    assert s.expire(0.25) == []
    first = s.expire(0.31)
    assert [(p.scan.header.stamp, p.reason) for p in first] == [(1.0, "timeout")]
    assert [p.scan.header.stamp for p in s.expire(0.41)] == [1.1]
    assert s.waiting() == 0


def test_replay_restart_clears_old_frames() -> None:
    s = sync()
    s.add_detections(detections(100.0, []))
    s.add_detections(detections(1.0, []))  # time went back by more than the buffer
    assert s.resets == 1
    pairs = s.add_scan(scan(100.0), now=0.0)
    assert pairs == []  # the old frame at 100 s is gone; this scan waits


def test_scans_wait_only_as_long_as_the_camera_lags_them() -> None:
    s = sync()
    for k in range(10):  # frames arrive 0.1 s after the scans of the same stamp
        t = 1.0 + 0.1 * k
        s.add_scan(scan(t), now=t)
        s.add_detections(detections(t, []), now=t + 0.1)
    wait, _ = s.wait_s(3.0)
    assert wait == pytest.approx(0.12)
    s.add_scan(scan(3.0), now=3.0)
    assert s.expire(3.1) == []
    assert [p.reason for p in s.expire(3.13)] == ["timeout"]


def test_a_camera_lagging_beyond_the_timeout_is_not_waited_for() -> None:
    s = sync()
    for k in range(10):  # a detector 1.2 s late: its frame would come after the 0.3 s timeout
        t = 1.0 + 0.1 * k
        s.add_scan(scan(t), now=t)
        s.add_detections(detections(t - 1.2, []), now=t)
    pairs = s.add_scan(scan(3.0), now=3.0)
    assert [p.reason for p in pairs][-1:] == ["camera_late"] and s.waiting() == 0


def test_a_silent_camera_is_not_waited_for() -> None:
    s = sync()
    s.add_scan(scan(1.0), now=0.0)
    assert s.expire(0.31)[0].reason == "timeout"  # no frame yet: the camera may be starting
    pairs = s.add_scan(scan(3.5), now=2.5)  # nothing for longer than the 2 s buffer
    assert [p.reason for p in pairs] == ["camera_silent"]


def odom(t: float, x: float, y: float = 0.0, yaw: float = 0.0) -> Odometry:
    return Odometry(header=Header(stamp=t, frame_id="site"), x=x, y=y, yaw=yaw)


def test_odometry_is_interpolated_with_the_yaw_wrapping() -> None:
    b = OdometryBuffer()
    b.add(odom(0.0, 0.0, yaw=math.radians(179)))
    b.add(odom(1.0, 1.0, yaw=math.radians(-179)))
    p = b.pose_at(0.5)
    assert p.status == "interpolated"
    assert p.matrix[0, 3] == pytest.approx(0.5)
    assert abs(math.remainder(p.yaw - math.pi, math.tau)) < 1e-9  # through 180°, not through 0°


def test_odometry_jump_is_counted_and_not_interpolated_across() -> None:
    b = OdometryBuffer(max_speed=3.0)
    b.add(odom(0.0, 0.0))
    assert b.add(odom(0.1, 0.1)) is False
    assert b.add(odom(0.2, 5.0)) is True  # 49 m/s: a relocalisation
    assert b.jumps == 1
    assert b.pose_at(0.14).matrix[0, 3] == pytest.approx(0.1)  # nearer sample, before the jump
    assert b.pose_at(0.17).matrix[0, 3] == pytest.approx(5.0)
    assert b.pose_at(0.05).matrix[0, 3] == pytest.approx(0.05)  # normal interpolation elsewhere


def test_odometry_hold_stale_none_and_reset() -> None:
    b = OdometryBuffer(horizon=10.0, max_gap=0.5)
    assert b.pose_at(1.0).status == "none"
    np.testing.assert_array_equal(b.pose_at(1.0).matrix, np.eye(4))
    b.add(odom(100.0, 2.0, 3.0, yaw=math.pi / 2))
    assert b.pose_at(100.3).status == "held"
    assert b.pose_at(101.0).status == "stale"
    b.add(odom(1.0, 0.0))  # time went back by more than the horizon: source restarted
    assert b.resets == 1 and len(b) == 1


def test_odometry_out_of_order_sample_is_inserted_in_place() -> None:
    b = OdometryBuffer()
    b.add(odom(0.0, 0.0))
    b.add(odom(0.2, 0.2))
    b.add(odom(0.1, 0.1))
    assert b.pose_at(0.15).matrix[0, 3] == pytest.approx(0.15)
