"""Shared hypothesis strategies: distortions, outcome vectors with probabilities, small uncertain MDPs."""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st

import ramu_ref as rr
from tabular.mdp import UncertainMDP

concave_distortions = st.one_of(
    st.just(rr.expectation()),
    st.floats(0.05, 1.0).map(rr.cvar),
    st.floats(0.0, 3.0).map(rr.wang),
    st.floats(1.0, 6.0).map(rr.dual_power),
    st.floats(0.1, 1.0).map(rr.proportional_hazard),
)

# Risk-seeking (convex) and S-shaped distortions: distortion risk measures that are not coherent.
nonconcave_distortions = st.sampled_from(
    [
        rr.distortion(lambda u: u**2, "square"),
        rr.distortion(lambda u: 3 * u**2 - 2 * u**3, "smoothstep"),
        rr.distortion(lambda u: np.minimum(np.maximum(u - 0.3, 0.0) / 0.4, 1.0), "ramp"),
    ]
)

all_distortions = st.one_of(concave_distortions, nonconcave_distortions)

values_elements = st.floats(-10.0, 10.0, allow_nan=False, allow_infinity=False)


@st.composite
def outcomes(draw, min_n: int = 1, max_n: int = 8, allow_zero_probs: bool = True):
    """(z, p): outcome values (n,) with probabilities (n,) on the simplex, with ties and zero atoms."""
    n = draw(st.integers(min_n, max_n))
    pool = draw(st.lists(values_elements, min_size=1, max_size=n))
    z = np.array(
        [draw(st.sampled_from(pool)) if draw(st.booleans()) else draw(values_elements) for _ in range(n)]
    )
    lo = 0.0 if allow_zero_probs else 0.05
    raw = np.array([draw(st.floats(lo, 1.0)) for _ in range(n)])
    if raw.sum() <= 0:
        raw[draw(st.integers(0, n - 1))] = 1.0
    return z, raw / raw.sum()


@st.composite
def random_mdps(
    draw,
    max_k: int = 5,
    max_s: int = 6,
    max_a: int = 3,
    shared_mu: bool | None = None,
    max_gamma: float = 0.98,
):
    """A random dense UncertainMDP with some sparse rows, and a random stochastic policy."""
    seed = draw(st.integers(0, 2**32 - 1))
    K, S, A = draw(st.integers(1, max_k)), draw(st.integers(2, max_s)), draw(st.integers(1, max_a))
    gamma = draw(st.floats(0.0, max_gamma))
    shared = draw(st.booleans()) if shared_mu is None else shared_mu
    rng = np.random.default_rng(seed)
    P = rng.dirichlet(np.full(S, 0.5), size=(K, S, A))
    # Make some rows sparse so zero-probability successors are exercised.
    mask = rng.random((K, S, A, S)) < 0.3
    mask[..., 0] = False
    P = np.where(mask, 0.0, P)
    P /= P.sum(axis=-1, keepdims=True)
    mu = rng.dirichlet(np.ones(K)) if shared else rng.dirichlet(np.ones(K), size=(S, A))
    mdp = UncertainMDP(P, mu, rng.normal(size=(S, A)), rng.random((S, A)), gamma, rng.dirichlet(np.ones(S)))
    policy = rng.dirichlet(np.ones(A), size=S)
    return mdp, policy, rng
