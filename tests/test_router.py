"""The router service: its deploy config, and router-to-router links (robot → server)."""

from __future__ import annotations

import time

import numpy as np
import pytest
import zenoh

from common.codec import decode, encode
from common.config import NodeSettings
from common.messages import Header, PointCloud
from common.net import free_port
from common.node import open_session
from tests.helpers import REPO, endpoint, python, wait_for

pytestmark = pytest.mark.slow
CONFIG = REPO / "deploy" / "zenoh" / "router.json5"


def client(port: int) -> zenoh.Session:
    s = open_session(NodeSettings.build({"connect": [endpoint(port)], "log_level": "WARNING"}))
    assert s is not None
    return s


def test_deploy_config_loads_and_routes_between_two_routers(procs) -> None:
    server_port, robot_port = free_port(), free_port()
    server = procs(python("services.router", "--zenoh-config", str(CONFIG), "--scope", "center",
                          "--listen", endpoint(server_port)))
    server.wait_line("listening")
    robot = procs(python("services.router", "--zenoh-config", str(CONFIG),
                         "--listen", endpoint(robot_port), "--connect", endpoint(server_port)))
    robot.wait_line("listening")
    got: list[PointCloud] = []
    with client(server_port) as at_server, client(robot_port) as at_robot:
        at_server.declare_subscriber("sar/r1/report/**",
                                     lambda s: got.append(decode(s.payload.to_bytes(), PointCloud)))
        msg = PointCloud(header=Header(stamp=1.0), points=np.ones((8, 4), np.float32))
        deadline = time.monotonic() + 15
        while not got and time.monotonic() < deadline:
            at_robot.put("sar/r1/report/victim", encode(msg))
            time.sleep(0.1)
        assert got, "a sample put at the robot's router must reach the server's router"
        wait_for(lambda: bool(got), 1, "sample")


def test_router_refuses_a_non_router_mode(procs) -> None:
    p = procs(python("services.router", "--mode", "client", "--listen", endpoint(free_port())))
    assert p.p.wait(10) != 0
    assert "router" in p.output
