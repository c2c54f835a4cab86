"""The annotated debug image the vision service publishes with ``debug_overlay``."""

from __future__ import annotations

import cv2
import numpy as np

from common.messages import Detections, ImageQuality
from services.vision.floor import FloorResult


def overlay(frame: np.ndarray, detections: Detections, floor: FloorResult | None) -> np.ndarray:
    """The frame with the floor (green), floor obstacles (orange), detections and quality."""
    out = frame.copy()
    if floor is not None and floor.mask.any():
        mask = cv2.resize(floor.mask, (out.shape[1], out.shape[0]),
                          interpolation=cv2.INTER_NEAREST) > 0
        out[mask] = (out[mask] * 0.6 + np.array([0, 160, 0]) * 0.4).astype(np.uint8)
        for obs in floor.obstacles:
            x1, y1, x2, y2 = (int(v) for v in obs.box)
            cv2.rectangle(out, (x1, y1), (x2, y2), (0, 140, 255), 2)
            text = f"{obs.height_m:.2f} m" if obs.height_m is not None else "obstacle"
            cv2.putText(out, text, (x1, max(12, y1 - 4)), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                        (0, 140, 255), 1)
    colours = {"victim": (0, 0, 255), "door": (255, 128, 0), "window": (255, 255, 0)}
    for det in detections.detections:
        x1, y1, x2, y2 = (int(v) for v in det.box)
        colour = colours.get(det.role, (200, 200, 200))
        cv2.rectangle(out, (x1, y1), (x2, y2), colour, 2)
        cv2.putText(out, f"{det.label} {det.score:.2f}", (x1, max(12, y1 - 4)),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1)
    q: ImageQuality = detections.quality
    status = f"degraded: {q.reason}" if q.degraded else "ok"
    if floor is not None:
        status += f" | floor {'accessible' if floor.accessible else 'NOT accessible'} ({floor.shape})"
    cv2.putText(out, status, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2)
    return out
