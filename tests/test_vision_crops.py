"""LiDAR-guided crops: which clusters are person-sized (as the fusion's shapes say), their
projected crops, the crops of a frame as one batch with boxes mapped back to full-image
pixels, merging the crops' boxes with the frame's, waiting for a frame's clusters."""

from __future__ import annotations

import itertools
import threading
import time
from typing import Any

import cv2
import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from common.messages import Clusters, CompressedImage, Detection, Header
from services.fusion.params import FusionParams
from services.fusion.shapes import classify_all
from services.vision import yolov8
from services.vision.crops import (
    CropPlan,
    CropTurns,
    agrees,
    crop_plan,
    crop_windows,
    looks,
    merge,
    person_sized,
    project_clusters,
    square_window,
)
from services.vision.detector import Detector, DetectorConfig
from services.vision.params import VisionParams
from services.vision.persons import Detectors
from services.vision.pipeline import ClusterBuffer, Vision, guided_crops
from tests.test_fusion_support import H, W, calibration, cluster, image_box
from tests.test_vision_persons import tiny_yolov8, yolov8_graph


def test_every_person_or_cyclist_shape_of_the_fusion_is_person_sized() -> None:
    params = FusionParams()
    sizes = np.arange(0.05, 3.0, 0.1)
    clusters = [cluster(10.0, 0.0, size=(l, w, h), cid=k)
                for k, (l, w, h) in enumerate(itertools.product(sizes, sizes, sizes)) if w <= l]
    shapes = classify_all(clusters, params)
    person = np.array([s.label in ("person", "person_lying", "cyclist") for s in shapes])
    sized = person_sized(clusters)
    assert person.sum() > 100
    assert not (person & ~sized).any()  # nothing the fusion would call a person is left out
    tall = np.array([c.height >= params.structure_min_height + 0.1 for c in clusters])
    assert not (sized & tall).any()  # what reaches a ceiling is never cropped
    wall = cluster(10.0, 0.0, size=(5.0, 0.2, 2.5))
    car = cluster(10.0, 0.0, size=(4.2, 1.7, 1.5))
    few = cluster(10.0, 0.0, n=5)
    assert list(person_sized([wall, car, few])) == [False, False, False]


def test_a_cluster_projects_as_the_fusion_projects_it_and_its_crop_is_a_square_around_it() -> None:
    calib = calibration()
    far, near = cluster(20.0, 1.0), cluster(6.0, -1.0, cid=1)
    boxes, visible = project_clusters([far, near], calib, "base")
    assert visible.all()
    np.testing.assert_allclose(boxes[0], image_box(calib, far), atol=1e-6)
    np.testing.assert_allclose(boxes[1], image_box(calib, near), atol=1e-6)
    x, y, side, side2 = square_window(boxes[0], 0.3, 64, W, H)
    b = boxes[0]
    assert side == side2 and side >= 64 and side >= 1.6 * (b[3] - b[1]) - 1
    assert x <= b[0] and y <= b[1] and x + side >= b[2] and y + side >= b[3]
    # at the image's edge the window moves inside, never past it
    edge = square_window(np.array([620.0, 400.0, 640.0, 480.0]), 0.3, 64, W, H)
    assert edge == (W - 128, H - 128, 128, 128)
    behind = cluster(-5.0, 0.0, cid=2)
    assert not project_clusters([behind], calib, "base")[1][0]


def test_crop_windows_the_farthest_person_sized_first_and_not_those_already_seen() -> None:
    calib = calibration()
    clusters = [cluster(8.0, 0.0, cid=0), cluster(25.0, 2.0, cid=1), cluster(15.0, -2.0, cid=2),
                cluster(12.0, 3.0, size=(4.2, 1.7, 1.5), cid=3),  # a car
                cluster(2.0, 0.0, cid=4)]  # near: its box is taller than max_box
    windows = crop_windows(clusters, calib, "base", max_box=150.0)
    boxes, _ = project_clusters(clusters, calib, "base")
    centres = [((x + s / 2), (y + s / 2)) for x, y, s, _ in windows]
    expect = [1, 2, 0]  # farthest first; no car, no near person
    assert len(windows) == 3
    for (cx, cy), i in zip(centres, expect, strict=True):
        assert cx == pytest.approx((boxes[i, 0] + boxes[i, 2]) / 2, abs=1.0)
        assert cy == pytest.approx((boxes[i, 1] + boxes[i, 3]) / 2, abs=1.0)
    assert len(crop_windows(clusters, calib, "base", max_crops=2)) == 2
    b1 = boxes[1]
    seen = [(float(b1[0]), float(b1[1]), float(b1[2]), float(b1[3]))]  # the frame's pass found it
    assert len(crop_windows(clusters, calib, "base", seen=seen)) == 2
    # in the LiDAR frame: the same windows through T_cam_lidar3d (here base = LiDAR)
    assert crop_windows(clusters, calib, "velodyne") == windows


def box_model(side: int = 64, box: tuple[float, float, float, float] = (32.0, 32.0, 20.0, 40.0)) -> bytes:
    """A YOLOv8-layout model with a free batch: one box (cx, cy, w, h in input pixels) per
    image, scored by the image's mean."""
    nodes = [
        helper.make_node("ReduceMean", ["images"], ["m"], axes=[1, 2, 3], keepdims=1),  # N×1×1×1
        helper.make_node("Reshape", ["m", "shape"], ["score"]),  # N×1×1
        helper.make_node("Mul", ["score", "zeros"], ["z"]),  # N×4×1
        helper.make_node("Add", ["z", "box"], ["xywh"]),
        helper.make_node("Concat", ["xywh", "score"], ["out"], axis=1),  # N×5×1
    ]
    inits = [numpy_helper.from_array(np.array([0, 1, 1], dtype=np.int64), "shape"),
             numpy_helper.from_array(np.zeros((1, 4, 1), np.float32), "zeros"),
             numpy_helper.from_array(np.array(box, np.float32).reshape(1, 4, 1), "box")]
    graph = helper.make_graph(
        nodes, "box", [helper.make_tensor_value_info("images", TensorProto.FLOAT, ["N", 3, side, side])],
        [helper.make_tensor_value_info("out", TensorProto.FLOAT, ["N", 5, 1])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    model.metadata_props.add(key="names", value="{0: 'person'}")
    return bytes(model.SerializeToString())


class CountingSession:
    """An onnxruntime session that records the batch of each run."""

    def __init__(self, session: Any) -> None:
        self.session = session
        self.batches: list[int] = []

    def run(self, names: Any, feed: dict[str, np.ndarray]) -> Any:
        self.batches.append(next(iter(feed.values())).shape[0])
        return self.session.run(names, feed)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.session, name)


def test_the_crops_of_a_frame_run_as_one_batch_and_map_back_to_full_image_pixels() -> None:
    det = Detector(box_model(), DetectorConfig(score_threshold=0.5, tile_aspect=None), name="box")
    counting = CountingSession(det.session)
    det.session = counting
    image = np.zeros((375, 1242, 3), np.uint8)
    windows = [(100, 50, 100, 100), (600, 200, 128, 128), (1000, 100, 64, 64)]
    for x, y, s, _ in windows[:2]:
        image[y : y + s, x : x + s] = 255  # bright: scores 1.0; the third stays dark (0.0)
    found = det.detect_windows(image, windows)
    assert counting.batches == [3]
    assert len(found) == 2 and all(d.label == "person" for d in found)
    for (x, y, s, _), d in zip(windows[:2], sorted(found, key=lambda d: d.box[0]), strict=True):
        k = s / 64  # the net's 64 px are the window's s px
        np.testing.assert_allclose(d.box, (x + 22 * k, y + 12 * k, x + 42 * k, y + 52 * k), atol=1e-3)
    # below the threshold, the same box is a weak one: how person-like the window looked
    dim = image.copy()
    dim[50:150, 100:200] = 77  # scores 0.3
    found, weak = det.scan_windows(dim, windows[:1], floor=0.1)
    assert found == [] and [round(d.score, 2) for d in weak] == [0.3]
    assert det.scan_windows(dim, windows[:1]) == ([], [])
    # a box cut by an inner window edge is the neighbour's business: dropped
    cut = Detector(box_model(box=(60.0, 32.0, 20.0, 40.0)), DetectorConfig(score_threshold=0.5,
                                                                           tile_aspect=None))
    assert cut.detect_windows(image, windows[:1]) == []
    assert det.detect_windows(image, []) == []


def batch_one_yolov8(side: int = 64) -> bytes:
    """A static export's constants with batch 1 baked into its reshapes: out = anchors·strides
    + the image's mean, reshaped to 1×2×N."""
    return yolov8_graph(side, [
        helper.make_node("ReduceMean", ["x"], ["m"], axes=[1, 2, 3], keepdims=1),  # 1×1×1×1
        helper.make_node("Reshape", ["m", "one"], ["m3"]),  # 1×1×1
    ], "m3", [numpy_helper.from_array(np.array([1, 1, 1], dtype=np.int64), "one")])


def test_a_static_yolov8_export_with_a_free_batch_gives_each_image_what_it_gives_alone() -> None:
    import onnxruntime as ort

    assert yolov8.resize(tiny_yolov8(), 64, 64) == yolov8.resize(tiny_yolov8(), 64, 64, batch=False)
    model = yolov8.resize(batch_one_yolov8(), 64, 96, batch=True)
    dims = onnx.load_from_string(model).graph.input[0].type.tensor_type.shape.dim
    assert dims[0].dim_param == "batch" and (dims[2].dim_value, dims[3].dim_value) == (64, 96)
    s = ort.InferenceSession(model, providers=["CPUExecutionProvider"])
    x = np.random.default_rng(0).random((3, 3, 64, 96), dtype=np.float32)
    batch = np.asarray(s.run(None, {"x": x})[0])
    alone = np.concatenate([np.asarray(s.run(None, {"x": x[i : i + 1]})[0]) for i in range(3)])
    assert batch.shape[0] == 3 and np.array_equal(batch, alone)


def person(box: tuple[float, float, float, float], score: float) -> Detection:
    return Detection(class_id=0, label="person", role="victim", score=score, box=box)


def test_merge_one_box_per_person_and_fragments_give_way_to_the_crops_box() -> None:
    frame = [person((100, 100, 130, 180), 0.8), person((300, 100, 304, 120), 0.7),
             Detection(class_id=2, label="car", role="obstacle", score=0.9, box=(290, 90, 400, 200))]
    crops = [person((101, 99, 131, 181), 0.6),  # the same person as the frame's: the better stays
             person((295, 95, 315, 150), 0.55),  # the frame's fragment lies inside it: it replaces it
             person((500, 100, 520, 150), 0.6)]  # new
    out = merge(frame, crops)
    assert [(d.box, d.origin) for d in out if d.label == "person"] == [
        ((100, 100, 130, 180), "frame"), ((295, 95, 315, 150), "crop"), ((500, 100, 520, 150), "crop")]
    assert next(d for d in out if d.box == (295, 95, 315, 150)).score == pytest.approx(0.7)
    assert any(d.label == "car" for d in out)  # other labels untouched
    better = merge(frame, [person((101, 99, 131, 181), 0.95)])
    assert better[0].origin == "crop" and better[0].score == 0.95


def clusters_at(stamp: float, items: list[Any] | None = None) -> Clusters:
    return Clusters(header=Header(stamp=stamp, frame_id="base"), clusters=items or [])


def test_cluster_buffer_waits_for_the_frames_own_clusters_and_not_without_a_lidar() -> None:
    buf = ClusterBuffer()
    t0 = time.monotonic()
    assert buf.at(10.0, 0.05, wait_s=1.0) is None  # no LiDAR at all: no wait
    assert time.monotonic() - t0 < 0.5
    buf.add(clusters_at(9.9))
    threading.Timer(0.1, buf.add, [clusters_at(10.0)]).start()
    got = buf.at(10.0, 0.05, wait_s=2.0)  # comes while waiting
    assert got is not None and got.header.stamp == 10.0
    buf.add(clusters_at(10.2))
    t0 = time.monotonic()
    assert buf.at(10.1, 0.05, wait_s=1.0) is None  # a newer one came: the frame's will not
    assert time.monotonic() - t0 < 0.5


class FakeCrops:
    """Detectors' crop side: one person in the middle of each window."""

    crops = True

    def __init__(self) -> None:
        self.windows: list[tuple[int, int, int, int]] = []

    def detect_crops(self, image: np.ndarray, windows: Any, floor: float | None = None
                     ) -> tuple[list[Detection], list[Detection]]:
        self.windows = list(windows)
        found = [person((x + s * 0.4, y + s * 0.2, x + s * 0.6, y + s * 0.8), 0.7) for x, y, s, _ in windows]
        return found, found


def test_guided_crops_needs_clusters_a_calibration_of_the_frames_size_and_the_setting() -> None:
    calib = calibration()
    frame = np.zeros((H, W, 3), np.uint8)
    fake = FakeCrops()
    det: Detectors = fake  # type: ignore[assignment]
    cl = clusters_at(1.0, [cluster(20.0, 0.0)])
    dets, windows, seen = guided_crops(det, VisionParams(), frame, [], cl, calib)
    assert len(windows) == 1 and [d.origin for d in dets] == ["crop"]
    x1, y1, x2, y2 = windows[0]
    assert (x1, y1, x2 - x1, y2 - y1) == fake.windows[0]
    assert [k.score for k in seen] == [0.7]  # the crop's person stands on the cluster
    over = image_box(calib, cl.clusters[0], grow=2)
    car = Detection(class_id=2, label="car", role="obstacle", score=0.9, box=over)
    assert len(guided_crops(det, VisionParams(), frame, [car], cl, calib).windows) == 1  # a car says nothing
    assert guided_crops(det, VisionParams(), frame, [person(over, 0.9)], cl, calib).windows == []  # seen
    assert guided_crops(det, VisionParams(crops=False), frame, [], cl, calib) == ([], [], [])
    assert guided_crops(det, VisionParams(), frame, [], None, calib) == ([], [], [])
    small = np.zeros((H // 2, W // 2, 3), np.uint8)
    assert guided_crops(det, VisionParams(), small, [], cl, calib) == ([], [], [])


def test_a_crops_person_counts_only_where_a_guiding_cluster_stands() -> None:
    guides = np.array([[100.0, 100.0, 140.0, 200.0]])
    on = person((105, 110, 135, 190), 0.8)
    beside = person((150, 100, 190, 200), 0.8)  # in the crop, off the cluster
    assert agrees([on, beside], guides) == [on]
    assert agrees([on, beside], guides, grow=1.0) == [on, beside]  # 40 px more each side
    assert agrees([on], np.zeros((0, 4))) == []
    calib = calibration()
    clusters = [cluster(20.0, 0.0), cluster(20.5, 0.1, cid=1)]  # the second inside the first's crop
    windows, boxes, *_ = crop_plan(clusters, calib, "base")
    assert len(windows) == 1 and len(boxes) == 2  # both confirm what the one crop finds


def test_a_standing_clusters_crop_holds_a_whole_person_standing_there() -> None:
    calib = calibration()
    legs = cluster(12.0, 0.0, size=(0.4, 0.3, 0.8), z0=-0.35, height=0.95)  # the LiDAR sees the legs
    body = cluster(12.0, 0.0, size=(0.4, 0.3, 1.8))
    low = cluster(6.0, 0.0, size=(1.7, 0.5, 0.3), cid=1)  # lying: its box stays its own
    plain, _ = project_clusters([legs, low], calib, "base")
    stood, _ = project_clusters([legs, low], calib, "base", stand=1.8)
    whole, _ = project_clusters([body], calib, "base")
    assert plain[0, 1] > whole[0, 1] + 10  # the legs' box is much lower than a person's
    np.testing.assert_allclose(stood[0], whole[0], atol=1e-6)
    np.testing.assert_allclose(stood[1], plain[1], atol=1e-6)
    plan = crop_plan([legs], calib, "base", stand=1.8)
    x, y, side, _ = plan.windows[0]
    assert y <= whole[0, 1] and y + side >= whole[0, 3]  # the window holds the whole person
    np.testing.assert_allclose(plan.guides[0], plain[0])  # what the fusion matches: the plain box


def test_a_look_scores_each_held_cluster_by_the_best_weak_person_centred_on_it() -> None:
    guides = np.array([[100.0, 100.0, 140.0, 200.0],  # 40×100 px
                       [300.0, 100.0, 304.0, 200.0],  # a 4 px sliver of a person
                       [500.0, 100.0, 540.0, 200.0]])  # no window holds it
    plan = CropPlan([], guides, guides.copy(), np.array([10.0, 20.0, 30.0]), np.zeros((0, 3)))
    windows = [(50, 50, 200, 200), (250, 50, 200, 200)]
    weak = [person((105, 110, 135, 190), 0.3),  # on the first
            person((150, 100, 190, 200), 0.9),  # in the window, beside the cluster
            person((280, 100, 320, 200), 0.2)]  # centred 2 px off the sliver: inside its person width
    seen = looks(plan, windows, weak, (W, H))
    assert [(k.box, k.score) for k in seen] == [((100.0, 100.0, 140.0, 200.0), 0.3),
                                                ((300.0, 100.0, 304.0, 200.0), 0.2)]
    assert [k.score for k in looks(plan, windows, [], (W, H))] == [0.0, 0.0]  # nothing at all: 0
    assert looks(plan, [(100, 100, 40, 40)], weak, (W, H)) == []  # a window holding part of one


def test_a_person_box_speaks_for_the_nearer_cluster_it_fits_best() -> None:
    near = [100.0, 80.0, 160.0, 240.0]  # a person at 4 m
    far = [125.0, 120.0, 145.0, 180.0]  # a locker 3 m behind her, its box inside hers
    plan = CropPlan([], np.array([near, far]), np.array([near, far]), np.array([4.0, 7.0]), np.zeros((0, 3)))
    windows = [(60, 40, 240, 240)]
    seen = looks(plan, windows, [person((102, 82, 158, 238), 0.7)], (W, H))
    assert [k.score for k in seen] == [0.7, 0.0]
    # her box gone, a box that fits the locker is the locker's
    seen = looks(plan, windows, [person((124, 118, 146, 182), 0.4)], (W, H))
    assert [k.score for k in seen] == [0.0, 0.4]
    # two pieces of one person at one range both keep her box
    same = plan._replace(ranges=np.array([4.0, 4.2]))
    assert [k.score for k in looks(same, windows, [person((102, 82, 158, 238), 0.7)], (W, H))] == [0.7, 0.7]


class SlowCrops(FakeCrops):
    """Detectors with no whole-frame box and crops that cost 150 ms each (far more than a
    frame's decoding on a loaded machine: the budget's arithmetic, not the machine, decides)."""

    model_name = "slow"
    shed = 0

    def detect(self, image: np.ndarray, deadline: float | None = None) -> list[Detection]:
        return []

    def detect_crops(self, image: np.ndarray, windows: Any, floor: float | None = None
                     ) -> tuple[list[Detection], list[Detection]]:
        time.sleep(0.15 * len(windows))
        return super().detect_crops(image, windows, floor)


def test_the_frame_budget_cuts_the_crops_to_what_still_fits() -> None:
    ok, jpeg = cv2.imencode(".jpg", np.zeros((H, W, 3), np.uint8))
    assert ok

    def frame(stamp: float) -> CompressedImage:
        return CompressedImage(header=Header(stamp=stamp), width=W, height=H, data=jpeg.tobytes())

    def run(budget: float | None, stamp: float) -> tuple[int, bool]:
        vision.params = VisionParams(frame_budget_ms=budget, floor=False)
        vision.clusters.add(clusters_at(stamp, [cluster(20.0, y) for y in (-3.0, 0.0, 3.0)]))
        r = vision.process(frame(stamp), 0)
        return len(r.detections.crops), r.crops_cut

    vision = Vision(VisionParams(), SlowCrops())  # type: ignore[arg-type]
    vision.calibration = calibration()
    assert run(250.0, 1.0)[0] == 3  # the cost of a crop is not known yet: up to PROBE_CROPS run
    windows, cut = run(250.0, 2.0)  # 150 ms a crop: at most one fits in 250 ms
    assert windows <= 1 and cut
    assert run(None, 3.0) == (3, False)  # no budget, no cut
    vision._crop_s = 2.0  # a cost measured in a burst of load: no crop fits 250 ms ...
    frames = [run(250.0, 4.0 + k)[0] for k in range(40)]
    assert frames[0] == 0 and max(frames) >= 1  # ... until the estimate comes down and a crop runs
    # frames whose whole pass alone overran the budget lowered the estimate to next to
    # nothing: the first frame with time left runs one crop to measure, not all of them
    vision._crop_s, vision._crop_guess = 1e-6, True
    assert run(250.0, 50.0)[0] == 1


def test_the_floor_runs_first_and_a_late_detector_cannot_shed_it(monkeypatch: pytest.MonkeyPatch) -> None:
    """The floor is part of every frame; what the budget sheds comes after it (measured: with
    the floor after the crops, frames took 115 ms at p50 on the 100 ms budget)."""
    from services.vision import pipeline

    calls: list[str] = []
    real = pipeline.assess_floor

    def floor(*args: Any, **kwargs: Any) -> Any:
        calls.append("floor")
        return real(*args, **kwargs)

    class Late(SlowCrops):
        def detect(self, image: np.ndarray, deadline: float | None = None) -> list[Detection]:
            calls.append("detect")
            time.sleep(0.12)  # past the whole 100 ms budget
            return []

    monkeypatch.setattr(pipeline, "assess_floor", floor)
    ok, jpeg = cv2.imencode(".jpg", np.full((H, W, 3), 120, np.uint8))
    assert ok
    vision = Vision(VisionParams(frame_budget_ms=100.0), Late())  # type: ignore[arg-type]
    vision.calibration = calibration()
    vision.clusters.add(clusters_at(1.0, [cluster(20.0, 0.0)]))
    r = vision.process(CompressedImage(header=Header(stamp=1.0), width=W, height=H, data=jpeg.tobytes()), 0)
    assert calls == ["floor", "detect"]
    assert r.floor is not None and r.floor.header.stamp == 1.0
    assert r.detections.crops == []  # no time was left for a crop


def test_crop_turns_give_every_place_its_turn_when_one_crop_fits() -> None:
    turns = CropTurns()
    far, near, beside = [10.0, 0.0, 0.5], [4.0, 1.0, 0.2], [4.0, -1.0, 0.9]
    places = np.array([far, near, beside])
    picked = [turns.pick(places + 0.05 * k, 0.1 * k, 1) for k in range(6)]  # the robot creeps on
    assert picked == [[0], [1], [2], [0], [1], [2]]
    assert turns.pick(places, 0.6, 2) == [0, 1]  # two fit: the two looked at longest ago, in plan order


def test_crop_turns_forget_after_keep_s_and_a_new_place_goes_first() -> None:
    turns = CropTurns(keep_s=1.0)
    a, b = np.array([[5.0, 0.0, 0.5]]), np.array([[5.0, 0.0, 0.5], [2.0, 2.0, 0.2]])
    assert turns.pick(a, 0.0, 1) == [0]
    assert turns.pick(b, 0.1, 1) == [1]  # never looked at
    assert turns.pick(b, 5.0, 1) == [0]  # both forgotten: plan order
    assert turns.pick(np.zeros((0, 3)), 5.1, 1) == []
