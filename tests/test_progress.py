"""The shared progress helper: a line per tenth off a terminal, stages, a final line."""

from __future__ import annotations

import io

from common.progress import Progress, track


def test_track_off_a_terminal_prints_each_tenth_once_and_a_final_line() -> None:
    out = io.StringIO()
    assert list(track(range(25), "eval x", stream=out)) == list(range(25))
    lines = out.getvalue().splitlines()
    assert lines[0] == "eval x: 1/25 (4 %)" and lines[1] == "eval x: 3/25 (12 %)"
    assert lines[-2] == "eval x: 25/25 (100 %)"
    assert lines[-1].startswith("eval x: done 25 in ")
    assert len(lines) <= 12  # one per tenth (and the first step), not one per item


def test_stages_are_numbered() -> None:
    out = io.StringIO()
    p = Progress("models install", stream=out)
    p.stage(1, 2, "downloading")
    p.stage(2, 2, "converting")
    p.finish()
    lines = out.getvalue().splitlines()
    assert lines[:2] == ["models install: [1/2] downloading", "models install: [2/2] converting"]
    assert lines[2].startswith("models install: done in ")
