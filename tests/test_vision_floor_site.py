"""The floor assessment scored on the synthetic site's ground truth (paper 000's floor test)."""

from __future__ import annotations

import numpy as np

from evaluation.floor import evaluate, frame_truth
from services.sim.world import FLOOR


def test_floor_accessibility_and_obstacles_on_the_default_site() -> None:
    result = evaluate("default", None, stride=40)
    assert result["frames"] >= 8 and result["obstacles"] >= 4
    assert result["accessibility_accuracy"] >= 0.9
    assert result["floor_iou_median"] >= 0.9
    # obstacles: the chair, locker and cabinet near the robot are found (the far debris
    # pile in front of the rubble and the collapsed slab mostly is not, see the README)
    assert result["obstacle_recall"] >= 0.3 and result["obstacle_precision"] >= 0.5
    assert result["heights"] >= 1 and result["height_error_median_m"] < 0.3
    assert "ignored" in result["truth"]


def test_site_truth_scores_what_stands_on_visible_floor() -> None:
    """Render-owner image → scored obstacles, ignored ones and floor pixels."""
    owner = np.full((240, 320), -1, np.int16)
    owner[150:, :] = FLOOR
    owner[100:150, 40:80] = 20  # a box standing on the floor
    owner[60:90, 200:260] = 21  # a box floating above it (a shelf, a slab)
    owner[147:150, 300:303] = 22  # a box too small to score
    owner[0:150, 120:140] = 23  # a box standing on the floor, its top out of view
    owner[80:150, 160:180] = 24  # a person standing on the floor
    objects = [("box", "obstacle", 20), ("shelf", "obstacle", 21), ("pebble", "debris", 22),
               ("tall", "obstacle", 23), ("victim", "person", 24)]
    truth = frame_truth(owner, objects, (640, 480), True, {"box": 0.5, "tall": 2.0})
    assert truth.obstacles == [(80.0, 200.0, 159.0, 299.0), (240.0, 0.0, 279.0, 299.0)]
    assert truth.heights == [0.5, None]  # the tall one's top is not in the frame
    assert len(truth.ignore) == 3  # the floating, the too small and the person
    assert truth.floor is not None and truth.floor.shape == (480, 640)
    assert truth.floor[300:].all() and not truth.floor[:300].any()
