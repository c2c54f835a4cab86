"""``/metrics``: every service's stats in the Prometheus text format.

Each scrape asks the services themselves (their stats queryables) and the center
(``sar/center/stats``, ``sar/center/robots``), so what Prometheus sees is what is running
now; a service that does not answer within the timeout is simply absent, and
``sarbot_services`` says how many answered. Counters are totals since the service started
(Prometheus' ``rate()`` gives message rates); handler latencies are the services' own p50
and p99 over their last 1024 calls.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from typing import Any

from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric

from services.dashboard.link import Stats

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"
_QUANTILE = re.compile(r"^(?P<name>.+)_p(?P<q>50|99)$")
#: Subscription counters → metric name.
_SUB_COUNTERS = {"received": "received", "dropped": "dropped", "decode_errors": "decode_errors",
                 "handled": "handled", "handler_errors": "handler_errors"}
#: Counters the center keeps in its stats reply (``center``), exported as counters.
_CENTER_COUNTERS = ("stored", "duplicates", "rejected", "store_errors", "query_errors",
                    "reply_cache_hits")


class _Scrape:
    """A one-shot collector over one :class:`Stats`."""

    def __init__(self, stats: Stats) -> None:
        self.stats = stats

    def collect(self) -> Iterator[Metric]:
        yield from _service_metrics(self.stats)
        yield from _center_metrics(self.stats)


def _service_metrics(stats: Stats) -> Iterator[Metric]:
    svc = ["robot", "service"]
    up = GaugeMetricFamily("sarbot_service_up", "1 for each service that answered its stats", labels=svc)
    uptime = GaugeMetricFamily("sarbot_service_uptime_seconds", "time since the service started",
                               labels=svc)
    served = CounterMetricFamily("sarbot_queries_served", "queries the service answered", labels=svc)
    qerr = CounterMetricFamily("sarbot_query_errors", "queries answered with an error", labels=svc)
    sub = ["robot", "service", "key"]
    subs = {name: CounterMetricFamily(f"sarbot_subscription_{metric}",
                                      f"samples {name.replace('_', ' ')} per subscription", labels=sub)
            for name, metric in _SUB_COUNTERS.items()}
    latency = GaugeMetricFamily("sarbot_handler_latency_milliseconds",
                                "handler time per subscription (last 1024 calls)",
                                labels=[*sub, "quantile"])
    published = CounterMetricFamily("sarbot_published_messages", "messages published", labels=sub)
    pub_bytes = CounterMetricFamily("sarbot_published_bytes", "bytes published", labels=sub)
    timing = GaugeMetricFamily("sarbot_timing", "a service's own timings (ms) and sizes, p50/p99",
                               labels=[*svc, "name", "quantile"])
    value = GaugeMetricFamily("sarbot_service_value",
                              "a service's own counters and gauges (outbox_pending, ...)",
                              labels=[*svc, "name"])
    for robot, s in stats.services:
        at = [robot, s.service]
        up.add_metric(at, 1)
        uptime.add_metric(at, s.uptime_s)
        served.add_metric(at, s.queries_served)
        qerr.add_metric(at, s.query_errors)
        for ss in s.subscriptions:
            for name in _SUB_COUNTERS:
                subs[name].add_metric([*at, ss.key], getattr(ss, name))
            latency.add_metric([*at, ss.key, "0.5"], ss.handler_p50_ms)
            latency.add_metric([*at, ss.key, "0.99"], ss.handler_p99_ms)
        for ps in s.publications:
            published.add_metric([*at, ps.key], ps.published)
            pub_bytes.add_metric([*at, ps.key], ps.bytes)
        for name, v in sorted(s.extra.items()):
            m = _QUANTILE.match(name)
            if m:
                timing.add_metric([*at, m["name"], "0.5" if m["q"] == "50" else "0.99"], v)
            else:
                value.add_metric([*at, name], v)
    answered = GaugeMetricFamily("sarbot_services", "services that answered this scrape")
    answered.add_metric([], len(stats.services))
    bad = GaugeMetricFamily("sarbot_stats_errors", "stats replies that could not be decoded")
    bad.add_metric([], stats.errors)
    yield from (up, uptime, served, qerr, *subs.values(), latency, published, pub_bytes, timing,
                value, answered, bad)


def _center_metrics(stats: Stats) -> Iterator[Metric]:
    reachable = GaugeMetricFamily("sarbot_center_up", "1 when the control center answered")
    reachable.add_metric([], 0 if stats.center is None else 1)
    yield reachable
    online = GaugeMetricFamily("sarbot_robot_online", "1 while the robot is online", labels=["robot"])
    for r in stats.robots:
        online.add_metric([str(r.get("robot", ""))], 1 if r.get("online") else 0)
    yield online
    if stats.center is None:
        return
    store: dict[str, Any] = stats.center.get("store", {})
    own: dict[str, Any] = stats.center.get("center", {})
    gauges = GaugeMetricFamily("sarbot_robots_online", "robots online (center's count)")
    gauges.add_metric([], store.get("robots_online", 0))
    yield gauges
    backlog = GaugeMetricFamily("sarbot_center_ingest_backlog", "deliveries queued for a commit")
    backlog.add_metric([], stats.center.get("ingest_backlog", 0))
    yield backlog
    reports = CounterMetricFamily("sarbot_center_reports", "reports stored, by kind", labels=["kind"])
    for kind, n in store.get("reports_by_kind", {}).items():
        reports.add_metric([kind], n)
    yield reports
    objects = GaugeMetricFamily("sarbot_center_objects", "merged objects, by query", labels=["query"])
    for name, n in store.get("objects", {}).items():
        objects.add_metric([name], n)
    yield objects
    db = GaugeMetricFamily("sarbot_center_db_bytes", "size of the center's database")
    db.add_metric([], store.get("db_bytes", 0))
    yield db
    counters = CounterMetricFamily("sarbot_center_counter", "the center's ingest and query counters",
                                   labels=["name"])
    for name in _CENTER_COUNTERS:
        counters.add_metric([name], own.get(name, 0))
    yield counters
    timings = GaugeMetricFamily("sarbot_center_timing", "the center's batch and query times (ms) "
                                "and batch size, p50/p99", labels=["name", "quantile"])
    for name, v in sorted(own.items()):
        if isinstance(v, dict) and "p50" in v:
            timings.add_metric([name, "0.5"], v["p50"])
            timings.add_metric([name, "0.99"], v["p99"])
    yield timings


def render(stats: Stats) -> bytes:
    """The Prometheus text exposition of one scrape."""
    registry = CollectorRegistry(auto_describe=False)
    registry.register(_Scrape(stats))
    return generate_latest(registry)
