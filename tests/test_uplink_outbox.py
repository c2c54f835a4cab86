"""The uplink's outbox, retry policy and ack check, and ``sarbot outbox``, without zenoh."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from common.codec import encode
from common.messages import Header, IngestAck, Report
from common.node import GetReply
from services.uplink.cli import main as outbox_cli
from services.uplink.outbox import Outbox
from services.uplink.service import Backoff, UplinkSettings, _judge

T0 = 1_700_000_000.0


def item(i: int) -> tuple[str, str, bytes]:
    return f"r1-{i:08d}", "victim", f"payload-{i}".encode()


def test_add_is_idempotent_by_report_id(tmp_path: Path) -> None:
    box = Outbox(tmp_path / "o.db")
    new = box.add([item(1), item(2), item(1)], now=T0)
    assert [e.report_id for e in new] == ["r1-00000001", "r1-00000002"]
    assert box.add([item(2), item(3)], now=T0)[0].report_id == "r1-00000003"
    assert box.counts()["pending"] == 3
    box.close()


def test_pending_survives_a_restart_in_order(tmp_path: Path) -> None:
    box = Outbox(tmp_path / "o.db")
    entries = box.add([item(i) for i in range(5)], now=T0)
    box.settle([entries[1].seq], [(entries[3].seq, "center busy")], now=T0 + 1)
    box.close()
    again = Outbox(tmp_path / "o.db")
    assert [rid for _, rid in again.pending_seqs()] == [f"r1-{i:08d}" for i in (0, 2, 3, 4)]
    assert again.payload(entries[3].seq) == b"payload-3"
    c = again.counts()
    assert (c["pending"], c["delivered"], c["max_attempts"]) == (4, 1, 1)
    assert c["last_error"] == "center busy"
    assert again.add([item(1)], now=T0 + 2) == [], "a delivered report is not taken again"
    again.close()


def test_prune_forgets_only_old_delivered_reports(tmp_path: Path) -> None:
    box = Outbox(tmp_path / "o.db")
    a, b, _ = box.add([item(1), item(2), item(3)], now=T0)
    box.settle([a.seq], [], now=T0)
    box.settle([b.seq], [], now=T0 + 100)
    assert box.prune(keep_s=50, now=T0 + 120) == 1
    c = box.counts()
    assert (c["pending"], c["delivered"]) == (1, 1)
    box.close()


def test_backoff_doubles_up_to_its_cap_and_resets() -> None:
    b = Backoff(0.2, 1.0)
    assert [b.fail() for _ in range(5)] == [0.2, 0.4, 0.8, 1.0, 1.0]
    b.reset()
    assert b.fail() == 0.2
    many = Backoff(0.1, 5.0)
    assert max(many.fail() for _ in range(2000)) == 5.0, "no overflow after many failures"


def _ack(report_id: str, stored: bool = True) -> GetReply:
    ack = IngestAck(header=Header(stamp=T0), report_id=report_id, stored=stored)
    return GetReply("sar/center/ingest", ack, None, encode(ack), "")


def test_only_an_ack_for_this_report_counts_as_delivered() -> None:
    assert _judge([_ack("r1-00000001")], "r1-00000001") is None
    assert _judge([], "r1-00000001") == ("link", "no reply (center unreachable or timed out)")
    why, text = _judge([_ack("r1-00000002")], "r1-00000001")  # type: ignore[misc]
    assert why == "refused" and "unexpected reply IngestAck" in text
    assert _judge([_ack("r1-00000001", stored=False)], "r1-00000001")[0] == "refused"  # type: ignore[index]
    err = GetReply(None, None, '{"error": "report refused: bad"}', b"", "application/json")
    assert _judge([err], "r1-00000001") == ("refused", '{"error": "report refused: bad"}')
    assert _judge([err, _ack("r1-00000001")], "r1-00000001") is None, "one good ack is enough"


def test_settings_default_outbox_is_per_robot() -> None:
    assert UplinkSettings.build({"robot_id": "r7"}).outbox() == Path(".sarbot/outbox-r7.db")
    assert UplinkSettings.build({"outbox_path": "/x/o.db"}).outbox() == Path("/x/o.db")


def test_outbox_cli_text_and_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "o.db"
    box = Outbox(path)
    first, *_ = box.add([item(i) for i in range(3)])
    box.settle([first.seq], [])
    box.close()
    assert outbox_cli(["--path", str(path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert (out["pending"], out["delivered"], out["path"]) == (2, 1, str(path))
    assert outbox_cli(["--path", str(path)]) == 0
    text = capsys.readouterr().out
    assert "pending    2" in text and "delivered  1" in text
    assert outbox_cli(["--path", str(tmp_path / "missing.db")]) == 1
    assert "no outbox at" in capsys.readouterr().err


def test_a_real_report_payload_round_trips_through_the_outbox(tmp_path: Path) -> None:
    r = Report(header=Header(stamp=T0), report_id="r1-00000042", kind="victim", image=b"\xff" * 100_000)
    box = Outbox(tmp_path / "o.db")
    (e,) = box.add([(r.report_id, r.kind, encode(r))])
    assert box.payload(e.seq) == encode(r)
    box.close()
