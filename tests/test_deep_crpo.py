"""CRPO switching (docs/deep.md, *The algorithm as implemented*): the branch flips exactly at the budget."""

from __future__ import annotations

import pytest
import torch
from test_deep_helpers import OBS_DIM, random_batch, small_hp, small_learner

from deep.agent import crpo
from deep.agent.update import METRICS, losses, sample_noise
from deep.config import discounted_budget


def test_discounted_budget():
    assert discounted_budget(100.0, 1000, 0.99) == pytest.approx(10.0)


@pytest.mark.parametrize("offset, branch", [(-1e-3, False), (0.0, False), (1e-3, True), (5.0, True)])
def test_branch_flips_exactly_at_the_budget(offset, branch):
    g = torch.Generator().manual_seed(0)
    q_reward = torch.randn(20, 64, generator=g)
    noise = torch.randn(20, 64, generator=g)
    q_cost = 10.0 + offset + (noise - noise.mean())  # batch estimate = 10 + offset exactly (float32)
    q, cost_branch, estimate = crpo.select_objective(q_reward, q_cost, budget=10.0)
    assert bool(cost_branch) is branch  # strict: equal to the budget stays on the reward
    torch.testing.assert_close(q, -q_cost if branch else q_reward)
    assert float(estimate) == pytest.approx(10.0 + offset, abs=1e-5)


def test_unconstrained_mpo_never_switches():
    q_reward, q_cost = torch.zeros(20, 8), torch.full((20, 8), 50.0)
    q, cost_branch, _ = crpo.select_objective(q_reward, q_cost, budget=10.0, constrained=False)
    assert not bool(cost_branch) and torch.equal(q, q_reward)


def set_constant_cost(learner, value: float) -> None:
    """Make the target cost critics output ``value`` everywhere (zero last-layer weights)."""
    out = learner.nets.target_critics.net.output
    with torch.no_grad():
        out.weight[2:].zero_()
        out.bias[2:].fill_(value)


@pytest.mark.parametrize("algo", ["ramu", "safe"])
def test_update_takes_the_cost_branch_when_the_estimate_exceeds_the_budget(algo):
    hp = small_hp()
    index = METRICS.index("cost_branch")
    taken = {}
    for value in (9.99, 10.01):
        learner = small_learner(algo, hp=hp, budget=10.0)
        set_constant_cost(learner, value)
        noise = sample_noise(learner.spec, hp, OBS_DIM, 2, torch.Generator().manual_seed(0))
        _, _, metrics = losses(learner.nets, learner.state(), random_batch(hp.batch_size), noise, learner.spec, hp)
        assert float(metrics[METRICS.index("constraint_estimate")]) == pytest.approx(value, abs=1e-4)
        taken[value] = float(metrics[index])
    assert taken == {9.99: 0.0, 10.01: 1.0}


def test_cost_branch_changes_the_policy_gradient():
    """Same batch and noise: the policy loss under the cost branch differs from the reward branch."""
    hp = small_hp()
    results = []
    for value in (0.0, 50.0):
        learner = small_learner("safe", hp=hp)
        set_constant_cost(learner, value)
        noise = sample_noise(learner.spec, hp, OBS_DIM, 2, torch.Generator().manual_seed(0))
        _, _, metrics = losses(learner.nets, learner.state(), random_batch(hp.batch_size), noise, learner.spec, hp)
        results.append(float(metrics[METRICS.index("policy_loss")]))
    assert results[0] != pytest.approx(results[1], rel=1e-6)
