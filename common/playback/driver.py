"""What the four driver services share: a source opened as a recording and played by the
replay engine at its own timing (a file-backed driver is a one-stream replay; a device is a
live recording, published as it comes). A driver given ``--calib`` serves that calibration."""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path

from pydantic import Field

from common.config import NodeSettings
from common.datasets import DatasetError
from common.datasets.calib import CalibrationError, load_calibration
from common.keys import InvalidKey
from common.node import Node
from common.playback.player import PlayOptions, ReplayError, replay
from common.playback.timeline import Recording


class DriverSettings(NodeSettings):
    """Settings every driver has besides its source."""

    speed: float = Field(default=1.0, ge=0, description="for recorded sources: 1 real time, 0 at once")
    loop: bool = Field(default=False, description="for recorded sources: start over at the end")
    skip_bad: bool = Field(default=False, description="skip bad frames or lines instead of stopping")
    calib: Path | None = Field(default=None, description="calibration to serve on sar/<robot>/calib "
                                                         "(KITTI object/raw calib or robot YAML)")


def run_driver(service: str, settings: DriverSettings, open_source: Callable[[], Recording]) -> int:
    """Open the source, then publish it until it ends (or forever with ``loop``/a device)."""
    try:
        recording = open_source()
        calib = load_calibration(settings.calib, settings.robot_id) if settings.calib else None
    except (DatasetError, CalibrationError, InvalidKey, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    options = PlayOptions(speed=settings.speed, loop=settings.loop, skip_bad=settings.skip_bad,
                          calibration=calib)
    with Node(service, settings) as node:
        node.log.info("source", source=recording.name, live=recording.live)
        try:
            summary = replay(recording, node, options)
        except ReplayError as exc:
            node.log.error("bad_input", error=str(exc))
            return 1
        node.log.info("finished", messages=summary.messages, bytes=summary.bytes,
                      skipped=summary.skipped_count, stopped=summary.stopped)
        for bad in summary.skipped[:20]:
            node.log.warning("skipped", where=bad.where, reason=bad.reason)
    return 0
