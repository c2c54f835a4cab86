"""The control center's store: every report once, the merged picture, and a timeline.

SQLite in WAL mode: one writer (the ingest thread), any number of readers that never block
it. ``synchronous=FULL`` is the default: a commit returns only after the WAL is fsynced,
so an acknowledged report survives not only ``kill -9`` of the center (which WAL with
``NORMAL`` already survives, the data being in the OS page cache) but also a power cut or
kernel crash of the server, which in a disaster area is not hypothetical. Group commit
(:meth:`Store.ingest` takes a batch) makes the fsync cost per batch, not per report
(measured here: 0.28 ms per commit with FULL, 0.02 ms with NORMAL).

What is kept, all in the site frame (metres):

- ``reports``: every report, unique by ``report_id`` (a retried delivery is a duplicate);
- ``objects``: the merged picture. Each victim, obstacle, opening, inaccessible area and
  hazard is one object; a report within ``merge_m`` (3D distance) of an object of the same
  kind (and, for hazards, the same label) is another sighting of it: the position becomes
  the confidence-weighted mean of the sightings, the confidence the best one, and the
  state (open/closed, width, passable) the latest one. Reports without a position stay
  objects of their own;
- ``robots``: online state from liveliness (online since / offline since, services), last
  report and counts;
- ``incidents``: the timeline (found, confirmed by another robot, opening changed, robot
  online/offline, service up/down).

For the queries, :attr:`Store.generation` counts commits (the service reuses a reply while
it has not moved), and each object's JSON, as the map and the lists show it, is kept with
its sighting count, so a reply after a commit encodes only the objects that changed.
"""

from __future__ import annotations

import json
import math
import sqlite3
import threading
import time
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.messages import Report
from common.sqlite import Database, Synchronous
from services.center.geo import GeoOrigin
from services.center.params import Params, QueryError

#: Query name → report kind of the objects it lists.
OBJECT_QUERIES: dict[str, str] = {
    "victims": "victim",
    "obstacles": "obstacle",
    "openings": "opening",
    "areas": "inaccessible",
    "hazards": "hazard",
}
#: What an incident can be (the ``kind`` parameter of ``sar/center/incidents``).
INCIDENT_KINDS = frozenset({
    "victim_found", "victim_confirmed", "obstacle_found", "opening_found", "opening_changed",
    "area_inaccessible", "hazard_found", "robot_online", "robot_offline", "service_up",
    "service_down",
})
_FOUND = {"victim": "victim_found", "obstacle": "obstacle_found", "opening": "opening_found",
          "inaccessible": "area_inaccessible", "hazard": "hazard_found"}
#: A zero-confidence sighting still counts a little in the weighted mean position.
_MIN_WEIGHT = 0.05

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS counters (name TEXT PRIMARY KEY, n INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS reports (
    seq INTEGER PRIMARY KEY,
    report_id TEXT NOT NULL UNIQUE,
    robot TEXT NOT NULL,
    kind TEXT NOT NULL,
    label TEXT NOT NULL,
    stamp REAL NOT NULL,
    received REAL NOT NULL,
    confidence REAL NOT NULL,
    x REAL, y REAL, z REAL, lat REAL, lon REAL,
    track_id INTEGER, state TEXT, width REAL,
    description TEXT NOT NULL,
    details TEXT NOT NULL,
    object_id INTEGER
);
CREATE TABLE IF NOT EXISTS images (report_id TEXT PRIMARY KEY, data BLOB NOT NULL);
CREATE TABLE IF NOT EXISTS objects (
    id INTEGER PRIMARY KEY,
    kind TEXT NOT NULL,
    grp TEXT NOT NULL,
    label TEXT NOT NULL,
    x REAL, y REAL, z REAL,
    w REAL NOT NULL,
    cx INTEGER, cy INTEGER,
    confidence REAL NOT NULL,
    last_confidence REAL NOT NULL,
    sightings INTEGER NOT NULL,
    robots TEXT NOT NULL,
    first_seen REAL NOT NULL,
    last_seen REAL NOT NULL,
    state TEXT, width REAL, passable INTEGER,
    description TEXT NOT NULL,
    best_report TEXT NOT NULL,
    last_report TEXT NOT NULL,
    state_stamp REAL
);
CREATE INDEX IF NOT EXISTS objects_seen ON objects (kind, last_seen);
CREATE INDEX IF NOT EXISTS objects_label ON objects (kind, label, last_seen);
CREATE INDEX IF NOT EXISTS objects_xy ON objects (cx, cy);
DROP INDEX IF EXISTS objects_all;
CREATE INDEX IF NOT EXISTS objects_map ON objects (last_seen, id, x, y, cx, cy, sightings)
    WHERE x IS NOT NULL;
CREATE TABLE IF NOT EXISTS object_robots (
    robot TEXT NOT NULL,
    object_id INTEGER NOT NULL,
    kind TEXT NOT NULL,
    sightings INTEGER NOT NULL,
    last_seen REAL NOT NULL,
    PRIMARY KEY (robot, object_id)
) WITHOUT ROWID;
CREATE INDEX IF NOT EXISTS object_robots_seen ON object_robots (robot, kind, last_seen);
CREATE TABLE IF NOT EXISTS robots (
    robot TEXT PRIMARY KEY,
    online INTEGER NOT NULL DEFAULT 0,
    online_since REAL,
    offline_since REAL,
    first_seen REAL NOT NULL,
    last_report REAL,
    reports INTEGER NOT NULL DEFAULT 0,
    services TEXT NOT NULL DEFAULT '[]'
);
CREATE TABLE IF NOT EXISTS robot_kinds (
    robot TEXT NOT NULL, kind TEXT NOT NULL, n INTEGER NOT NULL, PRIMARY KEY (robot, kind)
) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS incidents (
    id INTEGER PRIMARY KEY,
    t REAL NOT NULL,
    kind TEXT NOT NULL,
    robot TEXT,
    object_id INTEGER,
    object_kind TEXT,
    report_id TEXT,
    x REAL, y REAL,
    summary TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS incidents_t ON incidents (t);
CREATE INDEX IF NOT EXISTS incidents_kind ON incidents (kind, t);
CREATE INDEX IF NOT EXISTS incidents_robot ON incidents (robot, t);
"""

_OBJECT_COLS = (
    "o.id, o.kind, o.label, o.x, o.y, o.z, o.confidence, o.last_confidence, o.sightings, "
    "o.robots, o.first_seen, o.last_seen, o.state, o.width, o.passable, o.description, "
    "o.best_report, o.last_report"
)
#: One GeoJSON Feature per object; robot ids are single key chunks, so joining them needs no
#: escaping. Absent state/width/passable/description are null.
_FEATURE_SQL = """
SELECT o.id, o.sightings, json_object(
    'type', 'Feature', 'id', o.kind || '-' || o.id,
    'geometry', json_object('type', 'Point', 'coordinates', json_array({coords}, round(o.z, 3))),
    'properties', json_object(
        'kind', o.kind, 'id', o.id, 'label', o.label, 'confidence', o.confidence,
        'sightings', o.sightings, 'robots', json('["' || replace(o.robots, ',', '","') || '"]'),
        'last_seen', o.last_seen, 'state', o.state, 'width', o.width,
        'passable', CASE o.passable WHEN 1 THEN json('true') WHEN 0 THEN json('false') END,
        'description', nullif(o.description, '')))
FROM objects o WHERE o.id IN ({ids})
"""
#: JSON texts kept (map Features, list items; ~400 B each): emptied when it grows past this.
_MAX_KEPT = 50_000
#: Most ``?`` parameters in one statement (SQLite builds before 3.32 allow 999).
_MAX_VARS = 500
#: Bytes of the database file each reader maps (address space, not memory).
_READER_MMAP = 1 << 30
_INCIDENT_COLS = "id, t, kind, robot, object_id, object_kind, report_id, x, y, summary"
_ROBOT_COLS = "robot, online, online_since, offline_since, first_seen, last_report, reports, services"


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


class Store:
    """The center's SQLite store; ``ingest`` and ``set_services`` from one writer thread,
    the query methods from any thread (each thread reads through its own connection)."""

    def __init__(self, path: str | Path, *, merge_m: float = 1.0,
                 synchronous: Synchronous = "FULL", geo_origin: GeoOrigin | None = None) -> None:
        if not merge_m > 0:
            raise ValueError(f"merge distance must be > 0, not {merge_m}")
        self._db = Database(path, synchronous)
        self.path = self._db.path
        self.merge_m = float(merge_m)
        self._wlock = threading.Lock()
        self._w = self._db.writer
        self._w.executescript(_SCHEMA)
        columns = {row[1] for row in self._w.execute("PRAGMA table_info(objects)")}
        if "state_stamp" not in columns:  # a store written before openings kept their stamp
            self._w.execute("ALTER TABLE objects ADD COLUMN state_stamp REAL")
            self._w.commit()
        self._configured_geo = geo_origin
        self._tuned = threading.local()
        #: Bumped after every commit (and the in-memory state it changes): a reply computed
        #: while it had a given value is exact for as long as it keeps it.
        self.generation = 0
        #: Each object's JSON as the map ("f", id) and the lists ("o", id) show it:
        #: (geo origin they were built for, key → (sightings, JSON)). Every change to an
        #: object adds a sighting, so a text whose sightings match the row is that row's.
        self._kept: tuple[GeoOrigin | None, dict[tuple[str, int], tuple[int, str]]] = (None, {})
        self._load_state()

    # --- connections ------------------------------------------------------------------

    def _reader(self) -> sqlite3.Connection:
        conn = self._db.reader()
        if not getattr(self._tuned, "done", False):
            # Queries read objects scattered over the file (the newest are updated in
            # place): through the default 2 MiB page cache, each read a syscall and a copy
            # (measured: 8.7 ms for the map's 500 ids in a 200 m box at 100k reports, 1.8 ms
            # mapped). Mapping the file serves them from the OS page cache, shared by all.
            conn.execute(f"PRAGMA mmap_size={_READER_MMAP}")
            self._tuned.done = True
        return conn

    def close(self) -> None:
        """Close every connection (a WAL checkpoint happens on the writer's close)."""
        with self._wlock:
            self._db.close()

    def _load_state(self) -> None:
        """Counters, extents and the geographic origin, so planning needs no COUNT(*)."""
        w = self._w
        self._counters: Counter[str] = Counter(dict(w.execute("SELECT name, n FROM counters")))
        self._extents: dict[str, list[float]] = {
            kind: [x0, y0, x1, y1]
            for kind, x0, y0, x1, y1 in w.execute(
                "SELECT kind, min(x), min(y), max(x), max(y) FROM objects "
                "WHERE x IS NOT NULL GROUP BY kind")
        }
        stored = dict(w.execute("SELECT key, value FROM meta"))
        self.geo: GeoOrigin | None = self._configured_geo or (
            GeoOrigin.parse(stored["geo_origin"]) if "geo_origin" in stored else None
        )
        if stored.get("merge_m") != repr(self.merge_m):
            self._recell()

    def _recell(self) -> None:
        """Recompute merge cells after ``merge_m`` changed (cells are merge_m wide)."""
        with self._wlock:
            self._w.execute("BEGIN IMMEDIATE")
            self._w.execute(
                "UPDATE objects SET cx = CAST(floor(x / ?) AS INTEGER), "
                "cy = CAST(floor(y / ?) AS INTEGER) WHERE x IS NOT NULL",
                (self.merge_m, self.merge_m))
            self._w.execute("INSERT OR REPLACE INTO meta VALUES ('merge_m', ?)", (repr(self.merge_m),))
            self._w.execute("COMMIT")
            self.generation += 1

    # --- ingest -----------------------------------------------------------------------

    def ingest(self, reports: Sequence[Report], now: float | None = None) -> list[Ingested]:
        """Store a batch in one transaction (one fsync); returns once it is committed."""
        now = time.time() if now is None else now
        batch = _Batch(Counter(), {}, {})
        with self._wlock:
            w = self._w
            w.execute("BEGIN IMMEDIATE")
            try:
                out = [self._ingest_one(r, now, batch) for r in reports]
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
        return out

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
        if r.image is not None:
            w.execute("INSERT INTO images VALUES (?, ?)", (r.report_id, r.image))
        batch.counters["reports"] += 1
        batch.counters[f"reports.{r.kind}"] += 1
        entry = batch.robots.setdefault(robot, [now, 0, Counter()])
        entry[0] = now
        entry[1] += 1
        entry[2][r.kind] += 1
        return Ingested(r.report_id, duplicate=False, object_id=object_id)

    def _nearest(self, kind: str, grp: str, pos: tuple[float, float, float]) -> tuple[Any, ...] | None:
        cx, cy = math.floor(pos[0] / self.merge_m), math.floor(pos[1] / self.merge_m)
        best, best_d = None, self.merge_m
        for row in self._w.execute(
            "SELECT id, x, y, z, w, confidence, sightings, robots, state, passable, label, "
            "state_stamp "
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
        row = self._nearest(r.kind, grp, pos) if pos is not None else None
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
            assert pos is not None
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
        new_robot = w.execute(
            "INSERT INTO object_robots VALUES (?, ?, ?, 1, ?) ON CONFLICT (robot, object_id) "
            "DO UPDATE SET sightings = sightings + 1, last_seen = excluded.last_seen "
            "RETURNING sightings",
            (robot, object_id, r.kind, now),
        ).fetchone()[0] == 1
        if row is not None and new_robot and r.kind == "victim":
            self._incident(now, "victim_confirmed", robot, object_id, r, pos,
                           f"victim #{object_id} confirmed by {robot}{_at(pos)}", batch)
        return object_id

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
        batch = _Batch(Counter(), {}, {})
        kinds: list[str] = []
        with self._wlock:
            w = self._w
            w.execute("BEGIN IMMEDIATE")
            try:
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
                self._flush(batch)
                w.execute("COMMIT")
            except BaseException:
                if w.in_transaction:
                    w.execute("ROLLBACK")
                raise
            self._counters.update(batch.counters)
            self.generation += 1
        return kinds

    def known_robots(self) -> list[str]:
        return [r for (r,) in self._reader().execute("SELECT robot FROM robots ORDER BY robot")]

    # --- queries ----------------------------------------------------------------------

    def objects(self, query: str, p: Params) -> list[dict[str, Any]]:
        """Victims, obstacles, openings, areas or hazards, last seen first (``limit`` rows)."""
        geo = self.geo
        return [self._object(row, geo) for row in self._object_rows(query, p)]

    def objects_json(self, query: str, p: Params) -> list[str]:
        """:meth:`objects` as compact JSON texts (as replies have them), each one kept until
        its object changes: a list reply after a commit re-encodes only what changed."""
        geo = self.geo
        kept = self._kept_for(geo)
        out = []
        for row in self._object_rows(query, p):
            key, sightings = ("o", row[0]), row[8]
            hit = kept.get(key)
            if hit is None or hit[0] != sightings:
                hit = (sightings, compact(self._object(row, geo)))
                kept[key] = hit
            out.append(hit[1])
        return out

    def _object_rows(self, query: str, p: Params) -> list[tuple[Any, ...]]:
        kind = OBJECT_QUERIES[query]
        where, args = ["o.kind = ?"], [kind]
        if p.kind is not None:
            where.append("o.label = ?")
            args.append(p.kind)
        if p.robot is not None:
            seen = "r.last_seen"
            frm = "object_robots r JOIN objects o ON o.id = r.object_id"
            where = ["r.robot = ?", "r.kind = ?", *where[1:]]
            args = [p.robot, kind, *args[1:]]
        else:
            seen = "o.last_seen"
            scan = "objects_label" if p.kind is not None else "objects_seen"
            frm = f"objects o INDEXED BY {self._plan(kind, p, scan)}"
        self._time_filter(seen, p, where, args)
        self._bbox_filter(p, where, args)
        sql = (f"SELECT {_OBJECT_COLS} FROM {frm} WHERE {' AND '.join(where)} "
               f"ORDER BY {seen} DESC LIMIT ?")
        return self._reader().execute(sql, (*args, p.limit)).fetchall()

    def _kept_for(self, geo: GeoOrigin | None) -> dict[tuple[str, int], tuple[int, str]]:
        """The kept JSON texts, emptied when the origin (so every coordinate) changed or
        they grew past ``_MAX_KEPT``."""
        built_for, kept = self._kept
        if built_for != geo or len(kept) > _MAX_KEPT:
            kept = {}
            self._kept = (geo, kept)
        return kept

    def _plan(self, kind: str | None, p: Params, scan: str) -> str:
        """Scan ``scan`` newest first until ``limit`` rows match, or read the bbox's cells?

        Scanning reads about ``limit / f`` rows when a fraction ``f`` of the objects lies in
        the bbox; reading the cells (``objects_xy``, all kinds) reads about ``f · n`` and
        sorts them. Pick the cheaper: SQLite alone cannot, having no statistics on positions.
        """
        extents = [e for k, e in self._extents.items() if kind is None or k == kind]
        if p.bbox is None or not extents:
            return scan
        x0, y0 = min(e[0] for e in extents), min(e[1] for e in extents)
        x1, y1 = max(e[2] for e in extents), max(e[3] for e in extents)
        bx0, by0, bx1, by1 = p.bbox
        span = max(x1 - x0, self.merge_m) * max(y1 - y0, self.merge_m)
        inside = max(0.0, min(x1, bx1) - max(x0, bx0)) * max(0.0, min(y1, by1) - max(y0, by0))
        f = max(inside / span, 1e-9)
        n = sum(v for k, v in self._counters.items() if k.startswith("objects."))
        return "objects_xy" if f * n < p.limit / f else scan

    @staticmethod
    def _time_filter(col: str, p: Params, where: list[str], args: list[Any]) -> None:
        if p.since is not None:
            where.append(f"{col} >= ?")
            args.append(p.since)
        if p.until is not None:
            where.append(f"{col} <= ?")
            args.append(p.until)

    def _bbox_filter(self, p: Params, where: list[str], args: list[Any], prefix: str = "o.") -> None:
        if p.bbox is None:
            return
        x0, y0, x1, y1 = p.bbox
        if prefix == "o.":
            m = self.merge_m
            where.append("o.cx BETWEEN ? AND ? AND o.cy BETWEEN ? AND ?")
            args += [math.floor(x0 / m), math.floor(x1 / m), math.floor(y0 / m), math.floor(y1 / m)]
        where.append(f"{prefix}x BETWEEN ? AND ? AND {prefix}y BETWEEN ? AND ?")
        args += [x0, x1, y0, y1]

    @staticmethod
    def _object(row: Sequence[Any], geo: GeoOrigin | None) -> dict[str, Any]:
        (oid, kind, label, x, y, z, conf, last_conf, sightings, robots, first, last, state,
         width, passable, description, best, last_report) = row
        out: dict[str, Any] = {
            "id": oid, "kind": kind, "label": label,
            "position": None if x is None else [round(x, 3), round(y, 3), round(z, 3)],
            "confidence": conf, "last_confidence": last_conf, "sightings": sightings,
            "robots": robots.split(","), "first_seen": first, "last_seen": last,
        }
        if geo is not None and x is not None:
            lat, lon = geo.to_geo(x, y)
            out["latitude"], out["longitude"] = round(lat, 8), round(lon, 8)
        if state is not None:
            out["state"] = state
        if width is not None:
            out["width"] = width
        if passable is not None:
            out["passable"] = bool(passable)
        if description:
            out["description"] = description
        out["report_id"], out["best_report_id"] = last_report, best
        return out

    def incidents(self, p: Params) -> list[dict[str, Any]]:
        """The timeline, newest first."""
        where: list[str] = []
        args: list[Any] = []
        if p.kind is not None:
            where.append("kind = ?")
            args.append(p.kind)
        if p.robot is not None:
            where.append("robot = ?")
            args.append(p.robot)
        self._time_filter("t", p, where, args)
        self._bbox_filter(p, where, args, prefix="")
        cond = f"WHERE {' AND '.join(where)}" if where else ""
        rows = self._reader().execute(
            f"SELECT {_INCIDENT_COLS} FROM incidents {cond} ORDER BY t DESC, id DESC LIMIT ?",
            (*args, p.limit))
        return [
            {"id": i, "t": t, "kind": k, "robot": robot, "object_id": oid, "object_kind": okind,
             "report_id": rid, "position": None if x is None else [round(x, 3), round(y, 3)],
             "summary": summary}
            for i, t, k, robot, oid, okind, rid, x, y, summary in rows
        ]

    def robots(self, p: Params) -> list[dict[str, Any]]:
        """Every robot (or one, or the online/offline ones), by id."""
        where: list[str] = []
        args: list[Any] = []
        if p.robot is not None:
            where.append("robot = ?")
            args.append(p.robot)
        if p.kind is not None:
            where.append("online = ?")
            args.append(1 if p.kind == "online" else 0)
        self._time_filter("last_report", p, where, args)
        cond = f"WHERE {' AND '.join(where)}" if where else ""
        conn = self._reader()
        rows = conn.execute(f"SELECT {_ROBOT_COLS} FROM robots {cond} ORDER BY robot LIMIT ?",
                            (*args, p.limit)).fetchall()
        kinds: dict[str, dict[str, int]] = {}
        names = [r[0] for r in rows]
        for i in range(0, len(names), 500):  # SQLite's parameter limit
            chunk = names[i:i + 500]
            for robot, kind, n in conn.execute(
                f"SELECT robot, kind, n FROM robot_kinds WHERE robot IN "
                f"({','.join('?' * len(chunk))})", chunk):
                kinds.setdefault(robot, {})[kind] = n
        return [
            {"robot": robot, "online": bool(online), "online_since": since,
             "offline_since": off, "first_seen": first, "last_report": last, "reports": n,
             "reports_by_kind": kinds.get(robot, {}), "services": json.loads(services)}
            for robot, online, since, off, first, last, n, services in rows
        ]

    def robot(self, robot: str) -> dict[str, Any]:
        """One robot, with its latest incidents; QueryError if it was never seen."""
        found = self.robots(Params(robot=robot, limit=1))
        if not found:
            raise QueryError(f"unknown robot {robot!r}: no report or liveliness token seen")
        out = found[0]
        out["incidents"] = self.incidents(Params(robot=robot, limit=20))
        return out

    def map_json(self, p: Params) -> str:
        """A GeoJSON FeatureCollection (JSON text) of every object with a position, newest first.

        With a geographic origin, coordinates are [longitude, latitude, z] (RFC 7946);
        without one they are site-frame [x, y, z] metres and ``crs`` says so. Properties are
        what a map draws; the per-kind keys give the rest. Features are built by SQLite's
        JSON functions (twice as fast as dicts and ``json.dumps``) and kept: a reply reads
        the ids of the objects it shows and builds only the Features of those that changed.
        """
        geo = self.geo
        where, args = ["o.x IS NOT NULL"], []
        if p.kind is not None:
            where.append("o.kind = ?")
            args.append(p.kind)
        if p.robot is not None:
            where.append("o.id IN (SELECT object_id FROM object_robots WHERE robot = ?)")
            args.append(p.robot)
        self._time_filter("o.last_seen", p, where, args)
        self._bbox_filter(p, where, args)
        # objects_map holds what the ids and a bbox need: a reply after a commit (when the
        # readers' page cache starts empty) reads its pages, not those of 2,000 rows
        index = self._plan(p.kind, p, "objects_seen" if p.kind else "objects_map")
        head: dict[str, Any] = {"type": "FeatureCollection"}
        if geo is None:
            head["crs"] = {"type": "name", "properties": {
                "name": "sarbot:site",
                "note": "no geographic origin known: coordinates are site-frame x, y, z metres "
                        "(set geo_origin in the center settings, or send reports with "
                        "latitude/longitude)"}}
        else:
            head["geo_origin"] = [geo.lat, geo.lon]
        conn = self._reader()
        conn.execute("BEGIN")  # one snapshot for the ids and the Features built for them
        try:
            rows = conn.execute(
                f"SELECT o.id, o.sightings FROM objects o INDEXED BY {index} "
                f"WHERE {' AND '.join(where)} ORDER BY o.last_seen DESC LIMIT ?",
                (*args, p.limit + 1)).fetchall()
            features = self._features_of(conn, geo, rows[:p.limit])
        finally:
            conn.execute("COMMIT")
        head.update(limit=p.limit, more=len(rows) > p.limit)
        return f'{{"features":[{",".join(features)}],{json.dumps(head, separators=(",", ":"))[1:]}'

    def _features_of(self, conn: sqlite3.Connection, geo: GeoOrigin | None,
                     rows: list[tuple[int, int]]) -> list[str]:
        """The Feature JSON of each (id, sightings) row: kept ones, the others built now."""
        kept = self._kept_for(geo)
        found: dict[int, str] = {}
        missing: list[int] = []
        for oid, n in rows:
            hit = kept.get(("f", oid))
            if hit is not None and hit[0] == n:
                found[oid] = hit[1]
            else:
                missing.append(oid)
        if not missing:
            return [found[oid] for oid, _ in rows]
        if geo is None:
            coords, coord_args = "round(o.x, 3), round(o.y, 3)", []
        else:
            lat0, dlat, lon0, dlon = geo.linear()
            lon = "(? + ? * o.x)"
            coords = (f"round(CASE WHEN {lon} > 180 THEN {lon} - 360 WHEN {lon} < -180 "
                      f"THEN {lon} + 360 ELSE {lon} END, 8), round(? + ? * o.y, 8)")
            coord_args = [lon0, dlon] * 5 + [lat0, dlat]
        for i in range(0, len(missing), _MAX_VARS):
            chunk = missing[i:i + _MAX_VARS]
            sql = _FEATURE_SQL.format(coords=coords, ids=",".join("?" * len(chunk)))
            for oid, n, feature in conn.execute(sql, (*coord_args, *chunk)):
                found[oid] = feature
                kept["f", oid] = (n, feature)
        return [found[oid] for oid, _ in rows]

    def map(self, p: Params) -> dict[str, Any]:
        """:meth:`map_json` as a dict (for the msgpack form)."""
        out: dict[str, Any] = json.loads(self.map_json(p))
        return out

    def stats(self) -> dict[str, Any]:
        """Counts without scanning (kept in ``counters``), robots online, database size."""
        conn = self._reader()
        counters = dict(conn.execute("SELECT name, n FROM counters"))
        online, robots = conn.execute("SELECT total(online), count(*) FROM robots").fetchone()
        pages = conn.execute("PRAGMA page_count").fetchone()[0]
        page = conn.execute("PRAGMA page_size").fetchone()[0]
        kinds = ("victim", "obstacle", "opening", "inaccessible", "hazard")
        return {
            "reports": counters.get("reports", 0),
            "reports_by_kind": {k: counters.get(f"reports.{k}", 0) for k in kinds},
            "duplicates": counters.get("duplicates", 0),
            "objects": {q: counters.get(f"objects.{k}", 0) for q, k in OBJECT_QUERIES.items()},
            "incidents": counters.get("incidents", 0),
            "robots": robots,
            "robots_online": int(online),
            "merge_m": self.merge_m,
            "geo_origin": None if self.geo is None else [self.geo.lat, self.geo.lon],
            "db_bytes": pages * page,
        }

    def report_ids(self) -> set[str]:
        """Every stored report id (for tests and audits; reads the whole index)."""
        return {rid for (rid,) in self._reader().execute("SELECT report_id FROM reports")}


def compact(value: Any) -> str:
    """JSON as the center's replies are encoded (compact, no NaN)."""
    return json.dumps(value, separators=(",", ":"), allow_nan=False)


def _label(label: str) -> str:
    return f" ({label})" if label else ""


def _at(pos: Sequence[float] | None) -> str:
    return "" if pos is None else f" at ({pos[0]:.1f}, {pos[1]:.1f})"
