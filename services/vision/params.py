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

    threads: int = Field(default=2, ge=1, le=64, description="onnxruntime intra-op threads")
    score_threshold: float = Field(default=0.25, ge=0, le=1, description="detection score")
    person_threshold: float = Field(default=0.25, ge=0, le=1, description="score for persons")
    iou_threshold: float = Field(default=0.45, gt=0, le=1, description="NMS IoU")
    tiling: bool = Field(default=True, description="add square tiles on wide frames")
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
            tile_size=self.tile_size,
        )

    def person_config(self) -> DetectorConfig:
        """The person model's configuration: its threshold, one whole-frame pass."""
        return DetectorConfig(score_threshold=self.person_model_threshold,
                              iou_threshold=self.iou_threshold, threads=self.threads,
                              tile_aspect=None)
