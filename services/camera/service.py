"""The camera driver: ``python -m services.camera --source 0`` (or a URL, video, image folder, KITTI)."""

from __future__ import annotations

from pydantic import Field

from common.playback.driver import DriverSettings, run_driver
from services.camera.sources import KITTI_RATE_HZ, open_camera


class CameraSettings(DriverSettings):
    """Publish camera frames as JPEG CompressedImage on sar/<robot>/sensor/camera/<camera>/image."""

    source: str = Field(default="0", description="device index, stream URL, video file, image folder, "
                                                 "KITTI object folder or KITTI raw image_02/ or drive")
    camera: str = Field(default="front", description="camera name in the key")
    jpeg_quality: int = Field(default=90, ge=1, le=100, description="JPEG quality (JPEG files pass as is)")
    fps: float = Field(default=KITTI_RATE_HZ, gt=0, description="frame rate of image folders (no stamps)")


def main(argv: list[str] | None = None) -> int:
    s = CameraSettings.load(argv, service="camera", prog="python -m services.camera")
    return run_driver("camera", s, lambda: open_camera(s.source, s.robot_id, s.camera, s.jpeg_quality, s.fps))
