"""The 2D LiDAR driver: ``python -m services.lidar2d --source LOG`` (CARMEN, CSV, BreezySLAM)."""

from __future__ import annotations

from pydantic import Field

from common.playback.driver import DriverSettings, run_driver
from services.lidar2d.sources import open_lidar2d


class Lidar2dSettings(DriverSettings):
    """Publish 2D scans as LaserScan on sar/<robot>/sensor/lidar2d/<lidar>/scan."""

    source: str = Field(default="", description="CARMEN log (.clf/.log, plain, .gz or .bz2), scan .csv "
                                                "or BreezySLAM .dat")
    lidar: str = Field(default="front", description="LiDAR name in the key")


def main(argv: list[str] | None = None) -> int:
    s = Lidar2dSettings.load(argv, service="lidar2d", prog="python -m services.lidar2d")
    return run_driver("lidar2d", s, lambda: open_lidar2d(s.source, s.robot_id, s.lidar))
