"""Keep the memory a scan frees for the next scan instead of handing it back to the kernel.

A LiDAR scan is processed with hundreds of temporary numpy arrays of 0.1–5 MB. glibc's
malloc serves blocks over its mmap threshold (128 KiB at start, raised only as large
blocks are freed) with fresh pages from the kernel and returns the top of the heap once
more than the trim threshold lies free there, so every scan faults the same pages in
again: 600–1,300 page faults a scan on the KITTI frames, about 2 ms of kernel time a scan
on this project's virtual machines, and an element-wise operation on a fresh 300 kB array
runs 4× slower than on a reused one. Fixing both thresholds keeps those pages in the
process (5 faults a scan); the cost is holding up to ``trim_threshold`` of freed memory
between scans.
"""

from __future__ import annotations

import ctypes
import ctypes.util

# glibc's mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3

MMAP_THRESHOLD = 16 * 2**20  # blocks up to this come from the heap, whose pages stay mapped
TRIM_THRESHOLD = 64 * 2**20  # free memory kept at the top of the heap


def keep_freed_memory(mmap_threshold: int = MMAP_THRESHOLD,
                      trim_threshold: int = TRIM_THRESHOLD) -> bool:
    """Set glibc's mmap and trim thresholds for this process; False where there is no
    glibc (musl, macOS) or it refuses, and nothing changes."""
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        mallopt = ctypes.CDLL(name).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, mmap_threshold)) and bool(
        mallopt(_M_TRIM_THRESHOLD, trim_threshold)
    )
