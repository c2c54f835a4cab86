"""Every tunable of the vision pipeline, validated once, shared by the pipeline, the service
and the evaluations (which build it without zenoh)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from services.vision.detector import DetectorConfig
from services.vision.floor import FloorConfig
from services.vision.frames import MAX_PIXELS
from services.vision.quality import QualityThresholds


class VisionParams(BaseModel):
    """The detector's, the floor's and the image quality's parameters.

    The service's settings hold them as ``params``, and each field, those of ``floor_config``
    and ``quality`` included, is also a setting by its own name (``--person-threshold 0.3``,
    ``SARBOT_MAX_TAPER=0.6``, ``services: {vision: {smoke_haze: 0.5}}``).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    threads: int = Field(
        default=1, ge=1, le=64,
        description="onnxruntime intra-op threads (1: beside the lidar and fusion services on "
                    "2 cores a second thread only contends; bench/pipeline.py frame p50 226 → 114 ms)")
    frame_budget_ms: float | None = Field(
        default=100.0, gt=0,
        description="a frame's time in the service (a 10 Hz camera's period): tiles and crops that "
                    "would end past it are shed and counted; none: every pass always runs, ms")
    input_pixels: int | None = Field(
        default=416 * 416, ge=32 * 32,
        description="the COCO model's whole-frame input holds about this many pixels at the "
                    "frame's aspect (multiples of 32) instead of a letterboxed square; none: square")
    score_threshold: float = Field(default=0.25, ge=0, le=1, description="detection score")
    person_threshold: float = Field(default=0.25, ge=0, le=1, description="score for persons")
    iou_threshold: float = Field(default=0.45, gt=0, le=1, description="NMS IoU")
    tiling: bool = Field(
        default=True,
        description="add square tiles on wide frames (5 more passes on KITTI; within frame_budget_ms)")
    tile_aspect: float = Field(default=2.0, ge=1, description="tile frames wider than this")
    tile_size: int | None = Field(default=None, ge=32, description="tile side in pixels")
    person_model: bool = Field(
        default=False,
        description="persons from the person model (the COCO model's give way); off by default "
                    "until the synthetic site's scenario table holds with it")
    person_model_threshold: float = Field(default=0.5, ge=0, le=1,
                                          description="the person model's score for a person")
    person_input_height: int = Field(default=640, ge=32, multiple_of=32,
                                     description="the person model's input rows (short side)")
    person_max_width: int = Field(default=2048, ge=32, multiple_of=32,
                                  description="the person model's most input columns (long side)")
    crops: bool = Field(
        default=True,
        description="detect persons again, with the person model, on enlarged crops around "
                    "person-sized LiDAR clusters (services/vision/crops.py)")
    crop_input: int = Field(default=160, ge=32, multiple_of=32,
                            description="the person model's input side on a crop, px")
    crop_int8: bool = Field(
        default=True,
        description="the crops run the person model in 8 bits where `sarbot models install` built it for "
                    "crop_input (services/vision/quantize.py: 21 → 12 ms a crop, KITTI's persons unchanged)")
    crop_threshold: float = Field(default=0.5, ge=0, le=1, description="the person model's score on a crop")
    crop_margin: float = Field(default=0.3, ge=0, le=2,
                               description="a crop adds this share of the cluster's image box each side")
    crop_min_side: int = Field(default=64, ge=16, description="a crop is at least this wide, px")
    crop_max_box: float = Field(
        default=150.0, gt=0,
        description="clusters whose image box is taller are left to the whole-frame pass, px")
    crop_max: int = Field(default=32, ge=1, le=64,
                          description="crops per frame at most (best size fit first)")
    crop_skip_seen: bool = Field(
        default=True, description="no crop for a cluster a whole-frame person box already covers")
    crop_seen_cover: float = Field(
        default=0.8, gt=0, le=1, description="a cluster's image box this much inside a box is covered")
    crop_agree: float | None = Field(
        default=0.0, ge=0,
        description="a crop's person counts only with its centre inside a person-sized cluster's image "
                    "box grown by this share of it each side (none: every box of the crop)")
    crop_stand_height: float | None = Field(
        default=1.8, gt=0,
        description="a standing cluster's crop holds a whole person standing there, this tall, m: the "
                    "LiDAR may see only their legs (none: the crop holds the cluster's own box)")
    look_floor: float = Field(
        default=0.02, gt=0, le=1,
        description="crop candidates down to this score say how person-like a cluster looked "
                    "(Detections.looks)")
    look_grow: float = Field(
        default=0.25, ge=0,
        description="a crop's weak person says how person-like a cluster looked with its centre inside the "
                    "cluster's image box grown by this share of it each side")
    crop_size_margin: float = Field(
        default=0.15, ge=0, le=1, description="the person size ranges are widened this much, m")
    crop_min_points: int = Field(default=10, ge=1, description="clusters with fewer points are not cropped")
    crop_max_age_s: float = Field(
        default=0.05, gt=0, description="clusters this close in stamp to the frame guide its crops, s")
    crop_wait_s: float = Field(
        default=0.2, ge=0,
        description="after the whole-frame pass, wait this long for the frame's clusters, s (wall clock)")
    floor: bool = Field(default=True, description="assess the floor and obstacles on it")
    lidar_floor: bool = Field(default=True, description="use LiDAR ground points for the floor")
    lidar_max_age_s: float = Field(default=0.5, gt=0, description="scan/frame stamp difference")
    camera_height_m: float | None = Field(
        default=None, gt=0, description="level floor this far below the camera, if no LiDAR plane")
    max_pixels: int = Field(default=MAX_PIXELS, ge=1024, description="larger frames are shrunk")
    floor_config: FloorConfig = Field(
        default_factory=FloorConfig, description="floor segmentation, shape and obstacles")
    quality: QualityThresholds = Field(
        default_factory=QualityThresholds, description="when a frame counts as degraded")

    def detector_config(self) -> DetectorConfig:
        """The detector's configuration: one threshold for persons, tiles only with ``tiling``."""
        return DetectorConfig(
            score_threshold=self.score_threshold,
            class_thresholds={"person": self.person_threshold},
            iou_threshold=self.iou_threshold, threads=self.threads,
            tile_aspect=self.tile_aspect if self.tiling else None,
            tile_size=self.tile_size, input_pixels=self.input_pixels,
        )

    def person_config(self) -> DetectorConfig:
        """The person model's configuration: its threshold, one whole-frame pass."""
        return DetectorConfig(score_threshold=self.person_model_threshold,
                              iou_threshold=self.iou_threshold, threads=self.threads,
                              tile_aspect=None)
