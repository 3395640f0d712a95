"""The RAMU Bellman operator as a robust MDP, solved by linear programming (paper Theorem 1, Corollary 1).

For a concave distortion g, Lemma 2 writes the model risk as an envelope over the core of the
submodular capacity g o mu_{s,a},

    U_{s,a} = { beta in simplex(K) : sum_{k in A} beta_k <= g(mu_{s,a}(A)) for every nonempty A },

and Corollary 1 turns the RAMU operator into an (s, a)-rectangular robust Bellman operator over the
mixture set P_{s,a} = { sum_k beta_k P_k(. | s, a) : beta in U_{s,a} }:

    (T_{rho,c} Q)(s, a)  = c(s, a) + gamma * max_{p in P_{s,a}} p . V_Q        kind="cost"
    (T_{rho+,r} Q)(s, a) = r(s, a) + gamma * min_{p in P_{s,a}} p . V_Q        kind="reward"

This module evaluates those optima with `scipy.optimize.linprog` (HiGHS), one LP per (s, a), with
variables (beta, p), the mixture equalities, and all 2^K - 1 subset constraints. It deliberately shares
no code with the sorting path (`ramu_ref.risk`, `tabular.bellman`), so the two can check each other;
only the input-validation helpers are common. It is exponential in K and slow: a test oracle and a
benchmark baseline, not a solver.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike
from scipy.optimize import linprog

from ramu_ref import Distortion
from ramu_ref._validate import as_finite_array, check_kind, check_simplex

from .bellman import check_policy, check_q
from .mdp import UncertainMDP

MAX_ENVELOPE_K = 10  # envelope_lp: 2^10 - 1 = 1023 subset constraints
MAX_LP_MODELS = 12  # robust_bellman_lp: 2^12 - 1 = 4095 subset constraints per (s, a)

# HiGHS defaults to 1e-7 feasibility tolerances; tighten them so LP optima agree with the exact
# sorting formula to ~1e-9 and the tests can use 1e-7 relative tolerances.
_HIGHS_OPTIONS = {"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10}


def _subset_indicators(K: int) -> np.ndarray:
    """All 2^K - 1 nonempty subsets of {0..K-1}: a (2^K - 1, K) 0/1 matrix, row i = binary digits of i + 1."""
    codes = np.arange(1, 2**K)[:, None]
    return ((codes >> np.arange(K)) & 1).astype(np.float64)


def _core_constraints(mu: np.ndarray, distortion: Distortion) -> tuple[np.ndarray, np.ndarray]:
    """The subset constraints of U = core(g o mu): rows 1_A . beta <= g(mu(A)).

    Args:
        mu: (K,) base measure on the simplex.
    Returns:
        (A_ub, b_ub) with shapes (2^K - 1, K) and (2^K - 1,).
    """
    masks = _subset_indicators(mu.shape[0])
    # mu is on the simplex only within a tolerance, so mu(A) may exceed 1 by a hair.
    caps = distortion.g(np.clip(masks @ mu, 0.0, 1.0))
    return masks, caps


def _solve(c: np.ndarray, A_ub: np.ndarray, b_ub: np.ndarray, A_eq: np.ndarray, b_eq: np.ndarray,
           n_beta: int, what: str) -> tuple[float, np.ndarray]:
    """min c . x subject to the constraints, beta = x[:n_beta] >= 0 and the remaining x free.

    Returns (optimal value, x); raises RuntimeError when HiGHS does not report an optimum.
    """
    bounds = [(0.0, None)] * n_beta + [(None, None)] * (c.shape[0] - n_beta)
    res = linprog(c, A_ub=A_ub, b_ub=b_ub, A_eq=A_eq, b_eq=b_eq, bounds=bounds, method="highs",
                  options=_HIGHS_OPTIONS)
    if res.status != 0 or res.x is None:
        raise RuntimeError(f"linprog failed for {what}: status {res.status}, {res.message}")
    return float(res.fun), np.asarray(res.x)


def _check_distortion(distortion: Distortion, what: str) -> None:
    if not isinstance(distortion, Distortion):
        raise ValueError(f"distortion must be a Distortion (e.g. wang(0.75)), got {distortion!r}")
    distortion.require_concave(what)


def envelope_lp(
    values: ArrayLike, probs: ArrayLike | None, distortion: Distortion, sense: str = "max"
) -> tuple[float, np.ndarray]:
    """Lemma 2's envelope for one outcome vector, by LP over the 2^K - 1 subset constraints.

        sense="max":  max_{beta in U} beta . z   (= rho_g(Z) for concave g)
        sense="min":  min_{beta in U} beta . z   (= rho+_g(Z))
        U = { beta >= 0 : sum_k beta_k = 1, sum_{k in A} beta_k <= g(mu(A)) for all nonempty A }

    Args:
        values: (K,) outcomes z, K <= 10. probs: (K,) base measure mu; None means uniform.
    Returns:
        (optimum, beta) with beta: (K,) an optimal point of U.
    """
    _check_distortion(distortion, "envelope_lp (Lemma 2)")
    if sense not in ("max", "min"):
        raise ValueError(f"sense must be 'max' or 'min', got {sense!r}")
    z = as_finite_array(values, "values", ndim=1)
    K = z.shape[0]
    if K == 0:
        raise ValueError("values has no outcomes")
    if K > MAX_ENVELOPE_K:
        raise ValueError(f"envelope_lp enumerates 2^K subsets; K = {K} exceeds the limit {MAX_ENVELOPE_K}")
    mu = np.full(K, 1.0 / K) if probs is None else as_finite_array(probs, "probs", ndim=1)
    if mu.shape != (K,):
        raise ValueError(f"probs must have shape (K,) = {(K,)}, got {mu.shape}")
    check_simplex(mu, "probs")
    A_ub, b_ub = _core_constraints(mu, distortion)
    sign = -1.0 if sense == "max" else 1.0  # linprog minimizes
    fun, beta = _solve(sign * z, A_ub, b_ub, np.ones((1, K)), np.ones(1), K, f"envelope_lp(sense={sense!r})")
    return sign * fun, beta


def _mixture_lp(rows: np.ndarray, v: np.ndarray, mu: np.ndarray, distortion: Distortion, maximize: bool,
                what: str) -> float:
    """Corollary 1 at one (s, a): max (or min) p . v over p = sum_k beta_k rows[k], beta in core(g o mu).

    Variables x = (beta (K), p (n)); equalities p - rows^T beta = 0 and sum beta = 1.

    Args:
        rows: (K, n) the models P_k(. | s, a) restricted to their joint support. v: (n,) V_Q there.
        mu: (K,) model weights mu_{s,a}.
    """
    K, n = rows.shape
    core_A, core_b = _core_constraints(mu, distortion)
    A_ub = np.hstack([core_A, np.zeros((core_A.shape[0], n))])
    A_eq = np.zeros((n + 1, K + n))
    A_eq[:n, :K] = -rows.T
    A_eq[:n, K:] = np.eye(n)
    A_eq[n, :K] = 1.0
    b_eq = np.zeros(n + 1)
    b_eq[n] = 1.0
    sign = -1.0 if maximize else 1.0
    c = np.concatenate([np.zeros(K), sign * v])
    fun, _ = _solve(c, A_ub, core_b, A_eq, b_eq, K, what)
    return sign * fun


def _next_values(Q: np.ndarray, policy: np.ndarray | None, kind: str) -> np.ndarray:
    """V_Q(s') = sum_a' pi(a'|s') Q(s', a'): (S,). policy None: max_a' Q (rewards), min_a' Q (costs)."""
    if policy is None:
        return Q.max(axis=1) if kind == "reward" else Q.min(axis=1)
    return (policy * Q).sum(axis=1)


def _check_pairs(pairs: ArrayLike, S: int, A: int) -> np.ndarray:
    """Validate an (M, 2) array of integer (s, a) pairs inside the state and action ranges."""
    arr = np.asarray(pairs)
    if arr.dtype == bool or not (np.issubdtype(arr.dtype, np.integer) or arr.size == 0):
        raise ValueError(f"pairs must be an integer array of (s, a) pairs, got dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"pairs must have shape (M, 2), got {arr.shape}")
    arr = arr.astype(np.int64)
    bad = (arr[:, 0] < 0) | (arr[:, 0] >= S) | (arr[:, 1] < 0) | (arr[:, 1] >= A)
    if np.any(bad):
        i = int(np.argmax(bad))
        raise ValueError(f"pairs[{i}] = {tuple(arr[i])} is outside states [0, {S}) x actions [0, {A})")
    return arr


def _dense_rows(models: list[np.ndarray], s: int, a: int) -> tuple[np.ndarray, np.ndarray]:
    """(support (n,), rows (K, n)) of the dense (S, A, S) models at (s, a), on their joint support."""
    rows = np.stack([Pk[s, a] for Pk in models])
    support = np.flatnonzero(np.any(rows > 0, axis=0))
    return support, rows[:, support]


def _sparse_rows(models: list[sp.csr_array], r: int) -> tuple[np.ndarray, np.ndarray]:
    """(support (n,), rows (K, n)) of row r = s*A + a of the sparse (S*A, S) models on the joint support."""
    slices = [(Pk.indices[Pk.indptr[r] : Pk.indptr[r + 1]], Pk.data[Pk.indptr[r] : Pk.indptr[r + 1]])
              for Pk in models]
    support = np.unique(np.concatenate([idx for idx, _ in slices]))
    rows = np.zeros((len(models), support.shape[0]))
    for k, (idx, data) in enumerate(slices):
        # add.at, not assignment: a non-canonical CSR row may repeat a column.
        np.add.at(rows[k], np.searchsorted(support, idx), data)
    return support, rows


def robust_bellman_lp(
    mdp: UncertainMDP,
    Q: np.ndarray,
    policy: np.ndarray | None,
    distortion: Distortion,
    kind: str,
    pairs: ArrayLike | None = None,
) -> np.ndarray:
    """The RAMU Bellman operator as the robust operator of Corollary 1, one LP per (s, a).

        kind="cost":   c(s, a) + gamma * max_{p in P_{s,a}} p . V_Q
        kind="reward": r(s, a) + gamma * min_{p in P_{s,a}} p . V_Q
        P_{s,a} = { sum_k beta_k P_k(. | s, a) : beta >= 0, sum_k beta_k = 1,
                    sum_{k in A} beta_k <= g(mu_{s,a}(A)) for every nonempty A }

    By Theorem 1 this equals `tabular.bellman.ramu_bellman` for concave g.

    Args:
        mdp: dense or sparse UncertainMDP with K <= 12 models.
        Q: (S, A). policy: (S, A) rows on the simplex, so V_Q(s') = sum_a' pi(a'|s') Q(s', a'); or None
            for the optimal-control operator (V_Q = max_a Q for rewards, min_a Q for costs).
        distortion: a concave distortion g. kind: "cost" or "reward".
        pairs: optional (M, 2) integer (s, a) pairs to evaluate (e.g. a benchmark subsample).
    Returns:
        (S, A), or (M,) when `pairs` is given.
    """
    if not isinstance(mdp, UncertainMDP):
        raise ValueError(f"mdp must be an UncertainMDP, got {type(mdp).__name__}")
    _check_distortion(distortion, "robust_bellman_lp (Corollary 1)")
    check_kind(kind)
    K, S, A = mdp.n_models, mdp.n_states, mdp.n_actions
    if K > MAX_LP_MODELS:
        raise ValueError(
            f"robust_bellman_lp enumerates 2^K subset constraints per (s, a); K = {K} exceeds the limit "
            f"{MAX_LP_MODELS}"
        )
    Q = check_q(mdp, Q)
    pi = None if policy is None else check_policy(mdp, policy)
    sa = np.argwhere(np.ones((S, A), dtype=bool)) if pairs is None else _check_pairs(pairs, S, A)
    V = _next_values(Q, pi, kind)
    signal = mdp.cost if kind == "cost" else mdp.reward
    models = [mdp.model(k) for k in range(K)]
    if mdp.is_sparse:
        models = [sp.csr_array(Pk) for Pk in models]
    out = np.empty(sa.shape[0])
    for i, (s, a) in enumerate(sa):
        support, rows = _sparse_rows(models, s * A + a) if mdp.is_sparse else _dense_rows(models, s, a)
        worst = _mixture_lp(rows, V[support], mdp.mu_sak[s, a], distortion, kind == "cost",
                            f"robust_bellman_lp at (s, a) = ({s}, {a})")
        out[i] = signal[s, a] + mdp.gamma * worst
    return out if pairs is not None else out.reshape(S, A)
