"""The process and its machine: process-wide settings, applied once at the entry points (``ramu``
CLI, sweep workers, benchmarks) rather than by the library objects they serve; the CPUs it may use
and how busy they are; what a block of training costs it besides the work (``BlockMeter``)."""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import resource
import sys
import time
from typing import NamedTuple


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


def die_with_parent(parent_pid: int) -> bool:
    """Have the kernel SIGKILL this process when its parent (``parent_pid``) ends, however it ends
    (Linux prctl PR_SET_PDEATHSIG; a no-op, False, elsewhere), and end now if it already has: a sweep
    worker never trains unsupervised. A killed worker loses only the work since its last checkpoint."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        pr_set_pdeathsig = 1  # <linux/prctl.h>
        if libc.prctl(pr_set_pdeathsig, 9, 0, 0, 0) != 0:  # 9: SIGKILL
            return False
    except (OSError, AttributeError):
        return False
    if os.getppid() != parent_pid:  # the parent died before the signal was armed
        os._exit(1)
    return True


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity mask, e.g. under taskset or a container's cpuset)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


class CpuTimes(NamedTuple):
    """Jiffies of the aggregate "cpu" line of /proc/stat: busy (not idle or iowait), stolen by the
    hypervisor (time it ran other guests while this machine wanted the CPU), and in all."""

    busy: int
    steal: int
    total: int


def parse_proc_stat(text: str) -> CpuTimes:
    """The aggregate "cpu" line of /proc/stat's text (idle and iowait count as idle)."""
    values = [int(v) for v in text.splitlines()[0].split()[1:]]
    idle = values[3] + (values[4] if len(values) > 4 else 0)
    total = sum(values[:8])  # user nice system idle iowait irq softirq steal (guest time is inside user)
    return CpuTimes(total - idle, values[7] if len(values) > 7 else 0, total)


def cpu_times() -> CpuTimes:
    """The machine's CpuTimes now (all zero where there is no /proc/stat)."""
    try:
        with open("/proc/stat") as f:
            return parse_proc_stat(f.read())
    except OSError:
        return CpuTimes(0, 0, 0)


def busy_cpus(seconds: float = 0.25) -> float:
    """How many CPUs other processes keep busy, sampled from /proc/stat over ``seconds`` (0 where
    there is no /proc/stat)."""
    before = cpu_times()
    time.sleep(seconds)
    after = cpu_times()
    return (after.busy - before.busy) / max(after.total - before.total, 1) * (os.cpu_count() or 1)


def threads_for(usable: int, busy: float) -> int:
    """Torch threads for one process: the usable CPUs that other work does not already keep busy, at
    least one. Threads beyond the idle cores spin against the other processes: measured 1.67 against
    29.4 updates/s for the README's job beside one busy job on 2 cores (benchmarks/README.md)."""
    return max(1, min(usable, usable - round(busy)))


def default_threads() -> tuple[int, str]:
    """(threads, why) for a process that was given no thread count."""
    usable, busy = usable_cpus(), busy_cpus()
    return threads_for(usable, busy), f"{usable} usable CPU(s), {busy:.1f} kept busy by other processes"


def resident_mb() -> float:
    """This process's resident memory now (/proc/self/statm), or its peak where there is no /proc."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


class BlockMeter:
    """What the process did besides the work of a block, measured from ``start()`` to ``read()``:
    seconds in Python's garbage collector (``gc.callbacks``), minor page faults (getrusage), resident
    memory at the end, and the share of the machine's CPU time stolen by the hypervisor. These are
    blocks.csv's process columns: a rate that falls within a run shows there next to its likely
    causes (collections growing with the heap, the allocator faulting its pages in again, a noisy
    host). ``close()`` removes the gc hook."""

    FIELDS = ("gc_s", "minor_faults", "rss_mb", "steal_share")

    def __init__(self) -> None:
        self.gc_seconds, self._gc_began = 0.0, None
        gc.callbacks.append(self._on_gc)
        self.start()

    def _on_gc(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._gc_began = time.perf_counter()
        elif self._gc_began is not None:
            self.gc_seconds += time.perf_counter() - self._gc_began
            self._gc_began = None

    def start(self) -> None:
        self._gc0, self._faults0 = self.gc_seconds, resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        self._cpu0 = cpu_times()

    def read(self) -> dict[str, float]:
        cpu = cpu_times()
        return {
            "gc_s": self.gc_seconds - self._gc0,
            "minor_faults": resource.getrusage(resource.RUSAGE_SELF).ru_minflt - self._faults0,
            "rss_mb": resident_mb(),
            "steal_share": (cpu.steal - self._cpu0.steal) / max(cpu.total - self._cpu0.total, 1),
        }

    def close(self) -> None:
        if self._on_gc in gc.callbacks:
            gc.callbacks.remove(self._on_gc)
