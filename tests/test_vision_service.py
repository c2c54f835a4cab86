"""The vision service as a real process behind a real router: frames in, facts out."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import zenoh

from common import keys
from common.codec import decode, encode, encoding_of
from common.datasets.kitti import iter_object_frames
from common.messages import (
    Clusters,
    CompressedImage,
    Detections,
    FloorAssessment,
    Header,
    ServiceStats,
)
from common.node import get, reply_with
from services.lidar.params import LidarParams
from services.lidar.pipeline import process, to_messages
from tests.helpers import endpoint, installed_model, python, wait_for

pytestmark = pytest.mark.slow


class Collect:
    """Decoded messages of one kind arriving on a key."""

    def __init__(self, session: zenoh.Session, key: str, kind: type) -> None:
        self.items: list = []
        self.kind = kind
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, s: zenoh.Sample) -> None:
        self.items.append(decode(s.payload.to_bytes(), self.kind))


def jpeg(path: Path) -> tuple[bytes, int, int]:
    img = cv2.imread(str(path))
    assert img is not None, path
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes(), img.shape[1], img.shape[0]


def put_image(session: zenoh.Session, data: bytes, w: int, h: int, stamp: float) -> None:
    msg = CompressedImage(header=Header(stamp=stamp, frame_id="camera"), width=w, height=h,
                          data=data)
    session.put(keys.camera_image("r1", "front"), encode(msg),
                encoding=zenoh.Encoding(encoding_of(CompressedImage)))


def test_service_publishes_detections_floor_and_overlay(
    procs, router_port: int, session: zenoh.Session, data: Path
) -> None:
    installed_model()
    frame = next(iter_object_frames(data / "kitti" / "object"))
    calib = frame.calibration()
    served = threading.Event()

    def on_calib(q: zenoh.Query) -> None:
        reply_with(q, keys.calib("r1"), calib)
        served.set()

    calib_q = session.declare_queryable(keys.calib("r1"), on_calib)
    dets = Collect(session, keys.detections("r1"), Detections)
    floors = Collect(session, keys.floor("r1"), FloorAssessment)
    overlays = Collect(session, keys.vision_debug("r1"), CompressedImage)
    svc = procs(python("services.vision", "--connect", endpoint(router_port),
                       "--debug-overlay", "--threads", "1"))
    svc.wait_line("started", timeout=60)
    kitti_jpeg, w, h = jpeg(frame.image_path)
    deadline = time.monotonic() + 60
    while not (dets.items and floors.items and overlays.items) and time.monotonic() < deadline:
        put_image(session, kitti_jpeg, w, h, 100.0)
        time.sleep(0.5)
    assert dets.items, svc.output
    got = dets.items[-1]
    assert (got.image_width, got.image_height) == (w, h)
    assert got.header.stamp == 100.0 and got.model.startswith("yolov3-tiny.onnx")
    assert got.crops == []  # no LiDAR clusters: no crops, and no waiting for them
    assert any(d.role == "victim" for d in got.detections)  # KITTI 000000's pedestrian
    assert not got.quality.degraded
    assert floors.items and floors.items[-1].header.stamp == 100.0
    overlay = cv2.imdecode(np.frombuffer(overlays.items[-1].data, np.uint8), cv2.IMREAD_COLOR)
    assert overlay is not None and overlay.shape[:2] == (h, w)
    wait_for(served.is_set, 10, "the service's calibration get")

    # bad frames: counted and dropped, the service keeps running and answering
    def bad_count() -> float:
        replies = get(session, keys.stats("r1", "vision"), ServiceStats, timeout=3)
        stats = [r.value for r in replies if isinstance(r.value, ServiceStats)]
        return stats[0].extra.get("bad_images", 0) if stats else 0

    bad_frames = [b"x", b"\xff\xd8garbage", kitti_jpeg[:50]]
    for k in range(40):
        put_image(session, bad_frames[k % 3], w, h, 101.0)
        time.sleep(0.1)
        if bad_count() >= 3:
            break
    assert bad_count() >= 3
    n = len(dets.items)
    put_image(session, kitti_jpeg, w, h, 102.0)
    wait_for(lambda: any(d.header.stamp == 102.0 for d in dets.items[n:]), 20,
             "detections after bad frames")
    assert svc.p.poll() is None

    # LiDAR-guided crops: the lidar service's Clusters of the frame's stamp guide them
    if "crops:" in got.model:
        lp = LidarParams()
        clusters, _ = to_messages(process(frame.points(), lp), Header(stamp=103.0, frame_id="velodyne"), lp)
        n = len(dets.items)
        for _ in range(20):
            session.put(keys.clusters("r1"), encode(clusters), encoding=zenoh.Encoding(encoding_of(Clusters)))
            put_image(session, kitti_jpeg, w, h, 103.0)
            time.sleep(0.5)
            if any(d.header.stamp == 103.0 and d.crops for d in dets.items[n:]):
                break
        crop = next(d for d in dets.items[n:] if d.header.stamp == 103.0 and d.crops)
        assert all(x2 - x1 == y2 - y1 and x1 >= 0 and x2 <= w and y2 <= h for x1, y1, x2, y2 in crop.crops)
    calib_q.undeclare()
    assert svc.stop() == 0


def test_missing_model_is_a_clear_error(procs, tmp_path: Path) -> None:
    svc = procs(python("services.vision", "--connect", "tcp/127.0.0.1:9"),
                env={"SARBOT_MODELS": str(tmp_path)})
    svc.p.wait(60)
    assert svc.p.returncode == 2
    assert "sarbot models install" in svc.output
