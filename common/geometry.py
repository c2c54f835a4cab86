"""Frames, rigid transforms, camera projection and calibration files.

Transforms are 4×4 matrices named ``T_<to>_<from>`` so that ``p_to = T_to_from @ p_from``
(DESIGN §9). Calibration files of every supported format load into one
:class:`common.messages.Calibration`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt
from pydantic import ValidationError

from common.messages import Calibration, Header


class CalibrationError(ValueError):
    """A calibration file is missing, malformed or inconsistent; the message names it."""


def homogeneous(m: np.ndarray) -> np.ndarray:
    """A 3×4 (or 3×3 rotation) matrix as a 4×4 transform."""
    t = np.eye(4)
    t[: m.shape[0], : m.shape[1]] = m
    return t


def invert(t: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4×4 transform without a general matrix inverse."""
    r, p = t[:3, :3], t[:3, 3]
    out = np.eye(4)
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ p
    return out


def transform(t: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Apply a 4×4 transform to N×3 points (float64 result)."""
    xyz = np.asarray(xyz, dtype=np.float64)
    return xyz @ t[:3, :3].T + t[:3, 3]


def project(p: np.ndarray, t_cam_from: np.ndarray, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project N×3 points through ``P @ T_cam_from``; returns (N×2 pixels, N depths).

    Points with depth ≤ 0 are behind the camera: their pixels are meaningless and the
    caller must mask them with ``depth > 0``.
    """
    cam = transform(t_cam_from, xyz)
    uvw = cam @ p[:, :3].T + p[:, 3]
    depth = uvw[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[:, :2] / depth[:, None]
    return uv, cam[:, 2]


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


def load_kitti_object_calib(
    path: str | Path, image_size: tuple[int, int], robot_id: str = "r1", camera: int = 2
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
    return Calibration(
        header=Header(stamp=0.0, frame_id="camera", robot_id=robot_id),
        image_width=width,
        image_height=height,
        K=p[:, :3].copy(),
        P=p,
        T_cam_lidar3d=t_cam_velo,
        source=str(path),
    )


# --- rotations -------------------------------------------------------------------------------


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """``Rz(yaw) · Ry(pitch) · Rx(roll)`` (radians), the convention of ``Odometry.matrix``."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    return rz @ ry @ rx


def matrix_rpy(r: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) of a rotation, the inverse of :func:`rpy_matrix`."""
    pitch = float(np.arcsin(np.clip(-r[2, 0], -1.0, 1.0)))
    roll = float(np.arctan2(r[2, 1], r[2, 2]))
    yaw = float(np.arctan2(r[1, 0], r[0, 0]))
    return roll, pitch, yaw


def rigid(rotation: np.ndarray, translation: npt.ArrayLike) -> np.ndarray:
    """A 4×4 transform from a 3×3 rotation and a translation."""
    t = np.eye(4)
    t[:3, :3] = rotation
    t[:3, 3] = np.asarray(translation, dtype=np.float64).reshape(3)
    return t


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


def load_kitti_raw_calib(path: str | Path, robot_id: str = "r1", camera: int = 2) -> Calibration:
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
    return Calibration(
        header=Header(stamp=0.0, frame_id="camera", robot_id=robot_id),
        image_width=width,
        image_height=height,
        K=p[:, :3].copy(),
        P=p,
        T_cam_lidar3d=homogeneous(r_rect) @ t_cam0_velo,
        source=str(folder),
    )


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


def load_robot_yaml(path: str | Path, robot_id: str = "r1") -> Calibration:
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
        return Calibration(
            header=Header(stamp=0.0, frame_id="camera", robot_id=robot_id),
            image_width=data["image_width"], image_height=data["image_height"], K=k, P=p,
            source=str(path), **fields,
        )
    except ValidationError as exc:
        err = exc.errors(include_url=False)[0]
        field = ".".join(str(p) for p in err["loc"])
        raise CalibrationError(f"{path}: {field}: {err['msg']}") from None


def load_calibration(
    path: str | Path, robot_id: str = "r1", image_size: tuple[int, int] | None = None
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
        from common.datasets.kitti import DatasetError, png_size  # local: kitti imports this module

        image = path.parent.parent / "image_2" / f"{path.stem}.png"
        try:
            image_size = png_size(image)
        except DatasetError:
            raise CalibrationError(
                f"{path}: KITTI object calibration needs the image size; {image} is not readable"
            ) from None
    return load_kitti_object_calib(path, image_size, robot_id=robot_id)


def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """N×M intersection over union of pixel boxes ``(x1, y1, x2, y2)``; 0 where the union is empty."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), axis=2)
    area_a = np.prod(np.clip(a[:, 2:] - a[:, :2], 0, None), axis=1)
    area_b = np.prod(np.clip(b[:, 2:] - b[:, :2], 0, None), axis=1)
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)
