"""Where one learner update's time goes: torch.profiler's table of the update (eager or compiled), and
the elementwise work of the first layers timed alone on the E-step's shape.

    .venv/bin/python benchmarks/profile_update.py --hidden 64 --fidelity paper [--compile] [--rows 40] [--shapes]
    .venv/bin/python benchmarks/profile_update.py --elementwise

Update: RAMU, cartpole dimensions (obs 5, actions 1), 1 thread, fp32, pessimistic E-step, glibc's
freed memory kept as in training (``keep_freed_memory``); 5 updates of warm-up (the compile, if
any), 30 timed, then 10 profiled (per-op self CPU time, sorted; ``--shapes``: the matrix products
only, per input shape). Elementwise: (4, 5120, 64) float32 values (the E-step's hidden activations at
width 64, 4 critics x N x B rows), eager and through torch.compile (NumPy's loops eager only), mean
of 60 calls after 5; then one hidden layer and the critics' one-output layer on them, as
``baddbmm`` (the learner's form before ``networks.affine``) and as ``networks.affine``. ``--quick``:
tiny networks, 2 updates (for the test of this script; not the figures' shapes).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
import torch.nn.functional as F
from learner import make_learner, update

from deep.config import FIDELITIES, Hyperparameters
from deep.run.process import keep_freed_memory


def mean_ms(f, calls: int = 60, warmup: int = 5) -> float:
    for _ in range(warmup):
        f()
    start = time.perf_counter()
    for _ in range(calls):
        f()
    return (time.perf_counter() - start) / calls * 1e3


MATMULS = ("aten::baddbmm", "aten::bmm", "aten::mm", "aten::addmm")


def profile_update(hp: Hyperparameters, compile: bool, rows: int, timed: int, profiled: int, shapes: bool) -> None:
    learner, buffers, _ = make_learner("ramu", "cpu", compile, hp, obs_dim=5, action_dim=1)
    print(f"ms per update: {mean_ms(lambda: update(learner, buffers), timed):.1f} ({timed} updates)")
    learner.pop_metrics()
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], record_shapes=shapes) as prof:
        for _ in range(profiled):
            update(learner, buffers)
        learner.pop_metrics()
    if not shapes:
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=rows))
        return
    products = [e for e in prof.key_averages(group_by_input_shape=True) if e.key in MATMULS]
    for e in sorted(products, key=lambda e: -e.self_cpu_time_total)[:rows]:
        print(f"{e.key:14s} {e.count / profiled:4.1f} per update {e.self_cpu_time_total / profiled / 1e3:7.3f} ms "
              f"per update  inputs {e.input_shapes}")  # fmt: skip
    print(f"matrix products: {sum(e.self_cpu_time_total for e in products) / profiled / 1e3:.2f} ms per update")


def elementwise(shape: tuple[int, ...]) -> None:
    from deep.agent.networks import affine, tanh  # here, so that --shapes runs on older trees too

    x = torch.randn(*shape) * 2
    scale, shift = torch.randn(1, 1, shape[-1]), torch.randn(1, 1, shape[-1])
    width = (shape[-1],)
    members, _, hidden = shape
    w, b = torch.randn(members, hidden, hidden) / hidden**0.5, torch.randn(members, 1, hidden)
    w_out, b_out = torch.randn(members, hidden, 1) / hidden**0.5, torch.randn(members, 1, 1)
    cases = {
        "torch.tanh": torch.tanh,
        "1 - 2 / (1 + exp 2x)": lambda x: 1.0 - 2.0 / (1.0 + torch.exp(2.0 * x)),
        "networks.tanh": tanh,
        "LayerNorm + affine": lambda x: torch.addcmul(shift, F.layer_norm(x, width), scale),
        "ELU": F.elu,
        "copy": lambda x: x * 1.0,
        "layer + output, baddbmm": lambda x: torch.baddbmm(b_out, F.elu(torch.baddbmm(b, x, w)), w_out),
        "layer + output, affine": lambda x: affine(F.elu(affine(x, w, b)), w_out, b_out),
    }
    for name, f in cases.items():
        compiled = torch.compile(f)
        eager_ms, compiled_ms = mean_ms(lambda f=f: f(x)), mean_ms(lambda c=compiled: c(x))
        print(f"{name:24s} eager {eager_ms:6.2f} ms  compiled {compiled_ms:6.2f} ms")
    a, out = x.numpy(), np.empty_like(x.numpy())
    for name, f in {"numpy tanh": np.tanh, "numpy expm1": np.expm1}.items():
        print(f"{name:24s} eager {mean_ms(lambda f=f: f(a, out=out)):6.2f} ms")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--hidden", type=int, default=64)
    parser.add_argument("--fidelity", choices=FIDELITIES, default="paper")
    parser.add_argument("--compile", action="store_true", help="profile the torch.compile'd update")
    parser.add_argument("--rows", type=int, default=40, help="rows of the profiler's table")
    parser.add_argument("--shapes", action="store_true", help="the matrix products only, per input shape")
    parser.add_argument("--elementwise", action="store_true", help="time the elementwise pieces alone instead")
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    keep_freed_memory()
    if args.elementwise:
        elementwise((4, 64, 16) if args.quick else (4, 5120, 64))
        return
    hp = Hyperparameters(hidden=args.hidden, fidelity=args.fidelity)
    if args.quick:
        hp = Hyperparameters(hidden=16, batch_size=16, action_samples=4, fidelity=args.fidelity)
    profile_update(hp, args.compile, args.rows, timed=2 if args.quick else 30, profiled=2 if args.quick else 10,
                   shapes=args.shapes)


if __name__ == "__main__":
    main()
