"""The dashboard's pieces without processes: its safety rules and the metrics it exports."""

from __future__ import annotations

import pytest
from prometheus_client.parser import text_string_to_metric_families

from common.config import ConfigError
from common.messages import Header, PublicationStats, ServiceStats, SubscriptionStats
from services.dashboard import metrics
from services.dashboard.link import Stats
from services.dashboard.settings import DashboardSettings, is_loopback


@pytest.mark.parametrize(("host", "loopback"), [
    ("127.0.0.1", True), ("127.0.0.2", True), ("::1", True), ("localhost", True),
    ("0.0.0.0", False), ("192.168.1.5", False), ("::", False), ("dash.example.org", False)])
def test_loopback(host: str, loopback: bool) -> None:
    assert is_loopback(host) is loopback


def test_bound_elsewhere_it_needs_credentials() -> None:
    with pytest.raises(ConfigError, match="set a token or a user and password"):
        DashboardSettings.build({"host": "0.0.0.0"})
    assert DashboardSettings.build({"host": "0.0.0.0", "token": "t0ken-long"}).token is not None
    assert DashboardSettings.build({"host": "0.0.0.0", "user": "cmd", "password": "pw-1"}).user == "cmd"
    assert DashboardSettings.build({}).host == "127.0.0.1"  # loopback by default


def test_an_empty_or_short_token_is_no_credential() -> None:
    for token in ("", "short"):
        with pytest.raises(ConfigError, match="at least 8 characters"):
            DashboardSettings.build({"host": "0.0.0.0", "token": token})


def test_half_given_credentials_or_tls_are_refused() -> None:
    with pytest.raises(ConfigError, match="both user and password"):
        DashboardSettings.build({"user": "cmd"})
    with pytest.raises(ConfigError, match="both tls_cert and tls_key"):
        DashboardSettings.build({"tls_cert": "/tmp/cert.pem"})


def test_url_says_https_with_a_certificate() -> None:
    s = DashboardSettings.build({"tls_cert": "c.pem", "tls_key": "k.pem", "port": 8443})
    assert s.url == "https://127.0.0.1:8443/"


def _stats() -> Stats:
    lidar = ServiceStats(
        header=Header(stamp=1.0, robot_id="r1"), service="lidar", pid=10, uptime_s=12.5,
        subscriptions=[SubscriptionStats(key="sar/r1/sensor/lidar3d/top/points", kind="PointCloud",
                                         policy="latest", received=100, dropped=7, handled=93,
                                         handler_p50_ms=40.0, handler_p99_ms=90.0)],
        publications=[PublicationStats(key="sar/r1/perception/lidar/clusters", kind="Clusters",
                                       published=93, bytes=12345)],
        queries_served=3, extra={"cluster_ms_p50": 20.0, "cluster_ms_p99": 35.0})
    uplink = ServiceStats(header=Header(stamp=1.0, robot_id="r1"), service="uplink", pid=11,
                          uptime_s=12.0, extra={"outbox_pending": 4.0, "delivered": 20.0})
    center = {"store": {"robots_online": 1, "reports_by_kind": {"victim": 2, "obstacle": 6},
                        "objects": {"victims": 2}, "db_bytes": 4096},
              "ingest_backlog": 3,
              "center": {"stored": 8, "duplicates": 1, "batch_ms": {"p50": 0.5, "p99": 2.0, "n": 8}}}
    robots = [{"robot": "r1", "online": True}, {"robot": "r2", "online": False}]
    return Stats([("r1", lidar), ("r1", uplink)], errors=1, center=center, robots=robots)


def _samples(text: bytes) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    out = {}
    for family in text_string_to_metric_families(text.decode()):
        for s in family.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def test_metrics_carry_every_services_stats() -> None:
    got = _samples(metrics.render(_stats()))
    lidar = (("robot", "r1"), ("service", "lidar"))
    key = ("key", "sar/r1/sensor/lidar3d/top/points")
    assert got[("sarbot_service_up", lidar)] == 1
    assert got[("sarbot_subscription_received_total", tuple(sorted((*lidar, key))))] == 100
    assert got[("sarbot_subscription_dropped_total", tuple(sorted((*lidar, key))))] == 7
    assert got[("sarbot_handler_latency_milliseconds",
                tuple(sorted((*lidar, key, ("quantile", "0.99")))))] == 90
    assert got[("sarbot_published_bytes_total", tuple(sorted(
        (*lidar, ("key", "sar/r1/perception/lidar/clusters")))))] == 12345
    assert got[("sarbot_timing", tuple(sorted((*lidar, ("name", "cluster_ms"),
                                               ("quantile", "0.5")))))] == 20
    assert got[("sarbot_service_value", (("name", "outbox_pending"), ("robot", "r1"),
                                         ("service", "uplink")))] == 4
    assert got[("sarbot_robots_online", ())] == 1
    assert got[("sarbot_robot_online", (("robot", "r2"),))] == 0
    assert got[("sarbot_center_ingest_backlog", ())] == 3
    assert got[("sarbot_center_reports_total", (("kind", "victim"),))] == 2
    assert got[("sarbot_center_timing", (("name", "batch_ms"), ("quantile", "0.99")))] == 2
    assert got[("sarbot_services", ())] == 2
    assert got[("sarbot_stats_errors", ())] == 1
    assert got[("sarbot_center_up", ())] == 1


def test_metrics_without_a_center() -> None:
    got = _samples(metrics.render(Stats([], 0, None, [])))
    assert got[("sarbot_center_up", ())] == 0
    assert got[("sarbot_services", ())] == 0
