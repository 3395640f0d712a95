"""The Python API as a user meets it: the documented example runs, and a user's own distortion reaches
the deep learner through the same ramu_ref functions (targets equal to an independent oracle)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from test_deep_helpers import random_batch
from test_deep_targets import explicit_targets

import ramu_ref
from deep import config as config_module
from deep.agent.update import critic_targets, sample_noise
from deep.config import EvalSettings, RunConfig, register_distortion
from deep.run.evaluate import evaluate
from deep.run.train import train

ROOT = Path(__file__).resolve().parents[1]
TINY = dict(steps=200, initial_steps=100, block=50, checkpoint_every=50, episode_steps=50, hidden=16, batch_size=8,
            action_samples=4, threads=1)  # fmt: skip


def test_the_documented_example_runs(tmp_path):
    out = tmp_path / "run"
    result = subprocess.run([sys.executable, str(ROOT / "examples" / "train_from_python.py"), "--out", str(out),
                             "--steps", "200"], capture_output=True, text=True, timeout=600, cwd=ROOT)  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "risk_cost recorded as user:sqrt" in result.stdout and "pole length 1.000" in result.stdout
    assert "pole mass 0.200" in result.stdout and "in 100 steps" in result.stdout
    assert (out / "eval" / "evaluation.csv").exists()


def weights_written_out(g, n: int) -> np.ndarray:
    """w_i = g((n-i+1)/n) - g((n-i)/n): the distortion's weight of the i-th smallest of n samples."""
    return np.array([g((n - i + 1) / n) - g((n - i) / n) for i in range(1, n + 1)])


def test_a_user_distortion_trains_and_its_targets_equal_the_oracle(tmp_path, monkeypatch):
    monkeypatch.setattr(config_module, "USER_DISTORTIONS", {})
    square_root = ramu_ref.distortion(np.sqrt, "sqrt")
    config = RunConfig("cartpole_swingup", algo="ramu", risk_cost=square_root, **TINY)
    assert config.risk_cost == "user:sqrt"
    run = train(config, tmp_path / "run", progress=False)
    assert RunConfig.load(tmp_path / "run").risk_cost == "user:sqrt"
    learner, hp = run.learner, run.hp
    batch = random_batch(hp.batch_size, obs_dim=learner.obs_dim, action_dim=learner.action_dim)
    noise = sample_noise(learner.spec, hp, learner.obs_dim, learner.action_dim, torch.Generator().manual_seed(1))
    targets, *_ = critic_targets(learner.nets, learner.state(), batch, noise, hp)
    wang = ramu_ref.wang(0.75).g
    expected = explicit_targets(learner, batch, noise, weights_written_out(lambda u: float(wang(u)), 5),
                                weights_written_out(np.sqrt, 5))  # fmt: skip
    np.testing.assert_allclose(targets.numpy(), expected, rtol=1e-4, atol=1e-4)

    # Another process knows the run's distortion only by name: a clear error until it is registered again.
    monkeypatch.setattr(config_module, "USER_DISTORTIONS", {})
    with pytest.raises(ValueError, match=r"'user:sqrt' is a user distortion that this process does not know"):
        RunConfig.load(tmp_path / "run").validate()
    register_distortion(square_root)
    assert evaluate(tmp_path / "run", EvalSettings(episodes=1, grid=2, max_steps=10), progress=False).exists()


def test_a_non_concave_user_distortion_is_refused_with_the_tabular_message(monkeypatch):
    monkeypatch.setattr(config_module, "USER_DISTORTIONS", {})
    square = ramu_ref.distortion(np.square, "square")
    with pytest.raises(ValueError) as refused:
        RunConfig("cartpole_swingup", algo="ramu", risk_cost=square).validate()
    with pytest.raises(ValueError) as tabular:
        square.require_concave("RAMU's risk measure (Theorem 1)")
    assert str(tabular.value) in str(refused.value) and "--risk-cost" in str(refused.value)


def test_a_non_vectorised_user_distortion_gets_a_clear_error():
    with pytest.raises(ValueError, match="g must be vectorized.*np.where instead of if"):
        ramu_ref.distortion(lambda u: u if u < 0.5 else u, "branchy")


def test_two_user_distortions_cannot_share_a_name(monkeypatch):
    monkeypatch.setattr(config_module, "USER_DISTORTIONS", {})
    register_distortion(ramu_ref.distortion(np.sqrt, "mine"))
    with pytest.raises(ValueError, match="already registered as 'mine'"):
        register_distortion(ramu_ref.distortion(lambda u: u, "mine"))
