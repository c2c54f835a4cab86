"""``sarbot record ... --foxglove``: record, then write the Foxglove copy beside the file.

Here, not in the record service, because the record service imports no other service; the
CLI composes them (tests/test_layers.py).
"""

from __future__ import annotations

import argparse
import sys

from common.datasets import DatasetError


def record(argv: list[str] | None = None) -> int:
    """``sarbot record`` with ``--foxglove``: after the recording, export it with Foxglove schemas."""
    from services.record.cli import main as record_main

    args = list(sys.argv[1:] if argv is None else argv)
    foxglove = "--foxglove" in args
    args = [a for a in args if a != "--foxglove"]
    if "-h" in args or "--help" in args:
        print("sarbot record also takes --foxglove: write OUT.foxglove.mcap (Foxglove schemas) beside "
              "the recording when it ends\n")
    rc = record_main(args)
    if rc != 0 or not foxglove:
        return rc
    from services.export.cli import default_output, export
    from services.record.service import RecordSettings

    output = RecordSettings.from_args(_parsed(args), service="record").output
    target = default_output(output, "foxglove")
    try:
        stats = export("foxglove", output, target, force=True)
    except (DatasetError, OSError, ValueError) as exc:
        print(f"error: sarbot record --foxglove: {exc}", file=sys.stderr)
        return 2
    print(f"foxglove: {target} ({sum(stats.written.values())} messages)", file=sys.stderr)
    return 0


def _parsed(args: list[str]) -> argparse.Namespace:
    """The record arguments parsed again (for the output path the recording used)."""
    from services.record.cli import parser

    parsed = parser().parse_args(args)
    parsed.keys = [*getattr(parsed, "keys", []), *parsed.keys_arg]
    return parsed
