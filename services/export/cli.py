"""``sarbot export foxglove|rerun|rosbag IN.mcap -o OUT``: a sarbot recording for other tools."""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from collections.abc import Callable
from pathlib import Path

from common.connect import writable_output
from common.datasets import DatasetError
from common.datasets.mcapio import mcap_files
from services.export.foxglove_out import ExportStats

FORMATS = ("foxglove", "rerun", "rosbag")
SUFFIX = {"foxglove": ".foxglove.mcap", "rerun": ".rrd", "rosbag": ".rosbag"}


def default_output(source: Path, fmt: str) -> Path:
    """``run.mcap`` → ``run.foxglove.mcap`` / ``run.rrd`` / ``run.rosbag`` (a folder) beside it."""
    stem = source.name.removesuffix(".mcap") if source.is_file() else source.name
    return source.with_name(stem + SUFFIX[fmt]) if source.is_file() else source / (stem + SUFFIX[fmt])


def exporter(fmt: str, storage: str = "sqlite3") -> Callable[[list[Path], Path], ExportStats]:
    """The writer of a format, imported only when used (rerun and rosbags load slowly)."""
    if fmt == "foxglove":
        from services.export.foxglove_out import export_foxglove
        return export_foxglove
    if fmt == "rerun":
        from services.export.rerun_out import export_rerun
        return export_rerun
    from services.export.rosbag_out import export_rosbag
    return lambda files, out: export_rosbag(files, out, storage)


def export(fmt: str, source: Path, output: Path, *, force: bool = False,
           storage: str = "sqlite3") -> ExportStats:
    """Check the paths, then convert; OSError/ValueError/DatasetError say what is wrong."""
    files = mcap_files(source)
    writable_output(output)
    if output.exists() and not force:
        raise OSError(f"{output} exists (give --force to replace it)")
    if output.exists():
        if output.is_dir():
            shutil.rmtree(output)
        else:
            output.unlink()
    output.parent.mkdir(parents=True, exist_ok=True)
    return exporter(fmt, storage)(files, output)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="sarbot export", description=__doc__.split("\n")[0])
    p.add_argument("format", choices=FORMATS)
    p.add_argument("source", type=Path,
                   help="MCAP recording made by 'sarbot record' (file, base name or folder)")
    p.add_argument("-o", "--output", type=Path, help="output file (.mcap, .rrd) or bag folder (rosbag)")
    p.add_argument("--storage", choices=("sqlite3", "mcap"), default="sqlite3", help="rosbag2 storage plugin")
    p.add_argument("--force", action="store_true", help="replace the output if it exists")
    p.add_argument("--json", action="store_true", help="print what was written as JSON")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    output = args.output or default_output(args.source, args.format)
    try:
        stats = export(args.format, args.source, output, force=args.force, storage=args.storage)
    except (DatasetError, OSError, ValueError) as exc:
        print(f"error: sarbot export {args.format}: {exc}", file=sys.stderr)
        return 2
    result = {"output": str(output), **stats.to_dict()}
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{output}: {result['messages']} messages on {len(stats.written)} topics"
              + (f"; left out {dict(stats.skipped)}" if stats.skipped else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
