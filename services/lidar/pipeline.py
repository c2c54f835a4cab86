"""The whole LiDAR stage on one scan: points in, clusters, planes, hazards and grid out.

Order (each stage timed into ``stage_ms``):

1. ``prep``: finite points inside the region of interest and outside the safety radius
   (the robot's own body), at most ``max_points`` of them (seeded random subsample),
   merged to a ``voxel_size`` grid;
2. ``normals``: per-point normals and slope (paper 004, eq. 1);
3. ``planes``: ground (RANSAC with a normal constraint on the lowest points), ceiling;
4. ``cluster``: obstacle points (above the ground, not level ground) → DBSCAN hierarchy,
   people standing together split one per person (``people.py``);
5. ``boxes``: per-cluster geometry and box centre, filtered by size and points (paper 002);
6. ``grid``: traversability grid (paper 004);
7. ``hazards``: low clearance, collapsed ceiling, holes, steep ground on the path ahead.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from common.messages import Cluster, Clusters, Hazard, Header, Plane, TraversabilityGrid
from services.lidar import hazards as hz
from services.lidar.boxes import describe_all
from services.lidar.cloud import (
    airborne_returns,
    crop,
    subsample,
    voxel_downsample,
    xyz_view,
)
from services.lidar.cluster import cluster_points, compact
from services.lidar.ground import PlaneFit, find_ceiling, find_ground
from services.lidar.params import LidarParams
from services.lidar.people import occluded_below, split_bridges, split_people
from services.lidar.slope import GridSpec, classify, point_normals, slope_deg, traversability
from services.lidar.structure import column_means, fit_walls, hanging_points, near_walls, tall_points

#: What became of an input point (:attr:`LidarResult.fate`, with ``process(..., trace=True)``):
#: the step that removed it, or ``clustered`` (it reached DBSCAN's clusters; the box
#: filters may still drop its cluster).
FATES = ("outside the region", "subsampled", "dust filter", "no ground", "ground",
         "above obstacle_max_height", "ceiling", "wall removal", "DBSCAN noise", "clustered")
_FATE = {name: code for code, name in enumerate(FATES)}


@dataclass
class LidarResult:
    """What one scan yields; ``note`` says why something is missing (no points, no ground)."""

    clusters: list[Cluster]
    ground: PlaneFit | None
    ceiling: PlaneFit | None
    hazards: list[Hazard]
    hazards_known: bool
    grid: np.ndarray
    grid_spec: GridSpec
    n_input: int
    n_roi: int  # finite points in the region of interest
    n_used: int  # of those, kept (fewer than n_roi when the max_points cap subsampled)
    note: str = ""
    stage_ms: dict[str, float] = field(default_factory=dict)
    fate: np.ndarray | None = None  # per input point, an index into FATES (trace=True only)


class _Timer:
    def __init__(self) -> None:
        self.ms: dict[str, float] = {}

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.ms[name] = (time.perf_counter() - t0) * 1000.0


def _empty(spec: GridSpec, n_input: int, n_roi: int, n_used: int, note: str,
           ms: dict[str, float], ceiling: PlaneFit | None = None) -> LidarResult:
    grid = np.full((spec.rows, spec.cols), TraversabilityGrid.UNKNOWN, dtype=np.uint8)
    return LidarResult([], None, ceiling, [], False, grid, spec, n_input, n_roi, n_used, note, ms)


def process(points: np.ndarray, params: LidarParams | None = None, *,
            trace: bool = False) -> LidarResult:
    """Run the stage on an N×3 or N×4 float array (sensor frame); never raises on content.

    ``trace`` records in :attr:`LidarResult.fate` which step removed each input point, so
    an evaluation can say why an object was lost (costs a few array passes; off in service).

    Shape errors (not N×3/N×4, not numeric) raise ValueError; empty clouds, NaN/inf points,
    too few points and clouds without a ground give an empty result with hazards unknown
    and a ``note`` saying why.
    """
    p = params or LidarParams()
    timer = _Timer()
    spec = GridSpec.covering(p.roi_x, p.roi_y, p.grid_resolution)
    with timer.stage("prep"):
        xyz = xyz_view(points)
        n_input = len(xyz)
        keep = np.flatnonzero(crop(xyz, p.roi_x, p.roi_y, p.roi_z, p.safety_radius))
        n_roi = len(keep)
        picked = subsample(len(keep), p.max_points, p.seed)
        if picked is not None:
            keep = keep[picked]
        # np.take and np.compress: several times faster than fancy and mask indexing of rows
        raw = np.take(xyz, keep, axis=0).astype(np.float64)
        airborne = _airborne(raw, np.asarray(points), keep, p)
        raw = np.compress(~airborne, raw, axis=0)
        vox = voxel_downsample(raw, p.voxel_size)
    fate = _prep_fates(n_input, xyz, keep, airborne, p) if trace else None
    if len(raw) < 3:
        return _traced(_empty(spec, n_input, n_roi, len(raw),
                              "fewer than 3 finite points in the region", timer.ms), fate)
    pts = vox.points
    with timer.stage("normals"):
        steepness = 90.0 - slope_deg(point_normals(pts, p.normal_cell))
        level = np.nan_to_num(steepness, nan=90.0) < p.ground_max_slope_deg
    with timer.stage("planes"):
        ground = find_ground(
            pts, cell=p.plane_cell, threshold=p.plane_threshold, iterations=p.plane_iterations,
            max_tilt_deg=p.plane_max_tilt_deg, min_inliers=p.plane_min_inliers,
            min_fraction=p.plane_min_fraction, max_depth=p.ground_max_depth, seed=p.seed,
        )
        ceiling = find_ceiling(
            pts, level, ground, cell=p.plane_cell, threshold=p.plane_threshold,
            iterations=p.plane_iterations, max_tilt_deg=p.plane_max_tilt_deg,
            min_inliers=p.plane_min_inliers, min_extent=p.ceiling_min_extent,
            min_elevation_deg=p.ceiling_min_elevation_deg, seed=p.seed,
        )
    if ground is None:
        return _traced(_empty(spec, n_input, n_roi, len(raw),
                              "no ground plane: objects and hazards unknown", timer.ms, ceiling),
                       fate, keep[~airborne], np.full(len(pts), _FATE["no ground"]), vox.inverse)
    heights = ground.height(pts)
    ground_like = (heights < p.obstacle_min_height) | ((heights < p.ground_max_rise) & level)
    ground_like &= heights >= -p.hole_depth  # returns from inside a hole are not floor
    with timer.stage("cluster"):
        obstacle = ~ground_like & (heights < p.obstacle_max_height)
        ceiling_heights = None if ceiling is None else ceiling.height(pts)
        vox_fate = None
        if trace:
            vox_fate = np.where(ground_like, _FATE["ground"], _FATE["above obstacle_max_height"])
        if ceiling_heights is not None:
            obstacle &= ceiling_heights < -p.plane_threshold
        if vox_fate is not None:
            vox_fate[~ground_like & ~obstacle & (heights < p.obstacle_max_height)] = _FATE["ceiling"]
        if p.wall_removal:
            wall = _walls(pts, heights, obstacle, ceiling_heights, p)
            if vox_fate is not None:
                vox_fate[obstacle & wall] = _FATE["wall removal"]
            obstacle &= ~wall
        idx = np.flatnonzero(obstacle)
        obstacle_pts = np.take(pts, idx, axis=0)
        obstacle_weights = vox.counts[idx].astype(np.float64)
        labels = np.full(len(pts), -1, dtype=np.intp)
        labels[idx] = _cluster(obstacle_pts, obstacle_weights, p)
        if p.hang_split:
            labels[idx] = _split_hanging(obstacle_pts, heights[idx], obstacle_weights,
                                         labels[idx], p)
        labels[idx] = split_bridges(obstacle_pts, heights[idx], obstacle_weights, labels[idx], p)
        if p.people_split:
            labels[idx] = split_people(obstacle_pts, heights[idx], obstacle_weights, labels[idx], p)
    with timer.stage("boxes"):
        hidden = occluded_below(pts, heights, labels, ~ground_like, p)
        clusters = describe_all(pts, vox.counts.astype(np.float64), labels, raw,
                                labels[vox.inverse], heights, p, hidden)
    with timer.stage("grid"):
        classes = classify(
            pts, heights, ground_like, steepness, spec, obstacle_height=p.obstacle_height,
            robot_height=p.robot_height, max_slope_deg=p.max_slope_deg, hole_depth=p.hole_depth,
        )
        grid = traversability(pts, classes, spec, p.safety_radius)
    with timer.stage("hazards"):
        found = hz.detect(pts, heights, labels, classes, ground, ceiling, p)
    result = LidarResult(clusters, ground, ceiling, found, True, grid, spec, n_input, n_roi,
                         len(raw), "", timer.ms)
    if vox_fate is not None:
        vox_fate[obstacle] = np.where(labels[obstacle] >= 0, _FATE["clustered"], _FATE["DBSCAN noise"])
        return _traced(result, fate, keep[~airborne], vox_fate, vox.inverse)
    return result


def _prep_fates(n_input: int, xyz: np.ndarray, keep: np.ndarray, airborne: np.ndarray,
                p: LidarParams) -> np.ndarray:
    """Per input point: outside the region, subsampled away, or a dust return; the points
    that went on are marked later (``_traced``)."""
    fate = np.full(n_input, _FATE["outside the region"], dtype=np.int8)
    fate[crop(xyz, p.roi_x, p.roi_y, p.roi_z, p.safety_radius)] = _FATE["subsampled"]
    fate[keep[airborne]] = _FATE["dust filter"]
    return fate


def _traced(result: LidarResult, fate: np.ndarray | None, kept: np.ndarray | None = None,
            vox_fate: np.ndarray | None = None, inverse: np.ndarray | None = None) -> LidarResult:
    """``result`` with its per-point fates: the voxels' fates given to their points."""
    if fate is not None and kept is not None and vox_fate is not None and inverse is not None:
        fate[kept] = vox_fate[inverse]
    result.fate = fate
    return result


def _airborne(raw: np.ndarray, points: np.ndarray, keep: np.ndarray, p: LidarParams) -> np.ndarray:
    """Which of the kept points ``raw`` (``points[keep]``) are smoke or dust returns
    (``cloud.airborne_returns``); none without an intensity column or with ``dust_filter`` off."""
    if not p.dust_filter or points.shape[1] < 4 or len(keep) == 0:
        return np.zeros(len(keep), dtype=bool)
    return airborne_returns(raw, np.nan_to_num(points[:, 3][keep].astype(np.float64), nan=1.0),
                            max_range=p.dust_max_range, max_intensity=p.dust_max_intensity,
                            ring_spacing_deg=p.vertical_resolution_deg,
                            range_jump=p.dust_range_jump)


def _cluster(pts: np.ndarray, weights: np.ndarray, p: LidarParams) -> np.ndarray:
    """``cluster.cluster_points`` with the stage's parameters."""
    return cluster_points(
        pts, weights, eps=p.eps, min_samples=p.min_samples, voxel=p.cluster_voxel,
        recluster_eps=p.recluster_eps, max_length=p.split_max_length,
        max_width=p.split_max_width, group_gap=p.group_gap, group_min_share=p.group_min_share,
    )


def _split_hanging(pts: np.ndarray, heights: np.ndarray, weights: np.ndarray, labels: np.ndarray,
                   p: LidarParams) -> np.ndarray:
    """Labels with each tall cluster's hanging part (``structure.hanging_points``) kept as
    that cluster and what stands on the floor under and beside it clustered anew."""
    hang = hanging_points(heights, pts[:, :2], labels, min_height=p.hang_min_height, gap=p.hang_gap,
                          cell=p.cluster_voxel)
    if not hang.any():
        return labels
    tall = np.zeros(int(labels.max()) + 2, dtype=bool)  # by label + 1: noise is row 0
    tall[labels[hang] + 1] = True
    rest = tall[labels + 1] & ~hang
    out = labels.copy()
    if rest.any():
        sub = _cluster(np.compress(rest, pts, axis=0), np.compress(rest, weights), p)
        out[rest] = np.where(sub >= 0, sub + int(labels.max()) + 1, -1)
    return compact(out)


def _walls(pts: np.ndarray, heights: np.ndarray, obstacle: np.ndarray,
           ceiling_heights: np.ndarray | None, p: LidarParams) -> np.ndarray:
    """Mask of the obstacle points on walls (structure.py)."""
    solid = (heights >= p.obstacle_min_height) & (heights < p.obstacle_max_height)
    tall = tall_points(pts, heights, obstacle, solid, ceiling_heights, cell=p.wall_cell,
                       high=p.wall_high, min_drop=p.wall_min_drop, beyond=p.wall_beyond,
                       resolution_deg=p.vertical_resolution_deg)
    columns = column_means(np.compress(tall, pts[:, :2], axis=0), p.wall_cell)
    walls = fit_walls(columns, band=p.wall_band, min_length=p.wall_min_length,
                      max_gap=p.wall_max_gap, min_points=p.wall_min_points,
                      max_walls=p.wall_max_count, iterations=p.wall_iterations, seed=p.seed)
    out = np.zeros(len(pts), dtype=bool)
    if walls:
        idx = np.flatnonzero(obstacle)
        out[idx] = near_walls(np.take(pts[:, :2], idx, axis=0), walls, p.wall_band)
    return out


def _plane(fit: PlaneFit | None) -> Plane | None:
    if fit is None:
        return None
    n = fit.normal
    return Plane(normal=(float(n[0]), float(n[1]), float(n[2])), d=fit.d, inliers=fit.inliers)


def to_messages(result: LidarResult, header: Header, params: LidarParams) -> tuple[
    Clusters, TraversabilityGrid
]:
    """The two messages the service publishes for one scan (same header)."""
    clusters = Clusters(
        header=header, ground=_plane(result.ground), ceiling=_plane(result.ceiling),
        clusters=result.clusters, hazards=result.hazards, hazards_known=result.hazards_known,
        n_input_points=result.n_input, stage_ms=dict(result.stage_ms),
    )
    spec = result.grid_spec
    grid = TraversabilityGrid(
        header=header, resolution=spec.resolution, origin_x=spec.origin_x,
        origin_y=spec.origin_y, safety_radius=params.safety_radius, cells=result.grid,
    )
    return clusters, grid
