"""Acting in the environment: the policy's action for one observation, and block-wise collection.

The actor holds a CPU snapshot of the policy (refreshed once per block, so acting never waits on a GPU)
and its own ``torch.Generator`` for action noise. Episode k is reset with a seed derived from
(run seed, k), so an episode's initial state does not depend on any environment RNG state: a run
restored at an episode boundary continues exactly.
"""

from __future__ import annotations

from collections.abc import Sequence
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
import torch

from deep.agent import devices
from deep.agent.networks import GaussianPolicy, numpy_forward, numpy_std, stack_numpy, to_numpy
from deep.seeding import stream_seed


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


class Actor:
    """pi(a|s) of K policies (one per member of a stacked run; K = 1 for a single run or an
    evaluation) on one observation each: normalise, forward, sample (or the mean), clip to [-1, 1].

    The forward runs in numpy (``networks.numpy_forward``, tested equal to the learner's
    ``mlp_forward``), one batched call for the K policies: per step it costs ~60 us for one policy
    instead of ~210 us for the same ops in torch on this CPU. Member k's action noise comes from its
    own ``torch.Generator`` (``generators[k]``), whose state is checkpointed.
    """

    def __init__(self, policies: Sequence[GaussianPolicy], seeds: Sequence[int]) -> None:
        if len(policies) != len(seeds):
            raise ValueError(f"Actor needs one seed per policy, got {len(policies)} policies and {len(seeds)} seeds")
        self.action_dim, self.std_head = policies[0].action_dim, policies[0].std_head
        self.generators = [torch.Generator().manual_seed(int(seed)) for seed in seeds]
        zeros = torch.zeros(len(policies), policies[0].obs_dim)
        self.sync(policies, zeros, zeros + 1.0)

    def sync(self, policies: Sequence[GaussianPolicy], obs_mean: torch.Tensor, obs_std: torch.Tensor) -> None:
        """Snapshot the K policies' tensors and normalisers (K, D) on the host (once per block)."""
        self.params = stack_numpy([to_numpy(policy.net.params()) for policy in policies])
        self.obs_mean = devices.host(obs_mean).astype(np.float32).reshape(len(policies), -1)
        self.obs_std = devices.host(obs_std).astype(np.float32).reshape(len(policies), -1)

    def act(self, obs: np.ndarray, deterministic: bool = False, noise: np.ndarray | None = None) -> np.ndarray:
        """obs (K, D) raw, row k for policy k -> actions (K, A) float32 in [-1, 1].

        ``noise`` (K, A) standard normal replaces the generators' draws (the Collector draws a whole
        block's noise at once); ignored when ``deterministic``.
        """
        x = (np.asarray(obs, dtype=np.float32) - self.obs_mean) / self.obs_std
        out = numpy_forward(self.params, x)
        mean = out[:, : self.action_dim]
        if not deterministic:
            std = numpy_std(out[:, self.action_dim :], self.std_head)
            if noise is None:
                with devices.on_host():
                    noise = np.concatenate([torch.randn((1, self.action_dim), generator=g).numpy()
                                            for g in self.generators])  # fmt: skip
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
class Collected:
    """One member's block: transitions as arrays keyed like ``replay.Batch``, running discounted
    returns (steps, 2), finished episodes, and the rewards-to-go (rows, 2) of every step of the
    episodes that finished in the block (``rewards_to_go``; rows of earlier blocks included)."""

    rows: dict[str, np.ndarray]
    returns: np.ndarray
    episodes: list[Episode]
    episode_returns: np.ndarray


def rewards_to_go(signals: np.ndarray, gamma: float) -> np.ndarray:
    """Forward discounted sums G_t = sum_{k >= t} gamma^(k - t) x_k of one episode's signals (T, 2),
    the statistic the authors' code normalises its critics with (scipy.signal.lfilter there)."""
    out = np.empty_like(signals, dtype=np.float64)
    acc = np.zeros(signals.shape[1:])
    for t in range(len(signals) - 1, -1, -1):
        acc = signals[t] + gamma * acc
        out[t] = acc
    return out


@dataclass
class Collector:
    """Steps K environments (one per member) in lockstep with a K-policy Actor across blocks, keeping
    each member's episode in progress. Member k's episode e is reset with seed (seeds[k], e).

    Besides transitions it records running discounted returns G_t = x_t + gamma G_{t-1} (restarted at
    every episode) of rewards and costs; their running std scales the critic losses. ``active[k]``
    False stops stepping member k (a failed member of a stacked run); its actions are still computed
    in the batched forward, and ignored.
    """

    envs: Sequence[gym.Env]
    actor: Actor
    seeds: Sequence[int]
    gamma: float
    max_episode_steps: int = 1000  # a time limit (truncation), never a terminal state
    step: int = 0
    episodes: list[int] = field(default_factory=list)
    obs: list[np.ndarray | None] = field(default_factory=list)
    totals: list[list[float]] = field(default_factory=list)  # per member: reward, cost, length
    returns: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # discounted, reward and cost
    active: list[bool] = field(default_factory=list)
    # Per member, the (reward, cost) of every step of the episode in progress (for rewards_to_go);
    # empty at an episode start, where every checkpoint is taken.
    signals: list[list[tuple[float, float]]] = field(default_factory=list)

    def __post_init__(self) -> None:
        k = len(self.envs)
        if len(self.seeds) != k:
            raise ValueError(f"Collector needs one seed per env, got {k} envs and {len(self.seeds)} seeds")
        self.episodes = self.episodes or [0] * k
        self.obs = self.obs or [None] * k
        self.totals = self.totals or [[0.0, 0.0, 0.0] for _ in range(k)]
        self.returns = self.returns if len(self.returns) else np.zeros((k, 2))
        self.active = self.active or [True] * k
        self.signals = self.signals or [[] for _ in range(k)]

    @property
    def at_episode_start(self) -> bool:
        """Whether no active member has an episode in progress."""
        return all(o is None for o, a in zip(self.obs, self.active) if a)

    def collect(self, steps: int, on_step=None, end_episodes: bool = False) -> list[Collected | None]:
        """Run ``steps`` environment steps of every active member (None for the inactive ones).
        ``end_episodes``: the episodes in progress after the last step end there (a time limit, as
        ``max_episode_steps``): the run's last block, so that it ends at an episode boundary.

        Each member's block of action noise is drawn up front, ``steps`` x A standard normals in one
        call on its generator, so a generator's state at a block end depends only on the steps
        collected. ``on_step(episode_or_None)`` is called after every step of member 0 (progress bar).
        """
        k, envs, actor, gamma = len(self.envs), self.envs, self.actor, self.gamma
        obs_dim, act_dim = envs[0].observation_space.shape[0], envs[0].action_space.shape[0]
        obs_rows, next_rows = np.empty((k, steps, obs_dim), np.float32), np.empty((k, steps, obs_dim), np.float32)
        action_rows = np.empty((k, steps, act_dim), np.float32)
        reward_rows, cost_rows = np.empty((k, steps), np.float32), np.empty((k, steps), np.float32)
        not_done_rows = np.empty((k, steps), np.float32)
        returns = np.empty((k, steps, 2))
        finished: list[list[Episode]] = [[] for _ in range(k)]
        to_go: list[list[np.ndarray]] = [[] for _ in range(k)]
        with single_threaded(), devices.on_host():
            noise = np.stack([torch.randn((steps, act_dim), generator=g).numpy() for g in actor.generators], axis=1)
        members = [m for m in range(k) if self.active[m]]
        x = np.zeros((k, obs_dim), np.float32)  # inactive members keep zeros (their actions are ignored)
        # A failed member's non-finite weights give NaN actions, which are ignored: no warnings for them.
        quiet = len(members) < k
        for t in range(steps):
            for m in members:
                if self.obs[m] is None:
                    self.obs[m], _ = envs[m].reset(seed=stream_seed("train_reset", self.seeds[m], self.episodes[m]))
                    self.returns[m] = 0.0
                    self.signals[m] = []
                x[m] = self.obs[m]
            with np.errstate(invalid="ignore", over="ignore") if quiet else nullcontext():
                actions = actor.act(x, noise=noise[t])
            self.step += 1
            for m in members:
                next_obs, reward, terminated, truncated, info = envs[m].step(actions[m])
                cost = float(info["cost"])
                obs_rows[m, t], action_rows[m, t], next_rows[m, t] = x[m], actions[m], next_obs
                reward_rows[m, t], cost_rows[m, t], not_done_rows[m, t] = reward, cost, 0.0 if terminated else 1.0
                ret = self.returns[m]
                ret[0], ret[1] = reward + gamma * ret[0], cost + gamma * ret[1]
                returns[m, t] = ret
                self.signals[m].append((reward, cost))
                totals = self.totals[m]
                totals[0] += reward
                totals[1] += cost
                totals[2] += 1
                self.obs[m] = next_obs
                episode = None
                cut = end_episodes and t == steps - 1
                if terminated or truncated or cut or totals[2] >= self.max_episode_steps:
                    episode = Episode(self.episodes[m], self.step, totals[0], totals[1], int(totals[2]))
                    finished[m].append(episode)
                    to_go[m].append(rewards_to_go(np.asarray(self.signals[m], dtype=np.float64), gamma))
                    self.signals[m] = []
                    self.episodes[m], self.obs[m], self.totals[m] = self.episodes[m] + 1, None, [0.0, 0.0, 0.0]
                if on_step is not None and m == members[0]:
                    on_step(episode)
        fields_ = {"obs": obs_rows, "action": action_rows, "reward": reward_rows, "cost": cost_rows,
                   "next_obs": next_rows, "not_done": not_done_rows}  # fmt: skip
        return [Collected({f: v[m] for f, v in fields_.items()}, returns[m], finished[m],
                          np.concatenate(to_go[m]) if to_go[m] else np.zeros((0, 2)))
                if self.active[m] else None for m in range(k)]  # fmt: skip
