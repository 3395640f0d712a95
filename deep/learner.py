"""The CRPO + MPO learner with RAMU or ordinary critic targets (spec deep.md).

``losses`` is the functional core: a pure function of (networks, state tensors, batch, noise) that
returns the summed loss of one update (critic, policy, Lagrange duals) and its diagnostics. The
``Learner`` class is the thin shell around it: it owns parameters, the optimizer and the random
generator, draws the noise, and applies one optimizer step and the Polyak averaging.

One update = one pass of the target policy over the n*B perturbed next states and the B replay
states, one pass of the 4-member target critic (2 objectives x twins) over the n*B next-state rows,
one pass of both twins of each objective over the N*B E-step rows (twin 0 only with
``estep_critic="first"``), one pass of the online critic and of the online policy on the B replay
states, one backward. Everything stays on the device; nothing calls ``.item()``. With
``precision="bf16"`` the network passes run in bfloat16 (``networks.mlp_forward``), everything else
in float32.
"""

from __future__ import annotations

import copy
import ctypes
import ctypes.util
import sys
import warnings
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch

import ramu_ref
from deep import crpo, mpo
from deep.networks import TWINS, Critics, GaussianPolicy, polyak_update
from deep.replay import Batch
from deep.targets import perturbation_factors, perturbed_next_states, risk_targets

OBJECTIVES = 2  # reward, cost
# Compute dtype of the network passes (``--precision``). Parameters, Adam state, risk weights, the
# temperature solve, KL terms and losses stay float32 in both (networks return float32).
PRECISIONS = {"fp32": torch.float32, "bf16": torch.bfloat16}
METRICS = (
    "critic_loss", "policy_loss", "temperature", "penalty_temperature", "weights_kl", "kl_mean", "kl_std",
    "alpha_mean", "alpha_std", "q_reward", "constraint_estimate", "cost_branch",
)  # fmt: skip


@dataclass(frozen=True)
class Hyperparameters:
    """Paper Table 5 and the reference-code facts (spec deep.md, "Networks and training")."""

    hidden: int = 256  # width of the 3 hidden layers (smaller only for quick tests/demos)
    gamma: float = 0.99
    tau: float = 5e-3  # Polyak rate of every target network (critics and policy)
    batch_size: int = 256
    action_samples: int = 20  # N, E-step actions per state
    learning_rate: float = 1e-4  # Adam, policy and critics
    dual_learning_rate: float = 1e-2  # Adam, M-step Lagrange multipliers
    eps_kl: float = 0.1  # E-step KL bound
    eps_penalty: float = 1e-3  # action-penalty objective's KL bound
    eps_mean: float = 0.01  # total mean-KL bound, divided by the action dimension
    eps_std: float = 1e-5  # total covariance-KL bound, divided by the action dimension
    grad_clip: float = 0.5  # policy gradient norm
    temperature_iterations: int = 20
    init_log_alpha_mean: float = 10.0  # softplus-raw M-step duals: Acme (JAX) MPO's initial values
    init_log_alpha_std: float = 1000.0
    obs_std_floor: float = 1e-3
    return_std_floor: float = 1e-2
    # E-step / CRPO estimate / adversary values: "pessimistic" twins (reference code: min reward,
    # max cost) or "first" (twin 0 of each objective: half the largest critic pass, not the reference).
    estep_critic: str = "pessimistic"
    precision: str = "fp32"  # compute dtype of the network passes: "fp32" or "bf16" (PRECISIONS)

    def __post_init__(self) -> None:
        if self.estep_critic not in TWINS:
            raise ValueError(f"estep_critic must be one of {', '.join(TWINS)}, got {self.estep_critic!r}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {self.precision!r}")

    @property
    def compute_dtype(self) -> torch.dtype:
        return PRECISIONS[self.precision]


@dataclass(frozen=True)
class TargetSpec:
    """Which critic targets and which E-step objective: RAMU (samples n, eps, distortions) or ordinary.

    ``constrained=False`` is unconstrained MPO (the cost critic is still learnt, for logging).
    """

    samples: int
    eps: float
    risk_reward: ramu_ref.Distortion
    risk_cost: ramu_ref.Distortion
    constrained: bool
    budget: float


def target_spec(
    algo: str, samples: int = 5, eps: float = 0.1, risk_reward: str = "wang:0.75", risk_cost: str = "wang:0.75",
    budget: float = 10.0,
) -> TargetSpec:  # fmt: skip
    """The TargetSpec of an algorithm name: "ramu", "ramu-expectation", "safe" or "mpo"."""
    if algo == "ramu":
        return TargetSpec(
            samples, eps, ramu_ref.parse_distortion(risk_reward), ramu_ref.parse_distortion(risk_cost), True, budget
        )
    if algo == "ramu-expectation":
        return TargetSpec(samples, eps, ramu_ref.expectation(), ramu_ref.expectation(), True, budget)
    if algo in ("safe", "mpo"):
        return TargetSpec(1, 0.0, ramu_ref.expectation(), ramu_ref.expectation(), algo == "safe", budget)
    raise ValueError(f"unknown algo {algo!r}; choose from ramu, ramu-expectation, safe, mpo")


class Networks(NamedTuple):
    policy: GaussianPolicy
    target_policy: GaussianPolicy
    critics: Critics
    target_critics: Critics


class Noise(NamedTuple):
    """All randomness of one update: factors (n, B, D); next_action (n*B, A); action (N, B, A) std normal."""

    factors: torch.Tensor
    next_action: torch.Tensor
    action: torch.Tensor


class State(NamedTuple):
    """Non-network tensors the losses read: normaliser, loss scales, duals, warm starts, bounds."""

    obs_mean: torch.Tensor  # (D,)
    obs_std: torch.Tensor  # (D,)
    return_std: torch.Tensor  # (2,) reward, cost
    log_alphas: torch.Tensor  # (2, A) softplus-raw M-step duals (mean, std)
    log_temperatures: torch.Tensor  # (2,) warm start: objective, action penalty
    eps_temperatures: torch.Tensor  # (2,) eps_kl, eps_penalty
    kl_bounds: torch.Tensor  # (2, 1) per-dimension mean and std bounds
    risk_weights: tuple[torch.Tensor, torch.Tensor]  # (n,) each, reward and cost


def sample_noise(
    spec: TargetSpec, hp: Hyperparameters, obs_dim: int, action_dim: int, generator: torch.Generator
) -> Noise:
    """Draw the update's noise from ``generator`` (fixed order, so runs are reproducible)."""
    n, b, device = spec.samples, hp.batch_size, generator.device
    factors = perturbation_factors(n, b, obs_dim, spec.eps, generator, device)
    next_action = torch.randn(n * b, action_dim, generator=generator, device=device)
    action = torch.randn(hp.action_samples, b, action_dim, generator=generator, device=device)
    return Noise(factors, next_action, action)


def normalize(obs: torch.Tensor, state: State) -> torch.Tensor:
    return (obs - state.obs_mean) / state.obs_std


@torch.no_grad()
def critic_targets(
    nets: Networks, state: State, batch: Batch, noise: Noise, hp: Hyperparameters
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Critic targets and the E-step samples (one target-policy pass serves both).

    Returns:
        targets (2, B) for the reward and cost critics; actions (N, B, A) sampled from the target
        policy at the replay states (unclipped); its mean and std (B, A) there.
    """
    n, (b, d), dtype = noise.factors.shape[0], batch.obs.shape, hp.compute_dtype
    next_obs = normalize(perturbed_next_states(batch.obs, batch.next_obs, noise.factors), state).reshape(n * b, d)
    mean_t, std_t = nets.target_policy(torch.cat([next_obs, normalize(batch.obs, state)]), dtype)
    next_action = (mean_t[: n * b] + std_t[: n * b] * noise.next_action).clamp(-1.0, 1.0)
    # Both twins of both objectives at the n*B next states, pessimistic side, then the risk measure.
    next_values = nets.target_critics.values(next_obs, next_action, "pessimistic", dtype=dtype).view(OBJECTIVES, n, b)
    targets = risk_targets(
        torch.stack([batch.reward, batch.cost]), batch.not_done, next_values, state.risk_weights, hp.gamma
    )
    mean_target, std_target = mean_t[n * b :], std_t[n * b :]
    return targets, mean_target + std_target * noise.action, mean_target, std_target


@torch.no_grad()
def estep_values(
    target_critics: Critics, obs: torch.Tensor, actions: torch.Tensor, hp: Hyperparameters, objective: int | None = None
) -> torch.Tensor:
    """Target-critic values of the N sampled actions per replay state, for the E-step and CRPO's estimate.

    ``hp.estep_critic``: "pessimistic" (the reference code: min over the reward twins, max over the
    cost twins) or "first" (twin 0 of each objective, as TD3's actor uses Q1: half the work of the
    update's largest critic pass).

    Args:
        obs: (B, D) normalised replay states; actions: (N, B, A) unclipped target-policy samples
        (clipped to [-1, 1] here, as the environment would).
    Returns:
        (objectives, N, B), or (N, B) for one ``objective``.
    """
    n_act, b = actions.shape[:2]
    q = target_critics.values(
        obs, actions.clamp(-1.0, 1.0).reshape(n_act * b, -1), hp.estep_critic, objective, hp.compute_dtype
    )
    return q.view(*q.shape[:-1], n_act, b)


def mpo_improvement(
    q_objective: torch.Tensor, actions: torch.Tensor, mean_target: torch.Tensor, std_target: torch.Tensor,
    mean: torch.Tensor, std: torch.Tensor, state: State, hp: Hyperparameters,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:  # fmt: skip
    """MPO's policy improvement for one objective to maximise (the agent's and the adversary's).

    E-step: the objective and the action penalty, temperatures solved jointly (warm start
    ``state.log_temperatures``), weight sets averaged; M-step with the duals ``state.log_alphas``.

    Args:
        q_objective: (N, B) values to maximise of the N sampled actions per state.
        actions: (N, B, A) unclipped samples of the target policy (mean_target, std_target (B, A)).
        mean, std: (B, A) the online policy at the replay states.
    Returns:
        (policy_loss (), dual_loss (), solved log temperatures (2,), weights KL (2,), M-step diagnostics).
    """
    e_step_q = torch.stack([q_objective, mpo.action_penalty(actions)])  # (2, N, B)
    log_temperatures = mpo.solve_temperature(
        e_step_q, state.eps_temperatures, state.log_temperatures, hp.temperature_iterations
    )
    weights, weights_kl = mpo.weights_and_kl(e_step_q, log_temperatures)
    policy_loss, dual_loss, diag = mpo.m_step_losses(
        actions, weights.mean(dim=0), mean_target, std_target, mean, std, state.log_alphas, state.kl_bounds
    )
    return policy_loss, dual_loss, log_temperatures, weights_kl, diag


def losses(
    nets: Networks, state: State, batch: Batch, noise: Noise, spec: TargetSpec, hp: Hyperparameters
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One update's total loss (critic + policy + duals; disjoint parameters, so one backward).

    Returns:
        (loss (), solved log temperatures (2,), metrics (len(METRICS),) in METRICS order).
    """
    obs, dtype = normalize(batch.obs, state), hp.compute_dtype
    targets, actions, mean_target, std_target = critic_targets(nets, state, batch, noise, hp)
    q_actions = estep_values(nets.target_critics, obs, actions, hp)  # (2, N, B)

    # Critics: squared error scaled by the running std of discounted returns (reference-code fact).
    q_online = nets.critics(obs, batch.action, dtype)  # (2, 2, B)
    scaled_error = (q_online - targets[:, None]) / state.return_std[:, None, None]
    critic_loss = 0.5 * scaled_error.square().mean(dim=(1, 2)).sum()

    # E-step: CRPO picks the objective; the action penalty is a second objective; weights averaged.
    q_objective, cost_branch, estimate = crpo.select_objective(
        q_actions[0], q_actions[1], spec.budget, spec.constrained
    )
    mean, std = nets.policy(obs, dtype)
    policy_loss, dual_loss, log_temperatures, weights_kl, diag = mpo_improvement(
        q_objective, actions, mean_target, std_target, mean, std, state, hp
    )
    temperatures = log_temperatures.exp()
    metrics = torch.stack([
        critic_loss.detach(), policy_loss.detach(), temperatures[0], temperatures[1], weights_kl[0],
        diag["kl_mean"].sum(), diag["kl_std"].sum(), diag["alphas"][0].detach().mean(),
        diag["alphas"][1].detach().mean(), q_actions[0].mean(), estimate, cost_branch.to(estimate.dtype),
    ])  # fmt: skip
    return critic_loss + policy_loss + dual_loss, log_temperatures, metrics


def compiled_losses():
    """``losses`` through ``torch.compile`` (``--compile``): the same function, its forward and backward
    fused by Inductor. Static shapes: it compiles once per run (~30-40 s on 2 CPU cores), then the update
    runs ~1.3x faster on CPU (benchmarks/README.md). Numerically equal to ``losses`` up to float
    reassociation (tests/test_deep_train.py); a run and its resume must use the same setting for
    bit-identical results.
    """
    # Dynamo warns that it traces through array_api_compat's lru_cache'd type checks (in
    # ramu_ref.sample_risk); those are pure functions of the array type, so tracing them is exact.
    warnings.filterwarnings("ignore", message="Dynamo detected a call to a `functools.lru_cache`", category=UserWarning)
    return torch.compile(losses, dynamic=False)


def keep_freed_memory() -> bool:
    """Ask glibc's malloc to keep freed blocks of up to 32 MiB for reuse instead of unmapping them.

    An update allocates and frees dozens of activation tensors of 1-21 MB (e.g. the E-step's
    (4, 5120, 256) hidden layers). By default glibc serves such blocks with mmap and returns them
    on free (or trims the heap), so every update page-faults its working set in again: measured
    19-24% of the update on CPU (benchmarks/README.md). Setting M_MMAP_THRESHOLD (32 MiB, glibc's
    maximum) and a large M_TRIM_THRESHOLD makes the process hold on to its peak working set instead
    (a few hundred MB for the paper's shapes). Process-wide and idempotent; a no-op (False) where the
    C library is not glibc.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3  # <malloc.h>
    return bool(mallopt(m_mmap_threshold, 32 * 1024 * 1024)) and bool(mallopt(m_trim_threshold, 2**30))


class Learner:
    """Owns the networks, the optimizer (Adam; three parameter groups) and the update's generator.

    Adam is torch's fused implementation (the same algorithm in one kernel per parameter group:
    4.5 -> 1.1 ms per step for these parameters on 2 CPU cores; benchmarks/README.md).

    Args:
        obs_dim, action_dim: task dimensions. spec: targets and objective. hp: hyperparameters.
        device: "cpu" or "cuda". seed: initialises the networks and the update generator.
    """

    def __init__(
        self, obs_dim: int, action_dim: int, spec: TargetSpec, hp: Hyperparameters, device: str, seed: int,
        compile: bool = False,
    ) -> None:  # fmt: skip
        self.obs_dim, self.action_dim, self.spec, self.hp = obs_dim, action_dim, spec, hp
        keep_freed_memory()
        self.losses = compiled_losses() if compile else losses
        self.device = torch.device(device)
        torch.manual_seed(seed)
        policy = GaussianPolicy(obs_dim, action_dim, hp.hidden).to(self.device)
        critics = Critics(obs_dim, action_dim, OBJECTIVES, hp.hidden).to(self.device)
        self.nets = Networks(policy, copy.deepcopy(policy), critics, copy.deepcopy(critics))
        for target in (self.nets.target_policy, self.nets.target_critics):
            target.requires_grad_(False)
        dev = {"device": self.device, "dtype": torch.float32}
        self.log_alphas = torch.tensor(
            [[hp.init_log_alpha_mean] * action_dim, [hp.init_log_alpha_std] * action_dim], **dev
        ).requires_grad_(True)
        self.optimizer = torch.optim.Adam([
            {"params": list(critics.parameters()), "lr": hp.learning_rate},
            {"params": list(policy.parameters()), "lr": hp.learning_rate},
            {"params": [self.log_alphas], "lr": hp.dual_learning_rate},
        ], fused=True)  # fmt: skip
        self.obs_mean = torch.zeros(obs_dim, **dev)
        self.obs_std = torch.ones(obs_dim, **dev)
        self.return_std = torch.ones(OBJECTIVES, **dev)
        self.log_temperatures = torch.zeros(2, **dev)
        self.eps_temperatures = torch.tensor([hp.eps_kl, hp.eps_penalty], **dev)
        self.kl_bounds = torch.tensor([[hp.eps_mean / action_dim], [hp.eps_std / action_dim]], **dev)
        self.risk_weights = tuple(
            torch.as_tensor(ramu_ref.sample_weights(g, spec.samples), **dev)
            for g in (spec.risk_reward, spec.risk_cost)
        )
        self.generator = torch.Generator(self.device).manual_seed(seed)
        self.metric_sums = torch.zeros(len(METRICS), **dev)
        self.updates_since_report = 0

    def state(self) -> State:
        return State(
            self.obs_mean, self.obs_std, self.return_std, self.log_alphas, self.log_temperatures,
            self.eps_temperatures, self.kl_bounds, self.risk_weights,
        )  # fmt: skip

    def set_normalizers(self, obs_mean: np.ndarray, obs_std: np.ndarray, return_std: np.ndarray) -> None:
        """Copy host statistics (once per block) into the device tensors the update reads."""
        for dst, src in ((self.obs_mean, obs_mean), (self.obs_std, obs_std), (self.return_std, return_std)):
            dst.copy_(torch.as_tensor(np.asarray(src, dtype=np.float32)))

    def update(self, batch: Batch) -> None:
        """One gradient step of critics, policy and duals, then Polyak averaging of both targets."""
        noise = sample_noise(self.spec, self.hp, self.obs_dim, self.action_dim, self.generator)
        loss, log_temperatures, metrics = self.losses(self.nets, self.state(), batch, noise, self.spec, self.hp)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.optimizer.param_groups[1]["params"], self.hp.grad_clip)
        self.optimizer.step()
        polyak_update(self.nets.target_critics, self.nets.critics, self.hp.tau)
        polyak_update(self.nets.target_policy, self.nets.policy, self.hp.tau)
        self.log_temperatures = log_temperatures
        self.metric_sums += metrics
        self.updates_since_report += 1

    def pop_metrics(self) -> dict[str, float]:
        """Means of the metrics since the last call (one host sync per block)."""
        means = (self.metric_sums / max(self.updates_since_report, 1)).tolist()
        self.metric_sums.zero_()
        self.updates_since_report = 0
        return dict(zip(METRICS, means))

    def state_dict(self) -> dict:
        return {
            "nets": {name: net.state_dict() for name, net in self.nets._asdict().items()},
            "optimizer": self.optimizer.state_dict(),
            "log_alphas": self.log_alphas.detach().clone(),
            "log_temperatures": self.log_temperatures.clone(),
            "normalizers": (self.obs_mean.clone(), self.obs_std.clone(), self.return_std.clone()),
            "generator": self.generator.get_state(),
            "metric_sums": self.metric_sums.clone(),
            "updates_since_report": self.updates_since_report,
        }

    def load_state_dict(self, state: dict) -> None:
        for name, net in self.nets._asdict().items():
            net.load_state_dict(state["nets"][name])
        with torch.no_grad():
            self.log_alphas.copy_(state["log_alphas"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.log_temperatures = state["log_temperatures"].to(self.device)
        for dst, src in zip((self.obs_mean, self.obs_std, self.return_std), state["normalizers"]):
            dst.copy_(src)
        self.generator.set_state(state["generator"])
        self.metric_sums.copy_(state["metric_sums"])
        self.updates_since_report = int(state["updates_since_report"])
