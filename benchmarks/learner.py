"""Benchmark of the deep learner: updates/s of the RAMU and Safe RL updates, collection steps/s.

    .venv/bin/python benchmarks/learner.py [--threads 2] [--updates 60] [--repeats 3] [--steps 3000]
        [--precision fp32 bf16] [--estep-critic pessimistic first] [--algos ramu safe] [--compile]
        [--device cuda]

Update shapes are the paper's: batch 256, N = 20 E-step actions, n = 5 perturbed next states
(RAMU), twin reward and twin cost critics, 3x256 networks, walker_walk dimensions (obs 24,
actions 6). Every combination of --algos x --precision x --estep-critic is timed eager, and with
--compile also through torch.compile, all learners built first and timed interleaved repeat by
repeat (side by side in one process). The replay buffer holds random transitions (the update's
cost does not depend on the data). Collection runs the real walker_walk env with the training
Actor (policy forward per step, action sampling, transition bookkeeping); --steps 0 skips it.
Prints one line per measurement and a summary. On CUDA (--device cuda; about 3 minutes with
--compile) the timings synchronise the device before and after each measurement.
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import time

import numpy as np
import torch

from deep import envs
from deep.actor import Actor, Collector
from deep.learner import PRECISIONS, Hyperparameters, Learner, target_spec
from deep.networks import TWINS
from deep.replay import ReplayBuffer


def filled_buffer(obs_dim: int, action_dim: int, device: torch.device, rows: int = 20_000) -> ReplayBuffer:
    rng = np.random.default_rng(0)
    buffer = ReplayBuffer(rows, obs_dim, action_dim, device)
    buffer.extend({
        "obs": rng.normal(size=(rows, obs_dim)), "action": rng.uniform(-1, 1, (rows, action_dim)),
        "reward": rng.uniform(size=rows), "cost": rng.uniform(size=rows) < 0.1,
        "next_obs": rng.normal(size=(rows, obs_dim)), "not_done": np.ones(rows),
    })  # fmt: skip
    return buffer


def make_learner(
    algo: str, device: str, compile: bool, hp: Hyperparameters | None = None, obs_dim: int = 24, action_dim: int = 6
):
    """(learner, filled buffer, seconds of warm-up: 3 updates, which include the compile if any)."""
    hp = hp if hp is not None else Hyperparameters()
    learner = Learner(obs_dim, action_dim, target_spec(algo), hp, device, seed=0, compile=compile)
    buffer = filled_buffer(obs_dim, action_dim, learner.device)
    start = time.perf_counter()
    for _ in range(3):  # warm-up (allocator, MKL; Inductor's compile)
        learner.update(buffer.sample(hp.batch_size, learner.generator))
    learner.pop_metrics()
    return learner, buffer, time.perf_counter() - start


def updates_per_second(learner: Learner, buffer: ReplayBuffer, updates: int) -> float:
    cuda = learner.device.type == "cuda"
    if cuda:
        torch.cuda.synchronize()
    start = time.perf_counter()
    for _ in range(updates):
        learner.update(buffer.sample(learner.hp.batch_size, learner.generator))
    learner.pop_metrics()  # the one host sync per block
    if cuda:
        torch.cuda.synchronize()
    return updates / (time.perf_counter() - start)


def collection_steps_per_second(task: str, steps: int) -> tuple[float, float]:
    """(steps/s of Collector.collect with the Actor, steps/s of the bare env with a fixed action)."""
    env = envs.make(task)
    obs_dim, action_dim = env.observation_space.shape[0], env.action_space.shape[0]
    learner = Learner(obs_dim, action_dim, target_spec("ramu"), Hyperparameters(), "cpu", seed=0)
    collector = Collector(env, Actor(learner.nets.policy, seed=0), seed=0, gamma=0.99)
    collector.collect(100)
    start = time.perf_counter()
    collector.collect(steps)
    collect = steps / (time.perf_counter() - start)
    env.reset(seed=0)
    action = np.zeros(action_dim, np.float32)
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return collect, steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--updates", type=int, default=60, help="updates per measurement")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--steps", type=int, default=3000, help="collection steps per measurement (0: skip)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--task", default="walker_walk")
    parser.add_argument("--algos", nargs="+", default=["ramu", "safe"], choices=["ramu", "safe"])
    parser.add_argument("--precision", nargs="+", default=["fp32", "bf16"], choices=sorted(PRECISIONS))
    parser.add_argument("--estep-critic", nargs="+", default=["pessimistic"], choices=TWINS)
    parser.add_argument("--compile", action="store_true", help="also time the torch.compile'd updates (--compile)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.cuda.get_device_name() if args.device.startswith("cuda") else "cpu"
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, device {args.device} ({device})")
    learners = {}
    for compiled, algo, precision, estep in itertools.product(
        (False, True) if args.compile else (False,), args.algos, args.precision, args.estep_critic
    ):
        name = f"{algo} {precision} {estep}{' compiled' if compiled else ''}"
        hp = Hyperparameters(precision=precision, estep_critic=estep)
        *learners[name], warmup = make_learner(algo, args.device, compiled, hp)
        print(f"{name}: warm-up (3 updates{', compile included' if compiled else ''}) {warmup:.1f} s", flush=True)
    results: dict[str, list[float]] = {f"{name} updates/s": [] for name in learners}
    if args.steps:
        results |= {"collect steps/s": [], "bare env steps/s": []}
    for r in range(args.repeats):
        for name, (learner, buffer) in learners.items():  # interleaved: one measurement of each per repeat
            value = updates_per_second(learner, buffer, args.updates)
            results[f"{name} updates/s"].append(value)
            print(f"repeat {r}: {name:36s} {value:8.2f} updates/s", flush=True)
        if args.steps:
            collect, bare = collection_steps_per_second(args.task, args.steps)
            results["collect steps/s"].append(collect)
            results["bare env steps/s"].append(bare)
            print(f"repeat {r}: collection {collect:8.0f} steps/s on {args.task} (bare env {bare:.0f} steps/s)")
    print("summary (median [min, max]):")
    for name, values in results.items():
        print(f"  {name:46s} {statistics.median(values):9.2f}  [{min(values):.2f}, {max(values):.2f}]")


if __name__ == "__main__":
    main()
