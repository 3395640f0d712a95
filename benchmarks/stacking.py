"""Whole training runs with stacked seeds: ``train`` of K seeds in one process against the same K
seeds trained one after the other, on a real task (collection, normalisers, updates, logs,
checkpoints included), and the memory each member costs.

    .venv/bin/python benchmarks/stacking.py [--members 1 5] [--steps 1500] [--task walker_walk]
        [--block 500] [--precision bf16] [--compile] [--threads 2] [--device cuda] [--quick]

Every measurement runs in a fresh subprocess (its own peak RSS, no shared caches). Per K it prints,
in the steady state (the blocks after the first update block, which holds the compile), the
aggregate environment steps/s (K x steps collected and as many updates, per second of wall time)
and the aggregate updates/s of the update phases (from blocks.csv); the whole wall time including
start-up and compile; and the process's peak RSS. Then the measured RSS of a filled 1e6-transition replay buffer of the task
(what dominates a member's memory at the paper's scale). ``--quick``: tiny networks (for the test).
"""

from __future__ import annotations

import argparse
import csv
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def one(args: argparse.Namespace) -> dict:
    """Train ``args.k`` seeds (stacked, or one after the other with --sequence) and report timings."""
    import torch

    from deep.run.train import RunConfig, train

    torch.set_num_threads(args.threads)
    small = {"hidden": 32, "batch_size": 32, "action_samples": 4} if args.quick else {}
    configs = [RunConfig(args.task, algo="ramu", steps=args.steps, initial_steps=args.initial_steps, block=args.block,
                         checkpoint_every=10**9, buffer_size=args.steps, seed=s, precision=args.precision,
                         compile=args.compile, threads=args.threads, device=args.device, **small)
               for s in range(args.k)]  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        dirs = [Path(tmp) / f"seed{c.seed}" for c in configs]
        start = time.perf_counter()
        if args.sequence:
            for config, run_dir in zip(configs, dirs):
                train(config, run_dir, progress=False)
        else:
            train(configs, dirs, progress=False)
        wall = time.perf_counter() - start
        # Steady state: the blocks after the first update block (which includes the compile, if any).
        steady_seconds, steady_steps, update_seconds, updates = 0.0, 0, 0.0, 0
        for run_dir in dirs if args.sequence else dirs[:1]:
            rows = [r for r in csv.DictReader(open(run_dir / "blocks.csv"))]
            first_update = next(i for i, r in enumerate(rows) if int(r["updates"]))
            steady = rows[first_update + 1 :]
            steady_seconds += float(steady[-1]["wall_time"]) - float(rows[first_update]["wall_time"])
            steady_steps += int(steady[-1]["step"]) - int(rows[first_update]["step"])
            updates += sum(int(r["updates"]) for r in steady)
            update_seconds += sum(int(r["updates"]) / float(r["updates_per_s"]) for r in steady)
    per_process = 1 if args.sequence else args.k
    return {"wall": wall, "steady_env_steps_per_s": per_process * steady_steps / steady_seconds,
            "steady_updates_per_s": per_process * updates / update_seconds,
            "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}  # fmt: skip


def buffer_rss_mb(task: str, transitions: int = 1_000_000) -> float:
    """Measured RSS growth of one filled replay buffer of ``transitions`` (float32 layout)."""
    import torch

    from deep import envs
    from deep.agent.replay import ReplayBuffer

    env = envs.make(task)
    before = current_rss_mb()
    buffer = ReplayBuffer(transitions, env.observation_space.shape[0], env.action_space.shape[0], torch.device("cpu"))
    for tensor in buffer.data.values():
        tensor.fill_(1.0)  # touch every page
    return current_rss_mb() - before


def current_rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--members", type=int, nargs="+", default=[1, 5])
    parser.add_argument("--steps", type=int, default=2000, help="environment steps per run")
    parser.add_argument("--initial-steps", type=int, default=500)
    parser.add_argument("--block", type=int, default=500, help="steps (and updates) per block")
    parser.add_argument("--task", default="walker_walk")
    parser.add_argument("--precision", default="bf16")
    parser.add_argument("--compile", action="store_true")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--quick", action="store_true", help="tiny networks (for the test of this script)")
    parser.add_argument("--k", type=int, help=argparse.SUPPRESS)  # one measurement (subprocess)
    parser.add_argument("--sequence", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.k is not None:
        print(json.dumps(one(args)))
        return
    print(f"{args.task}, {args.steps} steps per run ({args.initial_steps} before updates), {args.precision}"
          f"{' compiled' if args.compile else ''}, {args.threads} threads")  # fmt: skip
    base = [sys.executable, __file__, *sys.argv[1:]]
    for k in args.members:
        results = {}
        for sequence in (False, True) if k > 1 else (False,):
            cmd = [*base, "--k", str(k), *(["--sequence"] if sequence else [])]
            done = subprocess.run(cmd, capture_output=True, text=True, check=True)
            results[sequence] = json.loads(done.stdout.strip().splitlines()[-1])
        stacked = results[False]
        line = (f"K = {k} stacked: {stacked['steady_env_steps_per_s']:6.1f} env steps/s and "
                f"{stacked['steady_updates_per_s']:5.2f} updates/s aggregate (steady), {stacked['wall']:6.1f} s in all, "
                f"peak RSS {stacked['rss_mb']:.0f} MB")  # fmt: skip
        if k > 1:
            seq = results[True]
            line += (f"; {k} single runs in sequence: {seq['steady_env_steps_per_s']:6.1f} env steps/s, "
                     f"{seq['steady_updates_per_s']:5.2f} updates/s, {seq['wall']:6.1f} s in all "
                     f"(stacked {seq['wall'] / stacked['wall']:.2f}x faster in all)")  # fmt: skip
        print(line, flush=True)
    transitions = 10_000 if args.quick else 1_000_000
    print(f"RSS of one filled {transitions:,}-transition {args.task} buffer: {buffer_rss_mb(args.task, transitions):.0f} MB")


if __name__ == "__main__":
    main()
