"""Distortion risk measures of discrete random variables and their dual representation.

Equations (theory.md sections 1 and 3; paper Appendix A, Lemma 2):

    rho_g(Z)  = sum_i z_i (g(S_i) - g(S_{i+1})),  z sorted ascending, S_i = p_i + ... + p_n   (cost)
    rho+_g(Z) = -rho_g(-Z)                                                                 (reward)

For concave g the weights g(S_i) - g(S_{i+1}) form the greedy maximizer beta* of Lemma 2,
rho_g(Z) = max_{beta in core(g o mu)} E_beta[Z]. `risk` and `envelope_maximizer` share that one
weight computation, `_tail_weights`; the LP in the tests checks both independently.
"""

from __future__ import annotations

from itertools import product

import numpy as np
from numpy.typing import ArrayLike

from ._validate import SIMPLEX_ATOL, as_finite_array, check_kind, check_simplex
from .distortions import Distortion

_MAX_ENVELOPE_K = 20


def _broadcast_last(values: ArrayLike, probs: ArrayLike | None, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """Validate (values, probs), move `axis` last and broadcast probs to values' shape."""
    z = as_finite_array(values, "values")
    if z.ndim == 0:
        raise ValueError("values must have at least one dimension (the outcomes)")
    try:
        z = np.moveaxis(z, axis, -1)
    except np.exceptions.AxisError:
        raise ValueError(f"axis {axis} is out of range for values of shape {z.shape}") from None
    n = z.shape[-1]
    if n == 0:
        raise ValueError("values has no outcomes along axis")
    if probs is None:
        return z, np.full(z.shape, 1.0 / n)
    p = as_finite_array(probs, "probs")
    if p.ndim == 0:
        raise ValueError("probs must have at least one dimension")
    p = np.moveaxis(p, axis, -1) if p.ndim == np.ndim(values) else p
    if p.shape[-1] != n:
        raise ValueError(f"probs has {p.shape[-1]} outcomes but values has {n} along axis {axis}")
    check_simplex(p, "probs")
    try:
        p = np.broadcast_to(p, z.shape)
    except ValueError:
        raise ValueError(
            f"probs shape {np.shape(probs)} does not broadcast to values shape {np.shape(values)}"
        ) from None
    return z, p


def _tail_weights(z: np.ndarray, p: np.ndarray, g: Distortion) -> tuple[np.ndarray, np.ndarray]:
    """Sort order and distorted weights along the last axis.

    Returns (order, w): z[..., order] is ascending and w[..., i] = g(S_i) - g(S_{i+1}) with S_i the
    probability of the i-th smallest outcome and everything above it. Shapes (..., n) both.
    """
    order = np.argsort(z, axis=-1, kind="stable")
    p_sorted = np.take_along_axis(p, order, axis=-1)
    # Tail masses S_i = sum_{j >= i} p_j, computed from the top so S_n is exact.
    tail = np.cumsum(p_sorted[..., ::-1], axis=-1)[..., ::-1]
    g_tail = g._g_unchecked(tail)
    w = g_tail.copy()
    w[..., :-1] -= g_tail[..., 1:]
    return order, w


def _rho_last(z: np.ndarray, p: np.ndarray, g: Distortion) -> np.ndarray:
    """rho_g along the last axis of already-validated arrays (the unchecked hot path)."""
    order, w = _tail_weights(z, p, g)
    return np.einsum("...i,...i->...", np.take_along_axis(z, order, axis=-1), w)


def risk(
    values: ArrayLike, probs: ArrayLike | None = None, distortion: Distortion | None = None, axis: int = -1
) -> np.ndarray:
    """Distortion risk measure rho_g of a cost (upper tail is risky), batched over the other axes.

    Args:
        values: (..., n, ...) outcomes z along `axis`.
        probs: their probabilities, same shape as `values` or broadcastable once `axis` is last;
            None means equally likely outcomes.
        distortion: the distortion g (need not be concave).
        axis: the outcome axis.
    Returns:
        rho_g(Z), shape of `values` without `axis`.
    """
    if isinstance(probs, Distortion):  # risk(z, g): g taken for the probabilities
        raise ValueError("risk(values, probs, distortion): the second argument is the outcomes' probabilities, "
                         f"got the distortion {probs.label}; write risk(values, distortion=g) for equally likely "
                         "outcomes, or risk(values, probs, g)")  # fmt: skip
    if not isinstance(distortion, Distortion):
        raise ValueError(f"distortion must be a Distortion (e.g. wang(0.75)), got {distortion!r}")
    z, p = _broadcast_last(values, probs, axis)
    return _rho_last(z, p, distortion)


def risk_plus(
    values: ArrayLike, probs: ArrayLike | None = None, distortion: Distortion | None = None, axis: int = -1
) -> np.ndarray:
    """Risk measure of a reward, rho+_g(Z) = -rho_g(-Z): it weights low rewards more."""
    return -risk(-np.asarray(values, dtype=np.float64), probs, distortion, axis)


def envelope_maximizer(
    values: ArrayLike, probs: ArrayLike | None, distortion: Distortion, kind: str = "cost"
) -> np.ndarray:
    """The beta in core(g o mu) attaining Lemma 2's envelope, along the last axis.

    kind="cost": argmax_beta E_beta[Z] (= rho_g(Z)); kind="reward": argmin_beta E_beta[Z] (= rho+_g(Z)).
    Greedy: outcomes in decreasing order of z (increasing for "reward") take
    beta = g(mu(top i)) - g(mu(top i-1)).

    Args:
        values: (..., K) outcomes. probs: (..., K) or (K,) base measure mu; None means uniform.
    Returns:
        beta: (..., K), on the simplex, same order as `values`.
    """
    if not isinstance(distortion, Distortion):
        raise ValueError(f"distortion must be a Distortion, got {distortion!r}")
    distortion.require_concave("envelope_maximizer (Lemma 2)")
    sign = 1.0 if check_kind(kind) == "cost" else -1.0
    z, p = _broadcast_last(values, probs, -1)
    order, w = _tail_weights(sign * z, p, distortion)
    beta = np.empty_like(w)
    np.put_along_axis(beta, order, w, axis=-1)
    return beta


def _subset_masks(k: int) -> np.ndarray:
    """All 2^k - 2 nonempty proper subsets of {0..k-1} as a (2^k - 2, k) 0/1 matrix."""
    masks = np.array(list(product((0.0, 1.0), repeat=k)))
    return masks[1:-1]


def in_envelope(
    beta: ArrayLike, probs: ArrayLike | None, distortion: Distortion, atol: float = 1e-9
) -> np.ndarray:
    """Whether beta lies in U = core(g o mu) = {beta in simplex : beta(A) <= g(mu(A)) for all A}.

    Enumerates the 2^K subset constraints (K <= 20). Batched over leading axes.

    Args:
        beta: (..., K) candidate. probs: (..., K) or (K,) base measure mu; None means uniform.
    Returns:
        bool array of shape (...).
    """
    if not isinstance(distortion, Distortion):
        raise ValueError(f"distortion must be a Distortion, got {distortion!r}")
    distortion.require_concave("in_envelope (Lemma 2)")
    if not (np.isfinite(atol) and atol >= 0):
        raise ValueError(f"atol must be a finite number >= 0, got {atol}")
    b, p = _broadcast_last(beta, probs, -1)
    k = b.shape[-1]
    if k > _MAX_ENVELOPE_K:
        raise ValueError(f"in_envelope enumerates 2^K subsets; K = {k} exceeds the limit {_MAX_ENVELOPE_K}")
    on_simplex = np.all(b >= -atol, axis=-1) & (np.abs(b.sum(axis=-1) - 1.0) <= max(atol, SIMPLEX_ATOL))
    if k == 1:
        return on_simplex
    masks = _subset_masks(k)
    caps = distortion._g_unchecked(p @ masks.T)
    return on_simplex & np.all(b @ masks.T <= caps + atol, axis=-1)
