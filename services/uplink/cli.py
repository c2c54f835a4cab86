"""``sarbot outbox``: how many reports the uplink still holds and how many it delivered."""

from __future__ import annotations

import argparse
import json
import sqlite3
import sys
import time
from pathlib import Path
from typing import Any

from common.config import ConfigError
from services.uplink.outbox import counts
from services.uplink.service import UplinkSettings


def _ago(t: float | None, now: float) -> str:
    return "never" if t is None else f"{now - t:.1f} s ago"


def render(path: Path, c: dict[str, Any], now: float) -> str:
    """The human-readable summary printed without ``--json``."""
    lines = [f"outbox {path}", f"  pending    {c['pending']}"]
    if c["pending"]:
        lines[-1] += (f"  (oldest taken {c['oldest_pending_age_s']:.1f} s ago, "
                      f"up to {c['max_attempts']} attempts)")
        if c["last_error"]:
            lines.append(f"  last error {c['last_error']}")
    lines.append(f"  delivered  {c['delivered']}  (last {_ago(c['last_delivered'], now)})")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="sarbot outbox", description=__doc__)
    p.add_argument("--path", type=Path, help="outbox file (default: the uplink's setting)")
    p.add_argument("--config", type=Path, help="settings file, to find the outbox path")
    p.add_argument("--robot-id", help="robot whose default outbox to read")
    p.add_argument("--json", action="store_true", help="print JSON")
    args = p.parse_args(argv)
    path = args.path
    if path is None:
        try:
            overrides = {"robot_id": args.robot_id} if args.robot_id else {}
            path = UplinkSettings.build(overrides, args.config, "uplink").outbox()
        except ConfigError as exc:
            print(f"sarbot outbox: {exc}", file=sys.stderr)
            return 2
    if not path.is_file():
        print(f"sarbot outbox: no outbox at {path} (has the uplink run here? see --path)", file=sys.stderr)
        return 1
    conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=10.0)
    try:
        c = counts(conn)
    except sqlite3.Error as exc:
        print(f"sarbot outbox: cannot read {path}: {exc}", file=sys.stderr)
        return 1
    finally:
        conn.close()
    now = time.time()
    print(json.dumps({"path": str(path), **c}) if args.json else render(path, c, now))
    return 0
