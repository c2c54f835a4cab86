"""The LiDAR perception service: ``python -m services.lidar`` (or ``sarbot run lidar``).

Subscribes to every 3D LiDAR of its robot (``latest``: a slow scan never queues behind
another), runs :func:`services.lidar.pipeline.process` and publishes ``Clusters`` (with
the ground and ceiling planes and the hazards) and a ``TraversabilityGrid``, both with the
scan's header. Per-stage timings go into the service stats as ``<stage>_ms``.
"""

from __future__ import annotations

from pydantic import Field
from threadpoolctl import threadpool_limits

from common import keys
from common import log as logs
from common.allocator import keep_freed_memory
from common.config import NodeSettings
from common.messages import Clusters, Header, PointCloud, TraversabilityGrid
from common.node import Node
from services.lidar.params import LidarParams
from services.lidar.pipeline import process, to_messages


class LidarSettings(NodeSettings):
    """Clusters, planes, hazards and a traversability grid from 3D LiDAR scans."""

    params: LidarParams = Field(default_factory=LidarParams, description="the pipeline's parameters")


def main(argv: list[str] | None = None) -> int:
    settings = LidarSettings.load(argv, service="lidar", prog="python -m services.lidar")
    # The numeric work is many tiny matrices: BLAS threads only spin and steal the core
    # the rest of the robot needs (measured: 1.7× more CPU per scan with 2 threads).
    threadpool_limits(limits=1, user_api="blas")
    # Each scan's temporaries would otherwise be faulted in afresh (common/allocator.py).
    keep_freed_memory()
    with Node("lidar", settings) as node:
        robot = settings.robot_id
        clusters_pub = node.publisher(keys.clusters(robot), Clusters, qos="sensor")
        grid_pub = node.publisher(keys.grid(robot), TraversabilityGrid, qos="sensor")
        notes = logs.BurstLimiter()

        @node.subscribe(keys.lidar3d_points(robot, "*"), policy="latest")
        def on_points(msg: PointCloud, key: str) -> None:
            result = process(msg.points, settings.params)
            for stage, ms in result.stage_ms.items():
                node.timing(f"{stage}_ms", ms)
            if result.n_used < result.n_roi:
                node.count("scans_subsampled")
            if result.note:
                node.count("scans_without_result")
                log_now, suppressed = notes.should_log()
                if log_now:
                    node.log.warning("scan_without_result", key=key, reason=result.note,
                                     points=result.n_input, suppressed=suppressed)
            header = Header(stamp=msg.header.stamp, frame_id=msg.header.frame_id,
                            seq=msg.header.seq, robot_id=robot)
            clusters, grid = to_messages(result, header, settings.params)
            clusters_pub.put(clusters)
            grid_pub.put(grid)

        return node.run()
