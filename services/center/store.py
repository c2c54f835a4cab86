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

from services.center.ingest import Ingest
from services.center.queries import Queries


class Store(Ingest, Queries):
    """The center's SQLite store; ``ingest`` and ``set_services`` from one writer thread,
    the query methods from any thread (each thread reads through its own connection)."""
