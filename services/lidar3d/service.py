"""The 3D LiDAR driver: ``python -m services.lidar3d --source DIR`` (KITTI ``.bin`` or PCD)."""

from __future__ import annotations

from pydantic import Field

from common.playback.driver import DriverSettings, run_driver
from services.lidar3d.sources import KITTI_RATE_HZ, open_lidar3d


class Lidar3dSettings(DriverSettings):
    """Publish 3D scans as PointCloud (float32 N×4) on sar/<robot>/sensor/lidar3d/<lidar>/points."""

    source: str = Field(default="", description="KITTI object folder, KITTI raw drive or velodyne_points/, "
                                                "a folder of .bin/.pcd scans, or one scan file")
    lidar: str = Field(default="top", description="LiDAR name in the key")
    rate_hz: float = Field(default=KITTI_RATE_HZ, gt=0, description="scan rate of folders without stamps")


def main(argv: list[str] | None = None) -> int:
    s = Lidar3dSettings.load(argv, service="lidar3d", prog="python -m services.lidar3d")
    return run_driver("lidar3d", s, lambda: open_lidar3d(s.source, s.robot_id, s.lidar, s.rate_hz))
