"""Ordinary (single-model) policy evaluation by a direct linear solve: the independent check.

Q = x + gamma * P Pi Q, i.e. (I - gamma * M) Q = x with M[(s,a), (s',a')] = p(s' | s, a) pi(a' | s').
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ramu_ref._validate import as_finite_array, check_gamma


def evaluate_exact(
    P: np.ndarray | sp.spmatrix, signal: np.ndarray, policy: np.ndarray, gamma: float
) -> np.ndarray:
    """Q^pi of one model by a sparse direct solve.

    Args:
        P: (S, A, S) dense or (S*A, S) sparse model. signal: (S, A) reward or cost. policy: (S, A).
    Returns:
        Q: (S, A).
    """
    gamma = check_gamma(gamma)
    x = as_finite_array(signal, "signal", ndim=2)
    S, A = x.shape
    pi = as_finite_array(policy, "policy")
    if pi.shape != (S, A):
        raise ValueError(f"policy must have shape {(S, A)}, got {pi.shape}")
    P_flat = (
        sp.csr_array(P) if sp.issparse(P) else sp.csr_array(np.asarray(P, dtype=np.float64).reshape(S * A, S))
    )
    if P_flat.shape != (S * A, S):
        raise ValueError(f"P must be (S, A, S) or (S*A, S) with S={S}, A={A}; got {P_flat.shape}")
    # Pi: (S, S*A) maps Q to V = sum_a pi(a|s) Q(s, a).
    Pi = sp.csr_array((pi.ravel(), (np.repeat(np.arange(S), A), np.arange(S * A))), shape=(S, S * A))
    M = sp.eye_array(S * A, format="csc") - gamma * (P_flat @ Pi).tocsc()
    return np.asarray(spla.spsolve(M, x.ravel())).reshape(S, A)


def start_value_exact(
    P: np.ndarray | sp.spmatrix, signal: np.ndarray, policy: np.ndarray, gamma: float, d0: np.ndarray
) -> float:
    """J = d0 . V^pi in a single model, by `evaluate_exact`."""
    Q = evaluate_exact(P, signal, policy, gamma)
    return float(np.asarray(d0) @ np.einsum("sa,sa->s", policy, Q))
