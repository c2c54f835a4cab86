"""The crop model in 8 bits: the same person model, 1.8× faster per crop on this CPU.

The LiDAR-guided crops (:mod:`services.vision.crops`) run the person model (YOLOv8s,
11 M weights) at 160×160: 21 ms a crop with one onnxruntime thread on this machine's
AVX2 cores, so after the whole-frame pass one crop fits a 10 Hz frame's budget, and the
crops that confirm a lying person are mostly shed live (docs/benchmarks.md). onnxruntime's
static quantization (QDQ: int8 weights per output channel, uint8 activations with
min–max ranges) makes it 12 ms a crop (4 crops: 86 → 47 ms).

What stays in float, measured on KITTI (``sarbot eval fusion`` on both folders, pooled,
camera alone / fused persons; float 7/10 / 8/10): everything quantized, 4–5/10 / 5–6/10;
the first convolution (raw pixels) and the detection head's output convolutions and box
decoding (class scores, the DFL's box distributions, the anchors) in float: 7/10 / 8/10,
the same boxes as the float model. The head is the Ultralytics ``Detect`` module (the one
holding ``dfl``); its branches' first two convolutions are quantized.

The activation ranges come from random square windows of frames the caller supplies (the
set-up renders the simulator's: no recorded data ships with sarbot); on KITTI, which they
do not come from, the result matched the float model's.
"""

from __future__ import annotations

import re
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from services.vision.detector import window_batch

#: A branch's first two convolutions inside the head: ``/model.22/cv2.0/cv2.0.1/...``.
_BRANCH_BODY = re.compile(r"/cv[23]\.\d+/cv[23]\.\d+\.[01]/")
_HEAD = re.compile(r"^(/model\.\d+/)dfl/")


class QuantizeError(ValueError):
    """The graph is not an Ultralytics YOLOv8 export this module understands."""


def float_nodes(names: Sequence[str]) -> list[str]:
    """The nodes left in float: the first module's (``/model.0/``) and the head's, except
    its branches' first two convolutions (and their activations)."""
    heads = {m.group(1) for n in names if (m := _HEAD.match(n))}
    if len(heads) != 1:
        raise QuantizeError(f"expected one YOLOv8 Detect head (a 'dfl' node), found {len(heads)}")
    head = heads.pop()
    return [n for n in names
            if n.startswith("/model.0/") or (n.startswith(head) and not _BRANCH_BODY.search(n))]


def sample_windows(images: Sequence[np.ndarray], per_image: int, min_side: int = 64,
                   seed: int = 0) -> Iterator[tuple[np.ndarray, list[tuple[int, int, int, int]]]]:
    """Each image with ``per_image`` random square windows (x, y, side, side) from
    ``min_side`` to the short side (at most 320: what the crops cut)."""
    rng = np.random.default_rng(seed)
    for image in images:
        h, w = image.shape[:2]
        top = max(min_side + 1, min(h, w, 320))
        windows = []
        for _ in range(per_image):
            s = int(rng.integers(min(min_side, top - 1), top))
            windows.append((int(rng.integers(0, w - s + 1)), int(rng.integers(0, h - s + 1)), s, s))
        yield image, windows


def calibration(side: int, images: Sequence[np.ndarray], per_image: int = 6) -> list[np.ndarray]:
    """Batches of random windows of ``images`` (BGR frames), as a ``side``×``side`` crop
    model is fed them (:meth:`services.vision.detector.Detector.scan_windows`)."""
    return [window_batch(image, windows, (side, side))[0]
            for image, windows in sample_windows(images, per_image)]


def quantize(model: bytes, samples: Sequence[np.ndarray]) -> bytes:
    """``model`` (a YOLOv8 crop model: side×side, free batch) in 8 bits, its activation
    ranges from ``samples`` (N×3×side×side batches, :func:`calibration`)."""
    import onnx
    from onnxruntime.quantization import (
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    if not samples:
        raise QuantizeError("no frames to calibrate on")
    graph = onnx.load_from_string(model).graph
    name = graph.input[0].name

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self._left = iter([s[i : i + 1] for s in samples for i in range(len(s))])

        def get_next(self) -> dict[str, np.ndarray] | None:
            x = next(self._left, None)
            return None if x is None else {name: x}

    with tempfile.TemporaryDirectory(prefix="sarbot-quantize-") as tmp:
        src, pre, out = Path(tmp) / "float.onnx", Path(tmp) / "pre.onnx", Path(tmp) / "int8.onnx"
        src.write_bytes(model)
        quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
        keep = float_nodes([n.name for n in onnx.load(str(pre)).graph.node])  # the names it kept
        quantize_static(str(pre), str(out), Reader(), quant_format=QuantFormat.QDQ, per_channel=True,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        calibrate_method=CalibrationMethod.MinMax, nodes_to_exclude=keep)
        return out.read_bytes()
