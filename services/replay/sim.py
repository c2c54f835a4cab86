"""``sim:SCENE.yaml[?variant=night]`` as a replay source: the synthetic site rendered as it plays.

A frame is rendered once when its first message (the camera image) is due; its LiDAR scans
and odometry, stamped the same, reuse it. The scene's calibration is served from the start.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from functools import partial
from urllib.parse import parse_qs

from common import keys
from common.datasets import DatasetError
from common.messages import Message
from common.playback.timeline import Entry, Item, Recording, ready
from services.sim.render import SimFrame, Simulator
from services.sim.scene import VARIANTS, SceneError, load_scene


def parse_spec(spec: str) -> tuple[str, str | None]:
    """``default.yaml?variant=smoke`` → (``default.yaml``, ``smoke``)."""
    scene, _, query = spec.partition("?")
    params = parse_qs(query)
    unknown = set(params) - {"variant"}
    if unknown:
        raise DatasetError(f"sim:{spec}: unknown parameter(s) {', '.join(sorted(unknown))} (variant=...)")
    variant = params.get("variant", [None])[-1]
    if variant is not None and variant not in VARIANTS:
        raise DatasetError(f"sim:{spec}: variant must be one of {', '.join(VARIANTS)}")
    return scene, variant


def sim_recording(spec: str, robot: str) -> Recording:
    scene_file, variant = parse_spec(spec)
    try:
        sim = Simulator(load_scene(scene_file, variant), robot)
    except SceneError as exc:
        raise DatasetError(str(exc)) from None
    name = f"sim:{spec}"
    cache: dict[int, SimFrame] = {}

    def frame(i: int) -> SimFrame:
        if i not in cache:
            cache.clear()
            cache[i] = sim.frame(i)
        return cache[i]

    def message(i: int, stream: int) -> Message:
        return frame(i).messages()[stream][1]

    def calib() -> Iterator[Entry]:
        yield Item(float(sim.stamps[0]), keys.CALIB.key(robot=robot), keys.CALIB.kind,
                   ready(sim.calibration()), name)

    def stream(index: int, key: str, kind: type[Message]) -> Iterator[Entry]:
        for i, stamp in enumerate(sim.stamps):
            yield Item(float(stamp), key, kind, partial(message, i, index), f"{name}#frame{i}")

    def streams() -> list[Iterable[Entry]]:
        return [calib(), *(stream(k, t.key(), t.kind) for k, t in enumerate(sim.topics))]

    return Recording(name, streams, span=(float(sim.stamps[0]), float(sim.stamps[-1])))
