"""The center store's writes: a batch of reports in one transaction, and liveliness.

Each report is stored once (a report id already there is a duplicate) and merged into the
picture: a report within ``merge_m`` (3D) of an object of its kind (and, for hazards, its
label) is another sighting of that object, whose position becomes the confidence-weighted
mean, whose confidence the best and whose state the latest by the robots' stamps; the
incidents of the timeline are written in the same transaction. In-memory state (counters,
extents, the origin, ``generation``) changes only after COMMIT.
"""

from __future__ import annotations

import contextlib
import json
import math
import sqlite3
import time
from collections import Counter
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

from common.messages import Report
from services.center.geo import GeoOrigin
from services.center.schema import StoreBase

_FOUND = {"victim": "victim_found", "obstacle": "obstacle_found", "opening": "opening_found",
          "inaccessible": "area_inaccessible", "hazard": "hazard_found"}
#: A zero-confidence sighting still counts a little in the weighted mean position.
_MIN_WEIGHT = 0.05


@dataclass(frozen=True)
class Ingested:
    """What happened to one report of a batch: stored now, or stored before (duplicate)."""

    report_id: str
    duplicate: bool
    object_id: int | None = None


@dataclass
class _Batch:
    """Changes of one transaction that touch in-memory state, applied only after COMMIT."""

    counters: Counter[str]
    robots: dict[str, list[Any]]  # robot → [last_report, n, Counter(kind)]
    extents: dict[str, list[float]]
    geo: GeoOrigin | None = None


def _grow(extent: list[float] | None, x: float, y: float) -> list[float]:
    if extent is None:
        return [x, y, x, y]
    return [min(extent[0], x), min(extent[1], y), max(extent[2], x), max(extent[3], y)]


class Ingest(StoreBase):
    """``ingest`` and ``set_services``: called from one writer at a time."""

    def ingest(self, reports: Sequence[Report], now: float | None = None) -> list[Ingested]:
        """Store a batch in one transaction (one fsync); returns once it is committed."""
        now = time.time() if now is None else now
        with self._transaction() as (_, batch):
            out = [self._ingest_one(r, now, batch) for r in reports]
        return out

    @contextlib.contextmanager
    def _transaction(self) -> Iterator[tuple[sqlite3.Connection, _Batch]]:
        """One write transaction (one fsync); what it changes in memory (counters, extents,
        the geographic origin, the generation that invalidates cached replies) is applied
        only once it has committed."""
        batch = _Batch(Counter(), {}, {})
        with self._wlock:
            w = self._w
            w.execute("BEGIN IMMEDIATE")
            try:
                yield w, batch
                self._flush(batch)
                w.execute("COMMIT")
            except BaseException:
                if w.in_transaction:
                    w.execute("ROLLBACK")
                raise
            self._counters.update(batch.counters)
            for kind, ext in batch.extents.items():
                self._extents[kind] = ext
            if batch.geo is not None and self.geo is None:
                self.geo = batch.geo
            self.generation += 1

    def _position(self, r: Report, batch: _Batch) -> tuple[float, float, float] | None:
        geo = self.geo or batch.geo
        if r.position_site is not None:
            x, y, z = r.position_site
            if geo is None and r.latitude is not None and r.longitude is not None:
                batch.geo = GeoOrigin.from_fix(x, y, r.latitude, r.longitude)
                self._w.execute("INSERT OR REPLACE INTO meta VALUES ('geo_origin', ?)",
                                (f"{batch.geo.lat!r},{batch.geo.lon!r}",))
            return float(x), float(y), float(z)
        if geo is not None and r.latitude is not None and r.longitude is not None:
            x, y = geo.to_site(r.latitude, r.longitude)
            return x, y, 0.0
        return None

    def _ingest_one(self, r: Report, now: float, batch: _Batch) -> Ingested:
        w = self._w
        if w.execute("SELECT 1 FROM reports WHERE report_id = ?", (r.report_id,)).fetchone():
            batch.counters["duplicates"] += 1
            return Ingested(r.report_id, duplicate=True)
        robot = r.header.robot_id
        pos = self._position(r, batch)
        object_id = self._merge(r, robot, pos, now, batch)
        x, y, z = pos if pos is not None else (None, None, None)
        w.execute(
            "INSERT INTO reports (report_id, robot, kind, label, stamp, received, confidence, "
            "x, y, z, lat, lon, track_id, state, width, description, details, object_id) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (r.report_id, robot, r.kind, r.label, r.header.stamp, now, r.confidence, x, y, z,
             r.latitude, r.longitude, r.track_id, r.state, r.width, r.description,
             json.dumps(r.details), object_id),
        )
        if r.kind == "victim":
            self._victim(r, robot, object_id, pos, now, batch)
        elif r.image is not None:
            w.execute("INSERT INTO images VALUES (?, ?)", (r.report_id, r.image))
        batch.counters["reports"] += 1
        batch.counters[f"reports.{r.kind}"] += 1
        entry = batch.robots.setdefault(robot, [now, 0, Counter()])
        entry[0] = now
        entry[1] += 1
        entry[2][r.kind] += 1
        return Ingested(r.report_id, duplicate=False, object_id=object_id)

    def _tracked(self, r: Report, robot: str) -> tuple[Any, ...] | None:
        """The victim object this robot run's track was merged into before, if any: a track
        stays one victim even as its position drifts, and never merges into a neighbour."""
        run = _run_of(r.report_id)
        if r.kind != "victim" or r.track_id is None or run is None:
            return None
        found = self._w.execute(
            "SELECT object_id FROM victim_tracks WHERE robot = ? AND run = ? AND track = ?",
            (robot, run, r.track_id)).fetchone()
        if found is None:
            return None
        row: tuple[Any, ...] | None = self._w.execute(
            f"SELECT {_ROW_COLS} FROM objects WHERE id = ?", (found[0],)).fetchone()
        return row

    def _nearest(self, kind: str, grp: str, pos: tuple[float, float, float]) -> tuple[Any, ...] | None:
        cx, cy = math.floor(pos[0] / self.merge_m), math.floor(pos[1] / self.merge_m)
        best, best_d = None, self.merge_m
        for row in self._w.execute(
            f"SELECT {_ROW_COLS} "
            "FROM objects INDEXED BY objects_xy "
            "WHERE cx BETWEEN ? AND ? AND cy BETWEEN ? AND ? AND kind = ? AND grp = ?",
            (cx - 1, cx + 1, cy - 1, cy + 1, kind, grp),
        ):
            d = math.dist(pos, row[1:4])
            if d <= best_d:
                best, best_d = row, d
        return best

    def _merge(self, r: Report, robot: str, pos: tuple[float, float, float] | None,
               now: float, batch: _Batch) -> int:
        """Attach the report to the object it is another sighting of, or create one."""
        w = self._w
        grp = r.label if r.kind == "hazard" else ""
        passable = r.details.get("passable")
        passable_i = int(passable) if isinstance(passable, bool) else None
        weight = max(r.confidence, _MIN_WEIGHT)
        row = self._tracked(r, robot)
        if row is None and pos is not None:
            row = self._nearest(r.kind, grp, pos)
        if pos is not None:
            batch.extents[r.kind] = _grow(batch.extents.get(r.kind) or self._extents.get(r.kind),
                                          pos[0], pos[1])
        if row is None:
            x, y, z = pos if pos is not None else (None, None, None)
            cx = math.floor(pos[0] / self.merge_m) if pos is not None else None
            cy = math.floor(pos[1] / self.merge_m) if pos is not None else None
            cur = w.execute(
                "INSERT INTO objects (kind, grp, label, x, y, z, w, cx, cy, confidence, "
                "last_confidence, sightings, robots, first_seen, last_seen, state, width, "
                "passable, description, best_report, last_report, state_stamp) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, 1, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (r.kind, grp, r.label, x, y, z, weight, cx, cy, r.confidence, r.confidence,
                 robot, now, now, r.state, r.width, passable_i, r.description, r.report_id,
                 r.report_id, r.header.stamp),
            )
            object_id = int(cur.lastrowid or 0)
            batch.counters[f"objects.{r.kind}"] += 1
            self._incident(now, _FOUND[r.kind], robot, object_id, r, pos,
                           f"{r.kind} #{object_id}{_label(r.label)} found by {robot}"
                           f"{_at(pos)}, confidence {r.confidence:.2f}", batch)
        else:
            object_id, ox, oy, oz, ow, best, sightings, robots, state, old_pass, label, seen = row
            # an opening's state is the one seen last by the robots' clocks, not the one that
            # arrived last: recovered and retried reports come late, and out of order
            newer = seen is None or r.header.stamp >= seen
            if pos is None:
                pos = (ox, oy, oz)
            nw = ow + weight
            x, y, z = ((ox * ow + pos[0] * weight) / nw, (oy * ow + pos[1] * weight) / nw,
                       (oz * ow + pos[2] * weight) / nw)
            names = robots.split(",")
            if robot not in names:
                names = sorted([*names, robot])
            better = r.confidence > best
            w.execute(
                "UPDATE objects SET x = ?, y = ?, z = ?, w = ?, cx = ?, cy = ?, "
                "confidence = max(confidence, ?), last_confidence = ?, sightings = sightings + 1, "
                "robots = ?, last_seen = ?, state = CASE WHEN ? THEN coalesce(?, state) ELSE state END, "
                "width = CASE WHEN ? THEN coalesce(?, width) ELSE width END, "
                "passable = CASE WHEN ? THEN coalesce(?, passable) ELSE passable END, "
                "state_stamp = CASE WHEN ? THEN ? ELSE state_stamp END, "
                "label = CASE WHEN ? THEN ? ELSE label END, "
                "description = CASE WHEN ? != '' THEN ? ELSE description END, "
                "best_report = CASE WHEN ? THEN ? ELSE best_report END, last_report = ? "
                "WHERE id = ?",
                (x, y, z, nw, math.floor(x / self.merge_m), math.floor(y / self.merge_m),
                 r.confidence, r.confidence, ",".join(names), now, newer, r.state, newer, r.width,
                 newer, passable_i, newer, r.header.stamp, better and bool(r.label), r.label,
                 r.description, r.description, better, r.report_id, r.report_id, object_id),
            )
            changed = newer and ((r.state is not None and state is not None and r.state != state) or (
                passable_i is not None and old_pass is not None and passable_i != old_pass))
            if r.kind == "opening" and changed:
                what = f"{state} → {r.state}" if r.state != state else (
                    "passable" if passable_i else "not passable")
                self._incident(now, "opening_changed", robot, object_id, r, (x, y, z),
                               f"opening #{object_id}{_label(label)}{_at((x, y, z))} "
                               f"{what} (seen by {robot})", batch)
        w.execute(
            "INSERT INTO object_robots VALUES (?, ?, ?, 1, ?) ON CONFLICT (robot, object_id) "
            "DO UPDATE SET sightings = sightings + 1, last_seen = excluded.last_seen",
            (robot, object_id, r.kind, now),
        )
        return object_id

    def _victim(self, r: Report, robot: str, object_id: int, pos: tuple[float, float, float] | None,
                now: float, batch: _Batch) -> None:
        """A victim report's state, evidence and picture. The victim's state is the best its
        tracks report (confirmed over candidate over withdrawn: one robot's withdrawn track
        does not withdraw a person another track confirmed); a change is an incident. A
        report without a state claims a victim outright (confirmed). The picture is kept
        once per victim: the one with the best ``image_score``."""
        w = self._w
        state = r.state or "confirmed"
        run = _run_of(r.report_id) or r.report_id
        track = r.track_id if r.track_id is not None else -1
        before = w.execute("SELECT state FROM victim_tracks WHERE object_id = ?", (object_id,)).fetchall()
        old = _best_state(s for (s,) in before) if before else None
        w.execute(
            "INSERT INTO victim_tracks VALUES (?, ?, ?, ?, ?, ?) ON CONFLICT (robot, run, track) "
            "DO UPDATE SET state = excluded.state, stamp = excluded.stamp "
            "WHERE excluded.stamp >= victim_tracks.stamp",
            (robot, run, track, object_id, state, r.header.stamp))
        new = _best_state(s for (s,) in w.execute(
            "SELECT state FROM victim_tracks WHERE object_id = ?", (object_id,)))
        evidence = r.evidence.model_dump_json() if r.evidence is not None else None
        w.execute("UPDATE objects SET state = ?, evidence = coalesce(?, evidence) WHERE id = ?",
                  (new, evidence, object_id))
        if r.image is not None:
            score = r.evidence.image_score if r.evidence is not None else 0.0
            w.execute(
                "INSERT INTO victim_images VALUES (?, ?, ?, ?) ON CONFLICT (object_id) DO UPDATE SET "
                "report_id = excluded.report_id, score = excluded.score, data = excluded.data "
                "WHERE excluded.score >= victim_images.score",
                (object_id, r.report_id, score, r.image))
        if old is not None and new != old and new in ("confirmed", "withdrawn"):
            why = r.description or r.label
            self._incident(now, f"victim_{new}", robot, object_id, r, pos,
                           f"victim #{object_id} {new} by {robot}{_at(pos)}: {why}", batch)

    def _incident(self, t: float, kind: str, robot: str | None, object_id: int | None,
                  r: Report | None, pos: Sequence[float] | None, summary: str,
                  batch: _Batch) -> None:
        x, y = (pos[0], pos[1]) if pos is not None else (None, None)
        self._w.execute(
            "INSERT INTO incidents (t, kind, robot, object_id, object_kind, report_id, x, y, "
            "summary) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (t, kind, robot, object_id, r.kind if r else None, r.report_id if r else None,
             x, y, summary),
        )
        batch.counters["incidents"] += 1

    def _flush(self, batch: _Batch) -> None:
        w = self._w
        for robot, (last, n, kinds) in batch.robots.items():
            w.execute(
                "INSERT INTO robots (robot, first_seen, last_report, reports) VALUES (?, ?, ?, ?) "
                "ON CONFLICT (robot) DO UPDATE SET last_report = excluded.last_report, "
                "reports = reports + excluded.reports",
                (robot, last, last, n),
            )
            w.executemany(
                "INSERT INTO robot_kinds VALUES (?, ?, ?) ON CONFLICT (robot, kind) "
                "DO UPDATE SET n = n + excluded.n",
                [(robot, kind, k) for kind, k in kinds.items()],
            )
        w.executemany(
            "INSERT INTO counters VALUES (?, ?) ON CONFLICT (name) DO UPDATE SET n = n + excluded.n",
            list(batch.counters.items()),
        )

    # --- liveliness -------------------------------------------------------------------

    def set_services(self, robot: str, services: Iterable[str], now: float | None = None) -> list[str]:
        """Make ``services`` the robot's alive services; returns the incidents recorded.

        The robot is online while it has at least one. Called after a short debounce, so a
        robot whose link drops (all tokens vanish at once) gives one ``robot_offline``, not
        one ``service_down`` per service.
        """
        now = time.time() if now is None else now
        live = sorted(set(services))
        kinds: list[str] = []
        with self._transaction() as (w, batch):
            row = w.execute("SELECT online, services FROM robots WHERE robot = ?",
                            (robot,)).fetchone()
            online, before = (bool(row[0]), set(json.loads(row[1]))) if row else (False, set())
            if row is None:
                w.execute("INSERT INTO robots (robot, first_seen) VALUES (?, ?)", (robot, now))
            if live and not online:
                kinds.append("robot_online")
                w.execute("UPDATE robots SET online = 1, online_since = ?, services = ? "
                          "WHERE robot = ?", (now, json.dumps(live), robot))
                self._incident(now, "robot_online", robot, None, None, None,
                               f"robot {robot} online ({', '.join(live)})", batch)
            elif not live and online:
                kinds.append("robot_offline")
                w.execute("UPDATE robots SET online = 0, offline_since = ?, services = '[]' "
                          "WHERE robot = ?", (now, robot))
                self._incident(now, "robot_offline", robot, None, None, None,
                               f"robot {robot} offline (was running {', '.join(sorted(before))})",
                               batch)
            elif online:
                for name in sorted(before - set(live)):
                    kinds.append("service_down")
                    self._incident(now, "service_down", robot, None, None, None,
                                   f"service {name} on {robot} stopped", batch)
                for name in sorted(set(live) - before):
                    kinds.append("service_up")
                    self._incident(now, "service_up", robot, None, None, None,
                                   f"service {name} on {robot} started", batch)
                w.execute("UPDATE robots SET services = ? WHERE robot = ?",
                          (json.dumps(live), robot))
        return kinds


#: The columns :meth:`Ingest._merge` reads of an object it merges a report into.
_ROW_COLS = ("id, x, y, z, w, confidence, sightings, robots, state, passable, label, state_stamp")
#: A victim's state from its tracks' states: the first of these any track reports.
_STATE_ORDER = ("confirmed", "candidate", "withdrawn")


def _best_state(states: Iterable[str]) -> str:
    seen = set(states)
    return next((s for s in _STATE_ORDER if s in seen), "withdrawn")


def _run_of(report_id: str) -> str | None:
    """The fusion run of a ``<robot>:<run>:<kind>:<n>`` report id; None for another form."""
    parts = report_id.split(":")
    return parts[1] if len(parts) == 4 else None


def _label(label: str) -> str:
    return f" ({label})" if label else ""


def _at(pos: Sequence[float] | None) -> str:
    return "" if pos is None else f" at ({pos[0]:.1f}, {pos[1]:.1f})"
