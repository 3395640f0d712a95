"""Every kind of bad input raises a ValueError that names the argument and what was wrong."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

import ramu_ref as rr
from tabular.bellman import evaluate, ramu_bellman, solve, value
from tabular.crpo import tabular_crpo
from tabular.mdp import UncertainMDP
from tabular.worst_case import worst_case_model

SQUARE = rr.distortion(lambda u: u**2, "square")


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: rr.cvar(0.0), "alpha"),
        (lambda: rr.cvar(1.5), "alpha"),
        (lambda: rr.cvar(float("nan")), "alpha"),
        (lambda: rr.wang(-0.1), "eta"),
        (lambda: rr.wang(float("inf")), "eta"),
        (lambda: rr.dual_power(0.5), "k"),
        (lambda: rr.proportional_hazard(0.0), "r"),
        (lambda: rr.proportional_hazard(1.2), "r"),
        (lambda: rr.distortion(lambda u: 1 - u, "decreasing"), "g\\(0\\) = 0"),
        (
            lambda: rr.distortion(
                lambda u: np.sin(3 * np.pi * u / 2) ** 2 * (u < 0.99) + (u >= 0.99), "wiggle"
            ),
            "nondecreasing",
        ),
        (lambda: rr.distortion(lambda u: 0.5 * u, "half"), "g\\(1\\) = 1"),
        (lambda: rr.distortion(lambda u: u * np.nan, "nan"), "NaN"),
        (lambda: rr.distortion(lambda u: 0.5, "scalar"), "vectorized"),
        (lambda: rr.distortion("u", "str"), "callable"),
    ],
)
def test_bad_distortions(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_g_refuses_u_outside_unit_interval():
    with pytest.raises(ValueError, match="u must lie in"):
        rr.wang(0.5).g(1.2)
    with pytest.raises(ValueError, match="NaN"):
        rr.wang(0.5).g(np.nan)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda g: rr.risk([1.0, 2.0], [0.5, 0.6], g), "probs must sum to one"),
        (lambda g: rr.risk([1.0, 2.0], [1.5, -0.5], g), "probs has negative"),
        (lambda g: rr.risk([1.0, np.nan], None, g), "values contains NaN"),
        (lambda g: rr.risk([1.0, 2.0], [np.nan, 1.0], g), "probs contains NaN"),
        (lambda g: rr.risk([1.0, 2.0, 3.0], [0.5, 0.5], g), "probs has 2 outcomes but values has 3"),
        (lambda g: rr.risk(np.ones((2, 3)), np.full((3, 3), 1 / 3), g), "does not broadcast"),
        (lambda g: rr.risk(1.0, None, g), "at least one dimension"),
        (lambda g: rr.risk(np.ones((2, 3)), None, g, axis=2), "axis 2 is out of range"),
        (lambda g: rr.risk([1.0, 2.0], None, "wang"), "distortion must be a Distortion"),
        (lambda g: rr.risk([1.0, 2.0]), "distortion must be a Distortion"),
        (lambda g: rr.envelope_maximizer([1.0, 2.0], None, g, kind="loss"), "kind must be"),
        (lambda g: rr.in_envelope(np.ones(21) / 21, None, g), "exceeds the limit"),
        (lambda g: rr.in_envelope([0.5, 0.5], None, g, atol=-1), "atol"),
        (lambda g: rr.sample_weights(g, 0), "n must be a positive integer"),
        (lambda g: rr.sample_weights(g, 2.5), "n must be a positive integer"),
        (
            lambda g: rr.sample_risk(np.ones((4, 3)), rr.sample_weights(g, 4)),
            "weights must have shape \\(3,\\)",
        ),
        (lambda g: rr.sample_risk(np.array([1.0, np.inf]), [0.5, 0.5]), "samples contains NaN"),
        (lambda g: rr.sample_risk(np.ones(3), np.ones(3) / 3, axis=1), "axis 1 is out of range"),
    ],
)
def test_bad_risk_inputs(call, match):
    with pytest.raises(ValueError, match=match):
        call(rr.wang(0.75))


@pytest.mark.parametrize("fn", [rr.envelope_maximizer, rr.in_envelope])
def test_dual_representation_refuses_nonconcave_distortions(fn):
    with pytest.raises(ValueError, match="requires a concave distortion.*square"):
        fn([0.5, 0.5], [0.5, 0.5], SQUARE)


def small_mdp(**overrides):
    rng = np.random.default_rng(0)
    K, S, A = 2, 3, 2
    args = dict(
        P=rng.dirichlet(np.ones(S), size=(K, S, A)),
        mu=np.array([0.5, 0.5]),
        reward=np.zeros((S, A)),
        cost=np.zeros((S, A)),
        gamma=0.9,
        d0=np.ones(S) / S,
    )
    args.update(overrides)
    return UncertainMDP(**args)


def _bad_rows():
    P = small_mdp().P.copy()
    P[1, 2, 0, 0] += 0.1
    return P


@pytest.mark.parametrize(
    "overrides, match",
    [
        (dict(gamma=1.0), "gamma must lie in \\[0, 1\\)"),
        (dict(gamma=-0.1), "gamma must lie in"),
        (dict(gamma=float("nan")), "gamma must lie in"),
        (dict(P=_bad_rows()), "P \\(rows P\\[k, s, a, :\\]\\) must sum to one"),
        (dict(P=np.ones((2, 3, 2))), "P must have 4 dimension"),
        (dict(P=np.full((2, 3, 2, 4), 0.25)), "next-state axis 4 != S 3"),
        (dict(mu=np.array([0.7, 0.7])), "mu must sum to one"),
        (dict(mu=np.array([1.0])), "mu must have shape"),
        (dict(mu=np.full((3, 2, 2), 0.6)), "mu \\(rows mu\\[s, a, :\\]\\) must sum to one"),
        (dict(reward=np.zeros((3, 3))), "reward must have shape \\(S, A\\)"),
        (dict(cost=np.full((3, 2), np.nan)), "cost contains NaN"),
        (dict(d0=np.array([1.0, 0.0, 0.5])), "d0 must sum to one"),
        (dict(d0=np.ones(4) / 4), "d0 must have shape"),
        (dict(P=[sp.csr_array(np.full((6, 3), 0.5))] * 2), "P\\[0\\] row 0 \\(s=0\\) sums to 1.5"),
        (
            dict(P=[sp.csr_array(np.full((6, 3), 1 / 3)), sp.csr_array(np.full((4, 3), 1 / 3))]),
            "P\\[1\\] has shape",
        ),
        (dict(P=[np.full((6, 3), 1 / 3)] * 2), "must be a scipy.sparse matrix"),
        (dict(P=[sp.csr_array(np.array([[2.0, -1.0, 0.0]] * 6))] * 2), "negative"),
    ],
)
def test_bad_mdps(overrides, match):
    with pytest.raises(ValueError, match=match):
        small_mdp(**overrides)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda m, pi, g: ramu_bellman(m, np.zeros((3, 3)), pi, g, "cost"), "Q must have shape"),
        (lambda m, pi, g: ramu_bellman(m, np.full((3, 2), np.nan), pi, g, "cost"), "Q contains NaN"),
        (
            lambda m, pi, g: ramu_bellman(m, np.zeros((3, 2)), pi * 2, g, "cost"),
            "policy \\(rows policy\\[s, :\\]\\)",
        ),
        (lambda m, pi, g: ramu_bellman(m, np.zeros((3, 2)), pi[:2], g, "cost"), "policy must have shape"),
        (lambda m, pi, g: ramu_bellman(m, np.zeros((3, 2)), pi, g, "costs"), "kind must be"),
        (
            lambda m, pi, g: ramu_bellman("mdp", np.zeros((3, 2)), pi, g, "cost"),
            "mdp must be an UncertainMDP",
        ),
        (lambda m, pi, g: ramu_bellman(m, np.zeros((3, 2)), pi, 0.75, "cost"), "distortion must be"),
        (lambda m, pi, g: evaluate(m, pi, g, "cost", tol=0), "tol must be a positive"),
        (lambda m, pi, g: evaluate(m, pi, g, "cost", max_iter=0), "max_iter must be a positive integer"),
        (lambda m, pi, g: solve(m, g, "reward", tol=-1), "tol must be a positive"),
        (lambda m, pi, g: worst_case_model(m, pi, SQUARE, "cost"), "requires a concave distortion"),
        (lambda m, pi, g: tabular_crpo(m, float("nan"), g, g), "budget must be a number"),
        (lambda m, pi, g: tabular_crpo(m, 1.0, g, g, iterations=0), "iterations must be a positive integer"),
        (lambda m, pi, g: tabular_crpo(m, 1.0, g, g, lr=0), "lr must be a positive"),
        (lambda m, pi, g: tabular_crpo(m, 1.0, g, g, theta0=np.zeros(3)), "theta0 must be"),
    ],
)
def test_bad_operator_inputs(call, match):
    mdp = small_mdp()
    with pytest.raises(ValueError, match=match):
        call(mdp, np.full((3, 2), 0.5), rr.wang(0.75))


def test_value_iteration_reports_nonconvergence():
    mdp = small_mdp(gamma=0.99, cost=np.ones((3, 2)))
    with pytest.raises(RuntimeError, match="did not reach tol"):
        value(mdp, np.full((3, 2), 0.5), rr.wang(0.75), "cost", max_iter=5)
