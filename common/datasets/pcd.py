"""Point Cloud Library ``.pcd`` files (format 0.7), ``DATA ascii`` and ``DATA binary``.

Read into the sarbot layout, float32 N×4 (x, y, z, intensity): intensity comes from a field
named ``intensity``, ``i``, ``reflectance`` or ``remission`` (0 when there is none), and
points with a non-finite coordinate (the holes of an organized cloud) are dropped.
``binary_compressed`` (LZF) files are refused with a clear error.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.datasets import DatasetError

_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("I", 1): "i1", ("I", 2): "<i2", ("I", 4): "<i4",
          ("I", 8): "<i8", ("U", 1): "u1", ("U", 2): "<u2", ("U", 4): "<u4", ("U", 8): "<u8"}
INTENSITY_FIELDS = ("intensity", "i", "reflectance", "remission")
MAX_HEADER_LINES = 64


def _header(path: Path, raw: bytes) -> tuple[dict[str, list[str]], int]:
    """The header fields and the byte offset where the data starts."""
    fields: dict[str, list[str]] = {}
    pos = 0
    for lineno in range(1, MAX_HEADER_LINES + 1):
        end = raw.find(b"\n", pos)
        if end < 0:
            raise DatasetError(f"{path}:{lineno}: header ends before its DATA line")
        line = raw[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        fields[key.upper()] = values
        if key.upper() == "DATA":
            return fields, pos
    raise DatasetError(f"{path}: no DATA line in the first {MAX_HEADER_LINES} lines (not a PCD file?)")


def _dtype(path: Path, h: dict[str, list[str]]) -> np.dtype:
    names = h.get("FIELDS", [])
    sizes, types = h.get("SIZE", []), h.get("TYPE", [])
    counts = h.get("COUNT", ["1"] * len(names))
    if not names or not (len(names) == len(sizes) == len(types) == len(counts)):
        raise DatasetError(f"{path}: FIELDS, SIZE, TYPE and COUNT must list the same number of fields")
    parts: list[tuple[str, str] | tuple[str, str, tuple[int]]] = []
    for k, (name, size, typ, count) in enumerate(zip(names, sizes, types, counts, strict=True)):
        try:
            code = _TYPES[(typ.upper(), int(size))]
            n = int(count)
        except (KeyError, ValueError):
            raise DatasetError(f"{path}: field {name}: unsupported TYPE {typ} SIZE {size}") from None
        label = name if name != "_" else f"_pad{k}"  # PCL writes '_' for padding fields
        parts.append((label, code) if n == 1 else (label, code, (n,)))
    try:
        return np.dtype(parts)
    except ValueError as exc:
        raise DatasetError(f"{path}: bad FIELDS: {exc}") from None


def read_pcd(path: str | Path) -> np.ndarray:
    """A PCD file as float32 N×4 (x, y, z, intensity)."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read point cloud: {exc.strerror}") from exc
    h, offset = _header(path, raw)
    dtype = _dtype(path, h)
    for need in ("x", "y", "z"):
        if need not in (dtype.names or ()):
            raise DatasetError(f"{path}: no '{need}' field (FIELDS {' '.join(h['FIELDS'])})")
    try:
        n = int(h.get("POINTS", [""])[0] or int(h["WIDTH"][0]) * int(h["HEIGHT"][0]))
    except (KeyError, ValueError, IndexError):
        raise DatasetError(f"{path}: POINTS (or WIDTH and HEIGHT) missing or not a number") from None
    kind = (h["DATA"] or [""])[0].lower()
    if kind == "binary":
        need_bytes = n * dtype.itemsize
        if len(raw) - offset < need_bytes:
            raise DatasetError(
                f"{path}: binary data has {len(raw) - offset} bytes, {n} points need {need_bytes}"
            )
        rec = np.frombuffer(raw, dtype=dtype, count=n, offset=offset)
    elif kind == "ascii":
        rec = _ascii(path, raw[offset:], dtype, n)
    elif kind == "binary_compressed":
        raise DatasetError(f"{path}: DATA binary_compressed (LZF) is not supported; save as binary")
    else:
        raise DatasetError(f"{path}: unknown DATA {kind!r}")
    out = np.zeros((n, 4), dtype=np.float32)
    for col, name in enumerate("xyz"):
        out[:, col] = rec[name]
    intensity = next((f for f in INTENSITY_FIELDS if f in (dtype.names or ())), None)
    if intensity is not None:
        out[:, 3] = rec[intensity]
    return out[np.all(np.isfinite(out[:, :3]), axis=1)]


def _ascii(path: Path, data: bytes, dtype: np.dtype, n: int) -> np.ndarray:
    names = dtype.names or ()
    widths = [int(np.prod(dtype[name].shape or (1,))) for name in names]
    tokens = data.split()
    if len(tokens) != n * sum(widths):
        raise DatasetError(f"{path}: {len(tokens)} ascii values, {n} points × {sum(widths)} expected")
    try:
        table = np.array(tokens, dtype=np.float64).reshape(n, sum(widths))
    except ValueError:
        raise DatasetError(f"{path}: ascii data holds a value that is not a number") from None
    rec = np.zeros(n, dtype=dtype)
    col = 0
    for name, w in zip(names, widths, strict=True):
        rec[name] = table[:, col] if w == 1 else table[:, col : col + w]
        col += w
    return rec


def write_pcd(path: str | Path, points: np.ndarray, binary: bool = True) -> None:
    """Write float32 N×4 points as a PCD with fields x y z intensity (ascii or binary)."""
    pts = np.ascontiguousarray(points, dtype="<f4").reshape(-1, 4)
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity\n"
        "SIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
        f"WIDTH {len(pts)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(pts)}\n"
        f"DATA {'binary' if binary else 'ascii'}\n"
    )
    with Path(path).open("wb") as f:
        f.write(header.encode("ascii"))
        if binary:
            f.write(pts.tobytes())
        else:
            np.savetxt(f, pts, fmt="%.9g")
