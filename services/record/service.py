"""The record service (``python -m services.record --keys 'sar/r1/**' --output r1.mcap``) and
``sarbot record KEYEXPR... -o FILE.mcap``: both call :func:`run`."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Annotated, Literal, TextIO

from pydantic import Field, field_validator
from pydantic_settings import NoDecode

from common.config import NodeSettings
from common.datasets.mcapio import McapWriter, recording_info
from common.node import Node
from services.record.info import info_table
from services.record.recorder import Recorder


class RecordSettings(NodeSettings):
    """Record key expressions into MCAP (msgpack messages, each described by its wire JSON Schema)."""

    keys: Annotated[list[str], NoDecode] = Field(default_factory=list, description="key expressions")
    output: Path = Field(default=Path("recording.mcap"), description="MCAP file to write")
    split_size_mb: float | None = Field(default=None, gt=0, description="start a new file every N MB")
    split_duration: float | None = Field(default=None, gt=0, description="start a new file every S seconds")
    compression: Literal["zstd", "none"] = Field(default="zstd", description="MCAP chunk compression")
    duration: float | None = Field(default=None, gt=0, description="stop after S seconds")
    max_messages: int | None = Field(default=None, gt=0, description="stop after N messages")
    calib: bool = Field(default=True, description="also store each robot's calibration (queried once)")

    @field_validator("keys", mode="before")
    @classmethod
    def _split_keys(cls, v: object) -> object:
        return [p.strip() for p in v.split(",") if p.strip()] if isinstance(v, str) else v


def run(settings: RecordSettings, as_json: bool = False, out: TextIO | None = None) -> int:
    """Record until SIGINT/SIGTERM, ``duration`` or ``max_messages``; print what was written."""
    out = out or sys.stdout
    if not settings.keys:
        print("error: give at least one key expression to record", file=sys.stderr)
        return 2
    split = int(settings.split_size_mb * 1e6) if settings.split_size_mb else None
    writer = McapWriter(settings.output, split_bytes=split,
                        split_seconds=settings.split_duration, compression=settings.compression,
                        metadata={"keyexprs": ",".join(settings.keys), "robot_id": settings.robot_id})
    with Node("record", settings) as node:
        recorder = Recorder(node, settings.keys, writer, calibration=settings.calib)
        node.log.info("recording", keys=settings.keys, output=str(settings.output))
        started = time.monotonic()
        while not node.wait(0.05):
            if settings.duration and time.monotonic() - started >= settings.duration:
                break
            if settings.max_messages and recorder.stats.messages >= settings.max_messages:
                break
        stats = recorder.stop()
        node.log.info("recorded", messages=stats.messages, files=len(writer.files), dropped=stats.dropped,
                      lost=stats.lost, not_sarbot=stats.not_sarbot)
    info = recording_info(writer.files)
    lost = {k: {"lost": c.lost, "restarts": c.restarts} for k, c in sorted(stats.keys.items())
            if c.lost or c.restarts}
    if as_json:
        print(json.dumps({"files": [str(f) for f in writer.files], "messages": stats.messages,
                          "dropped": stats.dropped, "lost": stats.lost, "lost_by_key": lost,
                          "not_sarbot": stats.not_sarbot, "calibrations": stats.calibrations,
                          "duration_s": info.duration()}), file=out)
    else:
        print(info_table(info), file=out)
        for key, n in lost.items():
            print(f"lost {n['lost']} on {key} (gaps in the header seq; {n['restarts']} restarts)", file=out)
        if stats.dropped or stats.not_sarbot:
            print(f"dropped {stats.dropped} (backlog full), ignored {stats.not_sarbot} non-sarbot samples"
                  f" (last: {stats.last_error})", file=out)
    return 0


def main(argv: list[str] | None = None) -> int:
    settings = RecordSettings.load(argv, service="record", prog="python -m services.record")
    return run(settings)
