"""Rendering speed of the synthetic site: ``python bench/sim.py`` prints one JSON.

Frames/s of whole frames (camera JPEG + 3D LiDAR + 2D LiDAR + odometry + per-frame truth)
along the default path, for each variant, against the baseline measured in the same run:
the same renderer with culling off (every ray tested against every solid). A replay in
real time at 10 Hz needs ``frames_per_s`` ≥ 10 on one core.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from services.sim.render import Simulator  # noqa: E402
from services.sim.scene import VARIANTS, load_scene  # noqa: E402


def _measure(sim: Simulator, frames: list[int], cull: bool) -> dict[str, Any]:
    wall, cpu, stages = [], [], []
    for i in frames:
        w0, c0 = time.perf_counter(), time.process_time()
        f = sim.frame(i, cull=cull)
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
        stages.append(f.render_ms)
    return {
        "frames": len(frames),
        "frames_per_s": round(len(frames) / sum(wall), 2),
        "wall_ms_p50": round(float(np.median(wall)) * 1e3, 2),
        "cpu_ms_p50": round(float(np.median(cpu)) * 1e3, 2),
        "stage_ms_p50": {k: round(float(np.median([s[k] for s in stages])), 2) for k in stages[0]},
    }


def benchmark(scene_name: str = "default", frames: int = 40, baseline_frames: int = 6
              ) -> dict[str, Any]:
    """Median timings over ``frames`` frames spread along the path, per variant."""
    out: dict[str, Any] = {"scene": scene_name, "variants": {}}
    for variant in VARIANTS:
        sim = Simulator(load_scene(scene_name, variant))
        sim.frame(0)  # warm up
        idx = np.linspace(0, sim.n_frames - 1, frames).round().astype(int).tolist()
        res = _measure(sim, idx, cull=True)
        res["realtime_factor_10hz"] = round(res["frames_per_s"] / sim.scene.rate_hz, 2)
        out["variants"][variant] = res
        if variant == "day":
            base_idx = np.linspace(0, sim.n_frames - 1, baseline_frames).round().astype(int)
            base = _measure(sim, base_idx.tolist(), cull=False)
            base["what"] = "same renderer, no culling (every ray against every solid)"
            out["baseline"] = base
            out["solids"] = len(sim.world.prims)
            out["rays_per_frame"] = {"camera": sim.camera.wr * sim.camera.hr,
                                     "lidar3d": int(sim.lidar3d.dirs[..., 0].size),
                                     "lidar2d": sim.lidar2d.n}
    day = out["variants"]["day"]
    out["frames_per_s"] = day["frames_per_s"]
    out["speedup_vs_baseline"] = round(day["frames_per_s"] / out["baseline"]["frames_per_s"], 2)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python bench/sim.py", description=__doc__)
    p.add_argument("--scene", default="default")
    p.add_argument("--frames", type=int, default=40)
    args = p.parse_args(argv)
    print(json.dumps(benchmark(args.scene, args.frames)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
