"""The whole stage on bad input: empty, NaN/inf, one point, 5 M points, no ground, bad shape."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from common.codec import decode, encode
from common.messages import Clusters, Header, TraversabilityGrid
from services.lidar.params import LidarParams
from services.lidar.pipeline import LidarResult, process, to_messages
from tests.lidar_scenes import Box, Scene, scan

SCENE = Scene(floor_z=-0.5, boxes=[Box((6.0, -1.0, -0.5), (7.0, 0.0, 0.8)),
                                   Box((9.0, 2.0, -0.5), (13.0, 3.8, 1.0))])


def _messages_round_trip(result: LidarResult) -> tuple[Clusters, TraversabilityGrid]:
    clusters, grid = to_messages(result, Header(stamp=12.5, seq=3), LidarParams())
    back = decode(encode(clusters), Clusters)
    grid_back = decode(encode(grid), TraversabilityGrid)
    assert isinstance(back, Clusters) and isinstance(grid_back, TraversabilityGrid)
    assert back.hazards_known == result.hazards_known
    assert len(back.clusters) == len(result.clusters)
    assert (grid_back.cells == result.grid).all()
    return back, grid_back


def _assert_empty(result: LidarResult, why: str) -> None:
    assert result.clusters == [] and result.hazards == []
    assert result.hazards_known is False
    assert why in result.note
    assert (result.grid == TraversabilityGrid.UNKNOWN).all()
    _messages_round_trip(result)


def test_a_scene_gives_clusters_planes_and_messages() -> None:
    r = process(scan(SCENE))
    assert r.ground is not None and r.hazards_known and r.note == ""
    assert len(r.clusters) == 2
    assert set(r.stage_ms) == {"prep", "normals", "planes", "cluster", "boxes", "grid", "hazards"}
    msg, grid = _messages_round_trip(r)
    assert msg.ground is not None and msg.ground.d == pytest.approx(0.5, abs=0.02)
    assert msg.n_input_points == len(scan(SCENE))
    assert grid.resolution == LidarParams().grid_resolution


def test_empty_cloud() -> None:
    _assert_empty(process(np.zeros((0, 4), dtype=np.float32)), "fewer than 3")


def test_one_point() -> None:
    _assert_empty(process(np.array([[5.0, 0.0, -0.5, 1.0]], dtype=np.float32)), "fewer than 3")


def test_nan_and_inf_points_are_ignored() -> None:
    clean = scan(SCENE)
    bad = np.array([[np.nan, 0, 0, 1], [np.inf, 1, 1, 1], [3, -np.inf, 0, 1], [2, 1, np.nan, 0]],
                   dtype=np.float32)
    dirty = np.concatenate([bad, clean[:5000], bad, clean[5000:], bad])
    a, b = process(clean), process(dirty)
    assert b.n_input == len(dirty) and b.n_used == a.n_used
    assert [c.center for c in b.clusters] == [c.center for c in a.clusters]
    _messages_round_trip(b)


def test_only_nan_points() -> None:
    _assert_empty(process(np.full((1000, 4), np.nan, dtype=np.float32)), "fewer than 3")


def test_five_million_points_are_capped() -> None:
    base = scan(SCENE)
    rng = np.random.default_rng(0)
    reps = 5_000_000 // len(base) + 1
    big = (np.tile(base, (reps, 1)) + rng.normal(0, 0.01, (reps * len(base), 4))).astype(np.float32)
    p = LidarParams()
    r = process(big, p)
    assert r.n_input >= 5_000_000
    assert r.n_used == p.max_points < r.n_roi
    assert r.hazards_known and len(r.clusters) >= 2


def test_no_ground() -> None:
    wall = Scene(floor_z=None, boxes=[Box((5.0, -6.0, -2.0), (5.3, 6.0, 2.0))])
    _assert_empty(process(scan(wall)), "no ground")


def test_xyz_only_and_integer_input_are_accepted() -> None:
    pts = scan(SCENE)[:, :3]
    assert len(process(pts.astype(np.float64)).clusters) == 2
    coarse = process(np.round(pts).astype(np.int32))
    assert coarse.n_input == len(pts) and coarse.n_used > 0


@pytest.mark.parametrize("bad", [np.zeros((10, 2)), np.zeros(12), np.array([["a", "b", "c"]])])
def test_wrong_shapes_are_refused_with_a_reason(bad: np.ndarray) -> None:
    with pytest.raises(ValueError, match="N×3 or N×4|numeric"):
        process(bad)


def test_settings_are_validated() -> None:
    with pytest.raises(ValueError, match="roi_x_min"):
        LidarParams(roi_x_min=50.0)
    with pytest.raises(ValueError, match="recluster_eps"):
        LidarParams(recluster_eps=[1.2])


@settings(max_examples=40, deadline=None)
@given(
    arrays(np.float32, st.tuples(st.integers(0, 400), st.just(4)),
           elements=st.one_of(st.floats(-50, 50, width=32), st.sampled_from([np.nan, np.inf,
                                                                              -np.inf, 0.0])))
)
def test_any_cloud_gives_a_valid_result(points: np.ndarray) -> None:
    result = process(points)
    assert result.n_input == len(points)
    if not result.hazards_known:
        assert result.clusters == [] and result.note
    _messages_round_trip(result)


def test_repeated_points_and_a_flat_line_are_harmless() -> None:
    same = np.tile(np.array([[4.0, 0.0, -0.5, 1.0]], dtype=np.float32), (5000, 1))
    _assert_empty(process(same), "no ground")
    line = np.column_stack([np.linspace(1, 30, 3000), np.zeros((3000, 2)), np.ones(3000)])
    _assert_empty(process(line.astype(np.float32)), "no ground")


def test_trace_says_what_became_of_every_point() -> None:
    from services.lidar.pipeline import FATES

    cloud = scan(SCENE)
    far = np.array([[500.0, 0.0, 0.0, 1.0]])[:, : scan(SCENE).shape[1]]  # outside any region
    cloud = np.vstack([cloud, far])
    traced = process(cloud, trace=True)
    assert process(cloud).fate is None  # the service does not pay for it
    fate = traced.fate
    assert fate is not None and len(fate) == len(cloud)
    assert FATES[fate[-1]] == "outside the region"
    xyz = cloud[:, :3]
    in_box = (xyz[:, 0] > 5.95) & (xyz[:, 0] < 7.05) & (xyz[:, 1] > -1.05) & (xyz[:, 1] < 0.05) \
        & (xyz[:, 2] > -0.2)  # the returns on the first box, above the floor
    floor = (np.abs(xyz[:, 2] + 0.5) < 0.02) & (xyz[:, 0] > 3.0) & (xyz[:, 0] < 5.0) \
        & (np.abs(xyz[:, 1]) < 3.0)  # open floor ahead
    assert in_box.sum() > 20 and floor.sum() > 100
    assert np.mean([FATES[k] == "clustered" for k in fate[in_box]]) > 0.9
    assert np.mean([FATES[k] == "ground" for k in fate[floor]]) > 0.9
    assert traced.clusters == process(cloud).clusters  # tracing changes no result
