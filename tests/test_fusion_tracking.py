"""Tracker ids and confirmation; report ids and victim crops."""

from __future__ import annotations

import cv2
import numpy as np

from common.messages import CompressedImage, Header
from services.fusion.reports import ImageBuffer, Reporter, crop_jpeg
from services.fusion.tracker import Tracker


def test_one_person_seen_in_50_noisy_frames_is_one_track() -> None:
    rng = np.random.default_rng(1)
    tr = Tracker(gate=1.0, min_hits=3, max_age=2.0)
    ids = set()
    confirmed_at = None
    for k in range(50):
        person = np.array([[4.0, 1.0, 0.0]]) + rng.normal(0, 0.15, (1, 3))
        other = np.array([[7.0, -2.0, 0.0]]) + rng.normal(0, 0.15, (1, 3))
        t_person, t_other = tr.update(np.vstack([person, other]), stamp=k * 0.1)
        ids.add(t_person.id)
        assert t_other.id != t_person.id
        if confirmed_at is None and tr.confirmed(t_person):
            confirmed_at = k
    assert len(ids) == 1
    assert confirmed_at == 2  # the third observation confirms
    assert len(tr.tracks) == 2


def test_tracks_age_out_and_ids_never_repeat() -> None:
    tr = Tracker(gate=1.0, min_hits=1, max_age=1.0)
    first = tr.update(np.array([[1.0, 0, 0]]), 0.0)[0]
    assert tr.update(np.zeros((0, 3)), 0.5) == []
    again = tr.update(np.array([[1.0, 0, 0]]), 2.0)[0]  # unseen for 2 s > max_age: a new track
    assert again.id != first.id
    far = tr.update(np.array([[1.0, 0, 0], [5.0, 0, 0]]), 2.1)
    assert far[0].id == again.id and far[1].id not in (first.id, again.id)


def test_groups_do_not_mix_and_time_going_back_resets() -> None:
    tr = Tracker(gate=1.0, min_hits=1, max_age=1.0)
    a, b = tr.update(np.array([[0.0, 0, 0], [0.1, 0, 0]]), 10.0, ["hole", "low_clearance"])
    assert a.id != b.id
    tr.update(np.array([[0.0, 0, 0]]), 1.0, ["hole"])  # a replay started over
    assert tr.resets == 1 and len(tr.tracks) == 1


def test_opening_state_needs_repeats_to_change() -> None:
    tr = Tracker(gate=1.0, min_hits=1, max_age=1.0)
    t = tr.update(np.zeros((1, 3)), 0.0)[0]
    assert t.observe_state("CLOSED", 2) is False
    assert t.observe_state("CLOSED", 2) is True and t.state == "CLOSED"
    assert t.observe_state("OPEN", 2) is False and t.state == "CLOSED"  # one glitch is not a change
    assert t.observe_state("CLOSED", 2) is False
    assert t.observe_state("OPEN", 2) is False
    assert t.observe_state("OPEN", 2) is True and t.state == "OPEN"


def test_report_ids_are_unique_across_kinds_and_runs() -> None:
    a, b = Reporter("r1"), Reporter("r1")
    ids = [a.next_id("victim") for _ in range(3)] + [a.next_id("obstacle"), b.next_id("victim")]
    assert len(set(ids)) == 5
    assert all(i.startswith("r1:") for i in ids)


def jpeg(w: int, h: int, stamp: float) -> CompressedImage:
    img = np.zeros((h, w, 3), np.uint8)
    img[:, : w // 2] = (0, 0, 255)
    ok, data = cv2.imencode(".jpg", img)
    assert ok
    return CompressedImage(header=Header(stamp=stamp), width=w, height=h, data=data.tobytes())


def test_crop_is_the_box_with_margin_and_scales_to_the_frame() -> None:
    image = jpeg(320, 240, 1.0)
    # a box in 640×480 calibration pixels, the frame is half size
    data = crop_jpeg(image, (100.0, 100.0, 300.0, 300.0), (640, 480), margin=0.1, quality=90)
    assert data is not None
    crop = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert crop is not None
    assert abs(crop.shape[1] - 120) <= 2 and abs(crop.shape[0] - 120) <= 2  # (200 + 2·20) / 2
    junk = image.model_copy(update={"data": b"\xff\xd8junk"})
    assert crop_jpeg(junk, (0, 0, 10, 10), (320, 240), 0, 90) is None


def test_image_buffer_returns_the_nearest_frame() -> None:
    buf = ImageBuffer(3)
    for t in (1.0, 1.1, 1.2, 1.3):
        buf.add(jpeg(32, 32, t))
    got = buf.nearest(1.12)
    assert got is not None and got.header.stamp == 1.1
    nearest_old = buf.nearest(0.0)
    assert nearest_old is not None and nearest_old.header.stamp == 1.1  # 1.0 fell out of the ring
