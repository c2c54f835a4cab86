"""PCD reader: ASCII and binary, PCL's field layouts, organized clouds, and bad files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.datasets import DatasetError
from common.datasets.kitti import read_velodyne
from common.datasets.pcd import read_pcd, write_pcd

#: The header layout of PCL's own documentation example (``pcd_file_format``): x y z rgb.
PCL_HEADER = """# .PCD v.7 - Point Cloud Data file format
VERSION .7
FIELDS x y z rgb
SIZE 4 4 4 4
TYPE F F F F
COUNT 1 1 1 1
WIDTH {n}
HEIGHT 1
VIEWPOINT 0 0 0 1 0 0 0
POINTS {n}
DATA ascii
"""


@pytest.mark.parametrize("binary", [True, False])
def test_real_kitti_scan_through_pcd(tmp_path: Path, data: Path, binary: bool) -> None:
    pts = read_velodyne(data / "kitti/object/velodyne/000001.bin")
    f = tmp_path / "scan.pcd"
    write_pcd(f, pts, binary=binary)
    back = read_pcd(f)
    assert back.dtype == np.float32 and back.shape == pts.shape
    np.testing.assert_array_equal(back, pts)


def test_pcl_documentation_layout_without_intensity(tmp_path: Path) -> None:
    rows = ["0.93773 0.33763 0 4.2108e+06", "0.90805 0.35641 0 4.2108e+06", "0.81915 0.32 0 4.2108e+06"]
    f = tmp_path / "doc.pcd"
    f.write_text(PCL_HEADER.format(n=3) + "\n".join(rows) + "\n")
    pts = read_pcd(f)
    np.testing.assert_allclose(pts[:, :3], [[0.93773, 0.33763, 0], [0.90805, 0.35641, 0], [0.81915, 0.32, 0]],
                               rtol=1e-6)
    assert np.all(pts[:, 3] == 0)  # rgb is not an intensity


def test_binary_with_mixed_types_padding_and_an_organized_cloud(tmp_path: Path) -> None:
    """x y z as float32, intensity as uint16, a padding field, 2×2 organized with a NaN hole."""
    rec = np.zeros(4, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("_", "u1", (2,)),
                             ("intensity", "<u2")])
    rec["x"], rec["y"], rec["z"] = [1, 2, np.nan, 4], [5, 6, 7, 8], [9, 10, 11, 12]
    rec["intensity"] = [100, 200, 300, 400]
    header = ("VERSION 0.7\nFIELDS x y z _ intensity\nSIZE 4 4 4 1 2\nTYPE F F F U U\nCOUNT 1 1 1 2 1\n"
              "WIDTH 2\nHEIGHT 2\nPOINTS 4\nDATA binary\n")
    f = tmp_path / "org.pcd"
    f.write_bytes(header.encode() + rec.tobytes())
    pts = read_pcd(f)
    np.testing.assert_array_equal(pts, [[1, 5, 9, 100], [2, 6, 10, 200], [4, 8, 12, 400]])


@pytest.mark.parametrize("body, match", [
    (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA binary\n"
     + b"\0" * 12, "binary data has 12 bytes, 2 points need 24"),
    (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 2\nDATA ascii\n1 2 3\n4 5\n",
     "5 ascii values, 2 points"),
    (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2 x\n", "not a number"),
    (b"VERSION 0.7\nFIELDS x y\nSIZE 4 4\nTYPE F F\nPOINTS 1\nDATA ascii\n1 2\n", "no 'z' field"),
    (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA binary_compressed\n\0\0",
     "binary_compressed"),
    (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 3\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2 3\n",
     "unsupported TYPE F SIZE 3"),
    (b"\x89PNG not a cloud at all", "header ends before its DATA line"),
])
def test_bad_pcd_files_name_the_file(tmp_path: Path, body: bytes, match: str) -> None:
    f = tmp_path / "bad.pcd"
    f.write_bytes(body)
    with pytest.raises(DatasetError, match=match) as err:
        read_pcd(f)
    assert str(err.value).startswith(str(f))
