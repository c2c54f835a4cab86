"""Typed messages that travel on the sarbot key space.

Every kind is a pydantic v2 model with a ``header`` and a schema version. numpy array
fields are declared with :class:`Array`, which checks dtype and shape on validation. On the
msgpack wire an array is ``{dtype, shape, buf}`` whose raw bytes travel as a bin after the
body (see :mod:`common.codec`); in JSON it is ``{dtype, shape, data}`` with base64 data.
Large arrays never go through Python lists.
"""

from __future__ import annotations

import base64
import binascii
import math
from collections.abc import Sequence
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator
from pydantic_core import PydanticCustomError, core_schema

#: Largest array a message may carry (elements), so an absurd shape is refused before
#: anything is allocated. 64 Mi elements = 256 MiB of float32.
MAX_ARRAY_ELEMENTS = 64 * 1024 * 1024

#: The one pattern of every id that becomes a key chunk (robot, service, sensor, report).
ID_PATTERN = r"^[a-z0-9_-]+$"
#: The robot id used wherever none is configured (one robot on its own, tests, the demo).
DEFAULT_ROBOT_ID = "r1"

Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]
#: Pixel box ``(x1, y1, x2, y2)``: left, top, right, bottom.
Box2D = tuple[float, float, float, float]


#: Validation/serialization context key under which the codec passes out-of-line array buffers.
BUFFERS = "sarbot_buffers"


def _buffer(buffers: list[memoryview] | None, index: Any) -> memoryview:
    if buffers is None or not isinstance(index, int) or isinstance(index, bool):
        raise ValueError("array refers to a buffer, but the message carries none")
    if not 0 <= index < len(buffers):
        raise ValueError(f"array refers to buffer {index}, the message carries {len(buffers)}")
    return buffers[index]


class Array:
    """Pydantic annotation for a numpy array with a fixed dtype and a shape pattern.

    ``shape`` entries are ints or ``None`` for "any length". Values may be given as an
    ndarray (cast only if the dtype differs), a nested list, or the wire form
    ``{"dtype", "shape", "data"}`` whose data is decoded with ``np.frombuffer`` (no copy).
    """

    def __init__(self, dtype: str, shape: Sequence[int | None]) -> None:
        self.dtype = np.dtype(dtype)
        self.shape = tuple(shape)

    def _check_shape(self, shape: tuple[int, ...]) -> None:
        if len(shape) != len(self.shape) or any(
            want is not None and want != got for want, got in zip(self.shape, shape, strict=False)
        ):
            want_s = "×".join("N" if s is None else str(s) for s in self.shape)
            raise PydanticCustomError(
                "array_shape", "array shape {got} does not match {want}",
                {"got": "×".join(map(str, shape)) or "scalar", "want": want_s},
            )

    def _from_wire(self, value: dict[str, Any], buffers: list[memoryview] | None) -> np.ndarray:
        try:
            dtype = np.dtype(str(value["dtype"]))
            shape = tuple(int(s) for s in value["shape"])
            data = value["data"] if "data" in value else _buffer(buffers, value["buf"])
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise PydanticCustomError("array_wire", "bad array header: {e}", {"e": str(exc)}) from exc
        if dtype != self.dtype:
            raise PydanticCustomError(
                "array_dtype", "array dtype {got} is not {want}",
                {"got": str(dtype), "want": str(self.dtype)},
            )
        self._check_shape(shape)
        n = math.prod(shape)
        if any(s < 0 for s in shape) or n > MAX_ARRAY_ELEMENTS:
            raise PydanticCustomError("array_size", "array of {n} elements is too large", {"n": n})
        if isinstance(data, str):
            try:
                data = base64.b64decode(data, validate=True)
            except binascii.Error as exc:
                raise PydanticCustomError("array_data", "array data is not base64", {}) from exc
        if not isinstance(data, bytes | bytearray | memoryview):
            raise PydanticCustomError("array_data", "array data must be bytes", {})
        if len(data) != n * dtype.itemsize:
            raise PydanticCustomError(
                "array_data", "array data has {got} bytes, shape needs {want}",
                {"got": len(data), "want": n * dtype.itemsize},
            )
        return np.frombuffer(data, dtype=dtype).reshape(shape)

    def validate(self, value: Any, info: core_schema.ValidationInfo) -> np.ndarray:
        if isinstance(value, dict):
            ctx = info.context or {}
            return self._from_wire(value, ctx.get(BUFFERS))
        if isinstance(value, np.ndarray):
            arr = value if value.dtype == self.dtype else value.astype(self.dtype)
        else:
            try:
                arr = np.asarray(value, dtype=self.dtype)
            except (TypeError, ValueError) as exc:
                raise PydanticCustomError("array_type", "not an array: {e}", {"e": str(exc)}) from exc
        if arr.size > MAX_ARRAY_ELEMENTS:
            raise PydanticCustomError("array_size", "array of {n} elements is too large", {"n": arr.size})
        if arr.ndim == 1 and len(self.shape) == 2 and arr.size == 0:
            arr = arr.reshape(0, self.shape[1] or 0)
        self._check_shape(arr.shape)
        return arr

    def serialize(self, value: np.ndarray, info: core_schema.SerializationInfo) -> Any:
        head = {"dtype": value.dtype.name, "shape": list(value.shape)}
        if info.mode == "json":
            data = base64.b64encode(np.ascontiguousarray(value).tobytes()).decode("ascii")
            return {**head, "data": data}
        buffers = (info.context or {}).get(BUFFERS)
        if buffers is None:
            return value
        buffers.append(np.ascontiguousarray(value))
        return {**head, "buf": len(buffers) - 1}

    def __get_pydantic_core_schema__(self, source: Any, handler: Any) -> core_schema.CoreSchema:
        return core_schema.with_info_plain_validator_function(
            self.validate,
            serialization=core_schema.plain_serializer_function_ser_schema(
                self.serialize, info_arg=True
            ),
        )

    def __get_pydantic_json_schema__(self, schema: Any, handler: Any) -> dict[str, Any]:
        return {
            "type": "object",
            "description": (
                f"numpy array, dtype {self.dtype.name}, shape "
                f"[{', '.join('N' if s is None else str(s) for s in self.shape)}]; data is raw "
                "little-endian bytes (msgpack bin) or base64 (JSON)"
            ),
            "properties": {
                "dtype": {"const": self.dtype.name},
                "shape": {"type": "array", "items": {"type": "integer", "minimum": 0},
                          "minItems": len(self.shape), "maxItems": len(self.shape)},
                "data": {"type": "string", "contentEncoding": "base64"},
            },
            "required": ["dtype", "shape", "data"],
        }


def _identity4() -> np.ndarray:
    return np.eye(4, dtype=np.float64)


Mat3 = Annotated[np.ndarray, Array("float64", (3, 3))]
Mat34 = Annotated[np.ndarray, Array("float64", (3, 4))]
Mat4 = Annotated[np.ndarray, Array("float64", (4, 4))]

Role = Literal["victim", "obstacle", "door", "window", "stairs", "unknown"]
Source = Literal["camera", "lidar3d", "lidar2d"]


class Model(BaseModel):
    """Base of every (sub)model: arrays allowed, no NaN in plain floats, bytes as base64 in JSON."""

    model_config = ConfigDict(
        arbitrary_types_allowed=True,
        allow_inf_nan=False,
        ser_json_bytes="base64",
        val_json_bytes="base64",
        extra="forbid",
    )


class Header(Model):
    """Sensor time and origin of a message; ``stamp`` is sensor time in seconds."""

    stamp: float = Field(description="sensor time, float seconds (UNIX epoch where known)")
    frame_id: str = Field(default="base", max_length=64)
    seq: int = Field(default=0, ge=0)
    robot_id: str = Field(default=DEFAULT_ROBOT_ID, pattern=ID_PATTERN, max_length=64)


class Message(Model):
    """A top-level kind: carries ``KIND`` and ``VERSION`` on the wire."""

    KIND: ClassVar[str]
    VERSION: ClassVar[int] = 1
    header: Header

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        cls.KIND = cls.__name__
        KINDS[cls.KIND] = cls


KINDS: dict[str, type[Message]] = {}


# --- sensors -------------------------------------------------------------------------


class CompressedImage(Message):
    """A camera frame, JPEG (or PNG) compressed."""

    format: Literal["jpeg", "png"] = "jpeg"
    width: int = Field(ge=1, le=65535)
    height: int = Field(ge=1, le=65535)
    data: bytes = Field(max_length=256 * 1024 * 1024)


class PointCloud(Message):
    """3D LiDAR scan in the sensor frame: float32 N×4 (x, y, z, intensity)."""

    points: Annotated[np.ndarray, Array("float32", (None, 4))]


class LaserScan(Message):
    """2D LiDAR scan; beam i is at ``angle_min + i·angle_increment`` (rad, CCW, 0 ahead)."""

    angle_min: float
    angle_increment: float
    range_min: float = Field(default=0.0, ge=0)
    range_max: float = Field(gt=0)
    ranges: Annotated[np.ndarray, Array("float32", (None,))]

    def angles(self) -> np.ndarray:
        return (self.angle_min + self.angle_increment * np.arange(len(self.ranges))).astype(np.float64)


class Odometry(Message):
    """Pose of ``base`` in the site frame (metres, radians), with an optional geographic fix."""

    x: float
    y: float
    z: float = 0.0
    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0
    v_forward: float | None = None
    yaw_rate: float | None = None
    latitude: float | None = Field(default=None, ge=-90, le=90)
    longitude: float | None = Field(default=None, ge=-180, le=180)
    altitude: float | None = None

    def matrix(self) -> np.ndarray:
        """``T_site_base`` as a 4×4 matrix (rotation Rz(yaw)·Ry(pitch)·Rx(roll))."""
        cr, sr = math.cos(self.roll), math.sin(self.roll)
        cp, sp = math.cos(self.pitch), math.sin(self.pitch)
        cy, sy = math.cos(self.yaw), math.sin(self.yaw)
        t = np.eye(4)
        t[:3, :3] = [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
        t[:3, 3] = (self.x, self.y, self.z)
        return t


class Calibration(Message):
    """Everything that relates the robot's sensors; transforms are ``T_<to>_<from>``.

    ``camera`` is the (rectified) optical frame the image lives in: a LiDAR point projects
    with ``P @ T_cam_lidar3d @ [x, y, z, 1]``.
    """

    camera: str = Field(default="front", pattern=ID_PATTERN)
    image_width: int = Field(ge=1)
    image_height: int = Field(ge=1)
    K: Mat3
    D: Annotated[np.ndarray, Array("float64", (None,))] = Field(
        default_factory=lambda: np.zeros(0, dtype=np.float64)
    )
    P: Mat34
    T_cam_lidar3d: Mat4
    T_cam_lidar2d: Mat4 = Field(default_factory=_identity4)
    T_base_lidar3d: Mat4 = Field(default_factory=_identity4)
    camera_hfov: float | None = Field(default=None, gt=0, lt=math.pi * 2)
    robot_width: float = Field(default=0.5, gt=0)
    source: str = ""

    def hfov(self) -> float:
        """Horizontal field of view (rad): the configured one, else from the intrinsics."""
        if self.camera_hfov is not None:
            return self.camera_hfov
        fx, cx = float(self.P[0, 0]), float(self.P[0, 2])
        return math.atan2(cx, fx) + math.atan2(self.image_width - cx, fx)


# --- perception ----------------------------------------------------------------------


class ImageQuality(Model):
    """Why a camera frame can (not) be trusted."""

    brightness: float = Field(ge=0, le=1, description="mean luminance, 0..1")
    contrast: float = Field(ge=0, description="luminance standard deviation, 0..1 scale")
    haze: float = Field(ge=0, le=1, description="dark-channel prior estimate, 0..1")
    sharpness: float = Field(ge=0, description="variance of the Laplacian")
    degraded: bool = False
    reason: Literal["dark", "smoke", "blur"] | None = None


class Detection(Model):
    class_id: int = Field(ge=0)
    label: str
    role: Role
    score: float = Field(ge=0, le=1)
    box: Box2D
    origin: Literal["frame", "crop"] = Field(
        default="frame", description="found on the whole frame (tiles included) or on a LiDAR-guided crop")


class Look(Model):
    """A person-sized LiDAR cluster the person model examined on an enlarged crop."""

    box: Box2D = Field(description="the cluster's 3D box projected into the image (x1, y1, x2, y2)")
    score: float = Field(ge=0, le=1, description="the best person score of any candidate centred on it, "
                                                 "below the detection threshold too (0: none at all)")


class Detections(Message):
    """Detector output for one camera frame (header stamp = the frame's stamp)."""

    image_width: int = Field(ge=1)
    image_height: int = Field(ge=1)
    detections: list[Detection] = Field(default_factory=list, max_length=10000)
    quality: ImageQuality
    model: str = ""
    inference_ms: float = Field(default=0.0, ge=0)
    crops: list[Box2D] = Field(
        default_factory=list, max_length=256,
        description="image windows detected again around person-sized LiDAR clusters (x1, y1, x2, y2)")
    looks: list[Look] = Field(
        default_factory=list, max_length=256,
        description="the person-sized clusters those windows held whole, and how person-like each looked")


class FloorObstacle(Model):
    box: Box2D
    top: Vec2 = Field(description="uppermost characteristic point (px)")
    height_m: float | None = None
    area_px: float = Field(default=0.0, ge=0)


class FloorAssessment(Message):
    """Is the floor ahead accessible, and what stands on it (paper 000)."""

    image_width: int = Field(ge=1)
    image_height: int = Field(ge=1)
    accessible: bool
    confidence: float = Field(ge=0, le=1)
    floor_fraction: float = Field(ge=0, le=1)
    shape: str = Field(default="", description="e.g. triangle, blocked, none")
    polygon: Annotated[np.ndarray, Array("float32", (None, 2))] = Field(
        default_factory=lambda: np.zeros((0, 2), dtype=np.float32)
    )
    obstacles: list[FloorObstacle] = Field(default_factory=list, max_length=10000)
    source: Literal["image", "lidar", "image+lidar"] = "image"
    reason: str = ""


class Plane(Model):
    """``normal · p + d = 0`` in the header's frame; normal is unit length."""

    normal: Vec3
    d: float
    inliers: int = Field(default=0, ge=0)


class Cluster(Model):
    id: int = Field(ge=0)
    n_points: int = Field(ge=0)
    centroid: Vec3
    center: Vec3 = Field(description="estimated centre of the object's box")
    aabb_min: Vec3
    aabb_max: Vec3
    obb_center: Vec3
    obb_size: Vec3 = Field(description="length, width, height of the oriented box")
    obb_yaw: float
    height: float = Field(ge=0)
    closest_point: Vec3 = Field(description="point of the cluster closest to its centroid")
    range: float = Field(ge=0, description="distance from the sensor to closest_point")
    height_profile: tuple[float, ...] = Field(
        default=(), max_length=64,
        description="highest return above the ground in equal slices along the oriented box's length "
                    "(ordered in the obb_yaw direction); 0 where a slice has none; empty if not computed",
    )
    occluded_below: bool = Field(
        default=False,
        description="something nearer hides its lower part (a person behind a car): "
                    "its bottom is no overhang",
    )


HazardKind = Literal["low_clearance", "collapsed_ceiling", "hole", "steep_slope"]


class Hazard(Model):
    kind: HazardKind
    position: Vec3 = Field(description="in the header's frame")
    extent: float = Field(default=0.0, ge=0)
    clearance_m: float | None = None
    severity: float = Field(default=1.0, ge=0, le=1)
    description: str = ""


class Clusters(Message):
    """Objects above the ground in one 3D scan, with the planes and hazards found."""

    ground: Plane | None = None
    ceiling: Plane | None = None
    clusters: list[Cluster] = Field(default_factory=list, max_length=100000)
    hazards: list[Hazard] = Field(default_factory=list, max_length=10000)
    hazards_known: bool = True
    n_input_points: int = Field(default=0, ge=0)
    stage_ms: dict[str, float] = Field(default_factory=dict)


class TraversabilityGrid(Message):
    """Occupancy grid around the robot; cell (row, col) covers
    ``x = origin_x + col·resolution``, ``y = origin_y + row·resolution``."""

    UNKNOWN: ClassVar[int] = 0
    FREE: ClassVar[int] = 1
    OCCUPIED: ClassVar[int] = 2

    resolution: float = Field(gt=0)
    origin_x: float
    origin_y: float
    safety_radius: float = Field(default=0.0, ge=0)
    cells: Annotated[np.ndarray, Array("uint8", (None, None))]


# --- fusion --------------------------------------------------------------------------


class FusedObject(Model):
    track_id: int = Field(ge=0)
    label: str
    role: Role
    sources: list[Source]
    confidence: float = Field(ge=0, le=1)
    position_base: Vec3
    position_site: Vec3
    distance: float = Field(ge=0)
    box_center: Vec3
    box_size: Vec3
    box_yaw: float = 0.0
    image_box: Box2D | None = None
    possible_victim: bool = False
    victim_confidence: float = Field(default=0.0, ge=0, le=1)


class FusedObjects(Message):
    objects: list[FusedObject] = Field(default_factory=list, max_length=100000)
    camera_used: bool = True
    camera_state: str = "ok"


class Opening(Model):
    kind: Literal["door", "window", "gap"]
    state: Literal["OPEN", "CLOSED"]
    distance: float = Field(ge=0)
    width: float = Field(ge=0)
    passable: bool
    bearing_left: float = Field(description="rad, lidar2d frame")
    bearing_right: float
    range_inside: float
    range_left: float
    range_right: float
    position_base: Vec3
    position_site: Vec3
    confidence: float = Field(default=1.0, ge=0, le=1)
    track_id: int | None = None
    image_box: Box2D | None = None


class Openings(Message):
    openings: list[Opening] = Field(default_factory=list, max_length=10000)


ReportKind = Literal["victim", "obstacle", "inaccessible", "opening", "hazard"]
REPORT_KINDS: tuple[str, ...] = ("victim", "obstacle", "inaccessible", "opening", "hazard")
VictimState = Literal["candidate", "confirmed", "withdrawn"]
VICTIM_STATES: tuple[str, ...] = ("candidate", "confirmed", "withdrawn")
#: Largest victim picture fusion sends (a crop around the person, not a frame).
MAX_VICTIM_IMAGE = 30 * 1024


class VictimEvidence(Model):
    """What a victim report rests on, so a commander can judge it before sending rescuers."""

    sources: list[Source] = Field(default_factory=list, description="sensors that saw it as a person")
    sightings: int = Field(default=0, ge=0, description="scans that saw the track")
    person_sightings: int = Field(default=0, ge=0, description="scans that saw it as a person")
    camera_agreements: int = Field(
        default=0, ge=0, description="scans where a person box and a LiDAR cluster agreed")
    contradictions: int = Field(
        default=0, ge=0,
        description="scans that saw something else there, or a clear camera view without a person")
    viewpoints: int = Field(default=0, ge=0, description="distinct robot positions it was seen from")
    shape: str = Field(default="", description="the LiDAR shape class last seen (person, person_lying)")
    detector_label: str | None = None
    detector_score: float | None = Field(default=None, ge=0, le=1)
    nearest_m: float | None = Field(default=None, ge=0, description="closest distance it was seen from")
    image_score: float = Field(default=0.0, ge=0, description="how good the picture is (bigger is better)")


class Report(Message):
    """A fact for the control center; ``report_id`` makes delivery idempotent."""

    report_id: str = Field(pattern=r"^[A-Za-z0-9_.:-]{8,128}$")
    kind: ReportKind
    label: str = ""
    confidence: float = Field(default=1.0, ge=0, le=1)
    position_site: Vec3 | None = None
    latitude: float | None = Field(default=None, ge=-90, le=90)
    longitude: float | None = Field(default=None, ge=-180, le=180)
    track_id: int | None = None
    state: str | None = None
    width: float | None = None
    description: str = Field(default="", max_length=4096)
    image: bytes | None = Field(default=None, max_length=16 * 1024 * 1024)
    details: dict[str, float | int | str | bool] = Field(default_factory=dict)
    evidence: VictimEvidence | None = Field(default=None, description="victims: what the report rests on")

    @model_validator(mode="after")
    def _victim_state(self) -> Report:
        """A victim's state is one the center knows how to merge."""
        if self.kind == "victim" and self.state is not None and self.state not in VICTIM_STATES:
            raise ValueError(f"a victim's state is one of {', '.join(VICTIM_STATES)}, "
                             f"not {self.state!r}")
        return self


class IngestAck(Message):
    """The center's reply to an ingest query, sent only after the report is committed."""

    report_id: str
    stored: bool
    duplicate: bool = False


class StoreChanged(Message):
    """What the center answers changed: sent after each commit of its store (the store's
    ``generation`` counts commits) and when a robot's path grew, so a screen re-reads at once
    instead of polling."""

    generation: int = Field(ge=0)
    reports: int = Field(default=0, ge=0, description="new reports stored by this commit")
    kinds: list[ReportKind] = Field(default_factory=list, description="their report kinds")
    robots: list[str] = Field(default_factory=list, description="robots they came from, or "
                              "whose online state changed")
    incidents: list[str] = Field(default_factory=list, description="robot_online / robot_offline")
    moved: list[str] = Field(default_factory=list, description="robots whose path grew "
                             "(sar/center/tracks)")


# --- runtime -------------------------------------------------------------------------


class SubscriptionStats(Model):
    key: str
    kind: str
    policy: Literal["latest", "all"]
    received: int = 0
    dropped: int = 0
    decode_errors: int = 0
    handled: int = 0
    handler_errors: int = 0
    handler_p50_ms: float = 0.0
    handler_p99_ms: float = 0.0
    last_error: str | None = None


class PublicationStats(Model):
    key: str
    kind: str
    published: int = 0
    bytes: int = 0


class ServiceStats(Message):
    """Health of one running service, answered on ``sar/<robot>/stats/<service>``."""

    service: str = Field(pattern=ID_PATTERN, max_length=64)
    pid: int
    uptime_s: float = Field(ge=0)
    subscriptions: list[SubscriptionStats] = Field(default_factory=list)
    publications: list[PublicationStats] = Field(default_factory=list)
    queries_served: int = 0
    query_errors: int = 0
    last_error: str | None = None
    extra: dict[str, float] = Field(default_factory=dict)


def kind_schema(cls: type[Message]) -> dict[str, Any]:
    """The JSON Schema of a kind, tagged with its wire kind and version (``sarbot schema``, and
    the schema a recording stores beside each channel)."""
    s = cls.model_json_schema()
    s["x-sarbot-kind"] = cls.KIND
    s["x-sarbot-version"] = cls.VERSION
    return s
