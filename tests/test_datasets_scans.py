"""BreezySLAM ``.dat`` logs (real, Mines ParisTech rover) and the sarbot scan CSV."""

from __future__ import annotations

import math
from itertools import islice
from pathlib import Path

import numpy as np
import pytest

from common.datasets.carmen import CarmenLaser, beam_geometry, iter_log
from common.datasets.scans import URG04LX_BEAMS, Scan, iter_breezyslam, iter_scan_csv, write_scan_csv
from common.datasets.textlog import Bad


@pytest.mark.parametrize("name, n", [("exp1.dat", 756), ("exp2.dat", 641)])
def test_breezyslam_logs(data: Path, name: str, n: int) -> None:
    entries = list(iter_breezyslam(data / "laser2d/breezyslam_mines" / name))
    assert len(entries) == n and not any(isinstance(e, Bad) for e in entries)
    scans = [e[0] for e in entries if not isinstance(e, Bad)]
    ticks = [e[1] for e in entries if not isinstance(e, Bad)]
    stamps = np.array([s.stamp for s in scans])
    assert np.all(np.diff(stamps) > 0) and 0.05 < np.median(np.diff(stamps)) < 0.2  # ~10 Hz URG-04LX
    assert all(s.ranges.shape == (URG04LX_BEAMS,) for s in scans)
    assert math.degrees(scans[0].angle_min) == pytest.approx(-120)
    assert math.degrees(scans[0].angle_min + 681 * scans[0].angle_increment) == pytest.approx(120)
    ranges = np.concatenate([s.ranges for s in scans])
    valid = ranges[ranges >= scans[0].range_min]  # 0 = no return; 1..19 mm are URG error codes
    assert valid.max() <= scans[0].range_max and valid.size > 0.3 * ranges.size  # mm → m
    # the rover drives forward: both wheel counters advance over the run
    assert ticks[-1].left != ticks[0].left and ticks[-1].right != ticks[0].right


def test_bad_dat_line(tmp_path: Path) -> None:
    f = tmp_path / "x.dat"
    f.write_text(" ".join(["1"] * 707) + "\n" + " ".join(["1"] * 700) + "\n" + " ".join(["x"] * 707) + "\n")
    entries = list(iter_breezyslam(f))
    assert isinstance(entries[0], tuple)
    assert [e.where for e in entries[1:] if isinstance(e, Bad)] == [f"{f}:2", f"{f}:3"]


def test_csv_round_trip_of_real_carmen_scans(tmp_path: Path, data: Path) -> None:
    lasers = [r for r in islice(iter_log(data / "laser2d/radish_fr079/fr079.clf.bz2"), 600)
              if isinstance(r, CarmenLaser)]
    scans = []
    for i, las in enumerate(lasers):
        angle_min, inc = beam_geometry(len(las.ranges))
        scans.append(Scan(i, las.stamp, angle_min, inc, 0.0, 80.99, las.ranges))
    f = tmp_path / "scans.csv"
    assert write_scan_csv(f, scans) == len(scans) > 20
    back = list(iter_scan_csv(f))
    assert len(back) == len(scans)
    for a, b in zip(scans, back, strict=True):
        assert isinstance(b, Scan)
        assert b.stamp == a.stamp and b.angle_increment == a.angle_increment and b.range_max == a.range_max
        np.testing.assert_allclose(b.ranges, a.ranges, rtol=1e-6)
    assert isinstance(back[0], Scan) and back[0].line == 2  # line 1 is the header


def test_bad_csv_lines_are_named(tmp_path: Path) -> None:
    f = tmp_path / "s.csv"
    f.write_text("stamp,angle_min,angle_increment,range_min,range_max,ranges...\n"
                 "1.0,-1.5,0.01,0.0,30.0,1,2,3\n"
                 "2.0,-1.5,0.01,0.0,30.0\n"          # no ranges
                 "3.0,-1.5,0.0,0.0,30.0,1,2\n"       # zero increment
                 "4.0,-1.5,0.01,0.0,30.0,1,two\n"    # not a number
                 "# comment\n5.0,-1.5,0.01,0.0,30.0,4\n")
    entries = list(iter_scan_csv(f))
    assert [e.where for e in entries if isinstance(e, Bad)] == [f"{f}:3", f"{f}:4", f"{f}:5"]
    assert [e.stamp for e in entries if isinstance(e, Scan)] == [1.0, 5.0]
