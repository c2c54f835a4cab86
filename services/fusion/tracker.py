"""Tracks in the site frame, so that one person seen in fifty frames is one victim.

Observations are associated with tracks one-to-one (Hungarian on bird's-eye distance,
within ``gate`` metres, only within the same group: objects with objects, a hazard kind
with itself). A track is *confirmed* after ``min_hits`` observations and dropped when not
seen for ``max_age`` seconds of sensor time; ids only ever increase. Positions are smoothed
exponentially, which suits what a rescue robot tracks: people, debris, doors, all static
or slow. Time running backwards (a replay restarting) clears the tracks.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment


@dataclass
class Track:
    id: int
    group: str
    position: np.ndarray  # site frame, 3
    first_seen: float
    last_seen: float
    hits: int = 1
    votes: dict[str, float] = field(default_factory=dict)  # label evidence, summed
    reported: set[str] = field(default_factory=set)  # what has been reported about it
    state: str | None = None  # openings: the confirmed state
    reported_state: str | None = None
    pending_state: str | None = None
    pending_hits: int = 0
    look: tuple[float, float] | None = None  # objects: the camera's last close look (stamp, score)

    def vote(self, label: str, weight: float) -> None:
        self.votes[label] = self.votes.get(label, 0.0) + weight

    def best(self) -> str | None:
        """The label with the most evidence so far."""
        return max(self.votes, key=lambda k: self.votes[k]) if self.votes else None

    def observe_state(self, state: str, needed: int) -> bool:
        """Count a state observation; True when it becomes the confirmed state (a change)."""
        if state == self.state:
            self.pending_state, self.pending_hits = None, 0
            return False
        if state == self.pending_state:
            self.pending_hits += 1
        else:
            self.pending_state, self.pending_hits = state, 1
        if self.pending_hits >= needed:
            self.state, self.pending_state, self.pending_hits = state, None, 0
            return True
        return False


class Tracker:
    def __init__(self, gate: float, min_hits: int, max_age: float, smoothing: float = 0.5) -> None:
        self.gate = gate
        self.min_hits = min_hits
        self.max_age = max_age
        self.smoothing = smoothing
        self.tracks: list[Track] = []
        self._next_id = 1
        self._last_stamp = -np.inf
        self.resets = 0

    def confirmed(self, track: Track) -> bool:
        return track.hits >= self.min_hits

    def update(self, positions: np.ndarray, stamp: float, groups: Sequence[str] | None = None
               ) -> list[Track]:
        """Associate K site positions (K×3) seen at ``stamp``; returns each one's track."""
        if stamp < self._last_stamp - self.max_age:
            self.tracks = []
            self.resets += 1
        self._last_stamp = max(self._last_stamp, stamp)
        self.tracks = [t for t in self.tracks if stamp - t.last_seen <= self.max_age]
        k = len(positions)
        grp = list(groups) if groups is not None else ["object"] * k
        out: list[Track | None] = [None] * k
        if k and self.tracks:
            tp = np.array([t.position for t in self.tracks])
            dist = np.linalg.norm(positions[:, None, :2] - tp[None, :, :2], axis=2)
            same = np.array(grp)[:, None] == np.array([t.group for t in self.tracks])[None, :]
            ok = (dist <= self.gate) & same
            rows, cols = linear_sum_assignment(np.where(ok, dist, 1e6))
            for r, c in zip(rows, cols, strict=True):
                if ok[r, c]:
                    t = self.tracks[c]
                    t.position = (1.0 - self.smoothing) * t.position + self.smoothing * positions[r]
                    t.last_seen = stamp
                    t.hits += 1
                    out[r] = t
        for i in range(k):
            if out[i] is None:
                t = Track(self._next_id, grp[i], np.asarray(positions[i], dtype=np.float64).copy(),
                          stamp, stamp)
                self._next_id += 1
                self.tracks.append(t)
                out[i] = t
        return [t for t in out if t is not None]
