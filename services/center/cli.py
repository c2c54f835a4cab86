"""``sarbot query SELECTOR``: ask a running center and print a table (or ``--json``).

Works from any machine that reaches a router connected to the center's: it opens its own
zenoh session (``--connect``, or the settings file / ``SARBOT_CONNECT``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from datetime import datetime
from typing import Any

import msgpack
import zenoh

from common.config import NodeSettings
from common.connect import SETUP_ERRORS, add_wait_argument, router_session, setup_failure
from common.node import GetReply, get

#: Columns shown for the items of each list query (others: the first item's keys).
COLUMNS: dict[str, tuple[str, ...]] = {
    "robots": ("robot", "online", "online_since", "offline_since", "last_report", "reports",
               "services"),
    "victims": ("id", "state", "label", "position", "confidence", "sightings", "image", "robots",
                "last_seen"),
    "obstacles": ("id", "label", "position", "confidence", "sightings", "robots", "last_seen"),
    "openings": ("id", "label", "state", "width", "passable", "position", "sightings", "robots",
                 "last_seen"),
    "areas": ("id", "label", "position", "sightings", "robots", "description", "last_seen"),
    "hazards": ("id", "label", "position", "confidence", "sightings", "robots", "last_seen"),
    "incidents": ("t", "kind", "robot", "summary"),
    "map": ("kind", "id", "label", "coordinates", "confidence", "sightings", "last_seen"),
}
_TIMES = {"t", "online_since", "offline_since", "last_report", "first_seen", "last_seen",
          "last_delivered"}


def cell(name: str, value: Any, now: float) -> str:
    """One table cell: times as local clock time with age, lists joined, floats rounded."""
    if value is None:
        return "-"
    if name in _TIMES and isinstance(value, int | float):
        clock = datetime.fromtimestamp(value).strftime("%H:%M:%S")
        return f"{clock} ({_age(now - value)})"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.2f}"
    if isinstance(value, list):
        if value and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value):
            return "(" + ", ".join(f"{v:.2f}" for v in value) + ")"
        return ",".join(str(v) for v in value)
    return str(value)


def _age(seconds: float) -> str:
    if seconds < 0:
        return "in the future"
    if seconds < 90:
        return f"{seconds:.0f}s ago"
    if seconds < 5400:
        return f"{seconds / 60:.0f}m ago"
    return f"{seconds / 3600:.1f}h ago"


def table(rows: Sequence[dict[str, Any]], columns: Sequence[str], now: float) -> str:
    """A plain-text table; columns no row has are left out."""
    cols = [c for c in columns if any(c in r for r in rows)]
    cells = [[cell(c, r.get(c), now) for c in cols] for r in rows]
    widths = [max([len(c), *(len(row[i]) for row in cells)]) for i, c in enumerate(cols)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(cols, widths, strict=True)).rstrip()]
    lines += ["  ".join(v.ljust(w) for v, w in zip(row, widths, strict=True)).rstrip()
              for row in cells]
    return "\n".join(lines)


def _pairs(obj: dict[str, Any], now: float, indent: str = "") -> list[str]:
    lines = []
    for k, v in obj.items():
        if isinstance(v, dict) and v:
            lines.append(f"{indent}{k}:")
            lines += _pairs(v, now, indent + "  ")
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            lines.append(f"{indent}{k}:")
            lines += ["  " + ln for ln in table(v, COLUMNS.get(k, tuple(v[0])), now).splitlines()]
        else:
            lines.append(f"{indent}{k}: {cell(k, v, now)}")
    return lines


def render(key: str, body: Any, now: float) -> str:
    """Human-readable view of one reply of the center."""
    name = key.split("/")[2] if key.count("/") >= 2 else key
    if isinstance(body, dict) and body.get("type") == "FeatureCollection":
        rows = [{**f["properties"], "coordinates": (f["geometry"] or {}).get("coordinates")
                 or f["properties"].get("site")} for f in body["features"]]
        frame = "lon, lat" if body.get("frame") == "wgs84" else "site x, y metres, no geographic origin"
        head = f"{key}: {len(rows)} features ({frame})"
        return head + ("\n" + table(rows, COLUMNS["map"], now) if rows else "")
    if isinstance(body, dict) and isinstance(body.get("items"), list):
        items = body["items"]
        more = " (more: raise limit= or narrow since=/bbox=)" if body.get("more") else ""
        head = f"{key}: {body.get('count', len(items))} {name}{more}"
        if not items:
            return head
        return head + "\n" + table(items, COLUMNS.get(name, tuple(items[0])), now)
    if isinstance(body, dict):
        return "\n".join([f"{key}:", *_pairs(body, now, "  ")])
    return f"{key}: {body}"


def _body(reply: GetReply) -> Any:
    if reply.value is not None:
        return reply.value.model_dump(mode="json")
    if reply.encoding.startswith("application/json"):
        return json.loads(reply.payload)
    if reply.encoding.startswith("application/msgpack"):
        return msgpack.unpackb(reply.payload, raw=False)
    return reply.payload.decode("utf-8", "replace")


def _error_text(reply: GetReply) -> str:
    try:
        return str(json.loads(reply.payload)["error"])
    except (ValueError, KeyError, TypeError):
        return reply.error or "error"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="sarbot query", description=__doc__.split("\n")[0])
    p.add_argument("selector", help="e.g. 'sar/center/victims?since=600;limit=20'")
    p.add_argument("--json", action="store_true", help="print the reply JSON")
    p.add_argument("--connect", action="append", help="router endpoint(s), default tcp/127.0.0.1:7447")
    p.add_argument("--config", help="settings file (its connect/zenoh settings are used)")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for replies")
    add_wait_argument(p)
    args = p.parse_args(argv)
    overrides: dict[str, Any] = {"log_level": "WARNING"}
    if args.connect:
        overrides["connect"] = [e for item in args.connect for e in item.split(",")]
    try:
        settings = NodeSettings.build(overrides, args.config)
        session = router_session(settings, args.wait, "sarbot query")
    except SETUP_ERRORS as exc:
        return setup_failure(exc)
    try:
        replies = get(session, args.selector, timeout=args.timeout)
    except zenoh.ZError as exc:
        print(f"sarbot query: {exc}", file=sys.stderr)
        return 2
    finally:
        session.close()
    return _print(args.selector, replies, args.json)


def _print(selector: str, replies: list[GetReply], as_json: bool) -> int:
    if not replies:
        print(f"sarbot query: no reply to {selector} (is a center running and reachable?)",
              file=sys.stderr)
        return 1
    rc = 0
    good: dict[str, Any] = {}
    for r in sorted(replies, key=lambda r: r.key or ""):
        if r.key is None:
            print(f"sarbot query: {_error_text(r)}", file=sys.stderr)
            rc = 1
        else:
            good[r.key] = _body(r)
    if as_json:
        single = len(good) == 1 and "*" not in selector.split("?")[0]
        if good:
            print(json.dumps(next(iter(good.values())) if single else good, indent=1))
    elif good:
        now = time.time()
        print("\n\n".join(render(k, v, now) for k, v in good.items()))
    return rc
