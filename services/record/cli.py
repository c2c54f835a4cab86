"""``sarbot record KEYEXPR... -o FILE.mcap`` and ``sarbot info FILE...``."""

from __future__ import annotations

import argparse
import json
import sys

from common.connect import SETUP_ERRORS, add_wait_argument, setup_failure, wait_for_router, writable_output
from common.datasets import DatasetError
from common.datasets.mcapio import mcap_files, recording_info
from services.record.info import info_dict, info_table
from services.record.service import RecordSettings, run


def parser() -> argparse.ArgumentParser:
    p = RecordSettings.parser(prog="sarbot record", description=(
        "Record typed samples of key expressions into MCAP (msgpack messages, each described by "
        "its wire JSON Schema, docs/formats/mcap.md), one channel per key, rotating by size or duration."))
    p.add_argument("keys_arg", nargs="*", metavar="KEYEXPR", help="key expressions, e.g. 'sar/r1/**'")
    p.add_argument("-o", dest="output", default=argparse.SUPPRESS, help="output file (same as --output)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    add_wait_argument(p)
    return p


def main(argv: list[str] | None = None) -> int:
    """``sarbot record``: record until Ctrl-C (or ``--duration``/``--max-messages``)."""
    args = parser().parse_args(sys.argv[1:] if argv is None else argv)
    args.keys = [*getattr(args, "keys", []), *args.keys_arg]
    try:
        settings = RecordSettings.from_args(args, service="record")
        writable_output(settings.output)  # before waiting: a typo fails at once
        wait_for_router(settings, args.wait, "sarbot record")
    except SETUP_ERRORS as exc:
        return setup_failure(exc)
    return run(settings, as_json=args.json)


def info(argv: list[str] | None = None) -> int:
    """``sarbot info``: keys, kinds, counts, bytes, duration and rates of recordings."""
    p = argparse.ArgumentParser(prog="sarbot info", description=info.__doc__)
    p.add_argument("files", nargs="+", metavar="FILE", help="MCAP file, base name of its parts, or a folder")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    rc = 0
    for source in args.files:
        try:
            result = recording_info(mcap_files(source))
        except DatasetError as exc:
            print(f"error: {exc}", file=sys.stderr)
            rc = 2
            continue
        if result.errors:
            rc = max(rc, 1)
        if args.json:
            print(json.dumps(info_dict(result)))
        else:
            print(info_table(result))
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
