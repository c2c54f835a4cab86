"""The replay service (``python -m services.replay --source ...``) and ``sarbot replay SOURCE``.

Both parse :class:`ReplaySettings` (defaults < ``--config`` < ``SARBOT_*`` < flags) and call
:func:`run`: open the source, join the zenoh network as the ``replay`` service, serve the
recording's calibration on ``sar/<robot>/calib``, play, print the summary.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, TextIO

from pydantic import Field, field_validator
from pydantic_settings import NoDecode

from common.config import NodeSettings
from common.datasets import DatasetError
from common.datasets.calib import CalibrationError, load_calibration
from common.datasets.images import JpegCache
from common.keys import InvalidKey
from common.node import Node
from common.playback.player import PlayOptions, QosChoice, ReplayError, Summary, replay
from services.replay.sources import Names, is_mcap, open_recording, parse_map


class ReplaySettings(NodeSettings):
    """Replay a recording into the sarbot key space."""

    source: str | None = Field(
        default=None,
        description="KITTI object/raw folder, CARMEN log, MCAP recording, ROS 2 bag or sim:SCENE.yaml")
    speed: float = Field(default=1.0, ge=0, description="1 real time, 2 twice as fast, 0 as fast as possible")
    loop: bool = Field(default=False, description="start over at the end (stamps keep increasing)")
    start: float = Field(default=0.0, ge=0, description="skip the first S seconds of the recording")
    duration: float | None = Field(default=None, gt=0, description="play only S seconds (from --start)")
    skip_bad: bool = Field(default=False, description="skip bad input (listed at the end), do not stop")
    qos: QosChoice = Field(
        default="auto",
        description="auto: as the drivers publish (sensors drop under congestion), except at --speed 0")
    calib: Path | None = Field(default=None, description="serve this calibration instead of the recording's")
    camera: str = Field(default="front", description="camera name in the keys")
    lidar3d: str = Field(default="top", description="3D LiDAR name in the keys")
    lidar2d: str = Field(default="front", description="2D LiDAR name in the keys")
    jpeg_quality: int = Field(default=90, ge=1, le=100, description="JPEG quality for PNG frames")
    progress: bool = Field(default=True, description="progress bar on stderr")
    hold: bool = Field(default=False, description="keep running (serving the calibration) after the end")
    map: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="ROS 2 bag: TOPIC=KEY, play TOPIC on KEY (repeat, or comma-separated)")

    @field_validator("map", mode="before")
    @classmethod
    def _split_map(cls, v: object) -> object:
        return [p.strip() for p in v.split(",") if p.strip()] if isinstance(v, str) else v


def run(settings: ReplaySettings, as_json: bool = False, out: TextIO | None = None) -> int:
    """Open, play and summarise; 0 when done, 1 after bad input, 2 when the source is unusable."""
    out = out or sys.stdout
    if not settings.source:
        print("error: nothing to replay (give a SOURCE)", file=sys.stderr)
        return 2
    names = Names(settings.camera, settings.lidar3d, settings.lidar2d)
    recorded_robot = is_mcap(Path(settings.source)) and "robot_id" not in settings.model_fields_set
    try:
        recording = open_recording(settings.source, settings.robot_id, names, settings.jpeg_quality,
                                   JpegCache(settings.jpeg_quality), parse_map(settings.map))
        calib = load_calibration(settings.calib, settings.robot_id) if settings.calib else None
    except (DatasetError, CalibrationError, InvalidKey, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    options = PlayOptions(
        speed=settings.speed, loop=settings.loop, start=settings.start, duration=settings.duration,
        skip_bad=settings.skip_bad, qos=settings.qos, calibration=calib, progress=settings.progress,
        robot=None if recorded_robot else settings.robot_id,
    )
    rc = 0
    with Node("replay", settings) as node:
        try:
            summary = replay(recording, node, options)
        except ReplayError as exc:
            print(f"error: {exc}", file=sys.stderr)
            if not settings.skip_bad:
                print("(use --skip-bad to skip bad input and go on)", file=sys.stderr)
            summary, rc = exc.summary, 1
        if settings.hold and not summary.stopped:
            node.log.info("holding", calibrations=summary.calibrations)
            node.run()
    _print(summary, as_json, out)
    return rc


def _print(summary: Summary, as_json: bool, out: TextIO) -> None:
    if as_json:
        print(json.dumps(summary.to_dict()), file=out)
    else:
        print(summary.table(), file=out)
    out.flush()


def main(argv: list[str] | None = None) -> int:
    settings = ReplaySettings.load(argv, service="replay", prog="python -m services.replay")
    return run(settings)
