"""Door state, width and wall gaps from 2D scans (paper 001, eq. 2–8), synthetic and real."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from common.datasets.carmen import CarmenLaser, beam_geometry, iter_log
from common.geometry import project
from common.messages import Calibration, Header, LaserScan
from services.fusion.openings import (
    door_state,
    fit_line,
    prepare,
    recessed_doors,
    segments,
    wall_gaps,
)
from services.fusion.params import FusionParams
from tests.test_fusion_support import calibration, door_box, ray_scan

DOOR = 0.9
T = 0.15  # wall thickness


def corridor_wall(open_: bool, x: float = 3.0, half: float = DOOR / 2) -> list:
    """A wall across the view at ``x`` with a doorway |y| < half: leaf closed in it, or open
    (leaf swung into the room) with the room's back wall 3 m behind."""
    segs = [((x, -4.0), (x, -half)), ((x, half), (x, 4.0)),
            ((x, -half), (x + T, -half)), ((x, half), (x + T, half))]
    if open_:
        segs += [((x + T, half), (x + T + DOOR, half)), ((x + 3.0, -4.0), (x + 3.0, 4.0))]
    else:
        segs.append(((x + 0.02, -half), (x + 0.02, half)))
    return segs


def state(scan: LaserScan, box: tuple[float, float, float, float], rule: str = "wall_line",
          robot_width: float = 0.5):
    cal = calibration()
    params = FusionParams(state_rule=rule)
    return door_state(prepare(scan, cal), box, "door", params, robot_width)


@pytest.mark.parametrize("rule", ["paper", "wall_line"])
def test_facing_a_door_open_and_closed(rule: str) -> None:
    box = door_box(calibration(), (3.0, DOOR / 2), (3.0, -DOOR / 2))
    closed = state(ray_scan(corridor_wall(False), noise=0.005), box, rule)
    opened = state(ray_scan(corridor_wall(True), noise=0.005), box, rule)
    assert closed is not None and opened is not None
    assert closed.state == "CLOSED" and opened.state == "OPEN"
    assert closed.range_inside == pytest.approx(3.0, abs=0.05)
    assert abs(closed.range_inside - closed.range_left) < 0.4  # eq. 7–8 figures are reported
    assert opened.range_inside - opened.range_left > 0.4
    assert abs(opened.width - DOOR) <= 0.1 and abs(closed.width - DOOR) <= 0.1
    assert opened.distance == pytest.approx(3.0, abs=0.1)
    assert opened.passable and not closed.passable  # a closed door is not a passage
    assert opened.bearing_left > opened.bearing_right


def test_passable_depends_on_the_robot_width() -> None:
    box = door_box(calibration(), (3.0, DOOR / 2), (3.0, -DOOR / 2))
    scan = ray_scan(corridor_wall(True))
    assert state(scan, box, robot_width=0.5).passable
    assert not state(scan, box, robot_width=0.85).passable  # 0.85 + 2 × 0.05 margin > 0.9


def test_box_narrower_than_the_door_still_gives_the_jamb_width() -> None:
    """Paper 001's drawback: a bad box gives a bad width. The jambs come from the scan."""
    box = door_box(calibration(), (3.0, 0.25), (3.0, -0.3))
    o = state(ray_scan(corridor_wall(True)), box)
    assert o.state == "OPEN" and abs(o.width - DOOR) <= 0.1


def oblique(open_: bool) -> tuple[LaserScan, tuple[float, float, float, float]]:
    """A wall at 45° through (3, 0) with a door centred there."""
    u = np.array([1.0, 1.0]) / math.sqrt(2)
    n = np.array([1.0, -1.0]) / math.sqrt(2)  # away from the robot
    c = np.array([3.0, 0.0])
    a, b = c - u * DOOR / 2, c + u * DOOR / 2
    segs = [(tuple(c - u * 5), tuple(a)), (tuple(b), tuple(c + u * 3))]
    if open_:
        segs += [(tuple(a + n * 2.5 - u * 3), tuple(b + n * 2.5 + u * 3))]
    else:
        segs += [(tuple(a), tuple(b))]
    return ray_scan(segs, beams=1440), door_box(calibration(), tuple(b), tuple(a))


def test_oblique_wall_fools_eq8_but_not_the_wall_line() -> None:
    scan_closed, box = oblique(False)
    assert state(scan_closed, box, "paper").state == "OPEN"  # eq. 8 as written: wrong at 45°
    closed = state(scan_closed, box, "wall_line")
    assert closed.state == "CLOSED" and abs(closed.width - DOOR) <= 0.1
    scan_open, box = oblique(True)
    opened = state(scan_open, box, "wall_line")
    assert opened.state == "OPEN" and abs(opened.width - DOOR) <= 0.1


def test_box_outside_the_scan_gives_nothing() -> None:
    cal = calibration()
    scan = ray_scan([((3.0, -4.0), (3.0, 4.0))])
    assert door_state(prepare(scan, cal), (700.0, 0.0, 800.0, 100.0), "door", FusionParams(), 0.5) is None


def test_wall_gap_without_a_door_box() -> None:
    cal = calibration()
    params = FusionParams()
    gaps = wall_gaps(prepare(ray_scan(corridor_wall(True), noise=0.005), cal), params, 0.5)
    assert len(gaps) == 1
    g = gaps[0]
    assert g.kind == "gap" and g.state == "OPEN" and abs(g.width - DOOR) <= 0.1 and g.passable
    assert g.position_base[0] == pytest.approx(3.0, abs=0.1) and abs(g.position_base[1]) < 0.1
    assert wall_gaps(prepare(ray_scan(corridor_wall(False)), cal), params, 0.5) == []
    narrow = corridor_wall(True, half=0.15)  # 0.3 m: below gap_min_width
    assert wall_gaps(prepare(ray_scan(narrow), cal), params, 0.5) == []


def test_narrow_open_doorway_is_found_but_not_passable() -> None:
    """A 0.45 m doorway (the demo's door B) for a 0.5 m robot: an opening, not a passage."""
    gaps = wall_gaps(prepare(ray_scan(corridor_wall(True, half=0.225), noise=0.005), calibration()),
                     FusionParams(), 0.5)
    assert len(gaps) == 1 and not gaps[0].passable
    assert abs(gaps[0].width - 0.45) <= 0.03


@pytest.mark.parametrize("x", [1.2, 3.0])
def test_gap_width_from_the_jambs_wall_ends(x: float) -> None:
    """Near the wall the jambs' faces (0.15 m deep) are seen: they must not narrow the gap."""
    g = wall_gaps(prepare(ray_scan(corridor_wall(True, x=x), noise=0.005), calibration()),
                  FusionParams(), 0.5, in_view=False)
    assert len(g) == 1 and abs(g[0].width - DOOR) <= 0.03


def test_gap_behind_the_camera_only_all_round() -> None:
    """The 2D LiDAR sees all round: a doorway behind the robot is a gap when searched all round."""
    behind = [((-x1, y1), (-x2, y2)) for (x1, y1), (x2, y2) in corridor_wall(True)]
    beams = prepare(ray_scan(behind, noise=0.005), calibration())
    assert wall_gaps(beams, FusionParams(), 0.5) == []
    g = wall_gaps(beams, FusionParams(), 0.5, in_view=False)
    assert len(g) == 1 and g[0].position_base[0] == pytest.approx(-3.0, abs=0.1)


def framed_wall(recess: float, x: float = 1.5, half: float = DOOR / 2) -> list:
    """A wall at ``x`` with a closed leaf set ``recess`` back in its frame, jambs each side."""
    return [((x, -4.0), (x, -half)), ((x, half), (x, 4.0)), ((x, -half), (x + recess, -half)),
            ((x, half), (x + recess, half)), ((x + recess, -half), (x + recess, half))]


def test_closed_door_from_its_recessed_leaf() -> None:
    cal, params = calibration(), FusionParams()
    doors = recessed_doors(prepare(ray_scan(framed_wall(0.055), noise=0.005), cal), params)
    assert len(doors) == 1
    d = doors[0]
    assert d.kind == "door" and d.state == "CLOSED" and not d.passable
    assert abs(d.width - DOOR) <= 0.05 and d.position_base[0] == pytest.approx(1.5, abs=0.1)
    assert wall_gaps(prepare(ray_scan(framed_wall(0.055), noise=0.005), cal), params, 0.5) == []
    # a flush leaf (nothing a 2D scan can see), a plain wall, a recess too wide for a door
    assert recessed_doors(prepare(ray_scan(framed_wall(0.0), noise=0.005), cal), params) == []
    assert recessed_doors(prepare(ray_scan([((1.5, -4.0), (1.5, 4.0))], noise=0.005), cal),
                          params) == []
    assert recessed_doors(prepare(ray_scan(framed_wall(0.055, half=1.2), noise=0.005), cal),
                          params) == []


def test_recess_seen_too_obliquely_is_not_placed() -> None:
    """Far along the wall the beams land too far apart to place the jambs."""
    def along(y: float) -> list:
        return [((x0, y0 + y), (x1, y1 + y)) for (x0, y0), (x1, y1) in framed_wall(0.055)]

    cal, params = calibration(), FusionParams()
    assert len(recessed_doors(prepare(ray_scan(along(1.0), noise=0.005), cal), params,
                              in_view=False)) == 1
    assert recessed_doors(prepare(ray_scan(along(5.0), noise=0.005), cal), params, in_view=False) == []


def test_nan_and_bad_ranges_are_counted_and_ignored() -> None:
    scan = ray_scan(corridor_wall(True))
    r = scan.ranges.copy()
    r[::7] = np.nan
    r[3::11] = -1.0
    bad = scan.model_copy(update={"ranges": r})
    beams = prepare(bad, calibration())
    assert beams.invalid == int(np.isnan(r).sum() + (r < 0).sum())
    box = door_box(calibration(), (3.0, DOOR / 2), (3.0, -DOOR / 2))
    o = door_state(beams, box, "door", FusionParams(), 0.5)
    assert o is not None and o.state == "OPEN" and abs(o.width - DOOR) <= 0.1
    everything_nan = scan.model_copy(update={"ranges": np.full(len(r), np.nan, dtype=np.float32)})
    beams = prepare(everything_nan, calibration())
    assert door_state(beams, box, "door", FusionParams(), 0.5) is None
    assert wall_gaps(beams, FusionParams(), 0.5) == []


def test_no_return_beams_count_as_through() -> None:
    """An open door onto a hall beyond the range: the beams come back empty (inf)."""
    segs = [s for s in corridor_wall(True) if s[0][0] < 5.0]  # drop the far wall
    box = door_box(calibration(), (3.0, DOOR / 2), (3.0, -DOOR / 2))
    o = state(ray_scan(segs), box)
    assert o.state == "OPEN" and abs(o.width - DOOR) <= 0.1


def test_fit_line_trims_outliers() -> None:
    xy = np.column_stack([np.full(20, 2.0), np.linspace(-1, 1, 20)])
    xy[5] = (1.0, 0.0)
    line = fit_line(xy, tolerance=0.05)
    assert line is not None and line.inliers == 19
    assert abs(line.normal[0]) == pytest.approx(1.0) and line.offset == pytest.approx(2.0)


# --- a real scan: Intel Research Lab, CARMEN log (laser2d/radish_intel) --------------------------

INTEL_LINE = 677  # a corridor scan with a doorway in the right-hand wall, 2 m ahead


def brio_calibration() -> Calibration:
    """Paper 001's camera: 1920×1080 with a 90° view, level with the laser."""
    from tests.test_fusion_support import R_CAM_BASE

    t = np.eye(4)
    t[:3, :3] = R_CAM_BASE
    k = np.array([[960.0, 0, 960], [0, 960.0, 540], [0, 0, 1]])
    return Calibration(header=Header(stamp=0.0), image_width=1920, image_height=1080, K=k,
                       P=np.hstack([k, np.zeros((3, 1))]), T_cam_lidar3d=t, T_cam_lidar2d=t)


def intel_scan(data: Path, line: int) -> LaserScan:
    for rec in iter_log(data / "laser2d" / "radish_intel" / "intel.clf.bz2", ("FLASER",)):
        if isinstance(rec, CarmenLaser) and rec.line == line:
            a0, inc = beam_geometry(len(rec.ranges))
            return LaserScan(header=Header(stamp=rec.stamp), angle_min=a0, angle_increment=inc,
                             range_max=50.0, ranges=rec.ranges)
    raise AssertionError(f"no FLASER on line {line}")


def box_between(cal: Calibration, a: np.ndarray, b: np.ndarray) -> tuple[float, float, float, float]:
    """The image box of an upright doorway between two points of the laser plane."""
    pts = np.array([[*a, -0.8], [*a, 1.2], [*b, -0.8], [*b, 1.2]])
    uv, _ = project(cal.P, cal.T_cam_lidar2d, pts)
    return (float(uv[:, 0].min()), float(uv[:, 1].min()), float(uv[:, 0].max()), float(uv[:, 1].max()))


def polar(angle: float, r: float) -> np.ndarray:
    return np.array([r * math.cos(angle), r * math.sin(angle)])


def test_real_intel_scan_doorway(data: Path) -> None:
    cal = brio_calibration()
    params = FusionParams()
    beams = prepare(intel_scan(data, INTEL_LINE), cal)
    assert beams.invalid == 0
    assert np.degrees(np.ptp(beams.angle[beams.in_view])) == pytest.approx(90.0, abs=2.0)  # eq. 2
    gaps = wall_gaps(beams, params, robot_width=0.5)
    assert len(gaps) == 1
    gap = gaps[0]
    assert 0.7 <= gap.width <= 1.2  # door-sized, in a straight wall
    assert 1.5 < gap.distance < 3.0 and gap.bearing_right < 0  # ahead, on the right
    # a door box over that doorway (camera and laser share a centre: columns are bearings)
    box = box_between(cal, polar(gap.bearing_left, gap.distance), polar(gap.bearing_right, gap.distance))
    door = door_state(beams, box, "door", params, robot_width=0.5)
    assert door is not None and door.state == "OPEN"
    assert abs(door.width - gap.width) <= 0.1
    # a box of the same size over the plain wall before it: CLOSED
    wall = max(segments(beams, np.flatnonzero(beams.in_view), params.wall_tolerance, 4), key=len)
    pts = np.column_stack([beams.range[wall] * np.cos(beams.angle[wall]),
                           beams.range[wall] * np.sin(beams.angle[wall])])
    mid = len(pts) // 2
    span = np.flatnonzero(np.linalg.norm(pts - pts[mid], axis=1) <= 0.45)
    closed = door_state(beams, box_between(cal, pts[span[0]], pts[span[-1]]), "door", params, 0.5)
    assert closed is not None and closed.state == "CLOSED"
    assert closed.range_inside > 0 and abs(closed.width - np.linalg.norm(pts[span[0]] - pts[span[-1]])) < 0.1


def test_fusion_reports_doors_from_the_scan_alone() -> None:
    """No door box: a closed door (its recess) is reported, then again when it opens (a gap),
    and the width is reported again when its estimate (the track's median) moves."""
    from services.fusion.core import Fusion

    f = Fusion("r1", FusionParams(), calibration())
    reports = []
    scans = ([framed_wall(0.055)] * 4 + [corridor_wall(True, x=1.5, half=0.4)] * 4
             + [corridor_wall(True, x=1.5)] * 12)
    for k, segs in enumerate(scans):
        res = f.openings_for(ray_scan(segs, stamp=1.0 + 0.1 * k, noise=0.005), None)
        reports += [(r.label, r.state, round(r.width or 0.0, 2), r.details["passable"]) for r in res.reports]
    labels = [(label, state, passable) for label, state, _, passable in reports]
    assert labels[:2] == [("door", "CLOSED", False), ("gap", "OPEN", True)]
    assert abs(reports[0][2] - DOOR) <= 0.05 and abs(reports[1][2] - 0.8) <= 0.05
    assert len(reports) >= 3 and abs(reports[-1][2] - DOOR) <= 0.05  # the wider doorway, again


def test_a_wall_pair_line_from_sums_is_the_fit_of_the_joined_points() -> None:
    """The opening search fits each pair of wall segments from their points' sums."""
    from services.fusion.openings import _Moments, _tls

    rng = np.random.default_rng(3)
    for _ in range(20):
        yaw, off = rng.uniform(-np.pi, np.pi), rng.uniform(0.5, 15.0)
        normal = np.array([np.cos(yaw), np.sin(yaw)])
        along = np.array([-normal[1], normal[0]])
        a = off * normal + np.outer(rng.uniform(-3.0, -0.5, 30), along) + rng.normal(0, 0.01, (30, 2))
        b = off * normal + np.outer(rng.uniform(0.5, 3.0, 25), along) + rng.normal(0, 0.01, (25, 2))
        n, o = (_Moments.of(a) + _Moments.of(b)).line()
        n_ref, o_ref = _tls(np.concatenate([a, b]))
        np.testing.assert_allclose(n, n_ref, atol=1e-9)
        assert o == pytest.approx(o_ref, abs=1e-9) and o >= 0.0
        np.testing.assert_allclose(_Moments.of(a).line()[0], _tls(a)[0], atol=1e-9)
