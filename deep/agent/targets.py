"""Critic targets: ordinary one-sample (Safe RL) and RAMU (docs/deep.md, *The algorithm as implemented*).

RAMU target for a transition (s, a, r, c, s'_obs, done), n perturbed next states
    s'_j = s + (1 + x_j) (s'_obs - s),   x_j ~ U[-2 eps, 2 eps] i.i.d. per sample, transition, dimension,
one target-policy action per s'_j, pessimistic twin value (min for reward, max for cost), then
    y   = r + gamma (1 - done) rho+_g(values_r)   and   y_c = c + gamma (1 - done) rho_g(values_c),
with rho / rho+ the sample risk estimators of ``ramu_ref``. The ordinary target is the special case
n = 1, eps = 0 (a single sample's risk is its value), so Safe RL and RAMU share this code.

Perturbations act on raw (unnormalised) observations, exactly as in the reference; the learner
normalises afterwards. Normalisation is affine per dimension, so perturbing normalised states with
the same x would give the same result; raw keeps the definition independent of the normaliser.
"""

from __future__ import annotations

import torch

import ramu_ref


def perturbation_factors(
    samples: int, batch: int, obs_dim: int, eps: float, generator: torch.Generator, device: torch.device
) -> torch.Tensor:
    """Factors 1 + x with x ~ U[-2 eps, 2 eps]: (samples, batch, obs_dim) in [1 - 2 eps, 1 + 2 eps]."""
    u = torch.rand(samples, batch, obs_dim, generator=generator, device=device)
    return 1.0 + (2.0 * u - 1.0) * (2.0 * eps)


def perturbed_next_states(obs: torch.Tensor, next_obs: torch.Tensor, factors: torch.Tensor) -> torch.Tensor:
    """s + factors (s'_obs - s): obs, next_obs (B, D), factors (n, B, D) -> (n, B, D).

    Computed as s'_obs + (factors - 1)(s'_obs - s), which is exactly s'_obs where a factor is 1
    (eps = 0, the ordinary target) instead of differing from it by rounding.
    """
    return torch.addcmul(next_obs, factors - 1.0, next_obs - obs)


# (reward's rho+, cost's rho) of each risk weighting (deep.config.RISK_WEIGHTINGS).
RISK_FUNCTIONS = {
    "sorted": (ramu_ref.sample_risk_plus, ramu_ref.sample_risk),
    "unsorted-2023": (ramu_ref.sample_risk_plus_unsorted_2023, ramu_ref.sample_risk_unsorted_2023),
}
REWARD, COST = 0, 1  # objective indices (of Critics, and of the targets' rows)


def pessimistic(q: torch.Tensor, objectives: tuple[int, ...] = (REWARD, COST)) -> torch.Tensor:
    """Twin values (len(objectives), 2 twins, ...) -> (len(objectives), ...): min over the twins for
    the reward, max for the cost: the pessimistic side of each. ``objectives`` names the objective
    of each row of ``q`` (default: reward, then cost)."""
    return torch.stack([q[i].amax(dim=0) if k == COST else q[i].amin(dim=0) for i, k in enumerate(objectives)])


def risk_targets(
    signals: torch.Tensor,
    not_done: torch.Tensor,
    next_values: torch.Tensor,
    weights: tuple[torch.Tensor, ...],
    gamma: float,
    weighting: str = "sorted",
) -> torch.Tensor:
    """y_k = signal_k + gamma (1 - done) rho_k(next values over the n samples).

    Args:
        signals: (objectives, B) rewards (row 0) and costs (row 1).
        not_done: (B,) 1 - done (the time limit is not terminal).
        next_values: (objectives, n, B) pessimistic target-critic values at the perturbed next states.
        weights: per objective the (n,) ``ramu_ref.sample_weights`` of its distortion, on the device.
        weighting: "sorted" (the paper's estimator) or "unsorted-2023" (the authors' first published
            pairing, ``ramu_ref.sample_risk_unsorted_2023``).
    Returns:
        (objectives, B) targets: rho+ (``sample_risk_plus``) for the reward, rho (``sample_risk``)
        for the cost.
    """
    risk_fns = RISK_FUNCTIONS[weighting]
    rho = torch.stack(
        [risk_fns[k](next_values[k], weights[k], axis=0) for k in range(next_values.shape[0])]
    )
    return signals + gamma * not_done * rho
