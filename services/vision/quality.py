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

import functools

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


def _planes(image: np.ndarray) -> list[np.ndarray]:
    """The channel planes as views (``cv2.split`` copies: 3 ms on a float32 640×193 frame,
    where the views and their minimum take 0.3 ms)."""
    return [image[:, :, k] for k in range(image.shape[2])] if image.ndim == 3 else [image]


def _channel_min(channels: list[np.ndarray]) -> np.ndarray:
    """Element-wise minimum of the channel planes (``min(axis=2)`` is ~10× slower on HWC)."""
    return functools.reduce(np.minimum, channels)


def _erode(plane: np.ndarray, patch: int) -> np.ndarray:
    return cv2.erode(plane, cv2.getStructuringElement(cv2.MORPH_RECT, (patch, patch)))


def dark_channel(image: np.ndarray, patch: int = 15) -> np.ndarray:
    """Per-pixel minimum over the colour channels and a ``patch``×``patch`` neighbourhood."""
    return _erode(_channel_min(_planes(image)), patch)


def haze_level(image: np.ndarray, patch: int = 15) -> float:
    """Mean dark channel of ``image / A`` where A (the airlight) is the mean colour of the
    brightest 0.1 % of dark-channel pixels (He, Sun and Tang, CVPR 2009)."""
    img = image.astype(np.float32)
    dark = dark_channel(img, patch)
    n = max(1, dark.size // 1000)
    brightest = np.argpartition(dark.reshape(-1), -n)[-n:]
    pixels = img.reshape(-1, img.shape[2] if img.ndim == 3 else 1)[brightest]
    airlight = np.maximum(pixels.mean(axis=0), 1.0)
    # min over channels of min(img / A, 1) = min(min over channels of img_c / A_c, 1)
    per_pixel = np.minimum(
        _channel_min([p / a for p, a in zip(_planes(img), airlight, strict=True)]), 1.0)
    return float(_erode(per_pixel, patch).mean())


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
