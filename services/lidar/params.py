"""Every tunable of the LiDAR stage, validated once, shared by the pipeline and the service."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, model_validator


class LidarParams(BaseModel):
    """Algorithm parameters (SI units, degrees only where the name says ``_deg``).

    Defaults suit a 3D LiDAR mounted level on the robot, x forward, z up (KITTI's velodyne
    frame). The service's settings hold them as ``params``, and each field is also a setting
    by its own name (``--eps 0.5``, ``SARBOT_EPS=0.5``, ``services: {lidar: {eps: 0.5}}``).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    # --- input bounds ----------------------------------------------------------------
    max_points: int = Field(
        default=250_000, ge=1000,
        description="larger clouds are randomly subsampled (seeded) to this many points first",
    )
    roi_x_min: float = Field(default=0.0, description="region of interest, sensor frame, m")
    roi_x_max: float = Field(default=40.0, description="region of interest, m")
    roi_y_min: float = Field(default=-20.0, description="region of interest, m")
    roi_y_max: float = Field(default=20.0, description="region of interest, m")
    roi_z_min: float = Field(default=-3.0, description="region of interest, m")
    roi_z_max: float = Field(default=4.0, description="region of interest, m")
    voxel_size: float = Field(default=0.1, gt=0, description="voxel grid for every later stage")
    seed: int = Field(default=0, description="seed of every random choice (RANSAC, subsampling)")

    # --- planes ----------------------------------------------------------------------
    plane_cell: float = Field(
        default=0.5, gt=0, description="planes are fit to the lowest/highest point per cell, m"
    )
    plane_threshold: float = Field(default=0.1, gt=0, description="RANSAC inlier distance, m")
    plane_iterations: int = Field(default=100, ge=1, le=10_000, description="RANSAC hypotheses")
    plane_max_tilt_deg: float = Field(
        default=15.0, ge=0, le=60, description="normal constraint: ground/ceiling tilt from z"
    )
    plane_min_inliers: int = Field(default=20, ge=3, description="cells a plane needs")
    plane_min_fraction: float = Field(
        default=0.1, ge=0, le=1, description="share of the occupied cells the ground needs"
    )
    ground_max_depth: float = Field(default=4.0, gt=0, description="ground at most this far below")
    ceiling_min_extent: float = Field(
        default=2.0, ge=0, description="ceiling inliers must span this much in x and in y, m"
    )
    ceiling_min_elevation_deg: float = Field(
        default=4.0, ge=0, lt=90,
        description="a ceiling's inliers are seen this far above the sensor's horizon (median), deg",
    )

    # --- clusters --------------------------------------------------------------------
    obstacle_min_height: float = Field(default=0.1, ge=0, description="above ground, m")
    obstacle_max_height: float = Field(default=3.0, gt=0, description="above ground, m")
    ground_max_rise: float = Field(
        default=0.5, ge=0, description="level surfaces up to this high count as ground, m"
    )
    ground_max_slope_deg: float = Field(
        default=15.0, ge=0, le=90, description="steepest surface that counts as ground"
    )
    eps: float = Field(default=0.8, gt=0, description="DBSCAN radius (paper 000), m")
    min_samples: int = Field(default=10, ge=1, description="DBSCAN core density, LiDAR points")
    cluster_voxel: float = Field(
        default=0.3, gt=0, description="points are merged to this grid (weighted) for DBSCAN"
    )
    recluster_eps: list[float] = Field(
        default_factory=lambda: [0.5, 0.4],
        description="finer radii, in turn, for clusters too big to be one object",
    )
    split_max_length: float = Field(default=6.5, gt=0, description="one object at most this long")
    split_max_width: float = Field(default=2.5, gt=0, description="one object at most this wide")
    group_gap: float = Field(
        default=0.4, ge=0, description="a ground-plan gap this wide splits a cluster (0: off), m"
    )
    group_min_share: float = Field(
        default=0.2, gt=0, le=0.5, description="each piece of a split holds this share"
    )
    dust_filter: bool = Field(
        default=True, description="drop faint lone returns near the sensor (smoke, dust)"
    )
    dust_max_range: float = Field(default=5.0, gt=0, description="airborne returns are this near, m")
    dust_max_intensity: float = Field(
        default=0.1, ge=0, description="airborne returns are at most this bright (0..1)"
    )
    dust_range_jump: float = Field(
        default=0.15, gt=0,
        description="a return this far in range from both ring neighbours is off a surface, m",
    )
    wall_removal: bool = Field(
        default=True, description="take wall points out before clustering (structure.py)"
    )
    wall_cell: float = Field(default=0.15, gt=0, description="bird's-eye cell of wall columns, m")
    wall_high: float = Field(
        default=2.2, gt=0, description="a column reaching this high above ground rises past view, m"
    )
    wall_min_drop: float = Field(
        default=0.5, gt=0, description="a wall's column reaches down at least this far, m"
    )
    wall_beyond: float = Field(
        default=0.5, gt=0, description="returns this far behind, under it: it hangs, no wall, m"
    )
    hang_split: bool = Field(
        default=True, description="split what stands on the floor off a tall hanging cluster"
    )
    hang_min_height: float = Field(
        default=2.2, gt=0, description="clusters reaching this high are checked for hanging parts, m"
    )
    hang_gap: float = Field(
        default=0.25, gt=0, description="free height under a point that makes it hang, m"
    )
    bridge_height: float = Field(
        default=0.3, ge=0,
        description="clusters too big for one object are re-clustered above this height "
                    "(people.py; 0: off), m",
    )
    occluder_min_bottom: float = Field(
        default=0.5, gt=0, description="clusters whose lowest point is this high are checked for occlusion, m"
    )
    occluder_margin: float = Field(default=0.3, gt=0, description="an occluder is this much nearer, m")
    occluder_rings: float = Field(
        default=1.5, gt=0, description="an occluder lies within this many ring spacings under the cluster"
    )
    occluder_min_points: int = Field(default=3, ge=1, description="points that make a cluster occluded")
    people_split: bool = Field(
        default=True, description="split people standing together at the valleys of their tops (people.py)"
    )
    people_bin: float = Field(default=0.1, gt=0, description="slice of the top profile along a group, m")
    people_smooth: int = Field(
        default=2, ge=0,
        description="gaps and spikes of the top profile narrower than this many slices are removed",
    )
    people_min_top: float = Field(
        default=1.0, gt=0, description="each person's top reaches this high above the ground, m"
    )
    people_max_top: float = Field(default=2.2, gt=0, description="taller clusters are not split, m")
    people_max_bottom: float = Field(
        default=0.5, gt=0, description="a group's lowest point is at most this high above the ground, m"
    )
    people_min_length: float = Field(
        default=0.7, gt=0, description="shorter clusters (and pieces) are not split, m"
    )
    people_max_length: float = Field(default=4.0, gt=0, description="longer clusters are not split, m")
    people_max_piece: float = Field(
        default=1.2, gt=0, description="a piece at most this long and a person's height is a person, m"
    )
    people_max_other: float = Field(
        default=2.0, gt=0, description="a split is undone if any piece is longer than this, m"
    )
    people_min_people: int = Field(
        default=2, ge=1, description="a split is kept if this many pieces are person-sized"
    )
    people_min_dip: float = Field(
        default=0.2, gt=0, description="both tops stand this high above the valley between them, m"
    )
    people_min_separation: float = Field(
        default=0.4, gt=0, description="two tops at least this far apart along the group, m"
    )
    people_min_points: int = Field(default=10, ge=1, description="LiDAR points on each side of a cut")
    wall_band: float = Field(default=0.12, gt=0, description="half thickness of a wall's face, m")
    wall_min_length: float = Field(default=1.5, gt=0, description="shortest wall run, m")
    wall_max_gap: float = Field(default=1.0, gt=0, description="a gap this long ends a run, m")
    wall_min_points: int = Field(default=15, ge=2, description="bird's-eye cells a wall run holds")
    wall_max_count: int = Field(default=16, ge=1, description="walls looked for per scan")
    wall_iterations: int = Field(default=100, ge=1, le=10_000, description="RANSAC per wall")
    cluster_min_points: int = Field(default=10, ge=1, description="filter: fewer points dropped")
    cluster_max_points: int = Field(default=50_000, ge=1, description="filter: more dropped")
    cluster_max_length: float = Field(default=12.0, gt=0, description="filter: longer dropped")
    cluster_max_height: float = Field(default=4.0, gt=0, description="filter: taller dropped")
    cluster_max_range: float = Field(default=60.0, gt=0, description="filter: farther dropped")

    # --- box centre ------------------------------------------------------------------
    lshape_angle_step_deg: float = Field(
        default=1.0, gt=0, le=5, description="finest step of the L-shape orientation search"
    )
    vehicle_length: float = Field(default=3.9, gt=0, description="typical vehicle length, m")
    vehicle_width: float = Field(default=1.6, gt=0, description="typical vehicle width, m")
    vehicle_min_height: float = Field(default=1.0, ge=0, description="shortest vehicle, m")
    vehicle_max_height: float = Field(default=2.4, gt=0, description="tallest vehicle, m")
    vehicle_min_visible: float = Field(
        default=1.2, gt=0, description="a cluster showing less is not completed to a vehicle, m"
    )

    # --- slope and grid (paper 004) --------------------------------------------------
    normal_cell: float = Field(default=0.4, gt=0, description="cell of the local plane fits, m")
    max_slope_deg: float = Field(default=25.0, ge=0, le=90, description="steeper is untraversable")
    obstacle_height: float = Field(default=0.25, gt=0, description="taller blocks the robot, m")
    robot_height: float = Field(default=0.6, gt=0, description="points above this pass overhead")
    grid_resolution: float = Field(default=0.2, gt=0, description="m per cell")
    safety_radius: float = Field(
        default=0.5, ge=0, description="the robot's own footprint: returns inside are ignored"
    )

    # --- hazards ---------------------------------------------------------------------
    path_length: float = Field(default=8.0, gt=0, description="path ahead checked, m")
    path_half_width: float = Field(default=0.5, gt=0, description="half the corridor width, m")
    min_clearance: float = Field(default=1.0, gt=0, description="lower overhead is a hazard, m")
    ceiling_drop: float = Field(
        default=0.3, gt=0, description="structure this far below the ceiling counts as fallen, m"
    )
    overhang_min_gap: float = Field(
        default=0.4, gt=0, description="free space under a structure that makes it overhead, m"
    )
    hole_depth: float = Field(default=0.3, gt=0, description="returns this far below ground, m")
    hole_min_length: float = Field(default=0.5, gt=0, description="shortest ground gap, m")
    vertical_resolution_deg: float = Field(
        default=2.0, gt=0, description="angle between LiDAR rings: sets the expected ground gaps"
    )

    @property
    def roi_x(self) -> tuple[float, float]:
        return (self.roi_x_min, self.roi_x_max)

    @property
    def roi_y(self) -> tuple[float, float]:
        return (self.roi_y_min, self.roi_y_max)

    @property
    def roi_z(self) -> tuple[float, float]:
        return (self.roi_z_min, self.roi_z_max)

    @model_validator(mode="after")
    def _ranges(self) -> LidarParams:
        for axis, (lo, hi) in zip("xyz", (self.roi_x, self.roi_y, self.roi_z), strict=True):
            if not lo < hi:
                raise ValueError(f"roi_{axis}_min ({lo}) must be below roi_{axis}_max ({hi})")
        if any(not 0 < e < self.eps for e in self.recluster_eps):
            raise ValueError("recluster_eps must be positive radii smaller than eps")
        if self.obstacle_min_height >= self.obstacle_max_height:
            raise ValueError("obstacle_min_height must be below obstacle_max_height")
        return self
