"""YOLO object detection on onnxruntime: letterbox, output decoding, NMS, roles, tiling.

Three output layouts are understood, so a user may bring their own model:

* ``darknet`` — raw YOLOv3/YOLOv3-tiny heads ``1 × A·(5+C) × H × W`` with Darknet anchors
  (what :mod:`services.vision.darknet` produces; anchors come from the model metadata);
* ``yolov5`` — Ultralytics YOLOv5 export ``1 × N × (5+C)``: cx, cy, w, h (input pixels),
  objectness, class probabilities;
* ``yolov8`` — Ultralytics YOLOv8/YOLO11 export ``1 × (4+C) × N``: cx, cy, w, h, class scores.

Wide frames (KITTI's 1242×375) lose small people and cars when squeezed into one square
input, so :class:`Detector` can add overlapping square tiles, each letterboxed at the
network's resolution, and merges all passes with class-aware NMS.
"""

from __future__ import annotations

import ast
import json
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from common.messages import Detection, Role

Layout = Literal["darknet", "yolov5", "yolov8"]

#: Labels (lower case) whose role is not "obstacle".
DEFAULT_ROLES: dict[str, Role] = {
    "person": "victim", "pedestrian": "victim", "people": "victim",
    "door": "door", "window": "window", "stairs": "stairs", "stair": "stairs",
    "staircase": "stairs",
}


class ModelFormatError(ValueError):
    """The ONNX model's inputs/outputs match none of the supported layouts."""


def role_for(label: str, overrides: Mapping[str, Role] | None = None) -> Role:
    """Role of a class label: person → victim, door/window/stairs as such, else obstacle."""
    key = label.strip().lower()
    if overrides and key in overrides:
        return overrides[key]
    return DEFAULT_ROLES.get(key, "obstacle")


@dataclass(frozen=True)
class Letterbox:
    """How an image region was placed into the network input: ``net = (img - origin)·scale + pad``."""

    scale: float
    pad_x: float
    pad_y: float
    origin_x: float = 0.0
    origin_y: float = 0.0

    def to_image(self, boxes: np.ndarray) -> np.ndarray:
        """N×4 xyxy boxes from network pixels back to image pixels."""
        out = boxes.astype(np.float64, copy=True)
        out[:, [0, 2]] = (out[:, [0, 2]] - self.pad_x) / self.scale + self.origin_x
        out[:, [1, 3]] = (out[:, [1, 3]] - self.pad_y) / self.scale + self.origin_y
        return out


def letterbox(
    image: np.ndarray, size: tuple[int, int], fill: int = 114
) -> tuple[np.ndarray, Letterbox]:
    """Resize ``image`` to fit ``size`` = (height, width) keeping its aspect, pad the rest."""
    h, w = image.shape[:2]
    th, tw = size
    scale = min(th / h, tw / w)
    nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
    resized = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_LINEAR)  # 5× faster than AREA
    top, left = (th - nh) // 2, (tw - nw) // 2
    out = cv2.copyMakeBorder(resized, top, th - nh - top, left, tw - nw - left,
                             cv2.BORDER_CONSTANT, value=(fill, fill, fill))
    return out, Letterbox(scale=scale, pad_x=left, pad_y=top)


def to_blob(image_bgr: np.ndarray) -> np.ndarray:
    """HWC BGR uint8 → 1×3×H×W RGB float32 in [0, 1]."""
    return cv2.dnn.blobFromImage(image_bgr, 1.0 / 255.0, swapRB=True, crop=False)


def window_batch(image_bgr: np.ndarray, windows: Sequence[tuple[int, int, int, int]], size: tuple[int, int]
                 ) -> tuple[np.ndarray, list[Letterbox]]:
    """The windows (x, y, w, h) of an image letterboxed to ``size`` (rows, columns), as one
    N×3×H×W batch, with each window's letterbox."""
    blobs, boxes_lb = [], []
    for x, y, ww, hh in windows:
        net_img, lb = letterbox(image_bgr[y : y + hh, x : x + ww], size)
        blobs.append(to_blob(net_img))
        boxes_lb.append(lb)
    return np.concatenate(blobs), boxes_lb


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def _xywh_to_xyxy(xywh: np.ndarray) -> np.ndarray:
    half = xywh[:, 2:4] / 2.0
    return np.concatenate([xywh[:, :2] - half, xywh[:, :2] + half], axis=1)


def decode_darknet(
    heads: Sequence[np.ndarray], anchors: Sequence[Sequence[tuple[float, float]]],
    input_hw: tuple[int, int],
) -> tuple[np.ndarray, np.ndarray]:
    """Raw YOLOv3 heads → (N×4 cx,cy,w,h in input pixels, N×(1+C) objectness and class probs).

    Rows are ordered (row, column, anchor) per head, as OpenCV's Darknet ``[yolo]`` layer does.
    """
    boxes, probs = [], []
    for out, head_anchors in zip(heads, anchors, strict=True):
        _, ch, gh, gw = out.shape
        na = len(head_anchors)
        t = out.reshape(na, ch // na, gh, gw).transpose(2, 3, 0, 1)  # H, W, A, 5+C
        gy, gx = np.meshgrid(np.arange(gh), np.arange(gw), indexing="ij")
        sx, sy = input_hw[1] / gw, input_hw[0] / gh
        a = np.asarray(head_anchors, dtype=np.float32)
        xywh = np.empty((gh, gw, na, 4), dtype=np.float32)
        xywh[..., 0] = (gx[..., None] + _sigmoid(t[..., 0])) * sx
        xywh[..., 1] = (gy[..., None] + _sigmoid(t[..., 1])) * sy
        xywh[..., 2] = np.exp(np.minimum(t[..., 2], 20.0)) * a[:, 0]
        xywh[..., 3] = np.exp(np.minimum(t[..., 3], 20.0)) * a[:, 1]
        boxes.append(xywh.reshape(-1, 4))
        probs.append(_sigmoid(t[..., 4:]).reshape(-1, ch // na - 4))
    return np.concatenate(boxes), np.concatenate(probs)


def decode_output(
    layout: Layout, outputs: Sequence[np.ndarray], num_classes: int,
    anchors: Sequence[Sequence[tuple[float, float]]] = (), input_hw: tuple[int, int] = (0, 0),
) -> tuple[np.ndarray, np.ndarray]:
    """Any supported layout → (N×4 xyxy boxes in input pixels, N×C class scores)."""
    if layout == "darknet":
        xywh, p = decode_darknet(outputs, anchors, input_hw)
        scores = p[:, :1] * p[:, 1:]
    elif layout == "yolov5":
        rows = outputs[0].reshape(-1, outputs[0].shape[-1])
        xywh, scores = rows[:, :4], rows[:, 4:5] * rows[:, 5:]
    else:
        rows = outputs[0].reshape(outputs[0].shape[-2], -1).T
        xywh, scores = rows[:, :4], rows[:, 4:]
    if scores.shape[1] != num_classes:
        raise ModelFormatError(f"{layout} output has {scores.shape[1]} classes, names list "
                               f"{num_classes}")
    return _xywh_to_xyxy(xywh), scores


def nms(
    boxes: np.ndarray, scores: np.ndarray, class_ids: np.ndarray, iou_threshold: float
) -> np.ndarray:
    """Indices kept by class-aware non-maximum suppression (highest score first)."""
    if len(boxes) == 0:
        return np.zeros(0, dtype=np.int64)
    xywh = np.concatenate([boxes[:, :2], boxes[:, 2:] - boxes[:, :2]], axis=1)
    kept = cv2.dnn.NMSBoxesBatched(
        xywh.astype(np.float64).tolist(), scores.astype(np.float64).tolist(),
        class_ids.astype(np.int64).tolist(), 0.0, iou_threshold,
    )
    keep = np.asarray(kept, dtype=np.int64).reshape(-1)
    return keep[np.argsort(-scores[keep], kind="stable")]


def select(
    boxes: np.ndarray, scores: np.ndarray, thresholds: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Best class per row, kept where its score reaches that class's threshold."""
    class_ids = scores.argmax(axis=1)
    best = scores[np.arange(len(scores)), class_ids]
    ok = best >= thresholds[class_ids]
    return boxes[ok], best[ok], class_ids[ok]


def parse_names(meta: Mapping[str, str]) -> list[str] | None:
    """Class names from model metadata: a JSON list (ours) or Ultralytics' ``{0: 'person'}``."""
    raw = meta.get("names")
    if not raw:
        return None
    try:
        value = json.loads(raw)
    except ValueError:
        try:
            value = ast.literal_eval(raw)
        except (ValueError, SyntaxError):
            return None
    if isinstance(value, dict):
        return [str(value[k]) for k in sorted(value, key=int)]
    if isinstance(value, list):
        return [str(v) for v in value]
    return None


def _starts(length: int, side: int, overlap: float) -> list[int]:
    if length <= side:
        return [0]
    n = math.ceil((length - side * overlap) / (side * (1.0 - overlap)))
    return [int(s) for s in np.linspace(0, length - side, max(n, 2)).round()]


def tile_windows(
    width: int, height: int, side: int | None = None, overlap: float = 0.25
) -> list[tuple[int, int, int, int]]:
    """Overlapping square windows (x, y, w, h) of ``side`` px (default: the short side)."""
    side = min(side or min(width, height), width, height)
    return [(x, y, side, side) for y in _starts(height, side, overlap)
            for x in _starts(width, side, overlap)]


def merge_contained(
    boxes: np.ndarray, scores: np.ndarray, class_ids: np.ndarray, order: np.ndarray,
    threshold: float,
) -> np.ndarray:
    """Drop a box lying (≥ ``threshold`` of its area) inside a larger box of its class.

    Tiles and small-object passes report parts of a big object (a car cut at a tile edge,
    its rear window); the larger box survives and takes the best score of those it absorbs.
    """
    if len(order) < 2:
        return order
    b = boxes[order]
    area = np.prod(np.clip(b[:, 2:] - b[:, :2], 0, None), axis=1)
    lt = np.maximum(b[:, None, :2], b[None, :, :2])
    rb = np.minimum(b[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), axis=2)
    inside = inter / np.maximum(area[:, None], 1e-9)  # [i, j]: share of i inside j
    same = class_ids[order][:, None] == class_ids[order][None, :]
    larger = area[None, :] > area[:, None]
    absorbed = (inside >= threshold) & same & larger
    keep = ~absorbed.any(axis=1)
    for i in np.where(absorbed.any(axis=1))[0]:
        for j in np.where(absorbed[i])[0]:
            scores[order[j]] = max(scores[order[j]], scores[order[i]])
    kept = order[keep]
    return kept[np.argsort(-scores[kept], kind="stable")]


def _inside_tile(
    boxes: np.ndarray, width: int, height: int, left: bool, top: bool, right: bool, bottom: bool,
    margin: float = 2.0,
) -> np.ndarray:
    """Mask of tile boxes not cut by an inner tile edge (an edge that is not the frame's).

    An object cut by a tile edge is seen whole by the neighbouring tile or by the
    whole-frame pass; its part would only be a false positive.
    """
    ok = np.ones(len(boxes), dtype=bool)
    if left:
        ok &= boxes[:, 0] > margin
    if top:
        ok &= boxes[:, 1] > margin
    if right:
        ok &= boxes[:, 2] < width - margin
    if bottom:
        ok &= boxes[:, 3] < height - margin
    return ok


@dataclass
class DetectorConfig:
    """Detector settings; the defaults suit YOLOv3-tiny on COCO."""

    score_threshold: float = 0.25
    #: Per-label thresholds that override ``score_threshold`` (e.g. ``{"person": 0.2}``).
    class_thresholds: dict[str, float] = field(default_factory=dict)
    iou_threshold: float = 0.45
    threads: int = 2
    #: Network input (height, width); ``None`` uses the model's fixed or recorded size.
    input_size: tuple[int, int] | None = None
    #: With a model whose input rows and columns are free (a converted Darknet model), the
    #: whole-frame pass gets an input of about this many pixels at the frame's own aspect
    #: (multiples of 32) instead of a letterboxed square: KITTI's 1242×375 runs at 224×736
    #: rather than 126 useful rows of 416×416, for the same work.
    input_pixels: int | None = None
    #: Add overlapping square tiles when the frame is wider (or taller) than this aspect.
    tile_aspect: float | None = 2.0
    #: Tile side in frame pixels (default: the frame's short side); smaller tiles upscale.
    tile_size: int | None = None
    tile_overlap: float = 0.25
    #: Merge a box into a larger one of its class that contains this share of it.
    contain_threshold: float | None = 0.8
    roles: dict[str, Role] = field(default_factory=dict)
    max_detections: int = 300
    #: Rename the model's labels (``{"Normal": "person", "Fall": "person"}``); classes that
    #: share a name share thresholds, roles and NMS (one box per person, standing or fallen).
    label_map: dict[str, str] = field(default_factory=dict)


class Detector:
    """A YOLO model on onnxruntime; :meth:`detect` maps a BGR frame to :class:`Detection` s."""

    def __init__(self, model: Path | bytes, config: DetectorConfig | None = None,
                 name: str | None = None) -> None:
        """``model``: an ONNX file, or a serialized model (then ``name`` names it)."""
        import onnxruntime as ort

        self.config = config or DetectorConfig()
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = max(1, self.config.threads)
        opts.inter_op_num_threads = 1
        self.session = ort.InferenceSession(model if isinstance(model, bytes) else str(model), opts,
                                            providers=["CPUExecutionProvider"])
        self.model_name = name or (Path(model).name if not isinstance(model, bytes) else "model")
        meta = self.session.get_modelmeta().custom_metadata_map
        inp = self.session.get_inputs()[0]
        self.input_name = inp.name
        out_shapes = [o.shape for o in self.session.get_outputs()]
        self.anchors: list[list[tuple[float, float]]] = []
        if meta.get("format") == "darknet-yolo":
            self.layout: Layout = "darknet"
            heads = json.loads(meta["heads"])
            self.anchors = [[(float(a), float(b)) for a, b in h[1]] for h in heads]
            classes = int(heads[0][2])
        else:
            self.layout, classes = self._guess_layout(out_shapes, parse_names(meta))
        names = parse_names(meta) or [str(k) for k in range(classes)]
        if len(names) != classes:
            raise ModelFormatError(f"{self.model_name}: {len(names)} names for {classes} classes")
        self.names = [self.config.label_map.get(n, n) for n in names]
        distinct = list(dict.fromkeys(self.names))
        self.nms_class = np.array([distinct.index(n) for n in self.names], dtype=np.int64)
        self.input_hw = self._input_size(inp.shape, meta)
        self.free_shape = len(inp.shape) == 4 and not any(isinstance(d, int) for d in inp.shape[2:])
        self.thresholds = np.array([
            self.config.class_thresholds.get(n, self.config.score_threshold) for n in self.names
        ], dtype=np.float32)
        self.roles = [role_for(n, self.config.roles) for n in self.names]
        self.shed = 0  # tiles the last detect() left out for its deadline

    @staticmethod
    def _guess_layout(
        shapes: list[list[int | str | None]], names: list[str] | None
    ) -> tuple[Layout, int]:
        if len(shapes) != 1 or len(shapes[0]) != 3:
            raise ModelFormatError(
                f"outputs {shapes}: expected one 1×N×(5+C) (YOLOv5) or 1×(4+C)×N (YOLOv8) tensor"
            )
        _, a, b = (s if isinstance(s, int) else None for s in shapes[0])
        if names is not None:
            if b == 5 + len(names):
                return "yolov5", len(names)
            if a == 4 + len(names):
                return "yolov8", len(names)
        if a is not None and b is not None:
            return ("yolov5", b - 5) if a > b else ("yolov8", a - 4)
        raise ModelFormatError(f"output shape {shapes[0]} is ambiguous without class names")

    def _input_size(self, shape: list[int | str | None], meta: Mapping[str, str]) -> tuple[int, int]:
        if self.config.input_size is not None:
            return self.config.input_size
        if len(shape) == 4 and isinstance(shape[2], int) and isinstance(shape[3], int):
            return shape[2], shape[3]
        for key in ("input_size", "imgsz"):
            if key in meta:
                value = ast.literal_eval(meta[key])
                return (int(value[0]), int(value[1])) if isinstance(value, list | tuple) else (
                    int(value), int(value))
        return 640, 640

    def input_for(self, width: int, height: int) -> tuple[int, int]:
        """Network input (rows, columns) for a ``width × height`` image: the fixed size, or,
        with ``input_pixels`` and a model whose input is free, about that many pixels at the
        image's aspect (each side a multiple of 32, at least 32)."""
        pixels = self.config.input_pixels
        if pixels is None or not self.free_shape or self.config.input_size is not None:
            return self.input_hw
        rows = math.sqrt(pixels * height / max(1, width))
        cols = pixels / max(rows, 1.0)
        return max(32, int(round(rows / 32)) * 32), max(32, int(round(cols / 32)) * 32)

    def infer(self, image_bgr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One letterboxed pass: (N×4 xyxy boxes in ``image_bgr`` pixels, N×C class scores)."""
        hw = self.input_for(image_bgr.shape[1], image_bgr.shape[0])
        net_img, lb = letterbox(image_bgr, hw)
        outs = self.session.run(None, {self.input_name: to_blob(net_img)})
        boxes, scores = decode_output(self.layout, outs, len(self.names), self.anchors, hw)
        return lb.to_image(boxes), scores

    def passes(self, width: int, height: int) -> list[tuple[int, int, int, int]]:
        """Image windows (x, y, w, h) to run: the whole frame, plus tiles for wide frames."""
        windows = [(0, 0, width, height)]
        aspect = max(width, height) / max(1, min(width, height))
        if self.config.tile_aspect is not None and aspect >= self.config.tile_aspect:
            windows += tile_windows(width, height, self.config.tile_size, self.config.tile_overlap)
        return windows

    def detect_windows(self, image_bgr: np.ndarray, windows: Sequence[tuple[int, int, int, int]]
                       ) -> list[Detection]:
        """Detections on the image windows (x, y, w, h), all run as ONE batch (the model's
        batch dimension must be free), in full-image pixels, merged with NMS, best first.
        A box cut by a window edge inside the image is dropped (the object reaches beyond
        the window: the whole-frame pass sees it)."""
        return self.scan_windows(image_bgr, windows)[0]

    def scan_windows(self, image_bgr: np.ndarray, windows: Sequence[tuple[int, int, int, int]],
                     floor: float | None = None) -> tuple[list[Detection], list[Detection]]:
        """:meth:`detect_windows`, and the same detections down to a score of ``floor`` (none
        without it; boxes a window edge cuts are dropped from both): how close the model
        came to a box where it found none is evidence too. One inference for both."""
        if not windows:
            return [], []
        h, w = image_bgr.shape[:2]
        batch, boxes_lb = window_batch(image_bgr, windows, self.input_hw)
        outs = self.session.run(None, {self.input_name: batch})
        per_window, weak = [], []
        low = None if floor is None else np.minimum(self.thresholds, floor)
        for k, lb in enumerate(boxes_lb):
            boxes, scores = decode_output(self.layout, [o[k : k + 1] for o in outs], len(self.names),
                                          self.anchors, self.input_hw)
            boxes = lb.to_image(boxes)
            per_window.append(select(boxes, scores, self.thresholds))
            if low is not None:
                weak.append(select(boxes, scores, low))
        return (self._merge(per_window, windows, w, h),
                self._merge(weak, windows, w, h) if low is not None else [])

    def _finish(self, boxes: np.ndarray, scores: np.ndarray, ids: np.ndarray, w: int, h: int
                ) -> list[Detection]:
        boxes[:, [0, 2]] = np.clip(boxes[:, [0, 2]], 0, w)  # (out= on a fancy index writes a copy)
        boxes[:, [1, 3]] = np.clip(boxes[:, [1, 3]], 0, h)
        groups = self.nms_class[ids]
        keep = nms(boxes, scores, groups, self.config.iou_threshold)
        if self.config.contain_threshold is not None:
            keep = merge_contained(boxes, scores, groups, keep, self.config.contain_threshold)
        keep = keep[: self.config.max_detections]
        return [
            Detection(
                class_id=int(ids[k]), label=self.names[ids[k]], role=self.roles[ids[k]],
                score=float(min(1.0, scores[k])), box=tuple(float(v) for v in boxes[k]),
            )
            for k in keep
        ]

    def detect(self, image_bgr: np.ndarray, deadline: float | None = None) -> list[Detection]:
        """Detections in image pixels, merged over all passes, best first.

        With a ``deadline`` (``time.perf_counter()`` seconds) the whole-frame pass always
        runs and each tile only while the previous pass's time still fits before it: a
        real-time frame sheds tiles rather than arriving late. :attr:`shed` counts the
        tiles the last call left out."""
        h, w = image_bgr.shape[:2]
        windows = self.passes(w, h)
        per_window: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        last = 0.0
        for x, y, ww, hh in windows:
            t0 = time.perf_counter()
            if deadline is not None and per_window and t0 + last > deadline:
                break
            per_window.append(select(*self.infer(image_bgr[y : y + hh, x : x + ww]), self.thresholds))
            last = time.perf_counter() - t0
        self.shed = len(windows) - len(per_window)
        return self._merge(per_window, windows[: len(per_window)], w, h)

    def _merge(self, per_window: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
               windows: Sequence[tuple[int, int, int, int]], w: int, h: int) -> list[Detection]:
        """Each window's selected (boxes, scores, ids) in full-image pixels, without the boxes
        a window edge inside the image cuts, then NMS over all."""
        all_boxes, all_scores, all_ids = [], [], []
        for (boxes, best, ids), (x, y, ww, hh) in zip(per_window, windows, strict=True):
            if (ww, hh) != (w, h):
                ok = _inside_tile(boxes, ww, hh, x > 0, y > 0, x + ww < w, y + hh < h)
                boxes, best, ids = boxes[ok], best[ok], ids[ok]
            boxes[:, [0, 2]] += x
            boxes[:, [1, 3]] += y
            all_boxes.append(boxes)
            all_scores.append(best)
            all_ids.append(ids)
        return self._finish(np.concatenate(all_boxes), np.concatenate(all_scores),
                            np.concatenate(all_ids), w, h)
