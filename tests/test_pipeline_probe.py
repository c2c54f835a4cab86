"""The real-time probe behind bench/pipeline.py and `sarbot demo --json`'s pipeline block."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest
import zenoh

from common import keys
from common.codec import encode
from common.data import data_root
from common.messages import DEFAULT_ROBOT_ID, FusedObjects, Header, PointCloud
from common.node import local_config
from services.launcher.probe import PipelineProbe, cpu_seconds, peak_rss_mib
from tests.helpers import require, wait_for

R = DEFAULT_ROBOT_ID


def test_proc_figures_of_this_process_and_of_a_gone_one() -> None:
    busy = time.process_time() + 0.05
    while time.process_time() < busy:
        pass
    cpu = cpu_seconds(os.getpid())
    rss = peak_rss_mib(os.getpid())
    assert cpu is not None and cpu >= 0.05
    assert rss is not None and rss > 1.0
    assert cpu_seconds(2**22 + 12345) is None and peak_rss_mib(2**22 + 12345) is None


def test_latency_camera_share_and_unpaired_messages_are_measured() -> None:
    with zenoh.open(local_config()) as session:
        probe = PipelineProbe(session, R, {})
        probe.start()
        for k in range(4):
            stamp = 100.0 + k
            cloud = PointCloud(header=Header(stamp=stamp, robot_id=R),
                               points=np.zeros((10 + k, 4), np.float32))
            if k < 3:  # the last FusedObjects has no scan the probe saw
                session.put(keys.LIDAR3D_POINTS.key(robot=R, lidar="top"), encode(cloud))
                wait_for(lambda s=stamp: probe.points_of(s) is not None, 5.0, "the scan")
            time.sleep(0.02)
            fused = FusedObjects(header=Header(stamp=stamp, robot_id=R),
                                 camera_state="no_frame" if k == 0 else "ok")
            session.put(keys.fused_objects(R), encode(fused))
        wait_for(lambda: probe.fused_seen() == 4, 5.0, "the fused messages")
        assert probe.points_of(101.0) == 11
        result = probe.stop()
    assert result["fused_messages"] == 4 and result["unpaired_fused"] == 1
    assert result["camera_share"] == pytest.approx(0.75)
    lat = result["latency_objects_ms"]
    assert lat["p50"] is not None and 15.0 <= lat["p50"] < 2000.0
    assert result["cpus"] == os.cpu_count() and len(result["loadavg"]) == 3


def test_live_scores_name_the_frame_by_its_point_count() -> None:
    from common.datasets.kitti import iter_object_frames
    from evaluation.fusion import Criteria, live_scores, overall

    root = require(data_root() / "kitti" / "object")
    frame = next(f for f in iter_object_frames(root) if f.label_path is not None)
    n = len(frame.points())
    empty = FusedObjects(header=Header(stamp=1.0))
    live = live_scores(root, [(n, empty, []), (n, empty, []), (n + 10**7, empty, [])], Criteria())
    scores = overall(live.messages)
    assert scores.n > 0 and scores.hits == 0  # one frame scored twice (nothing found), the other unknown
    assert live.frames_scored == 1
    assert live.frames["overall"]["n"] == pytest.approx(scores.n / 2)  # each frame weighs once
    assert live.frames["overall"]["accuracy"] == 0.0
