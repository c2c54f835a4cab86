"""Benchmark of the LiDAR stage on real KITTI scans, against plain DBSCAN, in one run.

Ours: the whole stage (crop, voxels, planes, normals, clusters, boxes, grid, hazards) on
each of the 8 scans in ``data/kitti/object`` (110–127k points), ``--runs`` times, after a
warm-up. Baseline: scikit-learn ``DBSCAN(eps=0.8, min_samples=10)`` on each raw scan once
(it takes seconds), cluster centre = centroid (and, second figure, the centre of the
axis-aligned box). Recall uses the ``sarbot eval lidar`` criteria on the same frames.
Peak memory is traced (tracemalloc) over one scan, outside the timed runs. Prints one
JSON object; times are wall-clock medians (and the CPU time of ours, which the shared
2-core machine disturbs less). The process is set up as the service sets itself up: one
BLAS thread, and freed memory kept for the next scan (``common/allocator.py``;
``page_faults_per_scan`` shows it, ``--default-allocator`` turns it off for comparison).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
from sklearn.cluster import DBSCAN
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from common.allocator import keep_freed_memory  # noqa: E402
from common.data import data_root  # noqa: E402
from common.datasets.kitti import KittiObjectFrame, iter_object_frames  # noqa: E402
from evaluation.lidar import Report, add_clustered, frame_truth  # noqa: E402
from evaluation.score3d import Criteria  # noqa: E402
from services.lidar.params import LidarParams  # noqa: E402
from services.lidar.pipeline import process  # noqa: E402

CRITERIA = Criteria()  # sarbot eval lidar's


def _baseline_centres(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Plain DBSCAN on the raw cloud: (centroids, axis-aligned box centres) of its clusters."""
    labels = DBSCAN(eps=0.8, min_samples=10).fit(xyz).labels_
    keep = labels >= 0
    if not keep.any():
        return np.zeros((0, 2)), np.zeros((0, 2))
    lab, pts = labels[keep], xyz[keep, :2]
    n = int(lab.max()) + 1
    count = np.bincount(lab, minlength=n)[:, None]
    centroid = np.stack([np.bincount(lab, pts[:, k], n) for k in range(2)], 1) / count
    lo = np.full((n, 2), np.inf)
    hi = np.full((n, 2), -np.inf)
    np.minimum.at(lo, lab, pts)
    np.maximum.at(hi, lab, pts)
    return centroid, (lo + hi) / 2


def _peak_mb(fn: object, *args: object) -> float:
    tracemalloc.start()
    try:
        fn(*args)  # type: ignore[operator]
        return tracemalloc.get_traced_memory()[1] / 2**20
    finally:
        tracemalloc.stop()


def run(root: Path, runs: int) -> dict[str, object]:
    frames: list[KittiObjectFrame] = list(iter_object_frames(root))
    clouds = [f.points() for f in frames]
    params = LidarParams()
    for cloud in clouds:  # warm-up: imports, caches, allocator
        process(cloud, params)
    wall: list[float] = []
    cpu: list[float] = []
    stages: dict[str, list[float]] = {}
    faults0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(runs):
        for cloud in clouds:
            t0, c0 = time.perf_counter(), time.thread_time()
            result = process(cloud, params)
            wall.append((time.perf_counter() - t0) * 1e3)
            cpu.append((time.thread_time() - c0) * 1e3)
            for k, v in result.stage_ms.items():
                stages.setdefault(k, []).append(v)
    faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults0) / len(wall)
    truths = [frame_truth(frame, cloud, CRITERIA) for frame, cloud in zip(frames, clouds, strict=True)]
    ours = Report(CRITERIA)
    for truth, cloud in zip(truths, clouds, strict=True):
        add_clustered(ours, truth,
                      np.array([c.center[:2] for c in process(cloud, params).clusters]).reshape(-1, 2))
    base_wall: list[float] = []
    base_centroid, base_box = Report(CRITERIA), Report(CRITERIA)
    for truth, cloud in zip(truths, clouds, strict=True):
        xyz = cloud[:, :3].astype(np.float64)
        t0 = time.perf_counter()
        centroid, box = _baseline_centres(xyz)
        base_wall.append((time.perf_counter() - t0) * 1e3)
        add_clustered(base_centroid, truth, centroid)
        add_clustered(base_box, truth, box)
    biggest = max(clouds, key=len)
    overall = ours.summary()
    return {
        "p50_ms": round(float(np.median(wall)), 2),
        "p90_ms": round(float(np.percentile(wall, 90)), 2),
        "cpu_p50_ms": round(float(np.median(cpu)), 2),
        "baseline_p50_ms": round(float(np.median(base_wall)), 1),
        "recall": overall["clustered"],
        "baseline_recall": base_centroid.summary()["clustered"],
        "baseline_recall_box_centre": base_box.summary()["clustered"],
        "n_objects": overall["n"],
        "peak_mem_mb": round(_peak_mb(process, biggest, params), 1),
        "baseline_peak_mem_mb": round(
            _peak_mb(_baseline_centres, biggest[:, :3].astype(np.float64)), 1
        ),
        "page_faults_per_scan": round(faults, 1),
        "stage_p50_ms": {k: round(float(np.median(v)), 2) for k, v in stages.items()},
        "points_per_scan": int(np.median([len(c) for c in clouds])),
        "frames": len(frames),
        "runs": runs,
        "load_avg_1m": round(os.getloadavg()[0], 2),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=data_root() / "kitti" / "object")
    parser.add_argument("--runs", type=int, default=10, help="timed passes over the scans")
    parser.add_argument("--default-allocator", action="store_true",
                        help="leave glibc's malloc thresholds as they are")
    args = parser.parse_args(argv)
    if not args.root.is_dir():
        print(json.dumps({"error": f"no KITTI object folder at {args.root} (set SARBOT_DATA)"}))
        return 2
    # Tiny matrices everywhere: BLAS threads only spin; and the scans' temporaries are kept
    # mapped between scans. The service runs the same way.
    allocator_tuned = not args.default_allocator and keep_freed_memory()
    with threadpool_limits(limits=1, user_api="blas"):
        print(json.dumps({**run(args.root, args.runs), "allocator_tuned": allocator_tuned}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
