"""The synthetic disaster site: seeded scenes rendered into sensor streams and ground truth.

Replays and evaluations use :func:`load_scene` (or :func:`scenario`), then a
:class:`Simulator` (``frame(i)``, ``calibration()``, ``ground_truth()``) or
:func:`iter_frames`.
"""

from services.sim.render import SimFrame, Simulator, ground_truth, iter_frames
from services.sim.scene import SCENARIOS, SCENES_DIR, Scene, SceneError, load_scene, scenario
from services.sim.truth import FrameTruth, GroundTruth

__all__ = [
    "SCENARIOS", "SCENES_DIR", "FrameTruth", "GroundTruth", "Scene", "SceneError", "SimFrame",
    "Simulator", "ground_truth", "iter_frames", "load_scene", "scenario",
]
