"""Robot calibration YAML: the shipped example, equivalence with KITTI, errors naming the field."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from common.datasets.calib import CalibrationError, load_calibration
from common.geometry import matrix_rpy, project, rpy_matrix

REPO = Path(__file__).resolve().parent.parent
EXAMPLE = REPO / "deploy" / "calib" / "robot-example.yaml"


def test_shipped_example_loads_and_projects_ahead_points_to_the_centre_column() -> None:
    c = load_calibration(EXAMPLE, robot_id="r2")
    assert c.header.robot_id == "r2" and c.camera == "front" and c.robot_width == 0.45
    assert (c.image_width, c.image_height) == (640, 480) and c.D.shape == (5,)
    assert c.hfov() == pytest.approx(math.radians(62.7))
    # a point 5 m straight ahead of the camera (12 cm below the LiDAR, 5 cm in front of it)
    uv, depth = project(c.P, c.T_cam_lidar3d, np.array([[5.05, 0.0, -0.12]]))
    assert depth[0] == pytest.approx(5.0) and uv[0] == pytest.approx([319.5, 239.5])
    # the 2D LiDAR sits 30 cm below the camera: its horizon is below the image centre
    uv2, _ = project(c.P, c.T_cam_lidar2d, np.array([[5.0, 0.0, 0.0]]))
    assert uv2[0, 1] > 239.5 + 20


def test_yaml_equivalent_of_the_kitti_raw_calibration(tmp_path: Path, data: Path) -> None:
    raw = load_calibration(data / "kitti/raw/2011_09_26_drive_0001/2011_09_26")
    f = tmp_path / "kitti.yaml"
    f.write_text(yaml.safe_dump({
        "image_width": raw.image_width, "image_height": raw.image_height,
        "K": raw.K.tolist(), "P": raw.P.tolist(), "T_cam_lidar3d": raw.T_cam_lidar3d.tolist(),
        "robot_width": 1.6,
    }))
    y = load_calibration(f)
    np.testing.assert_allclose(y.P @ y.T_cam_lidar3d, raw.P @ raw.T_cam_lidar3d, atol=1e-12)
    assert y.robot_width == 1.6 and y.source == str(f)


def test_transforms_as_translation_and_angles(tmp_path: Path) -> None:
    f = tmp_path / "r.yaml"
    f.write_text(
        "image_width: 320\nimage_height: 240\nfx: 300\nfy: 300\ncx: 160\ncy: 120\n"
        "T_cam_lidar3d: {translation: [0.1, -0.2, 0.3], rpy_deg: [10, -20, 30]}\n"
    )
    c = load_calibration(f)
    assert c.K[0, 0] == 300 and c.P[1, 2] == 120 and c.P[:, 3].tolist() == [0, 0, 0]
    np.testing.assert_allclose(c.T_cam_lidar3d[:3, 3], [0.1, -0.2, 0.3])
    np.testing.assert_allclose(np.degrees(matrix_rpy(c.T_cam_lidar3d[:3, :3])), [10, -20, 30], atol=1e-9)
    np.testing.assert_allclose(c.T_cam_lidar3d[:3, :3], rpy_matrix(*np.radians([10, -20, 30])))


@pytest.mark.parametrize("body, match", [
    ("image_width: 10\n", "missing image_height"),
    ("image_width: 10\nimage_height: 10\nT_cam_lidar3d: {translation: [0, 0, 0]}\n", "missing K"),
    ("image_width: 10\nimage_height: 10\nK: [[1, 0], [0, 1]]\nT_cam_lidar3d: {}\n", r"K: shape \(2, 2\)"),
    ("image_width: 10\nimage_height: 10\nfx: 1\nfy: 1\ncx: 1\ncy: 1\n"
     "T_cam_lidar3d: [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]\n",
     "T_cam_lidar3d: not a rigid transform"),
    ("image_width: 10\nimage_height: 10\nfx: 1\nfy: 1\ncx: 1\ncy: 1\nT_cam_lidar3d: {rpy: [0, 0, 0]}\n",
     r"T_cam_lidar3d: unknown key\(s\) rpy"),
    ("image_width: -3\nimage_height: 10\nfx: 1\nfy: 1\ncx: 1\ncy: 1\nT_cam_lidar3d: {}\n",
     "image_width: Input should be greater than or equal to 1"),
    ("image_width: 10\nimage_height: 10\nfx: .nan\nfy: 1\ncx: 1\ncy: 1\nT_cam_lidar3d: {}\n",
     "fx: contains NaN"),
    ("camera_fov: 90\n", r"unknown key\(s\) camera_fov"),
    ("- just\n- a list\n", "top level must be a mapping"),
    ("image_width: [unclosed\n", "not valid YAML"),
])
def test_bad_yaml_names_the_file_and_the_field(tmp_path: Path, body: str, match: str) -> None:
    f = tmp_path / "robot.yaml"
    f.write_text(body)
    with pytest.raises(CalibrationError, match=match) as err:
        load_calibration(f)
    assert str(err.value).startswith(str(f))
