"""The per-frame pipeline of the service (no zenoh): camera + LiDAR floor on KITTI."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from common.datasets.kitti import iter_object_frames, plane_in_velo
from common.messages import Clusters, CompressedImage, Header, Plane, PointCloud
from services.vision.detector import Detector
from services.vision.frames import ImageError
from services.vision.overlay import overlay
from services.vision.params import VisionParams
from services.vision.pipeline import Vision
from tests.helpers import installed_model


@pytest.fixture
def vision() -> Vision:
    path = installed_model()
    params = VisionParams(threads=1)
    return Vision(params, Detector(path, params.detector_config()))


def image_msg(img: np.ndarray, stamp: float) -> CompressedImage:
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return CompressedImage(header=Header(stamp=stamp, frame_id="camera"), width=img.shape[1],
                           height=img.shape[0], data=buf.tobytes())


def test_camera_and_lidar_floor_and_dark_fallback(vision: Vision, data: Path) -> None:
    frame = next(iter_object_frames(data / "kitti" / "object"))
    calib = frame.calibration()
    road = frame.plane()
    assert road is not None
    plane = plane_in_velo(road, calib.T_cam_lidar3d)
    vision.calibration = calib
    vision.set_points(PointCloud(header=Header(stamp=5.0, frame_id="velo"), points=frame.points()))
    vision.set_ground(Clusters(header=Header(stamp=5.0, frame_id="velo"),
                               ground=Plane(normal=tuple(plane[:3]), d=float(plane[3]))))
    img = frame.image()

    day = vision.process(image_msg(img, 5.0), seq=0)
    assert day.floor is not None and day.floor.source == "image+lidar"
    assert any(d.role == "victim" for d in day.detections.detections)
    assert not day.detections.quality.degraded

    night = vision.process(image_msg((img * 0.06).astype(np.uint8), 5.1), seq=1)
    assert night.detections.quality.reason == "dark"
    assert night.floor is not None and night.floor.source == "lidar"
    assert night.floor.accessible  # the LiDAR still sees the open road

    stale = vision.process(image_msg(img, 9.0), seq=2)  # the scan is 4 s old: image only
    assert stale.floor is not None and stale.floor.source == "image"

    drawn = overlay(day.frame, day.detections, day.floor_details)
    assert drawn.shape == img.shape and (drawn != img).any()

    with pytest.raises(ImageError):
        vision.process(CompressedImage(header=Header(stamp=1.0), width=1, height=1,
                                       data=b"\x00\x01"), seq=3)
