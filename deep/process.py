"""Process-wide settings, applied once at the process entry points (``ramu`` CLI, sweep workers,
benchmarks) rather than by the library objects they serve."""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
import time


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


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity mask, e.g. under taskset or a container's cpuset)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def parse_proc_stat(text: str) -> tuple[int, int]:
    """(busy, total) jiffies of the aggregate "cpu" line of /proc/stat (idle and iowait count as idle)."""
    values = [int(v) for v in text.splitlines()[0].split()[1:]]
    idle = values[3] + (values[4] if len(values) > 4 else 0)
    total = sum(values[:8])  # user nice system idle iowait irq softirq steal (guest time is inside user)
    return total - idle, total


def busy_cpus(seconds: float = 0.25) -> float:
    """How many CPUs other processes keep busy, sampled from /proc/stat over ``seconds`` (0 where
    there is no /proc/stat)."""
    try:
        with open("/proc/stat") as f:
            busy0, total0 = parse_proc_stat(f.read())
        time.sleep(seconds)
        with open("/proc/stat") as f:
            busy1, total1 = parse_proc_stat(f.read())
    except OSError:
        return 0.0
    return (busy1 - busy0) / max(total1 - total0, 1) * (os.cpu_count() or 1)


def threads_for(usable: int, busy: float) -> int:
    """Torch threads for one process: the usable CPUs that other work does not already keep busy, at
    least one. Threads beyond the idle cores spin against the other processes: measured 1.67 against
    29.4 updates/s for the README's job beside one busy job on 2 cores (benchmarks/README.md)."""
    return max(1, min(usable, usable - round(busy)))


def default_threads() -> tuple[int, str]:
    """(threads, why) for a process that was given no thread count."""
    usable, busy = usable_cpus(), busy_cpus()
    return threads_for(usable, busy), f"{usable} usable CPU(s), {busy:.1f} kept busy by other processes"
