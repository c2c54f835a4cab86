"""Real time end to end: KITTI replayed through the robot's services and a center, measured.

Starts what ``sarbot up all`` starts, with its defaults (the launcher's own plan: a server
router and the center, a robot router, lidar, vision, fusion and uplink, each its own
process on 127.0.0.1), and a replay of a KITTI folder of ``SARBOT_DATA`` looped at
``--rate`` Hz in place of the drivers. After the first FusedObjects and ``--warmup``
seconds it measures for ``--seconds`` and prints one JSON object: ``fused_rate_hz``,
``camera_share`` (share of FusedObjects fused with a camera frame), latency from the 3D
scan's publication to its FusedObjects (p50/p90/p99, both seen here) and from the sensor
stamp to the report stored at the center (p50/p99, the center's ``sensor_to_stored_ms``),
frames dropped by policy per service and subscription,
each service's CPU % over the window and peak RSS, per-stage timings (p50, p99 ms), the
load of the machine, and ``live_vs_offline``: the camera+lidar accuracy of what the live
pipeline published beside ``sarbot eval fusion``'s offline figure on the same folder
(live, each frame's messages averaged, so that every frame weighs once as offline;
``live_accuracy_per_message`` weighs frames as often as they were fused).

The detector is the vision service's setting: ``--config FILE`` (``services: {vision:
{model: ...}}``) is handed to every service, as ``sarbot up --config`` would.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from common import keys  # noqa: E402
from common.codec import decode  # noqa: E402
from common.config import NodeSettings  # noqa: E402
from common.data import data_root  # noqa: E402
from common.messages import DEFAULT_ROBOT_ID, Detection, Detections, FusedObjects  # noqa: E402
from common.net import free_port  # noqa: E402
from common.node import open_session  # noqa: E402
from services.launcher.cli import UpSettings, endpoint, plan  # noqa: E402
from services.launcher.probe import PipelineProbe  # noqa: E402
from services.launcher.supervisor import Supervisor  # noqa: E402

#: The rate KITTI is recorded at; ``--rate`` plays it faster through replay's ``--speed``.
KITTI_HZ = 10.0
SERVICES = ("lidar", "vision", "fusion", "uplink", "center")


class Capture:
    """What the live pipeline published, kept to score it: fused objects with the point
    count of their scan (the probe saw it) and the detections of their frame (by stamp)."""

    def __init__(self, session: zenoh.Session, robot: str, probe: PipelineProbe) -> None:
        self._lock = threading.Lock()
        self._probe = probe
        self.on = False
        self.detections: dict[float, Detections] = {}
        self.fused: list[tuple[int, FusedObjects]] = []
        self._subs = [
            session.declare_subscriber(keys.DETECTIONS.key(robot=robot), self._on_detections),
            session.declare_subscriber(keys.FUSED_OBJECTS.key(robot=robot), self._on_fused),
        ]

    def _on_detections(self, sample: zenoh.Sample) -> None:
        det = decode(sample.payload.to_bytes(), Detections)
        with self._lock:
            self.detections[det.header.stamp] = det

    def _on_fused(self, sample: zenoh.Sample) -> None:
        if self.on:
            msg = decode(sample.payload.to_bytes(), FusedObjects)
            n = self._probe.points_of(msg.header.stamp)
            if n is not None:
                with self._lock:
                    self.fused.append((n, msg))

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()

    def published(self) -> list[tuple[int, FusedObjects, Sequence[Detection]]]:
        with self._lock:
            out: list[tuple[int, FusedObjects, Sequence[Detection]]] = []
            for n, f in self.fused:
                det = self.detections.get(f.header.stamp) if f.camera_used else None
                out.append((n, f, det.detections if det is not None else []))
            return out

    def model(self) -> str | None:
        with self._lock:
            return next((d.model for d in self.detections.values()), None)


def live_vs_offline(root: Path, capture: Capture, config: Path | None) -> dict[str, Any] | None:
    """camera+lidar accuracy live and offline (``sarbot eval fusion``) on the same folder, and
    the persons' recall and precision both ways (live, the close looks exist only where the
    frame budget left time for crops)."""
    from evaluation.fusion import Criteria, evaluate, frame_inputs, live_scores, overall
    from services.fusion.service import FusionSettings
    from services.vision.service import VisionSettings

    if not (root / "label_2").is_dir():
        return None
    from services.vision.persons import build

    flags = ["--config", str(config)] if config else []
    vision = VisionSettings.load(flags, service="vision")
    fusion = FusionSettings.load(flags, service="fusion")
    detector = build(vision.params, vision.model)  # the service's detectors, crops included
    crit = Criteria()
    offline = evaluate(frame_inputs(root, detector, crit, vision=vision.params), fusion.params,
                       criteria=crit)["camera+lidar"]
    published = capture.published()
    live = live_scores(root, published, crit)
    off, per_message = overall(offline), overall(live.messages)
    off_acc = off.hits / off.n if off.n else None
    live_acc = live.frames["overall"]["accuracy"]
    keep = ("n", "hits", "accuracy", "precision", "fp")
    persons = {"offline": {m: v for m, v in offline["persons"].as_dict().items() if m in keep},
               "live": live.frames["persons"]}
    return {"offline_accuracy": None if off_acc is None else round(off_acc, 4),
            "live_accuracy": live_acc,
            "live_accuracy_per_message":
                round(per_message.hits / per_message.n, 4) if per_message.n else None,
            "offline_objects": off.n, "live_objects": per_message.n, "live_messages_scored": len(published),
            "frames": {"offline": live.frames_labelled, "live": live.frames_scored},
            "difference": None if off_acc is None or live_acc is None else round(live_acc - off_acc, 4),
            "persons": persons}


def run(folder: Path, rate: float, seconds: float, warmup: float, config: Path | None,
        robot: str = DEFAULT_ROBOT_ID) -> dict[str, Any]:
    """Start the pipeline, replay ``folder`` at ``rate`` Hz, measure, stop everything."""
    state = Path(tempfile.mkdtemp(prefix="sarbot-bench-pipeline-"))
    settings = UpSettings.build({
        "robot_id": robot, "robot_port": free_port(), "server_port": free_port(),
        "state_dir": state, "source": str(folder), "log_level": "WARNING",
        "replay_args": ["--loop", "--no-progress", "--speed", str(rate / KITTI_HZ)],
    })
    log_path = state / "pipeline.log"
    with log_path.open("w") as log:
        sup = Supervisor(plan("all", settings, config), out=log, color=False)
        sup.start()
        give_up = threading.Timer(60.0, (stop := threading.Event()).set)  # the router starting
        give_up.start()
        session = open_session(NodeSettings.build({
            "connect": [endpoint(settings.router_host, settings.robot_port)], "log_level": "ERROR"}), stop)
        give_up.cancel()
        if session is None:
            sup.stop()
            raise SystemExit(f"the robot router did not answer within 60 s; see {log_path}")
        try:
            pids = {name: pid for name in SERVICES if (pid := sup.pid(name)) is not None}
            probe = PipelineProbe(session, robot, pids)
            capture = Capture(session, robot, probe)
            deadline = time.monotonic() + 120.0  # model loading, calibration, first frames
            while probe.fused_seen() == 0 and time.monotonic() < deadline:
                sup.poll()
                time.sleep(0.2)
            if probe.fused_seen() == 0:
                raise SystemExit(f"no FusedObjects within 120 s; see {log_path}")
            time.sleep(warmup)
            probe.start()
            capture.on = True
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                sup.poll()
                time.sleep(0.2)
            capture.on = False
            result = probe.stop()
            capture.close()
            result["restarts"] = {c.spec.name: c.restarts for c in sup.children if c.restarts}
        finally:
            session.close()
            sup.stop()
    result["live_vs_offline"] = live_vs_offline(folder, capture, config)
    result["detector"] = capture.model()
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--folder", default="kitti/object",
                        help="KITTI folder under SARBOT_DATA (object layout, or a raw drive)")
    parser.add_argument("--rate", type=float, default=KITTI_HZ, help="frames per second replayed")
    parser.add_argument("--seconds", type=float, default=30.0, help="measured window after warm-up")
    parser.add_argument("--warmup", type=float, default=5.0, help="seconds after the first FusedObjects")
    parser.add_argument("--config", type=Path, help="settings file for every service (e.g. the detector)")
    args = parser.parse_args(argv)
    folder = data_root() / args.folder
    if not folder.is_dir():
        print(f"error: {folder} not found (set SARBOT_DATA)", file=sys.stderr)
        return 2
    result = {"folder": args.folder, "rate_hz": args.rate,
              **run(folder, args.rate, args.seconds, args.warmup, args.config)}
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
