"""MCAP recordings in-process: self-description, byte-exact payloads, rotation, corruption."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from common.codec import DecodeError, encode
from common.datasets import DatasetError
from common.datasets.mcapio import (
    McapWriter,
    iter_recording,
    mcap_files,
    payload_info,
    recording_info,
    rotated_path,
)
from common.datasets.textlog import Bad
from common.messages import Header, LaserScan, Odometry, PointCloud, kind_schema


def _messages(n: int) -> list[tuple[str, bytes, int]]:
    out = []
    for i in range(n):
        stamp = 1000.0 + 0.1 * i
        odom = Odometry(header=Header(stamp=stamp, seq=i), x=float(i), y=0.0)
        cloud = PointCloud(header=Header(stamp=stamp, seq=i),
                           points=np.full((50, 4), i, dtype=np.float32))
        out += [("sar/r1/sensor/odom", encode(odom), int(stamp * 1e9) + 5_000_000),
                ("sar/r1/sensor/lidar3d/top/points", encode(cloud), int(stamp * 1e9) + 7_000_000)]
    return out


def _write(path: Path, items: list[tuple[str, bytes, int]], **kw: object) -> McapWriter:
    with McapWriter(path, kind_schema, **kw) as w:  # type: ignore[arg-type]
        for key, payload, log in items:
            kind, header = payload_info(payload)
            w.write(key, kind, payload, log_time=log, publish_time=int(round(header.stamp * 1e9)))
    return w


def test_the_file_describes_itself_and_keeps_bytes_order_and_times(tmp_path: Path) -> None:
    items = _messages(20)
    path = tmp_path / "r.mcap"
    _write(path, items)
    with path.open("rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "sarbot"
        summary = reader.get_summary()
        assert summary is not None
        assert {s.name: s.encoding for s in summary.schemas.values()} == {
            "Odometry": "jsonschema", "PointCloud": "jsonschema"}
        assert {c.topic: c.message_encoding for c in summary.channels.values()} == {
            "sar/r1/sensor/odom": "msgpack", "sar/r1/sensor/lidar3d/top/points": "msgpack"}
        schema = next(s for s in summary.schemas.values() if s.name == "PointCloud")
        assert json.loads(schema.data) == kind_schema(PointCloud)
    got = list(iter_recording([path]))
    assert [(r.key, r.payload, r.log_time) for r in got if not isinstance(r, Bad)] == items
    first = got[0]
    assert not isinstance(first, Bad) and first.publish_time == 1000 * 10**9 and first.kind == "Odometry"


def test_info(tmp_path: Path) -> None:
    path = tmp_path / "r.mcap"
    _write(path, _messages(11))
    info = recording_info(mcap_files(path))
    assert info.messages == 22 and info.duration() == pytest.approx(1.002, abs=1e-6)
    odom = info.channels["sar/r1/sensor/odom"]
    assert odom.kind == "Odometry" and odom.messages == 11 and odom.rate() == pytest.approx(10.0)
    assert info.schemas == {"Odometry": "jsonschema", "PointCloud": "jsonschema"}


@pytest.mark.parametrize("kw", [{"split_bytes": 2000}, {"split_seconds": 0.45}])
def test_rotation_by_size_or_duration(tmp_path: Path, kw: dict[str, float]) -> None:
    items = _messages(20)  # 1.9 s, ~1.1 kB a frame
    base = tmp_path / "rot.mcap"
    w = _write(base, items, **kw)
    assert w.files == [rotated_path(base, i) for i in range(len(w.files))]
    assert len(w.files) >= 4 and not base.exists()
    for f in w.files:  # a part holds less than the limit before its last message
        part = [r for r in iter_recording([f]) if not isinstance(r, Bad)]
        if "split_bytes" in kw:
            assert sum(len(r.payload) for r in part[:-1]) < kw["split_bytes"]
        else:
            assert (part[-2].log_time - part[0].log_time) / 1e9 < kw["split_seconds"]
    assert mcap_files(base) == w.files == mcap_files(tmp_path)
    got = [r for r in iter_recording(w.files) if not isinstance(r, Bad)]
    assert [(r.key, r.payload) for r in got] == [(k, p) for k, p, _ in items]
    for f in w.files:  # every part is a complete file with its own schemas and channels
        with f.open("rb") as fh:
            summary = make_reader(fh).get_summary()
        assert summary is not None and summary.schemas and summary.channels


def test_empty_recording_is_a_valid_file(tmp_path: Path) -> None:
    path = tmp_path / "empty.mcap"
    McapWriter(path, kind_schema).close()
    assert recording_info([path]).messages == 0


def test_corrupt_and_missing_files(tmp_path: Path) -> None:
    path = tmp_path / "r.mcap"
    _write(path, _messages(30), compression="none")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    got = list(iter_recording([cut, path]))
    bad = [r for r in got if isinstance(r, Bad)]
    assert len(bad) == 1 and bad[0].where.startswith(f"{cut}#") and "corrupt or truncated" in bad[0].reason
    assert sum(not isinstance(r, Bad) for r in got) >= 60  # the good file is still read after the bad
    with pytest.raises(DatasetError, match="no such MCAP recording"):
        mcap_files(tmp_path / "nope.mcap")


def test_payload_info_refuses_what_a_consumer_could_not_decode() -> None:
    scan = LaserScan(header=Header(stamp=5.5), angle_min=-1.0, angle_increment=0.1, range_max=10.0,
                     ranges=np.ones(3, dtype=np.float32))
    assert payload_info(encode(scan)) == (LaserScan, scan.header)
    with pytest.raises(DecodeError):
        payload_info(b"\x00garbage")
