"""When the camera cannot see: LiDAR-only objects, and which of them may be people.

Paper 000 (Table 2) finds that at night and in smoke the camera neither detects nor
localizes, while the 3D LiDAR still does. The camera is treated as blind when vision marks
the frame with one of ``degraded_reasons`` (``dark``, ``smoke``) or when no frame is paired
with the scan; every cluster then becomes a LiDAR-only object, and a cluster whose size
fits a person standing or lying is flagged as a possible victim with the shape's
confidence (the camera's person score is not available to back it).

Deliberately beyond paper 000 (which labels clusters only from camera boxes): where the
camera is fine and saw the cluster but found no person, a person-shaped cluster is still a
possible victim, its confidence scaled by ``unconfirmed_victim_factor`` (0 restores the
paper's rule). Detectors miss people who are small, far, partly buried or lying in odd
poses, and for a rescue a missed person costs more than a second look.
"""

from __future__ import annotations

from common.messages import Detections
from services.fusion.params import FusionParams
from services.fusion.shapes import Shape


def camera_state(detections: Detections | None) -> str:
    """``ok``, ``no_frame``, or the quality reason (``dark``, ``smoke``, ``blur``)."""
    if detections is None:
        return "no_frame"
    q = detections.quality
    return q.reason if q.degraded and q.reason else "ok"


def camera_usable(state: str, params: FusionParams) -> bool:
    """Whether detections of a frame in this state are trusted."""
    return state != "no_frame" and state not in params.degraded_reasons


def possible_victim(shape: Shape, params: FusionParams, factor: float = 1.0) -> tuple[bool, float]:
    """(flag, confidence) of a LiDAR-only possible victim; 0 if the shape is not a person's.

    ``factor`` scales the shape's confidence (below 1 where the camera looked and saw no one).
    """
    conf = shape.confidence * factor if shape.is_person else 0.0
    return conf > 0.0 and conf >= params.victim_min_confidence, conf
