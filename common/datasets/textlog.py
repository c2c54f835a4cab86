"""Line-oriented log files, plain or compressed: shared by the CARMEN, CSV and .dat readers."""

from __future__ import annotations

import bz2
import gzip
import io
import lzma
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, cast

from common.datasets import DatasetError


@dataclass(frozen=True, slots=True)
class Bad:
    """Input a reader could not use: ``where`` is ``file:line`` (or the file), ``reason`` why."""

    where: str
    reason: str

    @classmethod
    def of(cls, where: str, exc: BaseException) -> Bad:
        """From an error whose message may already start with the place (``file:line: ...``)."""
        msg = str(exc)
        if msg.startswith(where):
            head, sep, rest = msg.partition(": ")
            if sep:
                return cls(head, rest)
        return cls(where, msg)


def _opener(path: Path) -> Callable[[Path], BinaryIO]:
    """How to open ``path``: gzip/bzip2/xz are recognised by their magic bytes, not the suffix."""
    try:
        with path.open("rb") as f:
            magic = f.read(6)
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read log: {exc.strerror or exc}") from exc
    if magic[:2] == b"\x1f\x8b":
        return lambda p: cast(BinaryIO, gzip.GzipFile(p, "rb"))
    if magic[:3] == b"BZh":
        return lambda p: cast(BinaryIO, bz2.BZ2File(p, "rb"))
    if magic == b"\xfd7zXZ\x00":
        return lambda p: cast(BinaryIO, lzma.LZMAFile(p, "rb"))
    return lambda p: cast(BinaryIO, p.open("rb"))


def iter_lines(path: Path) -> Iterator[tuple[int, str] | Bad]:
    """``(line number, text)`` of each line; a truncated or corrupt compressed stream ends with
    one :class:`Bad` naming the line after the last one read, instead of raising.

    Undecodable bytes become U+FFFD, so a corrupt line fails its parser, not the whole read.
    """
    lineno = 0
    with _opener(path)(path) as raw, io.TextIOWrapper(raw, encoding="utf-8", errors="replace") as f:
        try:
            for lineno, line in enumerate(f, 1):  # noqa: B007 - lineno is used after the loop
                yield lineno, line
        except (EOFError, OSError, zlib.error, lzma.LZMAError) as exc:
            yield Bad(f"{path}:{lineno + 1}", f"file is truncated or corrupt ({exc})")
