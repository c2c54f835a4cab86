"""Selector parameters of the center's queries (``?since=600;robot=r1;limit=50``).

Parsed and checked here, without zenoh, so every query key shares one set of rules and a
bad parameter always gets a message that says which one is wrong and what is expected.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Literal

from common.messages import ID_PATTERN
from common.node import QueryError

#: Every parameter a center query understands; each key accepts a subset.
PARAMETERS = frozenset({"since", "until", "robot", "kind", "state", "limit", "bbox", "format"})
_ID = re.compile(ID_PATTERN)

Format = Literal["json", "msgpack"]


@dataclass(frozen=True)
class Selector:
    """Checked selector parameters: times are UNIX seconds, ``bbox`` is (xmin, ymin, xmax, ymax)."""

    since: float | None = None
    until: float | None = None
    robot: str | None = None
    kind: str | None = None
    state: str | None = None
    limit: int = 100
    bbox: tuple[float, float, float, float] | None = None
    format: Format = "json"


def parse_time(name: str, value: str, now: float) -> float:
    """``value`` as UNIX seconds: a number is seconds before ``now``, else an ISO 8601 time.

    An ISO time without a zone is taken as UTC, so the answer does not depend on where the
    center runs.
    """
    text = value.strip()
    try:
        ago = float(text)
    except ValueError:
        pass
    else:
        if not math.isfinite(ago) or ago < 0:
            raise QueryError(f"{name}={value!r}: seconds ago must be a finite number >= 0")
        return now - ago
    try:
        t = datetime.fromisoformat(text)
    except ValueError:
        raise QueryError(
            f"{name}={value!r}: expected seconds ago (e.g. 600) or an ISO time "
            "(e.g. 2024-05-01T12:00:00Z)"
        ) from None
    if t.tzinfo is None:
        t = t.replace(tzinfo=UTC)
    return t.timestamp()


def moves_with_clock(raw: Mapping[str, str]) -> bool:
    """Whether ``since`` or ``until`` is given in seconds ago: then the same selector means
    another time range at every call, and its answer cannot be reused."""
    for name in ("since", "until"):
        try:
            float(raw.get(name, "").strip())
        except ValueError:
            continue
        return True
    return False


def _parse_bbox(value: str) -> tuple[float, float, float, float]:
    parts = value.split(",")
    try:
        nums = [float(p) for p in parts]
    except ValueError:
        nums = []
    if len(nums) != 4 or not all(math.isfinite(v) for v in nums):
        raise QueryError(f"bbox={value!r}: expected four numbers x1,y1,x2,y2 (site frame, metres)")
    x1, y1, x2, y2 = nums
    return min(x1, x2), min(y1, y2), max(x1, x2), max(y1, y2)


def _parse_limit(value: str, max_limit: int) -> int:
    try:
        limit = int(value)
    except ValueError:
        raise QueryError(f"limit={value!r}: expected a whole number from 1 to {max_limit}") from None
    if not 1 <= limit <= max_limit:
        raise QueryError(f"limit={limit}: must be from 1 to {max_limit}")
    return limit


def _parse_id(name: str, value: str) -> str:
    if not _ID.match(value):
        raise QueryError(f"{name}={value!r}: use lower-case letters, digits, '_' or '-'")
    return value


def parse_selector(
    raw: Mapping[str, str],
    *,
    key: str,
    allowed: frozenset[str] = PARAMETERS,
    kinds: frozenset[str] | None = None,
    states: frozenset[str] | None = None,
    default_limit: int = 100,
    max_limit: int = 10_000,
    now: float | None = None,
) -> Selector:
    """Check ``raw`` selector parameters for the query ``key``.

    ``kinds`` lists the values ``kind`` may take (None: any valid id), ``states`` those of
    ``state`` (None: any valid id). Raises
    :class:`QueryError` naming the first problem found.
    """
    now = time.time() if now is None else now
    unknown = sorted(set(raw) - allowed)
    if unknown:
        raise QueryError(
            f"{key}: unknown parameter(s) {', '.join(unknown)}; "
            f"accepted: {', '.join(sorted(allowed)) or 'none'}"
        )
    since = parse_time("since", raw["since"], now) if "since" in raw else None
    until = parse_time("until", raw["until"], now) if "until" in raw else None
    if since is not None and until is not None and since > until:
        raise QueryError("since is later than until: nothing can match")
    kind = _parse_id("kind", raw["kind"]) if "kind" in raw else None
    if kind is not None and kinds is not None and kind not in kinds:
        raise QueryError(f"kind={kind!r} for {key}: one of {', '.join(sorted(kinds))}")
    state = _parse_id("state", raw["state"]) if "state" in raw else None
    if state is not None and states is not None and state not in states:
        raise QueryError(f"state={state!r} for {key}: one of {', '.join(sorted(states))}")
    fmt = raw.get("format", "json")
    if fmt not in ("json", "msgpack"):
        raise QueryError(f"format={fmt!r}: one of json, msgpack")
    return Selector(
        since=since,
        until=until,
        robot=_parse_id("robot", raw["robot"]) if "robot" in raw else None,
        kind=kind,
        state=state,
        limit=_parse_limit(raw["limit"], max_limit) if "limit" in raw else default_limit,
        bbox=_parse_bbox(raw["bbox"]) if "bbox" in raw else None,
        format="msgpack" if fmt == "msgpack" else "json",
    )
