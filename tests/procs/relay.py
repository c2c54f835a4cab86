"""A test service built on the real runtime: relays PointClouds on ``in`` to ``out``.

It doubles each point's intensity, so a test can tell a relayed message from its input.
"""

from __future__ import annotations

from pydantic import Field

from common.config import NodeSettings
from common.messages import PointCloud
from common.node import Node


class RelaySettings(NodeSettings):
    service: str = Field(default="relay")
    in_key: str = "sar/r1/sensor/lidar3d/top/points"
    out_key: str = "sar/r1/test/relay/points"
    policy: str = "all"


def main(argv: list[str] | None = None) -> int:
    settings = RelaySettings.load(argv, service="relay")
    with Node(settings.service, settings) as node:
        pub = node.publisher(settings.out_key, PointCloud, qos="events")

        @node.subscribe(settings.in_key, policy=settings.policy, publish=pub)  # type: ignore[arg-type]
        def relay(msg: PointCloud) -> PointCloud:
            pts = msg.points.copy()
            pts[:, 3] *= 2
            return PointCloud(header=msg.header, points=pts)

        return node.run()


if __name__ == "__main__":
    raise SystemExit(main())
