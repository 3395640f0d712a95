"""Process-wide settings, applied once at the process entry points (``ramu`` CLI, sweep workers,
benchmarks) rather than by the library objects they serve."""

from __future__ import annotations

import ctypes
import ctypes.util
import sys


def keep_freed_memory() -> bool:
    """Ask glibc's malloc to serve every block from its heap and keep freed memory for reuse instead
    of returning it to the system.

    An update allocates and frees dozens of activation tensors of 1-21 MB per member (e.g. the
    E-step's (4, 5120, 256) hidden layers; K stacked members: K times as large). By default glibc
    serves such blocks with mmap and unmaps them on free (or trims the heap), so every update
    page-faults its working set in again: measured 19-24% of a single run's update on CPU, and
    38,000 page faults per update (-24% of the aggregate rate) for K = 5 stacked seeds, whose blocks
    exceed the 32 MiB that M_MMAP_THRESHOLD can be raised to (benchmarks/README.md). So: M_MMAP_MAX
    = 0 (no mmap'd blocks) and a large M_TRIM_THRESHOLD; the process then holds on to its peak
    working set (a few hundred MB per member for the paper's shapes). Process-wide and idempotent; a
    no-op (False) where the C library is not glibc.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    m_trim_threshold, m_mmap_max = -1, -4  # <malloc.h>
    return bool(mallopt(m_mmap_max, 0)) and bool(mallopt(m_trim_threshold, 2**30))
