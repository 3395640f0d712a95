"""Distortions and risk measures: the six axioms (theory.md section 2), closed forms, the sample estimator."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from strategies import all_distortions, concave_distortions, outcomes

import ramu_ref as rr

TOL = 1e-9


def choquet(z: np.ndarray, p: np.ndarray, g) -> float:
    """Independent oracle: the Choquet integral rho_g(Z) = int_0^inf g(P(Z>t)) dt + int_-inf^0 [g(P(Z>t)) - 1] dt.

    Between consecutive distinct outcomes the survival function P(Z > t) is constant, so the integral
    is exact as min(z) plus a sum over the gaps of (gap width) * g(survival inside the gap).
    """
    levels = np.unique(z)
    total = levels[0]
    for lo, hi in zip(levels[:-1], levels[1:]):
        survival = p[z > (lo + hi) / 2].sum()
        total += (hi - lo) * float(g.g(min(survival, 1.0)))
    return float(total)


@given(outcomes(), all_distortions)
def test_risk_equals_choquet_integral(zp, g):
    z, p = zp
    assert rr.risk(z, p, g) == pytest.approx(choquet(z, p, g), abs=1e-9, rel=1e-9)


@given(outcomes(), all_distortions)
def test_risk_plus_is_negated_risk_of_negation(zp, g):
    z, p = zp
    assert rr.risk_plus(z, p, g) == pytest.approx(-choquet(-z, p, g), abs=1e-9, rel=1e-9)


@given(st.integers(1, 10).flatmap(lambda m: st.tuples(st.just(m), st.integers(m, 20))), st.data())
def test_cvar_closed_form_is_mean_of_worst_fraction(mn, data):
    m, n = mn
    z = np.array(data.draw(st.lists(st.floats(-5, 5), min_size=n, max_size=n)))
    assert rr.risk(z, None, rr.cvar(m / n)) == pytest.approx(np.sort(z)[-m:].mean(), abs=1e-9)
    assert rr.risk_plus(z, None, rr.cvar(m / n)) == pytest.approx(np.sort(z)[:m].mean(), abs=1e-9)


@given(outcomes(), st.sampled_from([rr.expectation(), rr.cvar(1.0), rr.wang(0.0), rr.dual_power(1.0)]))
def test_neutral_parameters_reduce_to_expectation(zp, g):
    z, p = zp
    assert rr.risk(z, p, g) == pytest.approx(p @ z, abs=1e-9)


# --- the six axioms -------------------------------------------------------------------------------


@given(outcomes(), all_distortions, st.data())
def test_A1_monotonicity(zp, g, data):
    z, p = zp
    delta = np.array(data.draw(st.lists(st.floats(0, 5), min_size=len(z), max_size=len(z))))
    assert rr.risk(z, p, g) <= rr.risk(z + delta, p, g) + TOL


@given(outcomes(), all_distortions, st.floats(-20, 20))
def test_A2_translation_invariance(zp, g, a):
    z, p = zp
    assert rr.risk(z + a, p, g) == pytest.approx(rr.risk(z, p, g) + a, abs=1e-8)


@given(outcomes(), all_distortions, st.floats(0, 10))
def test_A3_positive_homogeneity(zp, g, t):
    z, p = zp
    assert rr.risk(t * z, p, g) == pytest.approx(t * rr.risk(z, p, g), abs=1e-8)


@given(outcomes(), concave_distortions, st.floats(0, 1), st.data())
def test_A4_convexity_for_concave_g(zp, g, lam, data):
    z, p = zp
    z2 = np.array(data.draw(st.lists(st.floats(-10, 10), min_size=len(z), max_size=len(z))))
    lhs = rr.risk(lam * z + (1 - lam) * z2, p, g)
    assert lhs <= lam * rr.risk(z, p, g) + (1 - lam) * rr.risk(z2, p, g) + 1e-8


def test_A4_fails_for_a_nonconcave_g():
    """g(u) = u^2 is a distortion but risk-seeking: mixing two anti-comonotone bets raises its value."""
    g = rr.distortion(lambda u: u**2, "square")
    assert not g.is_concave
    z1, z2, p = np.array([1.0, 0.0]), np.array([0.0, 1.0]), np.array([0.5, 0.5])
    # By hand: rho(z1) = 0 * (1 - 1/4) + 1 * 1/4 = 1/4, same for z2; the mixture is the constant 1/2.
    assert rr.risk(z1, p, g) == pytest.approx(0.25)
    assert rr.risk(0.5 * z1 + 0.5 * z2, p, g) == pytest.approx(0.5)
    assert rr.risk(0.5 * z1 + 0.5 * z2, p, g) > 0.5 * rr.risk(z1, p, g) + 0.5 * rr.risk(z2, p, g)


@given(outcomes(), all_distortions, st.data())
def test_A5_comonotonic_additivity(zp, g, data):
    z, p = zp
    # z2 = f(z) for a nondecreasing f (random increments on the sorted distinct levels): comonotone with z.
    levels = np.unique(z)
    steps = np.array(data.draw(st.lists(st.floats(0, 3), min_size=len(levels), max_size=len(levels))))
    z2 = np.cumsum(steps)[np.searchsorted(levels, z)] - data.draw(st.floats(0, 5))
    assert rr.risk(z + z2, p, g) == pytest.approx(rr.risk(z, p, g) + rr.risk(z2, p, g), abs=1e-8)


@given(outcomes(), all_distortions, st.randoms(use_true_random=False), st.floats(0, 1))
def test_A6_law_invariance(zp, g, rnd, split):
    z, p = zp
    perm = np.array(rnd.sample(range(len(z)), len(z)))
    assert rr.risk(z[perm], p[perm], g) == pytest.approx(rr.risk(z, p, g), abs=1e-9)
    i = rnd.randrange(len(z))  # split atom i into two atoms of the same value
    z_split = np.append(z, z[i])
    p_split = np.append(p, p[i] * split)
    p_split[i] *= 1 - split
    assert rr.risk(z_split, p_split, g) == pytest.approx(rr.risk(z, p, g), abs=1e-9)


# --- batching and the sample estimator --------------------------------------------------------------


def test_risk_is_batched_over_other_axes():
    rng = np.random.default_rng(0)
    z = rng.normal(size=(3, 4, 6))
    p = rng.dirichlet(np.ones(4), size=(3, 6)).transpose(0, 2, 1)  # probabilities along axis 1
    g = rr.wang(0.75)
    batched = rr.risk(z, p, g, axis=1)
    assert batched.shape == (3, 6)
    for i in range(3):
        for j in range(6):
            assert batched[i, j] == pytest.approx(choquet(z[i, :, j], p[i, :, j], g), abs=1e-12)
    shared = rr.risk(z, p[0, :, 0], g, axis=1)  # one (n,) probability vector shared by the batch
    assert shared[2, 5] == pytest.approx(choquet(z[2, :, 5], p[0, :, 0], g), abs=1e-12)


@given(st.integers(1, 12), all_distortions, st.data())
def test_sample_estimator_equals_risk_on_equal_probabilities(n, g, data):
    z = np.array(data.draw(st.lists(st.floats(-10, 10), min_size=n, max_size=n)))
    w = rr.sample_weights(g, n)
    assert rr.sample_risk(z, w) == pytest.approx(choquet(z, np.full(n, 1 / n), g), abs=1e-9)
    assert rr.sample_risk_plus(z, w) == pytest.approx(-choquet(-z, np.full(n, 1 / n), g), abs=1e-9)


@given(st.integers(1, 12), all_distortions, st.randoms(use_true_random=False), st.data())
def test_sample_estimator_is_invariant_to_sample_order(n, g, rnd, data):
    z = np.array(data.draw(st.lists(st.floats(-10, 10), min_size=n, max_size=n)))
    w = rr.sample_weights(g, n)
    perm = rnd.sample(range(n), n)
    assert rr.sample_risk(z[perm], w) == rr.sample_risk(z, w)


@given(st.integers(1, 50), all_distortions)
def test_sample_weights_are_a_distribution(n, g):
    w = rr.sample_weights(g, n)
    assert w.shape == (n,)
    assert np.all(w >= -1e-15)
    assert w.sum() == pytest.approx(1.0, abs=1e-12)


@given(st.integers(2, 50), concave_distortions)
def test_sample_weights_nondecreasing_for_concave_g(n, g):
    assert np.all(np.diff(rr.sample_weights(g, n)) >= -1e-12)


def test_sample_weights_of_a_convex_g_decrease():
    w = rr.sample_weights(rr.distortion(lambda u: u**2, "square"), 4)
    np.testing.assert_allclose(w, [7 / 16, 5 / 16, 3 / 16, 1 / 16])  # (i/4)^2 - ((i-1)/4)^2, reversed


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("axis", [-1, 0, 1])
def test_sample_risk_torch_matches_numpy(dtype, axis):
    rng = np.random.default_rng(1)
    z = rng.normal(size=(5, 7, 3))
    n = z.shape[axis]
    w = rr.sample_weights(rr.wang(0.75), n)
    expected = rr.sample_risk(z, w, axis=axis)
    got = rr.sample_risk(torch.tensor(z, dtype=dtype), w, axis=axis)
    assert isinstance(got, torch.Tensor) and got.dtype == dtype
    np.testing.assert_allclose(
        got.numpy(), expected, rtol=1e-5 if dtype == torch.float32 else 1e-12, atol=1e-6
    )
    # Weights already a tensor on the samples' device are used as they are.
    got_t = rr.sample_risk_plus(torch.tensor(z, dtype=dtype), torch.tensor(w, dtype=dtype), axis=axis)
    np.testing.assert_allclose(got_t.numpy(), rr.sample_risk_plus(z, w, axis=axis), rtol=1e-5, atol=1e-6)


def test_ramu_ref_does_not_import_torch():
    code = "import sys, ramu_ref; ramu_ref.sample_risk([1.0, 2.0], [0.5, 0.5]); assert 'torch' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_parse_distortion():
    assert rr.parse_distortion("wang:0.75") == rr.wang(0.75)
    assert rr.parse_distortion("CVaR:0.5") == rr.cvar(0.5)
    assert rr.parse_distortion("expectation") == rr.expectation()
    assert rr.parse_distortion("dual-power:2").label == "dual_power(k=2)"
    for bad, match in [
        ("foo:1", "unknown distortion"),
        ("wang", "needs a parameter"),
        ("wang:x", "not a number"),
        ("wang:-1", "eta"),
        ("expectation:1", "no parameter"),
    ]:
        with pytest.raises(ValueError, match=match):
            rr.parse_distortion(bad)


def test_user_distortion_concavity_detection():
    assert rr.distortion(lambda u: np.sqrt(u), "sqrt").is_concave
    assert rr.distortion(lambda u: np.minimum(2 * u, 1.0), "cvar-like").is_concave
    assert not rr.distortion(lambda u: 3 * u**2 - 2 * u**3, "smoothstep").is_concave


# The authors' first published pairing (ramu_ref.sample_risk_unsorted_2023): what it is and is not.


def authors_2023_cost_value(c: np.ndarray, g) -> float:
    """The 2023 code's formula written out: negated costs v = -c, quantile probabilities
    p_j = g(j / n) - g((j - 1) / n), value sum_j v_j p[argsort(v)_j]; the cost-side estimate is its
    negation. Loops, not the library's arrays."""
    n = len(c)
    p = [float(g.g(j / n)) - float(g.g((j - 1) / n)) for j in range(1, n + 1)]
    v = [-x for x in c]
    order = sorted(range(n), key=lambda i: (v[i], i))  # a stable argsort
    return -sum(v[j] * p[order[j]] for j in range(n))


# Distinct and 0.01 apart, so that no translation or scaling below makes ties by rounding (a tie can
# reorder the 2023 pairing; with exact arithmetic a translation keeps the order).
distinct_samples = st.lists(st.integers(-1000, 1000), min_size=1, max_size=7, unique=True).map(lambda v: np.array(v) / 100)


@given(distinct_samples, concave_distortions)
def test_unsorted_2023_is_the_authors_formula(z, g):
    w = rr.sample_weights(g, len(z))
    assert rr.sample_risk_unsorted_2023(z, w) == pytest.approx(authors_2023_cost_value(z, g), abs=1e-9)
    # Rewards: the authors' robust attitude used the values as they are.
    n, order = len(z), np.argsort(z, kind="stable")
    p = [float(g.g(j / n)) - float(g.g((j - 1) / n)) for j in range(1, n + 1)]
    assert rr.sample_risk_plus_unsorted_2023(z, w) == pytest.approx(sum(z[j] * p[order[j]] for j in range(n)), abs=1e-9)


@given(distinct_samples, concave_distortions)
def test_unsorted_2023_equals_the_estimator_where_the_order_is_an_involution(z, g):
    """Sorted samples (either way), n <= 2, or any sorting permutation that only swaps pairs: the order
    is its own inverse, so the order and the ranks coincide."""
    w = rr.sample_weights(g, len(z))
    order = np.argsort(-z, kind="stable")
    if np.array_equal(order[order], np.arange(len(z))):
        assert rr.sample_risk_unsorted_2023(z, w) == pytest.approx(rr.sample_risk(z, w), abs=1e-9)
    for ordered in (np.sort(z), np.sort(z)[::-1]):
        assert rr.sample_risk_unsorted_2023(ordered, w) == pytest.approx(rr.sample_risk(z, w), abs=1e-9)
    pair = z[:2]
    w2 = rr.sample_weights(g, len(pair))
    assert rr.sample_risk_unsorted_2023(pair, w2) == pytest.approx(rr.sample_risk(pair, w2), abs=1e-9)


@given(distinct_samples, concave_distortions, st.floats(-20, 20), st.floats(0.01, 10))
def test_unsorted_2023_is_translation_equivariant_and_positively_homogeneous(z, g, a, t):
    w = rr.sample_weights(g, len(z))
    base = rr.sample_risk_unsorted_2023(z, w)
    assert rr.sample_risk_unsorted_2023(z + a, w) == pytest.approx(base + a, abs=1e-8)
    assert rr.sample_risk_unsorted_2023(t * z, w) == pytest.approx(t * base, abs=1e-8)


def test_unsorted_2023_is_not_law_invariant():
    """Hypothesis finds samples and a reordering of them (the same empirical distribution) whose 2023
    values differ by more than rounding; the sorted estimator gives both the same value."""
    from hypothesis import find

    w = rr.sample_weights(rr.wang(0.75), 3)
    z, perm = find(st.tuples(st.lists(st.integers(-5, 5), min_size=3, max_size=3, unique=True),
                             st.permutations(range(3))),
                   lambda zp: abs(rr.sample_risk_unsorted_2023(np.array(zp[0], float), w)
                                  - rr.sample_risk_unsorted_2023(np.array(zp[0], float)[list(zp[1])], w)) > 1e-6)  # fmt: skip
    z = np.array(z, float)
    assert rr.sample_risk(z, w) == pytest.approx(rr.sample_risk(z[list(perm)], w), abs=1e-12)


def test_unsorted_2023_is_not_monotone():
    """Hypothesis finds z <= z' elementwise with rho_2023(z) > rho_2023(z'): raising one cost lowers the
    estimate (axiom A1 fails), where the sorted estimator is monotone."""
    from hypothesis import find

    w = rr.sample_weights(rr.wang(0.75), 5)
    z, bump = find(st.tuples(st.lists(st.integers(-5, 5), min_size=5, max_size=5, unique=True),
                             st.lists(st.integers(0, 3), min_size=5, max_size=5)),
                   lambda zb: rr.sample_risk_unsorted_2023(np.array(zb[0], float), w)
                   > rr.sample_risk_unsorted_2023(np.array(zb[0], float) + np.array(zb[1], float), w) + 1e-6)  # fmt: skip
    z, raised = np.array(z, float), np.array(z, float) + np.array(bump, float)
    assert np.all(raised >= z)
    assert rr.sample_risk(raised, w) >= rr.sample_risk(z, w) - 1e-12


@given(st.lists(st.integers(-1000, 1000), min_size=5, max_size=5, unique=True).map(lambda v: np.array(v) / 100))
def test_unsorted_2023_averaged_over_orderings_lies_between_the_mean_and_the_estimator(z):
    """Over all 120 orderings of five distinct costs, the mean of the authors' 2023 value (the loop
    formula) lies between the sample mean and the sorted Wang 0.75 estimate; the weight of the largest
    cost averages 0.266, against 0.464 sorted."""
    import itertools

    g = rr.wang(0.75)
    values = [authors_2023_cost_value(z[list(p)], g) for p in itertools.permutations(range(5))]
    average, sorted_value = float(np.mean(values)), rr.sample_risk(z, rr.sample_weights(g, 5))
    assert z.mean() - 1e-9 <= average <= sorted_value + 1e-9
    top = np.zeros(5)
    top[np.argmax(z)] = 1.0  # the largest cost's average weight: the average value's slope along it
    slope = np.mean([authors_2023_cost_value((z + 1e-3 * top)[list(p)], g) for p in itertools.permutations(range(5))])
    assert (slope - average) / 1e-3 == pytest.approx(0.266, abs=1e-3)


def test_unsorted_2023_torch_matches_numpy_under_vmap():
    rng = np.random.default_rng(0)
    z = rng.normal(size=(3, 5, 4))
    w = rr.sample_weights(rr.wang(0.75), 5)
    expected = rr.sample_risk_unsorted_2023(z, w, axis=1)
    got = torch.func.vmap(lambda s: rr.sample_risk_unsorted_2023(s, torch.tensor(w), axis=0))(torch.tensor(z))
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-12)


def test_the_api_traps_of_a_new_user_give_the_answer_or_say_the_fix():
    """risk(z, g) puts g where the probabilities go: the error says so; sample_risk takes the Distortion
    itself for its weights, and equals the weights' value and the Choquet integral of the n samples."""
    z = np.array([3.0, -1.0, 2.0, 0.5, 7.0])
    g = rr.wang(0.75)
    with pytest.raises(ValueError, match=r"second argument is the outcomes' probabilities.*risk\(values, distortion=g\)"):
        rr.risk(z, g)
    assert rr.sample_risk(z, g) == pytest.approx(rr.sample_risk(z, rr.sample_weights(g, 5)), abs=1e-12)
    assert rr.sample_risk(z, g) == pytest.approx(choquet(z, np.full(5, 0.2), g), abs=1e-9)
