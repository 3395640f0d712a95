"""Training loop: the paper's schedule, CSV logs, atomic checkpoints and exact resume.

Schedule (reference-code facts, spec deep.md): ``initial_steps`` (10,000) environment steps with the
initial policy and no updates, then blocks of ``block`` (3,000) collected steps each followed by as
many updates (1 update per environment step). Normalisers are merged after each block's collection.

Checkpoints are written at block ends that are also episode boundaries (with the paper's settings
every block end is one: all five tasks have fixed 1000-step episodes). There, no episode is in
progress, and the next episode's reset seed depends only on (seed, episode index), so restoring the
networks, optimizer, duals, normalisers, replay buffer and RNG states continues the run exactly: on
CPU a resumed run ends with bit-identical parameters to an uninterrupted one.

Baselines (spec deep.md, "Baselines"): ``dr`` / ``dr-ood`` train the ``safe`` learner on envs that
re-draw the task's ``dr_in`` / ``dr_out`` parameter uniformly at every reset (the draw comes from the
env's generator, reseeded by each episode's reset seed, so resume stays exact); ``adv`` trains the
``safe`` learner on PR-MDP behaviour with an MPO adversary maximising cost (deep/adversary.py).

Run directory: config.json (the RunConfig, plus the derived training ``randomization``), episodes.csv,
blocks.csv, checkpoint.pt (full state, for --resume), policy.pt (the agent's policy + observation
normaliser, for ``ramu evaluate``; never the adversary), training.png (the learning curve, redrawn
as training goes: deep/curves.py) and, with ``tensorboard``, tensorboard/ (the CSVs as TensorBoard
events: deep/board.py).
"""

from __future__ import annotations

import json
import random
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

import ramu_ref
from deep import adversary, board, crpo, curves, envs
from deep.actor import Actor, Collector, episode_seed
from deep.io import CsvLog, atomic_text, atomic_torch_save, load_checkpoint
from deep.learner import METRICS, PRECISIONS, Hyperparameters, Learner, TargetSpec, target_spec
from deep.networks import TWINS
from deep.normalizer import RunningMeanStd
from deep.replay import ReplayBuffer

ALGOS = ("ramu", "ramu-expectation", "safe", "mpo", "dr", "dr-ood", "adv")
# The baselines train the safe learner (ordinary targets, CRPO + MPO); only their data differ.
LEARNER_ALGO = {"dr": "safe", "dr-ood": "safe", "adv": "safe"}
EPISODE_FIELDS = ("episode", "step", "reward", "cost", "length", "wall_time")
BLOCK_FIELDS = ("step", "updates", "collect_steps_per_s", "updates_per_s", *METRICS, "wall_time")
ADV_BLOCK_FIELDS = (*BLOCK_FIELDS[:-1], "adversary_action_fraction", *adversary.ADVERSARY_METRICS, "wall_time")
ACTOR_STREAM = 2  # seed stream of the actor's action noise
ADVERSARY_STREAM, ADVERSARY_ACTOR_STREAM, MIXING_STREAM = 3, 4, 5  # adv: networks/updates, noise, coin


@dataclass(frozen=True)
class RunConfig:
    """Everything that defines a run (saved as config.json; --resume reads it back)."""

    task: str
    algo: str = "ramu"
    risk_reward: str = "wang:0.75"
    risk_cost: str = "wang:0.75"
    eps: float = 0.1
    samples: int = 5
    steps: int = 1_000_000
    seed: int = 0
    device: str = "cpu"
    safety_coeff: float | None = None
    initial_steps: int = 10_000
    block: int = 3_000
    checkpoint_every: int = 50_000
    buffer_size: int = 1_000_000
    threads: int | None = None
    compile: bool = False  # torch.compile the update's losses (faster after a ~30-40 s compile)
    precision: str = "fp32"  # compute dtype of the update's network passes: fp32 (reference) or bf16
    estep_critic: str = "pessimistic"  # E-step / CRPO twins: pessimistic (reference) or first (faster)
    # Quick-run knobs (paper values by default): network width, batch size, E-step actions.
    hidden: int = 256
    batch_size: int = 256
    action_samples: int = 20
    episode_steps: int = 1000  # truncate episodes earlier (time limit, not terminal) for quick runs
    tensorboard: bool = False  # also write the CSV logs as TensorBoard events (deep/board.py)

    def validate(self) -> RunConfig:
        """Raise ValueError with a readable message for any invalid field; return self."""
        if self.task not in envs.TASKS:
            raise ValueError(f"unknown task {self.task!r}; choose from {', '.join(sorted(envs.TASKS))}")
        if self.algo not in ALGOS:
            raise ValueError(f"unknown algo {self.algo!r}; choose from {', '.join(ALGOS)}")
        for name in ("risk_reward", "risk_cost"):
            try:
                ramu_ref.parse_distortion(getattr(self, name))
            except ValueError as e:
                raise ValueError(f"--{name.replace('_', '-')}: {e}") from None
        if not 0.0 <= self.eps < 0.5:
            raise ValueError(f"--eps must lie in [0, 0.5) (factors 1 +- 2 eps stay positive), got {self.eps}")
        positive = ("samples", "steps", "block", "checkpoint_every", "buffer_size", "hidden", "batch_size",
                    "episode_steps")
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.initial_steps < 0:
            raise ValueError(f"--initial-steps must be >= 0, got {self.initial_steps}")
        if self.episode_steps > envs.EPISODE_STEPS:
            raise ValueError(f"--episode-steps must be <= {envs.EPISODE_STEPS}, got {self.episode_steps}")
        if self.tensorboard and not board.available():
            raise ValueError(f"--tensorboard needs the tensorboard package: {board.INSTALL_HINT}")
        if self.action_samples < 2:
            raise ValueError(f"--action-samples must be >= 2, got {self.action_samples}")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"--threads must be >= 1, got {self.threads}")
        if self.safety_coeff is not None and not 0.0 <= self.safety_coeff <= 1.0:
            raise ValueError(f"--safety-coeff must lie in [0, 1], got {self.safety_coeff}")
        if self.device not in ("cpu", "cuda") and not self.device.startswith("cuda:"):
            raise ValueError(f"--device must be cpu or cuda, got {self.device!r}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"--precision must be one of {', '.join(PRECISIONS)}, got {self.precision!r}")
        if self.estep_critic not in TWINS:
            raise ValueError(f"--estep-critic must be one of {', '.join(TWINS)}, got {self.estep_critic!r}")
        if self.device.startswith("cuda") and not torch.cuda.is_available():
            raise ValueError("--device cuda requested but torch sees no CUDA device")
        return self

    def randomization(self) -> dict[str, tuple[float, float]] | None:
        """The training envs' per-reset randomization (``dr``: the task's dr_in, ``dr-ood``: dr_out)."""
        spec = envs.TASKS[self.task]
        ranges = {"dr": spec.dr_in, "dr-ood": spec.dr_out}.get(self.algo)
        return None if ranges is None else ranges.as_randomization()

    def record(self) -> dict:
        """config.json's content: the fields, plus the derived training randomization (null if none)."""
        return {**asdict(self), "randomization": self.randomization()}

    def hyperparameters(self) -> Hyperparameters:
        return Hyperparameters(
            hidden=self.hidden, batch_size=self.batch_size, action_samples=self.action_samples,
            estep_critic=self.estep_critic, precision=self.precision,
        )  # fmt: skip

    def target_spec(self, hp: Hyperparameters) -> TargetSpec:
        budget = crpo.discounted_budget(envs.SAFETY_BUDGET, envs.EPISODE_STEPS, hp.gamma)
        algo = LEARNER_ALGO.get(self.algo, self.algo)
        return target_spec(algo, self.samples, self.eps, self.risk_reward, self.risk_cost, budget)

    @classmethod
    def load(cls, run_dir: Path) -> RunConfig:
        path = Path(run_dir) / "config.json"
        if not path.exists():
            raise ValueError(f"{run_dir} is not a run directory (no config.json)")
        data = json.loads(path.read_text())
        # Runs from before the option used twin 0 in the E-step: a resume continues them as they were.
        data.setdefault("estep_critic", "first")
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in known})


class Run:
    """The mutable state of one training run, with (de)serialisation of all of it."""

    def __init__(self, config: RunConfig, env: gym.Env | None = None, hp: Hyperparameters | None = None) -> None:
        self.config, self.hp = config, hp if hp is not None else config.hyperparameters()
        if config.threads is not None:
            torch.set_num_threads(config.threads)
        self.env = env if env is not None else make_training_env(config)
        obs_dim, action_dim = self.env.observation_space.shape[0], self.env.action_space.shape[0]
        self.learner = Learner(
            obs_dim, action_dim, config.target_spec(self.hp), self.hp, config.device, config.seed, config.compile
        )
        self.buffer = ReplayBuffer(config.buffer_size, obs_dim, action_dim, self.learner.device)
        self.actor = Actor(self.learner.nets.policy, episode_seed(config.seed, ACTOR_STREAM))
        behaviour = self.actor
        self.adversary: adversary.Adversary | None = None
        if config.algo == "adv":
            self.adversary = adversary.Adversary(
                obs_dim, action_dim, self.hp, self.learner.device, episode_seed(config.seed, ADVERSARY_STREAM)
            )
            self.adversary_actor = Actor(self.adversary.policy, episode_seed(config.seed, ADVERSARY_ACTOR_STREAM))
            behaviour = self.mixed_actor = adversary.MixedActor(
                self.actor, self.adversary_actor, adversary.ADVERSARY_PROBABILITY,
                episode_seed(config.seed, MIXING_STREAM),
            )  # fmt: skip
        self.collector = Collector(self.env, behaviour, config.seed, self.hp.gamma, config.episode_steps)
        self.obs_stats = RunningMeanStd((obs_dim,))
        self.return_stats = RunningMeanStd((2,))
        self.last_checkpoint = 0

    @property
    def step(self) -> int:
        return self.collector.step

    def policy_state(self) -> dict:
        """What ``ramu evaluate`` needs: the policy, the observation normaliser and the step."""
        return {
            "policy": self.learner.nets.policy.state_dict(),
            "obs_mean": self.learner.obs_mean.cpu(),
            "obs_std": self.learner.obs_std.cpu(),
            "step": self.step,
        }

    def state_dict(self, log_sizes: dict[str, int]) -> dict:
        c = self.collector
        return {
            "config": asdict(self.config),
            "learner": self.learner.state_dict(),
            "buffer": self.buffer.state_dict(),
            "obs_stats": self.obs_stats.state_dict(),
            "return_stats": self.return_stats.state_dict(),
            "collector": {"episode": c.episode, "step": c.step, "actor_generator": self.actor.generator.get_state()},
            "rng": {"python": random.getstate(), "numpy": numpy_rng_state(), "torch": torch.get_rng_state()},
            "log_sizes": log_sizes,
            **({} if self.adversary is None else {"adversary": {
                "learner": self.adversary.state_dict(), "mixing": self.mixed_actor.state_dict(),
                "actor_generator": self.adversary_actor.generator.get_state(),
            }}),
        }  # fmt: skip

    def load_state_dict(self, state: dict) -> None:
        self.learner.load_state_dict(state["learner"])
        self.buffer.load_state_dict(state["buffer"])
        self.obs_stats.load_state_dict(state["obs_stats"])
        self.return_stats.load_state_dict(state["return_stats"])
        c = state["collector"]
        self.collector.episode, self.collector.step = c["episode"], c["step"]
        self.actor.generator.set_state(c["actor_generator"])
        if self.adversary is not None:
            self.adversary.load_state_dict(state["adversary"]["learner"])
            self.mixed_actor.load_state_dict(state["adversary"]["mixing"])
            self.adversary_actor.generator.set_state(state["adversary"]["actor_generator"])
        random.setstate(state["rng"]["python"])
        set_numpy_rng_state(state["rng"]["numpy"])
        torch.set_rng_state(state["rng"]["torch"])
        self.last_checkpoint = self.step

    def block_length(self) -> tuple[int, bool]:
        """(steps to collect next, whether they belong to the initial no-update phase)."""
        cfg = self.config
        initial = self.step < cfg.initial_steps
        length = cfg.initial_steps - self.step if initial else cfg.block
        return min(length, cfg.steps - self.step), initial

    def run_block(self, on_step: Callable | None) -> tuple[list, dict]:
        """Collect one block, merge normalisers, fill the buffer, then one update per collected step."""
        length, initial = self.block_length()
        learner, adv = self.learner, self.adversary
        self.actor.sync(learner.nets.policy, learner.obs_mean, learner.obs_std)
        if adv is not None:
            self.adversary_actor.sync(adv.policy, learner.obs_mean, learner.obs_std)
        start = time.perf_counter()
        rows, returns, episodes = self.collector.collect(length, on_step)
        collect_time = time.perf_counter() - start
        self.buffer.extend(rows)
        self.obs_stats.update(rows["obs"])
        self.return_stats.update(returns)
        learner.set_normalizers(
            self.obs_stats.mean, self.obs_stats.std(self.hp.obs_std_floor), self.return_stats.std(self.hp.return_std_floor)
        )
        updates = 0 if initial else length
        start = time.perf_counter()
        for _ in range(updates):
            learner.update(self.buffer.sample(self.hp.batch_size, learner.generator))
            if adv is not None:
                adv.after_agent_update(self.buffer, learner.nets.target_critics, learner.state())
        metrics = learner.pop_metrics() if updates else {}
        if adv is not None:
            metrics |= {"adversary_action_fraction": self.mixed_actor.pop_adversary_steps() / length,
                        **adv.pop_metrics()}  # fmt: skip
        update_time = time.perf_counter() - start
        block = {
            "step": self.step, "updates": updates, "collect_steps_per_s": length / max(collect_time, 1e-9),
            "updates_per_s": updates / update_time if updates else "", **metrics,
        }  # fmt: skip
        return episodes, block

    def checkpoint_due(self) -> bool:
        cfg = self.config
        due = self.step - self.last_checkpoint >= cfg.checkpoint_every or self.step >= cfg.steps
        return due and self.collector.at_episode_start


def numpy_rng_state() -> tuple:
    """numpy's legacy global RNG state with its key array as a list (plain containers only)."""
    name, keys, pos, has_gauss, cached = np.random.get_state()  # noqa: NPY002
    return name, keys.tolist(), pos, has_gauss, cached


def set_numpy_rng_state(state: tuple) -> None:
    name, keys, pos, has_gauss, cached = state
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))  # noqa: NPY002


def make_training_env(config: RunConfig) -> gym.Env:
    """The task's training env; dr/dr-ood re-draw their parameter at every reset (never repeating, so
    a 1-model cache: each cached model holds ~12.6 MB)."""
    randomization = config.randomization()
    if randomization is None:
        return envs.make(config.task, safety_coeff=config.safety_coeff)
    return envs.make(config.task, safety_coeff=config.safety_coeff, randomization=randomization, cache_size=1)


def train(
    config: RunConfig, run_dir: Path, resume: bool = False, on_block: Callable[[int], None] | None = None,
    progress: bool = True, env: gym.Env | None = None,
) -> Run:  # fmt: skip
    """Train (or, with ``resume``, continue from run_dir/checkpoint.pt) until ``config.steps``.

    ``on_block(step)`` is called after every block (and after its checkpoint, if one was due).
    ``env`` replaces ``envs.make(config.task)`` (tests use small fake environments).
    """
    config.validate()
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    run = Run(config, env)
    logs = {"episodes": run_dir / "episodes.csv", "blocks": run_dir / "blocks.csv"}
    if resume:
        state = load_checkpoint(run_dir / "checkpoint.pt")
        run.load_state_dict(state)
        for name, path in logs.items():
            CsvLog.truncate(path, state["log_sizes"][name])
    else:
        for path in logs.values():
            path.unlink(missing_ok=True)
    atomic_text(json.dumps(config.record(), indent=2) + "\n", run_dir / "config.json")
    episode_log = CsvLog(logs["episodes"], EPISODE_FIELDS)
    block_log = CsvLog(logs["blocks"], ADV_BLOCK_FIELDS if config.algo == "adv" else BLOCK_FIELDS)
    events = board.BoardLog(run_dir, {"episode": logs["episodes"], "block": logs["blocks"]}) \
        if config.tensorboard else None  # fmt: skip
    plot = curves.TrainingPlot(run_dir, config)
    started = time.time()
    bar = tqdm(total=config.steps, initial=run.step, unit="step", disable=not progress, dynamic_ncols=True)
    postfix: dict[str, str] = {}

    def log_row(log: CsvLog, prefix: str, row: dict) -> None:
        log.write(row)
        if events is not None:
            events.add(prefix, row)

    def on_step(episode) -> None:
        bar.update(1)
        if episode is not None:
            postfix.update(ep_reward=f"{episode.reward:.1f}", ep_cost=f"{episode.cost:.0f}")
            bar.set_postfix(postfix, refresh=False)

    try:
        while run.step < config.steps:
            episodes, block = run.run_block(on_step)
            wall = time.time() - started
            for ep in episodes:
                log_row(episode_log, "episode", {"episode": ep.index, "step": ep.end_step, "reward": ep.reward,
                                                 "cost": ep.cost, "length": ep.length, "wall_time": wall})  # fmt: skip
            log_row(block_log, "block", {**block, "wall_time": wall})
            if block["updates"]:
                postfix["upd/s"] = f"{block['updates_per_s']:.1f}"
                bar.set_postfix(postfix, refresh=False)
            if run.checkpoint_due():
                sizes = {"episodes": episode_log.size(), "blocks": block_log.size()}
                atomic_torch_save(run.state_dict(sizes), run_dir / "checkpoint.pt")
                atomic_torch_save(run.policy_state(), run_dir / "policy.pt")
                run.last_checkpoint = run.step
            plot.update()  # training.png, at most once per block and per PLOT_EVERY_SECONDS
            if on_block is not None:
                on_block(run.step)
        atomic_torch_save(run.policy_state(), run_dir / "policy.pt")
        plot.update(force=True)
    finally:
        bar.close()
        episode_log.close()
        block_log.close()
        if events is not None:
            events.close()
    return run
