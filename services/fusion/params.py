"""Every tunable of the fusion stage, validated once, shared by the algorithms and the service."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, model_validator


class FusionParams(BaseModel):
    """Algorithm parameters (SI units; angles in radians unless the name says ``_deg``).

    The service's settings hold them as ``params``, and each field is also a setting by its
    own name (``--sync-slop 0.03``, ``SARBOT_OPEN_THRESHOLD=0.5``, a config file section).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    # --- time synchronisation -----------------------------------------------------------
    frame_period: float = Field(default=0.1, gt=0, description="camera/LiDAR frame period, s")
    sync_slop: float | None = Field(
        default=None, gt=0, description="max |stamp difference| of a pair, s (default: half a period)"
    )
    sync_timeout: float = Field(
        default=0.3, gt=0, description="wait this long (wall clock) for a frame, then fuse without it"
    )
    sync_buffer_s: float = Field(default=2.0, gt=0, description="keep this much of each stream, s")
    odom_buffer_s: float = Field(default=10.0, gt=0, description="odometry history kept, s")
    odom_max_gap: float = Field(
        default=0.5, gt=0, description="hold the pose this long past the newest odometry, s"
    )
    odom_max_speed: float = Field(default=3.0, gt=0, description="faster is a jump, m/s")
    odom_max_yaw_rate: float = Field(default=6.0, gt=0, description="faster is a jump, rad/s")

    # --- camera × 3D LiDAR --------------------------------------------------------------
    min_iou: float = Field(default=0.15, ge=0, le=1, description="a match needs this IoU")
    centre_weight: float = Field(
        default=0.05, ge=0, le=1,
        description="paper 000's nearest-to-centre rule: cost per box diagonal of centre offset",
    )
    behind_tol_m: float = Field(
        default=1.0, gt=0,
        description="a cluster whose closest point is this much deeper than where a box's bottom edge "
                    "meets the ground (or behind_tol_share of that depth) is behind its object: no match, m")
    behind_tol_share: float = Field(default=0.3, gt=0, description="see behind_tol_m")
    min_depth: float = Field(default=0.1, gt=0, description="camera near plane for projection, m")
    size_tolerance: float = Field(
        default=0.02, ge=0, le=0.5,
        description="detections for another image size are rescaled if the aspect matches this well",
    )
    degraded_reasons: list[str] = Field(
        default_factory=lambda: ["dark", "smoke"],
        description="image-quality reasons that make the camera blind",
    )
    camera_only_max_range: float = Field(
        default=40.0, gt=0, description="camera-only objects farther than this are dropped, m"
    )
    camera_half_depth: dict[str, float] = Field(
        default_factory=lambda: {"person": 0.2, "bicycle": 0.6, "motorbike": 0.6, "car": 1.2,
                                 "truck": 2.0, "bus": 2.5},
        description="camera only: the centre lies this far behind the box's bottom edge, m",
    )
    camera_default_half_depth: float = Field(default=0.3, ge=0, description="other labels, m")

    frustum_search: bool = Field(
        default=False,
        description="a camera person box no cluster explains is searched in the raw scan for a "
                    "person-shaped group (services/fusion/frustum.py); off: no KITTI gain since the "
                    "LiDAR splits people standing together, live cost unmeasured (docs/benchmarks.md)")
    frustum_core: float = Field(
        default=0.6, gt=0, le=1,
        description="the search takes the points in this central share of the box's columns")
    frustum_rematch: bool = Field(
        default=False,
        description="also search for a person box matched to a cluster of no person's size or "
                    "frustum_wide times its width, only inside that cluster")
    frustum_wide: float = Field(
        default=1.8, gt=1,
        description="with frustum_rematch, also a cluster whose image box is this many times wider than "
                    "the person box (it holds more than this person)")
    frustum_gap: float = Field(
        default=0.5, gt=0, description="points farther apart along the ray are different objects, m")
    frustum_min_height: float = Field(
        default=0.15, ge=0, description="points this near the ground plane are ground, m")

    # --- LiDAR-only classes and victims ---------------------------------------------------
    person_min_height: float = Field(default=0.9, gt=0, description="standing person, m")
    person_max_height: float = Field(default=2.1, gt=0, description="standing person, m")
    person_max_footprint: float = Field(default=1.2, gt=0, description="standing: longest side, m")
    lying_max_height: float = Field(
        default=0.4, gt=0,
        description="lying person: top above floor (on the back ~0.25, on the side ~0.45 in the margin), m",
    )
    lying_min_length: float = Field(default=1.0, gt=0, description="lying person, m")
    lying_max_length: float = Field(default=2.3, gt=0, description="lying person, m")
    lying_max_width: float = Field(default=1.0, gt=0, description="lying person, m")
    lying_min_width: float = Field(
        default=0.15, ge=0,
        description="lying person: narrower clusters are a kerb's or a wall's foot, not a body, m")
    lying_max_range: float = Field(
        default=10.0, gt=0,
        description="lying person: farther clusters are no body: a 2° LiDAR's rings lie 0.35 m apart "
                    "there, a body on its side's height, so at most one ring crosses it, m")
    min_points: int = Field(default=10, ge=1, description="fewer points: too sparse to classify")
    victim_min_confidence: float = Field(
        default=0.5, ge=0, le=1, description="LiDAR-only clusters this person-like are possible victims"
    )
    unconfirmed_victim_factor: float = Field(
        default=0.6, ge=0, le=1,
        description="person shapes the camera saw whole, unoccluded, big enough and standing, without a "
                    "person box, keep this share of confidence (less detectable ones keep more)",
    )
    look_max_score: float | None = Field(
        default=0.1, ge=0, le=1,
        description="a standing person shape the camera examined on a LiDAR-guided crop (Detections.looks) "
                    "where the person model scored less than this is no possible victim: the camera "
                    "looked closely and saw no one (none: looks are ignored)")
    look_min_iou: float = Field(
        default=0.5, gt=0, le=1,
        description="a look belongs to the cluster whose projected image box overlaps it this much")
    look_keep_s: float = Field(
        default=1.0, ge=0,
        description="a look that saw no person holds for the cluster's track this long (sensor time), "
                    "while the frame budget lets the crops take turns; 0: a scan's own look only, s")
    detect_min_size: float = Field(
        default=0.03, gt=0, le=1,
        description="a person's image box smaller than this share of the image's longer side: "
                    "the detector cannot find it, so its silence says nothing",
    )
    detect_full_size: float = Field(
        default=0.1, gt=0, le=1,
        description="a person's image box from this share of the image's longer side on: big enough to find",
    )
    lying_detectability: float = Field(
        default=0.3, ge=0, le=1,
        description="how often a COCO person detector finds a lying body it would find standing",
    )
    min_thickness: float = Field(
        default=0.08, ge=0, description="thinner clusters are surfaces (wall pieces, panels), m"
    )
    structure_min_height: float = Field(
        default=2.2, gt=0, description="clusters this tall are walls/structure, not obstacles, m"
    )
    overhead_min_bottom: float = Field(
        default=0.8, gt=0,
        description="clusters whose lowest point is this high above the ground hang overhead: structure, m",
    )
    edge_min_extent: float = Field(
        default=0.5, gt=0,
        description="clusters thin both ways and this tall are a vertical edge (jamb, wall end), m",
    )
    structure_min_length: float = Field(
        default=4.5, gt=0, description="clusters this long are walls/structure, not obstacles, m"
    )

    # --- openings (paper 001) -------------------------------------------------------------
    open_threshold: float = Field(default=0.4, gt=0, description="eq. 8: OPEN if a difference exceeds")
    state_rule: str = Field(
        default="wall_line",
        description="'paper': eq. 8 on the span means; 'wall_line': depth behind the neighbours' wall",
    )
    wall_tolerance: float = Field(default=0.06, gt=0, description="a beam this near the wall is on it, m")
    recess_min: float = Field(
        default=0.025, gt=0, description="a closed leaf set back this much shows its edges, m"
    )
    robot_width: float | None = Field(
        default=None, gt=0, description="passable if wider (default: the calibration's robot_width), m"
    )
    passage_margin: float = Field(default=0.05, ge=0, description="clearance each side, m")
    gap_min_width: float = Field(
        default=0.35, gt=0, description="wall gaps (and closed doors) narrower are ignored, m"
    )
    gap_max_width: float = Field(default=2.5, gt=0, description="wall gaps wider are ignored, m")
    gap_min_wall_beams: int = Field(default=4, ge=2, description="wall beams needed each side of a gap")
    gap_min_wall_length: float = Field(
        default=0.5, gt=0, description="straight wall needed each side of a gap, m"
    )
    gaps_all_round: bool = Field(
        default=True, description="look for wall gaps and closed doors in the whole scan, not only in view"
    )
    jamb_tolerance: float = Field(
        default=0.02, gt=0, description="a beam this near the wall line is on the wall at a jamb, m"
    )
    edge_max_spacing: float = Field(
        default=0.15, gt=0,
        description="beams farther apart along the wall at a jamb: too oblique (each edge is off by half), m",
    )
    recess_max: float = Field(
        default=0.12, gt=0, description="a closed leaf lies at most this far behind its wall's face, m"
    )
    closed_max_width: float = Field(default=1.6, gt=0, description="wider recesses are not a door, m")
    opening_kinds: list[str] = Field(
        default_factory=lambda: ["door", "window"], description="detection roles whose state is checked"
    )

    # --- tracking and reports ------------------------------------------------------------
    gate: float = Field(default=1.0, gt=0, description="track gating distance, m")
    min_hits: int = Field(default=3, ge=1, description="observations before a track is confirmed")
    max_age: float = Field(default=2.0, gt=0, description="unseen this long (sensor time), dropped, s")
    smoothing: float = Field(default=0.5, gt=0, le=1, description="weight of a new position")
    state_hits: int = Field(default=2, ge=1, description="an opening's new state must repeat")
    report_width_change: float = Field(
        default=0.03, gt=0, description="an opening is reported again when its width moves this much, m"
    )
    hazard_gate: float = Field(default=1.5, gt=0, description="hazard tracks gating, m")
    inaccessible_ahead: float = Field(
        default=1.5, ge=0, description="an inaccessible area is reported this far ahead, m"
    )
    inaccessible_spacing: float = Field(
        default=2.0, gt=0, description="report again after moving this far while still blocked, m"
    )
    crop_margin: float = Field(default=0.15, ge=0, le=1, description="victim crop margin, share of box")
    crop_quality: int = Field(default=85, ge=10, le=100, description="victim crop JPEG quality, at most")
    crop_better: float = Field(
        default=1.2, ge=1,
        description="a victim's picture is replaced by one this much better (box area × score)")
    crop_max_side: int = Field(default=320, ge=32, le=4096, description="victim crop longest side, px")
    crop_max_bytes: int = Field(
        default=30 * 1024, ge=1024, le=30 * 1024, description="victim crop JPEG size limit, bytes")

    # --- victims: candidate → confirmed → withdrawn (services/fusion/victims.py) ----------
    victim_gate: float = Field(
        default=0.9, gt=0, description="a sighting this near a victim's place is of it (bird's eye), m")
    contradict_gate: float = Field(
        default=0.5, gt=0, description="another object this near a victim's place contradicts it, m")
    confirm_person_share: float = Field(
        default=0.7, gt=0, le=1,
        description="confirmed only if at least this share of a track's sightings saw a person")
    confirm_camera_hits: int = Field(
        default=2, ge=1, description="confirmed by this many scans with a person box a cluster agrees with")
    confirm_camera_many: int = Field(
        default=10, ge=1,
        description="this many person boxes a cluster agrees with, from confirm_viewpoints places, confirm "
                    "at confirm_camera_share")
    confirm_camera_share: float = Field(
        default=0.4, gt=0, le=1,
        description="the person share that confirm_camera_many agreements need (below confirm_person_share)")
    confirm_scans: int = Field(
        default=6, ge=1,
        description="or by this many person-shaped sightings from confirm_viewpoints places")
    confirm_viewpoints: int = Field(
        default=2, ge=1, description="distinct viewpoints for a LiDAR-only confirmation")
    viewpoint_spacing: float = Field(
        default=1.0, gt=0, description="robot positions this far apart are distinct viewpoints, m")
    clear_view: float = Field(
        default=0.8, ge=0, le=1,
        description="a usable camera this sure to box a person there that boxes none contradicts")
    close_range: float = Field(
        default=10.0, gt=0, description="a LiDAR view this near shows a standing person's full height, m")
    lying_close_range: float = Field(
        default=5.0, gt=0, description="a LiDAR-only lying shape is confirmed only once seen this near, m")
    standing_min_height: float = Field(
        default=1.3, gt=0, description="a near LiDAR-only standing shape lower than this is no person, m")
    look_person_score: float = Field(
        default=0.25, ge=0, le=1, description="a close look this person-like counts for a victim's place")
    look_deny_min: int = Field(
        default=20, ge=1,
        description="a place the camera looked at closely this often, person-like in under look_deny_share "
                    "of the looks, is no victim (withdrawn, a confirmed one too unless a person box agreed)")
    look_deny_share: float = Field(default=0.05, ge=0, le=1, description="see look_deny_min")
    withdraw_window: int = Field(
        default=15, ge=2, le=256, description="a candidate is judged on its last this many sightings")
    withdraw_person_share: float = Field(
        default=0.2, ge=0, lt=1, description="withdrawn when the recent person share falls below this")
    outdoor_labels: list[str] = Field(
        default_factory=lambda: ["vehicle", "cyclist", "car", "truck", "bus", "train", "bicycle",
                                 "motorbike", "motorcycle", "aeroplane", "airplane", "boat"],
        description="labels that cannot be inside a building: reported as 'obstacle' where a ceiling is seen")
    ceiling_min_height: float = Field(
        default=1.9, gt=0, description="a ring of returns this high above the ground is a ceiling's, m")
    ceiling_ring_max_extent: float = Field(
        default=0.15, gt=0, description="a ceiling ring is no thicker than this (vertically), m")
    ceiling_ring_min_length: float = Field(
        default=1.5, gt=0, description="a ceiling ring is at least this long, m")
    ceiling_min_elevation_deg: float = Field(
        default=4.0, ge=0, lt=90,
        description="a ceiling ring is seen at least this far above the LiDAR's horizon, deg")
    ceiling_min_scans: int = Field(
        default=3, ge=1, description="indoors once this many scans within indoor_hold_s saw a ceiling")
    indoor_hold_s: float = Field(
        default=5.0, gt=0, description="a ceiling seen this recently (sensor time) means indoors, s")
    image_buffer: int = Field(default=8, ge=1, le=64, description="camera frames kept for crops")

    @model_validator(mode="after")
    def _check(self) -> FusionParams:
        if self.state_rule not in ("paper", "wall_line"):
            raise ValueError("state_rule must be 'paper' or 'wall_line'")
        if self.person_min_height >= self.person_max_height:
            raise ValueError("person_min_height must be below person_max_height")
        if self.lying_min_length >= self.lying_max_length:
            raise ValueError("lying_min_length must be below lying_max_length")
        if self.gap_min_width >= self.gap_max_width:
            raise ValueError("gap_min_width must be below gap_max_width")
        if self.detect_min_size >= self.detect_full_size:
            raise ValueError("detect_min_size must be below detect_full_size")
        if self.recess_min >= self.recess_max:
            raise ValueError("recess_min must be below recess_max")
        return self

    def slop(self) -> float:
        """Pairing tolerance: the setting, else half a frame period."""
        return self.sync_slop if self.sync_slop is not None else self.frame_period / 2.0
