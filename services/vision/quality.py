"""Image quality: can this camera frame be trusted (paper 000: night, smoke, dust)?

Four cheap statistics on a copy reduced to at most ``WORK_WIDTH`` pixels wide (so the
figures do not depend on the camera's resolution):

* brightness — mean luminance (0..1); a dark frame is one the detector cannot see in;
* contrast — standard deviation of the luminance (0..1);
* haze — mean of He et al.'s dark channel of the frame normalised by its atmospheric light
  (0 clear .. 1 opaque): smoke and dust lift every channel towards the airlight;
* sharpness — variance of the Laplacian (motion blur, a dirty or fogged lens).
"""

from __future__ import annotations

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from common.messages import ImageQuality

WORK_WIDTH = 640


class QualityThresholds(BaseModel):
    """When a frame counts as degraded; checked in this order: dark, smoke, blur.

    A frozen model, so each field is also a setting of the vision service (``--smoke-haze``).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    dark_brightness: float = Field(default=0.12, description="darker frames are 'dark' (0..1)")
    smoke_haze: float = Field(default=0.6, description="hazier frames are 'smoke' (0..1) ...")
    smoke_contrast: float = Field(default=0.12, description="... when their contrast is also below this")
    blur_sharpness: float = Field(default=12.0, description="less Laplacian variance is 'blur'")
    dark_channel_patch: int = Field(default=15, description="dark channel window, px")


def _work_copy(image: np.ndarray) -> np.ndarray:
    h, w = image.shape[:2]
    if w <= WORK_WIDTH:
        return image
    return cv2.resize(image, (WORK_WIDTH, max(1, round(h * WORK_WIDTH / w))),
                      interpolation=cv2.INTER_AREA)


def dark_channel(image: np.ndarray, patch: int = 15) -> np.ndarray:
    """Per-pixel minimum over the colour channels and a ``patch``×``patch`` neighbourhood."""
    per_pixel = image.min(axis=2) if image.ndim == 3 else image
    return cv2.erode(per_pixel, cv2.getStructuringElement(cv2.MORPH_RECT, (patch, patch)))


def haze_level(image: np.ndarray, patch: int = 15) -> float:
    """Mean dark channel of ``image / A`` where A (the airlight) is the mean colour of the
    brightest 0.1 % of dark-channel pixels (He, Sun and Tang, CVPR 2009)."""
    img = image.astype(np.float32)
    dark = dark_channel(img, patch)
    n = max(1, dark.size // 1000)
    brightest = np.argpartition(dark.reshape(-1), -n)[-n:]
    pixels = img.reshape(-1, img.shape[2] if img.ndim == 3 else 1)[brightest]
    airlight = np.maximum(pixels.mean(axis=0), 1.0)
    normalised = np.minimum(img / airlight, 1.0)
    return float(dark_channel(normalised, patch).mean())


def assess(image_bgr: np.ndarray, thresholds: QualityThresholds | None = None) -> ImageQuality:
    """Quality figures of a BGR (or grey) uint8 frame and whether it is degraded, and why."""
    t = thresholds or QualityThresholds()
    img = _work_copy(image_bgr)
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img
    brightness = float(gray.mean()) / 255.0
    contrast = float(gray.std()) / 255.0
    haze = haze_level(img, t.dark_channel_patch)
    sharpness = float(cv2.Laplacian(gray, cv2.CV_64F).var())
    reason: str | None = None
    if brightness < t.dark_brightness:
        reason = "dark"
    elif haze > t.smoke_haze and contrast < t.smoke_contrast:
        reason = "smoke"
    elif sharpness < t.blur_sharpness:
        reason = "blur"
    return ImageQuality(
        brightness=min(1.0, brightness), contrast=contrast, haze=min(1.0, max(0.0, haze)),
        sharpness=sharpness, degraded=reason is not None, reason=reason,
    )
