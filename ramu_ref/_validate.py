"""Input checks shared by every public function: each raises ValueError naming the argument."""

from __future__ import annotations

import numpy as np

SIMPLEX_ATOL = 1e-8


def as_finite_array(x: object, name: str, ndim: int | None = None) -> np.ndarray:
    """Return `x` as a float64 array, refusing NaN/inf and (optionally) the wrong rank."""
    arr = np.asarray(x, dtype=np.float64)
    if ndim is not None and arr.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dimension(s), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or infinite entries")
    return arr


def check_simplex(p: np.ndarray, name: str, axis: int = -1, atol: float = SIMPLEX_ATOL) -> None:
    """Refuse negative entries and rows along `axis` that do not sum to one within `atol`."""
    if p.size and p.min() < 0:
        raise ValueError(f"{name} has negative entries (min {p.min():.3g}); probabilities must be >= 0")
    rows = np.moveaxis(p, axis, -1)
    sums = rows @ np.ones(rows.shape[-1])  # a matvec: numpy's sum over a short last axis is ~7x slower
    bad = np.abs(sums - 1.0) > atol
    if np.any(bad):
        worst = sums.flat[np.argmax(np.abs(sums - 1.0))]
        raise ValueError(
            f"{name} must sum to one along axis {axis}: {int(bad.sum())} row(s) do not (worst sum {worst:.12g})"
        )


def check_gamma(gamma: float) -> float:
    gamma = float(gamma)
    if not (0.0 <= gamma < 1.0):
        raise ValueError(f"gamma must lie in [0, 1), got {gamma}")
    return gamma


def check_kind(kind: str) -> str:
    if kind not in ("cost", "reward"):
        raise ValueError(f"kind must be 'cost' (rho, upper tail) or 'reward' (rho+), got {kind!r}")
    return kind
