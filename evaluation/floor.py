"""``sarbot eval floor``: the floor assessment scored on the synthetic site's ground truth.

For every ``--stride``-th frame of a scene, the camera image goes through
:func:`services.vision.floor.assess_floor` with the floor plane a LiDAR ground fit gives
(the LiDAR's mounting height through the calibration; ``--no-plane``: image only) and is
compared with what the simulator knows:

- **accessible**: the robot can drive ``floor_ahead_m`` (2 m) straight on (the site's
  reachability grid, robot width included);
- **floor IoU**: the floor pixels of the render against the assessment's floor mask;
- **obstacles** (frames whose floor is accessible): an obstacle, debris pile or rubble is
  scored when it is visible (at least 0.2 % of the frame's pixels, occlusion included)
  and stands on the floor in view (its pixels meet visible floor pixels directly below
  them along at least 3 render columns). People, collapsed-ceiling slabs and obstacles
  too small or not standing on visible floor are *ignored*: a detection on them (box IoU
  ≥ 0.3, or at least half of it inside their box) is neither found nor false. A detection
  is found when its box has IoU ≥ 0.3 with a scored obstacle's pixel box (one to one);
- **height**: for found obstacles whose top is inside the frame, the height in metres
  against the obstacle's true top above the floor.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from common.geometry import iou_matrix
from common.messages import Box2D
from common.progress import track
from services.vision.floor import FloorConfig, FloorPlane, assess_floor

if TYPE_CHECKING:
    from services.sim.render import Simulator

#: A scored obstacle covers at least this share of the frame's pixels.
MIN_PIXEL_FRACTION = 0.002
#: ... and meets visible floor right below it along at least this many render columns.
MIN_CONTACT_COLUMNS = 3
#: "Right below": within this many render rows.
CONTACT_ROWS = 2

TRUTH_DEFINITION = (
    "an obstacle/debris/rubble counts when it covers >= 0.2 % of the frame and meets "
    "visible floor right below it along >= 3 render columns; people, ceiling slabs and "
    "smaller or floating obstacles are ignored (a detection on them is neither found nor "
    "false); found = box IoU >= 0.3, one to one; heights only where the top is in view")


@dataclass(frozen=True)
class FloorTruth:
    """Ground truth of one frame.

    ``obstacles`` are the scored ones (visible, standing on the floor in view), with their
    ``heights`` (m, None where the top is out of view); a detection on something in
    ``ignore`` (too small, not on the floor, a person) is neither found nor false.
    ``floor`` is the frame's floor pixels (H×W bool) when known.
    """

    accessible: bool
    obstacles: Sequence[Box2D] = ()
    heights: Sequence[float | None] = ()
    ignore: Sequence[Box2D] = ()
    floor: np.ndarray | None = None


@dataclass
class FloorScore:
    frames: int = 0
    correct: int = 0
    obstacles: int = 0
    found: int = 0
    reported: int = 0
    false: int = 0
    ignored: int = 0
    ious: list[float] = field(default_factory=list)
    height_errors: list[float] = field(default_factory=list)  # m, |found − true|
    ms: list[float] = field(default_factory=list)  # assess_floor per frame

    @property
    def accuracy(self) -> float:
        return self.correct / self.frames if self.frames else 1.0

    @property
    def obstacle_recall(self) -> float:
        return self.found / self.obstacles if self.obstacles else 1.0

    @property
    def obstacle_precision(self) -> float:
        counted = self.reported - self.ignored
        return (counted - self.false) / counted if counted else 1.0


def _intersection(a: Sequence[float], b: Sequence[float]) -> float:
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    return iw * ih


def _mask_iou(pred: np.ndarray, truth: np.ndarray) -> float:
    pred = cv2.resize(pred.astype(np.uint8), (truth.shape[1], truth.shape[0]),
                      interpolation=cv2.INTER_NEAREST).astype(bool)
    union = np.logical_or(pred, truth).sum()
    return float(np.logical_and(pred, truth).sum() / union) if union else 1.0


def score_floor(
    samples: Iterable[tuple[np.ndarray, FloorTruth]], config: FloorConfig | None = None,
    iou: float = 0.3, plane: FloorPlane | None = None,
) -> FloorScore:
    """Accessibility accuracy, floor IoU, and obstacle recall/precision (box IoU ≥ ``iou``,
    greedy one-to-one) on frames whose truth is accessible (obstacles are only looked for
    on accessible floors), with the height error of the found ones."""
    score = FloorScore()
    for image, truth in samples:
        t0 = time.perf_counter()
        result = assess_floor(image, config=config, plane=plane)
        score.ms.append((time.perf_counter() - t0) * 1e3)
        score.frames += 1
        score.correct += result.accessible == truth.accessible
        if truth.floor is not None:
            score.ious.append(_mask_iou(result.mask > 0, truth.floor))
        if not truth.accessible:
            continue
        score.obstacles += len(truth.obstacles)
        score.reported += len(result.obstacles)
        boxes = np.array([o.box for o in result.obstacles], dtype=np.float64).reshape(-1, 4)
        ious = iou_matrix(boxes, np.array(truth.obstacles, dtype=np.float64).reshape(-1, 4))
        ignore_ious = iou_matrix(boxes, np.array(truth.ignore, dtype=np.float64).reshape(-1, 4))
        pairs = sorted(((float(ious[i, j]), i, j) for i in range(len(result.obstacles))
                        for j in range(len(truth.obstacles))), reverse=True)
        matched: dict[int, int] = {}
        for overlap, i, j in pairs:
            if overlap >= iou and i not in matched and j not in matched.values():
                matched[i] = j
        score.found += len(matched)
        for i, obs in enumerate(result.obstacles):
            if i in matched:
                j = matched[i]
                true_h = truth.heights[j] if j < len(truth.heights) else None
                if true_h is not None and obs.height_m is not None:
                    score.height_errors.append(abs(obs.height_m - true_h))
            elif any(ignore_ious[i, k] >= iou or _intersection(obs.box, b) >= 0.5 * _area(obs.box)
                     for k, b in enumerate(truth.ignore)):
                score.ignored += 1
            else:
                score.false += 1
    return score


def _area(box: Sequence[float]) -> float:
    return max(0.0, box[2] - box[0]) * max(0.0, box[3] - box[1])


def site_plane(sim: Simulator) -> FloorPlane:
    """The floor in the camera frame as the LiDAR sees it: ``z = −height`` in its frame."""
    return FloorPlane.from_lidar((0.0, 0.0, 1.0), sim.scene.sensors.lidar3d.height,
                                 sim.calibration())


def frame_truth(owner: np.ndarray, objects: Iterable[tuple[str, str, int]], size: tuple[int, int],
                accessible: bool, tops: dict[str, float]) -> FloorTruth:
    """A frame's floor pixels and obstacles from the owner of every rendered pixel.

    ``objects`` are (id, category, owner index); ``size`` is the camera's (width, height),
    of which ``owner`` is a downscaled render.
    """
    from services.sim.world import FLOOR

    width, height = size
    sx, sy = width / owner.shape[1], height / owner.shape[0]
    floor = owner == FLOOR
    below = np.zeros_like(floor)
    for k in range(1, CONTACT_ROWS + 1):
        below[:-k] |= floor[k:]
    min_pixels = MIN_PIXEL_FRACTION * owner.size
    scored: list[Box2D] = []
    heights: list[float | None] = []
    ignore: list[Box2D] = []
    for ident, category, index in objects:
        mask = owner == index
        if not mask.any():
            continue
        rows, cols = np.nonzero(mask)
        box = (float(cols.min() * sx), float(rows.min() * sy),
               float((cols.max() + 1) * sx - 1), float((rows.max() + 1) * sy - 1))
        contact = int((mask & below).any(axis=0).sum())
        if (category in ("obstacle", "debris") and mask.sum() >= min_pixels
                and contact >= MIN_CONTACT_COLUMNS):
            scored.append(box)
            heights.append(tops.get(ident) if rows.min() > 0 else None)
        else:
            ignore.append(box)
    floor_px = cv2.resize(floor.astype(np.uint8), (width, height),
                          interpolation=cv2.INTER_NEAREST).astype(bool)
    return FloorTruth(accessible=accessible, obstacles=scored, heights=heights, ignore=ignore,
                      floor=floor_px)


def samples(sim: Simulator, stride: int) -> Iterator[tuple[np.ndarray, FloorTruth]]:
    """(decoded camera frame, its truth) for every ``stride``-th frame."""
    tops = {o.id: o.top_height for o in sim.ground_truth().obstacles}
    objects = [(o.id, o.category, o.owner) for o in sim.world.objects]
    size = (sim.camera.cfg.width, sim.camera.cfg.height)
    for i in track(range(0, sim.n_frames, stride), "sarbot eval floor: frames"):
        frame = sim.frame(i)
        image = cv2.imdecode(np.frombuffer(frame.image.data, np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            raise RuntimeError(f"frame {i}: the simulator's JPEG does not decode")
        _, owner, _ = sim.render_camera(i)
        yield image, frame_truth(owner, objects, size, frame.truth.floor_ahead_accessible, tops)


def evaluate(scene_name: str, variant: str | None, stride: int, plane: bool = True,
             config: FloorConfig | None = None) -> dict[str, Any]:
    from services.sim.render import Simulator
    from services.sim.scene import load_scene

    sim = Simulator(load_scene(scene_name, variant))
    truths: list[FloorTruth] = []

    def kept() -> Iterator[tuple[np.ndarray, FloorTruth]]:
        for image, truth in samples(sim, stride):
            truths.append(truth)
            yield image, truth

    score = score_floor(kept(), config, plane=site_plane(sim) if plane else None)
    errors = np.asarray(score.height_errors)
    return {
        "scene": scene_name, "variant": variant or sim.scene.variant, "frames": score.frames,
        "plane": plane, "accessible_frames": sum(t.accessible for t in truths),
        "accessibility_accuracy": score.accuracy,
        "floor_iou_median": float(np.median(score.ious)) if score.ious else 0.0,
        "obstacles": score.obstacles, "obstacle_recall": score.obstacle_recall,
        "obstacle_precision": score.obstacle_precision, "detections": score.reported,
        "false_detections": score.false, "ignored_detections": score.ignored,
        "heights": len(errors),
        "height_error_median_m": float(np.median(errors)) if len(errors) else None,
        "height_error_p90_m": float(np.percentile(errors, 90)) if len(errors) else None,
        "floor_ms_median": float(np.median(score.ms)) if score.ms else 0.0,
        "truth": TRUTH_DEFINITION,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="sarbot eval floor", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene", nargs="?", default="default", help="scene YAML (default: the default scene)")
    p.add_argument("--variant", choices=["day", "night", "smoke"])
    p.add_argument("--stride", type=int, default=5, help="score every N-th frame")
    p.add_argument("--no-plane", action="store_true",
                   help="image only: no floor plane (no prior, no way-ahead check, no heights)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    r = evaluate(args.scene, args.variant, max(1, args.stride), plane=not args.no_plane)
    if args.json:
        print(json.dumps(r, indent=2))
        return 0
    print(f"floor assessment on {r['scene']} ({r['variant']}), {r['frames']} frames "
          f"({r['accessible_frames']} with an accessible floor ahead), "
          f"{'with the LiDAR floor plane' if r['plane'] else 'image only'}")
    print(f"  accessible / not accessible accuracy  {r['accessibility_accuracy']:.2f}")
    print(f"  floor segmentation IoU (median)       {r['floor_iou_median']:.2f}")
    print(f"  obstacles on accessible floors        {r['obstacles']}: recall "
          f"{r['obstacle_recall']:.2f}, precision {r['obstacle_precision']:.2f} "
          f"({r['detections']} detections: {r['false_detections']} false, "
          f"{r['ignored_detections']} on ignored objects)")
    if r["heights"]:
        print(f"  obstacle height error                 median {r['height_error_median_m']:.2f} m, "
              f"p90 {r['height_error_p90_m']:.2f} m ({r['heights']} found with the top in view)")
    print(f"  floor assessment per frame            {r['floor_ms_median']:.1f} ms (median)")
    print(f"  truth: {r['truth']}")
    return 0
