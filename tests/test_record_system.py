"""``sarbot record`` and ``sarbot info`` through real processes and a real router; replaying a
recording reproduces its payload bytes in order with the original relative timing."""

from __future__ import annotations

import json
import signal
from collections.abc import Callable
from pathlib import Path

import pytest
from mcap.reader import make_reader

from common.datasets.mcapio import Recorded, iter_recording, mcap_files
from services.record.cli import info
from tests.helpers import Proc, endpoint, python

pytestmark = pytest.mark.slow


def record(procs: Callable[..., Proc], port: int, out: Path, *extra: str) -> Proc:
    p = procs(python("services.record.cli", "sar/r1/**", "-o", str(out), "--connect", endpoint(port),
                     *extra))
    p.wait_line("recording")
    return p


def stop(p: Proc) -> None:
    p.kill(signal.SIGTERM)
    assert p.p.wait(20) == 0, p.output


def replay(procs: Callable[..., Proc], port: int, source: str, *extra: str) -> None:
    p = procs(python("services.replay.cli", source, "--connect", endpoint(port), "--no-progress", *extra))
    assert p.p.wait(60) == 0, p.output


def messages(path: Path) -> list[Recorded]:
    return [r for r in iter_recording(mcap_files(path)) if isinstance(r, Recorded)]


def test_record_replay_record_reproduces_bytes_order_and_timing(
        procs: Callable[..., Proc], router: Proc, router_port: int, tmp_path: Path, data: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    first, second = tmp_path / "a.mcap", tmp_path / "b.mcap"
    rec = record(procs, router_port, first)
    replay(procs, router_port, str(data / "kitti/object"))
    stop(rec)
    a = messages(first)
    sensors = [m for m in a if m.kind != "Calibration"]
    # each frame's image and scan, from two publishers of one instant, in either order
    pairs = [{m.kind for m in sensors[k : k + 2]} for k in range(0, len(sensors), 2)]
    assert pairs == [{"CompressedImage", "PointCloud"}] * 8
    assert [m.key for m in a if m.kind == "Calibration"] == ["sar/r1/calib"]  # asked once, stored
    with first.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    assert {c.message_encoding for c in summary.channels.values()} == {"msgpack"}
    assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
    assert all(m.publish_time > 0 and m.log_time >= m.publish_time for m in sensors)

    rec = record(procs, router_port, second, "--no-calib")
    replay(procs, router_port, str(first))
    stop(rec)
    b = messages(second)
    for key in {m.key for m in sensors}:  # every stream in its order, byte for byte
        assert [m.payload for m in b if m.key == key] == [m.payload for m in sensors if m.key == key]
    assert len(b) == len(sensors)
    offsets_a = [(m.log_time - sensors[0].log_time) / 1e9 for m in sensors]
    offsets_b = [(m.log_time - b[0].log_time) / 1e9 for m in b]
    assert offsets_a[-1] > 0.6  # 8 frames at 10 Hz
    assert max(abs(x - y) for x, y in zip(offsets_a, offsets_b, strict=True)) < 0.1

    assert info([str(first), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["messages"] == 17 and report["keys"]["sar/r1/sensor/lidar3d/top/points"]["messages"] == 8
    assert report["keys"]["sar/r1/sensor/camera/front/image"]["kind"] == "CompressedImage"
    assert 9 < report["keys"]["sar/r1/sensor/camera/front/image"]["rate_hz"] < 11
    assert info([str(first)]) == 0
    table = capsys.readouterr().out
    assert "sar/r1/sensor/lidar3d/top/points" in table and "RATE Hz" in table


def test_rotation_by_size_through_the_cli(
        procs: Callable[..., Proc], router: Proc, router_port: int, tmp_path: Path, data: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    base = tmp_path / "split.mcap"
    rec = record(procs, router_port, base, "--split-size-mb", "4", "--compression", "none")
    replay(procs, router_port, str(data / "kitti/object"), "--speed", "0")
    stop(rec)
    files = mcap_files(base)
    assert len(files) >= 4 and files[0].name == "split-0000.mcap"
    assert sum(m.kind == "PointCloud" for m in messages(base)) == 8
    assert info([str(base), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["messages"] == 17
