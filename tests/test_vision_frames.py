"""Bad camera payloads: a clear ImageError or a usable BGR uint8 frame, never a crash."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from services.vision.frames import ImageError, decode_image, jpeg_size


def encode(img: np.ndarray, ext: str = ".png") -> bytes:
    ok, buf = cv2.imencode(ext, img)
    assert ok
    return buf.tobytes()


def test_colour_jpeg_decodes_to_bgr8() -> None:
    img = np.random.default_rng(0).integers(0, 255, (120, 160, 3), dtype=np.uint8)
    out = decode_image(encode(img, ".jpg"))
    assert out.shape == (120, 160, 3) and out.dtype == np.uint8


@pytest.mark.parametrize("payload", [b"", b"not an image", b"\xff\xd8\xff\xe0" + b"\0" * 40,
                                     b"\x89PNG\r\n\x1a\n" + b"\0" * 10])
def test_corrupt_payloads_raise_image_error(payload: bytes) -> None:
    with pytest.raises(ImageError):
        decode_image(payload)


def test_truncated_jpeg_is_an_error_or_a_usable_frame() -> None:
    img = np.random.default_rng(1).integers(0, 255, (240, 320, 3), dtype=np.uint8)
    data = encode(img, ".jpg")
    for cut in (20, len(data) // 2):
        try:
            out = decode_image(data[:cut])
        except ImageError:
            continue
        assert out.shape == (240, 320, 3) and out.dtype == np.uint8


def test_one_pixel_and_empty_images_are_refused() -> None:
    with pytest.raises(ImageError, match="too small"):
        decode_image(encode(np.zeros((1, 1, 3), np.uint8)))


def test_grey_16_bit_and_alpha_become_bgr8() -> None:
    grey = decode_image(encode(np.full((32, 32), 77, np.uint8)))
    assert grey.shape == (32, 32, 3) and (grey == 77).all()
    deep = decode_image(encode(np.full((32, 32, 3), 65535, np.uint16)))
    assert deep.dtype == np.uint8 and (deep == 255).all()
    rgba = decode_image(encode(np.full((32, 32, 4), 9, np.uint8)))
    assert rgba.shape == (32, 32, 3)


def test_fifty_megapixel_jpeg_is_shrunk() -> None:
    big = np.zeros((5000, 10000, 3), np.uint8)  # 50 Mpx
    cv2.rectangle(big, (1000, 1000), (9000, 4000), (0, 0, 255), -1)
    data = encode(big, ".jpg")
    assert jpeg_size(data) == (10000, 5000)
    out = decode_image(data, max_pixels=2_000_000)
    assert out.shape[0] * out.shape[1] <= 2_000_000
    assert out.shape[1] / out.shape[0] == pytest.approx(2.0, rel=0.01)
    assert out[out.shape[0] // 2, out.shape[1] // 2, 2] > 200  # still the red rectangle
    png = decode_image(encode(big[:, :, :1].copy()), max_pixels=2_000_000)
    assert png.shape[0] * png.shape[1] <= 2_000_000 and png.shape[2] == 3
