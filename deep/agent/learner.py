"""The learner's shell: K seeds' parameters, optimizer and generators, and the stacking transform
that runs the pure update (deep/agent/update.py) for all of them at once; compiled on the CPU, each
optimisation step is one graph (``fused_step``).

``Learner`` owns parameters, the optimizer and the random generators, draws the noise, and applies
one optimizer step and the Polyak averaging. It holds K members (seeds) stacked along a leading axis
and runs ``update.losses`` for all of them at once (``stacked_losses``: ``torch.func.vmap``); a
single run is K = 1, the stack of one. In reference mode (``hp.fidelity == "reference"``) an update is
the authors' three phases instead (``update.critic_phase``, ``estep_phase``, ``policy_phase``), each
stacked the same way, with the temperatures solved on the host between the last two and ``KerasAdam``
stepping each phase's parameters.
"""

from __future__ import annotations

import copy
import functools
import math
import warnings
from collections.abc import Sequence

import numpy as np
import torch
import torch.utils._pytree as pytree
from torch import nn
from torch.func import functional_call, stack_module_state, vmap

import ramu_ref
from deep.agent import devices, mpo, update
from deep.agent.networks import Critics, GaussianPolicy
from deep.agent.replay import Batch
from deep.agent.update import METRICS, OBJECTIVES, Networks, Noise, State, TargetSpec, sample_noise
from deep.config import Hyperparameters

# What MemberNetworks.forward runs: the paper mode's one-pass update, or one of the reference mode's
# three phases (deep/agent/update.py).
PHASES = {"losses": update.losses, "critic": update.critic_phase, "estep": update.estep_phase,
          "policy": update.policy_phase}  # fmt: skip


class MemberNetworks(nn.Module):
    """One member's four networks as one module, so ``torch.func`` can swap in its parameters."""

    def __init__(self, nets: Networks, spec: TargetSpec, hp: Hyperparameters) -> None:
        super().__init__()
        self.policy, self.target_policy, self.critics, self.target_critics = nets
        self.spec, self.hp = spec, hp

    def networks(self) -> Networks:
        return Networks(self.policy, self.target_policy, self.critics, self.target_critics)

    def forward(self, *args, phase: str = "losses"):
        if phase == "policy":  # the policy phase needs no TargetSpec
            return PHASES[phase](self.networks(), *args, self.hp)
        return PHASES[phase](self.networks(), *args, self.spec, self.hp)


def stacked_losses(
    template: MemberNetworks, members: int, compile: bool = False, cuda_graphs: bool = False, phase: str = "losses"
):  # fmt: skip
    """``losses`` (or another of ``PHASES``) of K members at once: f(params {name: (K, ...)}, state,
    batch, noise, each with a leading K axis) -> (loss (K,), log temperatures (K, 2), metrics
    (K, len(METRICS))) for ``losses``; each phase's outputs with a leading K axis.

    ``losses`` runs under ``torch.func.vmap``, so every member's temperature solve, CRPO choice,
    normaliser and risk weights stay its own by construction (the batched matmuls see K x the
    ensemble members). ``compile``: through ``torch.compile`` (static shapes); ``cuda_graphs`` adds
    ``mode="reduce-overhead"``, which captures the forward and backward as CUDA graphs and replays
    them (the noise is drawn outside, from the members' generators).
    """

    def member(params, *args):
        return functional_call(template, params, args, {"phase": phase})

    # K = 1 is the stack of one, but vmap's per-op batching rules cost ~20% of an eager update on
    # CPU (benchmarks/README.md), so it calls the same function on member 0 and restores the axis.
    fn = vmap(member) if members > 1 else lambda *args: _unsqueeze(member(*(_first(a) for a in args)))
    return compiled(fn, cuda_graphs) if compile else fn


def compiled(fn, cuda_graphs: bool = False):
    """``fn`` through ``torch.compile`` (static shapes; ``cuda_graphs``: ``mode="reduce-overhead"``),
    as the learner compiles its losses and its optimisation steps."""
    # Dynamo warns that it traces through array_api_compat's lru_cache'd type checks (in
    # ramu_ref.sample_risk); those are pure functions of the array type, so tracing them is exact.
    warnings.filterwarnings("ignore", message="Dynamo detected a call to a `functools.lru_cache`", category=UserWarning)
    return torch.compile(fn, dynamic=False, mode="reduce-overhead" if cuda_graphs else None)


def _first(tree):
    return pytree.tree_map(lambda t: t[0], tree)


def _unsqueeze(tree):
    return pytree.tree_map(lambda t: t.unsqueeze(0), tree)


def clip_grad_norms_(grads: list[torch.Tensor], max_norm: float, eps: float = 1e-6) -> torch.Tensor:
    """``torch.nn.utils.clip_grad_norm_``'s rule per member: grads [(K, ...)] -> member k's tensors
    scaled by min(1, max_norm / (||g_k|| + eps)), ||g_k|| the 2-norm over all of its tensors
    (eps = 0: ``tf.clip_by_global_norm``'s rule). Returns the norms (K,) before clipping. In place,
    no host sync (also inside a compiled update)."""
    norms = torch.stack([torch.linalg.vector_norm(g.flatten(1), dim=1) for g in grads])  # (P, K)
    total = torch.linalg.vector_norm(norms, dim=0)
    scale = (max_norm / (total + eps)).clamp(max=1.0)
    torch._foreach_mul_(grads, [scale.view(-1, *[1] * (g.dim() - 1)) for g in grads])
    return total


def adam_moments(optimizer: torch.optim.Optimizer, tensors: Sequence[torch.Tensor]) -> tuple[list, list, list]:
    """(exp_avgs, exp_avg_sqs, steps) of ``tensors`` in ``optimizer``'s state, created as torch's
    fused Adam creates them on its first step where missing (zeros; the step a float32 scalar on the
    tensor's device), so that both optimizers' checkpoints have one layout."""
    for p in tensors:
        if not optimizer.state[p]:
            optimizer.state[p] = {"step": torch.zeros((), dtype=torch.float32, device=p.device),
                                  "exp_avg": torch.zeros_like(p), "exp_avg_sq": torch.zeros_like(p)}  # fmt: skip
    states = [optimizer.state[p] for p in tensors]
    return [s["exp_avg"] for s in states], [s["exp_avg_sq"] for s in states], [s["step"] for s in states]


def adam_(
    params: Sequence[torch.Tensor], grads: Sequence[torch.Tensor], exp_avgs: Sequence[torch.Tensor],
    exp_avg_sqs: Sequence[torch.Tensor], steps: Sequence[torch.Tensor], lrs: Sequence[float],
    betas: tuple[float, float], eps: float,
) -> None:  # fmt: skip
    """One step of torch's Adam with the arithmetic of its fused CPU kernel, in place, for the
    compiled update (``fused_step``; eager runs take the kernel itself): with t the step,
        m <- b1 m + (1 - b1) g,  v <- b2 v + (1 - b2) g^2,
        p <- p - (lr / (1 - b1^t)) m / (sqrt(v) / sqrt(1 - b2^t) + eps),
    the two bias corrections in float64 and rounded once to float32, as the kernel computes them."""
    b1, b2 = betas
    for p, g, m, v, t, lr in zip(params, grads, exp_avgs, exp_avg_sqs, steps, lrs):
        t.add_(1.0)
        step_size = (lr / (1.0 - b1 ** t.double())).float()
        bias_correction2_sqrt = torch.sqrt(1.0 - b2 ** t.double()).float()
        m.mul_(b1).add_(g * (1.0 - b1))
        v.mul_(b2).add_(g * g * (1.0 - b2))
        p.sub_(step_size * m / (v.sqrt() / bias_correction2_sqrt + eps))


def keras_adam_(
    params: Sequence[torch.Tensor], grads: Sequence[torch.Tensor], exp_avgs: Sequence[torch.Tensor],
    exp_avg_sqs: Sequence[torch.Tensor], steps: Sequence[torch.Tensor], lrs: Sequence[float],
    betas: tuple[float, float], eps: float,
) -> None:  # fmt: skip
    """One step of Adam as Keras steps it (``KerasAdam``), in place: eager and in the compiled update."""
    b1, b2 = betas
    torch._foreach_add_(list(steps), 1.0)
    torch._foreach_lerp_(list(exp_avgs), list(grads), 1.0 - b1)
    torch._foreach_lerp_(list(exp_avg_sqs), torch._foreach_mul(list(grads), list(grads)), 1.0 - b2)
    for param, mean, second, t, lr in zip(params, exp_avgs, exp_avg_sqs, steps, lrs):
        alpha = lr * torch.sqrt(1.0 - b2**t) / (1.0 - b1**t)
        param.sub_(alpha * mean / (second.sqrt() + eps))


# The M-step duals' name among an update's trainable tensors (they live in State, not in the modules).
DUALS = "log_alphas"


def fused_step(loss_fn, trainable: Sequence[str], lrs: Sequence[float], betas: tuple[float, float], eps: float,
               keras: bool, hp: Hyperparameters):  # fmt: skip
    """One optimisation step of ``loss_fn`` as one function, which ``torch.compile`` makes one graph
    (no autograd engine, optimizer or Python between the pieces): the same step as the eager
    learner's backward, per-member clipping of the policy's gradients (``clip_grad_norms_``), Adam
    (``adam_``, or ``keras_adam_`` in reference mode) and Polyak averaging of the targets of what
    was stepped.

    ``loss_fn(params {name: (K, ...)}, state, *args) -> (loss (K,), *outputs)`` (``stacked_losses``);
    ``trainable``: the names of the tensors it steps (module parameters, and ``DUALS`` for
    ``state.log_alphas``), with their learning rates ``lrs``. Returns step(params, state, moments,
    *args) -> (loss (K,), *outputs), which updates params, state.log_alphas and moments
    (``adam_moments``' lists, in ``trainable``'s order) in place. Gradients by ``torch.func.grad`` of
    the members' summed loss: each member's gradient is its own loss's, as in the eager backward.
    Every trainable tensor gets one (zero if unused, where the eager optimizer would skip it; none of
    the update's is unused: the eager-vs-compiled tests compare every parameter and moment).
    """
    policy = [i for i, name in enumerate(trainable) if name.startswith("policy.")]
    targets = [f"target_{name}" for name in trainable if name != DUALS]
    stepped = [name for name in trainable if name != DUALS]
    optimizer_step = keras_adam_ if keras else adam_

    def step(params, state, moments, *args):
        tensors = {name: state.log_alphas if name == DUALS else params[name] for name in trainable}

        def total(tensors):
            modules = {**params, **{name: tensors[name] for name in stepped}}
            loss, *outputs = loss_fn(modules, state._replace(log_alphas=tensors.get(DUALS, state.log_alphas)), *args)
            return loss.sum(), (loss, outputs)

        grads, (loss, outputs) = torch.func.grad(total, has_aux=True)(tensors)
        grads = [grads[name] for name in trainable]
        if policy:
            clip_grad_norms_([grads[i] for i in policy], hp.grad_clip, hp.grad_clip_eps)
        optimizer_step([tensors[name] for name in trainable], grads, *moments, lrs, betas, eps)
        torch._foreach_lerp_([params[t] for t in targets], [params[s] for s in stepped], hp.tau)
        return (loss, *outputs)

    return step


def alias_parameters(module: nn.Module, params: dict[str, torch.Tensor], k: int) -> nn.Module:
    """``module`` with every parameter replaced by member k of the stacked ``params`` (same storage:
    the stacked optimizer step and Polyak averaging show through; ``requires_grad`` as before)."""
    for name, old in list(module.named_parameters()):
        owner, _, leaf = name.rpartition(".")
        view = params[name].detach()[k]
        module.get_submodule(owner)._parameters[leaf] = nn.Parameter(view, requires_grad=old.requires_grad)
    return module


def initial_log_alphas(hp: Hyperparameters, action_dim: int, device: torch.device) -> torch.Tensor:
    """(2, A) softplus-raw M-step duals (mean, std) at their initial values, float32."""
    return torch.tensor([[hp.init_log_alpha_mean] * action_dim, [hp.init_log_alpha_std] * action_dim],
                        device=device, dtype=torch.float32)  # fmt: skip


def mpo_adam(hp: Hyperparameters, policy: list, log_alphas: torch.Tensor, critics: list | None = None):
    """One Adam with groups [critics,] policy, duals: torch's fused Adam in paper mode (one kernel per
    group: 4.5 -> 1.1 ms per step for one member's parameters on 2 CPU cores, benchmarks/README.md),
    ``KerasAdam`` in reference mode. A parameter without a gradient is not stepped, so the reference
    mode's critic and actor steps each step their own groups. The compiled CPU update keeps its state
    here but steps inside its graph (``fused_step``: ``adam_``, ``keras_adam_``)."""
    groups = [] if critics is None else [{"params": critics, "lr": hp.learning_rate}]
    groups += [{"params": policy, "lr": hp.learning_rate}, {"params": [log_alphas], "lr": hp.dual_learning_rate}]
    if hp.reference:
        return KerasAdam(groups, eps=hp.adam_eps)
    return torch.optim.Adam(groups, fused=True, eps=hp.adam_eps)


class KerasAdam(torch.optim.Optimizer):
    """Adam as Keras (the authors' TensorFlow) steps it: with t the step,
        m <- m + (1 - b1) (g - m),  v <- v + (1 - b2) (g^2 - v),
        p <- p - lr sqrt(1 - b2^t) / (1 - b1^t) m / (sqrt(v) + eps),
    so eps is added to the uncorrected sqrt(v) (torch adds it to sqrt(v / (1 - b2^t))): the same
    update as torch's Adam with eps / sqrt(1 - b2^t) in place of eps. The state (step, exp_avg,
    exp_avg_sq) has torch Adam's layout, so checkpoints and stacking treat it alike. No host sync."""

    def __init__(self, params, lr: float = 1e-3, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-7) -> None:
        super().__init__(params, {"lr": lr, "betas": betas, "eps": eps})

    @torch.no_grad()
    def step(self, closure=None):
        for group in self.param_groups:
            params = [p for p in group["params"] if p.grad is not None]
            if params:
                keras_adam_(params, [p.grad for p in params], *adam_moments(self, params), [group["lr"]] * len(params),
                            group["betas"], group["eps"])  # fmt: skip
        return None


class MetricSums:
    """Per-update metrics of K members summed on the device and read once per block (one host sync).

    ``sums``: (K, len(names)). ``pop`` gives each member's means since the last pop ("" for every
    metric if there was no update)."""

    def __init__(self, names: Sequence[str], members: int, device: torch.device) -> None:
        self.names = tuple(names)
        self.sums = torch.zeros(members, len(self.names), device=device, dtype=torch.float32)
        self.count = 0

    def add(self, metrics: torch.Tensor) -> None:
        self.sums += metrics.detach().view_as(self.sums)
        self.count += 1

    def pop(self) -> list[dict]:
        if not self.count:
            return [dict.fromkeys(self.names, "") for _ in range(len(self.sums))]
        means = devices.host(self.sums / self.count).tolist()
        self.sums.zero_()
        self.count = 0
        return [dict(zip(self.names, row)) for row in means]

    def state_dict(self, member: int) -> dict:
        """Member ``member``'s entries in the checkpoint format."""
        return {"metric_sums": self.sums[member].clone(), "updates_since_report": self.count}

    def load_state_dict(self, states: Sequence[dict]) -> None:
        """Restore from one ``state_dict`` per member."""
        self.sums.copy_(torch.stack([s["metric_sums"].to(self.sums.device) for s in states]).view_as(self.sums))
        self.count = int(states[0]["updates_since_report"])


class Learner:
    """K independent learners (one per seed) updated by one batched update; K = 1 is a stack of one.

    Every parameter, Adam moment, dual, temperature warm start, normaliser, risk-weight vector and
    metric carries a leading member axis K; each member has its own generator (noise and batches).
    One Adam (``mpo_adam``) steps the stacked parameters (Adam is elementwise, so this is K Adams); the
    policy's gradient norm is clipped per member (``clip_grad_norms_``); Polyak averaging is one fused
    lerp. Member k is initialised exactly as a single learner with seed k (``torch.manual_seed``),
    and draws the same streams, so a stacked run is K single runs up to float reassociation in the
    batched kernels (tests/test_deep_stacked.py).

    ``members[k]`` are member k's networks as modules whose parameters alias the stacked storage
    (acting, the adversary, evaluation, tests); ``nets`` is ``members[0]``. ``state(k)`` is member k's
    State. Checkpoints are per member, in the single-run format (``state_dict(k)``), so a member of
    a stacked run can be resumed alone and single runs can be stacked.

    Args:
        obs_dim, action_dim: task dimensions. spec: targets and objective. hp: hyperparameters.
        device: "cpu" or "cuda". seeds: one int or K ints: initialise the networks and the generators.
        compile: ``torch.compile`` the losses (on CUDA with CUDA-graph capture).
    """

    def __init__(
        self, obs_dim: int, action_dim: int, spec: TargetSpec, hp: Hyperparameters, device: str,
        seeds: int | Sequence[int], compile: bool = False,
    ) -> None:  # fmt: skip
        self.seeds = (seeds,) if isinstance(seeds, int) else tuple(int(s) for s in seeds)
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds must name at least one seed, without duplicates, got {list(self.seeds)}")
        self.obs_dim, self.action_dim, self.spec, self.hp = obs_dim, action_dim, spec, hp
        self.k = k = len(self.seeds)
        if not devices.available(device):
            raise ValueError(f"--device {device} requested but torch sees no such device")
        self.device = torch.device(device)
        host_nets = [self._init_networks(seed) for seed in self.seeds]
        with devices.on_host():
            template = MemberNetworks(Networks(*(copy.deepcopy(m).to("meta") for m in host_nets[0])), spec, hp)
        members = [MemberNetworks(Networks(*(devices.to_device(m, self.device) for m in nets)), spec, hp)
                   for nets in host_nets]  # fmt: skip
        self.params, _ = stack_module_state(members)  # name -> (K, ...); targets without grad
        self.members = [alias_parameters(m, self.params, i).networks() for i, m in enumerate(members)]
        self.nets = self.members[0]
        # Reference mode solves its temperatures on the host between two graphs: no CUDA-graph capture.
        self.cuda_graphs = compile and self.device.type == "cuda" and not hp.reference
        # On the CPU a compiled update is one graph per optimisation step (``fused_step``); on CUDA the
        # losses are compiled (and captured) and the optimizer steps outside.
        self.fused = compile and self.device.type == "cpu"
        # What each optimisation step steps: paper mode's one step all of it, reference mode's critic
        # step the critics, its policy step the policy and the duals.
        prefixes = {"losses": ("critics.", "policy.", DUALS), "critic": ("critics.",), "policy": ("policy.", DUALS)}
        phases = ("critic", "estep", "policy") if hp.reference else ("losses",)
        self.trainable = {phase: [n for prefix in prefixes[phase] for n in (*self.params, DUALS) if n.startswith(prefix)]
                          for phase in phases if phase in prefixes}  # fmt: skip
        losses = {phase: stacked_losses(template, k, compile and (phase == "estep" or not self.fused), self.cuda_graphs,
                                        phase) for phase in phases}  # fmt: skip
        if hp.reference:
            self.phases = losses
        else:
            self.losses = losses["losses"]
        dev = {"device": self.device, "dtype": torch.float32}
        self.log_alphas = initial_log_alphas(hp, action_dim, self.device).repeat(k, 1, 1).requires_grad_(True)
        group = lambda prefix: [p for n, p in self.params.items() if n.startswith(prefix)]  # noqa: E731
        self.optimizer = mpo_adam(hp, group("policy."), self.log_alphas, critics=group("critics."))
        # Per step, the targets and the online tensors they follow (Polyak averaging of the eager path).
        self.polyak = {phase: ([self.params[f"target_{n}"] for n in names if n != DUALS],
                               [self.params[n] for n in names if n != DUALS])
                       for phase, names in self.trainable.items()}  # fmt: skip
        if self.fused:
            # What the compiled steps read and write in place: views of the parameters, without autograd.
            self.detached = {name: p.detach() for name, p in self.params.items()}
            lr = {id(p): g["lr"] for g in self.optimizer.param_groups for p in g["params"]}
            betas, eps = self.optimizer.param_groups[0]["betas"], self.optimizer.param_groups[0]["eps"]
            self.steps = {
                phase: compiled(fused_step(losses[phase], names, [lr[id(t)] for t in self.trainable_tensors(phase)],
                                           betas, eps, hp.reference, hp))
                for phase, names in self.trainable.items()
            }  # fmt: skip
        self.obs_mean = torch.zeros(k, obs_dim, **dev)
        self.obs_std = torch.ones(k, obs_dim, **dev)
        self.return_std = torch.ones(k, OBJECTIVES, **dev)
        self.log_temperatures = torch.full((k, 2), math.log(hp.init_temperature), **dev)
        self.eps_temperatures = torch.tensor([hp.eps_kl, hp.eps_penalty], **dev).repeat(k, 1)
        self.kl_bounds = torch.tensor([[hp.eps_mean / action_dim], [hp.eps_std / action_dim]], **dev).repeat(k, 1, 1)
        self.risk_weights = tuple(
            torch.as_tensor(ramu_ref.sample_weights(g, spec.samples), **dev).repeat(k, 1)
            for g in (spec.risk_reward, spec.risk_cost)
        )
        self.generators = [devices.generator(self.device, seed) for seed in self.seeds]
        self.metrics = MetricSums(METRICS, k, self.device)

    def _init_networks(self, seed: int) -> Networks:
        """A single learner's networks for ``seed`` on the host, drawn from the CPU generator (targets
        start as copies, without gradients); the caller moves them to the device."""
        obs_dim, action_dim, hidden, fidelity = self.obs_dim, self.action_dim, self.hp.hidden, self.hp.fidelity
        with devices.on_host():
            torch.manual_seed(seed)
            policy = GaussianPolicy(obs_dim, action_dim, hidden, fidelity)
            critics = Critics(obs_dim, action_dim, OBJECTIVES, hidden, fidelity)
            nets = Networks(policy, copy.deepcopy(policy), critics, copy.deepcopy(critics))
        for target in (nets.target_policy, nets.target_critics):
            target.requires_grad_(False)
        return nets

    def trainable_tensors(self, phase: str) -> list[torch.Tensor]:
        """The tensors one optimisation step of ``phase`` steps, in ``self.trainable[phase]``'s order."""
        return [self.log_alphas if n == DUALS else self.params[n] for n in self.trainable[phase]]

    @property
    def generator(self) -> torch.Generator:
        """Member 0's generator (the only one of a single run)."""
        return self.generators[0]

    def stacked_state(self) -> State:
        """Every member's State, each field with a leading K axis (the update's input)."""
        return State(
            self.obs_mean, self.obs_std, self.return_std, self.log_alphas, self.log_temperatures,
            self.eps_temperatures, self.kl_bounds, self.risk_weights,
        )  # fmt: skip

    def state(self, member: int = 0) -> State:
        """Member ``member``'s State (views of the stacked tensors)."""
        return pytree.tree_map(lambda t: t[member], self.stacked_state())

    def set_normalizers(
        self, obs_mean: np.ndarray, obs_std: np.ndarray, return_std: np.ndarray, member: int = 0
    ) -> None:
        """Copy one member's host statistics (once per block) into the device tensors the update reads."""
        for dst, src in ((self.obs_mean, obs_mean), (self.obs_std, obs_std), (self.return_std, return_std)):
            dst[member].copy_(torch.as_tensor(np.asarray(src, dtype=np.float32)))

    def update(self, batches: Sequence[Batch]) -> None:
        """One gradient step of every member's critics, policy and duals, then Polyak averaging of the
        targets. ``batches``: one Batch per member, sampled with that member's generator (before its
        noise, so a member draws the same streams as the single run with its seed)."""
        if len(batches) != self.k:
            raise ValueError(f"update needs one batch per member ({self.k}), got {len(batches)}")
        hp, dims = self.hp, (self.obs_dim, self.action_dim)
        noise = [sample_noise(self.spec, hp, *dims, g) for g in self.generators]
        stack = lambda items: pytree.tree_map(lambda *t: torch.stack(t), *items)  # noqa: E731
        if hp.reference:
            return self._reference_update(stack(batches), stack(noise))
        loss, log_temperatures, metrics = self._optimise("losses", stack(batches), stack(noise))
        self.log_temperatures = log_temperatures.detach().clone()  # a copy: it outlives a CUDA-graph replay
        self.metrics.add(metrics)

    def _optimise(self, phase: str, *args) -> tuple:
        """One optimisation step of ``phase``'s loss and the Polyak averaging of the targets of what it
        stepped (``self.trainable[phase]``): its outputs (loss (K,), ...). Compiled on the CPU: one
        graph (``fused_step``); else the losses, then backward, clipping and the optimizer step."""
        state = self.stacked_state()
        if self.fused:
            tensors = self.trainable_tensors(phase)
            moments = adam_moments(self.optimizer, tensors)
            with torch.no_grad():  # the step is pure but for its in-place writes into the shared storage
                return self.steps[phase](self.detached, state._replace(log_alphas=self.log_alphas.detach()), moments,
                                         *args)  # fmt: skip
        if self.cuda_graphs:  # a new iteration: the previous replay's outputs may be overwritten
            torch.compiler.cudagraph_mark_step_begin()
        loss, *outputs = (self.losses if phase == "losses" else self.phases[phase])(self.params, state, *args)
        self._step(loss)
        with torch.no_grad():
            torch._foreach_lerp_(*self.polyak[phase], self.hp.tau)
        return (loss, *outputs)

    def _step(self, loss: torch.Tensor) -> None:
        """Backward ``loss`` (K,), clip the policy's gradients per member, step what has gradients."""
        self.optimizer.zero_grad(set_to_none=True)
        loss.sum().backward()
        policy_grads = [p.grad for p in self.optimizer.param_groups[1]["params"] if p.grad is not None]
        if policy_grads:
            clip_grad_norms_(policy_grads, self.hp.grad_clip, self.hp.grad_clip_eps)
        self.optimizer.step()

    def _reference_update(self, batch: Batch, noise: Noise) -> None:
        """The authors' order: critics step, target critics Polyak; then the E-step on the stepped
        target critics with the temperatures solved by SLSQP on the host (one device-to-host copy of
        the E-step values per update), the policy and duals step, the target policy Polyak."""
        critic_loss, actions, mean_target, std_target = self._optimise("critic", batch, noise)
        e_step_q, estimate, cost_branch, q_reward = self.phases["estep"](self.params, self.stacked_state(), batch, actions)
        self.log_temperatures = self.slsqp_temperatures(e_step_q)
        _, weights_kl, diag = self._optimise(
            "policy", batch, actions, mean_target, std_target, e_step_q, self.log_temperatures
        )
        metrics = torch.stack([
            update.metric_vector(critic_loss[k], diag["policy_loss"][k], self.log_temperatures[k], weights_kl[k],
                                 {key: v[k] for key, v in diag.items()}, q_reward[k], estimate[k], cost_branch[k])
            for k in range(self.k)
        ])  # fmt: skip
        self.metrics.add(metrics)

    def slsqp_temperatures(self, e_step_q: torch.Tensor) -> torch.Tensor:
        """(K, 2) log temperatures solved per member and objective by ``mpo.slsqp_temperature``, each
        from its previous temperature: e_step_q (K, 2, N, B)."""
        # one device-to-host copy: the E-step values, then the warm starts and the KL bounds
        flat = devices.host(torch.cat([e_step_q.detach().float().flatten(), self.log_temperatures.exp().flatten(),
                                       self.eps_temperatures.flatten()]))  # fmt: skip
        q = flat[: e_step_q.numel()].reshape(e_step_q.shape)
        start, eps = (part.reshape(self.k, 2).astype(np.float64) for part in np.split(flat[e_step_q.numel() :], 2))
        solved = [[mpo.slsqp_temperature(q[k, i], eps[k, i], start[k, i]) for i in range(2)] for k in range(self.k)]
        return torch.tensor(solved, dtype=torch.float64).log().to(device=self.device, dtype=torch.float32)

    @property
    def metric_sums(self) -> torch.Tensor:
        """(K, len(METRICS)) sums since the last ``pop_metrics``."""
        return self.metrics.sums

    def pop_metrics(self) -> list[dict[str, float]]:
        """Per member, the means of the metrics since the last call (one host sync per block)."""
        return self.metrics.pop()

    def finite_members(self) -> list[bool]:
        """Per member, whether all of its online parameters and duals are finite (one host sync)."""
        online = [p for g in self.optimizer.param_groups for p in g["params"]]
        finite = torch.stack([torch.isfinite(p.detach().flatten(1)).all(dim=1) for p in online]).all(dim=0)
        return devices.host(finite).tolist()

    def state_dict(self, member: int = 0) -> dict:
        """Member ``member``'s state in the single-run checkpoint format (copies, not views)."""
        opt = self.optimizer.state_dict()
        per_param = {i: {name: (v[member].clone() if v.dim() else v.clone()) for name, v in s.items()}
                     for i, s in opt["state"].items()}  # fmt: skip
        return {
            "nets": {name: {key: t.clone() for key, t in net.state_dict().items()}
                     for name, net in self.members[member]._asdict().items()},
            "optimizer": {"state": per_param, "param_groups": opt["param_groups"]},
            "log_alphas": self.log_alphas[member].detach().clone(),
            "log_temperatures": self.log_temperatures[member].clone(),
            "normalizers": tuple(t[member].clone() for t in (self.obs_mean, self.obs_std, self.return_std)),
            "generator": self.generators[member].get_state(),
            **self.metrics.state_dict(member),
        }  # fmt: skip

    def load_state_dict(self, states: dict | Sequence[dict]) -> None:
        """Restore every member from its single-run state (one dict per member; a dict for K = 1)."""
        states = [states] if isinstance(states, dict) else list(states)
        if len(states) != self.k:
            raise ValueError(f"load_state_dict needs one state per member ({self.k}), got {len(states)}")
        def stacked(*keys) -> torch.Tensor:  # the members' tensors at states[k][keys[0]][keys[1]]...
            return torch.stack([functools.reduce(lambda d, key: d[key], keys, s).to(self.device) for s in states])

        with torch.no_grad():
            for name, net in self.nets._asdict().items():
                for key in net.state_dict():
                    self.params[f"{name}.{key}"].copy_(stacked("nets", name, key))
            self.log_alphas.copy_(stacked("log_alphas"))
        opt = states[0]["optimizer"]
        self.optimizer.load_state_dict({
            "state": {i: {name: stacked("optimizer", "state", i, name) if v.dim() else v for name, v in group.items()}
                      for i, group in opt["state"].items()},
            "param_groups": opt["param_groups"],
        })  # fmt: skip
        self.log_temperatures = stacked("log_temperatures")
        for i, dst in enumerate((self.obs_mean, self.obs_std, self.return_std)):
            dst.copy_(stacked("normalizers", i))
        for generator, s in zip(self.generators, states):
            generator.set_state(s["generator"])
        self.metrics.load_state_dict(states)
