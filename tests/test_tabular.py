"""Tabular RAMU: contraction, fixed points vs direct solves, worst-case models, sparse = dense, CRPO, demos."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st
from strategies import concave_distortions, random_mdps

import ramu_ref as rr
from tabular.bellman import (
    evaluate,
    policy_values,
    ramu_bellman,
    ramu_bellman_optimal,
    solve,
    start_value,
    value,
)
from tabular.crpo import softmax_policy, tabular_crpo
from tabular.exact import evaluate_exact, start_value_exact
from tabular.gridworld import slippery_gridworld
from tabular.mdp import UncertainMDP
from tabular.worst_case import worst_case_model

KINDS = st.sampled_from(["cost", "reward"])


@given(random_mdps(), concave_distortions, KINDS, st.booleans())
def test_gamma_contraction(mdp_pi, g, kind, optimal):
    mdp, pi, rng = mdp_pi
    S, A = mdp.n_states, mdp.n_actions
    Q1, Q2 = rng.normal(scale=5, size=(S, A)), rng.normal(scale=5, size=(S, A))
    if optimal:
        T1, T2 = ramu_bellman_optimal(mdp, Q1, g, kind), ramu_bellman_optimal(mdp, Q2, g, kind)
    else:
        T1, T2 = ramu_bellman(mdp, Q1, pi, g, kind), ramu_bellman(mdp, Q2, pi, g, kind)
    assert np.abs(T1 - T2).max() <= mdp.gamma * np.abs(Q1 - Q2).max() + 1e-12


@given(random_mdps(), KINDS)
def test_risk_neutral_ramu_is_ordinary_evaluation_in_the_mean_model(mdp_pi, kind):
    mdp, pi, _ = mdp_pi
    mean_model = np.einsum("sak,ksat->sat", mdp.mu_sak, mdp.P)
    Q_direct = evaluate_exact(mean_model, mdp.signal(kind), pi, mdp.gamma)
    Q_vi = evaluate(mdp, pi, rr.expectation(), kind, tol=1e-10).Q
    np.testing.assert_allclose(Q_vi, Q_direct, atol=1e-8)


@given(random_mdps(), concave_distortions, KINDS)
def test_evaluate_returns_the_fixed_point_within_tol(mdp_pi, g, kind):
    mdp, pi, _ = mdp_pi
    ev = evaluate(mdp, pi, g, kind, tol=1e-9)
    # Fixed point check, and the worst-case mixture's direct solve pins the true fixed point.
    assert np.abs(ramu_bellman(mdp, ev.Q, pi, g, kind) - ev.Q).max() <= 1e-9 * (1 - mdp.gamma) + 1e-12
    Q_true = evaluate_exact(worst_case_model(mdp, pi, g, kind, Q=ev.Q).P, mdp.signal(kind), pi, mdp.gamma)
    np.testing.assert_allclose(ev.Q, Q_true, atol=2e-9)


def greedy_vertex(mu: np.ndarray, order: np.ndarray, g) -> np.ndarray:
    """Vertex of core(g o mu) for an ordering of the models (written out here, independent of the library)."""
    beta = np.zeros_like(mu)
    taken = 0.0
    for k in order:
        beta[k] = float(g.g(min(taken + mu[k], 1.0))) - float(g.g(min(taken, 1.0)))
        taken += mu[k]
    return beta


@settings(max_examples=40)
@given(random_mdps(max_s=5), concave_distortions, KINDS)
def test_worst_case_model_attains_and_dominates(mdp_pi, g, kind):
    mdp, pi, rng = mdp_pi
    J = value(mdp, pi, g, kind, tol=1e-11)
    worst = worst_case_model(mdp, pi, g, kind)
    assert start_value_exact(worst.P, mdp.signal(kind), pi, mdp.gamma, mdp.d0) == pytest.approx(J, abs=1e-8)
    S, A, K = mdp.n_states, mdp.n_actions, mdp.n_models
    for _ in range(5):
        # A random member of U_{s,a} at every pair: a convex combination of random greedy vertices.
        beta = np.empty((S, A, K))
        for s in range(S):
            for a in range(A):
                verts = np.array([greedy_vertex(mdp.mu_sak[s, a], rng.permutation(K), g) for _ in range(3)])
                beta[s, a] = rng.dirichlet(np.ones(3)) @ verts
        assert rr.in_envelope(beta, mdp.mu_sak, g, atol=1e-9).all()
        J_other = start_value_exact(
            np.einsum("sak,ksat->sat", beta, mdp.P), mdp.signal(kind), pi, mdp.gamma, mdp.d0
        )
        if kind == "cost":
            assert J_other <= J + 1e-8
        else:
            assert J_other >= J - 1e-8


@given(random_mdps(), concave_distortions, KINDS)
def test_sparse_models_match_dense(mdp_pi, g, kind):
    mdp, pi, rng = mdp_pi
    S, A = mdp.n_states, mdp.n_actions
    sparse = UncertainMDP(
        [sp.csr_array(P.reshape(S * A, S)) for P in mdp.P], mdp.mu, mdp.reward, mdp.cost, mdp.gamma, mdp.d0
    )
    Q = rng.normal(size=(S, A))
    np.testing.assert_allclose(
        ramu_bellman(sparse, Q, pi, g, kind), ramu_bellman(mdp, Q, pi, g, kind), atol=1e-12
    )
    np.testing.assert_allclose(
        ramu_bellman_optimal(sparse, Q, g, kind), ramu_bellman_optimal(mdp, Q, g, kind), atol=1e-12
    )
    w_sparse, w_dense = worst_case_model(sparse, pi, g, kind), worst_case_model(mdp, pi, g, kind)
    np.testing.assert_allclose(w_sparse.P.toarray().reshape(S, A, S), w_dense.P, atol=1e-10)


@settings(max_examples=30)
@given(random_mdps(max_s=4, max_a=2, max_gamma=0.9), concave_distortions, KINDS)
def test_optimal_control_beats_every_deterministic_policy(mdp_pi, g, kind):
    """Brute force: the optimal RAMU value dominates each of the A^S deterministic policies' values."""
    mdp, _, _ = mdp_pi
    S, A = mdp.n_states, mdp.n_actions
    V_opt = solve(mdp, g, kind, tol=1e-10).Q
    best = V_opt.max(axis=1) if kind == "reward" else V_opt.min(axis=1)
    for actions in np.ndindex(*([A] * S)):
        pi = np.eye(A)[list(actions)]
        V = policy_values(evaluate(mdp, pi, g, kind, tol=1e-10).Q, pi)
        assert np.all(V <= best + 1e-7) if kind == "reward" else np.all(V >= best - 1e-7)


def test_zero_discount_is_one_step_risk():
    rng = np.random.default_rng(3)
    K, S, A = 3, 4, 2
    P = rng.dirichlet(np.ones(S), size=(K, S, A))
    mdp = UncertainMDP(
        P, rng.dirichlet(np.ones(K)), rng.random((S, A)), rng.random((S, A)), 0.0, np.ones(S) / S
    )
    ev = evaluate(mdp, np.full((S, A), 1 / A), rr.wang(1.0), "cost")
    assert ev.iterations == 1
    np.testing.assert_array_equal(ev.Q, mdp.cost)


def test_tabular_crpo_meets_budget_and_switches_at_the_budget():
    mdp = slippery_gridworld((0.05, 0.15, 0.25))
    g = rr.wang(0.75)
    budget = 0.5
    uniform = np.full((mdp.n_states, mdp.n_actions), 0.25)
    unconstrained = tabular_crpo(mdp, np.inf, g, g, iterations=60, lr=0.5).policy
    # The budget binds: the reward-greedy policy violates it.
    assert value(mdp, unconstrained, g, "cost") > budget
    res = tabular_crpo(mdp, budget, g, g, iterations=120, lr=0.5)
    assert res.feasible
    # Robust feasibility, checked by direct solves in the worst-case mixture and every training model.
    worst = worst_case_model(mdp, res.policy, g, "cost")
    assert start_value_exact(worst.P, mdp.cost, res.policy, mdp.gamma, mdp.d0) <= budget + 1e-8
    for k in range(mdp.n_models):
        assert start_value_exact(mdp.model(k), mdp.cost, res.policy, mdp.gamma, mdp.d0) <= 0.8
    assert value(mdp, res.policy, g, "reward") > value(mdp, uniform, g, "reward") + 1.0
    # CRPO's branch: a cost step exactly at the iterations whose cost estimate exceeded the budget.
    np.testing.assert_array_equal(res.trace.cost_step, res.trace.cost > budget)
    assert 0 < res.trace.cost_step.sum() < len(res.trace.cost_step)
    # The returned iterate is the chosen iteration's: its values are the trace's there, and it is the
    # feasible iteration of highest reward (computed here from the trace alone).
    feasible = np.flatnonzero(res.trace.cost <= budget)
    assert res.chosen == feasible[np.argmax(res.trace.reward[feasible])]
    assert value(mdp, res.policy, g, "reward") == pytest.approx(res.trace.reward[res.chosen], abs=1e-6)


def test_softmax_policy_rows_are_distributions():
    pi = softmax_policy(np.array([[1000.0, 0.0], [0.0, 0.0]]))
    np.testing.assert_allclose(pi, [[1.0, 0.0], [0.5, 0.5]])


def test_start_value_is_d0_weighted():
    mdp = slippery_gridworld((0.1, 0.2))
    pi = np.full((mdp.n_states, mdp.n_actions), 0.25)
    Q = np.arange(mdp.n_states * 4, dtype=float).reshape(-1, 4)
    start = int(np.argmax(mdp.d0))
    assert start_value(mdp, Q, pi) == pytest.approx(Q[start].mean())


def test_demos_write_tables_and_figures(tmp_path, capsys):
    from tabular.demos import main

    assert main(["all", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "wang 0.75" in out and "within bound" in out and "feasible=True" in out
    assert "NO" not in out.split("within bound")[1].split("Tabular CRPO")[0]
    for name in ("gridworld.png", "convergence.png", "crpo.png"):
        data = (tmp_path / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000


@pytest.mark.parametrize("K", [1, 2, 5, 6, 7, 25])
@pytest.mark.parametrize("shared", [True, False])
@pytest.mark.parametrize("kind", ["cost", "reward"])
def test_sweep_kernels_match_the_reference_risk(K, shared, kind):
    """Every sweep path (order-code and subset kernels, serial and threaded, reference fallback) equals
    ramu_ref.risk applied to the materialized per-model expectations."""
    from tabular import _kernels
    from tabular.bellman import model_risk, risk_table
    from tabular.mdp import model_expectations

    rng = np.random.default_rng(K)
    S, A = (20_000, 4) if K <= 6 else (7, 2)  # 80,000 rows takes the threaded kernels
    succ = 3
    models = []
    for _ in range(K):
        cols = rng.integers(0, S, size=(S * A, succ))
        cols[: S * A // 2, 1] = cols[: S * A // 2, 0]  # duplicate columns: summed by scipy, ties in P_k V
        data = rng.random((S * A, succ))
        data /= data.sum(axis=1, keepdims=True)
        rows = np.repeat(np.arange(S * A), succ)
        models.append(sp.csr_array((data.ravel(), (rows, cols.ravel())), shape=(S * A, S)))
    mu = rng.dirichlet(np.ones(K)) if shared else rng.dirichlet(np.ones(K), size=(S, A))
    if not shared:
        mu[0, 0] = np.eye(K)[0]  # zero-probability models
    mdp = UncertainMDP(models, mu, np.zeros((S, A)), np.zeros((S, A)), 0.9, np.full(S, 1 / S))
    V = np.round(rng.random(S), 1)  # coarse values: many exact ties across models
    g = rr.wang(0.75)
    table = risk_table(mdp, g)
    expected_path = "order" if shared and K <= _kernels.MAX_ORDER_K else "subset" if K <= 24 else "reference"
    assert {
        "order": isinstance(table, tuple),
        "subset": isinstance(table, np.ndarray),
        "reference": table is None,
    }[expected_path]
    X = model_expectations(mdp, V)
    ref = rr.risk(X, mdp.mu_sak, g) if kind == "cost" else rr.risk_plus(X, mdp.mu_sak, g)
    np.testing.assert_allclose(model_risk(mdp, V, g, kind), ref, rtol=0, atol=1e-12)


def fixed_successor_mdp(S, A, K, succ, shared, seed, dense=False):
    """A sparse MDP built from (cols, probs) with `succ` successors per row, and its independent twin.

    Model 1 repeats model 0 (exact ties between models) and every 7th row of every model has a single
    successor. Returns the sparse MDP, the dense (K, S, A, S) MDP (if `dense`), and (cols, probs).
    """
    rng = np.random.default_rng(seed)
    rows = S * A
    cols = rng.integers(0, S, size=(K, rows, succ))
    probs = rng.random((K, rows, succ))
    probs[:, ::7, 1:] = 0.0  # single-successor rows
    probs /= probs.sum(axis=-1, keepdims=True)
    if K > 1:
        cols[1], probs[1] = cols[0], probs[0]
    r = np.repeat(np.arange(rows), succ)
    models = [sp.csr_array((probs[k].ravel(), (r, cols[k].ravel())), shape=(rows, S)) for k in range(K)]
    mu = rng.dirichlet(np.ones(K)) if shared else rng.dirichlet(np.ones(K), size=(S, A))
    if not shared:
        mu[0, 0] = np.eye(K)[-1]  # zero-probability models
    reward, cost = rng.normal(size=(S, A)), rng.random((S, A))
    sparse = UncertainMDP(models, mu, reward, cost, 0.9, np.full(S, 1 / S))
    twin = None
    if dense:
        P = np.stack([m.toarray().reshape(S, A, S) for m in models])
        twin = UncertainMDP(P, mu, reward, cost, 0.9, np.full(S, 1 / S))
    return sparse, twin, (cols, probs)


def reference_sweep(mdp, cols, probs, V, g, kind):
    """signal + gamma * rho over models of (P_k V), with P_k V formed by numpy from (cols, probs) alone."""
    S, A, K = mdp.n_states, mdp.n_actions, mdp.n_models
    X = np.moveaxis((probs * V[cols]).sum(axis=-1), 0, -1).reshape(S, A, K)
    risk = rr.risk(X, mdp.mu_sak, g) if kind == "cost" else rr.risk_plus(X, mdp.mu_sak, g)
    return mdp.signal(kind) + mdp.gamma * risk


SWEEP_DISTORTIONS = [rr.wang(0.75), rr.cvar(0.3), rr.expectation()]


@pytest.mark.parametrize("g", SWEEP_DISTORTIONS, ids=lambda g: g.name)
@pytest.mark.parametrize("K", [1, 3, 5, 7])
@pytest.mark.parametrize("shared", [True, False])
@pytest.mark.parametrize("kind", ["cost", "reward"])
@pytest.mark.parametrize("parallel", [False, True])
def test_fused_sparse_sweep_matches_dense_reference(g, K, shared, kind, parallel, monkeypatch):
    """The fused sparse kernel (order-code table for shared mu with K <= 6, subset table otherwise; serial
    and threaded) against the dense twin and a numpy reference, for both operators."""
    from tabular import _kernels

    if parallel:
        monkeypatch.setattr(_kernels, "PARALLEL_MIN_ROWS", 1)  # small sweeps take the threaded kernel
    S, A = 200, 3  # 600 pairs: several blocks, the last one partial
    sparse, dense, (cols, probs) = fixed_successor_mdp(S, A, K, 4, shared, seed=10 * K + shared, dense=True)
    rng = np.random.default_rng(K)
    Q = np.round(rng.normal(size=(S, A)), 1)  # coarse values: ties in P_k V beyond the repeated model
    pi = rng.dirichlet(np.ones(A), size=S)
    for got, dense_got, V in [
        (ramu_bellman(sparse, Q, pi, g, kind), ramu_bellman(dense, Q, pi, g, kind), (pi * Q).sum(1)),
        (
            ramu_bellman_optimal(sparse, Q, g, kind),
            ramu_bellman_optimal(dense, Q, g, kind),
            Q.max(1) if kind == "reward" else Q.min(1),
        ),
    ]:
        expected = reference_sweep(sparse, cols, probs, V, g, kind)
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)
        np.testing.assert_allclose(dense_got, expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("shared", [True, False])
@pytest.mark.parametrize("kind", ["cost", "reward"])
def test_fused_sparse_sweep_threaded_at_the_real_threshold(shared, kind):
    """A sweep large enough (>= PARALLEL_MIN_ROWS pairs) to take the threaded fused kernel unpatched."""
    from tabular import _kernels

    S, A, K = 16_500, 4, 5
    assert S * A >= _kernels.PARALLEL_MIN_ROWS
    sparse, _, (cols, probs) = fixed_successor_mdp(S, A, K, 3, shared, seed=7)
    rng = np.random.default_rng(1)
    Q = np.round(rng.random((S, A)), 1)
    pi = rng.dirichlet(np.ones(A), size=S)
    g = rr.wang(0.75)
    np.testing.assert_allclose(
        ramu_bellman(sparse, Q, pi, g, kind),
        reference_sweep(sparse, cols, probs, (pi * Q).sum(1), g, kind),
        rtol=0,
        atol=1e-12,
    )


def test_sparse_sweep_without_a_table_takes_the_reference_path():
    """K = 25 models: no risk table fits, so the sparse sweep falls back to ramu_ref (and stays correct)."""
    from tabular.bellman import risk_table

    S, A, K = 4, 2, 25
    sparse, dense, (cols, probs) = fixed_successor_mdp(S, A, K, 3, False, seed=3, dense=True)
    g = rr.wang(0.75)
    assert risk_table(sparse, g) is None
    rng = np.random.default_rng(0)
    Q, pi = rng.normal(size=(S, A)), rng.dirichlet(np.ones(A), size=S)
    for kind in ("cost", "reward"):
        expected = reference_sweep(sparse, cols, probs, (pi * Q).sum(1), g, kind)
        np.testing.assert_allclose(ramu_bellman(sparse, Q, pi, g, kind), expected, rtol=0, atol=1e-12)
        np.testing.assert_allclose(ramu_bellman(dense, Q, pi, g, kind), expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("sparse", [True, False])
def test_fused_validation_agrees_with_the_full_checks(sparse):
    """The one-pass check-and-value kernel accepts exactly what check_q / check_policy accept: other
    dtypes and layouts give the same sweep, borderline row sums are decided by check_simplex, bad entries
    raise the usual errors."""
    mdp, dense, _ = fixed_successor_mdp(30, 3, 4, 3, True, seed=5, dense=True)
    mdp = mdp if sparse else dense
    g = rr.wang(0.75)
    rng = np.random.default_rng(2)
    Q, pi = rng.normal(size=(30, 3)), rng.dirichlet(np.ones(3), size=30)
    ref = ramu_bellman(mdp, Q, pi, g, "cost")
    for Q_alt, pi_alt in [(np.asfortranarray(Q), pi), (Q, np.asfortranarray(pi)), (Q.tolist(), pi.tolist())]:
        # The fallback forms V with numpy (another summation order): equal up to rounding.
        np.testing.assert_allclose(ramu_bellman(mdp, Q_alt, pi_alt, g, "cost"), ref, rtol=0, atol=1e-13)
    Q_int = np.arange(90).reshape(30, 3)
    np.testing.assert_allclose(
        ramu_bellman(mdp, Q_int, pi, g, "cost"),
        ramu_bellman(mdp, Q_int.astype(float), pi, g, "cost"),
        rtol=1e-14,
    )
    np.testing.assert_array_equal(
        ramu_bellman_optimal(mdp, Q_int, g, "reward"),
        ramu_bellman_optimal(mdp, Q_int.astype(float), g, "reward"),
    )
    edge = pi.copy()
    edge[4] = [0.5, 0.5 + 0.999 * mdp.atol, 0.0]  # within atol: accepted
    np.testing.assert_allclose(
        ramu_bellman(mdp, Q, edge, g, "cost"), ramu_bellman(mdp, Q, np.asfortranarray(edge), g, "cost")
    )
    bad = edge.copy()
    bad[4, 1] += 2 * mdp.atol
    with pytest.raises(ValueError, match=r"policy \(rows policy\[s, :\]\) must sum to one"):
        ramu_bellman(mdp, Q, bad, g, "cost")
    neg = pi.copy()
    neg[3] = [1.5, -0.5, 0.0]
    with pytest.raises(ValueError, match="policy .* has negative entries"):
        ramu_bellman(mdp, Q, neg, g, "cost")
    for value_ in (np.nan, np.inf):
        Q_bad = Q.copy()
        Q_bad[29, 2] = value_
        with pytest.raises(ValueError, match="Q contains NaN or infinite"):
            ramu_bellman(mdp, Q_bad, pi, g, "cost")
        with pytest.raises(ValueError, match="Q contains NaN or infinite"):
            ramu_bellman_optimal(mdp, Q_bad, g, "reward")
        pi_bad = pi.copy()
        pi_bad[0, 0] = value_
        with pytest.raises(ValueError, match="policy contains NaN or infinite"):
            ramu_bellman(mdp, Q, pi_bad, g, "cost")


def test_sparse_model_risk_refuses_a_wrong_length_V():
    from tabular.bellman import model_risk, ramu_backup

    sparse, _, _ = fixed_successor_mdp(5, 2, 3, 2, True, seed=0)
    for fn in (model_risk, ramu_backup):
        with pytest.raises(ValueError, match=r"V must have shape \(S,\) = \(5,\)"):
            fn(sparse, np.zeros(4), rr.wang(0.75), "cost")
