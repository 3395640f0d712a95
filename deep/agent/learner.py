"""The learner's shell: K seeds' parameters, optimizer and generators, and the stacking transform
that runs the pure update (deep/agent/update.py) for all of them at once.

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
    if not compile:
        return fn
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
    no host sync."""
    norms = torch.stack([torch.linalg.vector_norm(g.flatten(1), dim=1) for g in grads])  # (P, K)
    total = torch.linalg.vector_norm(norms, dim=0)
    scale = (max_norm / (total + eps)).clamp(max=1.0)
    torch._foreach_mul_(grads, [scale.view(-1, *[1] * (g.dim() - 1)) for g in grads])
    return total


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
    mode's critic and actor steps each step their own groups."""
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
            if not params:
                continue
            (b1, b2), lr, eps = group["betas"], group["lr"], group["eps"]
            for p in params:
                if not self.state[p]:
                    self.state[p] = {"step": torch.zeros((), dtype=torch.float32, device=p.device),
                                     "exp_avg": torch.zeros_like(p), "exp_avg_sq": torch.zeros_like(p)}  # fmt: skip
            states = [self.state[p] for p in params]
            grads = [p.grad for p in params]
            m, v = [s["exp_avg"] for s in states], [s["exp_avg_sq"] for s in states]
            steps = [s["step"] for s in states]
            torch._foreach_add_(steps, 1.0)
            torch._foreach_lerp_(m, grads, 1.0 - b1)
            torch._foreach_lerp_(v, torch._foreach_mul(grads, grads), 1.0 - b2)
            for param, mean, second, t in zip(params, m, v, steps):
                alpha = lr * torch.sqrt(1.0 - b2**t) / (1.0 - b1**t)
                param.sub_(alpha * mean / (second.sqrt() + eps))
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
        if hp.reference:
            self.phases = {phase: stacked_losses(template, k, compile, False, phase)
                           for phase in ("critic", "estep", "policy")}  # fmt: skip
        else:
            self.losses = stacked_losses(template, k, compile, self.cuda_graphs)
        dev = {"device": self.device, "dtype": torch.float32}
        self.log_alphas = initial_log_alphas(hp, action_dim, self.device).repeat(k, 1, 1).requires_grad_(True)
        group = lambda prefix: [p for n, p in self.params.items() if n.startswith(prefix)]  # noqa: E731
        self.optimizer = mpo_adam(hp, group("policy."), self.log_alphas, critics=group("critics."))
        self.polyak_critics = (group("target_critics."), group("critics."))
        self.polyak_policy = (group("target_policy."), group("policy."))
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
        if self.cuda_graphs:  # a new iteration: the previous replay's outputs may be overwritten
            torch.compiler.cudagraph_mark_step_begin()
        loss, log_temperatures, metrics = self.losses(self.params, self.stacked_state(), stack(batches), stack(noise))
        self._step(loss)
        with torch.no_grad():
            torch._foreach_lerp_(self.polyak_critics[0] + self.polyak_policy[0],
                                 self.polyak_critics[1] + self.polyak_policy[1], hp.tau)  # fmt: skip
        self.log_temperatures = log_temperatures.detach().clone()  # a copy: it outlives a CUDA-graph replay
        self.metrics.add(metrics)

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
        hp, state = self.hp, self.stacked_state()
        critic_loss, actions, mean_target, std_target = self.phases["critic"](self.params, state, batch, noise)
        self._step(critic_loss)
        with torch.no_grad():
            torch._foreach_lerp_(*self.polyak_critics, hp.tau)
        e_step_q, estimate, cost_branch, q_reward = self.phases["estep"](self.params, state, batch, actions)
        self.log_temperatures = self.slsqp_temperatures(e_step_q)
        loss, weights_kl, diag = self.phases["policy"](
            self.params, state, batch, actions, mean_target, std_target, e_step_q, self.log_temperatures
        )
        self._step(loss)
        with torch.no_grad():
            torch._foreach_lerp_(*self.polyak_policy, hp.tau)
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
