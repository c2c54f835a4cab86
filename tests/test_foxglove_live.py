"""``sarbot foxglove`` serves the key space over Foxglove's WebSocket protocol: a plain
WebSocket client (``websockets``) subscribes, as the Foxglove app does, and decodes what it
gets with the protobuf schema the server advertised (subprotocol ``foxglove.sdk.v1``, what
foxglove-sdk 0.30 speaks)."""

from __future__ import annotations

import asyncio
import base64
import json
import struct
import time
from typing import Any

import numpy as np
import websockets
from google.protobuf import descriptor_pb2, descriptor_pool
from google.protobuf.message_factory import GetMessageClass

from common import keys
from common.config import NodeSettings
from common.messages import Header, PointCloud
from common.net import free_port
from common.node import Node
from tests.helpers import Proc, endpoint, python

TOPIC = keys.lidar3d_points("r1")


def _decoder(channel: dict[str, Any]) -> Any:
    pool = descriptor_pool.DescriptorPool()
    for f in descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"])).file:
        pool.Add(f)
    return GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


async def first_cloud(port: int, publish: Any, timeout: float) -> tuple[dict[str, Any], Any]:
    """Subscribe to TOPIC once it is advertised; the first message, decoded."""
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"],
                                  open_timeout=timeout, max_size=None) as ws:
        deadline = time.monotonic() + timeout
        channel: dict[str, Any] | None = None
        while time.monotonic() < deadline:
            publish()
            try:
                frame = await asyncio.wait_for(ws.recv(), 0.5)
            except TimeoutError:
                continue
            if isinstance(frame, str):
                op = json.loads(frame)
                for ch in op.get("channels", []) if op.get("op") == "advertise" else []:
                    if ch["topic"] == TOPIC and channel is None:
                        channel = ch
                        await ws.send(json.dumps({"op": "subscribe",
                                                  "subscriptions": [{"id": 7, "channelId": ch["id"]}]}))
            elif frame[0] == 0x01:  # message data: opcode, subscription id, log time, payload
                sub_id, _log_time = struct.unpack_from("<IQ", frame, 1)
                assert sub_id == 7 and channel is not None
                return channel, _decoder(channel).FromString(frame[13:])
        raise AssertionError("no point cloud from the Foxglove server in time")


def test_a_websocket_client_gets_foxglove_point_clouds(procs: Any, router: Proc, router_port: int) -> None:
    port = free_port()
    server: Proc = procs(python("services.cli.main", "foxglove", "--connect", endpoint(router_port),
                                "--port", str(port), "--wait", "20"))
    server.wait_line("serving", timeout=30)
    assert "ws://127.0.0.1:" in server.output  # loopback by default
    points = np.arange(40, dtype=np.float32).reshape(10, 4)
    settings = NodeSettings.build({"connect": [endpoint(router_port)], "log_level": "WARNING"})
    with Node("publisher", settings) as node:
        pub = node.publisher(TOPIC, PointCloud, qos="sensor")

        def publish() -> None:
            pub.put(PointCloud(header=Header(stamp=time.time(), frame_id="lidar3d"), points=points))

        channel, cloud = asyncio.run(first_cloud(port, publish, timeout=30))
    assert channel["schemaName"] == "foxglove.PointCloud" and channel["encoding"] == "protobuf"
    assert cloud.frame_id == "lidar3d" and cloud.point_stride == 16
    np.testing.assert_array_equal(np.frombuffer(cloud.data, "<f4").reshape(-1, 4), points)
