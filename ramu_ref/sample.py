"""Sample estimator of distortion risk measures (theory.md section 1), for numpy and torch alike.

With n equally likely samples sorted ascending, rho_g = sum_i w_i z_(i) with
w_i = g((n - i + 1)/n) - g((n - i)/n). The weights depend only on (g, n): compute them once with
`sample_weights` (numpy), then `sample_risk` applies them to any array-API array (numpy, torch on
CPU or CUDA) without leaving the array's device, so the deep learner reuses this exact code.
"""

from __future__ import annotations

from typing import Any, TypeVar

import numpy as np
from array_api_compat import array_namespace, device, is_array_api_obj, is_numpy_array

from .distortions import Distortion

# Any array-API array: numpy.ndarray, torch.Tensor, ... (lists are read as numpy).
Array = TypeVar("Array")


def sample_weights(distortion: Distortion, n: int) -> np.ndarray:
    """Weights w: (n,) with rho_g = sum_i w_i z_(i) for ascending samples z_(1) <= ... <= z_(n).

    Nonnegative, summing to one, nondecreasing in i when g is concave.
    """
    if not isinstance(distortion, Distortion):
        raise ValueError(f"distortion must be a Distortion, got {distortion!r}")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    levels = distortion._g_unchecked(np.arange(n, -1, -1, dtype=np.float64) / n)  # g(n/n) ... g(0/n)
    return levels[:-1] - levels[1:]


def sample_risk(samples: Array, weights: Any, axis: int = -1) -> Array:
    """rho_g from n equally likely samples along `axis`: sort ascending, then dot with `weights`.

    Args:
        samples: (..., n, ...) numpy array or torch tensor (any array-API array).
        weights: (n,) from `sample_weights`, numpy or already in the samples' namespace/device; or
            the Distortion itself (its weights for the n samples: convenient, but computed per call).
        axis: the sample axis.
    Returns:
        same namespace as `samples`, shape without `axis`.
    """
    samples, w, axis = _checked(samples, weights, axis)
    xp, n, ndim = array_namespace(samples), samples.shape[axis], len(samples.shape)
    # The weights broadcast along `axis` (no transpose of the sorted samples: cheaper, and
    # torch.func.vmap has no batching rule for moveaxis).
    w = xp.reshape(w, tuple(n if i == axis else 1 for i in range(ndim)))
    return xp.sum(xp.sort(samples, axis=axis) * w, axis=axis)


def sample_risk_plus(samples: Array, weights: Any, axis: int = -1) -> Array:
    """rho+_g from samples of a reward: -sample_risk(-samples)."""
    return -sample_risk(-samples, weights, axis)


def _checked(samples: Array, weights: Any, axis: int) -> tuple[Array, Any, int]:
    """(samples as an array-API array, the weights in its namespace and device, axis >= 0), validated."""
    if not is_array_api_obj(samples):
        samples = np.asarray(samples, dtype=np.float64)  # lists and scalars: treat as numpy
    xp = array_namespace(samples)
    if is_numpy_array(samples) and not np.all(np.isfinite(samples)):
        # Checked for numpy only: on torch it would force a host-device sync on every update.
        raise ValueError("samples contains NaN or infinite entries")
    ndim = len(samples.shape)
    if not -ndim <= axis < ndim:
        raise ValueError(f"axis {axis} is out of range for samples of shape {tuple(samples.shape)}")
    n = samples.shape[axis]
    if isinstance(weights, Distortion):  # a distortion stands for its weights at this n
        weights = sample_weights(weights, n)
    if tuple(getattr(weights, "shape", np.shape(weights))) != (n,):
        raise ValueError(
            f"weights must have shape ({n},) to match samples along axis {axis}, "
            f"got {tuple(getattr(weights, 'shape', np.shape(weights)))}"
        )
    return samples, xp.asarray(weights, dtype=samples.dtype, device=device(samples)), axis % ndim


def sample_risk_unsorted_2023(samples: Array, weights: Any, axis: int = -1) -> Array:
    """The authors' first published pairing of the weights with the samples (their code before
    2024-03-23), for a cost: sum_j z_j p[o_j] with p = w reversed (p_k = w_{n-1-k}, the weight of the
    k-th largest sample) and o = argsort(-z) along `axis`. The sorted estimator is sum_j z_j p[r_j]
    with r_j the rank of z_j from the largest (r = argsort(o)).

    The authors' cost critic holds negated costs v = -z, and their code weighted v_j by p[argsort(v)_j]:
    this is that, negated back. o is the order (o_j: the position of the j-th largest sample), not
    the ranks. The two agree where the order is an involution (o = r): sorted samples, any n <= 2,
    and any samples whose sorting permutation only swaps pairs. Elsewhere the result depends on the
    order in which the samples happen to be drawn, so it is no function of their empirical
    distribution: not law invariant, and not monotone (tests/test_risk_measures.py holds
    counterexamples to both). It is translation equivariant and positively homogeneous (the weights
    are a permutation of w, summing to one) as long as the shift or scaling makes no ties by
    rounding, which can reorder the pairing. Ties follow the stable argsort.

    Args:
        samples: (..., n, ...) numpy array or torch tensor; weights: (n,) from `sample_weights`.
    Returns:
        same namespace as `samples`, shape without `axis`.
    """
    samples, w, axis = _checked(samples, weights, axis)
    xp = array_namespace(samples)
    order = xp.argsort(-samples, axis=axis, stable=True)
    return xp.sum(samples * xp.flip(w)[order], axis=axis)


def sample_risk_plus_unsorted_2023(samples: Array, weights: Any, axis: int = -1) -> Array:
    """The 2023 pairing for a reward: -sample_risk_unsorted_2023(-samples) = sum_j z_j p[argsort(z)_j],
    exactly what the authors' code computed for rewards with its default (and the paper's) reward
    attitude "robust", which leaves the values unnegated. (Their "optimistic" attitude negated the
    reward values; the paper's runs did not use it.)"""
    return -sample_risk_unsorted_2023(-samples, weights, axis)
