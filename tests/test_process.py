"""Process settings: the thread count a `ramu train` picks from the CPUs it may use and what is busy."""

from __future__ import annotations

import pytest

from deep.run import process


@pytest.mark.parametrize("usable, busy, threads", [(2, 0.0, 2), (2, 0.9, 1), (2, 1.2, 1), (2, 2.0, 1),
                                                    (8, 2.6, 5), (1, 0.0, 1), (16, 0.4, 16)])  # fmt: skip
def test_threads_are_the_idle_usable_cpus_and_at_least_one(usable, busy, threads):
    assert process.threads_for(usable, busy) == threads


def test_proc_stat_counts_idle_and_iowait_as_idle():
    # cpu  user nice system idle iowait irq softirq steal guest guest_nice
    times = process.parse_proc_stat("cpu  100 5 20 300 50 1 2 3 40 0\ncpu0 1 2 3 4\n")
    assert times == (100 + 5 + 20 + 1 + 2 + 3, 3, 481)


def test_busy_cpus_is_between_zero_and_the_cpu_count():
    import os

    assert 0.0 <= process.busy_cpus(0.05) <= (os.cpu_count() or 1) + 1e-9


def test_block_meter_counts_gc_time_page_faults_and_resident_memory():
    import gc
    import mmap
    import time

    meter = process.BlockMeter()
    try:
        before = meter.read()["rss_mb"]
        meter.start()
        size = 64 * 2**20
        pages = mmap.mmap(-1, size)  # anonymous: every page faults in once, on its first write
        for offset in range(0, size, mmap.PAGESIZE):
            pages[offset] = 1
        gc.disable()  # only the collection below (automatic ones would add their own time)
        try:
            cycles = [[] for _ in range(200_000)]
            for c in cycles:
                c.append(c)  # reference cycles: only the collector frees them
            del cycles
            began = time.perf_counter()
            gc.collect()
            collect_time = time.perf_counter() - began
        finally:
            gc.enable()
        read = meter.read()
        assert read["minor_faults"] >= 0.9 * size / mmap.PAGESIZE
        assert read["rss_mb"] >= before + 0.9 * size / 2**20
        assert 0.5 * collect_time <= read["gc_s"] <= collect_time
        assert 0.0 <= read["steal_share"] <= 1.0
        pages.close()
    finally:
        meter.close()
    assert meter._on_gc not in gc.callbacks
