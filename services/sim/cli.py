"""``sarbot sim [SCENE.yaml]``: render a synthetic site, write its ground truth, summarise.

Writes into ``--out`` (default ``out/sim/<scene>-<variant>``): ``ground_truth.json`` (the
site's truth plus what each frame saw), ``calibration.json`` and, with ``--previews K``,
K camera frames and a top-view ``map.png`` of what the robot can reach.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from common import codec
from common.keys import InvalidKey
from common.messages import DEFAULT_ROBOT_ID
from services.sim.render import SimFrame, Simulator
from services.sim.scene import VARIANTS, SceneError, load_scene
from services.sim.truth import FrameTruth, GroundTruth

STREAMS = ("camera", "lidar3d", "lidar2d", "odom")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sarbot sim", description=__doc__.splitlines()[0])
    p.add_argument("scene", nargs="?", default="default",
                   help="scene YAML, or the name of a shipped one (default: default)")
    p.add_argument("--variant", choices=VARIANTS, help="override the scene's variant")
    p.add_argument("--out", type=Path, help="output folder (default out/sim/<scene>-<variant>)")
    p.add_argument("--frames", type=int, help="render only the first N frames")
    p.add_argument("--start", type=int, default=0, help="first frame index")
    p.add_argument("--robot", default=DEFAULT_ROBOT_ID,
                   help=f"robot id in the headers (default {DEFAULT_ROBOT_ID})")
    p.add_argument("--previews", type=int, default=0, metavar="K",
                   help="also write K evenly spaced camera frames and map.png")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    return p


def draw_map(sim: Simulator, truth: GroundTruth, scale: int = 2) -> np.ndarray:
    """Top view (BGR): blocked, reached and unreached floor; path, doors, people, hazards."""
    occ = sim.occupancy
    img: np.ndarray = np.full((occ.ny, occ.nx, 3), 120, dtype=np.uint8)
    img[occ.reach] = (235, 235, 235)
    img[occ.blocked] = (40, 40, 40)
    img = cv2.resize(img[::-1], (occ.nx * scale, occ.ny * scale), interpolation=cv2.INTER_NEAREST)

    def px(x: float, y: float) -> tuple[int, int]:
        return (int((x - occ.x0) / occ.resolution * scale),
                int((occ.ny - (y - occ.y0) / occ.resolution) * scale))

    for hz in truth.hazards:
        x0, y0, x1, y1 = hz.rect
        cv2.rectangle(img, px(x0, y0), px(x1, y1), (0, 140, 255), 2)
    cv2.polylines(img, [np.array([px(x, y) for x, y in sim.poses[:, :2]], np.int32)], False,
                  (200, 120, 0), 2)
    for d in truth.doors:
        color = (0, 170, 0) if d.accessible else (0, 200, 255) if d.state == "OPEN" else (0, 0, 220)
        cv2.line(img, px(*d.jambs[0]), px(*d.jambs[1]), color, 4)
    for p in truth.people:
        cv2.circle(img, px(p.position_site[0], p.position_site[1]), 6, (0, 0, 255), -1)
    return img


def _preview_frames(n_frames: int, k: int) -> set[int]:
    return set(np.linspace(0, n_frames - 1, k).round().astype(int).tolist()) if k > 0 else set()


def run(sim: Simulator, start: int, stop: int, out: Path | None, previews: int,
        progress: bool) -> dict[str, Any]:
    """Render frames ``start..stop``, write the outputs, return the summary."""
    counts = {s: 0 for s in STREAMS}
    nbytes = {s: 0 for s in STREAMS}
    ms: dict[str, list[float]] = {}
    truths: list[FrameTruth] = []
    keep = {start + i for i in _preview_frames(stop - start, previews)}
    if out is not None:
        (out / "previews").mkdir(parents=True, exist_ok=True) if previews else out.mkdir(
            parents=True, exist_ok=True)
    t0 = time.perf_counter()
    for i in range(start, stop):
        frame: SimFrame = sim.frame(i)
        for stream, (_, msg) in zip(STREAMS, frame.messages(), strict=True):
            counts[stream] += 1
            nbytes[stream] += len(codec.encode(msg))
        for k, v in frame.render_ms.items():
            ms.setdefault(k, []).append(v)
        truths.append(frame.truth)
        if out is not None and i in keep:
            (out / "previews" / f"camera_{i:05d}.jpg").write_bytes(frame.image.data)
        if progress and (i - start) % 25 == 0:
            print(f"\rrendering frame {i + 1}/{stop}", end="", file=sys.stderr, flush=True)
    elapsed = time.perf_counter() - t0
    if progress:
        print(file=sys.stderr)
    truth = sim.ground_truth(truths)
    n = stop - start
    summary: dict[str, Any] = {
        "scene": sim.scene.name, "source": sim.scene.source, "variant": sim.scene.variant,
        "robot": sim.robot_id, "frames": n, "frames_in_scene": sim.n_frames,
        "duration_s": round(n / sim.scene.rate_hz, 3), "render_s": round(elapsed, 3),
        "render_fps": round(n / elapsed, 2) if elapsed > 0 else None,
        "realtime_factor": round(n / elapsed / sim.scene.rate_hz, 2) if elapsed > 0 else None,
        "streams": {s: {"key": key, "messages": counts[s], "bytes": nbytes[s]}
                    for s, key in zip(STREAMS, sim.keys, strict=True)},
        "render_ms_p50": {k: round(float(np.median(v)), 2) for k, v in ms.items()},
        "truth": {"people": len(truth.people), "obstacles": len(truth.obstacles),
                  "doors": len(truth.doors), "hazards": len(truth.hazards),
                  "inaccessible_areas": len(truth.inaccessible_areas)},
    }
    if out is not None:
        (out / "ground_truth.json").write_text(truth.model_dump_json(indent=1))
        (out / "calibration.json").write_text(sim.calibration().model_dump_json(indent=1))
        if previews:
            cv2.imwrite(str(out / "previews" / "map.png"), draw_map(sim, truth))
        summary["out"] = str(out)
    return summary


def _print(summary: dict[str, Any]) -> None:
    print(f"scene {summary['scene']} ({summary['variant']}), robot {summary['robot']}: "
          f"{summary['frames']} frames, {summary['duration_s']} s of sensor time")
    print(f"rendered in {summary['render_s']} s: {summary['render_fps']} frames/s "
          f"({summary['realtime_factor']}x real time)")
    for name, s in summary["streams"].items():
        print(f"  {name:<8} {s['messages']:>5} messages {s['bytes'] / 1e6:>8.2f} MB  {s['key']}")
    print("  render ms p50: " + ", ".join(f"{k} {v}" for k, v in summary["render_ms_p50"].items()))
    print("  truth: " + ", ".join(f"{k} {v}" for k, v in summary["truth"].items()))
    if "out" in summary:
        print(f"ground truth: {summary['out']}/ground_truth.json")


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        scene = load_scene(args.scene, args.variant)
        sim = Simulator(scene, args.robot)
    except (SceneError, InvalidKey) as exc:
        print(f"sarbot sim: {exc}", file=sys.stderr)
        return 2
    if args.frames is not None and args.frames < 1:
        print("sarbot sim: --frames must be at least 1", file=sys.stderr)
        return 2
    start = min(max(args.start, 0), sim.n_frames - 1)
    stop = sim.n_frames if args.frames is None else min(start + args.frames, sim.n_frames)
    out = args.out or Path("out") / "sim" / f"{scene.name}-{scene.variant}"
    summary = run(sim, start, stop, out, args.previews, progress=sys.stderr.isatty())
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        _print(summary)
    return 0
