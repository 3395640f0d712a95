"""One command that checks the learner on a (lent, scarce) GPU and prints a report.

    .venv/bin/python benchmarks/gpu_check.py [--device cuda] [--quick]

Steps, in order, each printing one result line (PASS / FAIL / n/a / a figure), then a summary table:
(a) parity: one update's critic targets, solved log temperatures and critic / policy gradients on
    the device against the same pure update (deep/agent/update.py) on the CPU, from identical networks,
    batch and noise, in fp32 and in bf16 (bf16 against the CPU's bf16); on the CPU as the device it
    compares the CPU with itself through a copy of the networks.
(b) no host sync per update: a few compiled (CUDA-graph) updates of the K = 5 learner, after its
    warm-up, under ``torch.cuda.set_sync_debug_mode("error")``; n/a on cpu.
(c) throughput: aggregate updates/s (K x per-member) for K = 1, 5, 10 stacked seeds, bf16 +
    compile on CUDA at the paper's shapes (benchmarks/learner.py's defaults); fp32 eager on CPU
    (``--quick``: K = 1, 2 and 2 updates); the hours of updates of 5 seeds x 1e6 steps; the target.
(d) train / kill / resume / evaluate a tiny cartpole_swingup run on the device: the resumed run's
    final parameters against an uninterrupted run's, then 2 test environments x 1 episode.
``--fake-cuda`` runs instead, on any machine (CI does), the trace of the CUDA path on a data-less
stand-in device (deep/agent/devices.py): the pure update of every algorithm in fp32 and bf16 and both
learner modes, the stacked learner (K = 1, 5), replay sampling, the actor's hand-off and two blocks
of ``Run``; it fails on a tensor of another device meeting a device tensor and on a host sync or copy
inside an update (benchmarks/README.md, "The fake-CUDA trace").
A step that raises prints FAIL with the one-line reason and the first line outside torch that raised
it, and the others still run; the exit status is 1 if any step failed. On one GPU it takes ~5 minutes (3 compiled learners at ~1 min each).
"""

from __future__ import annotations

import argparse
import copy
import csv
import dataclasses
import math
import statistics
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
import torch.utils._pytree as pytree
from learner import filled_buffer, make_learner, update, updates_per_second

from deep.agent import devices
from deep.agent.actor import Actor
from deep.agent.adversary import UPDATE_EVERY, Adversary
from deep.agent.learner import Learner
from deep.agent.replay import ReplayBuffer
from deep.agent.update import (
    critic_phase,
    critic_targets,
    estep_phase,
    losses,
    policy_phase,
    sample_noise,
    target_spec,
)
from deep.config import FAKE_ACCELERATOR, FIDELITIES, EvalSettings, Hyperparameters, RunConfig
from deep.run import hardware
from deep.run.evaluate import evaluate
from deep.run.process import keep_freed_memory
from deep.run.train import Run, target_spec_of, train

REPO = Path(__file__).resolve().parents[1]

OBS_DIM, ACTION_DIM = 24, 6  # walker_walk, as benchmarks/learner.py
TARGET_UPDATES_PER_S, TARGET_MEMBERS = 700.0, 5  # >= 700 aggregate updates/s at K = 5 on one H100
PLAN_SEEDS, PLAN_STEPS = 5, 1_000_000  # the paper's 5 seeds x 1e6 steps (1 update per step)
KILL_STEP = 150  # a checkpoint (every block of 50 steps) with updates behind it and one block ahead


@dataclasses.dataclass(frozen=True)
class Bound:
    """A limit on one measure of the difference: "rel" (||a - b|| / ||a||) or "abs" (max |a - b|)."""

    measure: str
    limit: float


# fp32: float reassociation across backends, held to the eager-vs-compiled tolerance of
# tests/test_deep_train.py (test_compiled_update_equals_the_eager_update: rtol 1e-4, atol 1e-5; log
# temperatures ~1, so atol 1e-4 there). bf16: tests/test_deep_precision.py's bounds of bf16 against
# fp32 (test_bf16_agrees_with_float32_on_fixed_inputs): targets rel < 0.02, log temperatures abs < 0.01,
# gradient cosine > 0.9995 (critics) / 0.998 (policy), i.e. rel < sqrt(2 (1 - cosine)) = 0.032 / 0.063
# for vectors of equal norm. Two bf16 implementations differ by no more than each differs from fp32.
PARITY_BOUNDS = {
    "fp32": {"critic targets": Bound("rel", 1e-4), "log temperatures": Bound("abs", 1e-4),
             "critic gradients": Bound("rel", 1e-4), "policy gradients": Bound("rel", 1e-4)},
    "bf16": {"critic targets": Bound("rel", 0.02), "log temperatures": Bound("abs", 0.01),
             "critic gradients": Bound("rel", 0.032), "policy gradients": Bound("rel", 0.063)},
}  # fmt: skip
# Resumed against uninterrupted run on CUDA, where kernels need not be bitwise deterministic: the
# same eager-vs-compiled tolerance, elementwise (on CPU the check is exact).
RESUME_RTOL, RESUME_ATOL = 1e-4, 1e-5


@dataclasses.dataclass(frozen=True)
class Result:
    step: str
    status: str  # PASS, FAIL, n/a, or a figure's kind ("figure", "met", "not met")
    detail: str

    def line(self) -> str:
        return f"{self.step}: {self.status} {self.detail}".rstrip()


# --- pure helpers ------------------------------------------------------------------------------------
def difference(reference: torch.Tensor, got: torch.Tensor) -> dict[str, float]:
    """{"abs": max |a - b|, "rel": ||a - b|| / ||a|| (0 where both are 0)}, in float64."""
    a, b = reference.detach().double().cpu(), got.detach().double().cpu()
    if a.shape != b.shape:
        raise ValueError(f"shapes differ: {tuple(a.shape)} vs {tuple(b.shape)}")
    diff = a - b
    norm = a.norm().item()
    rel = diff.norm().item() / norm if norm > 0 else (0.0 if diff.norm().item() == 0 else math.inf)
    return {"abs": diff.abs().max().item() if diff.numel() else 0.0, "rel": rel}


def within(measured: dict[str, float], bound: Bound) -> bool:
    """Whether ``measured`` (``difference``'s dict) meets ``bound``; NaN never does."""
    return measured[bound.measure] <= bound.limit


def compare_outputs(reference: dict, got: dict, bounds: dict[str, Bound]) -> tuple[bool, str]:
    """(all within their bounds, one line: per quantity its max abs and rel difference and bound)."""
    parts, passed = [], True
    for name, bound in bounds.items():
        measured = difference(reference[name], got[name])
        ok = within(measured, bound)
        passed &= ok
        parts.append(f"{name} abs {measured['abs']:.2e} rel {measured['rel']:.2e} "
                     f"({bound.measure} <= {bound.limit:g}{'' if ok else ' EXCEEDED'})")  # fmt: skip
    return passed, "; ".join(parts)


def hours_for(aggregate_updates_per_s: float, seeds: int = PLAN_SEEDS, steps: int = PLAN_STEPS) -> float:
    """Hours of updates for ``seeds`` x ``steps`` (one update per step) at an aggregate rate."""
    return seeds * steps / aggregate_updates_per_s / 3600


def max_difference(expected: dict[str, torch.Tensor], got: dict[str, torch.Tensor]) -> float:
    """Largest |a - b| over the tensors of two equally keyed dicts."""
    if expected.keys() != got.keys():
        raise ValueError(f"different tensors: {sorted(expected.keys() ^ got.keys())}")
    return max((expected[k].double() - got[k].double()).abs().max().item() for k in expected)


def one_line(error: BaseException) -> str:
    text = str(error).strip()
    return f"{type(error).__name__}: {text.splitlines()[0] if text else ''}"[:400]


def summary_table(results: Sequence[Result]) -> str:
    width = max(len(r.step) for r in results)
    rows = [f"  {'step':{width}s}  {'result':8s}  detail"]
    rows += [f"  {r.step:{width}s}  {r.status:8s}  {r.detail}" for r in results]
    return "\n".join(rows)


# --- the steps -----------------------------------------------------------------------------------------
def parity_hyperparameters(quick: bool) -> Hyperparameters:
    """The paper's shapes, or tiny ones for CI (the CPU-with-itself comparison only proves the path runs)."""
    return Hyperparameters(hidden=32, batch_size=32, action_samples=8) if quick else Hyperparameters()


def update_outputs(nets, state, batch, noise, spec, hp: Hyperparameters) -> dict[str, torch.Tensor]:
    """What one update computes before the optimizer step: critic targets, solved log temperatures,
    gradients of the loss w.r.t. the critics and the policy (flattened)."""
    targets = critic_targets(nets, state, batch, noise, hp)[0]
    loss, log_temperatures, _ = losses(nets, state, batch, noise, spec, hp)
    critics, policy = list(nets.critics.parameters()), list(nets.policy.parameters())
    grads = torch.autograd.grad(loss, critics + policy)
    flat = lambda gs: torch.cat([g.flatten() for g in gs])  # noqa: E731
    return {"critic targets": targets, "log temperatures": log_temperatures.detach(),
            "critic gradients": flat(grads[: len(critics)]), "policy gradients": flat(grads[len(critics) :])}  # fmt: skip


def on_device(tree, device: str):
    """A copy of ``tree`` (tensors, modules, NamedTuples of them) on ``device``."""
    if isinstance(tree, torch.nn.Module):
        return copy.deepcopy(tree).to(device)
    if isinstance(tree, tuple) and hasattr(tree, "_fields") and all(isinstance(m, torch.nn.Module) for m in tree):
        return type(tree)(*(on_device(m, device) for m in tree))
    return pytree.tree_map(lambda t: t.detach().to(device, copy=True), tree)


def check_parity(device: str, quick: bool) -> list[Result]:
    hp32 = parity_hyperparameters(quick)
    reference = Learner(OBS_DIM, ACTION_DIM, target_spec("ramu"), hp32, "cpu", seeds=0)
    buffer = filled_buffer(OBS_DIM, ACTION_DIM, torch.device("cpu"), rows=2_000)
    for _ in range(3 if quick else 10):  # trained a little: values and gradients not those of the initialisation
        update(reference, [buffer])
    batch = buffer.sample(hp32.batch_size, torch.Generator().manual_seed(1))
    noise = sample_noise(reference.spec, hp32, OBS_DIM, ACTION_DIM, torch.Generator().manual_seed(5))
    cpu_inputs = (reference.nets, reference.state(), batch, noise)
    device_inputs = tuple(on_device(x, device) for x in cpu_inputs)
    results = []
    for precision, bounds in PARITY_BOUNDS.items():
        hp = dataclasses.replace(hp32, precision=precision)
        expected = update_outputs(*cpu_inputs, reference.spec, hp)
        got = update_outputs(*device_inputs, reference.spec, hp)
        passed, detail = compare_outputs(expected, got, bounds)
        results.append(Result(f"parity {precision}", "PASS" if passed else "FAIL", f"({device} vs cpu) {detail}"))
    return results


class Learners:
    """The throughput learners by K, built once (the compile is the expensive part) and shared by steps."""

    def __init__(self, device: str) -> None:
        self.device, self.cuda = device, device.startswith("cuda")
        self.hp = Hyperparameters(precision="bf16" if self.cuda else "fp32")
        self.built: dict[int, tuple] = {}

    def get(self, k: int) -> tuple:
        """(learner, buffers, warm-up seconds) of K = ``k`` members."""
        if k not in self.built:
            self.built[k] = make_learner("ramu", self.device, self.cuda, self.hp, members=k)
        return self.built[k]

    def release(self, k: int) -> None:
        self.built.pop(k, None)


def check_no_sync(learners: Learners, updates: int = 5) -> list[Result]:
    if not learners.cuda:
        return [Result("no host sync per update", "n/a on cpu", "")]
    learner, buffers, _ = learners.get(TARGET_MEMBERS)
    for _ in range(2):  # beyond make_learner's 3: CUDA-graph trees record on a later call than the first
        update(learner, buffers)
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        for _ in range(updates):
            update(learner, buffers)
    except RuntimeError as e:
        learners.release(TARGET_MEMBERS)  # interrupted mid-update: the throughput step builds a fresh one
        return [Result("no host sync per update", "FAIL", f"K = {learner.k}, compiled: {one_line(e)}")]
    finally:
        torch.cuda.set_sync_debug_mode(0)
    torch.cuda.synchronize()
    learner.pop_metrics()
    return [Result("no host sync per update", "PASS", f"{updates} compiled updates of K = {learner.k} under "
                   "set_sync_debug_mode('error')")]  # fmt: skip


def throughput_plan(cuda: bool, quick: bool) -> tuple[tuple[int, ...], int, int]:
    """(K values, updates per measurement, repeats)."""
    if quick:
        return (1, 2), 2, 1
    return ((1, 5, 10), 100, 3) if cuda else ((1, 5, 10), 10, 1)


def check_throughput(learners: Learners, k: int, quick: bool, rates: dict[int, float]) -> list[Result]:
    """Aggregate updates/s of the K = ``k`` learner (median of the plan's repeats), kept in ``rates``."""
    _, updates, repeats = throughput_plan(learners.cuda, quick)
    learner, buffers, warmup = learners.get(k)
    rates[k] = statistics.median(updates_per_second(learner, buffers, updates)[0] for _ in range(repeats))
    if k != TARGET_MEMBERS:
        learners.release(k)  # frees the device memory of the larger stacks
    mode = "bf16 compiled" if learners.cuda else "fp32 eager"
    return [Result(f"throughput K={k}", "figure", f"{rates[k]:.1f} aggregate updates/s ({mode}, {rates[k] / k:.1f} "
                   f"per member, {updates} updates x {repeats}; warm-up {warmup:.0f} s)")]  # fmt: skip


def check_target(rates: dict[int, float], device_name: str) -> list[Result]:
    """The hours of the plan at the K = 5 figure (else the largest K measured) and the H100 target."""
    if not rates:
        raise ValueError("no throughput figure was measured")
    basis = TARGET_MEMBERS if TARGET_MEMBERS in rates else max(rates)
    met = rates.get(TARGET_MEMBERS, 0.0) >= TARGET_UPDATES_PER_S
    return [Result("throughput target", "met" if met else "not met",
                   f"{PLAN_SEEDS} seeds x {PLAN_STEPS:,} steps: {hours_for(rates[basis]):.1f} h of updates at the "
                   f"K = {basis} figure; target >= {TARGET_UPDATES_PER_S:.0f} aggregate updates/s at K = "
                   f"{TARGET_MEMBERS} on one H100 ({device_name} here)")]  # fmt: skip


def tiny_run(device: str) -> RunConfig:
    return RunConfig("cartpole_swingup", algo="ramu", steps=200, initial_steps=100, block=50, checkpoint_every=50,
                     episode_steps=50, hidden=32, batch_size=32, action_samples=8, seed=3, device=device,
                     threads=1)  # fmt: skip  # tiny networks: a second thread only adds hand-offs


class Killed(Exception):
    """Raised from ``on_block``: the run dies after a checkpoint, as a killed process would."""


def kill_at(step: int) -> None:
    if step == KILL_STEP:
        raise Killed


def learner_parameters(learner: Learner) -> dict[str, torch.Tensor]:
    """Host copies of every stacked parameter (online and target networks) and the duals."""
    tensors = {name: t.detach() for name, t in learner.params.items()}
    return {name: t.cpu().clone() for name, t in {**tensors, "log_alphas": learner.log_alphas.detach()}.items()}


def check_resume(device: str, workdir: Path) -> list[Result]:
    config = tiny_run(device)
    full = train(config, workdir / "full", progress=False)
    try:
        train(config, workdir / "killed", on_block=kill_at, progress=False)
        raise RuntimeError(f"the run was not killed at step {KILL_STEP}")
    except Killed:
        pass
    resumed = train(config, workdir / "killed", resume=True, progress=False)
    expected, got = learner_parameters(full.learner), learner_parameters(resumed.learner)
    worst = max_difference(expected, got)
    exact = all(torch.equal(expected[k], got[k]) for k in expected)
    if device.startswith("cuda"):
        resume_ok = all(torch.allclose(got[k], expected[k], rtol=RESUME_RTOL, atol=RESUME_ATOL) for k in expected)
        bitwise = "bitwise equal" if exact else "not bitwise equal: CUDA kernels need not be deterministic"
        how = f"max |resumed - uninterrupted| {worst:.2e} ({bitwise}; bound rtol {RESUME_RTOL:g} atol {RESUME_ATOL:g})"
    else:
        resume_ok = exact
        how = f"resumed parameters {'bitwise equal to' if exact else 'differ from'} the uninterrupted run's (max {worst:.2e})"
    csv_path = evaluate(workdir / "killed", EvalSettings(episodes=1, grid=2, max_steps=config.episode_steps),
                        progress=False)  # fmt: skip
    rows = list(csv.DictReader(open(csv_path)))
    evaluated = len(rows) == 2 and all(math.isfinite(float(r["reward"])) for r in rows)
    passed = resume_ok and evaluated and resumed.step == config.steps
    rewards = ", ".join(f"{float(r['reward']):.1f}" for r in rows)
    detail = (f"{config.task} {config.steps} steps on {device}, killed at {KILL_STEP} and resumed; {how}; "
              f"evaluated {len(rows)} test envs x 1 episode (rewards {rewards})")
    return [Result("train/kill/resume/evaluate", "PASS" if passed else "FAIL", detail)]


# --- the fake-CUDA trace (--fake-cuda) ----------------------------------------------------------------
# Tiny shapes: fake tensors carry no data, so the trace's cost is Python and dispatch, not arithmetic.
FAKE_HP = Hyperparameters(hidden=32, batch_size=16, action_samples=4)
FAKE_ALGOS = ("ramu", "safe", "mpo", "adv")
FAKE_ROWS = 64  # transitions in each fake replay buffer
TORCH_DIR = str(Path(torch.__file__).parent)


def origin(error: BaseException) -> str:
    """Where ``error`` was raised outside torch and the trace's guard (deep/agent/devices.py): "file:line:
    source" of the innermost such frame."""
    outside = lambda f: not f.filename.startswith(TORCH_DIR) and f.filename != devices.__file__  # noqa: E731
    frames = [f for f in traceback.extract_tb(error.__traceback__) if outside(f)]
    if not frames:
        return "inside torch"
    frame = frames[-1]
    here = Path(frame.filename)
    where = here.relative_to(REPO) if here.is_relative_to(REPO) else here
    return f"{where}:{frame.lineno}: {(frame.line or '').strip()}"


def fake_buffer(obs_dim: int, action_dim: int, device: torch.device) -> ReplayBuffer:
    """A replay buffer on ``device`` filled through its host-side ``extend`` (values irrelevant)."""
    buffer = ReplayBuffer(FAKE_ROWS, obs_dim, action_dim, device)
    zeros = lambda *shape: np.zeros(shape, dtype=np.float32)  # noqa: E731
    buffer.extend({"obs": zeros(FAKE_ROWS, obs_dim), "action": zeros(FAKE_ROWS, action_dim), "reward": zeros(FAKE_ROWS),
                   "cost": zeros(FAKE_ROWS), "next_obs": zeros(FAKE_ROWS, obs_dim), "not_done": zeros(FAKE_ROWS) + 1})  # fmt: skip
    return buffer


def off_device(tensors: dict[str, torch.Tensor], device: torch.device) -> list[str]:
    """The names of ``tensors`` not on ``device`` (an index-less device is its index 0, as torch places it)."""
    index = lambda d: (d.type, d.index or 0)  # noqa: E731
    return [f"{name} on {t.device}" for name, t in tensors.items() if index(t.device) != index(device)]


def learner_tensors(learner: Learner) -> dict[str, torch.Tensor]:
    """Every tensor a learner keeps between updates: parameters, optimizer moments, duals, temperatures,
    normalisers, risk weights, metric sums."""
    tensors = {f"params.{n}": t for n, t in learner.params.items()}
    for i, state in enumerate(learner.optimizer.state.values()):
        tensors |= {f"optimizer.{i}.{k}": v for k, v in state.items() if isinstance(v, torch.Tensor) and v.dim()}
    tensors |= {"log_alphas": learner.log_alphas, "log_temperatures": learner.log_temperatures,
                "obs_mean": learner.obs_mean, "return_std": learner.return_std, "metric_sums": learner.metrics.sums,
                "risk_weights_reward": learner.risk_weights[0], "risk_weights_cost": learner.risk_weights[1]}  # fmt: skip
    return tensors


def fake_learner(algo: str, precision: str, fidelity: str, device: torch.device, members: int = 1) -> Learner:
    """The learner of ``algo`` (a baseline's: its agent's, as ``Run`` builds it) on ``device``."""
    hp = dataclasses.replace(FAKE_HP, precision=precision).in_mode(fidelity)
    spec = target_spec_of(RunConfig("cartpole_swingup", algo=algo), hp)
    return Learner(OBS_DIM, ACTION_DIM, spec, hp, device, seeds=range(members))


def pure_update(learner: Learner, batch, noise) -> dict[str, torch.Tensor]:
    """One member's pure update (paper: ``losses``; reference: its three phases in order) and the
    gradients of its losses w.r.t. every trained parameter, under ``no_host_copies``."""
    nets, state, spec, hp = learner.nets, learner.state(), learner.spec, learner.hp
    trained = [p for p in (*nets.critics.parameters(), *nets.policy.parameters()) if p.requires_grad]
    with devices.no_host_copies():
        if not hp.reference:
            loss, log_temperatures, metrics = losses(nets, state, batch, noise, spec, hp)
            grads = torch.autograd.grad(loss, trained, allow_unused=True)
            out = {"loss": loss, "log_temperatures": log_temperatures, "metrics": metrics}
        else:
            critic_loss, actions, mean_target, std_target = critic_phase(nets, state, batch, noise, spec, hp)
            e_step_q, estimate, cost_branch, q_reward = estep_phase(nets, state, batch, actions, spec, hp)
            loss, weights_kl, diag = policy_phase(nets, state, batch, actions, mean_target, std_target, e_step_q,
                                                  state.log_temperatures, hp)  # fmt: skip
            grads = torch.autograd.grad(critic_loss + loss, trained, allow_unused=True)
            out = {"critic_loss": critic_loss, "e_step_q": e_step_q, "estimate": estimate, "cost_branch": cost_branch,
                   "policy_loss": loss, "weights_kl": weights_kl, **{f"diag.{k}": v for k, v in diag.items()}}  # fmt: skip
    return out | {f"grad.{i}": g for i, g in enumerate(grads) if g is not None}


def trace_pure_update(algo: str, precision: str, fidelity: str) -> list[Result]:
    name = f"fake pure update {algo} {precision} {fidelity}"
    with devices.fake_accelerator() as device:
        learner = fake_learner(algo, precision, fidelity, device)
        batch = fake_buffer(OBS_DIM, ACTION_DIM, device).sample(FAKE_HP.batch_size, learner.generator)
        noise = sample_noise(learner.spec, learner.hp, OBS_DIM, ACTION_DIM, learner.generator)
        outputs = pure_update(learner, batch, noise)
        if algo == "adv":  # the adversary's own update on the agent's target critics, as Run makes it
            adversary = Adversary(OBS_DIM, ACTION_DIM, learner.hp, device, seed=1)
            with devices.no_host_copies():
                adversary.update(batch, learner.nets.target_critics, learner.state())
            outputs |= {f"adversary.{n}": t for n, t in adversary.policy.state_dict().items()}
            outputs |= {"adversary.log_temperatures": adversary.log_temperatures, "adversary.metrics": adversary.metrics.sums}
        stray = off_device(outputs, device)
    if stray:
        return [Result(name, "FAIL", f"outputs off the device: {', '.join(stray)}")]
    return [Result(name, "PASS", f"{len(outputs)} outputs and gradients on {device}, no host copy")]


def trace_learner(members: int, fidelity: str, algo: str = "ramu", updates: int = 2) -> list[Result]:
    """The stacked learner's whole update (batches, noise, losses, backward, clipping, optimizer step,
    Polyak averaging, metric sums), ``updates`` times, then its block-end metric read."""
    name = f"fake learner K={members} {algo} {fidelity}"
    with devices.fake_accelerator() as device:
        learner = fake_learner(algo, "fp32", fidelity, device, members)
        buffers = [fake_buffer(OBS_DIM, ACTION_DIM, device) for _ in range(members)]
        designed = 1 if learner.hp.reference else 0  # the reference mode's temperature solve on the host
        for _ in range(updates):
            with devices.no_host_copies(designed=designed):
                update(learner, buffers)
        stray = off_device(learner_tensors(learner), device)
        metrics = learner.pop_metrics()
    if stray:
        return [Result(name, "FAIL", f"state off the device after {updates} updates: {', '.join(stray[:5])}")]
    return [Result(name, "PASS", f"{updates} updates, {len(metrics)} member(s)' metrics read at the block's end; "
                   f"{designed} designed host copy per update")]  # fmt: skip


def trace_replay_and_actor() -> list[Result]:
    """The replay buffer's device-side sampling and the policy's hand-off to the host actor."""
    with devices.fake_accelerator() as device:
        learner = fake_learner("ramu", "fp32", "paper", device, members=2)
        buffer = fake_buffer(OBS_DIM, ACTION_DIM, device)
        with devices.no_host_copies():
            batch = buffer.sample(FAKE_HP.batch_size, learner.generator)
        stray = off_device(batch._asdict(), device)
        actor = Actor([m.policy for m in learner.members], [0, 1])
        actor.sync([m.policy for m in learner.members], learner.obs_mean, learner.obs_std)
        actions = actor.act(np.zeros((2, OBS_DIM), dtype=np.float32))
    if stray:
        return [Result("fake replay and actor", "FAIL", f"batch off the device: {', '.join(stray)}")]
    if actions.shape != (2, ACTION_DIM):
        return [Result("fake replay and actor", "FAIL", f"actions of shape {actions.shape}, not (2, {ACTION_DIM})")]
    return [Result("fake replay and actor", "PASS", f"batch of {len(batch)} fields sampled on {device}; K = 2 "
                   "policies handed to the host actor")]  # fmt: skip


def trace_run_block(algo: str) -> list[Result]:
    """Two blocks of ``Run`` (the initial one, then one of UPDATE_EVERY updates, so that an adv run's
    adversary updates once) with the environment on the CPU and the learner on the fake device;
    every update, and the work after it, under ``no_host_copies``."""
    name = f"fake Run blocks {algo}"
    config = RunConfig("cartpole_swingup", algo=algo, steps=20 + UPDATE_EVERY, initial_steps=20, block=UPDATE_EVERY,
                       episode_steps=10, hidden=FAKE_HP.hidden, batch_size=FAKE_HP.batch_size,
                       action_samples=FAKE_HP.action_samples, device=FAKE_ACCELERATOR, threads=1)  # fmt: skip
    with devices.fake_accelerator():
        run = Run(config)
        run.learner.update = without_host_copies(run.learner.update)
        run.extension.after_update = without_host_copies(run.extension.after_update)
        rows = [run.run_block(None) for _ in range(2)]
        tensors = learner_tensors(run.learner)
        if algo == "adv":
            tensors |= {f"adversary.{n}": t for n, t in run.extension.adversary.policy.state_dict().items()}
        stray = off_device(tensors, run.learner.device)
    updates = rows[-1][0][1]["updates"]
    adversary_updates = run.extension.adversary.agent_updates // UPDATE_EVERY if algo == "adv" else None
    if stray or updates != config.block or adversary_updates == 0:
        return [Result(name, "FAIL", f"{updates} updates, {adversary_updates} adversary updates; state off the "
                       f"device: {', '.join(stray[:5])}")]  # fmt: skip
    extra = f" and {adversary_updates} adversary update" if adversary_updates else ""
    return [Result(name, "PASS", f"{config.initial_steps} initial steps, then {updates} steps and updates{extra}, "
                   "environment on the CPU")]  # fmt: skip


def without_host_copies(f: Callable) -> Callable:
    """``f`` run under ``devices.no_host_copies()``."""

    def guarded(*args, **kwargs):
        with devices.no_host_copies():
            return f(*args, **kwargs)

    return guarded


def fake_steps() -> list[tuple[str, Callable[[], list[Result]]]]:
    """Every step of the fake trace, by name."""
    steps = []
    for fidelity in FIDELITIES:
        for algo in FAKE_ALGOS:
            if fidelity == "reference" and algo == "adv":
                continue  # refused in reference mode
            for precision in ("fp32", "bf16"):
                steps.append((f"fake pure update {algo} {precision} {fidelity}",
                              lambda a=algo, p=precision, f=fidelity: trace_pure_update(a, p, f)))  # fmt: skip
        for k in (1, TARGET_MEMBERS):
            steps.append((f"fake learner K={k} ramu {fidelity}", lambda k=k, f=fidelity: trace_learner(k, f)))
    steps.append(("fake replay and actor", trace_replay_and_actor))
    steps += [(f"fake Run blocks {algo}", lambda a=algo: trace_run_block(a)) for algo in ("ramu", "adv")]
    return steps


# --- the shell -----------------------------------------------------------------------------------------
def run_step(name: str, check: Callable[[], list[Result]]) -> list[Result]:
    """The step's results, printed, each with the step's seconds; FAIL with the one-line reason if it raised."""
    start = time.perf_counter()
    try:
        results = check()
    except Exception as e:  # a failing step must not stop the others
        results = [Result(name, "FAIL", f"{one_line(e)} (at {origin(e)})")]
    seconds = time.perf_counter() - start
    results = [dataclasses.replace(r, detail=f"{r.detail} [{seconds:.0f} s]".lstrip()) for r in results]
    for result in results:
        print(result.line(), flush=True)
    return results


def device_name(device: str) -> str:
    if not device.startswith("cuda"):
        return "cpu"
    return torch.cuda.get_device_name(device) if torch.cuda.is_available() else "no CUDA device visible to torch"


def header(device: str) -> str:
    machine = hardware.describe(device)
    name = device_name(device)
    flags = ", ".join(machine["cpu_flags"]) or "none of " + ", ".join(hardware.SHOWN_FLAGS)
    return (f"device {device} ({name}); CPU {machine['cpu']} ({torch.get_num_threads()} thread(s); flags: {flags}); "
            f"torch {torch.__version__}; bf16 native on {device}: {machine['bf16_native']}")  # fmt: skip


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--quick", action="store_true", help="smallest sizes, 1 thread (CI: proves the script runs)")
    parser.add_argument("--threads", type=int, help="CPU threads (default: torch's; 1 with --quick)")
    parser.add_argument("--fake-cuda", action="store_true",
                        help="only the trace on the data-less fake accelerator (any machine; CI): devices, dtypes, "
                             "shapes and host copies of the update, the learner, replay, actor and Run")  # fmt: skip
    args = parser.parse_args(argv)
    keep_freed_memory()
    threads = args.threads if args.threads is not None else (1 if args.quick or args.fake_cuda else None)
    if threads is not None:  # on a shared CPU, 2 threads of tiny work spin against the other jobs
        torch.set_num_threads(threads)
    if args.fake_cuda:
        print(f"fake accelerator {FAKE_ACCELERATOR} (FakeTensorMode); torch {torch.__version__}", flush=True)
        results = [r for name, check in fake_steps() for r in run_step(name, check)]
    else:
        results = real_steps(args)
    print("summary:\n" + summary_table(results))
    failed = [r.step for r in results if r.status == "FAIL"]
    print(f"{len(failed)} step(s) failed: {', '.join(failed)}" if failed else "no step failed")
    sys.exit(1 if failed else 0)


def real_steps(args: argparse.Namespace) -> list[Result]:
    print(header(args.device), flush=True)
    learners = Learners(args.device)
    results = run_step("parity", lambda: check_parity(args.device, args.quick))
    results += run_step("no host sync per update", lambda: check_no_sync(learners))
    rates: dict[int, float] = {}
    for k in throughput_plan(learners.cuda, args.quick)[0]:
        results += run_step(f"throughput K={k}", lambda k=k: check_throughput(learners, k, args.quick, rates))
    results += run_step("throughput target", lambda: check_target(rates, device_name(args.device)))
    learners.built.clear()
    with tempfile.TemporaryDirectory() as tmp:
        results += run_step("train/kill/resume/evaluate", lambda: check_resume(args.device, Path(tmp)))
    return results


if __name__ == "__main__":
    main()
