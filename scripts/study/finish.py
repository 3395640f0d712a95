"""A study's steps after its sweep, by its plan (docs/results.md): the extension rule, then the
evaluations the plan adds. Run the pinned clone's own copy of this script with the clone's interpreter,
so that every decision and number is the pinned code's (``deep.studies.report.crpo_tail`` and
``PAST_EARLY_PHASE``, the functions ``ramu report`` reads CRPO's phase with; a clone pinned before
deep/'s sub-packages has a copy that imports them from their old modules):

    cd /work/study-NAME && .venv/bin/python scripts/study/finish.py runs/NAME \\
        --extension 30000 --cap 390000 [--range 0.5 1.5 --range-out stress]

1. **Extension.** Per task and seed, the runs of every algorithm (one each; their spec.json says
   which) are extended together while any of them is not past CRPO's early phase (reward share of
   its last 3 blocks below 0.5): ``--extension`` steps at a time, never past ``--cap``. The training
   is ``ramu train --resume RUN --steps N --threads 1``, the seed's runs side by side, one thread each.
   Where extending stops, runs longer than the sweep's length are evaluated again with the sweep's
   evaluation settings (their spec.json), into RUN/eval (``--force``: the planned length's evaluation is
   kept beside it, evaluation.*.previous-UTC).
2. **Another range** (``--range LOW HIGH``): every run's final policy evaluated again with the
   sweep's settings but the test parameter's values over [LOW, HIGH], into RUN/``--range-out``.

It can be killed at any point and rerun with the same command: a run's length is the one its
config.json records, and a run behind it is resumed to it; an evaluation is skipped when
extensions.csv records it at the run's current length (or, for the primary one at the planned
length, the sweep's done.json does). Every train and evaluate appends a row to SWEEP/extensions.csv
(run, action, from and to step, UTC start and end, wall time, exit status, commit, CPU) and writes
its output to SWEEP/extensions/. ``--dry-run`` prints the decisions and runs nothing.
"""

from __future__ import annotations

import argparse
import csv
import datetime
import json
import os
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

from deep.io import append_row
from deep.run.hardware import cpu
from deep.studies.report import PAST_EARLY_PHASE, crpo_tail, read_blocks
from deep.studies.sweep import checkpoint_step

LOG = "extensions.csv"
COLUMNS = ("run", "action", "from_step", "to_step", "start_utc", "end_utc", "wall_s", "exit", "commit", "cpu")


def utc() -> str:
    return datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def length(run: Path) -> int:
    return int(json.loads((run / "config.json").read_text())["steps"])


def reward_share(run: Path) -> float | None:
    tail = crpo_tail(read_blocks(run))
    return None if tail is None else tail[0]


def past_early_phase(run: Path) -> bool:
    share = reward_share(run)
    return share is not None and share >= PAST_EARLY_PHASE


def log_rows(sweep: Path) -> list[dict]:
    path = sweep / LOG
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def logged(sweep: Path, run: Path, action: str, steps: int) -> bool:
    return any(r["run"] == run.name and r["action"] == action and int(r["to_step"]) == steps and r["exit"] == "0"
               for r in log_rows(sweep))  # fmt: skip


def side_by_side(sweep: Path, action: str, jobs: list[tuple[Path, list[str], int, int]]) -> None:
    """Run (run, command, from_step, to_step) jobs at once, one thread each; log each; stop on a failure."""
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    logs = sweep / "extensions"
    logs.mkdir(exist_ok=True)
    started = []
    for run, cmd, lo, hi in jobs:
        out = open(logs / f"{run.name}.{action}.log", "a")  # the child writes it until it ends
        started.append((run, subprocess.Popen(cmd, env=env, stdout=out, stderr=subprocess.STDOUT), lo, hi, utc(),
                        time.time()))  # fmt: skip
    failed = []
    for run, proc, lo, hi, start, t0 in started:
        rc = proc.wait()
        cpu_name = os.environ.get("STUDY_CPU") or cpu()[0]
        row = dict(zip(COLUMNS, (run.name, action, lo, hi, start, utc(), round(time.time() - t0), rc, commit, cpu_name)))
        append_row(sweep / LOG, COLUMNS, row)
        print(f"finish: {action} {run.name} {lo} -> {hi}: exit {rc} after {row['wall_s']} s", flush=True)
        if rc != 0:
            failed.append(f"{run.name} ({logs / f'{run.name}.{action}.log'})")
    if failed:
        sys.exit(f"finish: {action} failed for {', '.join(failed)}; nothing further was run")


def evaluate_flags(run: Path) -> list[str]:
    """The sweep's evaluation settings of this run (its spec.json) as ``ramu evaluate`` flags."""
    flags = []
    for name, value in json.loads((run / "spec.json").read_text())["evaluate"].items():
        flag = "--" + name.replace("_", "-")
        flags += ([flag] if value else []) if isinstance(value, bool) else [flag, str(value)]
    return flags


def extend_seed(sweep: Path, runs: list[Path], planned: int, args: argparse.Namespace) -> str:
    """Extend one seed's runs by the rule, then evaluate those longer than planned where that stops;
    returns where it stopped, and why."""
    goal = max(length(r) for r in runs)
    while True:
        behind = [r for r in runs if checkpoint_step(r) < goal]
        if behind:
            if args.dry_run:
                return f"would resume {', '.join(r.name for r in behind)} to {goal:,}"
            side_by_side(sweep, "train", [(r, [RAMU, "train", "--resume", str(r), "--steps", str(goal), "--threads", "1",
                                               "--no-progress"], checkpoint_step(r), goal) for r in behind])  # fmt: skip
        shares = ", ".join(f"{r.name} {_share(r)}" for r in runs)
        if all(past_early_phase(r) for r in runs):
            where = f"past CRPO's early phase at {goal:,} steps (reward share of the last 3 blocks: {shares})"
            break
        if goal >= args.cap:
            where = f"still in CRPO's early phase at the cap, {goal:,} steps (reward share: {shares})"
            break
        if args.dry_run:
            return f"would extend all to {min(goal + args.extension, args.cap):,} (reward share at {goal:,}: {shares})"
        goal = min(goal + args.extension, args.cap)
    stale = [r for r in runs if goal > planned and not logged(sweep, r, "evaluate", goal)]
    if stale and args.dry_run:
        return f"{where}; would evaluate {', '.join(r.name for r in stale)} there"
    if stale:
        side_by_side(sweep, "evaluate", [(r, [RAMU, "evaluate", str(r), *evaluate_flags(r), "--force", "--no-progress"], goal, goal)
                                         for r in stale])  # fmt: skip
    return where


def evaluate_range(sweep: Path, runs: list[Path], args: argparse.Namespace) -> str:
    """Evaluate every run's final policy over the other range, two at a time."""
    action = f"evaluate {args.range_out}"
    todo = [r for r in runs if not logged(sweep, r, action, length(r))]
    if args.dry_run:
        return f"would evaluate {len(todo)} of {len(runs)} runs over {args.range} into RUN/{args.range_out}"
    low, high = (str(v) for v in args.range)
    for i in range(0, len(todo), 2):
        side_by_side(sweep, action, [(r, [RAMU, "evaluate", str(r), *evaluate_flags(r), "--range", low, high, "--out",
                                          str(r / args.range_out), "--force", "--no-progress"], length(r), length(r))
                                     for r in todo[i : i + 2]])  # fmt: skip
    return f"{len(todo)} run(s) evaluated over {args.range} into RUN/{args.range_out}"


def _share(run: Path) -> str:
    share = reward_share(run)
    return "none" if share is None else f"{share:.2f}"


RAMU = str(Path(sys.executable).parent / "ramu")  # the pinned clone's CLI


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("sweep", type=Path)
    parser.add_argument("--extension", type=int, required=True, help="steps per extension (the plan's)")
    parser.add_argument("--cap", type=int, required=True, help="length no extension goes past (the plan's)")
    parser.add_argument("--range", type=float, nargs=2, metavar=("LOW", "HIGH"), help="the plan's other range")
    parser.add_argument("--range-out", default="stress", help="folder in each run for that evaluation")
    parser.add_argument("--dry-run", action="store_true")
    args = parser.parse_args()
    study = json.loads((args.sweep / "study.json").read_text())
    unfinished = [r for r in study["runs"] if not (args.sweep / "runs" / r / "done.json").exists()]
    if unfinished:
        sys.exit(f"finish: the sweep has not finished {', '.join(unfinished)}; run the sweep first")
    groups: dict[tuple[str, int], list[Path]] = defaultdict(list)
    for run_id in study["runs"]:
        train = json.loads((args.sweep / "runs" / run_id / "spec.json").read_text())["train"]
        groups[(train["task"], int(train["seed"]))].append(args.sweep / "runs" / run_id)
    for (task, seed), runs in groups.items():
        print(f"finish: {task} seed {seed}: {extend_seed(args.sweep, runs, study['steps'], args)}", flush=True)
    if args.range is not None:
        print(f"finish: {evaluate_range(args.sweep, [r for runs in groups.values() for r in runs], args)}", flush=True)


if __name__ == "__main__":
    main()
