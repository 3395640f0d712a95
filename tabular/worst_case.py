"""The worst-case mixture model attained at a RAMU fixed point (paper Theorem 1, Corollary 1).

At the fixed point Q of T_{rho,c} (or T_{rho+,r}) under pi, the greedy envelope weights
beta*_{s,a} = argmax_{beta in U_{s,a}} sum_k beta_k (P_k V_Q)(s, a)   (argmin for rewards)
define one transition model p*(. | s, a) = sum_k beta*_{s,a,k} P_k(. | s, a). Ordinary evaluation of
pi in p* reproduces J_{rho,c}(pi) exactly, and no other choice of beta in U does worse (better, for rewards).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ramu_ref import Distortion, envelope_maximizer

from .bellman import _check_args, check_policy, check_q, evaluate, policy_values
from .mdp import UncertainMDP, model_expectations


@dataclass(frozen=True)
class WorstCase:
    """beta: (S, A, K) envelope weights; P: (S, A, S) dense or (S*A, S) sparse mixture model p*; Q: (S, A)."""

    beta: np.ndarray
    P: np.ndarray | sp.csr_array
    Q: np.ndarray


def mixture_model(mdp: UncertainMDP, beta: np.ndarray) -> np.ndarray | sp.csr_array:
    """p(. | s, a) = sum_k beta[s, a, k] P_k(. | s, a): (S, A, S) dense, or (S*A, S) sparse."""
    S, A, K = mdp.n_states, mdp.n_actions, mdp.n_models
    beta = np.asarray(beta, dtype=np.float64)
    if beta.shape != (S, A, K):
        raise ValueError(f"beta must have shape (S, A, K) = {(S, A, K)}, got {beta.shape}")
    if mdp.is_sparse:
        return sum(sp.diags_array(beta[:, :, k].ravel()) @ mdp.model(k) for k in range(K)).tocsr()
    return np.einsum("sak,ksat->sat", beta, mdp.P)


def worst_case_model(
    mdp: UncertainMDP,
    policy: np.ndarray,
    distortion: Distortion,
    kind: str,
    Q: np.ndarray | None = None,
    tol: float = 1e-10,
) -> WorstCase:
    """The mixture model p* attained at the RAMU fixed point of `policy` (evaluated here unless Q is given)."""
    _check_args(mdp, distortion, kind)
    distortion.require_concave("worst_case_model (Theorem 1)")
    pi = check_policy(mdp, policy)
    Q = evaluate(mdp, pi, distortion, kind, tol=tol).Q if Q is None else check_q(mdp, Q)
    X = model_expectations(mdp, policy_values(Q, pi))  # (S, A, K)
    beta = envelope_maximizer(X, mdp.mu_sak, distortion, kind)
    return WorstCase(beta, mixture_model(mdp, beta), Q)
