"""Fusion step speed: 50 clusters × 50 detections, against paper 002's association, same run.

Prints one JSON object. ``p50_ms`` is one whole :meth:`Fusion.fuse` step (projection,
Hungarian matching, shape classes, tracking, messages); ``association_p50_ms`` is the
projection and matching alone, beside ``baseline_p50_ms``: paper 002's association as one
would write it (each cluster's centroid projected with ``common.geometry.project``, the
nearest box centre within 50 px taken greedily, in Python loops). ``*_correct`` is the share
of clusters paired with their own box, on crowded frames where objects overlap in the image.
The whole pipeline in real time (every stage its own process) is ``bench/pipeline.py``.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import ParamSpec, TypeVar

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from common.geometry import project  # noqa: E402
from common.messages import (  # noqa: E402
    DEFAULT_ROBOT_ID,
    Calibration,
    Cluster,
    Clusters,
    Detection,
    Detections,
    Header,
    ImageQuality,
    Plane,
)
from services.fusion import associate as assoc  # noqa: E402
from services.fusion.core import Fusion  # noqa: E402

P = ParamSpec("P")
T = TypeVar("T")
W, H, F = 1280, 720, 700.0
N = 50
STEPS = 300


def calibration() -> Calibration:
    r = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    t = np.eye(4)
    t[:3, :3] = r
    k = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])
    return Calibration(header=Header(stamp=0.0), image_width=W, image_height=H, K=k,
                       P=np.hstack([k, np.zeros((3, 1))]), T_cam_lidar3d=t)


def scene(rng: np.random.Generator) -> list[Cluster]:
    """50 person- and crate-sized clusters ahead, many overlapping in the image."""
    out = []
    for i in range(N):
        x, y = rng.uniform(4, 30), rng.uniform(-0.5, 0.5) * rng.uniform(4, 30) * 0.8
        if i % 2:
            l, w, h = 0.5, 0.4, 1.7
        else:
            l, w, h = rng.uniform(0.4, 1.5), rng.uniform(0.4, 1.0), rng.uniform(0.3, 1.2)
        c = (x, y, -1.0 + h / 2)
        out.append(Cluster(id=i, n_points=int(rng.integers(20, 400)), centroid=c, center=c,
                           aabb_min=(x - l / 2, y - w / 2, -1.0), aabb_max=(x + l / 2, y + w / 2, -1.0 + h),
                           obb_center=c, obb_size=(l, w, h), obb_yaw=0.0, height=h,
                           closest_point=(x - l / 2, y, c[2]), range=math.hypot(x - l / 2, y)))
    return out


def frame(rng: np.random.Generator, clusters: list[Cluster], cal: Calibration, stamp: float
          ) -> tuple[Clusters, Detections, list[int]]:
    """The clusters moved a little, and a detection box per cluster (jittered, shuffled)."""
    moved = [c.model_copy(update={"center": tuple(np.add(c.center, rng.normal(0, 0.05, 3))),
                                  "obb_center": tuple(np.add(c.obb_center, rng.normal(0, 0.05, 3)))})
             for c in clusters]
    proj = assoc.project_boxes(assoc.box_corners(moved), cal.P, cal.T_cam_lidar3d, W, H)
    order = rng.permutation(N)
    dets = []
    for j in order:
        box = proj.boxes[j] + rng.normal(0, 4, 4)
        dets.append(Detection(class_id=0, label="person", role="victim", score=0.8,
                              box=tuple(float(v) for v in box)))
    header = Header(stamp=stamp, frame_id="velodyne")
    q = ImageQuality(brightness=0.5, contrast=0.2, haze=0.1, sharpness=100.0)
    return (Clusters(header=header, ground=Plane(normal=(0.0, 0.0, 1.0), d=1.0), clusters=moved),
            Detections(header=header, image_width=W, image_height=H, detections=dets, quality=q),
            [int(np.flatnonzero(order == i)[0]) for i in range(N)])


def baseline(clusters: list[Cluster], dets: list[Detection], cal: Calibration) -> dict[int, int]:
    """Paper 002: a cluster goes to the box whose centre is nearest its centroid's pixel."""
    taken: set[int] = set()
    out = {}
    for i, c in enumerate(clusters):
        uv, depth = project(cal.P, cal.T_cam_lidar3d, np.array([c.centroid]))
        if depth[0] <= 0:
            continue
        best, best_d = -1, 50.0
        for j, d in enumerate(dets):
            if j in taken:
                continue
            cx, cy = (d.box[0] + d.box[2]) / 2, (d.box[1] + d.box[3]) / 2
            dist = math.hypot(uv[0, 0] - cx, uv[0, 1] - cy)
            if dist < best_d:
                best, best_d = j, dist
        if best >= 0:
            taken.add(best)
            out[i] = best
    return out


def ours(clusters: list[Cluster], dets: list[Detection], cal: Calibration) -> dict[int, int]:
    proj = assoc.project_boxes(assoc.box_corners(clusters), cal.P, cal.T_cam_lidar3d, W, H)
    boxes = np.array([d.box for d in dets])
    return {m.cluster: m.detection for m in assoc.match(proj.boxes, proj.visible, boxes, 0.15, 0.05)}


def ms(f: Callable[P, T], *args: P.args, **kwargs: P.kwargs) -> tuple[float, T]:
    t0 = time.perf_counter()
    out = f(*args, **kwargs)
    return (time.perf_counter() - t0) * 1e3, out


def step_bench() -> dict[str, object]:
    rng = np.random.default_rng(0)
    cal = calibration()
    fusion = Fusion(DEFAULT_ROBOT_ID, None, cal)
    base = scene(rng)
    step, assoc_ms, base_ms = [], [], []
    ok_ours = ok_base = 0
    for k in range(STEPS + 20):
        clusters, dets, truth = frame(rng, base, cal, 1.0 + 0.1 * k)
        t_step, result = ms(fusion.fuse, clusters, dets)
        t_ours, pairs = ms(ours, clusters.clusters, dets.detections, cal)
        t_base, base_pairs = ms(baseline, clusters.clusters, dets.detections, cal)
        if k < 20:
            continue  # warm-up: imports, caches, the tracks being created
        step.append(t_step)
        assoc_ms.append(t_ours)
        base_ms.append(t_base)
        ok_ours += sum(pairs.get(i) == truth[i] for i in range(N))
        ok_base += sum(base_pairs.get(i) == truth[i] for i in range(N))
        assert result.objects is not None and len(result.objects.objects) >= N
    return {
        "n_clusters": N, "n_detections": N, "steps": STEPS,
        "p50_ms": round(statistics.median(step), 3),
        "p99_ms": round(float(np.percentile(step, 99)), 3),
        "association_p50_ms": round(statistics.median(assoc_ms), 3),
        "baseline_p50_ms": round(statistics.median(base_ms), 3),
        "association_correct": round(ok_ours / (STEPS * N), 4),
        "baseline_correct": round(ok_base / (STEPS * N), 4),
        "target_p50_ms": 5.0,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.parse_args(argv)
    print(json.dumps(step_bench()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
