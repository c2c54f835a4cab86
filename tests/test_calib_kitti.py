"""KITTI object and raw calibration on the real frames: LiDAR points inside each labelled 3D box
project inside that object's labelled 2D box; Argoverse-in-KITTI-format agrees as well."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.datasets.calib import CalibrationError, load_calibration, load_kitti_raw_calib
from common.datasets.kitti import KittiLabel, iter_object_frames
from common.geometry import project, rigid, rpy_matrix, transform
from common.messages import Calibration

RAW_DATE = "kitti/raw/2011_09_26_drive_0001/2011_09_26"
#: object frames recorded on 2011-09-26 (their calib files equal that day's raw calibration)
SAME_DAY = ("000001", "000002", "000003", "000004", "000008", "000009")


def in_box(label: KittiLabel, cam: np.ndarray) -> np.ndarray:
    """Mask of rectified-camera points inside the label's 3D box."""
    h, w, l = label.dimensions
    centre = label.center_cam()
    near = np.flatnonzero(((cam - centre) ** 2).sum(axis=1) <= (h * h + w * w + l * l) / 4 + 1e-6)
    c, s = np.cos(label.rotation_y), np.sin(label.rotation_y)
    r = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    local = (cam[near] - np.array(label.location)) @ r  # rows are r.T @ (p - location)
    inside = (np.abs(local[:, 0]) <= l / 2) & (local[:, 1] <= 0) & (local[:, 1] >= -h) & \
        (np.abs(local[:, 2]) <= w / 2)
    mask = np.zeros(len(cam), dtype=bool)
    mask[near[inside]] = True
    return mask


def box_fractions(frame_root: Path, calib_of: dict[str, Calibration] | None = None,
                  names: tuple[str, ...] | None = None) -> list[float]:
    """Per labelled object: the share of its in-box points, visible in the image, that fall in its
    2D box (2 px margin). In-box membership uses the frame's own calibration; the projection
    uses ``calib_of[name]`` when given (to test another loader or a perturbed calibration)."""
    out = []
    for f in iter_object_frames(frame_root):
        if names is not None and f.name not in names:
            continue
        own = f.calibration()
        calib = (calib_of or {}).get(f.name, own)
        pts = f.points()[:, :3]
        cam = transform(own.T_cam_lidar3d, pts)
        for label in f.labels():
            if label.type == "DontCare":
                continue
            uv, depth = project(calib.P, calib.T_cam_lidar3d, pts[in_box(label, cam)])
            visible = (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < calib.image_width) & \
                (uv[:, 1] >= 0) & (uv[:, 1] < calib.image_height)
            if visible.sum() < 5:
                continue
            x1, y1, x2, y2 = label.bbox
            inside = (uv[:, 0] >= x1 - 2) & (uv[:, 0] <= x2 + 2) & (uv[:, 1] >= y1 - 2) & (uv[:, 1] <= y2 + 2)
            out.append(float(inside[visible].mean()))
    return out


def test_object_calibration_projects_box_points_into_their_2d_boxes(data: Path) -> None:
    fractions = box_fractions(data / "kitti/object")
    assert len(fractions) >= 18
    assert min(fractions) >= 0.98, fractions


def test_a_calibration_off_by_two_degrees_fails_the_same_check(data: Path) -> None:
    """The check above can fail: yaw the LiDAR 2° and objects leave their boxes."""
    off = {}
    for f in iter_object_frames(data / "kitti/object"):
        c = f.calibration()
        yawed = c.T_cam_lidar3d @ rigid(rpy_matrix(0, 0, np.radians(2)), [0, 0, 0])
        off[f.name] = c.model_copy(update={"T_cam_lidar3d": yawed})
    assert min(box_fractions(data / "kitti/object", off)) < 0.8


def test_raw_calibration_equals_the_same_days_object_calibration(data: Path) -> None:
    raw = load_kitti_raw_calib(data / RAW_DATE)
    assert (raw.image_width, raw.image_height) == (1242, 375)
    for name in SAME_DAY:
        obj = load_calibration(data / f"kitti/object/calib/{name}.txt")
        np.testing.assert_allclose(raw.P, obj.P, atol=1e-9)
        np.testing.assert_allclose(raw.T_cam_lidar3d, obj.T_cam_lidar3d, atol=1e-9)


def test_raw_calibration_projects_box_points_into_their_2d_boxes(data: Path) -> None:
    raw = load_kitti_raw_calib(data / RAW_DATE)
    fractions = box_fractions(data / "kitti/object", dict.fromkeys(SAME_DAY, raw), SAME_DAY)
    assert len(fractions) >= 14 and min(fractions) >= 0.98


def _numbers(path: Path, key: str) -> np.ndarray:
    line = next(ln for ln in path.read_text().splitlines() if ln.startswith(f"{key}:"))
    return np.array(line.split(":", 1)[1].split(), dtype=float)


def test_raw_calibration_is_the_devkit_composition(data: Path) -> None:
    """``P_rect_02 · R_rect_00 · [R|T]_velo_to_cam``, read here straight from the text files."""
    raw = load_calibration(data / RAW_DATE / "2011_09_26_drive_0001_sync", robot_id="r7")
    assert raw.header.robot_id == "r7" and raw.source.endswith("2011_09_26")
    cam, velo = data / RAW_DATE / "calib_cam_to_cam.txt", data / RAW_DATE / "calib_velo_to_cam.txt"
    r_rect = np.eye(4)
    r_rect[:3, :3] = _numbers(cam, "R_rect_00").reshape(3, 3)
    rt = np.eye(4)
    rt[:3, :3], rt[:3, 3] = _numbers(velo, "R").reshape(3, 3), _numbers(velo, "T")
    expected = _numbers(cam, "P_rect_02").reshape(3, 4) @ r_rect @ rt
    np.testing.assert_allclose(raw.P @ raw.T_cam_lidar3d, expected, atol=1e-9)
    assert 0.9 < raw.hfov() < 1.6


def test_argoverse_in_kitti_format(data: Path) -> None:
    root = data / "kitti_format_other/argoverse_swdev1202"
    frames = list(iter_object_frames(root))
    assert [f.name for f in frames] == ["000000", "000001", "000002"]
    for f in frames:
        calib = f.calibration()
        assert (calib.image_width, calib.image_height) == (616, 514)
        pts = f.points()
        assert 80_000 < len(pts) < 95_000 and np.all(pts[:, 3] == 1.0)
        labels = f.labels()
        assert {lb.type for lb in labels} >= {"PEDESTRIAN", "Car"}
    for f in frames[:1]:  # box by box on one sweep (the three are 0.1 s apart)
        calib, pts, labels = f.calibration(), f.points(), f.labels()
        cam = transform(calib.T_cam_lidar3d, pts[:, :3])
        counts = [int(in_box(lb, cam).sum()) for lb in labels]
        assert sum(c > 0 for c in counts) >= 0.9 * len(labels)  # the LiDAR→camera transform is right
        shares = []
        for lb, n in zip(labels, counts, strict=True):
            centre_uv, centre_depth = project(calib.P, np.eye(4), lb.center_cam()[None])
            centre_in = 0 <= centre_uv[0, 0] < 616 and 0 <= centre_uv[0, 1] < 514
            if n < 5 or centre_depth[0] <= 0 or not centre_in:
                continue
            uv, depth = project(calib.P, calib.T_cam_lidar3d, pts[in_box(lb, cam), :3])
            shares.append(float(((depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < 616) & (uv[:, 1] >= 0)
                                 & (uv[:, 1] < 514)).mean()))
        assert len(shares) >= 15 and min(shares) >= 0.85 and np.mean(shares) >= 0.97
    # the converted 2D boxes are approximate (some are degenerate, left = right = 0), yet most
    # objects' points land inside theirs
    fractions = box_fractions(root)
    assert len(fractions) >= 60 and np.median(fractions) == 1.0 and np.mean(fractions) >= 0.95


def test_object_calibration_needs_its_image_size(tmp_path: Path, data: Path) -> None:
    calib = tmp_path / "calib" / "000001.txt"
    calib.parent.mkdir()
    calib.write_text((data / "kitti/object/calib/000001.txt").read_text())
    with pytest.raises(CalibrationError, match="needs the image size"):
        load_calibration(calib)
    assert load_calibration(calib, image_size=(1242, 375)).image_width == 1242


@pytest.mark.parametrize("text, match", [
    ("P2: 1 2 3\n", "P2 has 3 numbers, expected 12"),
    ("P2: 1 2 3 4 5 6 7 8 9 10 11 x\n", r":1: P2 is not a list of numbers"),
])
def test_bad_object_calibration_names_the_file(tmp_path: Path, text: str, match: str) -> None:
    f = tmp_path / "000001.txt"
    f.write_text(text)
    with pytest.raises(CalibrationError, match=match):
        load_calibration(f, image_size=(10, 10))


def test_missing_raw_calibration_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(CalibrationError, match="no calib_cam_to_cam.txt"):
        load_calibration(tmp_path)
    with pytest.raises(CalibrationError, match="no such calibration"):
        load_calibration(tmp_path / "nope.txt")
