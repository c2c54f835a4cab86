"""The crop model in 8 bits: which nodes stay float, that the quantized graph computes what
the float one does, that set-up installs it once, and that on real photos it finds the
persons the float model finds."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from common.data import data_root
from common.geometry import iou_matrix
from services.vision import models
from services.vision.detector import Detector, DetectorConfig
from services.vision.params import VisionParams
from services.vision.persons import build
from services.vision.quantize import QuantizeError, float_nodes, quantize, sample_windows
from tests.helpers import CI, require

HEAD = "/model.22"
NAMES = ["/model.0/conv/Conv", "/model.0/act/Mul", "/model.1/conv/Conv", "/model.21/cv2/conv/Conv",
         f"{HEAD}/cv2.0/cv2.0.0/conv/Conv", f"{HEAD}/cv3.1/cv3.1.1/act/Mul", f"{HEAD}/cv2.0/cv2.0.2/Conv",
         f"{HEAD}/cv3.2/cv3.2.2/Conv", f"{HEAD}/Concat", f"{HEAD}/dfl/conv/Conv", f"{HEAD}/Sigmoid"]


def test_the_first_convolution_and_the_heads_outputs_stay_float() -> None:
    assert float_nodes(NAMES) == ["/model.0/conv/Conv", "/model.0/act/Mul", f"{HEAD}/cv2.0/cv2.0.2/Conv",
                                  f"{HEAD}/cv3.2/cv3.2.2/Conv", f"{HEAD}/Concat", f"{HEAD}/dfl/conv/Conv",
                                  f"{HEAD}/Sigmoid"]
    with pytest.raises(QuantizeError, match="Detect head"):
        float_nodes(["/model.0/conv/Conv", "/model.1/conv/Conv"])


def conv_graph(side: int = 32) -> bytes:
    """Convolutions named as an Ultralytics export names them, batch free."""
    rng = np.random.default_rng(1)
    layers = [("/model.0/conv/Conv", 3, 8, 3), ("/model.1/conv/Conv", 8, 8, 3),
              (f"{HEAD}/cv2.0/cv2.0.0/conv/Conv", 8, 8, 3), (f"{HEAD}/cv2.0/cv2.0.2/Conv", 8, 4, 1),
              (f"{HEAD}/dfl/conv/Conv", 4, 1, 1)]
    nodes, inits, x = [], [], "images"
    for k, (name, cin, cout, ks) in enumerate(layers):
        w = f"w{k}"
        inits.append(numpy_helper.from_array(rng.normal(0, 0.3, (cout, cin, ks, ks)).astype(np.float32), w))
        nodes.append(helper.make_node("Conv", [x, w], [f"y{k}"], name=name, pads=[ks // 2] * 4))
        x = f"y{k}"
    shape_in: list[str | int] = ["batch", 3, side, side]
    shape_out: list[str | int] = ["batch", 1, side, side]
    graph = helper.make_graph(nodes, "convs",
                              [helper.make_tensor_value_info("images", TensorProto.FLOAT, shape_in)],
                              [helper.make_tensor_value_info(x, TensorProto.FLOAT, shape_out)], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    return bytes(model.SerializeToString())


def test_the_quantized_graph_computes_what_the_float_one_does() -> None:
    model = conv_graph()
    rng = np.random.default_rng(2)
    samples = [rng.random((4, 3, 32, 32), dtype=np.float32) for _ in range(4)]
    q = quantize(model, samples)
    graph = onnx.load_from_string(q).graph
    assert any(n.op_type == "QuantizeLinear" for n in graph.node)
    weights_of = {n.name: n.input[1] for n in graph.node if n.op_type == "Conv"}
    inits = {t.name for t in graph.initializer}
    assert weights_of["/model.0/conv/Conv"] in inits  # float weights, straight from an initializer
    assert weights_of["/model.1/conv/Conv"] not in inits  # through a DequantizeLinear
    x = rng.random((2, 3, 32, 32), dtype=np.float32)
    ref = ort.InferenceSession(model, providers=["CPUExecutionProvider"]).run(None, {"images": x})[0]
    got = ort.InferenceSession(q, providers=["CPUExecutionProvider"]).run(None, {"images": x})[0]
    assert got.shape == ref.shape
    assert np.abs(got - ref).mean() <= 0.1 * np.abs(ref).mean()  # 8 bits through two random layers
    assert np.corrcoef(got.ravel(), ref.ravel())[0, 1] >= 0.99
    with pytest.raises(QuantizeError, match="no frames"):
        quantize(model, [])


def test_sample_windows_are_squares_inside_the_frame_and_reproducible() -> None:
    images = [np.zeros((480, 640, 3), np.uint8), np.zeros((70, 90, 3), np.uint8)]
    first = [w for _, ws in sample_windows(images, 5) for w in ws]
    assert first == [w for _, ws in sample_windows(images, 5) for w in ws]
    for (x, y, s, t), (h, w) in zip(first, [(480, 640)] * 5 + [(70, 90)] * 5, strict=True):
        assert s == t and 0 <= x <= w - s and 0 <= y <= h - s and s <= 320


def test_the_8_bit_model_is_built_for_the_default_crop_input() -> None:
    assert VisionParams().crop_input == models.CROP_SIDE


def installed_int8() -> Path:
    path = models.crops_int8_path(models.CROP_SIDE)
    if path is None:
        if CI:
            raise AssertionError("the 8-bit crop model is not installed: `sarbot models install` builds it")
        pytest.skip("the 8-bit crop model is not installed (`sarbot models install`)")
    return path


def test_install_builds_the_8_bit_model_once(monkeypatch: pytest.MonkeyPatch) -> None:
    path = installed_int8()

    def no_quantize(*args: object) -> bytes:
        raise AssertionError("built again although it is installed")

    monkeypatch.setattr("services.vision.quantize.quantize", no_quantize)
    assert models.install_crops(lambda: [], models.CROP_SIDE) == path
    names = [m["name"] for m in models.listing()]
    assert models.crops_int8_name(models.CROP_SIDE) in names


def test_the_crops_run_in_8_bits_unless_asked_not_to() -> None:
    installed_int8()
    on = build(VisionParams(threads=1))
    off = build(VisionParams(threads=1, crop_int8=False))
    assert on.crops is not None and off.crops is not None
    assert on.crops.crop_detector(on.crop_input, on.crop_threshold).model_name.endswith("-int8")
    assert not off.crops.crop_detector(off.crop_input, off.crop_threshold).model_name.endswith("-int8")


@pytest.mark.parametrize("name", ["zidane.jpg", "bus.jpg", "astronaut.png"])
def test_on_real_photos_the_8_bit_crops_find_the_persons_the_float_ones_find(name: str) -> None:
    """Crops cut as the LiDAR-guided ones are (a square around each person, 30 % margin),
    around the persons the person model finds on the whole photo."""
    from services.vision import yolov8
    from services.vision.crops import square_window

    int8 = installed_int8()
    image = cv2.imread(str(require(data_root() / "images" / "people" / name)))
    assert image is not None
    h, w = image.shape[:2]
    people = [d for d in build(VisionParams(threads=1, person_model=True, crops=False)).detect(image)
              if d.label == "person"]
    windows = [square_window(np.array(d.box), 0.3, 64, w, h) for d in people]
    assert windows
    config = DetectorConfig(score_threshold=0.5, tile_aspect=None,
                            label_map={"Normal": "person", "Fall": "person"})
    side = models.CROP_SIDE
    ref = Detector(yolov8.resize(models.person_model_path().read_bytes(), side, side, batch=True),
                   config).detect_windows(image, windows)
    got = Detector(int8, config).detect_windows(image, windows)
    assert ref, "the float model finds someone"
    ious = iou_matrix(np.array([d.box for d in ref]), np.array([d.box for d in got]).reshape(-1, 4))
    assert len(got) == len(ref) and (ious.max(axis=1) >= 0.8).all()
