"""The key space: builders, parsing, refusal of bad ids, and the docs table."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from common import keys
from common.messages import KINDS

DOC = Path(__file__).resolve().parent.parent / "docs" / "key-space.md"


def test_builders_make_the_design_keys() -> None:
    assert keys.camera_image("r1", "front") == "sar/r1/sensor/camera/front/image"
    assert keys.lidar3d_points("r2") == "sar/r2/sensor/lidar3d/top/points"
    assert keys.lidar2d_scan("r1") == "sar/r1/sensor/lidar2d/front/scan"
    assert keys.report("r1", "victim") == "sar/r1/report/victim"
    assert keys.reports("*") == "sar/*/report/**"
    assert keys.alive("r1", "lidar") == "sar/r1/alive/lidar"
    assert keys.center("robots", "r1") == "sar/center/robots/r1"
    assert keys.lidar3d_points("*", "*") == "sar/*/sensor/lidar3d/*/points"


@pytest.mark.parametrize("bad", ["R1", "r/1", "r 1", "r*", "", "r1$", "ü", "center", "a?b"])
def test_invalid_robot_ids_are_refused_with_a_clear_message(bad: str) -> None:
    with pytest.raises(keys.InvalidKey, match="robot id"):
        keys.odom(bad)


def test_invalid_names_and_report_kinds_are_refused() -> None:
    with pytest.raises(keys.InvalidKey, match="service name"):
        keys.alive("r1", "My Service")
    with pytest.raises(keys.InvalidKey, match="report kind"):
        keys.report("r1", "party")
    with pytest.raises(keys.InvalidKey, match="center key"):
        keys.center("secrets")


def test_parse_identifies_every_concrete_key() -> None:
    p = keys.parse("sar/r7/sensor/lidar3d/velo/points")
    assert p.robot == "r7" and p.parts["lidar"] == "velo"
    assert keys.kind_for("sar/r1/report/hazard") == "Report"
    assert keys.kind_for("sar/r1/alive/vision") is None
    assert keys.parse("sar/center/victims").robot == "center"
    with pytest.raises(keys.InvalidKey):
        keys.parse("sar/r1/unknown/thing")
    with pytest.raises(keys.InvalidKey):
        keys.parse("other/r1/sensor/odom")


def test_every_kind_in_the_table_exists() -> None:
    for _, kind, *_ in keys.KEY_TABLE:
        for word in re.findall(r"[A-Z][A-Za-z]+", kind):
            if word != "JSON":
                assert word in KINDS, word


def test_docs_table_matches_keys_py() -> None:
    text = DOC.read_text()
    table = text.split("<!-- key-table:start -->")[1].split("<!-- key-table:end -->")[0]
    rows = []
    for line in table.strip().splitlines()[2:]:
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        rows.append((cells[0].strip("`"), cells[1], cells[2]))
    expected = [(p, kind, producer) for p, kind, producer, _ in keys.KEY_TABLE]
    assert rows == expected, "docs/key-space.md drifted from common/keys.py KEY_TABLE"
