"""Whole-sweep wall time of N cartpole runs (one study, N seeds) under each placement, one after the
other on this machine: ``ramu sweep``'s rule (no flags), sequential (one process at a time on all
usable CPUs), stacked (all N seeds in one process on all usable CPUs) and, for reference, the
previous default (1 thread per process, CPUs // 1 side by side). Paper shapes, MPO, float32 eager,
``--updates`` updates per run after 1,000 initial steps; the evaluation is minimal (1 episode on 1
environment) so that the training dominates.

    python benchmarks/placement.py --runs 1 2 4 6 --updates 200

Each sweep is a fresh ``python -m deep.studies.sweep`` into a new directory; its placement line is printed.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from deep.run.process import usable_cpus

STUDY = """name = "placement"
tasks = ["cartpole_swingup"]
algos = ["mpo"]
seeds = {runs}
steps = {steps}
[train]
initial_steps = 1000
block = {updates}
checkpoint_every = 1000000
{small}[evaluate]
episodes = 1
grid = 1
max_steps = 100
"""


def placements(runs: int, cpus: int) -> dict[str, list[str]]:
    return {
        "rule": [],
        "sequential": ["--workers", "1", "--num-cpus", str(cpus)],
        "stacked": ["--workers", "1", "--num-cpus", str(cpus), "--seeds-per-process", str(runs)],
        "1 thread each": ["--num-cpus", "1", "--workers", str(cpus)],
    }


def timed_sweep(study: Path, out: Path, flags: list[str]) -> tuple[float, str]:
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "deep.studies.sweep", str(study), "--out", str(out), "--no-progress", *flags],
                          capture_output=True, text=True)  # fmt: skip
    seconds = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"sweep failed ({' '.join(flags)}):\n{done.stderr[-2000:]}")
    line = next((x for x in done.stdout.splitlines() if "placement:" in x), "")
    return seconds, line.removeprefix("ramu sweep: ")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, nargs="+", default=[1, 2, 4, 6])
    parser.add_argument("--updates", type=int, default=200, help="updates per run (one block)")
    parser.add_argument("--only", nargs="*", default=None, help="placements to time (default all)")
    parser.add_argument("--small", action="store_true", help="tiny networks (a check that the script runs)")
    args = parser.parse_args(argv)
    cpus = usable_cpus()
    print(f"{cpus} usable CPUs; {os.uname().machine}")
    with tempfile.TemporaryDirectory() as tmp:
        for runs in args.runs:
            study = Path(tmp) / f"placement{runs}.toml"
            small = "hidden = 16\nbatch_size = 16\naction_samples = 4\n" if args.small else ""
            study.write_text(STUDY.format(runs=runs, steps=1000 + args.updates, updates=args.updates, small=small))
            results = {}
            for name, flags in placements(runs, cpus).items():
                if args.only and name not in args.only:
                    continue
                results[name] = timed_sweep(study, Path(tmp) / f"{runs}-{name.replace(' ', '-')}", flags)
                print(f"  N = {runs}, {name}: {results[name][0]:.1f} s  [{results[name][1]}]", flush=True)
            base = results.get("rule", (float("nan"),))[0]
            print(f"N = {runs}: " + ", ".join(f"{name} {s:.1f} s ({s / base:.2f}x the rule's)"
                                              for name, (s, _) in results.items()), flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
