"""Image files as JPEG payloads, on the real photos in ``images/``."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from common.datasets import DatasetError
from common.datasets.images import JpegCache, jpeg_size, list_images, load_jpeg


def test_people_photos(data: Path) -> None:
    folder = data / "images/people"
    images = list_images(folder)
    assert [p.name for p in images] == ["astronaut.png", "bus.jpg", "camera.png", "zidane.jpg"]
    for path in images:
        jpeg, width, height = load_jpeg(path, 90)
        decoded = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        original = cv2.imread(str(path), cv2.IMREAD_COLOR)
        assert decoded is not None and original is not None
        assert decoded.shape == original.shape == (height, width, 3)
        if path.suffix == ".jpg":
            assert jpeg == path.read_bytes()  # JPEG files pass through untouched
        else:  # re-encoded PNGs stay close to the original
            assert np.abs(decoded.astype(int) - original.astype(int)).mean() < 4


def test_jpeg_size_agrees_with_the_decoder_on_every_door_photo(data: Path) -> None:
    folder = data / "images/doors/doordetect/images"
    photos = [p for p in list_images(folder) if p.suffix.lower() in (".jpg", ".jpeg")]
    assert len(photos) >= 30
    for p in photos:
        raw = p.read_bytes()
        image = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_UNCHANGED)
        assert image is not None
        h, w = image.shape[:2]
        assert jpeg_size(raw) == (w, h), p.name


def test_cache_encodes_each_file_once(data: Path) -> None:
    cache = JpegCache(80)
    path = data / "kitti/object/image_2/000001.png"
    first = cache.get(path)
    assert cache.get(path) is first and (cache.hits, cache.misses) == (1, 1)
    assert first[1:] == (1242, 375)
    small = JpegCache(80, max_bytes=1)
    small.get(path)
    small.get(data / "kitti/object/image_2/000002.png")
    small.get(path)
    assert small.misses == 3  # only the last entry is kept under a tiny budget


@pytest.mark.parametrize("content, suffix, match", [
    (b"", ".png", "cannot decode image"),
    (b"\x89PNG\r\n\x1a\n garbage", ".png", "cannot decode image"),
    (b"\xff\xd8\xff\xe0\x00\x10JFIF", ".jpg", "corrupt JPEG"),
    (b"not a jpeg", ".jpg", "not a JPEG"),
])
def test_bad_image_files_are_named(tmp_path: Path, content: bytes, suffix: str, match: str) -> None:
    f = tmp_path / f"bad{suffix}"
    f.write_bytes(content)
    with pytest.raises(DatasetError, match=match) as err:
        load_jpeg(f, 90)
    assert str(err.value).startswith(str(f))
    with pytest.raises(DatasetError, match="cannot read image"):
        JpegCache().get(tmp_path / "missing.png")
