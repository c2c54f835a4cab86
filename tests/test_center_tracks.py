"""The center's robot tracks: the latest pose and a path thinned by distance."""

from __future__ import annotations

import math

from common.messages import Header, Odometry
from services.center.tracks import Tracks


def odom(x: float, y: float, yaw: float = 0.0, stamp: float = 1.0) -> Odometry:
    return Odometry(header=Header(stamp=stamp, robot_id="r1"), x=x, y=y, yaw=yaw)


def test_path_keeps_a_point_every_step_and_the_latest_pose() -> None:
    tracks = Tracks(step_m=0.5, max_points=100)
    grew = [tracks.add("r1", odom(0.1 * i, 0.0, yaw=0.01 * i, stamp=i), now=1000.0 + i)
            for i in range(21)]  # 2 m in 0.1 m steps
    assert grew.count(True) == 5  # the first pose, then every 0.5 m
    (t,) = tracks.snapshot()
    assert t["robot"] == "r1" and t["pose"] == [2.0, 0.0, 0.2] and t["stamp"] == 20
    assert [p[0] for p in t["path"]] == [0.0, 0.5, 1.0, 1.5, 2.0]
    assert math.isclose(t["length_m"], 2.0)


def test_oldest_points_go_first_and_robots_are_apart() -> None:
    tracks = Tracks(step_m=1.0, max_points=3)
    for i in range(5):
        tracks.add("r1", odom(float(i), 0.0), now=0.0)
    tracks.add("r2", odom(9.0, 9.0), now=0.0)
    assert [p[0] for p in tracks.snapshot("r1")[0]["path"]] == [2.0, 3.0, 4.0]
    assert [t["robot"] for t in tracks.snapshot()] == ["r1", "r2"]
    assert tracks.snapshot("r3") == []

