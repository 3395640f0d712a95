"""The reference learner (``fidelity="reference"``): each of its differences from the paper mode,
checked against values computed here by hand from the authors' code's documented behaviour
(docs/deep.md, "Learner fidelity"), never against their code itself."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
from scipy.optimize import brentq
from scipy.special import expit, xlogy
from test_deep_helpers import ACTION_DIM, OBS_DIM, random_batch, small_hp

from deep.agent import mpo, update
from deep.agent.actor import Collector, rewards_to_go
from deep.agent.learner import KerasAdam, Learner, clip_grad_norms_
from deep.agent.networks import (
    STYLES,
    Critics,
    GaussianPolicy,
    gaussian_head,
    mlp_forward,
    numpy_forward,
    numpy_std,
    to_numpy,
)
from deep.agent.normalizer import RunningMeanStd
from deep.agent.update import target_spec
from deep.config import RunConfig


def reference_hp(**overrides):
    return small_hp(**overrides).in_mode("reference")


def two_action_kl(eta: float, gap: float) -> float:
    """KL(softmax([0, gap] / eta) || uniform), in closed form."""
    w = expit(gap / eta)
    return math.log(2.0) + xlogy(w, w) + xlogy(1.0 - w, 1.0 - w)


# 1. The temperature solve.


def test_the_dual_is_the_closed_form_on_two_actions():
    gap, eps = 1.0, 0.1
    q = np.tile(np.array([[0.0], [gap]], dtype=np.float32), (1, 16))
    for eta in (0.3, 1.0, 4.0):
        closed = eta * eps + eta * math.log((1.0 + math.exp(gap / eta)) / 2.0)
        assert mpo.temperature_dual(np.array([eta]), q, eps)[()] == pytest.approx(closed, rel=1e-12)


def test_slsqp_stops_short_of_a_known_optimum_and_stays_there():
    """Q = [0, 1] in every state, eps_KL = 0.1: the optimum eta* solves KL(eta*) = 0.1 (brentq on the
    closed form). From the authors' start (10), SLSQP with their tolerance reports success above eta*,
    where the weights' KL is below the bound, and warm-started there it does not move. The paper
    mode's Newton solve reaches eta* (the control: the stop is SLSQP's, not the problem's)."""
    gap, eps = 1.0, 0.1
    q = np.tile(np.array([[0.0], [gap]], dtype=np.float32), (1, 64))
    optimum = brentq(lambda e: two_action_kl(e, gap) - eps, 1e-3, 1e3, xtol=1e-14)
    first = mpo.slsqp_temperature(q, eps, 10.0)
    assert first > 1.03 * optimum
    assert two_action_kl(first, gap) < 0.095
    assert mpo.slsqp_temperature(q, eps, first) == pytest.approx(first, abs=1e-9)
    newton = mpo.solve_temperature(torch.tensor(q)[None], torch.tensor([eps]), torch.zeros(1), 60).exp().item()
    assert newton == pytest.approx(optimum, rel=1e-4)


def test_the_penalty_temperature_never_leaves_its_start():
    """The action penalty of actions drawn from the initial policy (std 0.3, few outside [-1, 1]):
    at eta = 10 the weights' KL is below eps_penalty = 1e-3, so the dual's slope there,
    eps_penalty - KL, is at most 1e-3 = SLSQP's tolerance, and SLSQP returns its start exactly,
    although the optimum lies far below it."""
    g = torch.Generator().manual_seed(0)
    actions = 0.3 * torch.randn(20, 256, 2, generator=g) + 0.4
    penalty = mpo.action_penalty(actions)  # (N, B)
    assert (penalty < 0).any()
    eps = 1e-3  # eps_penalty, the authors' and the paper's
    _, kl = mpo.weights_and_kl(penalty[None], torch.tensor([math.log(10.0)]))
    assert 0.0 < kl.item() < eps
    assert mpo.slsqp_temperature(penalty.numpy(), eps, 10.0) == 10.0
    optimum = mpo.solve_temperature(penalty[None], torch.tensor([eps]), torch.zeros(1), 60).exp().item()
    assert optimum < 5.0


def test_a_reference_update_solves_on_the_host_from_ten():
    learner = Learner(OBS_DIM, ACTION_DIM, target_spec("ramu"), reference_hp(), "cpu", 0)
    torch.testing.assert_close(learner.log_temperatures.exp(), torch.full((1, 2), 10.0))
    learner.update([random_batch(16)])
    temperatures = learner.log_temperatures.exp()[0]
    assert temperatures[1].item() == pytest.approx(10.0, rel=1e-6)  # the penalty's stays (as above)
    assert temperatures[0].item() != pytest.approx(10.0, rel=1e-3)


# 2. The M-step likelihood.


def test_full_likelihood_gradient_is_the_online_gaussians():
    """-sum_i w_i log N(a_i; mu, s) per state, averaged: d/dmu = -mean_b sum_i w_i (a - mu) / s^2 and
    d/ds = -mean_b sum_i w_i ((a - mu)^2 / s^3 - 1 / s), by hand. The duals are ~0 (softplus(-40)), so
    the KL terms add nothing; the target differs from the online policy, where the decoupled
    likelihood's gradient differs (the control)."""
    g = torch.Generator().manual_seed(1)
    n, b, a = 6, 5, 2
    actions = torch.randn(n, b, a, generator=g, dtype=torch.float64)
    weights = torch.softmax(torch.randn(n, b, generator=g, dtype=torch.float64), dim=0)
    mean_t, std_t = torch.randn(b, a, generator=g, dtype=torch.float64), torch.rand(b, a, generator=g, dtype=torch.float64) + 0.5
    mean = (mean_t + 0.3).requires_grad_(True)
    std = (std_t * 1.4).requires_grad_(True)
    duals = torch.full((2, a), -40.0, dtype=torch.float64)
    bounds = torch.tensor([[0.01], [1e-5]], dtype=torch.float64)
    loss, _, _ = mpo.m_step_losses(actions, weights, mean_t, std_t, mean, std, duals, bounds, likelihood="full")
    d_mean, d_std = torch.autograd.grad(loss, (mean, std))
    m, s = mean.detach(), std.detach()
    hand_mean = -(weights[..., None] * (actions - m) / s**2).sum(dim=0) / b
    hand_std = -(weights[..., None] * ((actions - m) ** 2 / s**3 - 1.0 / s)).sum(dim=0) / b
    torch.testing.assert_close(d_mean, hand_mean, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(d_std, hand_std, rtol=1e-10, atol=1e-12)
    loss_d, _, _ = mpo.m_step_losses(actions, weights, mean_t, std_t, mean, std, duals, bounds, likelihood="decoupled")
    d_mean_d, _ = torch.autograd.grad(loss_d, (mean, std))
    assert (d_mean_d - hand_mean).abs().max() > 0.1 * hand_mean.abs().max()


# 3 and 8. The networks: LayerNorm epsilon, initialisation, the std head.


def test_reference_layer_norm_uses_epsilon_1e3():
    """The first layer's LayerNorm, written out in float64 with eps = 1e-3, on inputs whose pre-norm
    variance is ~0.01 (as under the authors' initialisation); eps = 1e-5 gives visibly larger values."""
    torch.manual_seed(0)
    net = GaussianPolicy(OBS_DIM, ACTION_DIM, 16, "reference").net
    params = net.params()
    x = 0.3 * torch.randn(7, OBS_DIM)
    w0, b0 = params.layers[0]
    h = (x.double() @ w0[0].double() + b0[0].double())

    def normed(eps):
        return torch.tanh((h - h.mean(-1, keepdim=True)) / torch.sqrt(h.var(-1, unbiased=False, keepdim=True) + eps))

    got = torch.tanh(torch.nn.functional.layer_norm(h.float(), (16,), eps=params.norm_eps)).double()
    torch.testing.assert_close(got, normed(1e-3), rtol=1e-5, atol=1e-6)
    assert params.norm_eps == 1e-3 and STYLES["paper"].layer_norm_eps == 1e-5
    assert (normed(1e-5) - normed(1e-3)).abs().max() > 1e-2
    # The actor's numpy forward uses the same epsilon.
    np.testing.assert_allclose(numpy_forward(to_numpy(params), x.numpy()), mlp_forward(params, x)[0].detach().numpy(),
                               rtol=1e-5, atol=1e-6)  # fmt: skip


@pytest.mark.parametrize("fan_out, scale, which", [(256, 0.333, "hidden"), (1, 1e-4, "critic output"),
                                                   (4, 1e-4, "policy output")])  # fmt: skip
def test_reference_initialisation_is_keras_variance_scaling_fan_out(fan_out, scale, which):
    """VarianceScaling(scale, fan_out, uniform): weights uniform in +-sqrt(3 scale / fan_out), so with
    variance scale / fan_out; biases zero."""
    torch.manual_seed(0)
    if which == "critic output":
        layer = Critics(OBS_DIM, ACTION_DIM, 2, 256, "reference").net.output
    elif which == "policy output":
        layer = GaussianPolicy(OBS_DIM, 2, 256, "reference").net.output
    else:
        layer = Critics(OBS_DIM, ACTION_DIM, 2, 256, "reference").net.hidden[1]
    w = layer.weight.detach().double()
    bound = math.sqrt(3.0 * scale / fan_out)
    assert w.shape[-1] == fan_out
    assert w.abs().max() <= bound and w.abs().max() > 0.9 * bound
    assert w.var().item() == pytest.approx(scale / fan_out, rel=0.1)
    assert torch.count_nonzero(layer.bias) == 0


def test_reference_std_head_is_softplus_scaled_and_floored():
    """std = max(softplus(raw) 0.3 / log 2, 1e-3): 0.3 at raw = 0, the floor far below, the
    authors' log-std form in between; numpy's actor path agrees."""
    raw = torch.tensor([[0.0, 0.0, 0.0, -30.0], [0.0, 0.0, 2.0, -1.0]])
    mean, std = gaussian_head(raw, 2, "scaled")
    hand = [[0.3, 1e-3], [math.exp(math.log(math.log1p(math.exp(2.0))) + math.log(0.3) - math.log(math.log(2.0))),
                          math.log1p(math.exp(-1.0)) * 0.3 / math.log(2.0)]]  # fmt: skip
    torch.testing.assert_close(std, torch.tensor(hand), rtol=1e-6, atol=0)
    np.testing.assert_allclose(numpy_std(raw[:, 2:].numpy(), "scaled"), std.numpy(), rtol=1e-6)
    torch.testing.assert_close(gaussian_head(torch.zeros(1, 4), 2)[1], torch.full((1, 2), 0.3))  # paper's head


# 4 and 5. The critics: summed twins, values in units of the return std.


def test_reference_critic_loss_sums_the_twins_on_normalised_values():
    """Reference: Q = std x output, loss = sum over objectives and twins of 0.5 mean_b (y / std - output)^2;
    paper: Q = output, loss = sum over objectives of the twins' mean of 0.5 mean_b ((Q - y) / std)^2."""
    torch.manual_seed(0)
    batch = random_batch(16)
    targets = torch.randn(2, 16)
    std = torch.tensor([3.0, 0.5])
    for fidelity, hp in (("reference", reference_hp()), ("paper", small_hp())):
        critics = Critics(OBS_DIM, ACTION_DIM, 2, 32, fidelity)
        nets = update.Networks(None, None, critics, None)
        state = update.State(torch.zeros(OBS_DIM), torch.ones(OBS_DIM), std, *[None] * 5)
        obs = update.normalize(batch.obs, state)
        out = critics.net(obs, rows=batch.action)[..., 0].double().view(2, 2, 16)  # raw network outputs
        y, s = targets.double()[:, None], std.double()[:, None, None]
        if fidelity == "reference":
            hand = (0.5 * (y / s - out).square().mean(dim=2)).sum()
            q = critics.values(obs, batch.action, "pessimistic", scale=std)
            torch.testing.assert_close(q.double(), torch.stack([out[0].amin(0), out[1].amax(0)]) * std.double()[:, None])
        else:
            hand = (0.5 * ((out - y) / s).square().mean(dim=(1, 2))).sum()
        got = update.critic_loss(nets, state, obs, batch, targets, hp)
        assert got.item() == pytest.approx(hand.item(), rel=1e-5), fidelity


# 6. Return and observation statistics.


def test_rewards_to_go_are_forward_discounted_sums():
    gamma, signals = 0.9, np.array([[1.0, 0.0], [2.0, 1.0], [0.0, 0.0], [4.0, 1.0]])
    hand = np.array([[1 + 0.9 * 2 + 0.81 * 0 + 0.729 * 4, 0.9 + 0.729], [2 + 0.81 * 4, 1 + 0.81], [0.9 * 4, 0.9],
                     [4.0, 1.0]])  # fmt: skip
    np.testing.assert_allclose(rewards_to_go(signals, gamma), hand, rtol=1e-12)


def test_unbiased_statistics_are_the_sample_variance():
    rows = np.random.default_rng(0).normal(size=(37, 3)) * [1.0, 3.0, 0.0]
    stats = RunningMeanStd((3,))
    assert np.array_equal(stats.std(1e-8, unbiased=True), np.ones(3))  # no rows yet: 1, as the authors'
    for chunk in np.split(rows, [5, 6, 20]):
        stats.update(chunk)
    np.testing.assert_allclose(stats.std(1e-8, unbiased=True), np.maximum(rows.std(axis=0, ddof=1), 1e-8), rtol=1e-10)
    np.testing.assert_allclose(stats.std(1e-2), np.maximum(rows.std(axis=0), 1e-2), rtol=1e-10)


def test_collector_hands_out_each_finished_episodes_rewards_to_go(tmp_path):
    """Blocks that cut episodes: every row of an episode finished in a block gets its forward sum,
    rows of the previous block included; rows of an unfinished episode wait for its end."""
    from deep import envs
    from deep.agent.actor import Actor

    env = envs.make("cartpole_swingup")
    policy = GaussianPolicy(env.observation_space.shape[0], env.action_space.shape[0], 16)
    collector = Collector([env], Actor([policy], [0]), [0], 0.99, max_episode_steps=30)
    first, second = collector.collect(45)[0], collector.collect(45)[0]
    assert len(first.episode_returns) == 30 and len(second.episode_returns) == 60
    signals = np.stack([np.concatenate([first.rows["reward"], second.rows["reward"]]),
                        np.concatenate([first.rows["cost"], second.rows["cost"]])], axis=1)  # fmt: skip
    expected = np.concatenate([rewards_to_go(signals[i : i + 30], 0.99) for i in (0, 30, 60)])
    np.testing.assert_allclose(np.concatenate([first.episode_returns, second.episode_returns]), expected, rtol=1e-6)


# 7. Initial values.


def test_initial_duals_and_temperatures():
    """Reference: softplus-raw duals soft_value(10) = log(expm1(10)) and 100 (softplus(100) = 100),
    temperatures 10; paper: raw 10 and 1000 (Acme's), temperatures 1."""
    ref = Learner(OBS_DIM, ACTION_DIM, target_spec("ramu"), reference_hp(), "cpu", 0)
    paper = Learner(OBS_DIM, ACTION_DIM, target_spec("ramu"), small_hp(), "cpu", 0)
    alphas = torch.nn.functional.softplus(ref.log_alphas[0].detach().double())
    torch.testing.assert_close(alphas, torch.tensor([[10.0] * ACTION_DIM, [100.0] * ACTION_DIM], dtype=torch.float64))
    assert paper.log_alphas[0].detach().tolist() == [[10.0] * ACTION_DIM, [1000.0] * ACTION_DIM]
    assert paper.log_temperatures.exp().tolist() == [[1.0, 1.0]]


# 9. The optimiser and the clip.


def test_keras_adam_adds_epsilon_outside_the_bias_correction():
    """Three steps by hand: p -= lr sqrt(1 - b2^t) / (1 - b1^t) m / (sqrt(v) + eps); that is torch's
    Adam with eps / sqrt(1 - b2^t), which a tiny gradient (|g| ~ eps) tells apart from torch's own."""
    grads = [torch.tensor([1e-7, -3e-6, 0.2]), torch.tensor([2e-7, 1e-6, -0.1]), torch.tensor([-1e-7, 2e-6, 0.3])]
    p = torch.zeros(3, requires_grad=True)
    opt = KerasAdam([p], lr=0.1, eps=1e-7)
    hand, m, v = np.zeros(3), np.zeros(3), np.zeros(3)
    for t, g in enumerate(grads, start=1):
        p.grad = g.clone()
        opt.step()
        gn = g.double().numpy()
        m, v = m + 0.1 * (gn - m), v + 0.001 * (gn**2 - v)
        hand = hand - 0.1 * math.sqrt(1 - 0.999**t) / (1 - 0.9**t) * m / (np.sqrt(v) + 1e-7)
    np.testing.assert_allclose(p.detach().numpy(), hand, rtol=2e-5)
    q = torch.zeros(3, requires_grad=True)
    torch_adam = torch.optim.Adam([q], lr=0.1, eps=1e-7)
    for g in grads:
        q.grad = g.clone()
        torch_adam.step()
    assert abs(q[0].item() - hand[0]) > 0.01 * abs(hand[0])


@pytest.mark.parametrize("compiled", [False, True])
def test_adam_of_the_compiled_update_is_torchs_fused_adam(compiled):
    """``adam_`` (the compiled update's Adam) follows torch's fused Adam kernel: after 40 steps with two
    groups' learning rates and gradients from 1e-6 to 10 (where eps matters) the parameters agree to
    1e-5 relative (float32 ulps accumulated; eps or a bias correction misplaced moves them by ~1e-4),
    eager and through torch.compile; the moments and step counts too."""
    from deep.agent.learner import adam_, adam_moments

    torch.manual_seed(0)
    start = [torch.randn(3, 7, 5), torch.randn(3, 1, 9)]
    fused_params, ours = [p.clone() for p in start], [p.clone() for p in start]
    lrs = [1e-4, 1e-2]
    fused = torch.optim.Adam([{"params": [p], "lr": lr} for p, lr in zip(fused_params, lrs)], fused=True, eps=1e-8)
    holder = torch.optim.Adam(ours, eps=1e-8)  # only holds the moments
    step = torch.compile(adam_, dynamic=False) if compiled else adam_
    for _ in range(40):
        grads = [torch.randn_like(p) * 10.0 ** torch.randint(-6, 2, ()).item() for p in start]
        for p, g in zip(fused_params, grads):
            p.grad = g.clone()
        fused.step()
        step(ours, grads, *adam_moments(holder, ours), lrs, (0.9, 0.999), 1e-8)
    for p, q, start_p in zip(fused_params, ours, start):
        torch.testing.assert_close(q, p, rtol=1e-5, atol=1e-9)
        assert (q - start_p).abs().max() > 1e-3  # they moved
    for p, q in zip(fused_params, ours):
        a, b = fused.state[p], holder.state[q]
        assert a["step"].item() == b["step"].item() == 40
        torch.testing.assert_close(b["exp_avg"], a["exp_avg"], rtol=1e-5, atol=1e-12)
        torch.testing.assert_close(b["exp_avg_sq"], a["exp_avg_sq"], rtol=1e-5, atol=1e-20)


def test_clip_without_epsilon_is_tf_clip_by_global_norm():
    """Scaled by exactly 0.5 / ||g|| (float32), where torch's rule divides by ||g|| + 1e-6 (the control)."""
    for eps, equal in ((0.0, True), (1e-6, False)):
        grads = [torch.tensor([[3.0, 0.0]]), torch.tensor([[4.0]])]  # K = 1, norm 5
        norm = clip_grad_norms_(grads, 0.5, eps=eps)
        assert norm.tolist() == [5.0]
        exact = torch.equal(grads[0], torch.tensor([[0.3, 0.0]])) and torch.equal(grads[1], torch.tensor([[0.4]]))
        assert exact == equal, eps


# 10. The order inside an update.


@pytest.mark.parametrize("fidelity", ["reference", "paper"])
def test_the_estep_reads_the_stepped_target_critics_in_reference_mode_only(fidelity):
    """CRPO's estimate of one update recomputed from the same noise and target policy: with the target
    critics after the update in reference mode (the critics stepped and Polyak-averaged first), with
    those before it in paper mode; the other choice misses by far more than the tolerance."""
    hp = reference_hp(tau=0.5) if fidelity == "reference" else small_hp(tau=0.5)
    learner = Learner(OBS_DIM, ACTION_DIM, target_spec("ramu"), hp, "cpu", 0)
    for _ in range(3):
        learner.update([random_batch(16, seed=9)])
    learner.pop_metrics()
    batch = random_batch(16, seed=1)
    before = copy.deepcopy(learner.nets)
    generator = copy.deepcopy(learner.generator)
    learner.update([batch])
    logged = learner.pop_metrics()[0]["constraint_estimate"]
    noise = update.sample_noise(learner.spec, hp, OBS_DIM, ACTION_DIM, generator)
    state = learner.state()
    with torch.no_grad():
        _, actions, _, _ = update.critic_targets(before, state, batch, noise, hp)
        obs = update.normalize(batch.obs, state)
        scale = update.value_scale(state, hp)
        estimate = {name: update.estep_values(critics, obs, actions, hp, 1, scale).mean().item()
                    for name, critics in (("after", learner.nets.target_critics), ("before", before.target_critics))}
    read, other = ("after", "before") if fidelity == "reference" else ("before", "after")
    assert logged == pytest.approx(estimate[read], rel=1e-5, abs=1e-7)
    assert abs(estimate[other] - logged) > 10 * (1e-5 * abs(logged) + 1e-7)


# The switch itself.


def test_fidelity_is_validated_recorded_and_refused_where_it_does_not_apply():
    config = RunConfig("cartpole_swingup", algo="safe", fidelity="reference").validate()
    assert config.record()["fidelity"] == "reference" and config.hyperparameters().reference
    assert config.hyperparameters().init_log_alpha_std == 100.0
    assert small_hp().in_mode("paper") == small_hp() and small_hp().in_mode("reference").adam_eps == 1e-7
    with pytest.raises(ValueError, match="fidelity must be one of paper, reference, got 'tf'"):
        small_hp().in_mode("tf")
    with pytest.raises(ValueError, match="--fidelity must be one of paper, reference"):
        RunConfig("cartpole_swingup", fidelity="tf").validate()
    with pytest.raises(ValueError, match="--fidelity reference is not available for --algo adv"):
        RunConfig("cartpole_swingup", algo="adv", fidelity="reference").validate()
    with pytest.raises(ValueError, match="--init-log-alpha-std is a paper-mode knob"):
        RunConfig("cartpole_swingup", fidelity="reference", init_log_alpha_std=5.0).validate()
    with pytest.raises(ValueError, match="--risk-weighting apply to --algo ramu only, not safe"):
        RunConfig("cartpole_swingup", algo="safe", risk_weighting="unsorted-2023").validate()
    with pytest.raises(ValueError, match="--risk-weighting must be one of sorted, unsorted-2023"):
        RunConfig("cartpole_swingup", risk_weighting="argsort").validate()


def test_runs_recorded_before_the_options_load_as_paper_and_sorted(tmp_path):
    import json

    (tmp_path / "config.json").write_text(json.dumps({"task": "cartpole_swingup", "algo": "ramu"}))
    config = RunConfig.load(tmp_path)
    assert (config.fidelity, config.risk_weighting) == ("paper", "sorted")


def test_a_reference_runs_policy_is_evaluated_with_its_own_networks(tmp_path):
    """``ramu evaluate``'s actor rebuilds the run's policy in its mode: the reference epsilon and std
    head, so its mean action and std are the trained network's (a paper-mode rebuild would differ)."""
    from deep.run.evaluate import load_actor
    from deep.run.train import train

    config = RunConfig("cartpole_swingup", algo="safe", steps=300, initial_steps=200, block=100,
                       checkpoint_every=100, episode_steps=100, hidden=16, batch_size=16, action_samples=4,
                       threads=1, fidelity="reference")  # fmt: skip
    run = train(config, tmp_path / "run", progress=False)
    _, actor, step = load_actor(tmp_path / "run")
    assert step == 300 and actor.std_head == "scaled"
    policy, obs = run.learner.nets.policy, torch.randn(1, 5)
    x = (obs - run.learner.obs_mean[0]) / run.learner.obs_std[0]
    mean, std = policy(x)
    np.testing.assert_allclose(actor.act(obs.numpy(), deterministic=True), mean.clamp(-1, 1).detach().numpy(), rtol=1e-5,
                               atol=1e-6)  # fmt: skip
    out = numpy_forward(actor.params, ((obs.numpy() - actor.obs_mean) / actor.obs_std).astype(np.float32))
    np.testing.assert_allclose(numpy_std(out[:, 1:], actor.std_head), std.detach().numpy(), rtol=1e-5)
