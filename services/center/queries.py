"""The center store's reads: lists of objects, incidents and robots, the map, stats.

Every selector filter goes through one :class:`Where` builder. Each object's JSON, as the
map's GeoJSON Feature and the lists' item, is kept with its sighting count (every change
to an object adds one), so a reply after a commit encodes only the objects that changed.
"""

from __future__ import annotations

import json
import math
import sqlite3
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from common.node import QueryError
from services.center.geo import GeoOrigin
from services.center.schema import OBJECT_QUERIES, StoreBase
from services.center.selector import Selector

_OBJECT_COLS = (
    "o.id, o.kind, o.label, o.x, o.y, o.z, o.confidence, o.last_confidence, o.sightings, "
    "o.robots, o.first_seen, o.last_seen, o.state, o.width, o.passable, o.description, "
    "o.best_report, o.last_report, o.evidence, "
    "EXISTS (SELECT 1 FROM victim_images i WHERE i.object_id = o.id)"
)
#: One GeoJSON Feature per object; robot ids are single key chunks, so joining them needs no
#: escaping. Absent state/width/passable/description are null. ``{geometry}`` is a Point in
#: [lon, lat, z] with a geographic origin, else null with the site position in ``{site}``.
_FEATURE_SQL = """
SELECT o.id, o.sightings, json_object(
    'type', 'Feature', 'id', o.kind || '-' || o.id,
    'geometry', {geometry},
    'properties', json_object({site}
        'kind', o.kind, 'id', o.id, 'label', o.label, 'confidence', o.confidence,
        'sightings', o.sightings, 'robots', json('["' || replace(o.robots, ',', '","') || '"]'),
        'last_seen', o.last_seen, 'state', o.state, 'width', o.width,
        'passable', CASE o.passable WHEN 1 THEN json('true') WHEN 0 THEN json('false') END,
        'description', nullif(o.description, '')))
FROM objects o WHERE o.id IN ({ids})
"""
#: Without a geographic origin: no geometry (RFC 7946 §3.2 allows null, so no map draws a
#: site position as lon/lat) and the site-frame position as the property ``site``.
_SITE_GEOMETRY = "json('null')"
_SITE_PROPERTY = "'site', json_array(round(o.x, 3), round(o.y, 3), round(o.z, 3)), "
_GEO_GEOMETRY = "json_object('type', 'Point', 'coordinates', json_array({coords}, round(o.z, 3)))"
#: JSON texts kept (map Features, list items; ~400 B each): emptied when it grows past this.
_MAX_KEPT = 50_000
#: Most ``?`` parameters in one statement (SQLite builds before 3.32 allow 999).
_MAX_VARS = 500
_INCIDENT_COLS = "id, t, kind, robot, object_id, object_kind, report_id, x, y, summary"
_ROBOT_COLS = "robot, online, online_since, offline_since, first_seen, last_report, reports, services"


@dataclass
class Where:
    """A WHERE clause from a query's selector filters: conditions joined by AND, and their
    ``?`` arguments in the same order."""

    conditions: list[str] = field(default_factory=list)
    args: list[Any] = field(default_factory=list)

    def add(self, condition: str, *args: Any) -> Where:
        self.conditions.append(condition)
        self.args.extend(args)
        return self

    def time(self, column: str, p: Selector) -> Where:
        """``since``/``until`` on ``column``."""
        if p.since is not None:
            self.add(f"{column} >= ?", p.since)
        if p.until is not None:
            self.add(f"{column} <= ?", p.until)
        return self

    def bbox(self, p: Selector, prefix: str = "o.", cell_m: float | None = None) -> Where:
        """``bbox`` on ``<prefix>x``/``y``; with ``cell_m``, on the merge cells first (indexed)."""
        if p.bbox is None:
            return self
        x0, y0, x1, y1 = p.bbox
        if cell_m is not None:
            self.add(f"{prefix}cx BETWEEN ? AND ? AND {prefix}cy BETWEEN ? AND ?",
                     math.floor(x0 / cell_m), math.floor(x1 / cell_m),
                     math.floor(y0 / cell_m), math.floor(y1 / cell_m))
        return self.add(f"{prefix}x BETWEEN ? AND ? AND {prefix}y BETWEEN ? AND ?", x0, x1, y0, y1)

    def sql(self) -> str:
        return f"WHERE {' AND '.join(self.conditions)}" if self.conditions else ""


class Queries(StoreBase):
    """The read side: any thread, each through its own connection."""

    def known_robots(self) -> list[str]:
        return [r for (r,) in self._reader().execute("SELECT robot FROM robots ORDER BY robot")]

    def objects(self, query: str, p: Selector) -> list[dict[str, Any]]:
        """Victims, obstacles, openings, areas or hazards, last seen first (``limit`` rows)."""
        geo = self.geo
        return [self._object(row, geo) for row in self._object_rows(query, p)]

    def objects_json(self, query: str, p: Selector) -> list[str]:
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

    def _object_rows(self, query: str, p: Selector) -> list[tuple[Any, ...]]:
        kind = OBJECT_QUERIES[query]
        if p.robot is not None:
            seen = "r.last_seen"
            frm = "object_robots r JOIN objects o ON o.id = r.object_id"
            where = Where().add("r.robot = ?", p.robot).add("r.kind = ?", kind)
        else:
            seen = "o.last_seen"
            scan = "objects_label" if p.kind is not None else "objects_seen"
            frm = f"objects o INDEXED BY {self._plan(kind, p, scan)}"
            where = Where().add("o.kind = ?", kind)
        if p.kind is not None:
            where.add("o.label = ?", p.kind)
        if p.state is not None:
            where.add("o.state = ?", p.state)
        where.time(seen, p).bbox(p, cell_m=self.merge_m)
        sql = f"SELECT {_OBJECT_COLS} FROM {frm} {where.sql()} ORDER BY {seen} DESC LIMIT ?"
        return self._reader().execute(sql, (*where.args, p.limit)).fetchall()

    def _kept_for(self, geo: GeoOrigin | None) -> dict[tuple[str, int], tuple[int, str]]:
        """The kept JSON texts, emptied when the origin (so every coordinate) changed or
        they grew past ``_MAX_KEPT``."""
        built_for, kept = self._kept
        if built_for != geo or len(kept) > _MAX_KEPT:
            kept = {}
            self._kept = (geo, kept)
        return kept

    def _plan(self, kind: str | None, p: Selector, scan: str) -> str:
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
    def _object(row: Sequence[Any], geo: GeoOrigin | None) -> dict[str, Any]:
        (oid, kind, label, x, y, z, conf, last_conf, sightings, robots, first, last, state,
         width, passable, description, best, last_report, evidence, image) = row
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
        if kind == "victim":
            out["state"] = state or "confirmed"
            out["image"] = bool(image)
            out["evidence"] = json.loads(evidence) if evidence else None
        out["report_id"], out["best_report_id"] = last_report, best
        return out

    def victim_image(self, victim: int) -> bytes | None:
        """The JPEG kept for victim ``victim``, or None."""
        row = self._reader().execute("SELECT data FROM victim_images WHERE object_id = ?",
                                     (victim,)).fetchone()
        return None if row is None else bytes(row[0])

    def incidents(self, p: Selector) -> list[dict[str, Any]]:
        """The timeline, newest first."""
        where = Where()
        if p.kind is not None:
            where.add("kind = ?", p.kind)
        if p.robot is not None:
            where.add("robot = ?", p.robot)
        where.time("t", p).bbox(p, prefix="")
        rows = self._reader().execute(
            f"SELECT {_INCIDENT_COLS} FROM incidents {where.sql()} ORDER BY t DESC, id DESC LIMIT ?",
            (*where.args, p.limit))
        return [
            {"id": i, "t": t, "kind": k, "robot": robot, "object_id": oid, "object_kind": okind,
             "report_id": rid, "position": None if x is None else [round(x, 3), round(y, 3)],
             "summary": summary}
            for i, t, k, robot, oid, okind, rid, x, y, summary in rows
        ]

    def robots(self, p: Selector) -> list[dict[str, Any]]:
        """Every robot (or one, or the online/offline ones), by id."""
        where = Where()
        if p.robot is not None:
            where.add("robot = ?", p.robot)
        if p.kind is not None:
            where.add("online = ?", 1 if p.kind == "online" else 0)
        where.time("last_report", p)
        conn = self._reader()
        rows = conn.execute(f"SELECT {_ROBOT_COLS} FROM robots {where.sql()} ORDER BY robot LIMIT ?",
                            (*where.args, p.limit)).fetchall()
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
        found = self.robots(Selector(robot=robot, limit=1))
        if not found:
            raise QueryError(f"unknown robot {robot!r}: no report or liveliness token seen")
        out = found[0]
        out["incidents"] = self.incidents(Selector(robot=robot, limit=20))
        return out

    def map_json(self, p: Selector) -> str:
        """A GeoJSON FeatureCollection (JSON text) of every object with a position, newest first.

        With a geographic origin, coordinates are [longitude, latitude, z] (RFC 7946);
        without one a Feature's geometry is null (RFC 7946 §3.2: no map can place it, or
        mistake site metres for degrees) and its site-frame [x, y, z] metres are the property
        ``site``; the foreign member ``frame`` says which (``wgs84`` or ``site``). Properties are
        what a map draws; the per-kind keys give the rest. Features are built by SQLite's
        JSON functions (twice as fast as dicts and ``json.dumps``) and kept: a reply reads
        the ids of the objects it shows and builds only the Features of those that changed.
        """
        geo = self.geo
        where = Where().add("o.x IS NOT NULL")
        if p.kind is not None:
            where.add("o.kind = ?", p.kind)
        if p.robot is not None:
            where.add("o.id IN (SELECT object_id FROM object_robots WHERE robot = ?)", p.robot)
        where.time("o.last_seen", p).bbox(p, cell_m=self.merge_m)
        # objects_map holds what the ids and a bbox need: a reply after a commit (when the
        # readers' page cache starts empty) reads its pages, not those of 2,000 rows
        index = self._plan(p.kind, p, "objects_seen" if p.kind else "objects_map")
        head: dict[str, Any] = {"type": "FeatureCollection"}
        if geo is None:
            head["frame"] = "site"
            head["note"] = ("no geographic origin known: geometry is null and properties.site is the "
                            "site-frame [x, y, z] in metres (set geo_origin in the center settings, "
                            "or send reports with latitude/longitude)")
        else:
            head["frame"] = "wgs84"
            head["geo_origin"] = [geo.lat, geo.lon]
        conn = self._reader()
        conn.execute("BEGIN")  # one snapshot for the ids and the Features built for them
        try:
            rows = conn.execute(
                f"SELECT o.id, o.sightings FROM objects o INDEXED BY {index} "
                f"{where.sql()} ORDER BY o.last_seen DESC LIMIT ?",
                (*where.args, p.limit + 1)).fetchall()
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
            geometry, site, coord_args = _SITE_GEOMETRY, _SITE_PROPERTY, []
        else:
            lat0, dlat, lon0, dlon = geo.linear()
            lon = "(? + ? * o.x)"
            geometry = _GEO_GEOMETRY.format(coords=(
                f"round(CASE WHEN {lon} > 180 THEN {lon} - 360 WHEN {lon} < -180 "
                f"THEN {lon} + 360 ELSE {lon} END, 8), round(? + ? * o.y, 8)"))
            site, coord_args = "", [lon0, dlon] * 5 + [lat0, dlat]
        for i in range(0, len(missing), _MAX_VARS):
            chunk = missing[i:i + _MAX_VARS]
            sql = _FEATURE_SQL.format(geometry=geometry, site=site, ids=",".join("?" * len(chunk)))
            for oid, n, feature in conn.execute(sql, (*coord_args, *chunk)):
                found[oid] = feature
                kept["f", oid] = (n, feature)
        return [found[oid] for oid, _ in rows]

    def map(self, p: Selector) -> dict[str, Any]:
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
