"""CARMEN readers on the real Radish logs (a prefix of each), and bad-line handling."""

from __future__ import annotations

import bz2
import gzip
import math
from itertools import islice
from pathlib import Path

import numpy as np
import pytest

from common.datasets.carmen import (
    DEFAULT_MAX_RANGE,
    CarmenLaser,
    CarmenOdom,
    CarmenParam,
    beam_geometry,
    has_odom,
    iter_log,
    max_range,
)
from common.datasets.textlog import Bad

#: (file, beams, has ODOM)
LOGS = [
    ("radish_intel/intel.clf.bz2", 180, True),
    ("radish_aces/aces.clf.bz2", 180, True),
    ("radish_fr079/fr079.clf.bz2", 360, True),
    ("radish_mit-csail/mit-csail.clf.bz2", 361, False),
    ("radish_corrected_ple/intel-corrected.log.gz", 180, True),
    ("radish_corrected_ple/aces-corrected.log.gz", 180, True),
    ("radish_corrected_ple/csail-corrected.log.gz", 361, True),
]


@pytest.mark.parametrize("name, beams, odom", LOGS)
def test_real_log_prefix(data: Path, name: str, beams: int, odom: bool) -> None:
    path = data / "laser2d" / name
    records = list(islice(iter_log(path), 1500))
    lasers = [r for r in records if isinstance(r, CarmenLaser)]
    odoms = [r for r in records if isinstance(r, CarmenOdom)]
    assert not [r for r in records if isinstance(r, Bad)]
    assert len(lasers) >= 50 and bool(odoms) == odom and has_odom(path) == odom
    for las in lasers:
        assert las.ranges.shape == (beams,) and las.ranges.dtype == np.float32
        assert np.all(las.ranges >= 0) and np.all(las.ranges < 82)
        assert math.isfinite(las.stamp) and las.host
    # CARMEN's laser pose is the robot pose moved forward by the front laser offset
    offsets = [math.hypot(las.laser_pose[0] - las.robot_pose[0], las.laser_pose[1] - las.robot_pose[1])
               for las in lasers]
    assert max(offsets) < 0.1
    lines = [r.line for r in records if not isinstance(r, Bad)]
    assert lines == sorted(lines)


def test_fr079_parameters(data: Path) -> None:
    params = {r.name: r.value for r in islice(iter_log(data / "laser2d/radish_fr079/fr079.clf.bz2"), 400)
              if isinstance(r, CarmenParam)}
    assert params["robot_frontlaser_offset"] == "-0.04"
    assert max_range(params) == pytest.approx(80.99)
    assert max_range({}) == DEFAULT_MAX_RANGE
    assert max_range({"robot_front_laser_max": "x"}) == DEFAULT_MAX_RANGE


@pytest.mark.parametrize("n, first, step_deg, last_deg", [
    (180, -90.0, 1.0, 89.0),     # carmen_laser_guess_fov(180) = 179°: the last beam is at +89°
    (181, -90.0, 1.0, 90.0),
    (360, -90.0, 0.5, 89.5),
    (361, -90.0, 0.5, 90.0),
    (401, -90.0, 0.25, 10.0),
    (91, -90.0, 2.0, 90.0),      # any other count: 180° over n − 1 gaps
])
def test_beam_geometry_is_carmens(n: int, first: float, step_deg: float, last_deg: float) -> None:
    angle_min, inc = beam_geometry(n)
    assert math.degrees(angle_min) == pytest.approx(first)
    assert math.degrees(inc) == pytest.approx(step_deg)
    assert math.degrees(angle_min + (n - 1) * inc) == pytest.approx(last_deg)


def _log(tmp_path: Path, lines: list[str], opener: object = open, name: str = "t.clf") -> Path:
    path = tmp_path / name
    with opener(path, "wt") as f:  # type: ignore[operator]
        f.write("\n".join(lines) + "\n")
    return path


GOOD = "FLASER 3 1.0 2.0 3.0 0 0 0 0 0 0 10.5 host 0.1"


def test_unparsable_lines_are_reported_with_their_line_and_reading_goes_on(tmp_path: Path) -> None:
    path = _log(tmp_path, [
        "# a comment",
        GOOD,
        "FLASER 3 1.0 2.0 0 0 0 0 0 0 10.6 host 0.2",            # one reading missing
        "FLASER 3 1.0 abc 3.0 0 0 0 0 0 0 10.7 host 0.3",        # not a number
        "FLASER 3 1.0 -2.0 3.0 0 0 0 0 0 0 10.7 host 0.3",       # negative range
        "ODOM 1 2 3 0 0 0 11.0 host 0.4",
        "ODOM 1 2 nan 0 0 0 11.0 host 0.4",
        "\x00\x01garbage",
        "NEFF 30",                                               # another message type: skipped
        GOOD,
    ])
    records = list(iter_log(path))
    bad = [r for r in records if isinstance(r, Bad)]
    assert [b.where for b in bad] == [f"{path}:{n}" for n in (3, 4, 5, 7, 8)]
    assert "readings has 14" in bad[0].reason and "not a CARMEN message" in bad[4].reason
    assert [r.line for r in records if isinstance(r, CarmenLaser | CarmenOdom)] == [2, 6, 10]


@pytest.mark.parametrize("opener, name", [(gzip.open, "t.log.gz"), (bz2.open, "t.clf.bz2")])
def test_compressed_logs_are_recognised_by_content(tmp_path: Path, opener: object, name: str) -> None:
    path = _log(tmp_path, [GOOD] * 3, opener, name)
    plain = path.rename(tmp_path / "renamed.clf")  # the suffix does not matter, the magic does
    assert sum(isinstance(r, CarmenLaser) for r in iter_log(plain)) == 3


def test_a_truncated_compressed_log_ends_with_a_bad_entry(tmp_path: Path, data: Path) -> None:
    head = (data / "laser2d/radish_intel/intel.clf.bz2").read_bytes()[:200_000]
    path = tmp_path / "cut.clf.bz2"
    path.write_bytes(head)
    records = list(iter_log(path))
    assert isinstance(records[-1], Bad) and "truncated or corrupt" in records[-1].reason
    assert records[-1].where.startswith(f"{path}:")
    assert sum(isinstance(r, CarmenLaser) for r in records) > 500
