"""The floor assessment scored on the synthetic site's ground truth (paper 000's floor test)."""

from __future__ import annotations

from services.vision.floor_eval import evaluate


def test_floor_accessibility_on_the_default_site() -> None:
    result = evaluate("default", None, stride=40)
    assert result["frames"] >= 8
    assert result["accessibility_accuracy"] >= 0.8
    assert 0.2 <= result["floor_iou_median"] <= 1.0
