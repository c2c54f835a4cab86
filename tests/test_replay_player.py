"""The replay engine without zenoh: order, timing schedule, loops, windows, bad input, calibration."""

from __future__ import annotations

import io
import shutil
import threading
from itertools import islice
from pathlib import Path

import numpy as np
import pytest

from common.codec import decode, encode
from common.datasets.images import JpegCache
from common.datasets.kitti import read_velodyne
from common.datasets.mcapio import McapWriter, iter_recording
from common.datasets.textlog import Bad
from common.messages import Calibration, CompressedImage, Header, Message, Odometry, PointCloud, kind_schema
from common.playback.player import PlayOptions, Progress, ReplayError, Summary, play
from common.playback.timeline import Item, Recording, drop_spikes, ready
from services.replay.sources import Names, kitti_object_recording, open_recording

SYNC = "kitti/raw/2011_09_26_drive_0001/2011_09_26/2011_09_26_drive_0001_sync"


def raw_drive_with_frames(tmp_path: Path, data: Path, n: int = 4) -> Path:
    """A KITTI raw layout with the drive's real timestamps and calibration, and real KITTI
    object frames standing in for its missing images and scans."""
    date = tmp_path / "2011_09_26"
    shutil.copytree(data / SYNC.rsplit("/", 1)[0], date, ignore=shutil.ignore_patterns("data"))
    drive = date / "2011_09_26_drive_0001_sync"
    for sensor, src, suffix in (("image_02", "image_2", ".png"), ("velodyne_points", "velodyne", ".bin")):
        (drive / sensor / "data").mkdir(parents=True, exist_ok=True)
        for i, f in enumerate(sorted((data / "kitti/object" / src).glob(f"*{suffix}"))[:n]):
            shutil.copy(f, drive / sensor / "data" / f"{i:010d}{suffix}")
    return drive


class ListSink:
    """Keeps what a play publishes: (key, kind, payload, qos), and the calibrations served."""

    def __init__(self) -> None:
        self.published: list[tuple[str, type[Message], bytes, str]] = []
        self.calibrations: list[tuple[str, Calibration]] = []

    def publish(self, key: str, kind: type[Message], payload: bytes, qos: str) -> None:
        self.published.append((key, kind, payload, qos))

    def calibration(self, key: str, calib: Calibration) -> None:
        self.calibrations.append((key, calib))

    def decoded(self) -> list[Message]:
        return [decode(p) for _, _, p, _ in self.published]


def run(recording: Recording, **options: object) -> tuple[ListSink, Summary]:
    sink = ListSink()
    summary = play(recording, sink, PlayOptions(**options), threading.Event().wait)  # type: ignore[arg-type]
    return sink, summary


def kitti(data: Path, robot: str = "r1", start: float = 100.0) -> Recording:
    return kitti_object_recording(data / "kitti/object", robot, Names(), JpegCache(90), start=start)


def test_kitti_object_frames_in_order_at_10_hz_with_their_calibration(data: Path) -> None:
    sink, summary = run(kitti(data), speed=0)
    msgs = sink.decoded()
    assert [type(m).__name__ for m in msgs] == ["CompressedImage", "PointCloud"] * 8
    stamps = [m.header.stamp for m in msgs]
    assert stamps == pytest.approx([100.0 + 0.1 * (i // 2) for i in range(16)])
    assert [m.header.seq for m in msgs] == [i // 2 for i in range(16)]
    clouds = [m for m in msgs if isinstance(m, PointCloud)]
    np.testing.assert_array_equal(clouds[0].points, read_velodyne(data / "kitti/object/velodyne/000000.bin"))
    assert all(q == "events" for *_, q in sink.published)  # speed 0: nothing dropped
    # every frame's own calibration: 000000 is a 1224×370 frame of another day
    assert [c.image_width for _, c in sink.calibrations] == [1224] + [1242] * 4 + [1238, 1242, 1242]
    assert summary.messages == 16 and summary.calibrations == 8 and summary.skipped_count == 0
    assert summary.recording_s == pytest.approx(0.7)
    assert "sar/r1/sensor/camera/front/image" in summary.table()


def test_loop_keeps_time_increasing(data: Path) -> None:
    stop = threading.Event()
    sink = ListSink()

    class Stopper(ListSink):
        def publish(self, *a: object) -> None:
            sink.publish(*a)  # type: ignore[arg-type]
            if len(sink.published) >= 40:
                stop.set()

    summary = play(kitti(data), Stopper(), PlayOptions(speed=0, loop=True), lambda s: stop.is_set())
    stamps = [m.header.stamp for m in sink.decoded() if isinstance(m, PointCloud)]
    assert len(stamps) >= 19 and summary.stopped and summary.loops >= 2
    assert np.allclose(np.diff(stamps), 0.1)  # 8 frames, then frame 0 again 0.1 s after frame 7
    seqs = [m.header.seq for m in sink.decoded() if isinstance(m, PointCloud)]
    assert seqs == list(range(len(seqs)))


def test_schedule_follows_the_recording_scaled_by_speed(data: Path) -> None:
    """The deadlines asked of wait() follow the stamps / speed (no wall clock is asserted:
    wait returns at once, so the requested delays are the schedule itself)."""
    def delays(speed: float) -> list[float]:
        asked: list[float] = []
        def wait(seconds: float) -> bool:
            asked.append(seconds)
            return False

        play(open_recording(str(data / "laser2d/radish_aces/aces.clf.bz2"), "r1"), ListSink(),
             PlayOptions(speed=speed, duration=3.0), wait)
        return asked

    slow, fast = delays(1.0), delays(2.0)
    assert len(slow) == len(fast) > 25
    assert max(slow) == pytest.approx(3.0, abs=0.25)
    assert max(fast) == pytest.approx(max(slow) / 2, abs=0.15)


def test_start_and_duration_window(data: Path) -> None:
    log = str(data / "laser2d/radish_aces/aces.clf.bz2")
    whole, _ = run(open_recording(log, "r1"), speed=0, duration=8.0)
    origin = whole.decoded()[0].header.stamp  # the first message in the file
    sink, summary = run(open_recording(log, "r1"), speed=0, start=5.0, duration=2.0)
    stamps = [m.header.stamp for m in sink.decoded()]
    assert min(stamps) >= origin + 5.0 and max(stamps) <= origin + 7.0
    expected = [m.header.stamp for m in whole.decoded() if origin + 5.0 <= m.header.stamp <= origin + 7.0]
    assert stamps == expected
    assert summary.recording_s == pytest.approx(2.0, abs=0.15)


def test_time_jumps_and_backwards_stop_the_replay_naming_file_and_line(data: Path) -> None:
    intel = data / "laser2d/radish_intel/intel.clf.bz2"
    match = r"intel\.clf\.bz2:26: time jumps ahead on sar/r1/sensor/odom"
    with pytest.raises(ReplayError, match=match) as err:
        run(open_recording(str(intel), "r1"), speed=0)
    assert err.value.summary.messages > 0  # what was played before is in the summary


def test_skip_bad_goes_on_and_reports(data: Path) -> None:
    intel = data / "laser2d/radish_intel/intel.clf.bz2"
    sink, summary = run(open_recording(str(intel), "r1"), speed=0, skip_bad=True, duration=60)
    assert summary.skipped_count > 10 and summary.messages > 500
    assert summary.skipped[0].where.endswith(":26")
    per_key: dict[str, float] = {}
    for m, (key, *_rest) in zip(sink.decoded(), sink.published, strict=True):
        assert m.header.stamp >= per_key.get(key, 0.0)  # what was played never goes back in time
        per_key[key] = m.header.stamp
    assert "skipped" in summary.table() and summary.to_dict()["skipped_count"] == summary.skipped_count


def _kitti_copy(tmp_path: Path, data: Path) -> Path:
    root = tmp_path / "object"
    for sub in ("image_2", "velodyne", "calib"):
        shutil.copytree(data / "kitti/object" / sub, root / sub)
    return root


def test_wrong_bin_size_and_missing_image_name_the_file(tmp_path: Path, data: Path) -> None:
    root = _kitti_copy(tmp_path, data)
    bad_bin = root / "velodyne/000003.bin"
    bad_bin.write_bytes(bad_bin.read_bytes()[:-5])
    (root / "image_2/000006.png").unlink()
    rec = kitti_object_recording(root, "r1", Names(), JpegCache(), start=0.0)
    with pytest.raises(ReplayError, match=r"000003\.bin: size \d+ is not a multiple of 16"):
        run(rec, speed=0)
    sink, summary = run(kitti_object_recording(root, "r1", Names(), JpegCache(), start=0.0), speed=0,
                        skip_bad=True)
    # the missing image also leaves that frame's calibration without its image size
    assert summary.skipped_count == 3 and summary.messages == 14
    assert {Path(b.where).name for b in summary.skipped} == {"000003.bin", "000006.png", "000006.txt"}


def test_corrupt_calibration_is_bad_input_too(tmp_path: Path, data: Path) -> None:
    root = _kitti_copy(tmp_path, data)
    (root / "calib/000002.txt").write_text("P2: 1 2 3\n")
    with pytest.raises(ReplayError, match=r"000002\.txt: P2 has 3 numbers"):
        run(kitti_object_recording(root, "r1", Names(), JpegCache(), start=0.0), speed=0)


def _mcap(tmp_path: Path, robot: str = "r1") -> tuple[Path, list[bytes]]:
    path = tmp_path / "r.mcap"
    payloads = []
    with McapWriter(path, kind_schema) as w:
        for i in range(10):
            odom = Odometry(header=Header(stamp=50.0 + i, seq=i, robot_id=robot), x=float(i), y=0.0)
            payloads.append(encode(odom))
            w.write(f"sar/{robot}/sensor/odom", Odometry, payloads[-1], log_time=(60 + i) * 10**9,
                    publish_time=(50 + i) * 10**9)
    return path, payloads


def test_mcap_payloads_replay_byte_for_byte(tmp_path: Path) -> None:
    path, payloads = _mcap(tmp_path)
    sink, _ = run(open_recording(str(path), "r1"), speed=0)
    assert [p for _, _, p, _ in sink.published] == payloads


def test_mcap_to_another_robot_moves_keys_and_headers(tmp_path: Path) -> None:
    path, _ = _mcap(tmp_path)
    sink, summary = run(open_recording(str(path), "r1"), speed=0, robot="r9")
    assert {k for k, *_ in sink.published} == {"sar/r9/sensor/odom"}
    assert all(m.header.robot_id == "r9" for m in sink.decoded())
    assert [m.header.stamp for m in sink.decoded()] == [50.0 + i for i in range(10)]


def test_truncated_mcap_is_reported(tmp_path: Path) -> None:
    path, _ = _mcap(tmp_path)
    path.write_bytes(path.read_bytes()[:-300])
    assert any(isinstance(r, Bad) for r in iter_recording([path]))
    with pytest.raises(ReplayError, match="corrupt or truncated MCAP"):
        run(open_recording(str(path), "r1"), speed=0)


def test_drop_spikes_reports_a_stamp_ahead_of_both_neighbours() -> None:
    def item(t: float, key: str) -> Item:
        return Item(t, key, Odometry, ready(b""), f"log:{t}")

    entries = [item(1.0, "a"), item(1.05, "b"), item(2.9, "a"), item(1.1, "b"), item(2.0, "a"),
               item(3.0, "a")]
    out = list(drop_spikes(entries))
    assert [e.where for e in out] == ["log:1.0", "log:1.05", "log:2.9", "log:1.1", "log:2.0", "log:3.0"]
    assert isinstance(out[2], Bad) and "jumps ahead" in out[2].reason
    assert all(isinstance(e, Item) for i, e in enumerate(out) if i != 2)


def test_progress_bar_text() -> None:
    out = io.StringIO()
    bar = Progress(10.0, out)
    s = Summary(source="x")
    bar.update(2.5, s, force=True)
    bar_text = "[" + "#" * 7 + "." * 23 + "]"
    assert out.getvalue().startswith(f"replay {bar_text}  25.0%     2.5/10.0 s  pass 1  0 msgs")


def test_sim_source_serves_its_calibration_and_four_streams() -> None:
    rec = open_recording("sim:default.yaml?variant=night", "r3")
    sink, summary = run(rec, speed=0, duration=0.25)
    kinds = [kind.KIND for _, kind, _, _ in sink.published]
    assert kinds[:4] == ["CompressedImage", "PointCloud", "LaserScan", "Odometry"] and len(kinds) == 12
    assert sink.calibrations[0][0] == "sar/r3/calib" and sink.calibrations[0][1].source.startswith("sim:")
    assert {m.header.robot_id for m in sink.decoded()} == {"r3"}
    assert len({m.header.stamp for m in islice(sink.decoded(), 4)}) == 1  # one frame, one stamp
    image = next(m for m in sink.decoded() if isinstance(m, CompressedImage))
    assert image.width == sink.calibrations[0][1].image_width


def test_kitti_raw_drive_streams_merged_by_time_with_the_drive_calibration(tmp_path: Path,
                                                                             data: Path) -> None:
    drive = raw_drive_with_frames(tmp_path, data, n=3)
    (drive / "oxts" / "data").mkdir(parents=True, exist_ok=True)
    shutil.copy(data / SYNC / "oxts/data/0000000000.txt", drive / "oxts/data")
    rec = open_recording(str(tmp_path), "r1")
    sink, summary = run(rec, speed=0)
    msgs = sink.decoded()
    stamps = [m.header.stamp for m in msgs]
    assert stamps == sorted(stamps) and len(msgs) == 7  # 3 images, 3 scans, 1 OXTS record
    # velodyne (…25.951) < image_02 (…25.962) < oxts (…25.964) within the first frame
    assert [type(m).__name__ for m in msgs[:3]] == ["PointCloud", "CompressedImage", "Odometry"]
    assert len(sink.calibrations) == 1 and sink.calibrations[0][1].source.endswith("2011_09_26")
    assert any("1 of 108 records" in n for n in summary.notes)


def test_unknown_sources_are_clear_errors(tmp_path: Path) -> None:
    from common.datasets import DatasetError

    with pytest.raises(DatasetError, match="no such file or folder"):
        open_recording(str(tmp_path / "missing"), "r1")
    with pytest.raises(DatasetError, match="no KITTI raw drive"):
        open_recording(str(tmp_path), "r1")
    with pytest.raises(DatasetError, match="variant must be one of"):
        open_recording("sim:default.yaml?variant=fog", "r1")
