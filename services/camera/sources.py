"""Camera sources as recordings: devices, stream URLs, video files, image folders, KITTI.

Stamps: a device or URL is stamped when a frame is grabbed (wall clock); a video file by its
frame position; KITTI raw by ``image_02/timestamps.txt``; frames without time (KITTI object,
image folders) at ``fps`` from the moment the source is opened.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from functools import partial
from pathlib import Path

import cv2
import numpy as np

from common import keys
from common.datasets import DatasetError
from common.datasets.images import IMAGE_SUFFIXES, JpegCache, encode_jpeg, list_images
from common.datasets.kitti import open_raw_drive
from common.datasets.textlog import Bad
from common.keys import Topic
from common.messages import CompressedImage, Header
from common.playback.timeline import Entry, Item, Recording, synthetic_times

FRAME_ID = "camera"
VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov", ".webm", ".mpg", ".mpeg", ".m4v")
#: KITTI object frames carry no time; the dataset's sensors ran at 10 Hz.
KITTI_RATE_HZ = 10.0


def _file_message(path: Path, stamp: float, robot: str, cache: JpegCache) -> CompressedImage:
    data, width, height = cache.get(path)
    return CompressedImage(header=Header(stamp=stamp, frame_id=FRAME_ID, robot_id=robot),
                           width=width, height=height, data=data)


def _array_message(image: np.ndarray, stamp: float, robot: str, quality: int) -> CompressedImage:
    return CompressedImage(header=Header(stamp=stamp, frame_id=FRAME_ID, robot_id=robot),
                           width=image.shape[1], height=image.shape[0], data=encode_jpeg(image, quality))


def files_recording(name: str, frames: list[tuple[float, Path]], topic: Topic[CompressedImage], robot: str,
                    cache: JpegCache) -> Recording:
    """Image files at given stamps; each is read (and JPEG-encoded once) when played."""

    key = topic.key()

    def stream() -> Iterator[Entry]:
        for stamp, path in frames:
            yield Item(stamp, key, topic.kind, partial(_file_message, path, stamp, robot, cache),
                       str(path))

    span = (frames[0][0], frames[-1][0]) if frames else None
    return Recording(name=name, streams=lambda: [stream()], span=span)


def video_recording(path: Path, topic: Topic[CompressedImage], robot: str, quality: int,
                    start: float) -> Recording:
    """A video file, stamped ``start`` + the frame's position in the file."""

    key = topic.key()

    def stream() -> Iterator[Entry]:
        cap = cv2.VideoCapture(str(path))
        if not cap.isOpened():
            yield Bad(str(path), "cannot open video (missing, corrupt or unsupported codec)")
            return
        fps = cap.get(cv2.CAP_PROP_FPS) or 30.0
        try:
            n = 0
            while True:
                ok, frame = cap.read()
                if not ok:
                    break
                n += 1
                ms = cap.get(cv2.CAP_PROP_POS_MSEC)
                stamp = start + (ms / 1000.0 if ms > 0 else (n - 1) / fps)
                yield Item(stamp, key, topic.kind, partial(_array_message, frame, stamp, robot, quality),
                           f"{path}#frame{n}")
        finally:
            cap.release()

    return Recording(name=str(path), streams=lambda: [stream()])


def device_recording(spec: str, topic: Topic[CompressedImage], robot: str, quality: int) -> Recording:
    """A live camera (``cv2.VideoCapture`` index or URL): not paced, stamped at grab time."""

    key = topic.key()

    def stream() -> Iterator[Entry]:
        cap = cv2.VideoCapture(int(spec) if spec.isdigit() else spec)
        if not cap.isOpened():
            yield Bad(spec, "cannot open camera device or stream")
            return
        try:
            n = 0
            while True:
                ok, frame = cap.read()
                stamp = time.time()
                if not ok:
                    yield Bad(f"{spec}#frame{n + 1}", "camera read failed (device gone or stream ended)")
                    return
                n += 1
                yield Item(stamp, key, topic.kind, partial(_array_message, frame, stamp, robot, quality),
                           f"{spec}#frame{n}")
        finally:
            cap.release()

    return Recording(name=spec, streams=lambda: [stream()], live=True)


def kitti_object_images(root: Path) -> list[Path]:
    """``image_2/*.png`` of a KITTI object folder (or of ``root/training``), sorted by name."""
    for folder in (root / "image_2", root / "training" / "image_2", root):
        if folder.name == "image_2" and folder.is_dir():
            return list_images(folder)
    raise DatasetError(f"{root}: not a KITTI object folder (no image_2/)")


def open_camera(source: str, robot: str, camera: str = "front", quality: int = 90,
                fps: float = KITTI_RATE_HZ, cache: JpegCache | None = None,
                start: float | None = None) -> Recording:
    """The camera recording for ``source`` (see the module doc for what each kind of source is)."""
    topic = keys.CAMERA_IMAGE.bind(robot=robot, cam=camera)
    cache = cache or JpegCache(quality)
    start = time.time() if start is None else start
    path = Path(source)
    if source.isdigit() or "://" in source:
        return device_recording(source, topic, robot, quality)
    if path.is_file():
        suffix = path.suffix.lower()
        if suffix in VIDEO_SUFFIXES:
            return video_recording(path, topic, robot, quality, start)
        if suffix in IMAGE_SUFFIXES:
            return files_recording(str(path), [(start, path)], topic, robot, cache)
        raise DatasetError(f"{path}: not an image or a video file ({suffix or 'no suffix'})")
    if not path.is_dir():
        raise DatasetError(f"{path}: no such camera source (device index, URL, video, folder)")
    if (path / "timestamps.txt").is_file() and (path / "data").is_dir():  # KITTI raw image_0x/
        drive = open_raw_drive(path.parent)
        frames = [(f.stamp, f.path) for f in drive.frames(path.name, ".png")]
        return files_recording(str(path), frames, topic, robot, cache)
    if (path / "image_2").is_dir() or (path / "training" / "image_2").is_dir() or path.name == "image_2":
        images = kitti_object_images(path)
        return files_recording(str(path), list(zip(synthetic_times(len(images), KITTI_RATE_HZ, start),
                                                   images, strict=True)), topic, robot, cache)
    try:
        drive = open_raw_drive(path)
    except DatasetError:
        images = list_images(path)
        if not images:
            raise DatasetError(f"{path}: no images in this folder") from None
        return files_recording(str(path), list(zip(synthetic_times(len(images), fps, start), images,
                                                   strict=True)), topic, robot, cache)
    frames = [(f.stamp, f.path) for f in drive.frames("image_02", ".png")]
    if not frames:
        raise DatasetError(f"{drive.drive_dir}: no image_02/data/*.png frames")
    return files_recording(str(drive.drive_dir), frames, topic, robot, cache)
