"""Acting in the environment: the policy's action for one observation, and block-wise collection.

The actor holds a CPU snapshot of the policy (refreshed once per block, so acting never waits on a GPU)
and its own ``torch.Generator`` for action noise. Episode k is reset with a seed derived from
(run seed, k), so an episode's initial state does not depend on any environment RNG state: a run
restored at an episode boundary continues exactly.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
import torch

from deep.networks import _STD_OFFSET, MIN_STD, GaussianPolicy, numpy_forward, to_numpy

TRAIN_STREAM, EVAL_STREAM = 0, 1


@contextmanager
def single_threaded():
    """Run torch on one CPU thread inside the block (restored afterwards).

    The actor's ops are on one row; with several intra-op threads some of them (e.g. ``tanh``) are
    still dispatched to the thread pool, and on a busy machine waking the other threads costs
    milliseconds per call (measured: tanh on 256 values 8 us with 1 thread, 8 ms with 2 under load).
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def episode_seed(*keys: int) -> int:
    """A 32-bit env seed from integer keys, e.g. (run seed, TRAIN_STREAM, episode index)."""
    return int(np.random.SeedSequence(list(keys)).generate_state(1)[0])


class Actor:
    """pi(a|s) for single observations: normalise, forward, sample (or the mean), clip to [-1, 1].

    The forward runs in numpy (``networks.numpy_forward``, tested equal to the learner's
    ``mlp_forward``): per step it costs ~60 us instead of ~210 us for the same ops in torch on this
    CPU. The action noise still comes from the actor's ``torch.Generator`` (one ``randn`` per
    stochastic step), whose state is checkpointed.
    """

    def __init__(self, policy: GaussianPolicy, seed: int) -> None:
        self.action_dim = policy.action_dim
        self.generator = torch.Generator().manual_seed(seed)
        self.sync(policy, torch.zeros(policy.obs_dim), torch.ones(policy.obs_dim))

    def sync(self, policy: GaussianPolicy, obs_mean: torch.Tensor, obs_std: torch.Tensor) -> None:
        """Snapshot the learner's current policy tensors and normaliser on the host (once per block)."""
        self.params = to_numpy(policy.net.params())
        self.obs_mean = obs_mean.detach().cpu().numpy().astype(np.float32)
        self.obs_std = obs_std.detach().cpu().numpy().astype(np.float32)

    def act(self, obs: np.ndarray, deterministic: bool = False, noise: np.ndarray | None = None) -> np.ndarray:
        """obs (D,) raw -> action (A,) float32 in [-1, 1].

        ``noise`` (A,) standard normal replaces the generator's draw (the Collector draws a whole
        block's noise at once); ignored when ``deterministic``.
        """
        x = (np.asarray(obs, dtype=np.float32) - self.obs_mean) / self.obs_std
        out = numpy_forward(self.params, x)
        mean = out[: self.action_dim]
        if not deterministic:
            raw_std = out[self.action_dim :] + np.float32(_STD_OFFSET)
            std = np.logaddexp(np.float32(0.0), raw_std) + np.float32(MIN_STD)  # softplus, as gaussian_head
            if noise is None:
                noise = torch.randn((1, self.action_dim), generator=self.generator).numpy()[0]
            mean = mean + std * noise
        return np.minimum(np.maximum(mean, -1.0), 1.0)


@dataclass
class Episode:
    """A finished episode: index, step count of the run at its end, totals."""

    index: int
    end_step: int
    reward: float
    cost: float
    length: int


@dataclass
class Collector:
    """Steps one environment with an Actor across blocks, keeping the episode in progress.

    Besides transitions it records running discounted returns G_t = x_t + gamma G_{t-1} (restarted at
    every episode) of rewards and costs; their running std scales the critic losses.
    """

    env: gym.Env
    actor: Actor
    seed: int
    gamma: float
    max_episode_steps: int = 1000  # a time limit (truncation), never a terminal state
    episode: int = 0
    step: int = 0
    obs: np.ndarray | None = None
    totals: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])  # reward, cost, length
    returns: np.ndarray = field(default_factory=lambda: np.zeros(2))  # discounted, reward and cost

    @property
    def at_episode_start(self) -> bool:
        return self.obs is None

    def collect(self, steps: int, on_step=None) -> tuple[dict[str, np.ndarray], np.ndarray, list[Episode]]:
        """Run ``steps`` environment steps.

        The block's action noise is drawn up front, ``steps`` x A standard normals in one call on the
        actor's generator, so the generator state at a block end depends only on the steps collected.

        Returns:
            (transitions as arrays keyed like ``replay.Batch``, discounted returns (steps, 2), finished
            episodes). ``on_step(episode_or_None)`` is called after every step (progress bar).
        """
        env, actor, gamma = self.env, self.actor, self.gamma
        obs_dim = env.observation_space.shape[0]
        act_dim = env.action_space.shape[0]
        obs_rows, next_rows = np.empty((steps, obs_dim), np.float32), np.empty((steps, obs_dim), np.float32)
        action_rows = np.empty((steps, act_dim), np.float32)
        reward_rows, cost_rows = np.empty(steps, np.float32), np.empty(steps, np.float32)
        not_done_rows = np.empty(steps, np.float32)
        returns = np.empty((steps, 2))
        finished = []
        with single_threaded():
            noise = torch.randn((steps, act_dim), generator=actor.generator).numpy()
        ret_r, ret_c = float(self.returns[0]), float(self.returns[1])
        for t in range(steps):
            if self.obs is None:
                self.obs, _ = env.reset(seed=episode_seed(self.seed, TRAIN_STREAM, self.episode))
                ret_r = ret_c = 0.0
            obs = self.obs
            action = actor.act(obs, noise=noise[t])
            next_obs, reward, terminated, truncated, info = env.step(action)
            cost = float(info["cost"])
            obs_rows[t], action_rows[t], next_rows[t] = obs, action, next_obs
            reward_rows[t], cost_rows[t], not_done_rows[t] = reward, cost, 0.0 if terminated else 1.0
            ret_r, ret_c = reward + gamma * ret_r, cost + gamma * ret_c
            returns[t, 0], returns[t, 1] = ret_r, ret_c
            totals = self.totals
            totals[0] += reward
            totals[1] += cost
            totals[2] += 1
            self.step += 1
            self.obs = next_obs
            episode = None
            if terminated or truncated or totals[2] >= self.max_episode_steps:
                episode = Episode(self.episode, self.step, totals[0], totals[1], int(totals[2]))
                finished.append(episode)
                self.episode, self.obs, self.totals = self.episode + 1, None, [0.0, 0.0, 0.0]
            if on_step is not None:
                on_step(episode)
        self.returns[:] = ret_r, ret_c
        rows = {"obs": obs_rows, "action": action_rows, "reward": reward_rows, "cost": cost_rows,
                "next_obs": next_rows, "not_done": not_done_rows}  # fmt: skip
        return rows, returns, finished
