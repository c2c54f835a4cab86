"""Calibration files of every supported format → one :class:`common.messages.Calibration`:
KITTI object ``calib/NNNNNN.txt``, KITTI raw ``calib_*.txt`` and the robot YAML of ``deploy/calib/``.

Transforms follow :mod:`common.geometry` (``T_<to>_<from>``); errors name the file and field.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydantic import ValidationError

from common.datasets import DatasetError
from common.datasets.images import png_size
from common.geometry import homogeneous, rigid, rpy_matrix
from common.messages import DEFAULT_ROBOT_ID, Calibration, Header


class CalibrationError(ValueError):
    """A calibration file is missing, malformed or inconsistent; the message names it."""


def _read_key_values(path: Path) -> dict[str, np.ndarray]:
    try:
        text = path.read_text()
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot read calibration: {exc.strerror}") from exc
    out: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip() or ":" not in line:
            continue
        key, _, value = line.partition(":")
        try:
            out[key.strip()] = np.array([float(v) for v in value.split()], dtype=np.float64)
        except ValueError:
            if key.strip() == "calib_time":
                continue
            raise CalibrationError(f"{path}:{lineno}: {key.strip()} is not a list of numbers") from None
    return out


def _need(values: dict[str, np.ndarray], key: str, size: int, path: Path) -> np.ndarray:
    if key not in values:
        raise CalibrationError(f"{path}: missing {key}")
    if values[key].size != size:
        raise CalibrationError(f"{path}: {key} has {values[key].size} numbers, expected {size}")
    return values[key]


def _calibration(robot_id: str, width: int, height: int, k: np.ndarray, p: np.ndarray, source: str,
                 **fields: object) -> Calibration:
    """The one Calibration every loader returns: the camera frame at stamp 0, named by its file."""
    return Calibration(header=Header(stamp=0.0, frame_id="camera", robot_id=robot_id),
                       image_width=width, image_height=height, K=k, P=p, source=source, **fields)


# --- KITTI object ----------------------------------------------------------------------------


def load_kitti_object_calib(
    path: str | Path, image_size: tuple[int, int], robot_id: str = DEFAULT_ROBOT_ID, camera: int = 2
) -> Calibration:
    """KITTI object ``calib/NNNNNN.txt`` → Calibration of camera ``P<camera>``.

    ``T_cam_lidar3d = R0_rect · Tr_velo_to_cam``, so the camera frame is the rectified one
    and ``P2 · T_cam_lidar3d`` is KITTI's ``P2 · R0_rect · Tr_velo_to_cam``.
    ``image_size`` is (width, height) of the image the calibration belongs to.
    """
    path = Path(path)
    v = _read_key_values(path)
    p = _need(v, f"P{camera}", 12, path).reshape(3, 4)
    r0 = _need(v, "R0_rect", 9, path).reshape(3, 3)
    tr = _need(v, "Tr_velo_to_cam", 12, path).reshape(3, 4)
    t_cam_velo = homogeneous(r0) @ homogeneous(tr)
    width, height = image_size
    return _calibration(robot_id, width, height, p[:, :3].copy(), p, str(path), T_cam_lidar3d=t_cam_velo)


# --- KITTI raw calibration -------------------------------------------------------------------


def read_kitti_rigid(path: str | Path) -> np.ndarray:
    """A KITTI raw rigid-transform file (``R:`` 3×3 row-major, ``T:`` 3) as a 4×4 matrix.

    ``calib_velo_to_cam.txt`` gives ``T_cam0_velo``; ``calib_imu_to_velo.txt`` ``T_velo_imu``.
    """
    path = Path(path)
    v = _read_key_values(path)
    r = _need(v, "R", 9, path).reshape(3, 3)
    t = _need(v, "T", 3, path)
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-4):
        raise CalibrationError(f"{path}: R is not a rotation matrix")
    return rigid(r, t)


def kitti_raw_calib_dir(path: str | Path) -> Path:
    """The folder holding ``calib_cam_to_cam.txt`` for a KITTI raw date folder or a drive in it."""
    path = Path(path)
    for candidate in (path, path.parent, *(p for p in sorted(path.glob("*")) if p.is_dir())):
        if (candidate / "calib_cam_to_cam.txt").is_file():
            return candidate
    raise CalibrationError(f"{path}: no calib_cam_to_cam.txt here, above or in a date folder below")


def load_kitti_raw_calib(path: str | Path, robot_id: str = DEFAULT_ROBOT_ID, camera: int = 2) -> Calibration:
    """KITTI raw ``calib_cam_to_cam.txt`` + ``calib_velo_to_cam.txt`` → Calibration of camera
    ``camera`` (rectified: the ``*_sync`` images are).

    ``P = P_rect_0c`` and ``T_cam_lidar3d = R_rect_00 · T_cam0_velo``, so ``P · T_cam_lidar3d`` is
    the devkit's ``P_rect_0c · R_rect_00 · [R|T]_velo_to_cam``. The image size is ``S_rect_0c``.
    """
    folder = kitti_raw_calib_dir(path)
    cam_path = folder / "calib_cam_to_cam.txt"
    v = _read_key_values(cam_path)
    c = f"{camera:02d}"
    p = _need(v, f"P_rect_{c}", 12, cam_path).reshape(3, 4)
    r_rect = _need(v, "R_rect_00", 9, cam_path).reshape(3, 3)
    width, height = (int(round(x)) for x in _need(v, f"S_rect_{c}", 2, cam_path))
    t_cam0_velo = read_kitti_rigid(folder / "calib_velo_to_cam.txt")
    return _calibration(robot_id, width, height, p[:, :3].copy(), p, str(folder),
                        T_cam_lidar3d=homogeneous(r_rect) @ t_cam0_velo)


# --- robot YAML ------------------------------------------------------------------------------


def _yaml_transform(value: object, where: str) -> np.ndarray:
    """A transform given as a 4×4 (or 3×4) matrix, or ``{translation, rpy_deg | rotation}``."""
    if isinstance(value, dict):
        unknown = set(value) - {"translation", "rpy_deg", "rotation"}
        if unknown:
            raise CalibrationError(f"{where}: unknown key(s) {', '.join(sorted(unknown))}")
        if "rpy_deg" in value and "rotation" in value:
            raise CalibrationError(f"{where}: give either rpy_deg or rotation, not both")
        translation = _yaml_array(value.get("translation", [0.0, 0.0, 0.0]), (3,), f"{where}.translation")
        if "rotation" in value:
            rot = _yaml_array(value["rotation"], (3, 3), f"{where}.rotation")
            if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-4):
                raise CalibrationError(f"{where}.rotation: not a rotation matrix")
        else:
            rpy = np.radians(_yaml_array(value.get("rpy_deg", [0.0, 0.0, 0.0]), (3,), f"{where}.rpy_deg"))
            rot = rpy_matrix(*rpy)
        return rigid(rot, translation)
    m = np.asarray(value, dtype=object)
    shape = (3, 4) if m.shape == (3, 4) else (4, 4)
    t = homogeneous(_yaml_array(value, shape, where))
    if not np.allclose(t[3], [0, 0, 0, 1]) or not np.allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-4):
        raise CalibrationError(f"{where}: not a rigid transform")
    return t


def _yaml_array(value: object, shape: tuple[int, ...], where: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CalibrationError(f"{where}: expected numbers of shape {shape}") from None
    if arr.shape != shape:
        raise CalibrationError(f"{where}: shape {arr.shape}, expected {shape}")
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(f"{where}: contains NaN or infinity")
    return arr


ROBOT_YAML_KEYS = (
    "camera", "image_width", "image_height", "K", "fx", "fy", "cx", "cy", "D", "P",
    "T_cam_lidar3d", "T_cam_lidar2d", "T_base_lidar3d", "camera_hfov_deg", "robot_width",
)


def load_robot_yaml(path: str | Path, robot_id: str = DEFAULT_ROBOT_ID) -> Calibration:
    """A robot calibration YAML (see ``deploy/calib/``) → Calibration; errors name file and field.

    Intrinsics are ``K`` (3×3) or ``fx, fy, cx, cy``; ``P`` defaults to ``[K | 0]``; transforms
    are 4×4 matrices or ``{translation: [x, y, z], rpy_deg: [r, p, y]}``.
    """
    import yaml  # local: only this loader needs it

    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot read calibration: {exc.strerror}") from exc
    except yaml.YAMLError as exc:
        raise CalibrationError(f"{path}: not valid YAML: {exc}") from exc
    if not isinstance(data, dict):
        raise CalibrationError(f"{path}: top level must be a mapping")
    unknown = [k for k in data if k not in ROBOT_YAML_KEYS]
    if unknown:
        raise CalibrationError(f"{path}: unknown key(s) {', '.join(map(str, unknown))}")
    for key in ("image_width", "image_height", "T_cam_lidar3d"):
        if key not in data:
            raise CalibrationError(f"{path}: missing {key}")
    if "K" in data:
        k = _yaml_array(data["K"], (3, 3), f"{path}: K")
    elif all(n in data for n in ("fx", "fy", "cx", "cy")):
        fx, fy, cx, cy = (_yaml_array(data[n], (), f"{path}: {n}") for n in ("fx", "fy", "cx", "cy"))
        k = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    else:
        raise CalibrationError(f"{path}: missing K (or fx, fy, cx, cy)")
    p = _yaml_array(data["P"], (3, 4), f"{path}: P") if "P" in data else np.hstack([k, np.zeros((3, 1))])
    fields: dict[str, object] = {
        "T_cam_lidar3d": _yaml_transform(data["T_cam_lidar3d"], f"{path}: T_cam_lidar3d"),
    }
    for name in ("T_cam_lidar2d", "T_base_lidar3d"):
        if name in data:
            fields[name] = _yaml_transform(data[name], f"{path}: {name}")
    if "D" in data:
        d = np.asarray(data["D"], dtype=object)
        fields["D"] = _yaml_array(data["D"], (d.size,), f"{path}: D")
    if "camera_hfov_deg" in data:
        hfov = _yaml_array(data["camera_hfov_deg"], (), f"{path}: camera_hfov_deg")
        fields["camera_hfov"] = float(np.radians(hfov))
    if "robot_width" in data:
        fields["robot_width"] = data["robot_width"]
    if "camera" in data:
        fields["camera"] = data["camera"]
    try:
        return _calibration(robot_id, data["image_width"], data["image_height"], k, p, str(path), **fields)
    except ValidationError as exc:
        err = exc.errors(include_url=False)[0]
        field = ".".join(str(p) for p in err["loc"])
        raise CalibrationError(f"{path}: {field}: {err['msg']}") from None


def load_calibration(
    path: str | Path, robot_id: str = DEFAULT_ROBOT_ID, image_size: tuple[int, int] | None = None
) -> Calibration:
    """Any supported calibration: a robot YAML, a KITTI raw calibration folder (or drive), or a
    KITTI object ``calib/NNNNNN.txt`` (its image size read from ``../image_2/NNNNNN.png`` unless
    ``image_size`` is given)."""
    path = Path(path)
    if path.suffix.lower() in (".yaml", ".yml"):
        return load_robot_yaml(path, robot_id)
    if path.is_dir():
        return load_kitti_raw_calib(path, robot_id)
    if not path.is_file():
        raise CalibrationError(f"{path}: no such calibration file or folder")
    if image_size is None:
        image = path.parent.parent / "image_2" / f"{path.stem}.png"
        try:
            image_size = png_size(image)
        except DatasetError:
            raise CalibrationError(
                f"{path}: KITTI object calibration needs the image size; {image} is not readable"
            ) from None
    return load_kitti_object_calib(path, image_size, robot_id=robot_id)


