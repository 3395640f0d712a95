"""Benchmark of the deep learner: updates/s of the RAMU and Safe RL updates, collection steps/s.

    .venv/bin/python benchmarks/learner.py [--threads 2] [--updates 60] [--repeats 3] [--steps 3000]
        [--precision fp32 bf16] [--estep-critic pessimistic first] [--algos ramu safe] [--compile]
        [--members 1 5] [--fidelity paper reference] [--hidden 64] [--task cartpole_swingup] [--device cuda]
        [--quick]

Update shapes are the paper's: batch 256, N = 20 E-step actions, n = 5 perturbed next states
(RAMU), twin reward and twin cost critics, 3 x --hidden (256) networks, the dimensions of --task
(walker_walk: obs 24, actions 6). Every combination of --algos x --precision x --estep-critic x
--fidelity (the learner mode, deep/config.py FIDELITIES) x --members (K seeds
stacked in one learner; the figure is the aggregate, K x updates per second) is timed eager, and
with --compile also through torch.compile, all learners built first and timed interleaved repeat by
repeat (side by side in one process). The replay buffer holds random transitions (the update's
cost does not depend on the data). Collection runs the real walker_walk env with the training
Actor (policy forward per step, action sampling, transition bookkeeping) for each K, stepping K
envs in lockstep (aggregate steps/s); --steps 0 skips it.
Prints one line per measurement and a summary. On CUDA (--device cuda; about 3 minutes with
--compile) the timings synchronise the device before and after each measurement. ``--quick``: tiny
networks and batches (for the test of this script; its figures are not the paper's shapes).
"""

from __future__ import annotations

import argparse
import itertools
import resource
import statistics
import time

import numpy as np
import torch

from deep import envs
from deep.agent.actor import Actor, Collector
from deep.agent.learner import Learner
from deep.agent.replay import ReplayBuffer
from deep.agent.update import target_spec
from deep.config import FIDELITIES, PRECISIONS, TWINS, Hyperparameters
from deep.run.process import keep_freed_memory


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
    algo: str, device: str, compile: bool, hp: Hyperparameters | None = None, obs_dim: int = 24, action_dim: int = 6,
    members: int = 1,
):  # fmt: skip
    """(learner of K = ``members`` seeds, one filled buffer per member, seconds of warm-up: 3 updates,
    which include the compile if any)."""
    hp = hp if hp is not None else Hyperparameters()
    learner = Learner(obs_dim, action_dim, target_spec(algo), hp, device, seeds=range(members), compile=compile)
    buffers = [filled_buffer(obs_dim, action_dim, learner.device) for _ in range(members)]
    start = time.perf_counter()
    for _ in range(3):  # warm-up (allocator, MKL; Inductor's compile)
        update(learner, buffers)
    learner.pop_metrics()
    return learner, buffers, time.perf_counter() - start


def update(learner: Learner, buffers: list[ReplayBuffer]) -> None:
    learner.update([b.sample(learner.hp.batch_size, g) for b, g in zip(buffers, learner.generators)])


def updates_per_second(learner: Learner, buffers: list[ReplayBuffer], updates: int) -> tuple[float, float]:
    """(aggregate updates/s: K members x updates per second, minor page faults per update)."""
    cuda = learner.device.type == "cuda"
    if cuda:
        torch.cuda.synchronize()
    faults, start = resource.getrusage(resource.RUSAGE_SELF).ru_minflt, time.perf_counter()
    for _ in range(updates):
        update(learner, buffers)
    learner.pop_metrics()  # the one host sync per block
    if cuda:
        torch.cuda.synchronize()
    seconds = time.perf_counter() - start
    return learner.k * updates / seconds, (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults) / updates


def update_matmul_flops(learner: Learner, buffers: list[ReplayBuffer]) -> int:
    """FLOPs of the matrix products of one (eager) update, forward and backward, as torch's
    FlopCounterMode counts them (it counts mm / bmm / addmm / baddbmm; elementwise work is free)."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        update(learner, buffers)
    learner.pop_metrics()
    return counter.get_total_flops()


def floor_bmm_shape(hp: Hyperparameters) -> tuple[int, int]:
    """(rows B x N, width H) of the update's largest product, the E-step hidden layers' (4, B x N, H) x
    (4, H, H) bmm: 4 critics, batch B x N E-step actions, hidden width H (the paper's: 5120, 256)."""
    return hp.batch_size * hp.action_samples, hp.hidden


def gemm_flops_per_second(precision: str, device: str, hp: Hyperparameters, repeats: int = 20) -> float:
    """FLOP/s of the ``floor_bmm_shape`` bmm in ``precision``: the matmul speed of the floor."""
    dtype = torch.bfloat16 if precision == "bf16" else torch.float32
    rows, width = floor_bmm_shape(hp)
    a = torch.randn(4, rows, width, device=device, dtype=dtype)
    b = torch.randn(4, width, width, device=device, dtype=dtype)
    for _ in range(3):
        torch.bmm(a, b)
    best = float("inf")
    for _ in range(repeats):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        start = time.perf_counter()
        torch.bmm(a, b)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        best = min(best, time.perf_counter() - start)
    return 2 * 4 * rows * width * width / best


def collection_steps_per_second(task: str, steps: int, members: int = 1) -> tuple[float, float]:
    """(aggregate steps/s of Collector.collect with the Actor over K lockstep envs, steps/s of one
    bare env with a fixed action)."""
    env_list = [envs.make(task) for _ in range(members)]
    obs_dim, action_dim = env_list[0].observation_space.shape[0], env_list[0].action_space.shape[0]
    learner = Learner(obs_dim, action_dim, target_spec("ramu"), Hyperparameters(), "cpu", seeds=range(members))
    seeds = list(range(members))
    collector = Collector(env_list, Actor([m.policy for m in learner.members], seeds), seeds, gamma=0.99)
    collector.collect(100)
    start = time.perf_counter()
    collector.collect(steps)
    collect = members * steps / (time.perf_counter() - start)
    env = env_list[0]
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
    parser.add_argument("--precision", nargs="+", default=["fp32", "bf16"], choices=PRECISIONS)
    parser.add_argument("--estep-critic", nargs="+", default=["pessimistic"], choices=TWINS)
    parser.add_argument("--compile", action="store_true", help="also time the torch.compile'd updates (--compile)")
    parser.add_argument("--members", type=int, nargs="+", default=[1], help="seeds stacked per learner (K)")
    parser.add_argument("--fidelity", nargs="+", default=["paper"], choices=FIDELITIES, help="learner modes")
    parser.add_argument("--hidden", type=int, default=Hyperparameters.hidden, help="network width (256)")
    parser.add_argument("--floor", action="store_true",
                        help="also print each update's time as a fraction of its matmul floor (FLOPs / bmm speed, the speed measured after each repeat)")  # fmt: skip
    parser.add_argument("--quick", action="store_true", help="tiny networks (for the test of this script)")
    args = parser.parse_args()
    keep_freed_memory()
    torch.set_num_threads(args.threads)
    device = torch.cuda.get_device_name() if args.device.startswith("cuda") else "cpu"
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, device {args.device} ({device})")
    small = {"hidden": 32, "batch_size": 32, "action_samples": 4} if args.quick else {"hidden": args.hidden}
    probe = envs.make(args.task)
    dims = probe.observation_space.shape[0], probe.action_space.shape[0]
    print(f"{args.task} dimensions: obs {dims[0]}, actions {dims[1]}; width {small['hidden']}")
    learners = {}
    for compiled, algo, precision, estep, fidelity, k in itertools.product(
        (False, True) if args.compile else (False,), args.algos, args.precision, args.estep_critic, args.fidelity,
        args.members,
    ):  # fmt: skip
        name = (f"{algo} {precision} {estep}{' reference' if fidelity == 'reference' else ''}"
                f"{' compiled' if compiled else ''}{f' K={k}' if k > 1 else ''}")  # fmt: skip
        hp = Hyperparameters(precision=precision, estep_critic=estep, **small).in_mode(fidelity)
        *learners[name], warmup = make_learner(algo, args.device, compiled, hp, *dims, members=k)
        print(f"{name}: warm-up (3 updates{', compile included' if compiled else ''}) {warmup:.1f} s", flush=True)
    results: dict[str, list[float]] = {f"{name} updates/s": [] for name in learners}
    shapes = Hyperparameters(**small)
    speeds: dict[str, list[float]] = {p: [] for p in args.precision}  # the floor's matmul speed, per repeat
    for r in range(args.repeats):
        for name, (learner, buffers) in learners.items():  # interleaved: one measurement of each per repeat
            value, faults = updates_per_second(learner, buffers, args.updates)
            results[f"{name} updates/s"].append(value)
            print(f"repeat {r}: {name:42s} {value:8.2f} updates/s ({faults:.0f} page faults per update)", flush=True)
        if args.floor:
            for p in args.precision:
                speeds[p].append(gemm_flops_per_second(p, args.device, shapes))
        if args.steps:
            for k in args.members:
                collect, bare = collection_steps_per_second(args.task, args.steps, k)
                label = f"collect steps/s{f' K={k}' if k > 1 else ''}"
                results.setdefault(label, []).append(collect)
                results.setdefault("bare env steps/s", []).append(bare)
                print(f"repeat {r}: {label} {collect:8.0f} on {args.task} (bare env {bare:.0f} steps/s)", flush=True)
    if args.floor:  # the eager learner of each name carries the same products as its compiled twin
        rows, width = floor_bmm_shape(shapes)
        for p, flops in speeds.items():
            print(f"matmul speed {p}: {statistics.median(flops) / 1e9:.1f} GFLOP/s, median of the repeats "
                  f"[{min(flops) / 1e9:.1f}, {max(flops) / 1e9:.1f}] ((4, {rows}, {width}) x (4, {width}, {width}) "
                  "bmm, best of 20 after each repeat)")  # fmt: skip
        counted = {}
        for name, (learner, _) in learners.items():
            eager = name.replace(" compiled", "")
            if eager not in counted:
                counted[eager] = update_matmul_flops(*learners[eager])
            precision = name.split()[1]
            # Each repeat's update time against the floor measured right after it, so that the ratio
            # follows the machine's speed as it moves within the run.
            floors = [counted[eager] / speed for speed in speeds[precision]]  # seconds per update of the K-stack
            ratios = [floor * value / learner.k for floor, value in zip(floors, results[f"{name} updates/s"])]
            actual = learner.k / statistics.median(results[f"{name} updates/s"])
            print(f"floor {name}: {counted[eager] / 1e9:.2f} GFLOP per update -> {statistics.median(floors) * 1e3:.1f} "
                  f"ms at {precision} matmul speed; the update takes {actual * 1e3:.1f} ms; floor / time "
                  f"{statistics.median(ratios):.0%}, median of the repeats [{min(ratios):.0%}, {max(ratios):.0%}]")  # fmt: skip
    print("summary (median [min, max]):")
    for name, values in results.items():
        print(f"  {name:46s} {statistics.median(values):9.2f}  [{min(values):.2f}, {max(values):.2f}]")
    if args.steps:  # K seeds x 1e6 steps = K x 1e6 updates + K x 1e6 collected steps, at the aggregate rates
        for name, (learner, _) in learners.items():
            k = learner.k
            collect = statistics.median(results[f"collect steps/s{f' K={k}' if k > 1 else ''}"])
            hours = k * 1e6 * (1 / statistics.median(results[f"{name} updates/s"]) + 1 / collect) / 3600
            print(f"  {name}: {k} seed(s) x 1e6 steps in {hours:.1f} h (updates + collection)")


if __name__ == "__main__":
    main()
