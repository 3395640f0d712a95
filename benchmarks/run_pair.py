"""Two whole training runs side by side (a sweep's placement on two cores): two source trees, e.g. a
commit before a change and after it, each run the other's second process, compared over the blocks
that both ran at the same time.

    .venv/bin/python benchmarks/run_pair.py TREE_A TREE_B --out DIR [-- TRAIN ARGS...]

Each tree runs ``python -m deep train TRAIN ARGS --out DIR/<name> --no-progress`` from its own
directory with ``PYTHONPATH=<tree>`` and its own fresh Inductor cache (``DIR/cache-<name>``), both
started together with this interpreter; <name> is the tree's directory name (``a-``/``b-`` in front
when the two are the same). TRAIN ARGS default to the width-64 cartpole RAMU run of
benchmarks/README.md (20,000 steps, 1,000-step blocks, one thread, compiled, paper mode). Make the
trees with ``git worktree add --detach DIR COMMIT``.

Prints, per run: the steps with updates per second over the common window (after both runs' first
block with updates, which holds the compile, and before either ends), its updates/s per block there,
and its wall time. The figure compares the trees only within one pair: the host's speed moves
between pairs. Blocks need to be short against the window (1,000 steps at ~30-60 steps/s), or no
block lies inside it.
"""

from __future__ import annotations

import argparse
import csv
import os
import subprocess
import sys
import time
from pathlib import Path

DEFAULT_TRAIN = ("cartpole_swingup --algo ramu --hidden 64 --steps 20000 --block 1000 --threads 1 --compile "
                 "--fidelity paper").split()  # fmt: skip


def read_blocks(path: Path) -> list[dict[str, float]]:
    """A run's blocks.csv as rows of floats (the columns this script reads: step, updates_per_s, wall_time)."""
    with open(path) as f:
        return [{k: float(r[k]) if r[k] else float("nan") for k in ("step", "updates_per_s", "wall_time")}
                for r in csv.DictReader(f)]  # fmt: skip


def common_window(runs: dict[str, list[dict[str, float]]]) -> tuple[float, float, dict[str, dict[str, float]]]:
    """The window in which every run was past its first block with updates (row 1 of blocks.csv: the
    initial random steps are row 0) and none had ended, on the runs' own clocks (``wall_time``, from
    their start; the runs start together), and per run the blocks wholly inside it:
    (start s, end s, {name: {"steps", "seconds", "steps_per_s", "updates_per_s" (their min and max)}}).
    """
    if any(len(rows) < 3 for rows in runs.values()):
        raise ValueError("every run needs at least two blocks with updates (blocks.csv rows after the first)")
    start = max(rows[1]["wall_time"] for rows in runs.values())
    end = min(rows[-1]["wall_time"] for rows in runs.values())
    out = {}
    for name, rows in runs.items():
        inside = [(p, r) for p, r in zip(rows, rows[1:]) if p["wall_time"] >= start and r["wall_time"] <= end]
        if not inside:
            raise ValueError(f"no block of run {name!r} lies inside the common window {start:.0f}-{end:.0f} s: "
                             "use shorter blocks (--block)")  # fmt: skip
        steps = sum(r["step"] - p["step"] for p, r in inside)
        seconds = sum(r["wall_time"] - p["wall_time"] for p, r in inside)
        rates = [r["updates_per_s"] for _, r in inside]
        out[name] = {"steps": steps, "seconds": seconds, "steps_per_s": steps / seconds,
                     "updates_per_s_min": min(rates), "updates_per_s_max": max(rates)}  # fmt: skip
    return start, end, out


def main() -> None:
    argv = sys.argv[1:]
    train = list(DEFAULT_TRAIN)
    if "--" in argv:
        argv, train = argv[: argv.index("--")], argv[argv.index("--") + 1 :]
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("trees", nargs=2, type=Path, help="two source trees (git worktrees)")
    parser.add_argument("--out", type=Path, required=True, help="a new folder for the two runs")
    args = parser.parse_args(argv)
    trees = [t.resolve() for t in args.trees]
    for tree in trees:
        if not (tree / "deep" / "__init__.py").is_file():
            raise SystemExit(f"run_pair.py: {tree} is not a source tree of this project (no deep/__init__.py)")
    names = [t.name for t in trees]
    if names[0] == names[1]:
        names = [f"a-{names[0]}", f"b-{names[1]}"]
    if args.out.exists():
        raise SystemExit(f"run_pair.py: --out {args.out} exists; name a new folder")
    args.out.mkdir(parents=True)
    out = args.out.resolve()
    procs, started = [], time.perf_counter()
    for tree, name in zip(trees, names):
        env = {**os.environ, "PYTHONPATH": str(tree), "TORCHINDUCTOR_CACHE_DIR": str(out / f"cache-{name}")}
        log = open(out / f"{name}.log", "w")
        cmd = [sys.executable, "-m", "deep", "train", *train, "--out", str(out / name), "--no-progress"]
        procs.append((name, subprocess.Popen(cmd, cwd=tree, env=env, stdout=log, stderr=subprocess.STDOUT), log))
    print(f"run_pair.py: {' and '.join(names)} started side by side: {' '.join(train)}", flush=True)
    for name, proc, log in procs:
        if proc.wait() != 0:
            raise SystemExit(f"run_pair.py: {name} failed (exit {proc.returncode}); see {out / name}.log")
        log.close()
    print(f"run_pair.py: both ended after {time.perf_counter() - started:.0f} s")
    runs = {name: read_blocks(out / name / "blocks.csv") for name in names}
    start, end, rates = common_window(runs)
    for name in names:
        r = rates[name]
        print(f"{name}: {r['steps']:.0f} steps with updates in the common window {start:.0f}-{end:.0f} s: "
              f"{r['steps_per_s']:.1f} steps/s (updates/s per block {r['updates_per_s_min']:.1f}-"
              f"{r['updates_per_s_max']:.1f}); wall {runs[name][-1]['wall_time']:.0f} s")  # fmt: skip
    print(f"{names[1]} / {names[0]}: {rates[names[1]]['steps_per_s'] / rates[names[0]]['steps_per_s']:.2f}")


if __name__ == "__main__":
    main()
