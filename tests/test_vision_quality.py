"""Image quality on real photos, and on the same photos darkened, hazed and blurred."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from common.datasets.kitti import iter_object_frames
from services.vision.quality import assess, dark_channel, haze_level


def photos(data: Path) -> list[np.ndarray]:
    paths = sorted((data / "images" / "people").iterdir())
    paths += sorted((data / "kitti" / "object" / "image_2").glob("*.png"))
    images = [cv2.imread(str(p)) for p in paths]
    assert len(images) >= 12 and all(i is not None for i in images)
    return [i for i in images if i is not None]


def darken(img: np.ndarray) -> np.ndarray:
    """Night: 8 % of the light."""
    return (img.astype(np.float32) * 0.08).astype(np.uint8)


def smoke(img: np.ndarray, t: float = 0.3, airlight: float = 200.0) -> np.ndarray:
    """Koschmieder's haze model I = J·t + A·(1 − t), transmission 0.3."""
    return (img.astype(np.float32) * t + airlight * (1 - t)).astype(np.uint8)


def test_real_photos_are_not_degraded(data: Path) -> None:
    for img in photos(data):
        q = assess(img)
        assert not q.degraded, q
        assert 0.15 < q.brightness < 0.8 and q.contrast > 0.15 and q.haze < 0.5


def test_darkened_photos_are_dark(data: Path) -> None:
    for img in photos(data):
        q = assess(darken(img))
        assert q.degraded and q.reason == "dark", q


def test_hazed_photos_are_smoke(data: Path) -> None:
    for img in photos(data):
        clear, hazy = assess(img), assess(smoke(img))
        assert hazy.degraded and hazy.reason == "smoke", hazy
        assert hazy.haze > clear.haze + 0.3 and hazy.contrast < clear.contrast / 2


def test_blurred_photos_are_blur(data: Path) -> None:
    for img in photos(data):
        q = assess(cv2.GaussianBlur(img, (0, 0), 6))
        assert q.degraded and q.reason == "blur", q


def test_dark_channel_of_a_haze_free_colour_image_is_low() -> None:
    img = np.zeros((64, 64, 3), np.uint8)
    img[:, :32] = (255, 0, 0)
    img[:, 32:] = (0, 200, 255)
    assert dark_channel(img).max() == 0
    assert haze_level(img) == pytest.approx(0.0)
    assert haze_level(np.full((64, 64, 3), 180, np.uint8)) == pytest.approx(1.0)


def test_grey_and_tiny_frames_work() -> None:
    grey = np.tile(np.arange(256, dtype=np.uint8), (64, 1))
    q = assess(grey)
    assert 0.4 < q.brightness < 0.6
    assert assess(np.zeros((1, 1, 3), np.uint8)).reason == "dark"


def test_haze_equals_the_direct_formula_on_a_real_frame(data: Path) -> None:
    """The channel minimum taken plane by plane (fast) gives He et al.'s figure exactly."""
    img = next(iter(iter_object_frames(data / "kitti" / "object"))).image()
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (15, 15))
    f = img.astype(np.float32)
    dark = cv2.erode(f.min(axis=2), kernel)
    n = dark.size // 1000
    airlight = np.maximum(f.reshape(-1, 3)[np.argpartition(dark.reshape(-1), -n)[-n:]].mean(axis=0), 1.0)
    expected = float(cv2.erode(np.minimum(f / airlight, 1.0).min(axis=2), kernel).mean())
    assert haze_level(img, 15) == expected
