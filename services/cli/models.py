"""``sarbot models``: vision's model set-up, given the simulator's frames to calibrate the
8-bit crop model on (:mod:`services.vision.quantize`; no recorded data ships with sarbot,
and vision may not import the simulator)."""

from __future__ import annotations

import numpy as np

#: Frames of each variant of the default scene, evenly over its path.
PER_VARIANT = 12


def frames() -> list[np.ndarray]:
    """Rendered frames of the default scene, by day, at night and in smoke (BGR)."""
    from services.sim.render import Simulator
    from services.sim.scene import load_scene
    from services.vision.frames import decode_image

    out = []
    for variant in ("day", "night", "smoke"):
        sim = Simulator(load_scene("default", variant))
        step = max(1, sim.n_frames // PER_VARIANT)
        out += [decode_image(sim.frame(i).image.data) for i in range(0, sim.n_frames, step)[:PER_VARIANT]]
    return out


def main(argv: list[str] | None = None) -> int:
    from services.vision.models import main as models

    return models(argv, frames)
