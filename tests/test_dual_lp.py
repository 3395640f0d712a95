"""LP checks of the dual representation (Lemma 2) and of the robust-MDP equivalence (Lemma 1, Theorem 1,
Corollary 1).

Expected values come from linear programs (`tabular.robust_lp`, HiGHS) or from plain-numpy forms written
here, never from the sorting path under test (`ramu_ref.risk`, `envelope_maximizer`, `tabular.bellman`).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import OptimizeResult

import ramu_ref
from ramu_ref import Distortion
from tabular import robust_lp
from tabular.bellman import ramu_bellman, ramu_bellman_optimal
from tabular.mdp import UncertainMDP
from tabular.robust_lp import envelope_lp, robust_bellman_lp

KINDS = ("cost", "reward")
FEAS_ATOL = 1e-9  # the same tolerance in_envelope uses by default
LP_RTOL = 1e-7  # HiGHS optima are accurate to ~1e-9 of the problem's scale

# Every concave family with a hypothesis-drawn parameter from its coherent range.
FAMILIES: dict[str, st.SearchStrategy[Distortion]] = {
    "expectation": st.just(ramu_ref.expectation()),
    "cvar": st.floats(0.02, 1.0).map(ramu_ref.cvar),
    "wang": st.floats(0.0, 3.0).map(ramu_ref.wang),
    "dual_power": st.floats(1.0, 8.0).map(ramu_ref.dual_power),
    "proportional_hazard": st.floats(0.05, 1.0).map(ramu_ref.proportional_hazard),
}
any_concave = st.one_of(*FAMILIES.values())


def examples(n: int) -> int:
    """n examples under the "ci" profile (60), scaled up by the "thorough" one: LPs are slow."""
    return max(1, round(n * settings.default.max_examples / 60))


def close(actual: np.ndarray | float, expected: np.ndarray | float, scale: float) -> None:
    """|actual - expected| <= LP_RTOL * max(1, scale), elementwise."""
    np.testing.assert_allclose(actual, expected, rtol=0, atol=LP_RTOL * max(1.0, scale))


# ---------------------------------------------------------------------------------------------
# Independent core membership (own subset enumeration; not ramu_ref.in_envelope)
# ---------------------------------------------------------------------------------------------


def nonempty_subsets(K: int) -> list[tuple[int, ...]]:
    return [A for r in range(1, K + 1) for A in itertools.combinations(range(K), r)]


def core_slack(beta: np.ndarray, mu: np.ndarray, g: Distortion) -> float:
    """Worst violation of U = core(g o mu): max of -beta_k, |sum beta - 1|, beta(A) - g(mu(A)) over all A."""
    caps = [float(g.g(min(mu[list(A)].sum(), 1.0))) for A in nonempty_subsets(len(mu))]
    excess = [beta[list(A)].sum() - cap for A, cap in zip(nonempty_subsets(len(mu)), caps, strict=True)]
    return max(-beta.min(), abs(beta.sum() - 1.0), max(excess))


def in_core(beta: np.ndarray, mu: np.ndarray, g: Distortion, atol: float = FEAS_ATOL) -> bool:
    return core_slack(beta, mu, g) <= atol


# ---------------------------------------------------------------------------------------------
# Strategies
# ---------------------------------------------------------------------------------------------


@st.composite
def outcome_spaces(draw: st.DrawFn, max_k: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """(z (K,), mu (K,)): small integers give ties, exact zeros give zero-probability atoms."""
    K = draw(st.integers(1, max_k))
    value = st.one_of(st.integers(-3, 3).map(float), st.floats(-10.0, 10.0))
    z = np.array(draw(st.lists(value, min_size=K, max_size=K)))
    w = np.array(draw(st.lists(st.one_of(st.just(0.0), st.floats(1e-3, 1.0)), min_size=K, max_size=K)))
    if w.sum() == 0.0:
        w[draw(st.integers(0, K - 1))] = 1.0
    return z, w / w.sum()


def random_simplex(rng: np.random.Generator, shape: tuple[int, ...], keep: float) -> np.ndarray:
    """Random rows on the simplex along the last axis; each entry is zero with probability ~1 - keep."""
    mask = rng.random(shape) < keep
    # Guarantee one live entry per row.
    np.put_along_axis(mask, rng.integers(0, shape[-1], shape[:-1] + (1,)), True, axis=-1)
    w = rng.gamma(0.7, size=shape) * mask + 1e-300 * mask  # gamma draws can underflow to 0
    return w / w.sum(axis=-1, keepdims=True)


@dataclass(frozen=True)
class Case:
    """A random dense RAMU MDP plus an operand: P (K, S, A, S), Q (S, A), pi (S, A)."""

    mdp: UncertainMDP
    P: np.ndarray
    Q: np.ndarray
    pi: np.ndarray


@st.composite
def cases(draw: st.DrawFn) -> Case:
    K, S, A = draw(st.integers(1, 5)), draw(st.integers(2, 6)), draw(st.integers(1, 3))
    gamma = draw(st.floats(0.0, 0.99, exclude_max=True))
    shared_mu = draw(st.booleans())
    keep = draw(st.sampled_from([0.3, 0.6, 1.0]))  # 0.3: sparse-ish transition rows
    q_scale = draw(st.sampled_from([1.0, 10.0, 100.0]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    P = random_simplex(rng, (K, S, A, S), keep)
    mu = random_simplex(rng, (K,) if shared_mu else (S, A, K), draw(st.sampled_from([0.5, 1.0])))
    mdp = UncertainMDP(P, mu, rng.normal(size=(S, A)), rng.uniform(0.0, 1.0, (S, A)), gamma,
                       random_simplex(rng, (S,), 1.0))
    pi = random_simplex(rng, (S, A), 0.5)  # keep = 0.5: some deterministic rows
    return Case(mdp, P, rng.normal(scale=q_scale, size=(S, A)), pi)


def sparse_twin(case: Case) -> UncertainMDP:
    """The same MDP with each model as a scipy.sparse (S*A, S) matrix (row s*A + a = P_k(. | s, a))."""
    K, S, A, _ = case.P.shape
    m = case.mdp
    models = [sp.csr_array(case.P[k].reshape(S * A, S)) for k in range(K)]
    return UncertainMDP(models, m.mu, m.reward, m.cost, m.gamma, m.d0)


# ---------------------------------------------------------------------------------------------
# Plain-numpy forms of the operators
# ---------------------------------------------------------------------------------------------


def standard_bellman(Pk: np.ndarray, signal: np.ndarray, gamma: float, V: np.ndarray) -> np.ndarray:
    """(T_{P_k} Q)(s, a) = signal(s, a) + gamma * sum_s' P_k(s' | s, a) V(s'): (S, A)."""
    return signal + gamma * np.einsum("sat,t->sa", Pk, V)


def next_values(Q: np.ndarray, pi: np.ndarray | None, kind: str) -> np.ndarray:
    if pi is None:
        return Q.max(axis=1) if kind == "reward" else Q.min(axis=1)
    return np.einsum("sa,sa->s", pi, Q)


def lemma1_form(case: Case, g: Distortion, kind: str, pi: np.ndarray | None) -> np.ndarray:
    """Lemma 1: rho_{k ~ mu_{s,a}}((T_{P_k} Q)(s, a)) (rho+ for rewards), from per-model Bellman backups."""
    m = case.mdp
    signal = m.cost if kind == "cost" else m.reward
    V = next_values(case.Q, pi, kind)
    TQ = np.stack([standard_bellman(Pk, signal, m.gamma, V) for Pk in case.P], axis=-1)  # (S, A, K)
    mu = np.broadcast_to(m.mu_sak, TQ.shape)
    return ramu_ref.risk(TQ, mu, g) if kind == "cost" else ramu_ref.risk_plus(TQ, mu, g)


def theorem1_form(case: Case, g: Distortion, kind: str, pi: np.ndarray | None) -> np.ndarray:
    """Theorem 1: signal + gamma * max_{beta in U_{s,a}} sum_k beta_k (P_k V)(s, a) (min for rewards)."""
    m = case.mdp
    signal = m.cost if kind == "cost" else m.reward
    PV = np.einsum("ksat,t->sak", case.P, next_values(case.Q, pi, kind))
    sense = "max" if kind == "cost" else "min"
    S, A = signal.shape
    env = np.array([[envelope_lp(PV[s, a], m.mu_sak[s, a], g, sense)[0] for a in range(A)] for s in range(S)])
    return signal + m.gamma * env


def scale_of(case: Case) -> float:
    return float(max(np.abs(case.Q).max(), np.abs(case.mdp.reward).max(), 1.0))


# ---------------------------------------------------------------------------------------------
# Anchors: the LP oracle itself on known values
# ---------------------------------------------------------------------------------------------


def test_envelope_lp_known_values() -> None:
    z = np.array([4.0, -1.0, 2.0, 7.0])
    assert envelope_lp(z, None, ramu_ref.expectation())[0] == pytest.approx(3.0, abs=1e-9)
    # CVaR_0.5 of 4 equally likely costs: mean of the worst two; the min: mean of the lowest two.
    assert envelope_lp(z, None, ramu_ref.cvar(0.5))[0] == pytest.approx(5.5, abs=1e-9)
    assert envelope_lp(z, None, ramu_ref.cvar(0.5), "min")[0] == pytest.approx(0.5, abs=1e-9)
    opt, beta = envelope_lp(z, None, ramu_ref.cvar(0.25))
    assert opt == pytest.approx(7.0, abs=1e-9)
    np.testing.assert_allclose(beta, [0, 0, 0, 1], atol=1e-9)
    assert envelope_lp(np.array([3.5]), np.array([1.0]), ramu_ref.wang(2.0))[0] == pytest.approx(3.5)


def test_robust_lp_risk_neutral_is_mean_model_bellman() -> None:
    """With g(u) = u the uncertainty set is the single mean model sum_k mu_k P_k."""
    rng = np.random.default_rng(3)
    K, S, A = 3, 4, 2
    P = random_simplex(rng, (K, S, A, S), 0.6)
    mu = random_simplex(rng, (S, A, K), 1.0)
    mdp = UncertainMDP(P, mu, rng.normal(size=(S, A)), rng.random((S, A)), 0.9, np.full(S, 1 / S))
    Q, pi = rng.normal(size=(S, A)), random_simplex(rng, (S, A), 1.0)
    mean_model = np.einsum("sak,ksat->sat", mu, P)
    for kind, signal in (("cost", mdp.cost), ("reward", mdp.reward)):
        expected = standard_bellman(mean_model, signal, 0.9, next_values(Q, pi, kind))
        close(robust_bellman_lp(mdp, Q, pi, ramu_ref.expectation(), kind), expected, 1.0)


# ---------------------------------------------------------------------------------------------
# Lemma 2: dual representation
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("family", FAMILIES)
@settings(max_examples=examples(25))
@given(data=st.data())
def test_lemma2_risk_equals_lp_envelope(family: str, data: st.DataObject) -> None:
    g = data.draw(FAMILIES[family], label="g")
    z, mu = data.draw(outcome_spaces(), label="(z, mu)")
    scale = float(np.abs(z).max())
    lp_max, beta_max = envelope_lp(z, mu, g, "max")
    lp_min, beta_min = envelope_lp(z, mu, g, "min")
    # The LP's own solutions are feasible and attain its optimum.
    assert in_core(beta_max, mu, g, 1e-8) and in_core(beta_min, mu, g, 1e-8)
    close(beta_max @ z, lp_max, scale)
    close(ramu_ref.risk(z, mu, g), lp_max, scale)
    close(ramu_ref.risk_plus(z, mu, g), lp_min, scale)
    for kind, lp_opt in (("cost", lp_max), ("reward", lp_min)):
        beta = ramu_ref.envelope_maximizer(z, mu, g, kind)
        assert in_core(beta, mu, g), f"greedy beta violates the core by {core_slack(beta, mu, g):.3g}"
        close(beta @ z, lp_opt, scale)


@settings(max_examples=examples(60))
@given(g=any_concave, space=outcome_spaces(max_k=6), data=st.data())
def test_in_envelope_agrees_with_subset_enumeration(g: Distortion, space, data: st.DataObject) -> None:
    _, mu = space
    K = mu.shape[0]
    # Greedy vertices of the core, one per random ordering of the K outcomes (values = distinct ranks).
    orders = data.draw(st.lists(st.permutations(range(K)), min_size=1, max_size=4), label="orders")
    vertices = np.array([ramu_ref.envelope_maximizer(np.array(o, float), mu, g) for o in orders])
    w = np.array(data.draw(st.lists(st.floats(1e-3, 1.0), min_size=len(orders), max_size=len(orders))))
    inside = (w / w.sum()) @ vertices
    assert in_core(inside, mu, g), "convex combinations of core vertices must lie in the core"
    assert bool(ramu_ref.in_envelope(inside, mu, g)) is True
    i, j = data.draw(st.integers(0, K - 1), label="i"), data.draw(st.integers(0, K - 1), label="j")
    step = data.draw(st.floats(1e-4, 1.0), label="step")
    moved = inside.copy()
    moved[i] += step
    moved[j] -= step  # still sums to one; leaves the core when it breaks a subset cap or goes negative
    assert bool(ramu_ref.in_envelope(moved, mu, g)) == in_core(moved, mu, g)
    scaled = inside * (1.0 + step)  # off the simplex: outside
    assert not in_core(scaled, mu, g)
    assert bool(ramu_ref.in_envelope(scaled, mu, g)) is False


def test_in_envelope_rejects_a_point_mass_above_its_cap() -> None:
    mu = np.array([0.2, 0.3, 0.5])
    g = ramu_ref.wang(0.75)
    beta = np.array([1.0, 0.0, 0.0])  # beta({0}) = 1 > g(0.2)
    assert not in_core(beta, mu, g)
    assert not ramu_ref.in_envelope(beta, mu, g)


# ---------------------------------------------------------------------------------------------
# Lemma 1 / Theorem 1 / Corollary 1 on random MDPs
# ---------------------------------------------------------------------------------------------


@settings(max_examples=examples(25))
@given(case=cases(), g=any_concave)
def test_ramu_bellman_equals_robust_lp_and_lemma1(case: Case, g: Distortion) -> None:
    for kind in KINDS:
        lp = robust_bellman_lp(case.mdp, case.Q, case.pi, g, kind)
        assert lp.shape == case.Q.shape
        close(lp, lemma1_form(case, g, kind, case.pi), scale_of(case))
        close(lp, theorem1_form(case, g, kind, case.pi), scale_of(case))
        close(ramu_bellman(case.mdp, case.Q, case.pi, g, kind), lp, scale_of(case))


@settings(max_examples=examples(20))
@given(case=cases(), g=any_concave)
def test_optimal_control_operator_equals_robust_lp(case: Case, g: Distortion) -> None:
    for kind in KINDS:
        lp = robust_bellman_lp(case.mdp, case.Q, None, g, kind)
        close(lp, lemma1_form(case, g, kind, None), scale_of(case))
        close(ramu_bellman_optimal(case.mdp, case.Q, g, kind), lp, scale_of(case))


@settings(max_examples=examples(20))
@given(case=cases(), g=any_concave, optimal=st.booleans())
def test_sparse_mdp_matches_dense(case: Case, g: Distortion, optimal: bool) -> None:
    sparse = sparse_twin(case)
    assert sparse.is_sparse and not case.mdp.is_sparse
    pi = None if optimal else case.pi
    for kind in KINDS:
        dense_lp = robust_bellman_lp(case.mdp, case.Q, pi, g, kind)
        sparse_lp = robust_bellman_lp(sparse, case.Q, pi, g, kind)
        close(sparse_lp, dense_lp, scale_of(case))
        close(sparse_lp, lemma1_form(case, g, kind, pi), scale_of(case))
        sweep = (ramu_bellman_optimal(sparse, case.Q, g, kind) if optimal
                 else ramu_bellman(sparse, case.Q, case.pi, g, kind))
        close(sweep, sparse_lp, scale_of(case))


@settings(max_examples=examples(15))
@given(case=cases(), g=any_concave, seed=st.integers(0, 2**16), m=st.integers(0, 8))
def test_pairs_subsample_matches_full_operator(case: Case, g: Distortion, seed: int, m: int) -> None:
    S, A = case.Q.shape
    rng = np.random.default_rng(seed)
    pairs = np.column_stack([rng.integers(0, S, m), rng.integers(0, A, m)])
    for mdp in (case.mdp, sparse_twin(case)):
        full = robust_bellman_lp(mdp, case.Q, case.pi, g, "cost")
        sub = robust_bellman_lp(mdp, case.Q, case.pi, g, "cost", pairs=pairs)
        assert sub.shape == (m,)
        close(sub, full[pairs[:, 0], pairs[:, 1]], scale_of(case))


# ---------------------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------------------


def small_mdp(K: int = 2, S: int = 3, A: int = 2) -> UncertainMDP:
    rng = np.random.default_rng(0)
    return UncertainMDP(random_simplex(rng, (K, S, A, S), 1.0), np.full(K, 1 / K), np.zeros((S, A)),
                        np.ones((S, A)), 0.9, np.full(S, 1 / S))


def test_robust_lp_rejects_bad_input() -> None:
    mdp = small_mdp()
    Q, pi, g = np.zeros((3, 2)), np.full((3, 2), 0.5), ramu_ref.wang(0.75)
    square = ramu_ref.distortion(lambda u: u**2, "square")
    with pytest.raises(ValueError, match="concave"):
        robust_bellman_lp(mdp, Q, pi, square, "cost")
    with pytest.raises(ValueError, match="concave"):
        robust_bellman_lp(mdp, Q, None, ramu_ref.distortion(lambda u: u**3, "cube"), "reward")
    with pytest.raises(ValueError, match="Q must have shape"):
        robust_bellman_lp(mdp, np.zeros((2, 3)), pi, g, "cost")
    with pytest.raises(ValueError, match="Q contains NaN"):
        robust_bellman_lp(mdp, np.full((3, 2), np.nan), pi, g, "cost")
    with pytest.raises(ValueError, match="kind"):
        robust_bellman_lp(mdp, Q, pi, g, "costs")
    with pytest.raises(ValueError, match="policy"):
        robust_bellman_lp(mdp, Q, np.ones((3, 2)), g, "cost")
    with pytest.raises(ValueError, match="policy must have shape"):
        robust_bellman_lp(mdp, Q, np.full((3, 3), 1 / 3), g, "cost")
    with pytest.raises(ValueError, match="Distortion"):
        robust_bellman_lp(mdp, Q, pi, lambda u: u, "cost")
    with pytest.raises(ValueError, match="UncertainMDP"):
        robust_bellman_lp("mdp", Q, pi, g, "cost")


@pytest.mark.parametrize(
    "pairs, match",
    [
        (np.array([[0, 0, 0]]), r"shape \(M, 2\)"),
        (np.array([0, 1]), r"shape \(M, 2\)"),
        (np.array([[0.0, 1.0]]), "integer"),
        (np.array([[True, False]]), "integer"),
        (np.array([[3, 0]]), "outside"),
        (np.array([[0, 2]]), "outside"),
        (np.array([[-1, 0]]), "outside"),
    ],
)
def test_robust_lp_rejects_bad_pairs(pairs: np.ndarray, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        robust_bellman_lp(small_mdp(), np.zeros((3, 2)), None, ramu_ref.cvar(0.5), "cost", pairs=pairs)


def test_robust_lp_refuses_too_many_models() -> None:
    mdp = small_mdp(K=robust_lp.MAX_LP_MODELS + 1, S=1, A=1)
    with pytest.raises(ValueError, match="exceeds the limit"):
        robust_bellman_lp(mdp, np.zeros((1, 1)), None, ramu_ref.wang(0.75), "cost")


def test_envelope_lp_rejects_bad_input() -> None:
    g = ramu_ref.wang(0.75)
    with pytest.raises(ValueError, match="sense"):
        envelope_lp(np.zeros(3), None, g, "maximum")
    with pytest.raises(ValueError, match="exceeds the limit"):
        envelope_lp(np.zeros(robust_lp.MAX_ENVELOPE_K + 1), None, g)
    with pytest.raises(ValueError, match="probs must have shape"):
        envelope_lp(np.zeros(3), np.full(2, 0.5), g)
    with pytest.raises(ValueError, match="probs"):
        envelope_lp(np.zeros(2), np.array([0.7, 0.7]), g)
    with pytest.raises(ValueError, match="concave"):
        envelope_lp(np.zeros(2), None, ramu_ref.distortion(np.square, "sq"))
    with pytest.raises(ValueError, match="values"):
        envelope_lp(np.array([1.0, np.inf]), None, g)


def test_failed_lp_raises_runtime_error(monkeypatch: pytest.MonkeyPatch) -> None:
    def failing(*args, **kwargs) -> OptimizeResult:
        return OptimizeResult(status=2, message="The problem is infeasible.", x=None, fun=None)

    monkeypatch.setattr(robust_lp, "linprog", failing)
    with pytest.raises(RuntimeError, match="linprog failed"):
        robust_bellman_lp(small_mdp(), np.zeros((3, 2)), None, ramu_ref.wang(0.75), "cost")
    with pytest.raises(RuntimeError, match="linprog failed"):
        envelope_lp(np.zeros(2), None, ramu_ref.wang(0.75))
