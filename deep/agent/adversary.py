"""Adversarial RL baseline (``--algo adv``): action-robust PR-MDP (Tessler et al. 2019; docs/deep.md, *The algorithm as implemented*).

With probability ``ADVERSARY_PROBABILITY`` (0.1) per step the executed action is the adversary's
instead of the agent's. The adversary is a policy of the agent's architecture, trained with the
same MPO improvement (``learner.mpo_improvement``) to MAXIMISE cost: its E-step values are the
agent's target cost critic with positive sign (``learner.estep_values``; by default the pessimistic
twin, i.e. the larger cost, as in the reference); one adversary update per ``UPDATE_EVERY`` (10)
agent updates. The agent itself is the ``safe`` learner, unchanged; evaluation uses only the agent.

Pieces (composed from outside the actor/learner modules):
- ``MixedActor``: an Actor-like object (``act``) choosing per step between the agent's and the
  adversary's Actor with its own seeded generator; the Collector records the action it returns,
  i.e. the executed one.
- ``adversary_losses``: the pure update (shapes in its docstring); ``Adversary``: its shell
  (networks, optimizer, duals, generator, checkpoint state).
"""

from __future__ import annotations

import copy
from typing import Protocol

import numpy as np
import torch

from deep.agent import devices
from deep.agent.actor import Actor
from deep.agent.learner import MetricSums, initial_log_alphas, mpo_adam
from deep.agent.networks import Critics, GaussianPolicy, polyak_update
from deep.agent.replay import Batch, ReplayBuffer
from deep.agent.targets import COST
from deep.agent.update import State, compute_dtype, estep_values, mpo_improvement, normalize
from deep.config import Hyperparameters
from deep.seeding import stream_seed

ADVERSARY_PROBABILITY = 0.1  # per step, the executed action is the adversary's (Tessler et al.'s alpha)
UPDATE_EVERY = 10  # agent updates per adversary update
ADVERSARY_METRICS = ("adversary_policy_loss", "adversary_q_cost", "adversary_temperature", "adversary_kl_mean")


class ActsOnObservations(Protocol):
    """What MixedActor needs of an Actor: ``act`` (on (1, D) observations) and the noise ``generators``."""

    generators: list[torch.Generator]

    def act(self, obs: np.ndarray, deterministic: bool = False, **noise) -> np.ndarray: ...


class MixedActor:
    """PR-MDP behaviour: per step, the adversary's action with probability ``probability``, else the agent's.

    One member (observations (1, D)): the adversary baseline trains one seed per process. Only the
    chosen actor is queried. ``generators`` are the agent's: a Collector that pre-draws a block's
    action noise from them passes the step's ``noise`` to ``act``, which goes to the agent only;
    the adversary draws its own noise from its own generator. ``adversary_steps`` counts the
    adversary's executed actions since the last ``pop_adversary_steps``.
    """

    def __init__(
        self, agent: ActsOnObservations, adversary: ActsOnObservations, probability: float, seed: int
    ) -> None:
        if not 0.0 <= probability <= 1.0:
            raise ValueError(f"adversary probability must lie in [0, 1], got {probability}")
        self.agent, self.adversary, self.probability = agent, adversary, probability
        self.rng = np.random.Generator(np.random.PCG64(seed))
        self.adversary_steps = 0

    @property
    def generators(self) -> list[torch.Generator]:
        return self.agent.generators

    def act(self, obs: np.ndarray, deterministic: bool = False, **noise) -> np.ndarray:
        """obs (1, D) -> the executed action (1, A); ``noise`` (the agent's pre-drawn step noise, if any)."""
        if self.rng.random() < self.probability:
            self.adversary_steps += 1
            return self.adversary.act(obs, deterministic)
        return self.agent.act(obs, deterministic, **noise)

    def pop_adversary_steps(self) -> int:
        steps, self.adversary_steps = self.adversary_steps, 0
        return steps

    def state_dict(self) -> dict:
        return {"rng": self.rng.bit_generator.state, "adversary_steps": self.adversary_steps}

    def load_state_dict(self, state: dict) -> None:
        self.rng.bit_generator.state = state["rng"]
        self.adversary_steps = int(state["adversary_steps"])


def adversary_losses(
    policy: GaussianPolicy, target_policy: GaussianPolicy, target_critics: Critics, state: State, batch: Batch,
    action_noise: torch.Tensor, hp: Hyperparameters,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:  # fmt: skip
    """The adversary's MPO loss: E-step on the target cost Q with positive sign (maximise cost).

    Args:
        policy, target_policy: the adversary's online and target policies.
        target_critics: the agent's target critics; the cost objective only, its twins combined as in the
            agent's E-step (``hp.estep_critic``: pessimistic = the maximum cost, as the reference).
        state: normaliser from the agent's learner; duals, warm starts and bounds of the adversary.
        batch: B replay transitions; action_noise: (N, B, A) standard normal.
    Returns:
        (loss (), solved log temperatures (2,), metrics (len(ADVERSARY_METRICS),)).
    """
    obs, dtype = normalize(batch.obs, state), compute_dtype(hp)
    with torch.no_grad():
        mean_target, std_target = target_policy(obs, dtype)
        actions = mean_target + std_target * action_noise  # (N, B, A)
    q_cost = estep_values(target_critics, obs, actions, hp, COST)  # (N, B)
    mean, std = policy(obs, dtype)
    policy_loss, dual_loss, log_temperatures, _, diag = mpo_improvement(
        q_cost, actions, mean_target, std_target, mean, std, state, hp
    )
    metrics = torch.stack([policy_loss.detach(), q_cost.mean(), log_temperatures[0].exp(), diag["kl_mean"].sum()])
    return policy_loss + dual_loss, log_temperatures, metrics


class Adversary:
    """The adversary's policy (online + target), M-step duals, Adam, generator and update schedule.

    ``after_agent_update`` is called after every agent update and runs one adversary update every
    ``update_every`` calls, on its own batch drawn with its own generator (the agent's random
    streams are those of ``safe``).
    """

    def __init__(
        self, obs_dim: int, action_dim: int, hp: Hyperparameters, device: torch.device, seed: int,
        update_every: int = UPDATE_EVERY,
    ) -> None:  # fmt: skip
        self.hp, self.device, self.update_every = hp, torch.device(device), update_every
        with devices.on_host():  # initialised on the host, then moved, as the agent's networks
            torch.manual_seed(seed)
            policy = GaussianPolicy(obs_dim, action_dim, hp.hidden)
            target = copy.deepcopy(policy).requires_grad_(False)
        self.policy, self.target_policy = (devices.to_device(m, self.device) for m in (policy, target))
        self.log_alphas = initial_log_alphas(hp, action_dim, self.device).requires_grad_(True)
        self.optimizer = mpo_adam(hp, list(self.policy.parameters()), self.log_alphas)
        self.log_temperatures = torch.zeros(2, device=self.device)
        self.generator = devices.generator(self.device, seed)
        self.agent_updates = 0
        self.metrics = MetricSums(ADVERSARY_METRICS, 1, self.device)

    def state(self, agent_state: State) -> State:
        """The agent's State with the adversary's duals and temperature warm start."""
        return agent_state._replace(log_alphas=self.log_alphas, log_temperatures=self.log_temperatures)

    def after_agent_update(self, buffer: ReplayBuffer, target_critics: Critics, agent_state: State) -> None:
        self.agent_updates += 1
        if self.agent_updates % self.update_every == 0:
            self.update(buffer.sample(self.hp.batch_size, self.generator), target_critics, agent_state)

    def update(self, batch: Batch, target_critics: Critics, agent_state: State) -> None:
        """One gradient step of the adversary's policy and duals, then Polyak averaging of its target."""
        hp = self.hp
        noise = torch.randn(hp.action_samples, *batch.action.shape, generator=self.generator, device=self.device)
        loss, log_temperatures, metrics = adversary_losses(
            self.policy, self.target_policy, target_critics, self.state(agent_state), batch, noise, hp
        )
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.optimizer.param_groups[0]["params"], hp.grad_clip)
        self.optimizer.step()
        polyak_update(self.target_policy, self.policy, hp.tau)
        self.log_temperatures = log_temperatures
        self.metrics.add(metrics)

    def pop_metrics(self) -> dict[str, float]:
        """Means since the last call ("" for a block without adversary updates)."""
        return self.metrics.pop()[0]

    def state_dict(self) -> dict:
        return {
            "policy": self.policy.state_dict(),
            "target_policy": self.target_policy.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "log_alphas": self.log_alphas.detach().clone(),
            "log_temperatures": self.log_temperatures.clone(),
            "generator": self.generator.get_state(),
            "agent_updates": self.agent_updates,
            **self.metrics.state_dict(0),
        }

    def load_state_dict(self, state: dict) -> None:
        self.policy.load_state_dict(state["policy"])
        self.target_policy.load_state_dict(state["target_policy"])
        with torch.no_grad():
            self.log_alphas.copy_(state["log_alphas"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.log_temperatures = state["log_temperatures"].to(self.device)
        self.generator.set_state(state["generator"])
        self.agent_updates = int(state["agent_updates"])
        self.metrics.load_state_dict([state])


class AdversarialTraining:
    """The ``adv`` baseline as a run extension (deep/run/train.py ``Extension``): the adversary learner,
    its actor and the PR-MDP behaviour policy around the agent's actor; one seed per run.

    Its random streams (deep/seeding.py) are the run's "adversary" (networks, batches),
    "adversary_actor" (action noise) and "adversary_mixing" (whose action is executed)."""

    key = "adversary"
    block_fields = ("adversary_action_fraction", *ADVERSARY_METRICS)

    def __init__(self, run) -> None:
        seed, learner = run.config.seed, run.learner
        self.adversary = Adversary(learner.obs_dim, learner.action_dim, run.hp, learner.device,
                                   stream_seed("adversary", seed))  # fmt: skip
        self.actor = Actor([self.adversary.policy], [stream_seed("adversary_actor", seed)])
        self.mixed = MixedActor(run.actor, self.actor, ADVERSARY_PROBABILITY, stream_seed("adversary_mixing", seed))

    def behaviour(self, actor) -> MixedActor:
        return self.mixed

    def sync(self, learner) -> None:
        self.actor.sync([self.adversary.policy], learner.obs_mean, learner.obs_std)

    def after_update(self, run) -> None:
        self.adversary.after_agent_update(run.buffers[0], run.learner.nets.target_critics, run.learner.state())

    def pop_metrics(self, length: int) -> dict:
        return {"adversary_action_fraction": self.mixed.pop_adversary_steps() / length, **self.adversary.pop_metrics()}

    def state_dict(self) -> dict:
        return {"learner": self.adversary.state_dict(), "mixing": self.mixed.state_dict(),
                "actor_generator": self.actor.generators[0].get_state()}  # fmt: skip

    def load_state_dict(self, state: dict) -> None:
        self.adversary.load_state_dict(state["learner"])
        self.mixed.load_state_dict(state["mixing"])
        self.actor.generators[0].set_state(state["actor_generator"])
