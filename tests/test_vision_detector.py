"""Detector: output layouts (small ONNX graphs), letterbox, NMS, roles, tiling, real photos."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from common.data import data_root
from common.geometry import iou_matrix
from services.vision.detector import (
    Detector,
    DetectorConfig,
    ModelFormatError,
    decode_darknet,
    letterbox,
    merge_contained,
    nms,
    role_for,
    tile_windows,
)
from tests.helpers import installed_model, require

NAMES = {0: "person", 1: "car", 2: "door"}


def table_model(path: Path, table: np.ndarray, input_hw: tuple[int, int] = (640, 640),
                names: dict[int, str] | None = None) -> Path:
    """An ONNX model whose single output is ``table`` (tied to the input, so it must run)."""
    nodes = [
        helper.make_node("ReduceMean", ["images"], ["mean"], keepdims=0),
        helper.make_node("Mul", ["mean", "zero"], ["nothing"]),
        helper.make_node("Add", ["table", "nothing"], ["output0"]),
    ]
    graph = helper.make_graph(
        nodes, "table",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, *input_hw])],
        [helper.make_tensor_value_info("output0", TensorProto.FLOAT, list(table.shape))],
        initializer=[numpy_helper.from_array(table.astype(np.float32), "table"),
                     numpy_helper.from_array(np.array(0, dtype=np.float32), "zero")],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    helper.set_model_props(model, {"names": str(names or NAMES), "stride": "32"})
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


# Boxes in 640×640 input pixels (cx, cy, w, h) and their class scores.
ROWS = [
    ((320, 320, 100, 200), (0.90, 0.0, 0.0)),  # person
    ((325, 322, 100, 196), (0.80, 0.0, 0.0)),  # same person, lower score: NMS removes it
    ((325, 322, 100, 196), (0.0, 0.70, 0.0)),  # a car at that place: another class, kept
    ((100, 500, 40, 80), (0.0, 0.0, 0.60)),  # door
    ((500, 100, 30, 30), (0.0, 0.10, 0.0)),  # car under the threshold
]


def v5_table() -> np.ndarray:
    """YOLOv5 layout 1×N×(5+C): objectness 1 times class probabilities."""
    return np.array([[*box, 1.0, *cls] for box, cls in ROWS])[None]


def v8_table() -> np.ndarray:
    """YOLOv8/v11 layout 1×(4+C)×N: no objectness, transposed."""
    return np.array([[*box, *cls] for box, cls in ROWS]).T[None]


@pytest.mark.parametrize("layout,table", [("yolov5", v5_table()), ("yolov8", v8_table())])
def test_ultralytics_layouts_decode_nms_and_map_back(
    tmp_path: Path, layout: str, table: np.ndarray
) -> None:
    det = Detector(table_model(tmp_path / "m.onnx", table), DetectorConfig(threads=1))
    assert det.layout == layout and det.input_hw == (640, 640)
    assert det.names == ["person", "car", "door"]
    # A 1280×960 frame: scale 0.5, 80 px of vertical padding in the 640×640 input.
    out = det.detect(np.zeros((960, 1280, 3), np.uint8))
    assert [(d.label, d.role) for d in out] == [
        ("person", "victim"), ("car", "obstacle"), ("door", "door")]
    person = out[0]
    assert person.score == pytest.approx(0.9)
    np.testing.assert_allclose(person.box, (540, 280, 740, 680), atol=1e-3)
    np.testing.assert_allclose(out[2].box, (160, 760, 240, 920), atol=1e-3)


def test_thresholds_per_class(tmp_path: Path) -> None:
    config = DetectorConfig(class_thresholds={"car": 0.05, "door": 0.9})
    det = Detector(table_model(tmp_path / "m.onnx", v5_table()), config)
    labels = sorted(d.label for d in det.detect(np.zeros((640, 640, 3), np.uint8)))
    assert labels == ["car", "car", "person"]


def test_wrong_layout_is_a_clear_error(tmp_path: Path) -> None:
    bad = table_model(tmp_path / "bad.onnx", np.zeros((1, 7, 9, 9)))
    with pytest.raises(ModelFormatError, match="expected one"):
        Detector(bad)
    mismatch = table_model(tmp_path / "mm.onnx", np.zeros((1, 100, 12)), names={0: "a", 1: "b"})
    with pytest.raises(ModelFormatError):
        Detector(mismatch).detect(np.zeros((64, 64, 3), np.uint8))


def test_darknet_decoding_of_one_cell() -> None:
    """A single confident anchor at grid cell (row 2, col 5) of a 13×13 head."""
    na, nc = 3, 2
    head = np.full((1, na * (5 + nc), 13, 13), -20.0, dtype=np.float32)
    a = 1  # second anchor of this head
    base = a * (5 + nc)
    head[0, base + 0, 2, 5] = 0.0  # sigmoid 0.5: centre of the cell
    head[0, base + 1, 2, 5] = 0.0
    head[0, base + 2, 2, 5] = np.log(2.0)  # twice the anchor width
    head[0, base + 3, 2, 5] = 0.0
    head[0, base + 4, 2, 5] = 20.0  # objectness ≈ 1
    head[0, base + 6, 2, 5] = 20.0  # class 1
    anchors = [[(10.0, 14.0), (81.0, 82.0), (135.0, 169.0)]]
    xywh, probs = decode_darknet([head], anchors, (416, 416))
    row = (2 * 13 + 5) * na + a
    np.testing.assert_allclose(xywh[row], (5.5 * 32, 2.5 * 32, 162.0, 82.0), rtol=1e-5)
    assert probs[row, 0] > 0.999 and probs[row, 2] > 0.999 and probs[row, 1] < 1e-6
    assert (probs[np.arange(len(probs)) != row, 0] < 1e-6).all()


def test_letterbox_round_trip() -> None:
    img = np.zeros((375, 1242, 3), np.uint8)
    out, lb = letterbox(img, (416, 416))
    assert out.shape == (416, 416, 3)
    box = np.array([[100.0, 50.0, 300.0, 350.0]])
    net = np.empty_like(box)
    net[:, [0, 2]] = box[:, [0, 2]] * lb.scale + lb.pad_x
    net[:, [1, 3]] = box[:, [1, 3]] * lb.scale + lb.pad_y
    np.testing.assert_allclose(lb.to_image(net), box)


def test_nms_is_class_aware_and_merge_absorbs_parts() -> None:
    boxes = np.array([[0, 0, 100, 100], [5, 5, 105, 105], [0, 0, 100, 100], [30, 30, 60, 60.0]])
    scores = np.array([0.9, 0.8, 0.7, 0.95])
    ids = np.array([0, 0, 1, 0])
    keep = nms(boxes, scores, ids, 0.45)
    assert sorted(keep.tolist()) == [0, 2, 3]
    merged = merge_contained(boxes, scores.copy(), ids, keep, 0.8)
    assert sorted(merged.tolist()) == [0, 2]  # the part inside box 0 is absorbed


def test_roles() -> None:
    assert role_for("person") == "victim"
    assert role_for("Door") == "door"
    assert role_for("stairs") == "stairs"
    assert role_for("chair") == "obstacle"
    assert role_for("chair", {"chair": "unknown"}) == "unknown"


def test_tiles_cover_wide_frames() -> None:
    tiles = tile_windows(1242, 375)
    assert len(tiles) >= 4 and all(t[2] == t[3] == 375 for t in tiles)
    covered = np.zeros(1242, bool)
    for x, _, w, _ in tiles:
        covered[x : x + w] = True
    assert covered.all()
    small = tile_windows(1242, 375, side=250)
    assert {t[1] for t in small} == {0, 125} and max(t[0] + t[2] for t in small) == 1242
    assert tile_windows(416, 416) == [(0, 0, 416, 416)]


def real_image(*parts: str) -> np.ndarray:
    path = require(data_root().joinpath(*parts))
    img = cv2.imread(str(path))
    assert img is not None
    return img


def test_yolov3_tiny_finds_the_people_on_real_photos() -> None:
    det = Detector(installed_model())
    bus = det.detect(real_image("images", "people", "bus.jpg"))
    victims = [d for d in bus if d.role == "victim"]
    assert len(victims) >= 3
    assert any(d.label == "bus" and d.role == "obstacle" for d in bus)
    zidane = [d for d in det.detect(real_image("images", "people", "zidane.jpg"))
              if d.label == "person"]
    assert len(zidane) >= 2
    # both people stand in the frame's left and right halves
    centres = sorted((d.box[0] + d.box[2]) / 2 for d in zidane)
    assert centres[0] < 640 < centres[-1]


def test_kitti_pedestrian_is_found() -> None:
    det = Detector(installed_model())
    img = real_image("kitti", "object", "image_2", "000000.png")
    people = [d for d in det.detect(img) if d.role == "victim"]
    label = np.array([[712.40, 143.00, 810.73, 307.92]])  # label_2/000000.txt
    assert people and iou_matrix(np.array([people[0].box]), label).max() >= 0.5


def test_a_wide_frame_runs_at_its_aspect_for_the_same_work(tmp_path: Path) -> None:
    det = Detector(installed_model(), DetectorConfig(input_pixels=416 * 416, tile_aspect=None))
    rows, cols = det.input_for(1242, 375)
    assert rows % 32 == 0 and cols % 32 == 0
    assert abs(rows * cols / 416**2 - 1) < 0.1 and abs(cols / rows - 1242 / 375) < 0.3
    assert det.input_for(416, 416) == (416, 416)
    square = Detector(installed_model(), DetectorConfig(tile_aspect=None))
    assert square.input_for(1242, 375) == (416, 416)
    fixed = Detector(table_model(tmp_path / "v8.onnx", v8_table()), DetectorConfig(input_pixels=10_000))
    assert fixed.input_for(1242, 375) == (640, 640)  # a fixed input stays as it is
    img = real_image("kitti", "object", "image_2", "000000.png")
    people = [d for d in det.detect(img) if d.role == "victim"]
    label = np.array([[712.40, 143.00, 810.73, 307.92]])  # label_2/000000.txt
    assert people and iou_matrix(np.array([people[0].box]), label).max() >= 0.5


def test_a_deadline_sheds_the_tiles_never_the_whole_frame() -> None:
    tiled = Detector(installed_model())
    whole = Detector(installed_model(), DetectorConfig(tile_aspect=None))
    img = real_image("kitti", "object", "image_2", "000000.png")
    passes = len(tiled.passes(img.shape[1], img.shape[0]))
    assert passes > 1
    late = tiled.detect(img, deadline=time.perf_counter())
    assert tiled.shed == passes - 1
    assert [d.box for d in late] == [d.box for d in whole.detect(img)]
    tiled.detect(img)
    assert tiled.shed == 0
