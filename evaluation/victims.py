"""``sarbot eval victims``: the victims the robot would confirm, per scene × variant, offline.

The live demo (``sarbot demo``) is the product's measurement, but each run differs: the
services drop scans and camera frames as the two cores allow (docs/benchmarks.md). This
runs the same stages in one process on every rendered frame, in order (LiDAR stage,
vision with its crops and close look, fusion with its victim map), and checks the
confirmed victims with the demo's own rules (:func:`services.launcher.demo.check_people`,
one-to-one within 1.5 m; precision over the confirmed ones), so a change to a victim rule
is measured the same way every time. ``--budget`` keeps vision's real-time frame budget
(its crops are shed as they are live); without it every crop runs.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from common.messages import DEFAULT_ROBOT_ID
from common.progress import track
from evaluation.scenarios import perceive
from services.fusion.core import Fusion
from services.fusion.params import FusionParams
from services.launcher.demo import check_people, false_victims, precision
from services.sim.render import Simulator
from services.sim.scene import SCENES_DIR, load_scene
from services.vision.params import VisionParams
from services.vision.pipeline import Vision

VARIANTS = ("day", "night", "smoke")


def run(scene_name: str | Path, variant: str, params: FusionParams, vision_params: VisionParams,
        detector: Any) -> dict[str, Any]:
    """Every frame of one scene × variant (a shipped scene's name, or a YAML file) through
    lidar → vision → fusion; the demo's check on the victim places the fusion reported,
    with every place's evidence."""
    scene = load_scene(scene_name, variant)
    sim = Simulator(scene)
    calib = sim.calibration()
    vision = Vision(vision_params, detector)
    vision.calibration = calib
    fusion = Fusion(DEFAULT_ROBOT_ID, params, calib, run_id="eval")
    for frame, clusters, out in perceive(sim, vision, range(sim.n_frames)):
        fusion.add_odometry(frame.odom)
        if out.floor is not None:
            fusion.add_floor(out.floor)
        fusion.add_image(frame.image)
        fusion.add_points(frame.points)
        fusion.fuse(clusters, out.detections)
    truth = sim.ground_truth()
    victims: list[dict[str, Any]] = []
    for place in fusion.victims.places:
        if place.reported is None:
            continue
        xy = (float(place.position[0]), float(place.position[1]))
        nearest = min((math.dist(p.position_site[:2], xy) for p in truth.people), default=math.inf)
        victims.append({"id": place.id, "state": place.reported,
                        "position": [round(float(x), 3) for x in place.position],
                        "evidence": place.evidence().model_dump(), "nearest_person_m": round(nearest, 2)})
    people = check_people(truth, victims)
    false = false_victims(truth, victims)
    prec = precision(victims, false)
    return {"scene": scene.name, "variant": variant, "frames": sim.n_frames, "people_check": people,
            "false_victims": false, "precision": prec, "victims": victims,
            "ok": all(p["found"] for p in people) and prec is not None and prec >= 0.9}


def table(results: list[dict[str, Any]]) -> str:
    rows = ["scene                   variant  people  confirmed  precision  ok   missed; false (x, y, shape)"]
    for r in results:
        found = sum(p["found"] for p in r["people_check"])
        confirmed = sum(v["state"] == "confirmed" for v in r["victims"])
        missed = ", ".join(p["person"] for p in r["people_check"] if not p["found"]) or "-"
        false = "; ".join(f"({v['position'][0]:.1f}, {v['position'][1]:.1f}) {v['evidence']['shape']}"
                          for v in r["false_victims"]) or "-"
        rows.append(f"{r['scene']:<23} {r['variant']:<8} {found}/{len(r['people_check']):<5} "
                    f"{confirmed:<10} {str(r['precision']):<10} {'yes' if r['ok'] else 'no':<4} "
                    f"missed: {missed}; false: {false}")
    rows.append(f"{sum(r['ok'] for r in results)} of {len(results)} cells pass")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    """``sarbot eval victims [--scene S ...] [--variant V ...] [--budget] [--json]``."""
    from services.vision.models import ModelError
    from services.vision.persons import build

    names = sorted(p.stem for p in SCENES_DIR.glob("*.yaml"))
    parser = argparse.ArgumentParser(prog="sarbot eval victims", description=__doc__.splitlines()[0])
    parser.add_argument("--scene", nargs="*", default=None, choices=names, help="these scenes (default: all)")
    parser.add_argument("--variant", nargs="*", default=None, choices=VARIANTS,
                        help="these variants (default: all three)")
    parser.add_argument("--budget", action="store_true", help="keep vision's real-time frame budget")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    vparams = VisionParams() if args.budget else VisionParams(frame_budget_ms=None)
    try:
        detector = build(vparams)
    except ModelError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    cells = [(s, v) for s in (args.scene or names) for v in (args.variant or VARIANTS)]
    results = [run(s, v, FusionParams(), vparams, detector)
               for s, v in track(cells, "sarbot eval victims: scene × variant")]
    if args.json:
        print(json.dumps({"cells": results, "passed": sum(r["ok"] for r in results), "total": len(results)}))
    else:
        print(table(results))
    return 0
