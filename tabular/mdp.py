"""Finite MDPs with model uncertainty (theory.md section 4; paper Definition 3).

K candidate transition models P_k(s' | s, a) and, at every state-action pair, a distribution
mu_{s,a} over those models. Dense models are one (K, S, A, S) array; large models are K scipy.sparse
(S*A, S) matrices (row s*A + a holds P_k(. | s, a)), so a 100,000-state MDP fits in memory.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from ramu_ref._validate import SIMPLEX_ATOL, as_finite_array, check_gamma, check_simplex


def _stack_sparse(P: Sequence[sp.spmatrix], atol: float) -> tuple[sp.csr_array, int, int]:
    """Validate K sparse (S*A, S) models and interleave them into one (S*A*K, S) CSR operator.

    Row (s*A + a)*K + k holds P_k(. | s, a): pair-major, so the product with V comes out as (S, A, K)
    and a sweep streams through the operator once, in order.
    """
    if len(P) == 0:
        raise ValueError("P must hold at least one model")
    S = P[0].shape[1]
    rows = P[0].shape[0]
    blocks = []
    for k, Pk in enumerate(P):
        if not sp.issparse(Pk):
            raise ValueError(
                f"P[{k}] must be a scipy.sparse matrix when P is a list, got {type(Pk).__name__}"
            )
        if Pk.shape != (rows, S):
            raise ValueError(f"P[{k}] has shape {Pk.shape}; every model must be (S*A, S) = {(rows, S)}")
        Pk = sp.csr_array(Pk, dtype=np.float64)
        if not np.all(np.isfinite(Pk.data)):
            raise ValueError(f"P[{k}] contains NaN or infinite entries")
        if Pk.data.size and Pk.data.min() < 0:
            raise ValueError(f"P[{k}] has negative transition probabilities")
        sums = np.asarray(Pk.sum(axis=1)).ravel()
        if np.any(np.abs(sums - 1.0) > atol):
            bad = int(np.argmax(np.abs(sums - 1.0)))
            raise ValueError(f"P[{k}] row {bad} (s={bad}) sums to {sums[bad]:.12g}, not 1")
        blocks.append(Pk)
    if rows % S:
        raise ValueError(f"sparse models must have S*A rows; {rows} rows is not a multiple of S = {S}")
    K = len(blocks)
    pair_major = np.arange(rows * K).reshape(rows, K) % K * rows + np.arange(rows)[:, None]
    stacked = sp.csr_array(sp.vstack(blocks, format="csr")[pair_major.ravel()])
    stacked.sort_indices()
    return stacked, S, rows // S


@dataclass(frozen=True)
class UncertainMDP:
    """A finite MDP whose transition model at (s, a) is P_k with probability mu_{s,a}(k).

    Attributes:
        P: (K, S, A, S) dense models, or a sequence of K scipy.sparse (S*A, S) matrices.
        mu: (S, A, K) model weights per state-action pair, or (K,) shared by all pairs.
        reward: (S, A).  cost: (S, A).  gamma: discount in [0, 1).  d0: (S,) initial distribution.
        atol: tolerance for the simplex checks.
    """

    P: np.ndarray | Sequence[sp.spmatrix]
    mu: np.ndarray
    reward: np.ndarray
    cost: np.ndarray
    gamma: float
    d0: np.ndarray
    atol: float = SIMPLEX_ATOL
    # Derived on construction: the operator whose product with V gives every P_k V at once;
    # dense (K*S*A, S) (a view of P), sparse (S*A*K, S) pair-major.
    stacked: np.ndarray | sp.csr_array = field(init=False, repr=False, compare=False)
    mu_sak: np.ndarray = field(init=False, repr=False, compare=False)
    # Per-distortion subset tables for the fused sweep kernel (tabular.bellman.risk_table).
    _risk_tables: dict = field(init=False, repr=False, compare=False, default_factory=dict)

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "gamma", check_gamma(self.gamma))
        if isinstance(self.P, np.ndarray) or not isinstance(self.P, Sequence):
            P = as_finite_array(self.P, "P", ndim=4)
            K, S, A, S2 = P.shape
            if S2 != S:
                raise ValueError(
                    f"P must be (K, S, A, S); got shape {P.shape} (next-state axis {S2} != S {S})"
                )
            check_simplex(P, "P (rows P[k, s, a, :])", atol=self.atol)
            set_(self, "P", P)
            stacked = P.reshape(K * S * A, S)
        else:
            stacked, S, A = _stack_sparse(self.P, self.atol)
            K = len(self.P)
        set_(self, "stacked", stacked)
        mu = as_finite_array(self.mu, "mu")
        if mu.shape == (K,):
            check_simplex(mu, "mu", atol=self.atol)
            mu_sak = np.broadcast_to(mu, (S, A, K))
        elif mu.shape == (S, A, K):
            check_simplex(mu, "mu (rows mu[s, a, :])", atol=self.atol)
            mu_sak = mu
        else:
            raise ValueError(f"mu must have shape (S, A, K) = {(S, A, K)} or (K,) = {(K,)}, got {mu.shape}")
        set_(self, "mu", mu)
        set_(self, "mu_sak", mu_sak)
        for name in ("reward", "cost"):
            arr = as_finite_array(getattr(self, name), name)
            if arr.shape != (S, A):
                raise ValueError(f"{name} must have shape (S, A) = {(S, A)}, got {arr.shape}")
            set_(self, name, arr)
        d0 = as_finite_array(self.d0, "d0")
        if d0.shape != (S,):
            raise ValueError(f"d0 must have shape (S,) = {(S,)}, got {d0.shape}")
        check_simplex(d0, "d0", atol=self.atol)
        set_(self, "d0", d0)

    @property
    def n_models(self) -> int:
        return self.mu_sak.shape[2]

    @property
    def n_states(self) -> int:
        return self.mu_sak.shape[0]

    @property
    def n_actions(self) -> int:
        return self.mu_sak.shape[1]

    @property
    def is_sparse(self) -> bool:
        return sp.issparse(self.stacked)

    def model(self, k: int) -> np.ndarray | sp.csr_array:
        """Model k as (S, A, S) dense or (S*A, S) sparse."""
        if self.is_sparse:
            return sp.csr_array(self.stacked[k :: self.n_models])
        return self.P[k]

    def signal(self, kind: str) -> np.ndarray:
        """The per-step signal of `kind`: cost c (S, A) or reward r (S, A)."""
        return self.cost if kind == "cost" else self.reward


def model_expectations(mdp: UncertainMDP, V: np.ndarray) -> np.ndarray:
    """X[s, a, k] = (P_k V)(s, a) = sum_s' P_k(s' | s, a) V(s') for every model: (S, A, K).

    The whole data movement of a Bellman sweep: one dense GEMV or one sparse product over all K models.
    """
    K, S, A = mdp.n_models, mdp.n_states, mdp.n_actions
    X = mdp.stacked @ V
    return X.reshape(S, A, K) if mdp.is_sparse else np.moveaxis(X.reshape(K, S, A), 0, -1)
