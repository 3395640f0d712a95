"""Design measurement for issue 9 (seeds stacked in one process): K seeds' updates through
``torch.func.vmap`` over ``deep.learner.losses``, against K = 1, side by side in one process.

    .venv/bin/python benchmarks/stacking.py [--ks 1 2 5] [--precision bf16] [--compile] [--updates 10]

Not the learner: a measurement of the approach the stacked learner is planned on (docs/deep.md,
"Not implemented yet"). Each of the K members has its own networks (stacked with
``torch.func.stack_module_state``), generator, replay buffer, noise and batch; ``losses`` runs
unchanged per member under ``vmap`` (so temperature solves, CRPO decisions and normalisers are per
member by construction); one fused Adam steps the stacked parameters; the policy's gradient norm is
clipped per member; Polyak averaging runs on the stacked targets. Prints aggregate updates/s
(K x updates per second) per K.
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time

import torch
from learner import filled_buffer
from torch import nn
from torch.func import functional_call, stack_module_state, vmap

from deep.learner import Hyperparameters, Learner, Networks, State, losses, sample_noise, target_spec


class Update(nn.Module):
    """The four networks of one member as one module, so ``functional_call`` can swap in its parameters."""

    def __init__(self, nets: Networks, learner: Learner) -> None:
        super().__init__()
        self.policy, self.target_policy, self.critics, self.target_critics = nets
        self.spec, self.hp = learner.spec, learner.hp

    def forward(self, state: State, batch, noise):
        nets = Networks(self.policy, self.target_policy, self.critics, self.target_critics)
        return losses(nets, state, batch, noise, self.spec, self.hp)


def stack(items):
    """A list of K NamedTuples of tensors (or tuples of tensors) -> one NamedTuple of (K, ...) tensors."""
    def one(field):
        return torch.stack(field) if torch.is_tensor(field[0]) else tuple(torch.stack(f) for f in zip(*field))
    return type(items[0])(*(one(f) for f in zip(*items)))


def stacked_update(k: int, hp: Hyperparameters, compile: bool, obs_dim: int = 24, action_dim: int = 6):
    learners = [Learner(obs_dim, action_dim, target_spec("ramu"), hp, "cpu", seed=s) for s in range(k)]
    buffers = [filled_buffer(obs_dim, action_dim, torch.device("cpu")) for _ in range(k)]
    params, _ = stack_module_state([Update(lr.nets, lr) for lr in learners])
    template = copy.deepcopy(Update(learners[0].nets, learners[0])).to("meta")
    fn = vmap(lambda p, state, batch, noise: functional_call(template, p, (state, batch, noise)))
    fn = torch.compile(fn, dynamic=False) if compile else fn
    online = {n: p for n, p in params.items() if not n.startswith("target")}
    policy = [p for n, p in online.items() if n.startswith("policy")]
    optimizer = torch.optim.Adam(list(online.values()), lr=hp.learning_rate, fused=True)
    targets = [(params["target_" + n], p) for n, p in online.items()]

    def update() -> torch.Tensor:
        noise = stack([sample_noise(lr.spec, hp, obs_dim, action_dim, lr.generator) for lr in learners])
        batch = stack([b.sample(hp.batch_size, lr.generator) for b, lr in zip(buffers, learners)])
        loss, _, metrics = fn(params, stack([lr.state() for lr in learners]), batch, noise)
        optimizer.zero_grad(set_to_none=True)
        loss.sum().backward()
        with torch.no_grad():  # per-member clip of the policy gradient norm (clip_grad_norm_'s rule)
            norms = torch.stack([p.grad.flatten(1).square().sum(1) for p in policy]).sum(0).sqrt()
            scale = (hp.grad_clip / (norms + 1e-6)).clamp(max=1.0)
            torch._foreach_mul_([p.grad for p in policy], [scale.view(-1, *[1] * (p.dim() - 1)) for p in policy])
        optimizer.step()
        with torch.no_grad():
            torch._foreach_lerp_([t for t, _ in targets], [o for _, o in targets], hp.tau)
        return metrics

    return update


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ks", type=int, nargs="+", default=[1, 2, 5])
    parser.add_argument("--precision", default="bf16")
    parser.add_argument("--compile", action="store_true")
    parser.add_argument("--updates", type=int, default=10, help="updates per measurement")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    hp = Hyperparameters(precision=args.precision)
    updates = {}
    for k in args.ks:
        updates[k] = stacked_update(k, hp, args.compile)
        for _ in range(3):  # warm-up (and compile)
            updates[k]()
    rates: dict[int, list[float]] = {k: [] for k in args.ks}
    for _ in range(args.repeats):
        for k, update in updates.items():
            start = time.perf_counter()
            for _ in range(args.updates):
                metrics = update()
            metrics.sum().item()
            rates[k].append(k * args.updates / (time.perf_counter() - start))
    mode = "compiled" if args.compile else "eager"
    for k, values in rates.items():
        ratio = statistics.median(values) / statistics.median(rates[args.ks[0]])
        print(f"K = {k:2d} {args.precision} {mode}: aggregate {statistics.median(values):7.2f} updates/s "
              f"[{min(values):.2f}, {max(values):.2f}], {ratio:.2f}x K = {args.ks[0]}")  # fmt: skip


if __name__ == "__main__":
    main()
