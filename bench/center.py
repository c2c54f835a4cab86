"""Control center speed: ingest through the real query path, query latency at 100k reports.

Real processes on 127.0.0.1: a router and the center (``python -m services.center``).

1. Prefill: 100,000 reports written straight through the store (10 robots, a 200 × 200 m
   site, half of them re-sightings of 5,000 things, all five kinds).
2. Queries through zenoh from this process, one at a time, for every ``sar/center/*`` key
   and a few parameterised selectors; p50/p99 per selector. The same queries on the store
   in-process are the reference (what zenoh + JSON add). The center keeps a reply until
   the store's next commit, so this measures a center whose store is quiet between
   queries; a second pass ingests one report (untimed) before every query, so that each
   reply is computed afresh (``after_commit_*``: a center under a steady stream of reports).
3. Ingest on top of the 100k: ``in_flight`` threads each sending encoded reports with a
   ``get`` on ``sar/center/ingest`` and waiting for the ack (what the uplink does);
   reports/s, median of ``rounds``. Baseline in the same run: the center restarted with
   ``--max-batch 1`` (a commit, i.e. an fsync, per report: no group commit).
4. End to end: a publisher → the uplink (outbox, fsync) → the center, reports/s until the
   last is stored.

The machine's 1-minute load average before and after is printed too: on 2 shared cores,
p99 latencies follow other processes' load more than the center's own work.

    python bench/center.py [--reports 100000] [--ingest 3000] [--rounds 3] [--queries 200]
                           [--queries-after-commit 100]
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import os
import random
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from common import keys  # noqa: E402
from common.codec import encode  # noqa: E402
from common.config import NodeSettings  # noqa: E402
from common.messages import Header, IngestAck, Report  # noqa: E402
from common.net import free_port
from common.node import get, open_session  # noqa: E402
from services.center.schema import OBJECT_QUERIES  # noqa: E402
from services.center.selector import parse_selector  # noqa: E402
from services.center.store import Store  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
KINDS = ("victim", "obstacle", "opening", "inaccessible", "hazard")
WEIGHTS = (0.3, 0.3, 0.15, 0.1, 0.15)
#: Selectors measured; the name before '?' is the key.
SELECTORS = (
    "robots", "robots/r3", "victims", "obstacles", "openings", "areas", "hazards",
    "incidents", "map", "stats",
    "victims?robot=r3", "victims?bbox=40,40,60,60", "victims?since=60",
    "openings?kind=door", "hazards?kind=hole", "incidents?robot=r1;kind=victim_found",
    "map?bbox=0,0,100,100",
)



def make_report(rng: random.Random, rid: str, things: list[tuple[float, float, str]],
                robot: str | None = None) -> Report:
    if rng.random() < 0.5:
        x, y, kind = rng.choice(things)
        x, y = x + rng.gauss(0, 0.3), y + rng.gauss(0, 0.3)
    else:
        x, y, kind = rng.uniform(0, 200), rng.uniform(0, 200), rng.choices(KINDS, WEIGHTS)[0]
    robot = robot or f"r{rng.randrange(10)}"
    extra: dict[str, Any] = {}
    if kind == "opening":
        extra = {"label": "door", "state": rng.choice(["OPEN", "CLOSED"]),
                 "width": rng.uniform(0.5, 1.2)}
    elif kind == "hazard":
        extra = {"label": rng.choice(["collapsed_ceiling", "low_clearance", "hole"])}
    return Report(header=Header(stamp=time.time(), robot_id=robot), report_id=f"{robot}-{rid}",
                  kind=kind, position_site=(x, y, 0.0), confidence=rng.random(), **extra)


def prefill(db: Path, n: int, rng: random.Random) -> tuple[float, list[tuple[float, float, str]]]:
    things = [(rng.uniform(0, 200), rng.uniform(0, 200), rng.choices(KINDS, WEIGHTS)[0])
              for _ in range(5000)]
    store = Store(db, synchronous="NORMAL")
    t0 = time.perf_counter()
    for start in range(0, n, 1000):
        store.ingest([make_report(rng, f"p{i:09d}", things)
                      for i in range(start, min(n, start + 1000))])
    for r in range(10):
        store.set_services(f"r{r}", ["fusion", "uplink"])
    elapsed = time.perf_counter() - t0
    store.close()
    return n / elapsed, things


@contextlib.contextmanager
def process(args: list[str], log: Path, ready: str, timeout: float = 30) -> Iterator[subprocess.Popen[str]]:
    with log.open("w") as out:
        p = subprocess.Popen([sys.executable, "-m", *args], cwd=REPO, stdout=out,
                             stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + timeout
        while ready not in log.read_text():
            if p.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"{args[0]} did not start:\n{log.read_text()}")
            time.sleep(0.05)
        yield p
    finally:
        p.terminate()
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()


def quantiles(ms: list[float]) -> dict[str, float]:
    p50, p99 = np.percentile(ms, [50, 99])
    return {"p50_ms": round(float(p50), 3), "p99_ms": round(float(p99), 3)}


def timed_queries(s: zenoh.Session, rounds: int,
                  before: Callable[[], None] | None = None) -> tuple[dict[str, list[float]], dict[str, int]]:
    """Selectors interleaved (one of each per round, after a warm-up round) so a passing
    hiccup of this shared machine is not all charged to one key; ``before`` runs untimed
    ahead of each query."""
    ms: dict[str, list[float]] = {sel: [] for sel in SELECTORS}
    sizes: dict[str, int] = {}
    for rnd in range(rounds + 1):
        for sel in SELECTORS:
            if before is not None:
                before()
            t0 = time.perf_counter()
            (reply,) = get(s, f"sar/center/{sel}", timeout=5)
            if reply.key is None:
                raise RuntimeError(f"{sel}: {reply.error}")
            if rnd:
                ms[sel].append((time.perf_counter() - t0) * 1e3)
            sizes[sel] = len(reply.payload)
    return ms, sizes


def store_queries(db: Path, n: int) -> dict[str, list[float]]:
    """The same selectors on the store in this process: no zenoh, no JSON of the reply."""
    store = Store(db)
    out: dict[str, list[float]] = {}
    for sel in SELECTORS:
        local = out[sel] = []
        key, _, params = sel.partition("?")
        raw = dict(p.split("=", 1) for p in params.split(";") if p)
        name = key.split("/")[0]
        for _ in range(n):
            t0 = time.perf_counter()
            p = parse_selector(raw, key=key, default_limit=500 if name == "map" else 100)
            if name in OBJECT_QUERIES:
                store.objects(name, p)
            elif name == "incidents":
                store.incidents(p)
            elif name == "map":
                store.map_json(p)
            elif name == "stats":
                store.stats()
            elif key == "robots":
                store.robots(p)
            else:
                store.robot(key.split("/")[1])
            local.append((time.perf_counter() - t0) * 1e3)
    store.close()
    return out


def bench_queries(s: zenoh.Session, db: Path, n: int, n_after_commit: int,
                  things: list[tuple[float, float, str]]) -> tuple[dict[str, Any], dict[str, float]]:
    """Per selector: latency through zenoh on a quiet store, then each after a commit."""
    # This process holds every prefilled report: keep its own cyclic GC passes out of the
    # latencies it measures (a client asking the center holds nothing of the sort).
    gc.collect()
    gc.freeze()
    quiet, sizes = timed_queries(s, n)
    # the center's own time per query (queue to reply), to tell its work from transport
    (st,) = get(s, "sar/center/stats", timeout=5)
    served = json.loads(st.payload)["center"]
    center_side = {k[6:-3]: v["p99"] for k, v in served.items()
                   if k.startswith("query_") and k.endswith("_ms")}
    rng = random.Random("after-commit")
    sent = iter(range(10**9))

    def commit_one() -> None:
        payload = encode(make_report(rng, f"ac-{next(sent):08d}", things, robot="r0"))
        (r,) = get(s, keys.center_ingest("r0"), IngestAck, payload, timeout=10)
        if not isinstance(r.value, IngestAck):
            raise RuntimeError(f"ingest before a query failed: {r.error}")

    after_commit, _ = timed_queries(s, n_after_commit, commit_one)
    local = store_queries(db, n)
    out = {sel: {**quantiles(quiet[sel]),
                 **{f"after_commit_{k}": v for k, v in quantiles(after_commit[sel]).items()},
                 "store_p99_ms": quantiles(local[sel])["p99_ms"], "reply_bytes": sizes[sel]}
           for sel in SELECTORS}
    return out, center_side


def bench_ingest(s: zenoh.Session, n: int, in_flight: int, tag: str) -> float:
    rng = random.Random(tag)
    things = [(rng.uniform(0, 200), rng.uniform(0, 200), rng.choice(KINDS)) for _ in range(500)]
    payloads = [encode(make_report(rng, f"{tag}-{i:08d}", things, robot="r0")) for i in range(n)]
    it = iter(payloads)
    lock = threading.Lock()
    failures: list[str] = []

    def worker() -> None:
        while True:
            with lock:
                payload = next(it, None)
            if payload is None:
                return
            (r,) = get(s, keys.center_ingest("r0"), IngestAck, payload, timeout=10)
            if not isinstance(r.value, IngestAck) or r.value.duplicate:
                failures.append(r.error or "not an ack")

    threads = [threading.Thread(target=worker) for _ in range(in_flight)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    elapsed = time.perf_counter() - t0
    if failures:
        raise RuntimeError(f"{len(failures)} ingest failures, e.g. {failures[0]}")
    return n / elapsed


def count(db: Path) -> int:
    with contextlib.closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=10)) as c:
        return int(c.execute("SELECT count(*) FROM reports").fetchone()[0])


def bench_uplink(port: int, db: Path, tmp: Path, n: int) -> float:
    rng = random.Random(3)
    things = [(rng.uniform(0, 200), rng.uniform(0, 200), rng.choice(KINDS)) for _ in range(500)]
    reports = [make_report(rng, f"up-{i:08d}", things, robot="r9") for i in range(n)]
    base = count(db)
    args = ["services.uplink", "--connect", f"tcp/127.0.0.1:{port}", "--robot-id", "r9",
            "--outbox-path", str(tmp / "outbox.db")]
    with process(args, tmp / "uplink.log", "uplink_ready"):
        s = open_session(NodeSettings.build({"connect": [f"tcp/127.0.0.1:{port}"],
                                             "log_level": "WARNING"}))
        assert s is not None
        with s:
            pub = s.declare_publisher(keys.report("r9", "victim"),
                                      congestion_control=zenoh.CongestionControl.BLOCK,
                                      reliability=zenoh.Reliability.RELIABLE)
            time.sleep(0.5)  # let the subscription match
            t0 = time.perf_counter()
            for r in reports:
                pub.put(encode(r))
            while count(db) < base + n:
                if time.perf_counter() - t0 > 120:
                    raise RuntimeError("uplink did not deliver everything in 120 s")
                time.sleep(0.01)
            return n / (time.perf_counter() - t0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reports", type=int, default=100_000, help="reports prefilled")
    ap.add_argument("--ingest", type=int, default=3000, help="reports sent per ingest round")
    ap.add_argument("--rounds", type=int, default=3, help="ingest rounds (the median is shown)")
    ap.add_argument("--queries", type=int, default=200, help="queries per selector")
    ap.add_argument("--queries-after-commit", type=int, default=100,
                    help="queries per selector, each after a commit")
    ap.add_argument("--in-flight", type=int, default=64,
                    help="parallel ingest queries (the uplink's max_in_flight default)")
    args = ap.parse_args()
    rng = random.Random(1)
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="sarbot-bench-center-") as d:
        tmp = Path(d)
        db = tmp / "center.db"
        prefill_rate, things = prefill(db, args.reports, rng)
        port = free_port()
        center = ["services.center", "--connect", f"tcp/127.0.0.1:{port}", "--db-path", str(db)]
        with process(["services.router", "--listen", f"tcp/127.0.0.1:{port}", "--scope", "center"],
                     tmp / "router.log", "listening"):
            s = open_session(NodeSettings.build({"connect": [f"tcp/127.0.0.1:{port}"],
                                                 "log_level": "WARNING"}))
            assert s is not None
            with s:
                with process(center, tmp / "center.log", "center_ready"):
                    queries, center_side = bench_queries(s, db, args.queries,
                                                         args.queries_after_commit, things)
                    ingest = statistics.median(
                        bench_ingest(s, args.ingest, args.in_flight, f"group{i}")
                        for i in range(args.rounds))
                    uplink = bench_uplink(port, db, tmp, args.ingest)
                with process([*center, "--max-batch", "1", "--commit-window-ms", "0"],
                             tmp / "center1.log", "center_ready"):
                    baseline = statistics.median(
                        bench_ingest(s, args.ingest, args.in_flight, f"single{i}")
                        for i in range(args.rounds))
        stored = count(db)
    keyed = {k: v for k, v in queries.items() if "?" not in k}
    print(json.dumps({
        "ingest_per_s": round(ingest),
        "query_p99_ms": max(v["p99_ms"] for v in queries.values()),
        "query_p99_ms_plain_keys": max(v["p99_ms"] for v in keyed.values()),
        "query_p99_ms_median_selector": statistics.median(v["p99_ms"] for v in queries.values()),
        "query_p99_ms_after_commit": max(v["after_commit_p99_ms"] for v in queries.values()),
        "center_side_p99_ms": center_side,
        "baseline_ingest_per_s_commit_per_report": round(baseline),
        "uplink_end_to_end_per_s": round(uplink),
        "in_flight": args.in_flight,
        "synchronous": "FULL",
        "stored_reports": stored,
        "prefill_per_s_direct_store": round(prefill_rate),
        "load_avg_1min": [round(load_before, 2), round(os.getloadavg()[0], 2)],
        "cpus": os.cpu_count(),
        "queries": queries,
    }, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
