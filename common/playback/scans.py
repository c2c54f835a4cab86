"""LaserScan messages as every 2D LiDAR source builds them (the ``lidar2d`` frame): one
builder for CARMEN logs (played by the driver and the replay) and the driver's own files."""

from __future__ import annotations

import numpy as np

from common.messages import Header, LaserScan

FRAME_ID = "lidar2d"


def laser_scan(stamp: float, robot: str, angle_min: float, inc: float, range_min: float, range_max: float,
               ranges: np.ndarray) -> LaserScan:
    return LaserScan(header=Header(stamp=stamp, frame_id=FRAME_ID, robot_id=robot), angle_min=angle_min,
                     angle_increment=inc, range_min=range_min, range_max=range_max, ranges=ranges)
