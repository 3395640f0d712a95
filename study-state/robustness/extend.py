"""The plan's extension rule (docs/results.md, "Analysis plan", addendum of 2026-12-17), run after the
sweep has finished: a seed with a run not past CRPO's early phase is extended, both of its runs
together, 9,000 steps (3 blocks) at a time, until both are past it or both reach 127,000 steps. The
training is the plan's command from the pinned clone (``ramu train --resume RUN --steps N --threads 1``),
the seed's two runs side by side on one thread each (as the sweep ran them), and where extending stops
both are evaluated (``ramu evaluate RUN`` with the study's evaluation settings, from spec.json).

Run from the pinned clone, with its interpreter, so that the decision is the pinned code's
(deep.report.crpo_tail and PAST_EARLY_PHASE, the functions ``ramu report`` reads the phase with):

    cd /work/robustness-study && .venv/bin/python /work/main/study-state/robustness/extend.py runs/robustness

It can be killed at any point and rerun with the same command: each run's length is the one its
config.json records, and a run behind it is resumed to it. The phase is read from blocks.csv, so a
run is evaluated once, at the length where extending stops, unless extensions.csv records an
evaluation at that length (or, at the planned length, the sweep's done.json does). Every train and
evaluate gets a row in runs/robustness/extensions.csv (run, action, from and to step, UTC start and
end, wall time, exit status, commit, CPU: part.sh's STUDY_CPU, which carries cpuinfo's family and
model), its output goes to runs/robustness/extensions/, and ``--dry-run`` prints the decisions and
runs nothing.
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
from pathlib import Path

from deep.hardware import cpu
from deep.report import PAST_EARLY_PHASE, crpo_tail, read_blocks
from deep.sweep import checkpoint_step

EXTENSION, CAP = 9_000, 127_000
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


def evaluated_at(sweep: Path, run: Path, steps: int, planned: int) -> bool:
    if steps == planned and (run / "done.json").exists():
        return True
    return any(r["run"] == run.name and r["action"] == "evaluate" and int(r["to_step"]) == steps and r["exit"] == "0"
               for r in log_rows(sweep))  # fmt: skip


def side_by_side(sweep: Path, action: str, jobs: list[tuple[Path, list[str], int, int]]) -> None:
    """Run (run, command, from_step, to_step) jobs at once, one thread each; log each; stop on a failure."""
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    logs = sweep / "extensions"
    logs.mkdir(exist_ok=True)
    started = [(run, subprocess.Popen(cmd, env=env, stdout=open(logs / f"{run.name}.{action}.log", "a"), stderr=subprocess.STDOUT),
                lo, hi, utc(), time.time()) for run, cmd, lo, hi in jobs]  # fmt: skip
    failed = []
    for run, proc, lo, hi, start, t0 in started:
        rc = proc.wait()
        row = dict(
            zip(
                COLUMNS,
                (run.name, action, lo, hi, start, utc(), round(time.time() - t0), rc, commit, os.environ.get("STUDY_CPU") or cpu()[0]),
            )
        )
        path = sweep / LOG
        new = not path.exists()
        with open(path, "a", newline="") as f:
            w = csv.DictWriter(f, COLUMNS)
            if new:
                w.writeheader()
            w.writerow(row)
        print(f"extend: {action} {run.name} {lo} -> {hi}: exit {rc} after {row['wall_s']} s", flush=True)
        if rc != 0:
            failed.append(f"{run.name} ({logs / f'{run.name}.{action}.log'})")
    if failed:
        sys.exit(f"extend: {action} failed for {', '.join(failed)}; nothing further was run")


def evaluate_flags(run: Path) -> list[str]:
    """The sweep's evaluation settings of this run (its spec.json) as ``ramu evaluate`` flags."""
    flags = []
    for name, value in json.loads((run / "spec.json").read_text())["evaluate"].items():
        flag = "--" + name.replace("_", "-")
        flags += ([flag] if value else []) if isinstance(value, bool) else [flag, str(value)]
    return flags


def extend_seed(sweep: Path, runs: list[Path], planned: int, dry_run: bool, extension: int, cap: int) -> str:
    """Extend one seed's runs (one per algorithm) by the rule, then evaluate them where that stops (the
    phase is read from blocks.csv, so only the final length is evaluated); returns where, and why."""
    ramu = str(Path(sys.executable).parent / "ramu")  # the pinned clone's CLI
    goal = max(length(r) for r in runs)
    while True:
        behind = [r for r in runs if checkpoint_step(r) < goal]
        if behind:
            if dry_run:
                return f"would resume {', '.join(r.name for r in behind)} to {goal:,}"
            side_by_side(sweep, "train", [(r, [ramu, "train", "--resume", str(r), "--steps", str(goal), "--threads", "1",
                                               "--no-progress"], checkpoint_step(r), goal) for r in behind])  # fmt: skip
        shares = ", ".join(f"{r.name} {_share(r)}" for r in runs)
        if all(past_early_phase(r) for r in runs):
            where = f"past CRPO's early phase at {goal:,} steps (reward share of the last 3 blocks: {shares})"
            break
        if goal >= cap:
            where = f"still in CRPO's early phase at the cap, {goal:,} steps (reward share: {shares})"
            break
        if dry_run:
            return f"would extend both to {min(goal + extension, cap):,} (reward share at {goal:,}: {shares})"
        goal = min(goal + extension, cap)
    stale = [r for r in runs if not evaluated_at(sweep, r, goal, planned)]
    if stale and dry_run:
        return f"{where}; would evaluate {', '.join(r.name for r in stale)} there"
    if stale:
        evaluations = [
            (r, [ramu, "evaluate", str(r), *evaluate_flags(r), "--no-progress"], goal, goal) for r in stale
        ]
        side_by_side(sweep, "evaluate", evaluations)
    return where


def _share(run: Path) -> str:
    share = reward_share(run)
    return "none" if share is None else f"{share:.2f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("sweep", type=Path)
    parser.add_argument("--dry-run", action="store_true")
    parser.add_argument(
        "--extension", type=int, default=EXTENSION, help="steps per extension (the plan's 9,000)"
    )
    parser.add_argument(
        "--cap", type=int, default=CAP, help="length no extension goes past (the plan's 127,000)"
    )
    args = parser.parse_args()
    study = json.loads((args.sweep / "study.json").read_text())
    unfinished = [r for r in study["runs"] if not (args.sweep / "runs" / r / "done.json").exists()]
    if unfinished:
        sys.exit(f"extend: the sweep has not finished {', '.join(unfinished)}; run the sweep first")
    for task in study["tasks"]:
        for seed in study["seeds"]:
            runs = [args.sweep / "runs" / f"{task}__{algo}__seed{seed}" for algo in study["algos"]]
            print(
                f"extend: {task} seed {seed}: {extend_seed(args.sweep, runs, study['steps'], args.dry_run, args.extension, args.cap)}",
                flush=True,
            )


if __name__ == "__main__":
    main()
