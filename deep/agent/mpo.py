"""MPO policy improvement (docs/deep.md, *The algorithm as implemented*; Abdolmaleki et al. 2018).

E-step: for each replay state, N actions from the target policy are weighted by softmax(Q / eta),
with the temperature eta solving the convex dual (Liu et al. 2022 solve it exactly per update)
    min_{eta > 0}  g(eta) = eta eps_KL + eta mean_b [logsumexp_i(Q_bi / eta) - log N].
g'(eta) = eps_KL - mean_b KL(w_b || uniform), so at an active optimum the weights' mean KL equals
eps_KL. We solve for u = log eta by safeguarded Newton (d KL / d u = -mean_b Var_w(Q / eta)) inside a
bisection bracket, for a fixed number of iterations, entirely with tensor ops (no host sync).

M-step: weighted maximum likelihood with decoupled per-dimension KL trust regions between the target
policy and the online policy (mean and std separately), enforced by softplus Lagrange multipliers.

Reference mode (the authors' code) solves the same dual in eta with SciPy's SLSQP on the host, stopped
early as their code stops it (``slsqp_temperature``), and maximises the full likelihood.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.optimize
import scipy.special
import torch

LOG_TEMPERATURE_BOUNDS = (math.log(1e-8), math.log(1e4))
# The authors' temperature solve (robust_safe_rl/algs/update_algs/mpo.py): SLSQP from the previous
# temperature, tol 1e-3, at most 10 iterations, eta in [1e-6, 1e3].
SLSQP_BOUNDS, SLSQP_TOL, SLSQP_MAXITER = (1e-6, 1e3), 1e-3, 10


def temperature_dual(eta: float | np.ndarray, q: np.ndarray, eps_kl: float) -> np.ndarray:
    """g(eta) = eta (eps_KL + mean_b [logsumexp_i(Q_bi / eta) - log N]) in float64: q (N, B)."""
    z = q / eta
    return eta * (np.mean(scipy.special.logsumexp(z, axis=0) - math.log(q.shape[0])) + eps_kl)


def slsqp_temperature(q: np.ndarray, eps_kl: float, start: float) -> float:
    """The authors' E-step temperature: ``scipy.optimize.minimize(g, [start], method="SLSQP",
    bounds=[SLSQP_BOUNDS], tol=SLSQP_TOL, options={"maxiter": SLSQP_MAXITER})`` (gradient by SciPy's
    finite differences), from the previous solve's eta. It stops well short of the optimum where the
    dual is flat: for the action penalty, whose slope at eta = 10 is at most eps_penalty = 1e-3 = tol,
    it stops at its start (tests/test_fidelity.py). q (N, B) float32 values to maximise."""
    result = scipy.optimize.minimize(
        temperature_dual, np.array([start], dtype=np.float64), args=(np.asarray(q), eps_kl), method="SLSQP",
        bounds=[SLSQP_BOUNDS], tol=SLSQP_TOL, options={"maxiter": SLSQP_MAXITER},
    )  # fmt: skip
    return float(result.x[0])


def weights_and_kl(q: torch.Tensor, log_temperature: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Softmax weights over the action axis and their mean KL from uniform.

    Args:
        q: (K, N, B) values of N actions in B states for K independent objectives.
        log_temperature: (K,) log eta per objective.
    Returns:
        weights (K, N, B) summing to 1 over N; kl (K,) = mean_b sum_i w log(N w).
    """
    z = q / log_temperature.exp()[:, None, None]
    log_w = torch.log_softmax(z, dim=1)
    w = log_w.exp()
    kl = (w * log_w).sum(dim=1).mean(dim=-1) + math.log(q.shape[1])
    return w, kl


def solve_temperature(
    q: torch.Tensor, eps_kl: torch.Tensor, log_temperature: torch.Tensor, iterations: int = 20
) -> torch.Tensor:
    """argmin over u = log eta of the dual g, per objective, warm-started at ``log_temperature``.

    Each iteration evaluates f(u) = eps_KL - KL(u) (increasing in u), shrinks the bracket
    [lo, hi] (f(lo) < 0 <= f(hi)), and takes the Newton step u - f / f' if it stays inside the
    bracket, else the bracket midpoint. When the constraint is inactive (KL < eps_KL for every eta,
    e.g. all Q equal), u converges to the lower bound, where the weights are as greedy as allowed.
    The iteration count is fixed, not a tolerance: from a cold start with nearly equal Q (a fresh
    critic, the first update) 20 iterations can stop at a KL residual ~1e-4; warm-started, later
    updates converge well within it.

    Both f and f' come from three sums of one exponential per value: with d = Q - max_i Q (<= 0,
    taken once) and z = d / eta, e = exp(z), S_k = sum_i e z^k per state,
        KL_b = S_1 / S_0 - log S_0 + log N,   f'(u) = mean_b Var_w(z) = mean_b [S_2 / S_0 - (S_1 / S_0)^2],
    the softmax weights w = e / S_0 never formed (S_0 >= 1: the maximum's term is 1).

    Args:
        q: (K, N, B) action values; eps_kl: (K,) KL bounds; log_temperature: (K,) warm start.
    Returns:
        (K,) solved log eta, detached.
    """
    q = q.detach()
    d = q - q.amax(dim=1, keepdim=True)
    lo = torch.full_like(eps_kl, LOG_TEMPERATURE_BOUNDS[0])
    hi = torch.full_like(eps_kl, LOG_TEMPERATURE_BOUNDS[1])
    u = log_temperature.detach().clamp(*LOG_TEMPERATURE_BOUNDS)
    for _ in range(iterations):
        z = d / u.exp()[:, None, None]
        e = z.exp()
        s0, s1, s2 = e.sum(dim=1), (e * z).sum(dim=1), (e * z.square()).sum(dim=1)
        mean_z = s1 / s0
        f = eps_kl - (mean_z - s0.log()).mean(dim=-1) - math.log(q.shape[1])
        slope = (s2 / s0 - mean_z.square()).mean(dim=-1)  # df/du = mean_b Var_w(z) >= 0
        lo = torch.where(f < 0, u, lo)
        hi = torch.where(f < 0, hi, u)
        newton = u - f / slope.clamp_min(1e-12)
        u = torch.where((newton > lo) & (newton < hi), newton, 0.5 * (lo + hi))
    return u


def action_penalty(actions: torch.Tensor) -> torch.Tensor:
    """Multi-objective MPO's action penalty, -||a - clip(a, -1, 1)||_2: actions (..., A) -> (...)."""
    return -torch.linalg.vector_norm(actions - actions.clamp(-1.0, 1.0), dim=-1)


def gaussian_log_prob(x: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """Per-dimension log N(x; mean, std^2), broadcast: (..., A)."""
    return -0.5 * ((x - mean) / std).square() - std.log() - 0.5 * math.log(2 * math.pi)


def decoupled_kl(
    mean_target: torch.Tensor, std_target: torch.Tensor, mean: torch.Tensor, std: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-dimension KLs from the target policy, averaged over states: inputs (B, A) -> two (A,).

    kl_mean = KL(N(mu_t, s_t) || N(mu, s_t)) = (mu_t - mu)^2 / (2 s_t^2)
    kl_std  = KL(N(mu_t, s_t) || N(mu_t, s)) = log(s / s_t) + s_t^2 / (2 s^2) - 1/2
    """
    kl_mean = ((mean_target - mean).square() / (2 * std_target.square())).mean(dim=0)
    kl_std = (std.log() - std_target.log() + std_target.square() / (2 * std.square()) - 0.5).mean(dim=0)
    return kl_mean, kl_std


def m_step_losses(
    actions: torch.Tensor,
    weights: torch.Tensor,
    mean_target: torch.Tensor,
    std_target: torch.Tensor,
    mean: torch.Tensor,
    std: torch.Tensor,
    log_alphas: torch.Tensor,
    kl_bounds: torch.Tensor,
    likelihood: str = "decoupled",
) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
    """Weighted-ML policy loss and the Lagrange-dual loss (Abdolmaleki et al. 2018, eq. 9-10).

    ``likelihood="decoupled"``: -sum_i w_i [log N(a_i; mu, s_t) + log N(a_i; mu_t, s)] (online mean
    with the target std, plus the target mean with the online std); ``"full"`` (the authors' code):
    -sum_i w_i log N(a_i; mu, s), the online policy alone. Both averaged over the states.

    Args:
        actions: (N, B, A) sampled (unclipped) actions; weights: (N, B) E-step weights.
        mean_target, std_target: (B, A) target policy; mean, std: (B, A) online policy.
        log_alphas: (2, A) raw duals, alpha = softplus(raw): row 0 for the mean, row 1 for the std.
        kl_bounds: (2, 1) per-dimension KL bounds (mean, std), on the device.
    Returns:
        (policy_loss, dual_loss, diagnostics with kl_mean, kl_std (A,) and alphas (2, A)).
    """
    if likelihood == "full":
        ml_loss = -(weights * gaussian_log_prob(actions, mean, std).sum(dim=-1)).sum(dim=0).mean()
    elif likelihood == "decoupled":
        log_prob_mean = gaussian_log_prob(actions, mean, std_target).sum(dim=-1)  # (N, B): fixed std
        log_prob_std = gaussian_log_prob(actions, mean_target, std).sum(dim=-1)  # (N, B): fixed mean
        ml_loss = -(weights * (log_prob_mean + log_prob_std)).sum(dim=0).mean()
    else:
        raise ValueError(f"likelihood must be 'decoupled' or 'full', got {likelihood!r}")
    kl_mean, kl_std = decoupled_kl(mean_target, std_target, mean, std)
    kls = torch.stack([kl_mean, kl_std])  # (2, A)
    alphas = torch.nn.functional.softplus(log_alphas)
    policy_loss = ml_loss + (alphas.detach() * kls).sum()
    dual_loss = (alphas * (kl_bounds - kls.detach())).sum()
    return policy_loss, dual_loss, {"kl_mean": kl_mean.detach(), "kl_std": kl_std.detach(), "alphas": alphas}
