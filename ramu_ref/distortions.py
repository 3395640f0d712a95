"""Distortion functions g: [0, 1] -> [0, 1] (theory.md section 1; paper Appendix A).

A distortion is nondecreasing with g(0) = 0 and g(1) = 1. Its distortion risk measure is coherent
exactly when g is concave; functions that rely on coherence (the dual representation, Lemma 2, and
the robust-MDP equivalence, Theorem 1) check `is_concave` and refuse otherwise.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.special import ndtr, ndtri

# Tail masses come from cumulative sums, so they can leave [0, 1] by a few ulps.
_ROUNDOFF = 1e-12
_CHECK_GRID = np.linspace(0.0, 1.0, 2001)


@dataclass(frozen=True)
class Distortion:
    """An immutable distortion function.

    Attributes:
        name: short identifier, e.g. "wang".
        params: the parameters as (name, value) pairs, e.g. (("eta", 0.75),).
        fn: the vectorized map u -> g(u) on [0, 1].
        is_concave: whether g is concave (then the risk measure is coherent).
    """

    name: str
    params: tuple[tuple[str, float], ...]
    fn: Callable[[np.ndarray], np.ndarray] = field(repr=False, compare=False)
    is_concave: bool
    # Built-ins are equal when name and parameters are; a user-supplied g is equal only to itself.
    identity: object = field(default=None, repr=False)

    def g(self, u: np.ndarray | float) -> np.ndarray:
        """Evaluate g elementwise; u must lie in [0, 1]."""
        u = np.asarray(u, dtype=np.float64)
        if np.any(np.isnan(u)):
            raise ValueError("u contains NaN")
        if np.any(u < -_ROUNDOFF) or np.any(u > 1.0 + _ROUNDOFF):
            raise ValueError(f"u must lie in [0, 1], got values in [{u.min():.6g}, {u.max():.6g}]")
        return self._g_unchecked(u)

    def _g_unchecked(self, u: np.ndarray) -> np.ndarray:
        # Only float round-off is absorbed here: callers have already validated u.
        return np.asarray(self.fn(np.clip(u, 0.0, 1.0)), dtype=np.float64)

    @property
    def label(self) -> str:
        """Human-readable form, e.g. 'wang(eta=0.75)'."""
        inner = ", ".join(f"{k}={v:g}" for k, v in self.params)
        return f"{self.name}({inner})" if inner else self.name

    def require_concave(self, what: str) -> None:
        """Raise a ValueError explaining that `what` needs a coherent (concave) distortion."""
        if not self.is_concave:
            raise ValueError(
                f"{what} requires a concave distortion (a coherent risk measure); {self.label} is not concave"
            )


def _check_param(name: str, value: float, ok: bool, rule: str) -> float:
    value = float(value)
    if not np.isfinite(value) or not ok:
        raise ValueError(f"{name} must satisfy {rule}, got {value}")
    return value


def expectation() -> Distortion:
    """g(u) = u: the risk-neutral expectation."""
    return Distortion("expectation", (), lambda u: u, True)


def cvar(alpha: float) -> Distortion:
    """CVaR_alpha of costs (mean of the worst alpha fraction): g(u) = min(u / alpha, 1), alpha in (0, 1]."""
    alpha = _check_param("alpha", alpha, 0.0 < float(alpha) <= 1.0, "0 < alpha <= 1")
    return Distortion("cvar", (("alpha", alpha),), lambda u: np.minimum(u / alpha, 1.0), True)


def wang(eta: float) -> Distortion:
    """Wang transform g(u) = Phi(Phi^{-1}(u) + eta), eta >= 0 (the paper uses 0.75)."""
    eta = _check_param("eta", eta, float(eta) >= 0.0, "eta >= 0")
    return Distortion("wang", (("eta", eta),), lambda u: ndtr(ndtri(u) + eta), True)


def dual_power(k: float) -> Distortion:
    """Dual power g(u) = 1 - (1 - u)^k, k >= 1."""
    k = _check_param("k", k, float(k) >= 1.0, "k >= 1")
    return Distortion("dual_power", (("k", k),), lambda u: 1.0 - (1.0 - u) ** k, True)


def proportional_hazard(r: float) -> Distortion:
    """Proportional hazard g(u) = u^r, r in (0, 1]."""
    r = _check_param("r", r, 0.0 < float(r) <= 1.0, "0 < r <= 1")
    return Distortion("proportional_hazard", (("r", r),), lambda u: u**r, True)


def distortion(g: Callable[[np.ndarray], np.ndarray], name: str, atol: float = 1e-9) -> Distortion:
    """Wrap a user-supplied vectorized g after checking it is a distortion.

    g must map [0, 1] into [0, 1], be nondecreasing, and satisfy g(0) = 0, g(1) = 1 (checked on a
    2001-point grid). Concavity is detected numerically: successive slopes on the grid must be
    nonincreasing within `atol`.
    """
    if not callable(g):
        raise ValueError(f"g must be callable, got {type(g).__name__}")
    if not isinstance(name, str) or not name:
        raise ValueError("name must be a non-empty string")
    try:
        vals = np.asarray(g(_CHECK_GRID.copy()), dtype=np.float64)
    except (ValueError, TypeError) as e:  # e.g. "truth value of an array ... is ambiguous" from an `if`
        raise ValueError(
            f"g must be vectorized: it is called once on a numpy array of u values and raised "
            f"{type(e).__name__}: {e} (write it with numpy operations, e.g. np.where instead of if)"
        ) from None
    if vals.shape != _CHECK_GRID.shape:
        raise ValueError(f"g must be vectorized (array in, same-shape array out); got shape {vals.shape}")
    if not np.all(np.isfinite(vals)):
        raise ValueError("g returned NaN or infinite values on [0, 1]")
    if abs(vals[0]) > atol or abs(vals[-1] - 1.0) > atol:
        raise ValueError(
            f"g must satisfy g(0) = 0 and g(1) = 1, got g(0) = {vals[0]:.6g}, g(1) = {vals[-1]:.6g}"
        )
    if np.any(vals < -atol) or np.any(vals > 1.0 + atol):
        raise ValueError("g must map [0, 1] into [0, 1]")
    if np.any(np.diff(vals) < -atol):
        raise ValueError("g must be nondecreasing on [0, 1]")
    slopes = np.diff(vals) / np.diff(_CHECK_GRID)
    concave = bool(np.all(np.diff(slopes) <= atol / (_CHECK_GRID[1] - _CHECK_GRID[0]) + 1e-9))
    return Distortion(name, (), g, concave, identity=g)


_CONSTRUCTORS: dict[str, Callable[..., Distortion]] = {
    "expectation": expectation,
    "cvar": cvar,
    "wang": wang,
    "dual_power": dual_power,
    "proportional_hazard": proportional_hazard,
}


def parse_distortion(spec: str) -> Distortion:
    """Build a distortion from a command-line string: 'expectation', 'wang:0.75', 'cvar:0.5', ..."""
    if not isinstance(spec, str):
        raise ValueError(f"distortion spec must be a string like 'wang:0.75', got {spec!r}")
    name, _, arg = spec.partition(":")
    name = name.strip().lower().replace("-", "_")
    if name not in _CONSTRUCTORS:
        raise ValueError(f"unknown distortion {name!r} in {spec!r}; choose from {sorted(_CONSTRUCTORS)}")
    if name == "expectation":
        if arg:
            raise ValueError(f"'expectation' takes no parameter, got {spec!r}")
        return expectation()
    if not arg:
        raise ValueError(f"distortion {name!r} needs a parameter, e.g. '{name}:0.75'")
    try:
        value = float(arg)
    except ValueError:
        raise ValueError(f"distortion parameter in {spec!r} is not a number") from None
    return _CONSTRUCTORS[name](value)
