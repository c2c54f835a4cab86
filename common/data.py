"""Where the real, externally recorded data lives: one setting, ``SARBOT_DATA``."""

from __future__ import annotations

import os
from pathlib import Path

_DEFAULT = Path(__file__).resolve().parent.parent.parent / "shared" / "data"


def data_root() -> Path:
    """``$SARBOT_DATA``, or ``../shared/data`` beside the repository."""
    return Path(os.environ.get("SARBOT_DATA", str(_DEFAULT))).expanduser()
