"""CARMEN log files (``.clf``/``.log``, plain, gzip or bzip2): FLASER scans, ODOM and PARAM.

One message per line (``# ...`` are comments)::

    FLASER n r1..rn x y theta odom_x odom_y odom_theta ipc_timestamp hostname logger_timestamp
    ODOM x y theta tv rv accel ipc_timestamp hostname logger_timestamp
    PARAM name value ...

``x y theta`` of FLASER is the laser's pose, ``odom_*`` the robot's. The beam geometry is
CARMEN's own (``carmen_laser_guess_fov``/``..._angle_increment`` in ``readlog.c``): the first
beam at −90°, 1° apart for 180/181 beams, 0.5° for 360/361, 0.25° for 400/401, otherwise
180° spread evenly over ``n − 1`` gaps. The maximum range is 80 m unless
``PARAM robot_front_laser_max`` says otherwise. Other message types are skipped.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.datasets.textlog import Bad, iter_lines

#: CARMEN's ``config.maximum_range`` for FLASER messages.
DEFAULT_MAX_RANGE = 80.0
_NAME = re.compile(r"^[A-Z][A-Z0-9_-]*$")
MAX_BEAMS = 100_000
SUFFIXES = (".clf", ".log")


@dataclass(frozen=True, slots=True)
class CarmenLaser:
    line: int
    stamp: float
    ranges: np.ndarray  # float32, metres
    laser_pose: tuple[float, float, float]
    robot_pose: tuple[float, float, float]
    host: str
    logger_stamp: float


@dataclass(frozen=True, slots=True)
class CarmenOdom:
    line: int
    stamp: float
    x: float
    y: float
    theta: float
    tv: float
    rv: float
    accel: float
    logger_stamp: float


@dataclass(frozen=True, slots=True)
class CarmenParam:
    line: int
    name: str
    value: str


CarmenRecord = CarmenLaser | CarmenOdom | CarmenParam | Bad


def beam_geometry(n: int) -> tuple[float, float]:
    """``(angle_min, angle_increment)`` (rad) of an ``n``-beam FLASER, as CARMEN defines them."""
    if n in (180, 181):
        inc = math.pi / 180.0
    elif n in (360, 361):
        inc = math.pi / 360.0
    elif n in (400, 401):
        inc = math.pi / 720.0
    else:
        inc = math.pi / max(n - 1, 1)
    return -math.pi / 2.0, inc


def _floats(tokens: list[str]) -> list[float]:
    values = [float(t) for t in tokens]
    if not all(math.isfinite(v) for v in values):
        raise ValueError("a value is not finite")
    return values


def _laser(tokens: list[str], line: int) -> CarmenLaser:
    n = int(tokens[1])
    if not 0 < n <= MAX_BEAMS:
        raise ValueError(f"bad number of readings {n}")
    if len(tokens) != n + 11:
        raise ValueError(f"{len(tokens)} fields, FLASER with {n} readings has {n + 11}")
    ranges = np.array(tokens[2 : 2 + n], dtype=np.float32)
    if not np.all(np.isfinite(ranges)) or np.any(ranges < 0):
        raise ValueError("a range is negative or not finite")
    pose = _floats(tokens[2 + n : 8 + n])
    stamp, logger = _floats([tokens[8 + n], tokens[10 + n]])
    return CarmenLaser(line, stamp, ranges, (pose[0], pose[1], pose[2]), (pose[3], pose[4], pose[5]),
                       tokens[9 + n], logger)


def _odom(tokens: list[str], line: int) -> CarmenOdom:
    if len(tokens) != 10:
        raise ValueError(f"{len(tokens)} fields, ODOM has 10")
    x, y, theta, tv, rv, accel, stamp = _floats(tokens[1:8])
    return CarmenOdom(line, stamp, x, y, theta, tv, rv, accel, float(tokens[9]))


def iter_log(
    path: str | Path, messages: tuple[str, ...] = ("FLASER", "ODOM", "PARAM")
) -> Iterator[CarmenRecord]:
    """The records of a log in file order; a line that cannot be parsed is a :class:`Bad`
    (``file:line: reason``) and reading goes on."""
    path = Path(path)
    for entry in iter_lines(path):
        if isinstance(entry, Bad):
            yield entry
            return
        lineno, text = entry
        tokens = text.split()
        if not tokens or tokens[0].startswith("#"):
            continue
        name = tokens[0]
        if not _NAME.match(name):
            yield Bad(f"{path}:{lineno}", f"not a CARMEN message: {text.strip()[:40]!r}")
            continue
        if name not in messages:
            continue
        try:
            if name == "FLASER":
                yield _laser(tokens, lineno)
            elif name == "ODOM":
                yield _odom(tokens, lineno)
            elif name == "PARAM":
                if len(tokens) < 3:
                    raise ValueError("PARAM needs a name and a value")
                yield CarmenParam(lineno, tokens[1], tokens[2])
        except (ValueError, IndexError) as exc:
            yield Bad(f"{path}:{lineno}", f"unparsable {name}: {exc}")


def is_carmen(path: Path) -> bool:
    """``.clf``/``.log``, possibly compressed (``intel.clf.bz2``, ``aces-corrected.log.gz``)."""
    suffixes = [s.lower() for s in path.suffixes]
    return any(s in SUFFIXES for s in suffixes[-2:])


def has_odom(path: str | Path, lines: int = 2000) -> bool:
    """Whether ODOM messages appear in the first ``lines`` lines (else odometry comes from the
    ``odom_*`` pose of each FLASER, as in logs recorded without the base's messages)."""
    for entry in iter_lines(Path(path)):
        if isinstance(entry, Bad) or entry[0] > lines:
            return False
        if entry[1].startswith("ODOM "):
            return True
    return False


def max_range(params: dict[str, str]) -> float:
    """The front laser's maximum range from the PARAMs seen so far."""
    try:
        value = float(params.get("robot_front_laser_max", DEFAULT_MAX_RANGE))
    except ValueError:
        return DEFAULT_MAX_RANGE
    return value if value > 0 and math.isfinite(value) else DEFAULT_MAX_RANGE
