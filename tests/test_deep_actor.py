"""Actor snapshot and replay buffer: the actor acts with exactly the learner's policy."""

from __future__ import annotations

import numpy as np
import torch

from deep.agent.actor import Actor
from deep.agent.networks import EnsembleMLP, GaussianPolicy, mlp_forward, numpy_forward, single, to_numpy
from deep.agent.replay import ReplayBuffer


def test_actor_matches_the_policy_module():
    torch.manual_seed(0)
    policy = GaussianPolicy(5, 3, hidden=16)
    with torch.no_grad():
        policy.net.output.bias.normal_()  # a non-trivial mean
    mean, std = torch.randn(5), torch.rand(5) + 0.5
    actor = Actor([policy], [1])
    actor.sync([policy], mean[None], std[None])
    obs = np.random.default_rng(0).normal(size=(1, 5)).astype(np.float32)
    with torch.no_grad():
        expected_mean, expected_std = policy((torch.from_numpy(obs) - mean) / std)
    torch.testing.assert_close(torch.from_numpy(actor.act(obs, deterministic=True)),
                               expected_mean.clamp(-1, 1), rtol=1e-5, atol=1e-6)  # fmt: skip
    # Stochastic actions: mean + std * N(0, 1) from the actor's own generator, clipped.
    noise = torch.randn(1, 3, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(torch.from_numpy(actor.act(obs)),
                               (expected_mean + expected_std * noise).clamp(-1, 1), rtol=1e-5, atol=1e-6)  # fmt: skip
    # The snapshot does not follow later changes of the module until the next sync.
    with torch.no_grad():
        policy.net.output.bias.add_(1.0)
    torch.testing.assert_close(torch.from_numpy(actor.act(obs, deterministic=True)),
                               expected_mean.clamp(-1, 1), rtol=1e-5, atol=1e-6)  # fmt: skip


def test_numpy_forward_equals_the_torch_forward():
    """The actor's numpy forward is the learner's ``mlp_forward`` (float32, random weights and inputs)."""
    torch.manual_seed(3)
    for width, in_dim, out_dim in ((256, 24, 12), (16, 5, 4)):
        net = EnsembleMLP(2, in_dim, out_dim, hidden=width)
        with torch.no_grad():  # unit-scale activations; non-trivial LayerNorm scale and shift
            for layer in (*net.hidden, net.output):
                layer.weight.normal_(0.0, layer.weight.shape[1] ** -0.5)
                layer.bias.normal_(0.0, 0.5)
            net.norm_weight.normal_(1.0, 0.5)
            net.norm_bias.normal_(0.0, 0.5)
        for member in (0, 1):
            params = net.params()
            for x in torch.randn(8, in_dim) * 3.0:
                expected = mlp_forward(single(params, member), x[None])[0].detach()
                got = numpy_forward(to_numpy(params, member), x.numpy())
                assert got.dtype == np.float32 and got.shape == (out_dim,)
                torch.testing.assert_close(torch.from_numpy(got), expected, rtol=1e-5, atol=1e-5)


def test_actor_uses_given_noise():
    torch.manual_seed(0)
    policy = GaussianPolicy(5, 3, hidden=16)
    actor = Actor([policy], [1])
    obs = np.random.default_rng(0).normal(size=(1, 5)).astype(np.float32)
    noise = np.array([[0.5, -2.0, 1.0]], np.float32)
    state = actor.generators[0].get_state()
    with torch.no_grad():
        mean, std = policy(torch.from_numpy(obs))
    torch.testing.assert_close(torch.from_numpy(actor.act(obs, noise=noise)),
                               (mean + std * torch.from_numpy(noise)).clamp(-1, 1), rtol=1e-5, atol=1e-6)  # fmt: skip
    assert torch.equal(actor.generators[0].get_state(), state)  # given noise: the generator is not touched


def test_replay_buffer_wraps_and_round_trips():
    buffer = ReplayBuffer(5, 2, 1, torch.device("cpu"))
    for start in (0, 3):
        t = np.arange(start, start + 3, dtype=np.float32)
        buffer.extend({"obs": np.stack([t, t], 1), "action": t[:, None], "reward": t, "cost": t,
                       "next_obs": np.stack([t, t], 1), "not_done": np.ones(3)})  # fmt: skip
    assert buffer.size == 5 and buffer.cursor == 1
    assert buffer.data["reward"].tolist() == [5.0, 1.0, 2.0, 3.0, 4.0]  # slot 0 overwritten by the 6th row
    restored = ReplayBuffer(5, 2, 1, torch.device("cpu"))
    restored.load_state_dict(buffer.state_dict())
    g1, g2 = torch.Generator().manual_seed(0), torch.Generator().manual_seed(0)
    for a, b in zip(buffer.sample(8, g1), restored.sample(8, g2)):
        assert torch.equal(a, b)
