"""MPO E-step temperature, decoupled KL M-step, and action penalty (docs/deep.md, *The algorithm as implemented*)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.optimize import minimize_scalar
from scipy.special import logsumexp

from deep.agent import mpo
from deep.agent.networks import GaussianPolicy
from deep.config import Hyperparameters


def dual(eta: float, q: np.ndarray, eps: float) -> float:
    """g(eta) = eta eps + eta mean_b [logsumexp_i(q_bi / eta) - log N], q: (N, B), float64."""
    return eta * eps + eta * float(np.mean(logsumexp(q / eta, axis=0) - math.log(q.shape[0])))


@pytest.mark.parametrize("scale", [0.01, 1.0, 100.0])
@pytest.mark.parametrize("eps", [0.1, 1e-3])
def test_solved_temperature_meets_the_kl_bound(scale, eps):
    q = torch.randn(20, 64, generator=torch.Generator().manual_seed(0)) * scale
    log_eta = mpo.solve_temperature(q[None], torch.tensor([eps]), torch.zeros(1))  # cold start
    _, kl = mpo.weights_and_kl(q[None], log_eta)
    assert abs(float(kl[0]) - eps) < 1e-3 * eps  # optimality: g'(eta) = eps - KL = 0
    # The same minimiser as an independent float64 scalar solve of the dual.
    qn = q.double().numpy()
    ref = minimize_scalar(lambda u: dual(math.exp(u), qn, eps), bounds=(-20, 10), method="bounded",
                          options={"xatol": 1e-10})  # fmt: skip
    assert abs(float(log_eta[0]) - ref.x) < 1e-3


def test_temperature_solves_several_objectives_at_once_and_warm_starts():
    g = torch.Generator().manual_seed(1)
    q = torch.stack([torch.randn(20, 32, generator=g), 5 * torch.randn(20, 32, generator=g)])
    eps = torch.tensor([0.1, 0.01])
    cold = mpo.solve_temperature(q, eps, torch.zeros(2))
    _, kl = mpo.weights_and_kl(q, cold)
    torch.testing.assert_close(kl, eps, rtol=1e-3, atol=0)
    warm = mpo.solve_temperature(q, eps, cold + 0.05, iterations=3)
    torch.testing.assert_close(warm, cold, rtol=0, atol=1e-4)


def test_inactive_constraint_gives_uniform_weights():
    q = torch.zeros(1, 20, 8)  # all actions equal: KL = 0 < eps for every eta
    log_eta = mpo.solve_temperature(q, torch.tensor([1e-3]), torch.zeros(1))
    w, kl = mpo.weights_and_kl(q, log_eta)
    assert float(log_eta[0]) < -15 and float(kl[0]) == pytest.approx(0.0, abs=1e-6)
    torch.testing.assert_close(w, torch.full_like(w, 1 / 20))


def test_action_penalty():
    a = torch.tensor([[0.5, -0.2], [1.5, 0.0], [-3.0, 2.0]])
    torch.testing.assert_close(mpo.action_penalty(a), torch.tensor([0.0, -0.5, -math.sqrt(4.0 + 1.0)]))


def test_decoupled_kl_matches_closed_form_gaussian_kl():
    g = torch.Generator().manual_seed(2)
    mt, st = torch.randn(5, 3, generator=g), torch.rand(5, 3, generator=g) + 0.2
    m, s = torch.randn(5, 3, generator=g), torch.rand(5, 3, generator=g) + 0.2
    kl_mean, kl_std = mpo.decoupled_kl(mt, st, m, s)
    dist = torch.distributions.Normal
    torch.testing.assert_close(kl_mean, torch.distributions.kl_divergence(dist(mt, st), dist(m, st)).mean(0))
    torch.testing.assert_close(kl_std, torch.distributions.kl_divergence(dist(mt, st), dist(mt, s)).mean(0))


def m_step_run(updates: int, constrained: bool, mean_bias: float = 0.0, q_fn=None, lr: float = 1e-4):
    """M-step only, on a fixed batch, against a frozen target policy; returns per-update KLs, means."""
    torch.manual_seed(0)
    obs_dim, action_dim, n, b = 4, 2, 20, 64
    policy = GaussianPolicy(obs_dim, action_dim, hidden=32)
    with torch.no_grad():
        policy.net.output.bias[..., :action_dim] += mean_bias
    target = GaussianPolicy(obs_dim, action_dim, hidden=32)
    target.load_state_dict(policy.state_dict())
    hp = Hyperparameters()
    log_alphas = torch.tensor([[hp.init_log_alpha_mean] * action_dim, [hp.init_log_alpha_std] * action_dim])
    log_alphas.requires_grad_(True)
    opt = torch.optim.Adam([{"params": policy.parameters(), "lr": lr}, {"params": [log_alphas], "lr": hp.dual_learning_rate}])
    bounds = torch.tensor([[hp.eps_mean / action_dim], [hp.eps_std / action_dim]])
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(b, obs_dim, generator=g)
    with torch.no_grad():
        mean_t, std_t = target(obs)
    actions = mean_t + std_t * torch.randn(n, b, action_dim, generator=g)
    q = q_fn(actions) if q_fn is not None else actions.sum(-1)  # prefers large actions
    e_step_q = torch.stack([q, mpo.action_penalty(actions)])
    log_eta = mpo.solve_temperature(e_step_q, torch.tensor([0.1, 1e-3]), torch.zeros(2))
    weights = mpo.weights_and_kl(e_step_q, log_eta)[0].mean(0)
    history = []
    for _ in range(updates):
        mean, std = policy(obs)
        alphas = log_alphas if constrained else torch.full_like(log_alphas, -30.0)
        loss, dual_loss, diag = mpo.m_step_losses(actions, weights, mean_t, std_t, mean, std, alphas, bounds)
        opt.zero_grad()
        (loss + dual_loss).backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 0.5)
        opt.step()
        history.append((diag["kl_mean"].clone(), diag["kl_std"].clone(), mean.detach().mean(0)))
    return history, bounds


def test_m_step_respects_the_kl_bounds():
    updates = 150
    constrained, bounds = m_step_run(updates, constrained=True)
    free, _ = m_step_run(updates, constrained=False)
    kl_mean_c, kl_std_c = (torch.stack([h[k] for h in constrained]) for k in (0, 1))
    kl_mean_f, kl_std_f = (torch.stack([h[k] for h in free]) for k in (0, 1))
    # Without the duals the weighted ML step leaves the trust region (so the check below can fail) ...
    assert float(kl_mean_f[-1].max()) > 2 * float(bounds[0]) and float(kl_std_f[-1].max()) > 2 * float(bounds[1])
    # ... with them every per-dimension KL stays within its bound at every update.
    assert float(kl_mean_c.max()) <= float(bounds[0])
    assert float(kl_std_c.max()) <= float(bounds[1])


def test_action_penalty_pushes_the_mean_back_inside():
    """Constant objective, policy mean starting at 2: repeated E-steps (from the current policy) and
    M-steps move the mean back into the action box, a bounded step at a time."""
    torch.manual_seed(0)
    hp = Hyperparameters()
    obs_dim, action_dim, n, b = 4, 1, 20, 64
    policy = GaussianPolicy(obs_dim, action_dim, hidden=32)
    with torch.no_grad():
        policy.net.output.bias[..., :action_dim] += 2.0
    # Weak initial duals: the E-step's bounded tilt, not the trust region, sets the pace here.
    log_alphas = torch.tensor([[-5.0], [hp.init_log_alpha_std]], requires_grad=True)
    opt = torch.optim.Adam([{"params": policy.parameters(), "lr": 1e-3}, {"params": [log_alphas], "lr": 1e-2}])
    bounds = torch.tensor([[hp.eps_mean], [hp.eps_std]])
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(b, obs_dim, generator=g)
    means = []
    for _ in range(200):
        with torch.no_grad():
            mean_t, std_t = policy(obs)  # the target is the current policy (a hard target update)
        actions = mean_t + std_t * torch.randn(n, b, action_dim, generator=g)
        e_step_q = torch.stack([torch.zeros(n, b), mpo.action_penalty(actions)])
        log_eta = mpo.solve_temperature(e_step_q, torch.tensor([hp.eps_kl, hp.eps_penalty]), torch.zeros(2))
        weights = mpo.weights_and_kl(e_step_q, log_eta)[0].mean(0)
        for _ in range(5):
            mean, std = policy(obs)
            loss, dual_loss, _ = mpo.m_step_losses(actions, weights, mean_t, std_t, mean, std, log_alphas, bounds)
            opt.zero_grad()
            (loss + dual_loss).backward()
            opt.step()
        means.append(float(mean_t.mean()))
    assert means[0] > 1.9
    assert means[-1] <= 1.0 and means[-1] >= -1.0
