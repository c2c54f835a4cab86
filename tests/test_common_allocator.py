"""The allocator setting keeps freed pages mapped (run in a child: it changes the process)."""

from __future__ import annotations

import platform
import subprocess
import sys

import pytest

_CHILD = """
import resource, sys
import numpy as np
from common.allocator import keep_freed_memory
if sys.argv[1] == "on" and not keep_freed_memory():
    raise SystemExit(3)
def churn():
    # as in a scan: several temporaries of a few hundred kB alive at once, then all freed
    for _ in range(50):
        alive = [np.ones(2**17) for _ in range(8)]  # 8 x 1 MB
        del alive
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
churn()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _faults(mode: str) -> int:
    out = subprocess.run([sys.executable, "-c", _CHILD, mode], capture_output=True, text=True,
                         timeout=60, check=True)
    return int(out.stdout.strip())


@pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc",
                    reason="mallopt is glibc's")
def test_freed_blocks_stay_mapped() -> None:
    # by default the freed top of the heap goes back to the kernel and each round faults
    # its ~2,000 pages in again; kept, they are reused
    default, kept = _faults("off"), _faults("on")
    assert default > 20_000
    assert kept < default / 10
