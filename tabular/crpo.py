"""Tabular CRPO for the RAMU safe RL problem (paper problem (3); Xu et al. 2021):

    maximize_pi J_{rho+,r}(pi)   subject to   J_{rho,c}(pi) <= B.

Each iteration evaluates pi exactly (RAMU value iteration for both signals). If the risk-averse
cost J_{rho,c} exceeds B it takes a softmax natural policy gradient step that lowers cost, otherwise
one that raises reward. For the softmax parameterization the NPG step is theta += lr * A / (1 - gamma)
(Agarwal et al. 2021). The advantage uses the RAMU Q: by Theorem 1, Q_{rho,c}^pi is the ordinary Q
of pi in the worst-case mixture model, so (Danskin) this is the natural gradient of the robust objective.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ramu_ref import Distortion

from .bellman import evaluate, policy_values, start_value
from .mdp import UncertainMDP


@dataclass(frozen=True)
class CRPOTrace:
    """Per iteration (all shape (iterations,)): J_{rho+,r}, J_{rho,c}, and whether the cost step ran."""

    reward: np.ndarray
    cost: np.ndarray
    cost_step: np.ndarray


@dataclass(frozen=True)
class CRPOResult:
    """policy: (S, A) the feasible iterate of highest reward (the least-cost iterate if none was
    feasible); last_policy: (S, A) the final iterate; feasible: whether `policy` meets the budget;
    chosen: the iteration whose iterate `policy` is (its values are trace.reward[chosen], trace.cost[chosen])."""

    policy: np.ndarray
    last_policy: np.ndarray
    feasible: bool
    trace: CRPOTrace
    chosen: int = -1


def softmax_policy(theta: np.ndarray) -> np.ndarray:
    """pi(a | s) = exp(theta[s, a]) / sum_b exp(theta[s, b]): (S, A)."""
    z = np.exp(theta - theta.max(axis=1, keepdims=True))
    return z / z.sum(axis=1, keepdims=True)


def crpo_step(
    theta: np.ndarray, Q: np.ndarray, policy: np.ndarray, lr: float, gamma: float, sign: float
) -> np.ndarray:
    """Softmax NPG step theta + sign * lr * (Q - V) / (1 - gamma); sign +1 raises Q's signal, -1 lowers it."""
    advantage = Q - policy_values(Q, policy)[:, None]
    return theta + sign * lr * advantage / (1.0 - gamma)


def tabular_crpo(
    mdp: UncertainMDP,
    budget: float,
    reward_distortion: Distortion,
    cost_distortion: Distortion,
    iterations: int = 300,
    lr: float = 0.1,
    tol: float = 1e-8,
    theta0: np.ndarray | None = None,
) -> CRPOResult:
    """Run tabular CRPO with exact RAMU policy evaluation.

    Args:
        budget: B for J_{rho,c} (inf: unconstrained, every step a reward step). reward_distortion / cost_distortion: g for rho+ and rho.
        iterations: CRPO iterations. lr: NPG step size. tol: evaluation accuracy.
        theta0: (S, A) initial logits (default zeros = the uniform policy).
    """
    budget = float(budget)
    if np.isnan(budget):
        raise ValueError("budget must be a number (use inf for an unconstrained run), got NaN")
    if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 1:
        raise ValueError(f"iterations must be a positive integer, got {iterations!r}")
    if not (np.isfinite(lr) and lr > 0):
        raise ValueError(f"lr must be a positive finite number, got {lr}")
    S, A = mdp.n_states, mdp.n_actions
    theta = np.zeros((S, A)) if theta0 is None else np.array(theta0, dtype=np.float64)
    if theta.shape != (S, A) or not np.all(np.isfinite(theta)):
        raise ValueError(f"theta0 must be a finite (S, A) = {(S, A)} array")
    Q_r = Q_c = None
    J_r, J_c, cost_step = np.empty(iterations), np.empty(iterations), np.zeros(iterations, dtype=bool)
    best, best_key, chosen = None, None, -1
    for i in range(iterations):
        pi = softmax_policy(theta)
        Q_r = evaluate(mdp, pi, reward_distortion, "reward", tol=tol, Q0=Q_r).Q  # warm start
        Q_c = evaluate(mdp, pi, cost_distortion, "cost", tol=tol, Q0=Q_c).Q
        J_r[i], J_c[i] = start_value(mdp, Q_r, pi), start_value(mdp, Q_c, pi)
        # Keep the feasible iterate of highest reward; before any is feasible, the least-cost one.
        key = (J_c[i] <= budget, J_r[i] if J_c[i] <= budget else -J_c[i])
        if best_key is None or key > best_key:
            best, best_key, chosen = pi, key, i
        cost_step[i] = J_c[i] > budget
        if cost_step[i]:
            theta = crpo_step(theta, Q_c, pi, lr, mdp.gamma, -1.0)
        else:
            theta = crpo_step(theta, Q_r, pi, lr, mdp.gamma, +1.0)
    return CRPOResult(best, softmax_policy(theta), bool(best_key[0]), CRPOTrace(J_r, J_c, cost_step), chosen)
