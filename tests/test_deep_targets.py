"""RAMU critic targets (docs/deep.md, *The algorithm as implemented*): expected values computed independently."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.stats import norm
from test_deep_helpers import OBS_DIM, random_batch, small_hp, small_learner

from deep.agent.targets import perturbation_factors, perturbed_next_states
from deep.agent.update import Noise, critic_targets, sample_noise

GAMMA = 0.99


def wang_weights(eta: float, n: int) -> np.ndarray:
    """w_i = g((n-i+1)/n) - g((n-i)/n), g(u) = Phi(Phi^-1(u) + eta), written out independently."""
    g = lambda u: 1.0 if u >= 1 else (0.0 if u <= 0 else norm.cdf(norm.ppf(u) + eta))  # noqa: E731
    return np.array([g((n - i + 1) / n) - g((n - i) / n) for i in range(1, n + 1)])


def explicit_targets(learner, batch, noise, reward_weights, cost_weights):
    """Loop over transitions and samples: perturb, act, evaluate twins, sort explicitly, weigh."""
    nets, state = learner.nets, learner.state()
    n, b = noise.factors.shape[:2]
    out = np.zeros((2, b))
    with torch.no_grad():
        for t in range(b):
            values_r, values_c = [], []
            for j in range(n):
                s, s_next = batch.obs[t], batch.next_obs[t]
                perturbed = s + noise.factors[j, t] * (s_next - s)
                x = ((perturbed - state.obs_mean) / state.obs_std)[None]
                mean, std = nets.target_policy(x)
                a = (mean + std * noise.next_action[j * b + t]).clamp(-1, 1)
                q = nets.target_critics(x, a)[:, :, 0]  # (objective, twin)
                values_r.append(float(q[0].min()))
                values_c.append(float(q[1].max()))
            z_r, z_c = sorted(values_r), sorted(values_c)  # ascending
            rho_plus = sum(w * z for w, z in zip(reward_weights, z_r[::-1]))  # rho+ = -rho(-Z)
            rho = sum(w * z for w, z in zip(cost_weights, z_c))
            not_done = float(batch.not_done[t])
            out[0, t] = float(batch.reward[t]) + GAMMA * not_done * rho_plus
            out[1, t] = float(batch.cost[t]) + GAMMA * not_done * rho
    return out


def make_case(algo="ramu", seed=0, **spec):
    hp = small_hp(batch_size=6, action_samples=4)
    learner = small_learner(algo, seed=seed, hp=hp, **spec)
    # Non-trivial normaliser, so a perturbation applied after normalising would be caught.
    learner.set_normalizers(np.array([0.5, -1.0, 2.0]), np.array([2.0, 0.5, 3.0]), np.ones(2))
    batch = random_batch(hp.batch_size, seed)
    noise = sample_noise(learner.spec, hp, OBS_DIM, 2, torch.Generator().manual_seed(seed + 1))
    return learner, hp, batch, noise


@pytest.mark.parametrize("eta", [0.75, 2.0])
def test_ramu_target_equals_sorted_weighted_values(eta):
    learner, hp, batch, noise = make_case(risk_reward=f"wang:{eta}", risk_cost=f"wang:{eta}")
    targets, *_ = critic_targets(learner.nets, learner.state(), batch, noise, hp)
    expected = explicit_targets(learner, batch, noise, wang_weights(eta, 5), wang_weights(eta, 5))
    np.testing.assert_allclose(targets.numpy(), expected, rtol=1e-5, atol=1e-5)


def test_distinct_distortions_for_reward_and_cost():
    learner, hp, batch, noise = make_case(risk_reward="wang:0.3", risk_cost="cvar:0.4")
    targets, *_ = critic_targets(learner.nets, learner.state(), batch, noise, hp)
    cvar_weights = np.diff(np.minimum(np.arange(6) / 5 / 0.4, 1.0))[::-1]  # g((n-i+1)/n) - g((n-i)/n)
    expected = explicit_targets(learner, batch, noise, wang_weights(0.3, 5), cvar_weights)
    np.testing.assert_allclose(targets.numpy(), expected, rtol=1e-5, atol=1e-5)


def test_target_invariant_to_sample_order():
    learner, hp, batch, noise = make_case()
    targets, *_ = critic_targets(learner.nets, learner.state(), batch, noise, hp)
    perm = torch.tensor([3, 0, 4, 2, 1])
    b = hp.batch_size
    next_action = noise.next_action.view(5, b, -1)[perm].reshape(5 * b, -1)
    permuted = Noise(noise.factors[perm], next_action, noise.action)
    targets_perm, *_ = critic_targets(learner.nets, learner.state(), batch, permuted, hp)
    torch.testing.assert_close(targets_perm, targets, rtol=0, atol=1e-6)


def test_expectation_variant_is_the_mean():
    learner, hp, batch, noise = make_case("ramu-expectation")
    targets, *_ = critic_targets(learner.nets, learner.state(), batch, noise, hp)
    uniform = np.full(5, 0.2)
    expected = explicit_targets(learner, batch, noise, uniform, uniform)
    np.testing.assert_allclose(targets.numpy(), expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("eps", [0.05, 0.1, 0.2])
def test_perturbation_factors_lie_in_range(eps):
    f = perturbation_factors(5, 2000, 4, eps, torch.Generator().manual_seed(0), torch.device("cpu"))
    assert f.shape == (5, 2000, 4)
    assert float(f.min()) >= 1 - 2 * eps and float(f.max()) <= 1 + 2 * eps
    # They fill the range (uniform): extremes near the ends, mean |x| = eps.
    assert float(f.min()) < 1 - 1.99 * eps and float(f.max()) > 1 + 1.99 * eps
    assert abs(float((f - 1).abs().mean()) - eps) < 0.02 * eps


def test_perturbed_states_formula():
    s, s_next = torch.tensor([[1.0, 2.0]]), torch.tensor([[3.0, 1.0]])
    factors = torch.tensor([[[1.5, 0.5]]])
    torch.testing.assert_close(perturbed_next_states(s, s_next, factors), torch.tensor([[[4.0, 1.5]]]))


def test_eps_zero_gives_observed_states_and_the_ordinary_target():
    learner, hp, batch, noise = make_case(eps=0.0, risk_reward="wang:0.75", risk_cost="wang:0.75")
    assert torch.equal(noise.factors, torch.ones_like(noise.factors))
    perturbed = perturbed_next_states(batch.obs, batch.next_obs, noise.factors)
    assert torch.equal(perturbed, batch.next_obs.expand_as(perturbed))
    # Same target-policy action for all 5 samples: every sample equals the one-sample value.
    b = hp.batch_size
    shared = Noise(noise.factors, noise.next_action[:b].repeat(5, 1), noise.action)
    ramu, *_ = critic_targets(learner.nets, learner.state(), batch, shared, hp)
    safe = small_learner("safe", hp=hp)
    safe.nets.target_policy.load_state_dict(learner.nets.target_policy.state_dict())
    safe.nets.target_critics.load_state_dict(learner.nets.target_critics.state_dict())
    safe.set_normalizers(learner.obs_mean[0].numpy(), learner.obs_std[0].numpy(), np.ones(2))
    one = Noise(noise.factors[:1], noise.next_action[:b], noise.action)
    ordinary, *_ = critic_targets(safe.nets, safe.state(), batch, one, hp)
    torch.testing.assert_close(ramu, ordinary, rtol=1e-6, atol=1e-6)


def test_safe_target_is_one_unperturbed_sample():
    learner, hp, batch, noise = make_case("safe")
    assert noise.factors.shape[0] == 1 and torch.equal(noise.factors, torch.ones_like(noise.factors))
    targets, *_ = critic_targets(learner.nets, learner.state(), batch, noise, hp)
    expected = explicit_targets(learner, batch, noise, [1.0], [1.0])
    np.testing.assert_allclose(targets.numpy(), expected, rtol=1e-5, atol=1e-5)


def test_a_distortion_concave_on_the_grid_but_not_at_the_sample_points_is_refused_by_its_weights():
    """u + 0.3 sin(2000 pi u) is 0 at every point of the 2001-point check grid beyond u, so it passes as
    concave there; its weights for n = 3 samples are [0.59, -0.19, 0.59] (negative): the run refuses
    it, naming the weights. A genuinely concave user g (exponential) is accepted at every n."""
    import ramu_ref
    from deep.config import RunConfig, register_distortion

    wavy = ramu_ref.distortion(lambda u: u + 0.3 * np.sin(2000 * np.pi * u), "wavy-test")
    assert wavy.is_concave  # what the grid check alone concludes
    spec = register_distortion(wavy)
    with pytest.raises(ValueError, match=r"--risk-cost: wavy-test's weights for 3 samples are \[0.5931, -0.1863, 0.5931\]"):
        RunConfig(task="cartpole_swingup", algo="ramu", risk_cost=spec, samples=3).validate()
    smooth = register_distortion(ramu_ref.distortion(lambda u: (1 - np.exp(-2 * u)) / (1 - np.exp(-2)), "exp2-test"))
    for n in (1, 2, 3, 5, 10):
        RunConfig(task="cartpole_swingup", algo="ramu", risk_cost=smooth, samples=n).validate()
