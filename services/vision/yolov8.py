"""Give a static Ultralytics YOLOv8 ONNX export another input size.

An export at 640×640 bakes its anchor grid (1×2×N cell centres), its strides (1×N) and the
N of the DFL reshapes in as constants, so it only runs at 640×640. A wide camera frame
(KITTI's 1242×375) squeezed into that square shrinks a 30 px pedestrian to 15 px. Each
constant is regenerated here for the grid of an input (H, W) that is a multiple of 32: the
convolutions do not care, and regenerating at 640×640 gives back the shipped constants
bit for bit (:func:`resize` checks that the ones it replaces are exactly those).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import onnx

STRIDES = (8, 16, 32)


class ResizeError(ValueError):
    """The graph is not a static YOLOv8 export this module understands."""


def anchor_grid(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(1×2×N cell centres in grid units, 1×N strides) of YOLOv8's three heads."""
    points, strides = [], []
    for s in STRIDES:
        gy, gx = np.meshgrid(np.arange(height // s), np.arange(width // s), indexing="ij")
        points.append(np.stack([gx.ravel() + 0.5, gy.ravel() + 0.5]))
        strides.append(np.full(gx.size, float(s)))
    return (np.concatenate(points, 1)[None].astype(np.float32),
            np.concatenate(strides)[None].astype(np.float32))


def resize(model_bytes: bytes, height: int, width: int, batch: bool = False) -> bytes:
    """The serialized model with input ``height × width`` (multiples of 32); with ``batch``
    its batch dimension is free (``N × 3 × height × width``: several crops in one run):
    the reshapes' leading 1 becomes 0 (keep the input's batch)."""
    import onnx
    from onnx import numpy_helper

    if height % 32 or width % 32 or height <= 0 or width <= 0:
        raise ResizeError(f"input {height}×{width}: both sides must be positive multiples of 32")
    model = onnx.load_from_string(model_bytes)
    dims = model.graph.input[0].type.tensor_type.shape.dim
    h0, w0 = dims[2].dim_value, dims[3].dim_value
    if not h0 or not w0:
        raise ResizeError("the model's input size is not static")
    old_points, old_strides = anchor_grid(h0, w0)
    n_old = old_points.shape[2]
    points, strides = anchor_grid(height, width)
    n_new = points.shape[2]
    replaced = 0
    for i, tensor in enumerate(model.graph.initializer):
        arr = numpy_helper.to_array(tensor)
        if arr.dtype == np.float32 and arr.shape == (1, 2, n_old):
            if not np.array_equal(arr, old_points):
                raise ResizeError(f"{tensor.name}: not the anchor grid of a {h0}×{w0} input")
            new = points
        elif arr.dtype == np.float32 and arr.shape == (1, n_old):
            if not np.array_equal(arr, old_strides):
                raise ResizeError(f"{tensor.name}: not the strides of a {h0}×{w0} input")
            new = strides
        elif arr.dtype == np.int64 and arr.ndim == 1 and n_old in arr.tolist():
            new = np.where(arr == n_old, n_new, arr)
        else:
            continue
        model.graph.initializer[i].CopyFrom(numpy_helper.from_array(new, tensor.name))
        replaced += 1
    if replaced < 2:
        raise ResizeError("no anchor grid and strides found: not a static YOLOv8 export")
    for node in model.graph.node:
        if node.op_type == "Resize" and len(node.input) >= 4 and node.input[3]:
            raise ResizeError(f"{node.name}: upsampling to fixed sizes cannot be resized")
    dims[2].dim_value, dims[3].dim_value = height, width
    model.graph.output[0].type.tensor_type.shape.dim[2].dim_value = n_new
    if batch:
        _free_batch(model)
    del model.graph.value_info[:]
    for prop in model.metadata_props:
        if prop.key == "imgsz":
            prop.value = f"[{height}, {width}]"
    onnx.checker.check_model(model)
    return bytes(model.SerializeToString())


def _free_batch(model: onnx.ModelProto) -> None:
    """Make the batch dimension symbolic: every Reshape's constant shape starting with 1
    starts with 0 instead (ONNX: copy that dimension from the input)."""
    from onnx import numpy_helper

    shapes = {n.input[1] for n in model.graph.node if n.op_type == "Reshape" and len(n.input) > 1}
    for i, tensor in enumerate(model.graph.initializer):
        if tensor.name not in shapes:
            continue
        arr = numpy_helper.to_array(tensor)
        if arr.dtype == np.int64 and arr.ndim == 1 and len(arr) and arr[0] == 1:
            new = arr.copy()
            new[0] = 0
            model.graph.initializer[i].CopyFrom(numpy_helper.from_array(new, tensor.name))
    for node in model.graph.node:
        if node.op_type == "Reshape":
            for attr in node.attribute:
                if attr.name == "allowzero" and attr.i:
                    raise ResizeError(f"{node.name}: allowzero reshapes cannot take a free batch")
    for value in (model.graph.input[0], model.graph.output[0]):
        dim = value.type.tensor_type.shape.dim[0]
        dim.ClearField("dim_value")
        dim.dim_param = "batch"
