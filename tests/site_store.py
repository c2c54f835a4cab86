"""A center's store made from the synthetic site: reports of what the scene holds.

Each person, obstacle, door, hazard and inaccessible area of a scene's ground truth becomes
one report, as fusion would send it; a victim carries a JPEG cut from a rendered camera
frame that shows the person. Reports are delivered through the center's real ingest key.
"""

from __future__ import annotations

import time

import cv2
import numpy as np
import zenoh

from common import keys
from common.messages import Header, IngestAck, Report
from common.node import get
from services.sim.render import Simulator
from services.sim.scene import load_scene
from services.sim.truth import GroundTruth

SCENE = "deploy/scenes/default.yaml"
#: Frames looked at for each person's evidence picture (every n-th one).
FRAME_STRIDE = 24


def _evidence(sim: Simulator, truth: GroundTruth) -> dict[str, bytes]:
    """Each person's crop from the rendered frame that shows most of them."""
    best: dict[str, tuple[int, bytes]] = {}
    for i in range(0, truth.n_frames, FRAME_STRIDE):
        frame = sim.frame(i)
        for seen in frame.truth.people:
            if seen.image_box is None or seen.pixels <= best.get(seen.id, (0, b""))[0]:
                continue
            image = cv2.imdecode(np.frombuffer(frame.image.data, np.uint8), cv2.IMREAD_COLOR)
            x1, y1, x2, y2 = (int(v) for v in seen.image_box)
            ok, jpeg = cv2.imencode(".jpg", image[max(0, y1 - 8):y2 + 8, max(0, x1 - 8):x2 + 8])
            assert ok
            best[seen.id] = (seen.pixels, jpeg.tobytes())
    return {pid: jpeg for pid, (_, jpeg) in best.items()}


def site_reports(robot: str = "r1", scene: str = SCENE) -> tuple[GroundTruth, list[Report]]:
    """The scene's ground truth and one report per thing in it."""
    sim = Simulator(load_scene(scene), robot)
    truth = sim.ground_truth()
    images = _evidence(sim, truth)
    now = time.time()
    out: list[Report] = []

    def add(kind: str, n: int, **fields: object) -> None:
        out.append(Report(header=Header(stamp=now, robot_id=robot), kind=kind,  # type: ignore[arg-type]
                          report_id=f"{robot}:site:{kind}:{n}", **fields))  # type: ignore[arg-type]

    for n, p in enumerate(truth.people):
        add("victim", n, label="person", confidence=0.9, position_site=p.position_site,
            latitude=p.latitude, longitude=p.longitude, image=images.get(p.id),
            description=f"{p.pose} person ({p.id})")
    for n, o in enumerate(truth.obstacles):
        add("obstacle", n, label=o.kind, confidence=0.8, position_site=o.position_site,
            description=o.kind)
    for n, d in enumerate(truth.doors):
        add("opening", n, label="door", position_site=d.position_site, state=d.state,
            width=d.width, details={"passable": d.accessible})
    for n, h in enumerate(truth.hazards):
        add("hazard", n, label=h.kind, position_site=h.position_site,
            description=h.description or h.kind)
    for n, a in enumerate(truth.inaccessible_areas):
        add("inaccessible", n, label="blocked", position_site=a.position_site, description=a.reason)
    return truth, out


def deliver(session: zenoh.Session, reports: list[Report]) -> None:
    """Ingest each report through ``sar/center/ingest/<robot>``; fails unless it is acked."""
    for r in reports:
        replies = get(session, keys.center_ingest(r.header.robot_id), IngestAck, payload=r,
                      timeout=10)
        assert replies and isinstance(replies[0].value, IngestAck), (r.report_id, replies)
