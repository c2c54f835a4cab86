"""Darknet (.cfg + .weights) → ONNX converter for the YOLOv3/YOLOv3-tiny family.

The graph is built layer by layer from the .cfg with ``onnx.helper``; batch normalisation
is folded into the convolution weights (Darknet's ``(x - mean) / (sqrt(var) + 1e-6)``),
``[maxpool]`` keeps Darknet's implicit ``padding = size - 1`` (so the stride-1, size-2
pool of YOLOv3-tiny keeps 13×13), and every ``[yolo]`` layer becomes a graph output holding
the raw head tensor ``1 × A·(5+C) × H × W``. The anchors, masks, class count and class
names go into the model's metadata, where :mod:`services.vision.detector` finds them.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

OPSET = 17
INPUT_NAME = "images"
#: ``custom_metadata_map`` value of ``format`` for models made here.
FORMAT = "darknet-yolo"


class DarknetError(ValueError):
    """The .cfg or .weights file cannot be converted; the message names the file and section."""


@dataclass
class Section:
    """One ``[type]`` block of a .cfg file, with its 0-based layer index (``[net]`` is -1)."""

    type: str
    index: int
    options: dict[str, str] = field(default_factory=dict)
    line: int = 0

    def get_int(self, key: str, default: int | None = None) -> int:
        return int(self._get(key, default))

    def get_str(self, key: str, default: str | None = None) -> str:
        return self._get(key, default)

    def get_ints(self, key: str) -> list[int]:
        return [int(v) for v in self._get(key, None).split(",") if v.strip()]

    def _get(self, key: str, default: object) -> str:
        if key in self.options:
            return self.options[key]
        if default is None:
            raise DarknetError(f"line {self.line}: [{self.type}] needs '{key}'")
        return str(default)


def parse_cfg(text: str) -> list[Section]:
    """Sections of a Darknet .cfg in order; the first must be ``[net]``."""
    sections: list[Section] = []
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        if line.startswith("["):
            if not line.endswith("]"):
                raise DarknetError(f"line {lineno}: malformed section header {raw!r}")
            sections.append(Section(line[1:-1].strip(), len(sections) - 1, line=lineno))
        elif "=" in line and sections:
            key, _, value = line.partition("=")
            sections[-1].options[key.strip()] = value.strip()
        else:
            raise DarknetError(f"line {lineno}: expected 'key=value' or '[section]', got {raw!r}")
    if not sections or sections[0].type not in ("net", "network"):
        raise DarknetError("the .cfg does not start with a [net] section")
    return sections


@dataclass(frozen=True)
class YoloHead:
    """What the detector needs to decode one raw head output."""

    output: str
    anchors: list[tuple[float, float]]
    classes: int


class _Weights:
    """Sequential reader of the float32 blob that follows the .weights header."""

    def __init__(self, path: Path) -> None:
        raw = path.read_bytes()
        if len(raw) < 20:
            raise DarknetError(f"{path}: too short for a Darknet weights header")
        major, minor, _ = np.frombuffer(raw[:12], dtype="<i4")
        header = 20 if major * 10 + minor >= 2 else 16
        self.path = path
        self.data = np.frombuffer(raw[header:], dtype="<f4")
        self.pos = 0

    def take(self, n: int, what: str) -> np.ndarray:
        if self.pos + n > self.data.size:
            raise DarknetError(
                f"{self.path}: ends after {self.data.size} floats, {what} needs {self.pos + n}"
            )
        out = self.data[self.pos : self.pos + n]
        self.pos += n
        return out


def convert(
    cfg_path: Path, weights_path: Path, names: list[str] | None = None
) -> tuple[onnx.ModelProto, list[YoloHead]]:
    """Build the ONNX model of a Darknet network; input ``images`` is 1×3×H×W RGB in [0, 1].

    H and W are dynamic (multiples of 32 for YOLOv3-tiny). Raises :class:`DarknetError` when
    a layer type is unsupported or the weights do not match the .cfg.
    """
    sections = parse_cfg(cfg_path.read_text())
    net, layers = sections[0], sections[1:]
    weights = _Weights(weights_path)
    channels_in = net.get_int("channels", 3)
    nodes: list[onnx.NodeProto] = []
    inits: list[onnx.TensorProto] = []
    outputs: list[str] = []  # tensor name of each layer's output
    channels: list[int] = []
    heads: list[YoloHead] = []
    head_outputs: list[onnx.ValueInfoProto] = []

    def prev(k: int, i: int) -> int:
        return i + k if k < 0 else k

    for sec in layers:
        i = sec.index
        x = outputs[-1] if outputs else INPUT_NAME
        c = channels[-1] if channels else channels_in
        name = f"{sec.type}_{i}"
        if sec.type == "convolutional":
            out_c, size = sec.get_int("filters"), sec.get_int("size")
            stride, groups = sec.get_int("stride", 1), sec.get_int("groups", 1)
            pad = size // 2 if sec.get_int("pad", 0) else sec.get_int("padding", 0)
            if groups != 1:
                raise DarknetError(f"line {sec.line}: grouped convolutions are not supported")
            bias = weights.take(out_c, f"{name} biases").astype(np.float32)
            if sec.get_int("batch_normalize", 0):
                scale = weights.take(out_c, f"{name} scales")
                mean = weights.take(out_c, f"{name} mean")
                var = weights.take(out_c, f"{name} variance")
            w = weights.take(out_c * c * size * size, f"{name} weights").reshape(out_c, c, size, size)
            if sec.get_int("batch_normalize", 0):
                k = (scale / (np.sqrt(var) + 1e-6)).astype(np.float32)
                w = w * k[:, None, None, None]
                bias = bias - mean * k
            inits += [
                numpy_helper.from_array(np.ascontiguousarray(w, dtype=np.float32), f"{name}.w"),
                numpy_helper.from_array(bias.astype(np.float32), f"{name}.b"),
            ]
            act = sec.get_str("activation", "linear")
            conv_out = name if act == "linear" else f"{name}.conv"
            nodes.append(helper.make_node(
                "Conv", [x, f"{name}.w", f"{name}.b"], [conv_out], name=f"{name}.conv",
                kernel_shape=[size, size], strides=[stride, stride], pads=[pad] * 4,
            ))
            if act == "leaky":
                nodes.append(helper.make_node("LeakyRelu", [conv_out], [name], alpha=0.1))
            elif act != "linear":
                raise DarknetError(f"line {sec.line}: activation {act!r} is not supported")
            outputs.append(name)
            channels.append(out_c)
        elif sec.type == "maxpool":
            size, stride = sec.get_int("size"), sec.get_int("stride", 1)
            padding = sec.get_int("padding", size - 1)
            nodes.append(helper.make_node(
                "MaxPool", [x], [name], kernel_shape=[size, size], strides=[stride, stride],
                pads=[padding // 2, padding // 2, padding - padding // 2, padding - padding // 2],
            ))
            outputs.append(name)
            channels.append(c)
        elif sec.type == "upsample":
            stride = sec.get_int("stride", 2)
            scales = numpy_helper.from_array(
                np.array([1, 1, stride, stride], dtype=np.float32), f"{name}.scales"
            )
            inits.append(scales)
            nodes.append(helper.make_node(
                "Resize", [x, "", f"{name}.scales"], [name], mode="nearest",
                coordinate_transformation_mode="asymmetric", nearest_mode="floor",
            ))
            outputs.append(name)
            channels.append(c)
        elif sec.type == "route":
            srcs = [prev(k, i) for k in sec.get_ints("layers")]
            if any(not 0 <= s < i for s in srcs):
                raise DarknetError(f"line {sec.line}: route to a layer that does not exist yet")
            if len(srcs) == 1:
                outputs.append(outputs[srcs[0]])
            else:
                nodes.append(helper.make_node("Concat", [outputs[s] for s in srcs], [name], axis=1))
                outputs.append(name)
            channels.append(sum(channels[s] for s in srcs))
        elif sec.type == "shortcut":
            src = prev(sec.get_int("from"), i)
            nodes.append(helper.make_node("Add", [x, outputs[src]], [name]))
            outputs.append(name)
            channels.append(c)
        elif sec.type == "yolo":
            mask = sec.get_ints("mask")
            all_anchors = [float(v) for v in sec.get_str("anchors").split(",")]
            pairs = list(zip(all_anchors[0::2], all_anchors[1::2], strict=True))
            classes = sec.get_int("classes")
            if c != len(mask) * (5 + classes):
                raise DarknetError(
                    f"line {sec.line}: [yolo] expects {len(mask) * (5 + classes)} channels, got {c}"
                )
            nodes.append(helper.make_node("Identity", [x], [name]))
            heads.append(YoloHead(name, [pairs[m] for m in mask], classes))
            head_outputs.append(helper.make_tensor_value_info(
                name, TensorProto.FLOAT, [1, c, f"{name}_h", f"{name}_w"]
            ))
            outputs.append(name)
            channels.append(c)
        else:
            raise DarknetError(f"line {sec.line}: layer type [{sec.type}] is not supported")

    left = weights.data.size - weights.pos
    if left:
        raise DarknetError(f"{weights_path}: {left} floats left over: weights do not match the .cfg")
    if not heads:
        raise DarknetError(f"{cfg_path}: no [yolo] layer")

    graph = helper.make_graph(
        nodes, cfg_path.stem.replace("-", "_"),
        [helper.make_tensor_value_info(INPUT_NAME, TensorProto.FLOAT, [1, channels_in, "H", "W"])],
        head_outputs, initializer=inits,
    )
    model = helper.make_model(
        graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="sarbot-darknet"
    )
    model.ir_version = 8
    meta = {
        "format": FORMAT,
        "heads": json.dumps([[h.output, h.anchors, h.classes] for h in heads]),
        "names": json.dumps(names or [str(k) for k in range(heads[0].classes)]),
        "input_size": json.dumps([net.get_int("height", 416), net.get_int("width", 416)]),
        "source": f"{cfg_path.name} + {weights_path.name}",
    }
    onnx.helper.set_model_props(model, meta)
    return model, heads
