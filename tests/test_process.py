"""Process settings: the thread count a `ramu train` picks from the CPUs it may use and what is busy."""

from __future__ import annotations

import pytest

from deep import process


@pytest.mark.parametrize("usable, busy, threads", [(2, 0.0, 2), (2, 0.9, 1), (2, 1.2, 1), (2, 2.0, 1),
                                                    (8, 2.6, 5), (1, 0.0, 1), (16, 0.4, 16)])  # fmt: skip
def test_threads_are_the_idle_usable_cpus_and_at_least_one(usable, busy, threads):
    assert process.threads_for(usable, busy) == threads


def test_proc_stat_counts_idle_and_iowait_as_idle():
    # cpu  user nice system idle iowait irq softirq steal guest guest_nice
    busy, total = process.parse_proc_stat("cpu  100 5 20 300 50 1 2 3 40 0\ncpu0 1 2 3 4\n")
    assert (busy, total) == (100 + 5 + 20 + 1 + 2 + 3, 481)


def test_busy_cpus_is_between_zero_and_the_cpu_count():
    import os

    assert 0.0 <= process.busy_cpus(0.05) <= (os.cpu_count() or 1) + 1e-9
