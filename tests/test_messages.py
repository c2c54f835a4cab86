"""Message models: array validation, JSON schemas, finite floats."""

from __future__ import annotations

import json

import numpy as np
import pytest
from pydantic import ValidationError

from common.codec import decode, encode
from common.messages import (
    KINDS,
    Calibration,
    Cluster,
    Clusters,
    Header,
    LaserScan,
    Odometry,
    PointCloud,
    TraversabilityGrid,
)


def test_every_kind_has_a_header_a_version_and_a_json_schema() -> None:
    assert len(KINDS) >= 13
    for name, cls in KINDS.items():
        assert "header" in cls.model_fields, name
        assert cls.VERSION >= 1
        schema = cls.model_json_schema()
        json.dumps(schema)
        assert "header" in schema["required"]


def test_point_cloud_dtype_and_shape_are_checked() -> None:
    h = Header(stamp=0.0)
    PointCloud(header=h, points=np.zeros((3, 4), np.float32))
    assert PointCloud(header=h, points=np.zeros((3, 4), np.float64)).points.dtype == np.float32
    assert PointCloud(header=h, points=[]).points.shape == (0, 4)
    with pytest.raises(ValidationError, match="shape"):
        PointCloud(header=h, points=np.zeros((3, 3), np.float32))
    with pytest.raises(ValidationError, match="shape"):
        TraversabilityGrid(header=h, resolution=0.1, origin_x=0, origin_y=0,
                           cells=np.zeros(4, np.uint8))


def test_floats_must_be_finite_and_header_ids_valid() -> None:
    with pytest.raises(ValidationError):
        Header(stamp=float("nan"))
    with pytest.raises(ValidationError):
        Header(stamp=1.0, robot_id="Robot 1")
    with pytest.raises(ValidationError):
        LaserScan(header=Header(stamp=1.0), angle_min=0, angle_increment=0.01, range_max=-1,
                  ranges=np.zeros(3, np.float32))


def test_json_form_round_trips_arrays_as_base64() -> None:
    scan = LaserScan(header=Header(stamp=1.0), angle_min=-1.0, angle_increment=0.5,
                     range_max=10.0, ranges=np.array([1.0, np.nan, 3.0], np.float32))
    back = LaserScan.model_validate_json(scan.model_dump_json())
    np.testing.assert_array_equal(back.ranges, scan.ranges)
    np.testing.assert_allclose(scan.angles(), [-1.0, -0.5, 0.0])


def test_odometry_matrix_is_a_rigid_transform() -> None:
    t = Odometry(header=Header(stamp=0), x=1, y=2, z=0.5, roll=0.1, pitch=-0.2, yaw=1.0).matrix()
    np.testing.assert_allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(t[:3, 3], [1, 2, 0.5])
    np.testing.assert_allclose(np.linalg.det(t[:3, :3]), 1.0)


def test_calibration_hfov_from_intrinsics() -> None:
    k = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    cal = Calibration(header=Header(stamp=0), image_width=640, image_height=480, K=k,
                      P=np.hstack([k, np.zeros((3, 1))]), T_cam_lidar3d=np.eye(4))
    assert cal.hfov() == pytest.approx(2 * np.arctan(320 / 500))


def test_cluster_height_profile_is_additive() -> None:
    fields = {"id": 0, "n_points": 12, "centroid": (4.0, 0.0, -0.3), "center": (4.0, 0.0, -0.3),
              "aabb_min": (3.1, -0.2, -0.5), "aabb_max": (4.9, 0.2, 0.0), "obb_center": (4.0, 0.0, -0.25),
              "obb_size": (1.8, 0.4, 0.5), "obb_yaw": 0.0, "height": 0.5, "closest_point": (3.1, 0.0, -0.3),
              "range": 3.1}
    old = Cluster.model_validate_json(json.dumps(fields))  # a payload from before the profile
    assert old.height_profile == ()
    new = Cluster(**fields, height_profile=(0.5, 0.48, 0.0, 0.5))
    back = decode(encode(Clusters(header=Header(stamp=1.0), clusters=[new])), Clusters).clusters[0]
    assert back.height_profile == (0.5, 0.48, 0.0, 0.5)
    with pytest.raises(ValidationError):
        Cluster(**fields, height_profile=(float("nan"),))
