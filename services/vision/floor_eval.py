"""``sarbot eval floor``: the floor assessment scored on the synthetic site's ground truth.

For every ``--stride``-th frame of a scene, the camera image goes through
:func:`services.vision.floor.assess_floor` (image only, as a robot without a LiDAR plane
would) and is compared with what the simulator knows: whether the floor ahead is
accessible (the robot can drive ``floor_ahead_m`` straight on), the floor pixels
(segmentation IoU), and the obstacles standing on an accessible floor (box IoU ≥ 0.3).
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import cv2
import numpy as np

from services.vision.floor import FloorTruth, assess_floor, score_floor


def _mask_iou(pred: np.ndarray, truth: np.ndarray) -> float:
    pred = cv2.resize(pred.astype(np.uint8), (truth.shape[1], truth.shape[0]),
                      interpolation=cv2.INTER_NEAREST).astype(bool)
    union = np.logical_or(pred, truth).sum()
    return float(np.logical_and(pred, truth).sum() / union) if union else 1.0


def evaluate(scene_name: str, variant: str | None, stride: int) -> dict[str, Any]:
    from services.sim.render import Simulator
    from services.sim.scene import load_scene

    sim = Simulator(load_scene(scene_name, variant))
    samples: list[tuple[np.ndarray, FloorTruth]] = []
    ious = []
    for i in range(0, sim.n_frames, stride):
        frame = sim.frame(i)
        image = cv2.imdecode(np.frombuffer(frame.image.data, np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            raise RuntimeError(f"frame {i}: the simulator's JPEG does not decode")
        boxes = [o.image_box for o in frame.truth.obstacles if o.image_box is not None]
        samples.append((image, FloorTruth(accessible=frame.truth.floor_ahead_accessible,
                                          obstacles=boxes)))
        ious.append(_mask_iou(assess_floor(image).mask > 0, sim.floor_mask(i)))
    score = score_floor(samples)
    truth_accessible = sum(t.accessible for _, t in samples)
    return {
        "scene": scene_name, "variant": variant or sim.scene.variant, "frames": score.frames,
        "accessible_frames": truth_accessible,
        "accessibility_accuracy": score.accuracy,
        "floor_iou_median": float(np.median(ious)) if ious else 0.0,
        "obstacles": score.obstacles, "obstacle_recall": score.obstacle_recall,
        "obstacle_precision": score.obstacle_precision,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="sarbot eval floor", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene", nargs="?", default="default", help="scene YAML (default: the default scene)")
    p.add_argument("--variant", choices=["day", "night", "smoke"])
    p.add_argument("--stride", type=int, default=5, help="score every N-th frame")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    result = evaluate(args.scene, args.variant, max(1, args.stride))
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"floor assessment on {result['scene']} ({result['variant']}), {result['frames']} frames "
          f"({result['accessible_frames']} with an accessible floor ahead)")
    print(f"  accessible / not accessible accuracy  {result['accessibility_accuracy']:.2f}")
    print(f"  floor segmentation IoU (median)       {result['floor_iou_median']:.2f}")
    print(f"  obstacles on accessible floors        {result['obstacles']}: recall "
          f"{result['obstacle_recall']:.2f}, precision {result['obstacle_precision']:.2f}")
    return 0
