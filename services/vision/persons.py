"""The person model beside the COCO model: persons from the one trained on people.

YOLOv3-tiny (COCO) misses most pedestrians of 30–60 px on KITTI's wide frames. The person
model (:mod:`services.vision.models`: a YOLOv8 export with classes ``Normal`` and ``Fall``,
both a person) sees them when it runs at the frame's own aspect: for each frame shape it
gets an input of ``input_height`` rows and as many columns as the aspect needs (multiples
of 32, at most ``max_width``; :mod:`services.vision.yolov8`), built once per shape. The
COCO model still gives every other class (cars, obstacles); its person boxes give way to
the person model's (:class:`Detectors`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from common.messages import Detection
from services.vision import yolov8
from services.vision.detector import Detector, DetectorConfig
from services.vision.params import VisionParams

#: The person model's labels, as the rest of sarbot names them.
PERSON_LABELS = {"Normal": "person", "Fall": "person"}


def _up32(x: float) -> int:
    return max(32, int(math.ceil(x / 32.0)) * 32)


class PersonModel:
    """The person model at the input shape each frame's aspect needs."""

    def __init__(self, model: Path, config: DetectorConfig, input_height: int = 640,
                 max_width: int = 2048, crops_int8: Mapping[int, Path] | None = None) -> None:
        """``crops_int8``: crop side → the crop input in 8 bits at that side
        (:mod:`services.vision.quantize`), used by :meth:`crop_detector`."""
        self._bytes = model.read_bytes()
        self._name = model.name
        self.int8 = dict(crops_int8 or {})
        self._config = replace(config, label_map={**PERSON_LABELS, **config.label_map},
                               tile_aspect=None, input_size=None)
        self.input_height = input_height
        self.max_width = max_width
        self._detectors: dict[tuple[int, int], Detector] = {}

    def input_for(self, width: int, height: int) -> tuple[int, int]:
        """(rows, columns) of the input for a ``width × height`` frame: the short side
        ``input_height``, the long one as the aspect needs, at most ``max_width``."""
        short, long_ = self.input_height, self.max_width
        if width >= height:
            return short, min(long_, max(short, _up32(short * width / max(1, height))))
        return min(long_, max(short, _up32(short * height / max(1, width)))), short

    def detector(self, width: int, height: int) -> Detector:
        key = self.input_for(width, height)
        if key not in self._detectors:
            self._detectors[key] = Detector(yolov8.resize(self._bytes, *key), self._config,
                                            name=f"{self._name}@{key[0]}x{key[1]}")
        return self._detectors[key]

    def detect(self, image_bgr: np.ndarray) -> list[Detection]:
        h, w = image_bgr.shape[:2]
        return self.detector(w, h).detect(image_bgr)

    def crop_detector(self, side: int, threshold: float) -> Detector:
        """The model at a ``side``×``side`` input with a free batch dimension (the crops of a
        frame in one run), scoring a person at ``threshold``; built once."""
        key = (-side, int(round(threshold * 1e6)))
        if key not in self._detectors:
            config = replace(self._config, score_threshold=threshold)
            int8 = self.int8.get(side)
            model = yolov8.resize(self._bytes, side, side, batch=True) if int8 is None else int8.read_bytes()
            name = f"{self._name}@{side}x{side}xN" + ("" if int8 is None else "-int8")
            self._detectors[key] = Detector(model, config, name=name)
        return self._detectors[key]


class Detectors:
    """The COCO detector, with its person boxes replaced by the person model's when there is one."""

    def __init__(self, coco: Detector, person: PersonModel | None = None,
                 crops: PersonModel | None = None, crop_input: int = 160,
                 crop_threshold: float = 0.5) -> None:
        """``person``: persons of the whole frame from the person model; ``crops``: the
        person model on LiDAR-guided crops (:mod:`services.vision.crops`)."""
        self.coco = coco
        self.person = person
        self.crops = crops
        self.crop_input = crop_input
        self.crop_threshold = crop_threshold
        self.model_name = coco.model_name + (f"+{person._name}" if person else "") + (
            f"+crops:{crops._name}{'-int8' if crops.int8 else ''}" if crops else "")

    def detect(self, image_bgr: np.ndarray, deadline: float | None = None) -> list[Detection]:
        """Every detection of the frame, best first (the COCO model's tiles within
        ``deadline``: :meth:`Detector.detect`)."""
        dets = self.coco.detect(image_bgr, deadline)
        if self.person is not None:
            dets = [d for d in dets if d.label != "person"] + self.person.detect(image_bgr)
        return sorted(dets, key=lambda d: -d.score)

    @property
    def shed(self) -> int:
        """Tiles the last :meth:`detect` left out for its deadline."""
        return self.coco.shed

    def detect_crops(self, image_bgr: np.ndarray, windows: Sequence[tuple[int, int, int, int]],
                     floor: float | None = None) -> tuple[list[Detection], list[Detection]]:
        """Persons on the windows (x, y, side, side), one batch, in full-image pixels, and the
        same down to a score of ``floor`` (:meth:`Detector.scan_windows`); none without a crop
        model."""
        if self.crops is None or not windows:
            return [], []
        return self.crops.crop_detector(self.crop_input, self.crop_threshold).scan_windows(
            image_bgr, windows, floor)


def build(params: VisionParams, coco: Path | None = None, person: Path | None = None,
          coco_config: DetectorConfig | None = None) -> Detectors:
    """The detectors ``params`` ask for: the installed models unless paths are given
    (:class:`services.vision.models.ModelError` when one is missing; without the person
    model, ``crops`` are left out unless ``person_model`` asks for it too: see
    ``Detectors.crops``)."""
    from services.vision.models import ModelError, crops_int8_in, model_path, person_model_path

    detector = Detector(coco or model_path(), coco_config or params.detector_config())
    if not (params.person_model or params.crops):
        return Detectors(detector)
    if person is None and not params.person_model:
        try:  # crops alone (the default) do without a person model: the frame pass still runs
            person = person_model_path()
        except ModelError:
            return Detectors(detector)
    person = person or person_model_path()
    int8 = crops_int8_in(person.parent, params.crop_input) if params.crops and params.crop_int8 else None
    model = PersonModel(person, params.person_config(), params.person_input_height, params.person_max_width,
                        {params.crop_input: int8} if int8 is not None else None)
    if params.crops:
        model.crop_detector(params.crop_input, params.crop_threshold)  # built now, not on frame 1
    return Detectors(detector, model if params.person_model else None,
                     model if params.crops else None, params.crop_input, params.crop_threshold)
