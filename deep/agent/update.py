"""One update of the CRPO + MPO learner with RAMU or ordinary critic targets (docs/deep.md, *The algorithm as implemented*): pure.

``losses`` is a pure function of (networks, state tensors, batch, noise) that returns the summed loss
of one update (critic, policy, Lagrange duals) and its diagnostics; ``sample_noise`` draws all of its
randomness. The shell that owns parameters, optimizer and generators, and stacks K seeds, is
deep/agent/learner.py.

One update = one pass of the target policy over the n*B perturbed next states and the B replay
states, one pass of the 4-member target critic (2 objectives x twins) over the n*B next-state rows,
one pass of both twins of each objective over the N*B E-step rows (twin 0 only with
``estep_critic="first"``), one pass of the online critic and of the online policy on the B replay
states, one backward. Everything stays on the device; nothing calls ``.item()``. With
``precision="bf16"`` the network passes run in bfloat16 (``networks.mlp_forward``), everything else
in float32.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch

import ramu_ref
from deep.agent import crpo, devices, mpo
from deep.agent.networks import Critics, GaussianPolicy
from deep.agent.replay import Batch
from deep.agent.targets import perturbation_factors, perturbed_next_states, risk_targets
from deep.config import Hyperparameters, resolve_distortion

OBJECTIVES = 2  # reward, cost
# Compute dtype of the network passes (``--precision``). Parameters, Adam state, risk weights, the
# temperature solve, KL terms and losses stay float32 in both (networks return float32).
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}
METRICS = (
    "critic_loss", "policy_loss", "temperature", "penalty_temperature", "weights_kl", "kl_mean", "kl_std",
    "alpha_mean", "alpha_std", "q_reward", "constraint_estimate", "cost_branch",
)  # fmt: skip


def compute_dtype(hp: Hyperparameters) -> torch.dtype:
    """The dtype of the update's network passes (``hp.precision``)."""
    return DTYPES[hp.precision]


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
            samples, eps, resolve_distortion(risk_reward), resolve_distortion(risk_cost), True, budget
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
    n, b, device = spec.samples, hp.batch_size, devices.generator_device(generator)
    factors = perturbation_factors(n, b, obs_dim, spec.eps, generator, device)
    next_action = torch.randn(n * b, action_dim, generator=generator, device=device)
    action = torch.randn(hp.action_samples, b, action_dim, generator=generator, device=device)
    return Noise(factors, next_action, action)


def normalize(obs: torch.Tensor, state: State) -> torch.Tensor:
    return (obs - state.obs_mean) / state.obs_std


def value_scale(state: State, hp: Hyperparameters) -> torch.Tensor | None:
    """What the critics' outputs are multiplied by to give Q (``Critics.forward``): the running return
    std (2,) in reference mode, where the networks learn values in its units; None (the output is Q)
    in paper mode."""
    return state.return_std if hp.reference else None


@torch.no_grad()
def critic_targets(
    nets: Networks, state: State, batch: Batch, noise: Noise, hp: Hyperparameters
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Critic targets and the E-step samples (one target-policy pass serves both).

    Returns:
        targets (2, B) for the reward and cost critics; actions (N, B, A) sampled from the target
        policy at the replay states (unclipped); its mean and std (B, A) there.
    """
    n, (b, d), dtype = noise.factors.shape[0], batch.obs.shape, compute_dtype(hp)
    next_obs = normalize(perturbed_next_states(batch.obs, batch.next_obs, noise.factors), state).reshape(n * b, d)
    mean_t, std_t = nets.target_policy(torch.cat([next_obs, normalize(batch.obs, state)]), dtype)
    next_action = (mean_t[: n * b] + std_t[: n * b] * noise.next_action).clamp(-1.0, 1.0)
    # Both twins of both objectives at the n*B next states, pessimistic side, then the risk measure.
    next_values = nets.target_critics.values(
        next_obs, next_action, "pessimistic", dtype=dtype, scale=value_scale(state, hp)
    ).view(OBJECTIVES, n, b)
    targets = risk_targets(
        torch.stack([batch.reward, batch.cost]), batch.not_done, next_values, state.risk_weights, hp.gamma,
        hp.risk_weighting,
    )
    mean_target, std_target = mean_t[n * b :], std_t[n * b :]
    return targets, mean_target + std_target * noise.action, mean_target, std_target


@torch.no_grad()
def estep_values(
    target_critics: Critics, obs: torch.Tensor, actions: torch.Tensor, hp: Hyperparameters, objective: int | None = None,
    scale: torch.Tensor | None = None,
) -> torch.Tensor:  # fmt: skip
    """Target-critic values of the N sampled actions per replay state, for the E-step and CRPO's estimate.

    ``hp.estep_critic``: "pessimistic" (the reference code: min over the reward twins, max over the
    cost twins) or "first" (twin 0 of each objective, as TD3's actor uses Q1: half the work of the
    update's largest critic pass).

    Args:
        obs: (B, D) normalised replay states; actions: (N, B, A) unclipped target-policy samples
        (clipped to [-1, 1] here, as the environment would). scale: ``value_scale``.
    Returns:
        (objectives, N, B), or (N, B) for one ``objective``.
    """
    n_act, b = actions.shape[:2]
    q = target_critics.values(
        obs, actions.clamp(-1.0, 1.0).reshape(n_act * b, -1), hp.estep_critic, objective, compute_dtype(hp), scale
    )
    return q.view(*q.shape[:-1], n_act, b)


def e_step_values(q_objective: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """The E-step's two objectives: (N, B) values to maximise and (N, B, A) unclipped actions -> (2, N, B),
    the values and multi-objective MPO's action penalty."""
    return torch.stack([q_objective, mpo.action_penalty(actions)])


def improvement_losses(
    e_step_q: torch.Tensor, log_temperatures: torch.Tensor, actions: torch.Tensor, mean_target: torch.Tensor,
    std_target: torch.Tensor, mean: torch.Tensor, std: torch.Tensor, state: State, hp: Hyperparameters,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:  # fmt: skip
    """MPO's E-step weights at given temperatures (both objectives' weight sets averaged) and its M-step
    losses (the full likelihood in reference mode, the decoupled one in paper mode).

    Returns:
        (policy_loss (), dual_loss (), weights KL (2,), M-step diagnostics).
    """
    weights, weights_kl = mpo.weights_and_kl(e_step_q, log_temperatures)
    policy_loss, dual_loss, diag = mpo.m_step_losses(
        actions, weights.mean(dim=0), mean_target, std_target, mean, std, state.log_alphas, state.kl_bounds,
        likelihood="full" if hp.reference else "decoupled",
    )  # fmt: skip
    return policy_loss, dual_loss, weights_kl, diag


def mpo_improvement(
    q_objective: torch.Tensor, actions: torch.Tensor, mean_target: torch.Tensor, std_target: torch.Tensor,
    mean: torch.Tensor, std: torch.Tensor, state: State, hp: Hyperparameters,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:  # fmt: skip
    """MPO's policy improvement for one objective to maximise (the agent's and the adversary's), with
    the temperatures solved in the graph (paper mode).

    E-step: the objective and the action penalty, temperatures solved jointly (warm start
    ``state.log_temperatures``), weight sets averaged; M-step with the duals ``state.log_alphas``.

    Args:
        q_objective: (N, B) values to maximise of the N sampled actions per state.
        actions: (N, B, A) unclipped samples of the target policy (mean_target, std_target (B, A)).
        mean, std: (B, A) the online policy at the replay states.
    Returns:
        (policy_loss (), dual_loss (), solved log temperatures (2,), weights KL (2,), M-step diagnostics).
    """
    e_step_q = e_step_values(q_objective, actions)
    log_temperatures = mpo.solve_temperature(
        e_step_q, state.eps_temperatures, state.log_temperatures, hp.temperature_iterations
    )
    policy_loss, dual_loss, weights_kl, diag = improvement_losses(
        e_step_q, log_temperatures, actions, mean_target, std_target, mean, std, state, hp
    )
    return policy_loss, dual_loss, log_temperatures, weights_kl, diag


def critic_loss(
    nets: Networks, state: State, obs: torch.Tensor, batch: Batch, targets: torch.Tensor, hp: Hyperparameters
) -> torch.Tensor:
    """The critics' squared error scaled by the running std of discounted returns (a reference-code
    fact): 0.5 mean_b ((Q - y) / std)^2 per twin, averaged over the twins (paper mode) or summed
    (reference mode), summed over the objectives. obs (B, D) normalised; targets (2, B)."""
    q_online = nets.critics(obs, batch.action, compute_dtype(hp), value_scale(state, hp))  # (2, 2, B)
    scaled_error = (q_online - targets[:, None]) / state.return_std[:, None, None]
    if hp.reference:
        return 0.5 * scaled_error.square().mean(dim=2).sum()
    return 0.5 * scaled_error.square().mean(dim=(1, 2)).sum()


def metric_vector(
    critic_loss: torch.Tensor, policy_loss: torch.Tensor, log_temperatures: torch.Tensor, weights_kl: torch.Tensor,
    diag: dict[str, torch.Tensor], q_reward: torch.Tensor, estimate: torch.Tensor, cost_branch: torch.Tensor,
) -> torch.Tensor:  # fmt: skip
    """One update's metrics, (len(METRICS),) in METRICS order."""
    temperatures = log_temperatures.exp()
    return torch.stack([
        critic_loss.detach(), policy_loss.detach(), temperatures[0], temperatures[1], weights_kl[0],
        diag["kl_mean"].sum(), diag["kl_std"].sum(), diag["alphas"][0].detach().mean(),
        diag["alphas"][1].detach().mean(), q_reward.mean(), estimate, cost_branch.to(estimate.dtype),
    ])  # fmt: skip


def losses(
    nets: Networks, state: State, batch: Batch, noise: Noise, spec: TargetSpec, hp: Hyperparameters
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One update's total loss in paper mode (critic + policy + duals from one pass; disjoint
    parameters, so one backward).

    Returns:
        (loss (), solved log temperatures (2,), metrics (len(METRICS),) in METRICS order).
    """
    obs, dtype = normalize(batch.obs, state), compute_dtype(hp)
    targets, actions, mean_target, std_target = critic_targets(nets, state, batch, noise, hp)
    q_actions = estep_values(nets.target_critics, obs, actions, hp)  # (2, N, B)
    loss_critic = critic_loss(nets, state, obs, batch, targets, hp)

    # E-step: CRPO picks the objective; the action penalty is a second objective; weights averaged.
    q_objective, cost_branch, estimate = crpo.select_objective(
        q_actions[0], q_actions[1], spec.budget, spec.constrained
    )
    mean, std = nets.policy(obs, dtype)
    policy_loss, dual_loss, log_temperatures, weights_kl, diag = mpo_improvement(
        q_objective, actions, mean_target, std_target, mean, std, state, hp
    )
    metrics = metric_vector(loss_critic, policy_loss, log_temperatures, weights_kl, diag, q_actions[0], estimate,
                            cost_branch)  # fmt: skip
    return loss_critic + policy_loss + dual_loss, log_temperatures, metrics


# Reference mode (the authors' order): the critics take their step and their targets theirs before
# the actor's E-step reads the target critics (deep/agent/learner.py runs the three phases).


def critic_phase(
    nets: Networks, state: State, batch: Batch, noise: Noise, spec: TargetSpec, hp: Hyperparameters
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The critics' loss, and the target policy's E-step samples (from the same target-policy pass).

    Returns:
        (critic loss (), actions (N, B, A) unclipped, mean_target, std_target (B, A)).
    """
    obs = normalize(batch.obs, state)
    targets, actions, mean_target, std_target = critic_targets(nets, state, batch, noise, hp)
    return critic_loss(nets, state, obs, batch, targets, hp), actions, mean_target, std_target


@torch.no_grad()
def estep_phase(
    nets: Networks, state: State, batch: Batch, actions: torch.Tensor, spec: TargetSpec, hp: Hyperparameters
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """CRPO's choice and the E-step's two objectives from the (stepped) target critics.

    Returns:
        (e_step_q (2, N, B), constraint estimate (), cost_branch () bool, q_reward (N, B)).
    """
    q_actions = estep_values(nets.target_critics, normalize(batch.obs, state), actions, hp,
                             scale=value_scale(state, hp))  # fmt: skip
    q_objective, cost_branch, estimate = crpo.select_objective(
        q_actions[0], q_actions[1], spec.budget, spec.constrained
    )
    return e_step_values(q_objective, actions), estimate, cost_branch, q_actions[0]


def policy_phase(
    nets: Networks, state: State, batch: Batch, actions: torch.Tensor, mean_target: torch.Tensor,
    std_target: torch.Tensor, e_step_q: torch.Tensor, log_temperatures: torch.Tensor, hp: Hyperparameters,
) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:  # fmt: skip
    """The policy's and the duals' losses at the temperatures solved on the host (``mpo.slsqp_temperature``).

    Returns:
        (policy loss + dual loss (), weights KL (2,), M-step diagnostics with the policy loss).
    """
    mean, std = nets.policy(normalize(batch.obs, state), compute_dtype(hp))
    policy_loss, dual_loss, weights_kl, diag = improvement_losses(
        e_step_q, log_temperatures, actions, mean_target, std_target, mean, std, state, hp
    )
    return policy_loss + dual_loss, weights_kl, {**diag, "policy_loss": policy_loss.detach()}
