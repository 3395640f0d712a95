"""Benchmark deep.envs against stock dm_control.

1. Steps per second of each task through our Gymnasium env and through stock dm_control, on the
   same trajectory: same seed, same random actions, and stock put into our initial state (for the
   quadruped our yaw-only start differs from stock's), so both simulate identical physics. Ours and
   stock alternate episode by episode; the table reports the best repeat (least disturbed by other
   load) and the median ratio. Target: overhead <= 10% on walker and quadruped.
2. Cost of a cached perturbation switch at reset (two grid values, alternated) relative to one
   episode's wall time (1000 steps). Target: < 1%. Shown: the switching reset vs a same-value
   reset, the cache lookup that is the switch itself, and a cache miss (one XML compile).

Run: .venv/bin/python benchmarks/envs.py [--repeats 7] [--tasks walker_walk ...]
"""

from __future__ import annotations

import argparse
import gc
import importlib
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from deep import envs  # noqa: E402  (first: its GLFW warning filter precedes dm_control's import)
from deep.envs.tasks import EPISODE_STEPS  # noqa: E402

suite = importlib.import_module("dm_control.suite")


def timed(fn) -> float:
    """Wall time of ``fn()`` in seconds with the garbage collector paused (as timeit does)."""
    gc.disable()
    try:
        start = time.perf_counter()
        fn()
        return time.perf_counter() - start
    finally:
        gc.enable()


def episode_pair(task: str, seed: int):
    """Our env and stock dm_control reset into the same initial state, plus shared actions."""
    spec = envs.TASKS[task]
    ours = envs.make(task, seed=seed)
    stock = suite.load(spec.domain, spec.task, task_kwargs={"random": seed})
    ours.reset()
    stock.reset()
    with stock.physics.reset_context():
        stock.physics.set_state(ours.physics.get_state())
    rng = np.random.default_rng(seed)
    actions32 = rng.uniform(
        ours.action_space.low, ours.action_space.high, (EPISODE_STEPS, ours.action_space.shape[0])
    )
    actions32 = actions32.astype(np.float32)
    return ours, stock, actions32, actions32.astype(np.float64)


def step_rates(task: str, repeats: int) -> dict:
    """Steps/s of ours and stock over ``repeats`` alternating 1000-step episodes."""
    ours_times, stock_times, identical = [], [], True
    for seed in range(repeats):
        ours, stock, actions32, actions64 = episode_pair(task, seed)
        our_rewards, stock_rewards = [], []
        ours_times.append(timed(lambda: [our_rewards.append(ours.step(a)[1]) for a in actions32]))  # noqa: B023
        stock_times.append(timed(lambda: [stock_rewards.append(stock.step(a).reward) for a in actions64]))  # noqa: B023
        identical &= our_rewards == stock_rewards
    ratios = [o / s for o, s in zip(ours_times, stock_times, strict=True)]
    return {
        "ours": EPISODE_STEPS / min(ours_times),
        "stock": EPISODE_STEPS / min(stock_times),
        "best_ratio": min(ours_times) / min(stock_times),
        "median_ratio": statistics.median(ratios),
        "identical": identical,
        "episode_s": min(ours_times),
    }


def switch_cost(task: str, repeats: int, episode_s: float) -> dict:
    """Reset time with a cached perturbation switch vs without, relative to one episode.

    The quadruped's reset itself is slow (dm_control's search for a non-contacting start height
    re-runs mj_forward ~50 times), so both the whole reset and the switch's extra are reported.
    """
    spec = envs.TASKS[task]
    a, b = spec.test.at(spec.test.grid[5]), spec.test.at(spec.test.grid[15])
    env = envs.make(task, seed=0)
    for values in (a, b):  # warm the cache
        env.reset(options={"perturbation": values})
    misses = env.cache_info["misses"]
    same, switch, lookup = [], [], []
    for i in range(repeats * 5):
        same.append(timed(lambda: env.reset(options={"perturbation": b})))
        switch.append(timed(lambda i=i: env.reset(options={"perturbation": (a, b)[i % 2]})))
        lookup.append(timed(lambda i=i: env._cache.get((a, b)[i % 2])))
    assert env.cache_info["misses"] == misses, "a cached value was recompiled"
    miss_s = timed(lambda: env.reset(options={"perturbation": spec.test.at(spec.test.grid[1])}))
    switch_s, same_s = statistics.median(switch), statistics.median(same)
    return {
        "reset_same_ms": same_s * 1e3,
        "reset_switch_ms": switch_s * 1e3,
        "lookup_us": statistics.median(lookup) * 1e6,
        "lookup_pct": 100 * statistics.median(lookup) / episode_s,
        "diff_pct": 100 * (switch_s - same_s) / episode_s,
        "reset_pct": 100 * switch_s / episode_s,
        "miss_ms": miss_s * 1e3,
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7, help="episodes per task and implementation")
    parser.add_argument("--tasks", nargs="+", default=list(envs.TASKS), choices=list(envs.TASKS))
    args = parser.parse_args(argv)

    print(f"step throughput, {args.repeats} alternating episodes of {EPISODE_STEPS} steps each")
    print(
        f"{'task':18} {'stock steps/s':>13} {'ours steps/s':>13} {'best ratio':>10} {'median ratio':>12}  same traj"
    )
    rates = {}
    for task in args.tasks:
        r = rates[task] = step_rates(task, args.repeats)
        print(
            f"{task:18} {r['stock']:13.0f} {r['ours']:13.0f} {r['best_ratio']:10.3f} {r['median_ratio']:12.3f}"
            f"  {'yes' if r['identical'] else 'NO'}"
        )
    print("\ncached perturbation switch at reset (test-grid values 5 and 15 alternated; medians)")
    header = (
        "task",
        "reset ms",
        "switch-reset ms",
        "difference",
        "lookup us",
        "lookup",
        "whole reset",
        "miss ms",
    )
    print("{:18} {:>9} {:>15} {:>10} {:>9} {:>8} {:>11} {:>8}".format(*header))
    for task in args.tasks:
        s = switch_cost(task, args.repeats, rates[task]["episode_s"])
        print(
            f"{task:18} {s['reset_same_ms']:9.3f} {s['reset_switch_ms']:15.3f} {s['diff_pct']:9.3f}%"
            f" {s['lookup_us']:9.1f} {s['lookup_pct']:7.4f}% {s['reset_pct']:10.3f}% {s['miss_ms']:8.1f}"
        )
    print(
        "difference = switch-reset minus same-value reset; lookup = the cached switch itself (cache hit);\n"
        "whole reset = a switching reset incl. dm_control's own initial-state work; all % of one\n"
        "1000-step episode of that task. miss = a reset with a value not seen before (XML compile)."
    )


if __name__ == "__main__":
    main()
