"""Watch running processes from outside, without touching them: every ``--every`` seconds, append
one row per process to a CSV (its CPU seconds, page faults, resident memory, threads, context
switches, from /proc/PID/stat and /proc/PID/status) and the machine's steal time (the share of CPU
time the hypervisor gave to other guests, from /proc/stat).

Made for long runs (a study's workers): a slowdown within a process shows as a change in what one
CPU-second of it does (faults, memory, involuntary switches) next to its blocks.csv rates, and a
noisy host shows as steal. Linux only.

    python benchmarks/watch.py PID [PID ...] --every 60 --out watch.csv
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import time
from pathlib import Path

from deep.run.process import cpu_times

FIELDS = ("time", "pid", "cpu_s", "minflt", "majflt", "rss_mb", "threads", "voluntary_switches",
          "involuntary_switches", "machine_steal_share")  # fmt: skip
TICKS = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def read_process(pid: int) -> dict | None:
    """One process's counters, or None if it has ended (a zombie, not yet reaped, has ended)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        status = Path(f"/proc/{pid}/status").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return None
    fields = stat[stat.rindex(")") + 2:].split()  # after "pid (comm) ": field 3 of proc(5) is fields[0]
    minflt, majflt, utime, stime = int(fields[7]), int(fields[9]), int(fields[11]), int(fields[12])
    values = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
    if "VmRSS" not in values:
        return None
    return {
        "pid": pid, "cpu_s": (utime + stime) / TICKS, "minflt": minflt, "majflt": majflt,
        "rss_mb": int(values["VmRSS"].split()[0]) / 1024, "threads": int(values["Threads"]),
        "voluntary_switches": int(values["voluntary_ctxt_switches"]),
        "involuntary_switches": int(values["nonvoluntary_ctxt_switches"]),
    }  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("pids", type=int, nargs="+")
    parser.add_argument("--every", type=float, default=60.0, help="seconds between samples")
    parser.add_argument("--out", type=Path, required=True, help="CSV to append to")
    args = parser.parse_args(argv)
    new = not args.out.exists()
    with open(args.out, "a", newline="") as f:
        writer = csv.DictWriter(f, FIELDS)
        if new:
            writer.writeheader()
        previous = cpu_times()
        while True:
            now = cpu_times()
            share = (now.steal - previous.steal) / max(now.total - previous.total, 1)
            previous = now
            rows = [r for r in map(read_process, args.pids) if r is not None]
            if not rows:
                return 0
            for row in rows:
                writer.writerow({"time": round(time.time(), 1), **row, "machine_steal_share": round(share, 4)})
            f.flush()
            time.sleep(args.every)


if __name__ == "__main__":
    sys.exit(main())
