"""The baselines of the paper (docs/deep.md, *Baselines*): domain randomization (dr, dr-ood) and
adversarial RL (adv: action-robust PR-MDP with an MPO adversary maximising cost)."""

from __future__ import annotations

import csv
import json
import math
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch
from test_deep_train import Killed, final_parameters, rows_without_machine_columns

from deep import envs
from deep.agent.actor import Actor, Collector
from deep.agent.adversary import Adversary, MixedActor, adversary_losses
from deep.agent.learner import Learner
from deep.agent.networks import Critics
from deep.agent.replay import Batch
from deep.agent.update import Noise, losses, target_spec
from deep.cli import main
from deep.config import Hyperparameters
from deep.run.evaluate import load_actor
from deep.run.train import Run, RunConfig, target_spec_of, train

TINY = {"hidden": 16, "batch_size": 16, "action_samples": 4, "threads": 1}


class SpyEnv(gym.Env):
    """Records every action it receives; 1-D observation, 20-step episodes, zero reward and cost."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self) -> None:
        self.received: list[np.ndarray] = []

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.received.append(np.array(action, copy=True))
        self.t += 1
        return np.zeros(1, np.float32), 0.0, False, self.t >= 20, {"cost": 0.0}


class ConstantActor:
    def __init__(self, value: float) -> None:
        self.value, self.generators = value, [torch.Generator()]

    def act(self, obs, deterministic=False, **noise):
        return np.full((1, 1), self.value, np.float32)


# --- adversary: frequency and executed action ----------------------------------------------------
def test_adversary_action_executed_with_probability_0_1_and_recorded_as_executed():
    steps = 20_000
    env = SpyEnv()
    mixed = MixedActor(ConstantActor(0.5), ConstantActor(-0.5), probability=0.1, seed=7)
    rows = Collector([env], mixed, [0], gamma=0.99, max_episode_steps=20).collect(steps)[0].rows
    received = np.concatenate(env.received)
    assert set(np.unique(received)) <= {-0.5, 0.5}
    fraction = np.mean(received == -0.5)
    band = 4 * math.sqrt(0.1 * 0.9 / steps)  # 4 binomial standard deviations: 0.0085
    assert abs(fraction - 0.1) < band, fraction
    np.testing.assert_array_equal(rows["action"][:, 0], received)  # the buffer gets the executed action
    assert mixed.pop_adversary_steps() == np.sum(received == -0.5)
    # Not all at the start or end: both halves see about 10% adversary steps.
    for half in np.split(received, 2):
        assert abs(np.mean(half == -0.5) - 0.1) < 4 * math.sqrt(0.1 * 0.9 / (steps / 2))


@pytest.mark.parametrize("probability, expected", [(0.0, 0), (1.0, 500)])
def test_mixing_extremes(probability, expected):
    env = SpyEnv()
    mixed = MixedActor(ConstantActor(0.5), ConstantActor(-0.5), probability, seed=1)
    Collector([env], mixed, [0], gamma=0.99, max_episode_steps=20).collect(500)
    assert np.sum(np.concatenate(env.received) == -0.5) == expected


def test_adv_run_stores_executed_actions_and_logs_the_fraction(tmp_path):
    """A real adv run on the spy env: the buffer's actions are exactly what the env got, and about
    10% of them came from the adversary's Actor (a different policy network and noise stream)."""
    env = SpyEnv()
    config = RunConfig("cartpole_swingup", algo="adv", steps=400, initial_steps=200, block=100, seed=0,
                       checkpoint_every=10**6, **TINY)  # fmt: skip
    run = train(config, tmp_path, progress=False, env=env)
    np.testing.assert_array_equal(run.buffers[0].data["action"][: run.buffers[0].size].numpy(), np.stack(env.received))
    with open(tmp_path / "blocks.csv") as f:
        blocks = list(csv.DictReader(f))
    fractions = [float(b["adversary_action_fraction"]) for b in blocks]
    assert 0.03 < np.mean(fractions) < 0.2, fractions
    # 100 agent updates per update block -> 10 adversary updates each.
    assert run.extension.adversary.agent_updates == 200
    assert all(b["adversary_q_cost"] != "" for b in blocks if int(b["updates"]) > 0)


# --- adversary: its objective is cost ------------------------------------------------------------
class LinearCostCritics(Critics):
    """Critics whose target cost is Q_c(s, a) = 5 a_0 (and reward Q_r = -5 a_0): high cost at a = +1."""

    def forward(self, obs, action, dtype=None, scale=None):
        q = torch.stack([-5.0 * action[..., 0], 5.0 * action[..., 0]])
        return q[:, None].expand(2, 2, -1)

    def values(self, obs, action, twins, objective=None, dtype=None, scale=None):  # the paper mode: no scale
        assert scale is None
        q = torch.stack([-5.0 * action[..., 0], 5.0 * action[..., 0]])
        return q if objective is None else q[objective]


def fixed_batch(b: int = 64, obs_dim: int = 3, action_dim: int = 2) -> Batch:
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(b, obs_dim, generator=g)
    return Batch(obs, torch.zeros(b, action_dim), torch.zeros(b), torch.zeros(b), obs.clone(), torch.ones(b))


def test_adversary_updates_move_its_mean_action_towards_high_cost():
    # tau = 1: the target follows the online policy, so the KL trust region moves with it.
    hp = Hyperparameters(hidden=16, batch_size=64, action_samples=16, learning_rate=1e-3, tau=1.0)
    adversary = Adversary(3, 2, hp, torch.device("cpu"), seed=0)
    learner = Learner(3, 2, target_spec("safe"), hp, "cpu", seeds=0)
    critics = LinearCostCritics(3, 2, 2, hidden=8)
    batch = fixed_batch()

    def mean_action() -> float:
        with torch.no_grad():
            return adversary.policy(batch.obs)[0][:, 0].mean().item()

    before = mean_action()
    for _ in range(30):
        adversary.update(batch, critics, learner.state())
    after = mean_action()
    assert after > before + 0.1, (before, after)  # towards a_0 = +1, where Q_c is highest


def test_adversary_e_step_favours_high_cost_and_agent_cost_branch_low_cost():
    """With the same sampled actions, the adversary's MPO weights rise with Q_c, while the agent's fall
    with it (CRPO cost branch, forced by a budget of -1 < the constraint estimate 5 E[a_0] ~ 0)."""
    hp = Hyperparameters(hidden=16, batch_size=64, action_samples=16)
    batch = fixed_batch()
    critics = LinearCostCritics(3, 2, 2, hidden=8)
    adversary = Adversary(3, 2, hp, torch.device("cpu"), seed=0)
    learner = Learner(3, 2, target_spec("safe", budget=-1.0), hp, "cpu", seeds=0)
    noise = torch.randn(16, 64, 2, generator=torch.Generator().manual_seed(1))

    # Both policies start identical (same seed), so both E-steps weigh the same sampled actions.
    # Minimising the weighted NLL pulls the mean towards high-weight actions: the sign of the gradient
    # w.r.t. the output bias of a_0's mean says where the weights are.
    # Adversary: gradient of its loss w.r.t. its online policy's output layer bias of a_0 mean.
    loss, _, _ = adversary_losses(adversary.policy, adversary.target_policy, critics,
                                  adversary.state(learner.state()), batch, noise, hp)  # fmt: skip
    loss.backward()
    adversary_bias_grad = adversary.policy.net.output.bias.grad[0, 0, 0].item()
    # Agent (safe learner, cost branch since 5 E[a_0] ~ 0 > -1): same kind of gradient.
    nets = learner.nets._replace(target_critics=critics)
    agent_noise = Noise(torch.ones(1, 64, 3), torch.zeros(64, 2), noise)
    loss, _, metrics = losses(nets, learner.state(), batch, agent_noise, learner.spec, hp)
    assert metrics[-1].item() == 1.0  # cost branch
    loss.backward()
    agent_bias_grad = learner.nets.policy.net.output.bias.grad[0, 0, 0].item()
    # Gradient descent moves the mean of a_0 up for the adversary (more cost), down for the agent.
    assert adversary_bias_grad < 0 < agent_bias_grad, (adversary_bias_grad, agent_bias_grad)


# --- domain randomization ------------------------------------------------------------------------
@pytest.mark.parametrize("algo, task", [("dr", "walker_walk"), ("dr-ood", "cartpole_swingup")])
def test_dr_training_env_draws_inside_registry_range_and_varies(algo, task, tmp_path):
    spec = envs.TASKS[task]
    parameter, low, high = {
        ("dr", "walker_walk"): ("torso_length", 0.2, 0.4),  # paper Tables 3-4
        ("dr-ood", "cartpole_swingup"): ("pole_mass", 0.05, 0.15),
    }[(algo, task)]
    config = RunConfig(task, algo=algo, steps=30, initial_steps=30, block=30, episode_steps=5, seed=2, **TINY)
    run = Run(config)
    draws = []
    original_reset = run.envs[0].reset

    def spy_reset(**kwargs):
        out = original_reset(**kwargs)
        draws.append(run.envs[0].parameters)
        return out

    run.envs[0].reset = spy_reset
    run.run_block(None)  # 30 steps = 6 episodes of 5
    values = [d[parameter] for d in draws]
    assert len(values) == 6 and len(set(values)) == 6, values
    assert all(low <= v <= high for v in values), values
    others = {k for d in draws for k, v in d.items() if k != parameter and v != spec.parameters[k].nominal}
    assert not others, others  # only the DR parameter moves
    assert config.record()["randomization"] == {parameter: (low, high)}
    train(config, tmp_path, progress=False, env=SpyEnv())
    assert json.loads((tmp_path / "config.json").read_text())["randomization"] == {parameter: [low, high]}


def test_dr_evaluation_uses_fixed_test_environments(tmp_path, monkeypatch):
    from deep.run import evaluate as evaluate_module

    config = RunConfig("cartpole_swingup", algo="dr", steps=20, initial_steps=20, block=20, episode_steps=10,
                       checkpoint_every=20, **TINY)  # fmt: skip
    train(config, tmp_path, progress=False)
    made = []
    original_make = envs.make

    def spy_make(task, **kwargs):
        env = original_make(task, **kwargs)
        made.append((kwargs, env))
        return env

    monkeypatch.setattr(evaluate_module.envs, "make", spy_make)
    settings = evaluate_module.EvalSettings(episodes=2, grid=3, max_steps=5)
    evaluate_module.evaluate(tmp_path, settings, tmp_path / "eval", progress=False)
    test_envs = [(kw, env) for kw, env in made if "perturbation" in kw]
    assert len(test_envs) == 3
    for kwargs, env in test_envs:
        assert kwargs.get("randomization") is None
        assert env.parameters["pole_length"] == kwargs["perturbation"]["pole_length"]
    assert all(kw.get("randomization") is None for kw, _ in made)


def test_baselines_train_the_safe_learner():
    hp = Hyperparameters()
    for algo in ("dr", "dr-ood", "adv"):
        assert target_spec_of(RunConfig("walker_walk", algo=algo), hp) == target_spec_of(RunConfig("walker_walk", algo="safe"), hp)
        spec = target_spec_of(RunConfig("walker_walk", algo=algo), hp)
        assert (spec.samples, spec.eps, spec.constrained) == (1, 0.0, True)  # ordinary targets, CRPO
    assert RunConfig("walker_walk", algo="adv").randomization() is None
    assert RunConfig("walker_walk", algo="safe").randomization() is None


# --- adv: resume and evaluation without the adversary -------------------------------------------
def adversary_parameters(run) -> dict[str, torch.Tensor]:
    adv = run.extension.adversary
    out = {f"adv.{k}": v.clone() for k, v in adv.policy.state_dict().items()}
    out |= {f"adv_target.{k}": v.clone() for k, v in adv.target_policy.state_dict().items()}
    out["adv.log_alphas"] = adv.log_alphas.detach().clone()
    return out


def test_adv_resume_after_kill_matches_uninterrupted_run(tmp_path):
    from test_deep_train import ContextualBandit

    config = RunConfig("cartpole_swingup", algo="adv", steps=300, initial_steps=100, block=50,
                       checkpoint_every=100, seed=3, **TINY)  # fmt: skip
    full = train(config, tmp_path / "full", progress=False, env=ContextualBandit())

    def kill(step):
        if step == 250:  # checkpoint at 200; the process dies after the next block
            raise Killed

    with pytest.raises(Killed):
        train(config, tmp_path / "killed", on_block=kill, progress=False, env=ContextualBandit())
    resumed = train(config, tmp_path / "killed", resume=True, progress=False, env=ContextualBandit())
    expected = final_parameters(full) | adversary_parameters(full)
    got = final_parameters(resumed) | adversary_parameters(resumed)
    for k in expected:
        assert torch.equal(expected[k], got[k]), k
    assert full.extension.mixed.rng.bit_generator.state == resumed.extension.mixed.rng.bit_generator.state
    for log in ("episodes.csv", "blocks.csv"):
        assert rows_without_machine_columns(tmp_path / "full" / log) == rows_without_machine_columns(tmp_path / "killed" / log)
    # The adversary did learn something (its policy moved away from its initial weights).
    fresh = Run(config, ContextualBandit())
    assert not torch.equal(fresh.extension.adversary.policy.net.output.bias, full.extension.adversary.policy.net.output.bias)


def test_adv_evaluation_loads_only_the_agent(tmp_path):
    config = RunConfig("cartpole_swingup", algo="adv", steps=60, initial_steps=20, block=20, checkpoint_every=20,
                       episode_steps=20, **TINY)  # fmt: skip
    run = train(config, tmp_path, progress=False)
    _, actor, _ = load_actor(tmp_path)
    obs = np.linspace(-1, 1, 5).astype(np.float32)[None]
    agent = Actor([run.learner.nets.policy], [0])
    agent.sync([run.learner.nets.policy], run.learner.obs_mean, run.learner.obs_std)
    adversary = Actor([run.extension.adversary.policy], [0])
    adversary.sync([run.extension.adversary.policy], run.learner.obs_mean, run.learner.obs_std)
    np.testing.assert_array_equal(actor.act(obs, deterministic=True), agent.act(obs, deterministic=True))
    assert not np.array_equal(actor.act(obs, deterministic=True), adversary.act(obs, deterministic=True))
    saved = torch.load(tmp_path / "policy.pt", weights_only=True)
    assert set(saved) == {"policy", "obs_mean", "obs_std", "step", "run"}  # the agent's policy, nothing of the adversary
    assert saved["run"] == config.fingerprint()


# --- CLI -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("algo", ["dr", "dr-ood", "adv"])
def test_cli_accepts_baselines(algo, tmp_path, monkeypatch):
    seen = {}
    monkeypatch.setattr("deep.run.train.train",
                        lambda configs, run_dirs, **kw: seen.setdefault("config", configs[0]) and SimpleNamespace(failures={}))
    assert main(["train", "walker_walk", "--algo", algo, "--out", str(tmp_path / "run"), "--no-progress"]) == 0
    assert seen["config"].algo == algo
