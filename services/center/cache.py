"""Encoded center replies kept until the store's next commit (its ``generation``).

A selector asked again before new reports arrive then costs a lookup, not a query.
"""

from __future__ import annotations

import threading
from typing import Any

import zenoh

#: One reply to send: key, encoded payload, encoding.
Encoded = tuple[str, bytes, zenoh.Encoding]


class ReplyCache:
    """Encoded replies by selector, valid while the store's generation is the one they were
    computed under; the oldest go first when ``max_bytes`` is reached.

    A reply is tagged with the generation read *before* it was computed, so one computed
    across a commit is never taken for the newer state.
    """

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = max_bytes
        self._lock = threading.Lock()
        self._entries: dict[Any, list[Encoded]] = {}
        self._sizes: dict[Any, int] = {}
        self._bytes = 0
        self._generation = -1

    def _at(self, generation: int) -> bool:
        """Move to ``generation`` if it is newer (dropping everything); False if older."""
        if generation > self._generation:
            self._entries.clear()
            self._sizes.clear()
            self._bytes = 0
            self._generation = generation
        return generation == self._generation

    def get(self, key: Any, generation: int) -> list[Encoded] | None:
        with self._lock:
            return self._entries.get(key) if self._at(generation) else None

    def put(self, key: Any, generation: int, replies: list[Encoded]) -> None:
        size = sum(len(payload) for _, payload, _ in replies)
        if size > self.max_bytes:
            return
        with self._lock:
            if not self._at(generation):
                return
            self._bytes -= self._sizes.pop(key, 0)
            self._entries.pop(key, None)
            while self._bytes + size > self.max_bytes:
                oldest = next(iter(self._entries))
                del self._entries[oldest]
                self._bytes -= self._sizes.pop(oldest)
            self._entries[key] = replies
            self._sizes[key] = size
            self._bytes += size
