"""The person model: resizing a static YOLOv8 export, the input a frame's aspect gets, the
COCO model's persons giving way, and the installed model on real photos of people."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from common.data import data_root
from common.messages import Detection
from services.vision import models, yolov8
from services.vision.detector import DetectorConfig
from services.vision.params import VisionParams
from services.vision.persons import Detectors, PersonModel, build
from tests.helpers import CI, require


def yolov8_graph(side: int, head: list[Any], mean: str, extra: list[Any] | None = None) -> bytes:
    """A graph holding YOLOv8's baked constants: out = ``mean`` (what the ``head`` nodes make
    of the input) + anchors·strides, reshaped to 1×2×N; N = cells of the three strides at
    ``side``×``side``; ``extra``: the head's own initializers."""
    points, strides = yolov8.anchor_grid(side, side)
    n = points.shape[2]
    nodes = [*head,
             helper.make_node("Mul", ["anchors", "strides"], ["a"]),  # 1×2×N
             helper.make_node("Add", ["a", mean], ["y0"]),
             helper.make_node("Reshape", ["y0", "shape"], ["y"])]
    inits = [numpy_helper.from_array(points, "anchors"), numpy_helper.from_array(strides, "strides"),
             *(extra or []), numpy_helper.from_array(np.array([1, 2, n], dtype=np.int64), "shape")]
    graph = helper.make_graph(
        nodes, "tiny", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, side, side])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 2, n])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    return bytes(model.SerializeToString())


def tiny_yolov8(side: int = 64) -> bytes:
    """out = pooled input + anchors·strides (see :func:`yolov8_graph`)."""
    return yolov8_graph(side, [
        helper.make_node("AveragePool", ["x"], ["p"], kernel_shape=[32, 32], strides=[32, 32]),
        helper.make_node("ReduceMean", ["p"], ["m"], axes=[1, 2, 3], keepdims=0),  # 1
    ], "m")


def run(model: bytes, h: int, w: int) -> np.ndarray:
    s = ort.InferenceSession(model, providers=["CPUExecutionProvider"])
    return np.asarray(s.run(None, {"x": np.zeros((1, 3, h, w), np.float32)})[0])


def test_resize_regenerates_the_grid_and_is_exact_at_the_shipped_size() -> None:
    model = tiny_yolov8()
    same = yolov8.resize(model, 64, 64)
    assert np.array_equal(run(same, 64, 64), run(model, 64, 64))
    wide = run(yolov8.resize(model, 64, 192), 64, 192)
    points, strides = yolov8.anchor_grid(64, 192)
    assert wide.shape == (1, 2, points.shape[2]) and np.allclose(wide, points * strides)
    assert onnx.load_from_string(yolov8.resize(model, 64, 192)).graph.input[0].type.tensor_type \
        .shape.dim[3].dim_value == 192


def test_resize_refuses_what_it_cannot_do() -> None:
    with pytest.raises(yolov8.ResizeError, match="multiples of 32"):
        yolov8.resize(tiny_yolov8(), 64, 100)
    points, _ = yolov8.anchor_grid(64, 64)
    other = onnx.load_from_string(tiny_yolov8())
    other.graph.initializer[0].CopyFrom(numpy_helper.from_array(points + 1, "anchors"))
    with pytest.raises(yolov8.ResizeError, match="not the anchor grid"):
        yolov8.resize(bytes(other.SerializeToString()), 64, 128)


def test_the_input_follows_the_frame_aspect(tmp_path: Path) -> None:
    path = tmp_path / "m.onnx"
    path.write_bytes(tiny_yolov8())
    person = PersonModel(path, DetectorConfig(), input_height=640, max_width=2048)
    assert person.input_for(1242, 375) == (640, 2048)  # KITTI: capped
    assert person.input_for(640, 480) == (640, 864)
    assert person.input_for(480, 640) == (864, 640)
    assert person.input_for(500, 500) == (640, 640)


class Fixed:
    """A stand-in detector returning fixed boxes (what Detectors combines is under test)."""

    def __init__(self, dets: list[Detection]) -> None:
        self.dets, self.model_name, self._name = dets, "fixed", "fixed"

    def detect(self, image: np.ndarray, deadline: float | None = None) -> list[Detection]:
        return list(self.dets)


def det(label: str, score: float) -> Detection:
    return Detection(class_id=0, label=label, role="victim" if label == "person" else "obstacle",
                     score=score, box=(0, 0, 10, 10))


def test_the_coco_models_persons_give_way_to_the_person_models() -> None:
    coco = Fixed([det("person", 0.9), det("car", 0.8)])
    person = Fixed([det("person", 0.6), det("person", 0.7)])
    both = Detectors(coco, person)  # type: ignore[arg-type]
    got = both.detect(np.zeros((4, 4, 3), np.uint8))
    assert [(d.label, d.score) for d in got] == [("car", 0.8), ("person", 0.7), ("person", 0.6)]
    alone = Detectors(coco)  # type: ignore[arg-type]
    assert [d.label for d in alone.detect(np.zeros((4, 4, 3), np.uint8))] == ["person", "car"]


def installed() -> None:
    try:
        models.person_model_path()
        models.model_path()
    except models.ModelError as exc:
        if CI:
            raise
        pytest.skip(str(exc))


# at the default threshold (0.5, chosen on KITTI): zidane's second man scores 0.40, the
# bus's fourth person (cut by the frame edge) 0.29
@pytest.mark.parametrize("name, at_least", [("zidane.jpg", 1), ("bus.jpg", 3), ("astronaut.png", 1)])
def test_the_installed_person_model_finds_the_people_of_real_photos(name: str, at_least: int) -> None:
    installed()
    path = require(data_root() / "images" / "people" / name)
    image = cv2.imread(str(path))
    dets = build(VisionParams(threads=1, person_model=True)).detect(image)
    people = [d for d in dets if d.label == "person"]
    assert len(people) >= at_least and all(d.role == "victim" for d in people)
    h, w = image.shape[:2]
    assert all(0 <= d.box[0] < d.box[2] <= w and 0 <= d.box[1] < d.box[3] <= h for d in people)


def test_models_list_shows_every_model_with_sha256_and_licence() -> None:
    installed()
    listed = {m["name"]: m for m in models.listing()}
    int8 = models.crops_int8_name(models.CROP_SIDE)
    assert set(listed) == {models.ONNX_NAME, models.PERSON_ONNX_NAME, int8}
    assert listed[models.PERSON_ONNX_NAME]["sha256"] == models.PERSON_ONNX_SHA256
    assert "AGPL-3.0" in listed[models.PERSON_ONNX_NAME]["licence"]
    assert "AGPL-3.0" in listed[int8]["licence"]
