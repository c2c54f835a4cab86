"""A short recording of the synthetic site written straight into MCAP (no zenoh): the sensor
streams and calibration as the simulator renders them, the LiDAR stage's clusters of each
scan, and a victim report and an opening per frame: every kind the exports draw."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

from common import keys
from common.codec import encode
from common.datasets.mcapio import McapWriter, to_ns
from common.messages import Header, Message, Opening, Openings, Report
from services.lidar.params import LidarParams
from services.lidar.pipeline import process, to_messages
from services.sim.render import Simulator
from services.sim.scene import load_scene

ROBOT = "r1"


def write_sim_recording(path: Path, frames: int = 4, stride: int = 10) -> Counter[str]:
    """Record ``frames`` frames (every ``stride``-th) of the default scene; returns messages per key."""
    sim = Simulator(load_scene("default"), ROBOT)
    params = LidarParams()
    counts: Counter[str] = Counter()
    with McapWriter(path) as w:
        def put(key: str, msg: Message) -> None:
            t = to_ns(msg.header.stamp)
            w.write(key, type(msg), encode(msg), log_time=t, publish_time=t)
            counts[key] += 1

        put(keys.calib(ROBOT), sim.calibration())
        person = sim.scene.people[0]
        for n, i in enumerate(range(0, sim.n_frames, stride)):
            if n == frames:
                break
            frame = sim.frame(i)
            for key, msg in frame.messages():
                put(key, msg)
            clusters, _ = to_messages(process(frame.points.points, params), frame.points.header, params)
            put(keys.clusters(ROBOT), clusters)
            header = Header(stamp=frame.odom.header.stamp, frame_id="site", seq=n, robot_id=ROBOT)
            put(keys.report(ROBOT, "victim"), Report(
                header=header, report_id=f"victim-{n:04d}-{ROBOT}", kind="victim", label="person",
                confidence=0.8, position_site=(person.position[0], person.position[1], 0.3)))
            base = Header(stamp=frame.odom.header.stamp, frame_id="base", seq=n, robot_id=ROBOT)
            put(keys.openings(ROBOT), Openings(header=base, openings=[Opening(
                kind="door", state="OPEN", distance=2.0, width=0.9, passable=True, bearing_left=0.3,
                bearing_right=-0.1, range_inside=4.0, range_left=2.1, range_right=2.0,
                position_base=(2.0, 0.2, 0.0), position_site=(2.0, 0.2, 0.0))]))
    return counts
