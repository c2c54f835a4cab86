"""2D laser scans in two simple text formats: sarbot's CSV and the BreezySLAM ``.dat`` logs.

CSV, one scan a line (``#`` comments; a first line starting with ``stamp`` is a header)::

    stamp,angle_min,angle_increment,range_min,range_max,r0,r1,...,r{n-1}

with seconds, radians (beam i at ``angle_min + i·angle_increment``, counter-clockwise, 0
ahead) and metres. BreezySLAM ``.dat`` (Mines ParisTech rover, Hokuyo URG-04LX): integer
tokens; 0 is the timestamp in µs, 2 and 3 the wheel ticks, 24.. the 682 ranges in mm over
240° (beam i at ``−120° + i·240°/681``, as CoreSLAM's ``scan_update_xy``), 0 meaning no
return; the last token is ignored (as the authors' ``load_data`` does).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.datasets.textlog import Bad, iter_lines

CSV_HEADER = "stamp,angle_min,angle_increment,range_min,range_max"

URG04LX_BEAMS = 682
URG04LX_FOV = math.radians(240.0)
#: URG-04LX: 20 mm minimum, readings up to 5.6 m (4 m guaranteed).
URG04LX_RANGE = (0.02, 5.6)


@dataclass(frozen=True, slots=True)
class Scan:
    """One 2D scan read from a file; ``line`` is where it came from."""

    line: int
    stamp: float
    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    ranges: np.ndarray  # float32 metres


def iter_scan_csv(path: str | Path) -> Iterator[Scan | Bad]:
    path = Path(path)
    for entry in iter_lines(path):
        if isinstance(entry, Bad):
            yield entry
            return
        lineno, text = entry
        text = text.strip()
        if not text or text.startswith("#") or (lineno == 1 and text.startswith("stamp")):
            continue
        try:
            fields = np.array(text.split(","), dtype=np.float64)
            if fields.size < 6:
                raise ValueError(f"{fields.size} fields, need 5 + at least one range")
            if not np.all(np.isfinite(fields[:5])) or fields[2] <= 0 or not 0 <= fields[3] < fields[4]:
                raise ValueError("bad stamp, angle increment or range limits")
            ranges = fields[5:].astype(np.float32)
        except ValueError as exc:
            yield Bad(f"{path}:{lineno}", f"unparsable scan: {exc}")
            continue
        yield Scan(lineno, float(fields[0]), float(fields[1]), float(fields[2]), float(fields[3]),
                   float(fields[4]), ranges)


def write_scan_csv(path: str | Path, scans: Iterable[Scan]) -> int:
    """Write scans as CSV (with the header line); returns how many were written."""
    n = 0
    with Path(path).open("w") as f:
        f.write(CSV_HEADER + ",ranges...\n")
        for s in scans:
            head = f"{s.stamp!r},{s.angle_min!r},{s.angle_increment!r},{s.range_min!r},{s.range_max!r}"
            f.write(head + "," + ",".join(f"{r:.6g}" for r in s.ranges.tolist()) + "\n")
            n += 1
    return n


@dataclass(frozen=True, slots=True)
class WheelTicks:
    left: int
    right: int


def iter_breezyslam(path: str | Path) -> Iterator[tuple[Scan, WheelTicks] | Bad]:
    """Scans (and the wheel ticks logged with them) of a BreezySLAM ``.dat`` file."""
    path = Path(path)
    angle_min = -URG04LX_FOV / 2
    inc = URG04LX_FOV / (URG04LX_BEAMS - 1)
    for entry in iter_lines(path):
        if isinstance(entry, Bad):
            yield entry
            return
        lineno, text = entry
        tokens = text.split()
        if not tokens:
            continue
        if len(tokens) != 24 + URG04LX_BEAMS + 1:
            yield Bad(f"{path}:{lineno}", f"{len(tokens)} fields, expected {24 + URG04LX_BEAMS + 1}")
            continue
        try:  # only these tokens are defined (the others hold floats and flags)
            stamp_us, left, right = int(tokens[0]), int(tokens[2]), int(tokens[3])
            ranges = np.array(tokens[24 : 24 + URG04LX_BEAMS], dtype=np.int64)
        except ValueError:
            yield Bad(f"{path}:{lineno}", "timestamp, wheel ticks or a range is not an integer")
            continue
        if np.any(ranges < 0):
            yield Bad(f"{path}:{lineno}", "negative range")
            continue
        scan = Scan(lineno, stamp_us / 1e6, angle_min, inc, URG04LX_RANGE[0], URG04LX_RANGE[1],
                    (ranges / 1000.0).astype(np.float32))
        yield scan, WheelTicks(left, right)
