"""RAMU Bellman operators, value iteration and policy evaluation (paper Definition 3, Lemma 1, Theorem 1).

    (T_{rho,c} Q)(s, a)  = c(s, a) + gamma * rho_{k ~ mu_{s,a}} ( (P_k V_Q)(s, a) )          kind="cost"
    (T_{rho+,r} Q)(s, a) = r(s, a) + gamma * rho+_{k ~ mu_{s,a}} ( (P_k V_Q)(s, a) )         kind="reward"

with V_Q(s') = sum_a' pi(a' | s') Q(s', a') for policy evaluation, and V_Q(s') = max_a' Q (rewards) or
min_a' Q (costs) for optimal control. Both operators are gamma-contractions in the sup norm, so value
iteration converges to their unique fixed points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ramu_ref import Distortion
from ramu_ref._validate import as_finite_array, check_kind, check_simplex
from ramu_ref.risk import _rho_last

from . import _kernels
from .mdp import UncertainMDP, model_expectations


@dataclass(frozen=True)
class Evaluation:
    """A fixed point found by value iteration.

    Attributes:
        Q: (S, A) the fixed point, within `tol` of the true one in the sup norm.
        iterations: sweeps performed.
        residual: ||T Q_last - Q_last||_inf of the final sweep.
    """

    Q: np.ndarray
    iterations: int
    residual: float


def _check_args(mdp: UncertainMDP, distortion: Distortion, kind: str) -> None:
    if not isinstance(mdp, UncertainMDP):
        raise ValueError(f"mdp must be an UncertainMDP, got {type(mdp).__name__}")
    if not isinstance(distortion, Distortion):
        raise ValueError(f"distortion must be a Distortion (e.g. wang(0.75)), got {distortion!r}")
    check_kind(kind)


def check_policy(mdp: UncertainMDP, policy: np.ndarray) -> np.ndarray:
    """Validate a stochastic policy pi: (S, A) with rows on the simplex."""
    pi = as_finite_array(policy, "policy")
    if pi.shape != (mdp.n_states, mdp.n_actions):
        raise ValueError(f"policy must have shape (S, A) = {(mdp.n_states, mdp.n_actions)}, got {pi.shape}")
    check_simplex(pi, "policy (rows policy[s, :])", atol=mdp.atol)
    return pi


def check_q(mdp: UncertainMDP, Q: np.ndarray) -> np.ndarray:
    Q = as_finite_array(Q, "Q")
    if Q.shape != (mdp.n_states, mdp.n_actions):
        raise ValueError(f"Q must have shape (S, A) = {(mdp.n_states, mdp.n_actions)}, got {Q.shape}")
    return Q


def policy_values(Q: np.ndarray, policy: np.ndarray) -> np.ndarray:
    """V(s) = sum_a pi(a | s) Q(s, a): (S,)."""
    return np.einsum("sa,sa->s", policy, Q)


def greedy_values(Q: np.ndarray, kind: str) -> np.ndarray:
    """V(s) = max_a Q(s, a) for rewards, min_a Q(s, a) for costs: (S,)."""
    return Q.max(axis=1) if kind == "reward" else Q.min(axis=1)


def checked_values(mdp: UncertainMDP, Q: np.ndarray, policy: np.ndarray | None, kind: str) -> np.ndarray:
    """V_Q of a sweep, validating Q (and pi) on the way: policy_values, or greedy_values if policy is None.

    Float64 (S, A) arrays take one numba pass that checks and computes together; anything it cannot
    vouch for (other dtypes or layouts, a bad or borderline entry) goes through check_q / check_policy,
    which raise the usual errors.
    """
    shape = (mdp.n_states, mdp.n_actions)
    arrays = (Q,) if policy is None else (Q, policy)
    if shape[1] > 0 and all(
        type(x) is np.ndarray and x.dtype == np.float64 and x.shape == shape and x.flags.c_contiguous
        for x in arrays
    ):
        V = np.empty(shape[0])
        mode = 0 if policy is not None else 1 if kind == "reward" else 2
        # Row sums within a rounding margin of atol are left to check_simplex, which decides exactly.
        tol = mdp.atol - 1e-12 - 4e-16 * shape[1]
        kernel = _kernels.checked_values[shape[0] * shape[1] >= _kernels.PARALLEL_MIN_ROWS]
        if kernel(Q, Q if policy is None else policy, mode, tol, V):
            return V
    Q = check_q(mdp, Q)
    return greedy_values(Q, kind) if policy is None else policy_values(Q, check_policy(mdp, policy))


def model_risk(mdp: UncertainMDP, V: np.ndarray, distortion: Distortion, kind: str) -> np.ndarray:
    """rho_{k ~ mu_{s,a}}((P_k V)(s, a)) for costs, rho+ for rewards: (S, A).

    Dense: one BLAS product for all K models, then a numba row kernel with the cached table
    (`risk_table`). Sparse: the fused kernel (`_sparse_sweep`). The ramu_ref reference path when no
    table fits.
    """
    S, A, K = mdp.n_states, mdp.n_actions, mdp.n_models
    sign = 1.0 if kind == "cost" else -1.0
    table = risk_table(mdp, distortion)
    if table is None:
        X = model_expectations(mdp, V).reshape(S * A, K)
        return sign * _rho_last(sign * X, mdp.mu_sak.reshape(S * A, K), distortion).reshape(S, A)
    if mdp.is_sparse:
        return _sparse_sweep(mdp, V, table, sign, np.zeros(S * A), sign)
    X = model_expectations(mdp, V).reshape(S * A, K)
    out = np.empty(S * A)
    _kernels.risk_rows[S * A >= _kernels.PARALLEL_MIN_ROWS](X, sign, *_kernels.table_args(table), out)
    return out.reshape(S, A)


def _sparse_sweep(
    mdp: UncertainMDP, V: np.ndarray, table, sign: float, signal: np.ndarray, scale: float
) -> np.ndarray:
    """signal + scale * rho(sign * P_k V) in one pass over the sparse operator: (S, A).

    Per block of pairs the kernel forms the K expectations from the CSR rows, applies the risk from the
    table and writes the backup, so the (S*A, K) expectations never reach memory.
    """
    S, A, K = mdp.n_states, mdp.n_actions, mdp.n_models
    V = np.ascontiguousarray(V, dtype=np.float64)
    if V.shape != (S,):  # the kernel indexes V unchecked
        raise ValueError(f"V must have shape (S,) = {(S,)}, got {V.shape}")
    P = mdp.stacked
    out = np.empty(S * A)
    _kernels.sweep_csr[S * A >= _kernels.PARALLEL_MIN_ROWS](
        P.indptr, P.indices, P.data, V, K, sign, *_kernels.table_args(table),
        np.ascontiguousarray(signal, dtype=np.float64).ravel(), scale, out,
    )
    return out.reshape(S, A)


_MAX_TABLE_BYTES = 1 << 30


def risk_table(
    mdp: UncertainMDP, distortion: Distortion
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | np.ndarray | None:
    """The risk kernel's table for this MDP and distortion, built once and cached on the MDP.

    A shared mu with K <= 6: the order-code table (W, pj, pk). Otherwise the subset table
    G[m, A] = g(mu_m(A)) with one row per (s, a) (or one for a shared mu). None when that would exceed
    1 GiB: the sweep then takes the ramu_ref reference path.
    """
    cache = mdp._risk_tables
    if distortion not in cache:
        K = mdp.n_models
        mu_rows = mdp.mu.reshape(-1, K)
        if mu_rows.shape[0] == 1 and K <= _kernels.MAX_ORDER_K:
            cache[distortion] = _kernels.order_table(mu_rows[0], distortion)
        elif K > 24 or mu_rows.shape[0] * 8 << K > _MAX_TABLE_BYTES:
            cache[distortion] = None
        else:
            cache[distortion] = _kernels.subset_table(mu_rows, distortion)
    return cache[distortion]


def ramu_backup(mdp: UncertainMDP, V: np.ndarray, distortion: Distortion, kind: str) -> np.ndarray:
    """Signal + gamma * model risk of V: the common tail of both Bellman operators, (S, A)."""
    if mdp.is_sparse:
        table = risk_table(mdp, distortion)
        if table is not None:
            sign = 1.0 if kind == "cost" else -1.0
            return _sparse_sweep(mdp, V, table, sign, mdp.signal(kind), mdp.gamma * sign)
    return mdp.signal(kind) + mdp.gamma * model_risk(mdp, V, distortion, kind)


def ramu_bellman(
    mdp: UncertainMDP, Q: np.ndarray, policy: np.ndarray, distortion: Distortion, kind: str
) -> np.ndarray:
    """One application of T_{rho,c} (kind="cost") or T_{rho+,r} (kind="reward") to Q under policy pi.

    Args:
        Q: (S, A). policy: (S, A), rows on the simplex.
    Returns:
        (S, A).
    """
    _check_args(mdp, distortion, kind)
    return ramu_backup(mdp, checked_values(mdp, Q, policy, kind), distortion, kind)


def ramu_bellman_optimal(mdp: UncertainMDP, Q: np.ndarray, distortion: Distortion, kind: str) -> np.ndarray:
    """The optimal-control operator: V_Q = max_a Q for rewards (maximize), min_a Q for costs (minimize)."""
    _check_args(mdp, distortion, kind)
    return ramu_backup(mdp, checked_values(mdp, Q, None, kind), distortion, kind)


def _iterate(mdp, to_values, distortion, kind, tol, max_iter, Q0) -> Evaluation:
    """Value iteration Q <- backup(to_values(Q)) until the a-posteriori bound certifies `tol`.

    Stops when ||Q_{n+1} - Q_n||_inf <= tol (1 - gamma) / gamma, which guarantees
    ||Q_{n+1} - Q*||_inf <= tol by the gamma-contraction.
    """
    if not (np.isfinite(tol) and tol > 0):
        raise ValueError(f"tol must be a positive finite number, got {tol}")
    if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)) or max_iter < 1:
        raise ValueError(f"max_iter must be a positive integer, got {max_iter!r}")
    Q = np.zeros((mdp.n_states, mdp.n_actions)) if Q0 is None else check_q(mdp, Q0).copy()
    threshold = tol * (1.0 - mdp.gamma) / mdp.gamma if mdp.gamma > 0 else np.inf
    residual = np.inf
    for it in range(1, max_iter + 1):
        Q_next = ramu_backup(mdp, to_values(Q), distortion, kind)
        residual = float(np.max(np.abs(Q_next - Q)))
        Q = Q_next
        if residual <= threshold:
            return Evaluation(Q, it, residual)
    raise RuntimeError(
        f"value iteration did not reach tol={tol} in max_iter={max_iter} sweeps (last residual {residual:.3g}); "
        "raise max_iter or tol"
    )


def evaluate(
    mdp: UncertainMDP,
    policy: np.ndarray,
    distortion: Distortion,
    kind: str,
    tol: float = 1e-8,
    max_iter: int = 100_000,
    Q0: np.ndarray | None = None,
) -> Evaluation:
    """RAMU policy evaluation: the fixed point Q_{rho,c}^pi (or Q_{rho+,r}^pi) to sup-norm accuracy `tol`."""
    _check_args(mdp, distortion, kind)
    pi = check_policy(mdp, policy)
    return _iterate(mdp, lambda Q: policy_values(Q, pi), distortion, kind, tol, max_iter, Q0)


def solve(
    mdp: UncertainMDP,
    distortion: Distortion,
    kind: str,
    tol: float = 1e-8,
    max_iter: int = 100_000,
    Q0: np.ndarray | None = None,
) -> Evaluation:
    """RAMU optimal control by value iteration: maximize rewards under rho+, or minimize costs under rho."""
    _check_args(mdp, distortion, kind)
    return _iterate(mdp, lambda Q: greedy_values(Q, kind), distortion, kind, tol, max_iter, Q0)


def greedy_policy(Q: np.ndarray, kind: str) -> np.ndarray:
    """Deterministic policy (S, A) picking argmax_a Q for rewards, argmin_a Q for costs."""
    check_kind(kind)
    best = Q.argmax(axis=1) if kind == "reward" else Q.argmin(axis=1)
    return np.eye(Q.shape[1])[best]


def start_value(mdp: UncertainMDP, Q: np.ndarray, policy: np.ndarray) -> float:
    """J = sum_s d0(s) sum_a pi(a | s) Q(s, a)."""
    return float(mdp.d0 @ policy_values(Q, policy))


def value(
    mdp: UncertainMDP, policy: np.ndarray, distortion: Distortion, kind: str, tol: float = 1e-8, **kwargs
) -> float:
    """J_{rho,c}(pi) (kind="cost") or J_{rho+,r}(pi) (kind="reward") from the evaluated fixed point."""
    ev = evaluate(mdp, policy, distortion, kind, tol=tol, **kwargs)
    return start_value(mdp, ev.Q, check_policy(mdp, policy))
