"""The center store's tables and the state every part of it shares.

Tables (all positions in the site frame, metres): ``reports`` (every report once, by
``report_id``), ``objects`` (the merged picture; ``cx``/``cy`` are ``merge_m`` cells; a
victim's ``state`` is candidate/confirmed/withdrawn and ``evidence`` the latest JSON of
what it rests on), ``victim_tracks`` (each robot run's track of a victim and the state it
last reported), ``victim_images`` (one picture per victim, the best kept),
``object_robots`` (who sighted what), ``robots`` and ``robot_kinds``, ``incidents`` (the
timeline), ``counters`` (counts kept at each commit, so nothing needs ``COUNT(*)``) and
``meta`` (``merge_m`` and the geographic origin). :class:`StoreBase` opens the database
(creating or migrating the schema) and loads the in-memory state the writer keeps and the
queries read: counters, per-kind extents, the origin and the commit ``generation``.
"""

from __future__ import annotations

import sqlite3
import threading
from collections import Counter
from pathlib import Path

from common.sqlite import Database, Synchronous
from services.center.geo import GeoOrigin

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
    "victim_found", "victim_confirmed", "victim_withdrawn", "obstacle_found", "opening_found",
    "opening_changed", "area_inaccessible", "hazard_found", "robot_online", "robot_offline", "service_up",
    "service_down",
})

SCHEMA = """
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
    state_stamp REAL,
    evidence TEXT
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
CREATE TABLE IF NOT EXISTS victim_tracks (
    robot TEXT NOT NULL,
    run TEXT NOT NULL,
    track INTEGER NOT NULL,
    object_id INTEGER NOT NULL,
    state TEXT NOT NULL,
    stamp REAL NOT NULL,
    PRIMARY KEY (robot, run, track)
) WITHOUT ROWID;
CREATE INDEX IF NOT EXISTS victim_tracks_object ON victim_tracks (object_id);
CREATE TABLE IF NOT EXISTS victim_images (
    object_id INTEGER PRIMARY KEY,
    report_id TEXT NOT NULL,
    score REAL NOT NULL,
    data BLOB NOT NULL
);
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
#: Bytes of the database file each reader maps (address space, not memory).
_READER_MMAP = 1 << 30


class StoreBase:
    """The database and the in-memory state shared by the writer (:mod:`.ingest`) and the
    readers (:mod:`.queries`); ``Store`` is both."""

    def __init__(self, path: str | Path, *, merge_m: float = 1.0,
                 synchronous: Synchronous = "FULL", geo_origin: GeoOrigin | None = None) -> None:
        if not merge_m > 0:
            raise ValueError(f"merge distance must be > 0, not {merge_m}")
        self._db = Database(path, synchronous)
        self.path = self._db.path
        self.merge_m = float(merge_m)
        self._wlock = threading.Lock()
        self._w = self._db.writer
        self._w.executescript(SCHEMA)
        columns = {row[1] for row in self._w.execute("PRAGMA table_info(objects)")}
        if "state_stamp" not in columns:  # a store written before openings kept their stamp
            self._w.execute("ALTER TABLE objects ADD COLUMN state_stamp REAL")
            self._w.commit()
        if "evidence" not in columns:  # a store written before victims carried their evidence
            self._w.execute("ALTER TABLE objects ADD COLUMN evidence TEXT")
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
