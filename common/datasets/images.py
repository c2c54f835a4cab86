"""Image files as JPEG payloads: folders of images, JPEG headers, and a cache of encodings.

A replay publishes the same frames again and again (``--loop``, benchmarks); decoding a PNG
and encoding the JPEG costs ~20–40 ms a frame, so :class:`JpegCache` does it once per file.
JPEG files pass through byte for byte: re-encoding would only lose quality.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from pathlib import Path

import cv2
import numpy as np

from common.datasets import DatasetError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".pgm", ".tif", ".tiff", ".webp")
JPEG_SUFFIXES = (".jpg", ".jpeg")
#: JPEG start-of-frame markers (baseline, extended, progressive, lossless, arithmetic ...).
_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def list_images(folder: Path) -> list[Path]:
    """Image files of a folder (not recursive), sorted by name."""
    if not folder.is_dir():
        raise DatasetError(f"{folder}: no such image folder")
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())


def jpeg_size(data: bytes) -> tuple[int, int]:
    """(width, height) from a JPEG's start-of-frame segment, without decoding it."""
    if data[:2] != b"\xff\xd8":
        raise ValueError("not a JPEG (no SOI marker)")
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            raise ValueError(f"corrupt JPEG: no marker at byte {pos}")
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # standalone markers
            pos += 2
            continue
        length = int.from_bytes(data[pos + 2 : pos + 4], "big")
        if marker in _SOF:
            if pos + 9 > len(data):
                break
            height = int.from_bytes(data[pos + 5 : pos + 7], "big")
            width = int.from_bytes(data[pos + 7 : pos + 9], "big")
            if width and height:
                return width, height
            break
        pos += 2 + length
    raise ValueError("corrupt JPEG: no frame header with a size")


def read_image(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DatasetError(f"{path}: cannot decode image")
    return img


def png_size(path: Path) -> tuple[int, int]:
    """(width, height) of a PNG from its IHDR chunk."""
    try:
        with path.open("rb") as f:
            head = f.read(24)
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read image: {exc.strerror}") from exc
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n":
        img = read_image(path)
        return img.shape[1], img.shape[0]
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def encode_jpeg(image: np.ndarray, quality: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise DatasetError("JPEG encoding failed")
    return buf.tobytes()


def load_jpeg(path: Path, quality: int) -> tuple[bytes, int, int]:
    """(JPEG bytes, width, height) of an image file: JPEGs as they are, others encoded."""
    try:
        if path.suffix.lower() in JPEG_SUFFIXES:
            data = path.read_bytes()
            try:
                width, height = jpeg_size(data)
            except ValueError as exc:
                raise DatasetError(f"{path}: {exc}") from None
            return data, width, height
        raw = np.fromfile(path, dtype=np.uint8)
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read image: {exc.strerror}") from exc
    image = cv2.imdecode(raw, cv2.IMREAD_COLOR) if raw.size else None
    if image is None:
        raise DatasetError(f"{path}: cannot decode image")
    return encode_jpeg(image, quality), image.shape[1], image.shape[0]


class JpegCache:
    """JPEG encodings of image files, least recently used dropped beyond ``max_bytes``.

    Thread-safe; the key includes the file's mtime and size so an edited file is re-read.
    """

    def __init__(self, quality: int = 90, max_bytes: int = 512 * 1024 * 1024) -> None:
        self.quality = quality
        self.max_bytes = max_bytes
        self._items: OrderedDict[tuple[str, int, int], tuple[bytes, int, int]] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def get(self, path: Path) -> tuple[bytes, int, int]:
        try:
            st = path.stat()
        except OSError as exc:
            raise DatasetError(f"{path}: cannot read image: {exc.strerror}") from exc
        key = (str(path), st.st_mtime_ns, st.st_size)
        with self._lock:
            hit = self._items.get(key)
            if hit is not None:
                self._items.move_to_end(key)
                self.hits += 1
                return hit
        value = load_jpeg(path, self.quality)
        with self._lock:
            self.misses += 1
            if key not in self._items:
                self._items[key] = value
                self._bytes += len(value[0])
            while self._bytes > self.max_bytes and len(self._items) > 1:
                _, old = self._items.popitem(last=False)
                self._bytes -= len(old[0])
        return value
