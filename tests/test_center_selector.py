"""Selector parameters of the center's queries: values, defaults and error messages."""

from __future__ import annotations

from datetime import UTC, datetime

import pytest

from common.node import QueryError
from services.center.selector import PARAMETERS, moves_with_clock, parse_selector, parse_time

NOW = 1_700_000_000.0


def test_defaults_when_no_parameter_is_given() -> None:
    p = parse_selector({}, key="sar/center/victims", now=NOW)
    assert (p.since, p.until, p.robot, p.kind, p.bbox, p.format) == (None, None, None, None, None, "json")
    assert p.limit == 100


def test_seconds_ago_and_iso_times() -> None:
    p = parse_selector({"since": "600", "until": "2023-11-14T22:13:20Z"}, key="k", now=NOW)
    assert p.since == NOW - 600
    assert p.until == datetime(2023, 11, 14, 22, 13, 20, tzinfo=UTC).timestamp()


def test_iso_time_without_zone_is_utc() -> None:
    assert parse_time("since", "2024-05-01T12:00:00", NOW) == parse_time(
        "since", "2024-05-01T12:00:00+00:00", NOW)
    assert parse_time("since", "2024-05-01T14:00:00+02:00", NOW) == parse_time(
        "since", "2024-05-01T12:00:00Z", NOW)


def test_all_parameters_together() -> None:
    p = parse_selector({"since": "60", "robot": "r2", "kind": "door", "limit": "7",
                      "bbox": "5,-2,1,3", "format": "msgpack"}, key="k", now=NOW)
    assert p.robot == "r2" and p.kind == "door" and p.limit == 7 and p.format == "msgpack"
    assert p.bbox == (1.0, -2.0, 5.0, 3.0), "corners in any order give the same box"


@pytest.mark.parametrize(("raw", "says"), [
    ({"since": "-5"}, "since='-5': seconds ago must be a finite number >= 0"),
    ({"since": "nan"}, "finite"),
    ({"since": "yesterday"}, "expected seconds ago"),
    ({"until": "2024-13-01"}, "until='2024-13-01'"),
    ({"since": "10", "until": "20"}, "since is later than until"),
    ({"limit": "0"}, "limit=0: must be from 1 to 10000"),
    ({"limit": "10001"}, "limit=10001"),
    ({"limit": "ten"}, "limit='ten': expected a whole number"),
    ({"bbox": "1,2,3"}, "bbox='1,2,3': expected four numbers"),
    ({"bbox": "1,2,3,inf"}, "four numbers"),
    ({"robot": "R 1"}, "robot='R 1'"),
    ({"kind": "a/b"}, "kind='a/b'"),
    ({"format": "xml"}, "format='xml': one of json, msgpack"),
    ({"colour": "red"}, "unknown parameter(s) colour; accepted: bbox, format, kind, limit"),
])
def test_bad_parameters_say_what_is_wrong(raw: dict[str, str], says: str) -> None:
    with pytest.raises(QueryError) as err:
        parse_selector(raw, key="sar/center/victims", now=NOW)
    assert says in str(err.value)


def test_a_key_restricts_parameters_and_kinds() -> None:
    with pytest.raises(QueryError, match="sar/center/stats: unknown parameter.*accepted: format"):
        parse_selector({"limit": "3"}, key="sar/center/stats", allowed=frozenset({"format"}))
    with pytest.raises(QueryError, match="kind='boat' for sar/center/robots: one of offline, online"):
        parse_selector({"kind": "boat"}, key="sar/center/robots", kinds=frozenset({"online", "offline"}))
    assert parse_selector({"kind": "online"}, key="k", kinds=frozenset({"online"})).kind == "online"
    assert "bbox" in PARAMETERS


def test_limit_bounds_are_settings() -> None:
    assert parse_selector({}, key="k", default_limit=500).limit == 500
    with pytest.raises(QueryError, match="from 1 to 50"):
        parse_selector({"limit": "51"}, key="k", max_limit=50)


def test_only_seconds_ago_make_a_selector_move_with_the_clock() -> None:
    assert moves_with_clock({"since": "600"}) and moves_with_clock({"until": " 0 ", "kind": "x"})
    assert not moves_with_clock({"since": "2024-05-01T12:00:00Z", "limit": "5"})
    assert not moves_with_clock({})


def test_state_is_checked_against_the_states_a_query_knows() -> None:
    from common.messages import VICTIM_STATES
    states = frozenset(VICTIM_STATES)
    assert parse_selector({"state": "confirmed"}, key="k", states=states).state == "confirmed"
    with pytest.raises(QueryError, match="state='maybe'"):
        parse_selector({"state": "maybe"}, key="k", states=states)
    with pytest.raises(QueryError, match="unknown parameter"):
        parse_selector({"state": "confirmed"}, key="k", allowed=PARAMETERS - {"state"})
