"""``sarbot replay SOURCE [--robot R] [--speed X] [--loop] [--start S] [--duration D] [--skip-bad]``."""

from __future__ import annotations

import argparse
import sys

from common.connect import SETUP_ERRORS, add_wait_argument, setup_failure, wait_for_router
from services.replay.service import ReplaySettings, run


def parser() -> argparse.ArgumentParser:
    p = ReplaySettings.parser(prog="sarbot replay", description=(
        "Inject a whole recording (KITTI object folder, KITTI raw drive, CARMEN log, MCAP made by "
        "'sarbot record', sim:SCENE.yaml) in its recorded order and timing, for one robot id."))
    p.add_argument("source_arg", nargs="?", metavar="SOURCE", default=argparse.SUPPRESS,
                   help="what to replay (same as --source)")
    p.add_argument("--robot", dest="robot_id", default=argparse.SUPPRESS,
                   help="robot id of the replayed streams (same as --robot-id)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    add_wait_argument(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(sys.argv[1:] if argv is None else argv)
    if "source_arg" in args:
        args.source = args.source_arg
    try:
        settings = ReplaySettings.from_args(args, service="replay")
        wait_for_router(settings, args.wait, "sarbot replay")
    except SETUP_ERRORS as exc:
        return setup_failure(exc)
    return run(settings, as_json=args.json)


if __name__ == "__main__":
    raise SystemExit(main())
