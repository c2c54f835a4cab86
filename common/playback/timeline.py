"""Recordings as timelines: timestamped items, built only when they are played.

A :class:`Recording` is a set of streams; each stream yields :class:`Item` s (or
:class:`Bad` s for what could not be read) in its own time order. An item's ``build``
loads and encodes the message only when the player reaches it, so skipping (``--start``)
is cheap and a bad file is reported at its place in time, naming the file.
"""

from __future__ import annotations

import heapq
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from itertools import islice

from common.datasets.textlog import Bad
from common.messages import Message

Built = Message | bytes


@dataclass(slots=True)
class Item:
    """One message of a recording at time ``t`` (seconds of the recording's clock).

    ``build`` returns the message, or its encoded payload for recordings that keep bytes.
    ``where`` names the source (``file`` or ``file:line``) for error messages.
    """

    t: float
    key: str
    kind: type[Message]
    build: Callable[[], Built]
    where: str


Entry = Item | Bad


@dataclass
class Recording:
    """What a replay plays: ``streams()`` opens fresh iterators (called once per loop).

    ``live`` sources (a camera device) are not paced and cannot loop. ``span`` is the first
    and last time when known without reading everything (for the progress bar).
    """

    name: str
    streams: Callable[[], list[Iterable[Entry]]]
    span: tuple[float, float] | None = None
    live: bool = False
    notes: list[str] = field(default_factory=list)


def merge(streams: list[Iterable[Entry]]) -> Iterator[Entry]:
    """All streams in time order (ties: the earlier stream first). A bad entry keeps the
    place of the stream's previous item, so it is reported where it happened."""
    heap: list[tuple[float, int, int, Entry, Iterator[Entry]]] = []
    counter = 0

    def push(index: int, it: Iterator[Entry], last: float) -> None:
        nonlocal counter
        entry = next(it, None)
        if entry is not None:
            t = entry.t if isinstance(entry, Item) else last
            heapq.heappush(heap, (t, index, counter, entry, it))
            counter += 1

    for index, stream in enumerate(streams):
        push(index, iter(stream), float("-inf"))
    while heap:
        t, index, _, entry, it = heapq.heappop(heap)
        yield entry
        push(index, it, t)


def combine(name: str, parts: list[Recording]) -> Recording:
    """One recording made of several (e.g. a camera folder and a LiDAR folder)."""
    spans = [p.span for p in parts if p.span is not None]

    return Recording(
        name=name,
        streams=lambda: [s for p in parts for s in p.streams()],
        span=(min(s[0] for s in spans), max(s[1] for s in spans)) if spans else None,
        live=any(p.live for p in parts),
        notes=[n for p in parts for n in p.notes],
    )


def drop_spikes(entries: Iterable[Entry]) -> Iterator[Entry]:
    """Report items whose time jumps ahead of both neighbours of their key, instead of playing them.

    Logs stamped by software sometimes write one message a fraction of a second ahead (the
    Intel Research Lab log does so about once a second, at the seconds' rollover). Playing it
    would make every following message of that key look like it goes backwards; this looks
    ahead to the key's next item and reports the spike itself, in order, as bad input.
    """
    pending: deque[Entry] = deque()
    last: dict[str, float] = {}
    source = iter(entries)
    done = False

    def next_same(key: str) -> Item | None:
        nonlocal done
        for e in islice(pending, 1, None):
            if isinstance(e, Item) and e.key == key:
                return e
        while not done:
            new = next(source, None)
            if new is None:
                done = True
                break
            pending.append(new)
            if isinstance(new, Item) and new.key == key:
                return new
        return None

    while True:
        if not pending:
            first = next(source, None)
            if first is None:
                return
            pending.append(first)
        head = pending[0]
        if isinstance(head, Item):
            after = next_same(head.key)
            prev = last.get(head.key, float("-inf"))
            if after is not None and head.t > after.t >= prev:
                pending.popleft()
                yield Bad(head.where, f"time jumps ahead on {head.key}: {head.t:.6f} > the next "
                                      f"{after.t:.6f} (and the previous {prev:.6f})")
                continue
            last[head.key] = max(prev, head.t)
        yield pending.popleft()


def ready(msg: Built) -> Callable[[], Built]:
    """``build`` for a message computed while reading (e.g. odometry, which needs the first pose)."""
    return lambda: msg


def synthetic_times(n: int, rate_hz: float, start: float) -> list[float]:
    """Stamps for frames that have none: ``start + i / rate_hz``."""
    if rate_hz <= 0:
        raise ValueError("rate must be > 0")
    return [start + i / rate_hz for i in range(n)]
