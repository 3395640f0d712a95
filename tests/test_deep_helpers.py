"""Shared builders for the deep-learner tests (small networks keep them fast on 2 CPU cores)."""

from __future__ import annotations

import torch

from deep.agent.learner import Learner
from deep.agent.replay import Batch
from deep.agent.update import target_spec
from deep.config import Hyperparameters

OBS_DIM, ACTION_DIM = 3, 2


# Temperature iterations that converge from the first update's cold start (log eta = 0, a fresh critic's
# nearly equal Q), where the default 20 can stop at a KL residual ~1e-4: tests that compare two
# computations of one update use it, as an unconverged solve ends where float rounding steers it.
# (The compiled-update test uses 40, converged on its problem: Dynamo unrolls the loop, so each
# iteration costs compile time.)
CONVERGED_SOLVE = 60


def small_hp(**overrides) -> Hyperparameters:
    return Hyperparameters(**{"hidden": 32, "batch_size": 16, "action_samples": 8, **overrides})


def small_learner(algo: str = "ramu", seed: int = 0, hp: Hyperparameters | None = None, **spec_kwargs) -> Learner:
    return Learner(OBS_DIM, ACTION_DIM, target_spec(algo, **spec_kwargs), hp or small_hp(), "cpu", seed)


def random_batch(b: int, seed: int = 0, obs_dim: int = OBS_DIM, action_dim: int = ACTION_DIM) -> Batch:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(b, obs_dim, generator=g)
    return Batch(
        obs=obs,
        action=torch.rand(b, action_dim, generator=g) * 2 - 1,
        reward=torch.rand(b, generator=g),
        cost=(torch.rand(b, generator=g) < 0.3).float(),
        next_obs=obs + 0.1 * torch.randn(b, obs_dim, generator=g),
        not_done=(torch.rand(b, generator=g) < 0.9).float(),
    )
