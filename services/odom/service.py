"""The odometry driver: ``python -m services.odom --source none|KITTI_RAW_DRIVE|CARMEN_LOG``."""

from __future__ import annotations

from pydantic import Field

from common.playback.driver import DriverSettings, run_driver
from services.odom.sources import DEFAULT_RATE_HZ, open_odom


class OdomSettings(DriverSettings):
    """Publish the robot's pose in the site frame as Odometry on sar/<robot>/sensor/odom."""

    source: str = Field(default="none", description="none (robot at the origin), a KITTI raw drive "
                                                    "(OXTS) or a CARMEN log (ODOM)")
    rate_hz: float = Field(default=DEFAULT_RATE_HZ, gt=0, description="publishing rate for 'none'")


def main(argv: list[str] | None = None) -> int:
    s = OdomSettings.load(argv, service="odom", prog="python -m services.odom")
    return run_driver("odom", s, lambda: open_odom(s.source, s.robot_id, s.rate_hz))
