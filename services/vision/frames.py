"""Turn an untrusted compressed camera payload into a BGR uint8 frame, or say why not.

Grey, 16-bit and alpha images are converted; frames larger than ``max_pixels`` are
shrunk (big JPEGs are decoded at 1/2, 1/4 or 1/8 scale directly, so a 50-megapixel frame
never needs its full-size buffer); empty, tiny, corrupt or unsupported payloads raise
:class:`ImageError`, which the service counts as a dropped frame.
"""

from __future__ import annotations

import cv2
import numpy as np

#: Default largest frame handed to the detector (a 4K frame is 8.3 Mpx).
MAX_PIXELS = 8_300_000
MIN_SIDE = 16


class ImageError(ValueError):
    """The payload is not a usable image; the message says why."""


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's SOF marker, without decoding; None if not found."""
    if data[:2] != b"\xff\xd8":
        return None
    i = 2
    while i + 9 < len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        length = int.from_bytes(data[i + 2 : i + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            height = int.from_bytes(data[i + 5 : i + 7], "big")
            width = int.from_bytes(data[i + 7 : i + 9], "big")
            return width, height
        i += 2 + length
    return None


def _reduced_flag(data: bytes, max_pixels: int) -> int:
    size = jpeg_size(data)
    if size is None:
        return cv2.IMREAD_UNCHANGED
    pixels = size[0] * size[1]
    for factor, flag in ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4),
                         (2, cv2.IMREAD_REDUCED_COLOR_2)):
        if pixels / (factor * factor) >= max_pixels:
            return flag
    return cv2.IMREAD_UNCHANGED


def to_bgr8(img: np.ndarray) -> np.ndarray:
    """Any decoded image (grey, BGR, BGRA; uint8, uint16 or float) as BGR uint8."""
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype.kind == "f":
        img = (np.clip(np.nan_to_num(img), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise ImageError(f"unsupported pixel type {img.dtype}")
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if img.ndim == 3 and img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    if img.ndim == 3 and img.shape[2] == 1:
        return cv2.cvtColor(img[:, :, 0], cv2.COLOR_GRAY2BGR)
    if img.ndim == 3 and img.shape[2] == 3:
        return img
    raise ImageError(f"unsupported image layout {img.shape}")


def fit(img: np.ndarray, max_pixels: int) -> np.ndarray:
    """Shrink ``img`` (keeping its aspect) until it has at most ``max_pixels`` pixels."""
    h, w = img.shape[:2]
    if h * w <= max_pixels:
        return img
    s = (max_pixels / (h * w)) ** 0.5
    return cv2.resize(img, (max(1, int(w * s)), max(1, int(h * s))), interpolation=cv2.INTER_AREA)


def decode_image(data: bytes, max_pixels: int = MAX_PIXELS, min_side: int = MIN_SIDE) -> np.ndarray:
    """Decode a JPEG/PNG payload into a BGR uint8 frame of at most ``max_pixels``."""
    if not data:
        raise ImageError("empty image payload")
    flag = _reduced_flag(data, max_pixels)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flag)
    if img is None or img.size == 0:
        raise ImageError(f"cannot decode image ({len(data)} bytes: corrupt or not JPEG/PNG)")
    h, w = img.shape[:2]
    if min(h, w) < min_side:
        raise ImageError(f"image of {w}×{h} px is too small (each side must be ≥ {min_side})")
    return fit(to_bgr8(img), max_pixels)
