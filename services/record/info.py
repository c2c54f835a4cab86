"""``sarbot info FILE``: what a recording holds (keys, kinds, counts, bytes, duration, rates)."""

from __future__ import annotations

import datetime as dt
from typing import Any

from common.datasets.mcapio import RecordingInfo


def _iso(ns: int) -> str:
    return dt.datetime.fromtimestamp(ns / 1e9, dt.UTC).isoformat(timespec="milliseconds")


def info_dict(info: RecordingInfo) -> dict[str, Any]:
    return {
        "files": [str(f) for f in info.files],
        "messages": info.messages,
        "bytes": sum(c.bytes for c in info.channels.values()),
        "start": _iso(info.start) if info.messages else None,
        "end": _iso(info.end) if info.messages else None,
        "duration_s": round(info.duration(), 6),
        "schema_encodings": info.schemas,
        "keys": {
            c.key: {"kind": c.kind, "messages": c.messages, "bytes": c.bytes, "rate_hz": round(c.rate(), 3),
                    "first_log_ns": c.first_log, "last_log_ns": c.last_log,
                    "first_stamp_ns": c.first_stamp, "last_stamp_ns": c.last_stamp}
            for c in sorted(info.channels.values(), key=lambda c: c.key)
        },
        "errors": [{"where": e.where, "reason": e.reason} for e in info.errors],
    }


def info_table(info: RecordingInfo) -> str:
    files = ", ".join(str(f) for f in info.files)
    lines = [f"files:    {files}"]
    if info.messages:
        lines.append(f"time:     {_iso(info.start)} → {_iso(info.end)} ({info.duration():.3f} s)")
    total = sum(c.bytes for c in info.channels.values())
    lines.append(f"messages: {info.messages} ({total / 1e6:.2f} MB)")
    width = max([len("KEY"), *(len(k) for k in info.channels)])
    lines.append(f"{'KEY':<{width}}  {'KIND':<16} {'MESSAGES':>9} {'BYTES':>13} {'RATE Hz':>8}")
    for c in sorted(info.channels.values(), key=lambda c: c.key):
        lines.append(f"{c.key:<{width}}  {c.kind:<16} {c.messages:>9} {c.bytes:>13,} {c.rate():>8.2f}")
    lines += [f"error: {e.where}: {e.reason}" for e in info.errors]
    return "\n".join(lines)
