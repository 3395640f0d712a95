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

import dataclasses
import json
import math
import random
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

import ramu_ref
from deep import adversary, board, crpo, curves, envs
from deep.actor import Actor, Collector, episode_seed
from deep.io import ERROR_FILE, CsvLog, atomic_text, atomic_torch_save_all, load_checkpoint, write_error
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
    learning_rate: float = 1e-4  # Adam, policy and critics (paper Table 5); other values are not the paper's
    # Diagnostic knobs of docs/results.md's MPO sanity check; other values are not the paper's.
    tau: float = 5e-3  # Polyak rate of every target network (paper Table 5)
    init_log_alpha_std: float = 1000.0  # softplus-raw initial covariance-KL multiplier (Acme's MPO)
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
        if not (math.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise ValueError(f"--learning-rate must be a finite number > 0, got {self.learning_rate}")
        if not (math.isfinite(self.tau) and 0.0 < self.tau <= 1.0):
            raise ValueError(f"--tau must lie in (0, 1] (1 = copy the online networks), got {self.tau}")
        if not math.isfinite(self.init_log_alpha_std):
            raise ValueError(f"--init-log-alpha-std must be a finite number, got {self.init_log_alpha_std}")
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
            learning_rate=self.learning_rate, tau=self.tau, init_log_alpha_std=self.init_log_alpha_std,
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


def check_stackable(configs: Sequence[RunConfig]) -> None:
    """Raise ValueError unless ``configs`` are runs that differ only by seed (they can share a process)."""
    if not configs:
        raise ValueError("no run to train")
    seeds = [c.seed for c in configs]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds has duplicates: {seeds}")
    first = dataclasses.replace(configs[0], seed=0)
    for c in configs[1:]:
        if dataclasses.replace(c, seed=0) != first:
            diff = [f.name for f in fields(RunConfig) if f.name != "seed" and getattr(c, f.name) != getattr(first, f.name)]
            raise ValueError(f"stacked runs must differ only by seed; seed {c.seed} differs in {', '.join(diff)}")
    if configs[0].algo == "adv" and len(configs) > 1:
        raise ValueError("--algo adv trains one seed per process (its adversary learner is not stacked); "
                         "give one --seed")  # fmt: skip


class Run:
    """The mutable state of K training runs that differ only by seed, stacked in one process (K = 1:
    a single run): one Learner of K members; per member k an env, a replay buffer, normalisers and
    the episode bookkeeping of the shared lockstep Collector. (De)serialised per member in the
    single-run checkpoint format (``state_dict(k)``), so any member can also be resumed alone.
    """

    def __init__(
        self, configs: RunConfig | Sequence[RunConfig], envs_: gym.Env | Sequence[gym.Env] | None = None,
        hp: Hyperparameters | None = None,
    ) -> None:  # fmt: skip
        configs = [configs] if isinstance(configs, RunConfig) else list(configs)
        check_stackable(configs)
        self.configs, self.config = configs, configs[0]
        config = self.config
        self.hp = hp if hp is not None else config.hyperparameters()
        if config.threads is not None:
            torch.set_num_threads(config.threads)
        if envs_ is None:
            envs_ = [make_training_env(c) for c in configs]
        self.envs = [envs_] if isinstance(envs_, gym.Env) else list(envs_)
        if len(self.envs) != len(configs):
            raise ValueError(f"need one env per run, got {len(self.envs)} envs for {len(configs)} runs")
        obs_dim, action_dim = self.envs[0].observation_space.shape[0], self.envs[0].action_space.shape[0]
        seeds = [c.seed for c in configs]
        self.learner = Learner(
            obs_dim, action_dim, config.target_spec(self.hp), self.hp, config.device, seeds, config.compile
        )
        self.buffers = [ReplayBuffer(config.buffer_size, obs_dim, action_dim, self.learner.device) for _ in configs]
        self.actor = Actor([m.policy for m in self.learner.members], [episode_seed(s, ACTOR_STREAM) for s in seeds])
        behaviour = self.actor
        self.adversary: adversary.Adversary | None = None
        if config.algo == "adv":
            self.adversary = adversary.Adversary(
                obs_dim, action_dim, self.hp, self.learner.device, episode_seed(config.seed, ADVERSARY_STREAM)
            )
            self.adversary_actor = Actor([self.adversary.policy], [episode_seed(config.seed, ADVERSARY_ACTOR_STREAM)])
            behaviour = self.mixed_actor = adversary.MixedActor(
                self.actor, self.adversary_actor, adversary.ADVERSARY_PROBABILITY,
                episode_seed(config.seed, MIXING_STREAM),
            )  # fmt: skip
        self.collector = Collector(self.envs, behaviour, seeds, self.hp.gamma, config.episode_steps)
        self.obs_stats = [RunningMeanStd((obs_dim,)) for _ in configs]
        self.return_stats = [RunningMeanStd((2,)) for _ in configs]
        self.last_checkpoint = 0
        self.failures: dict[int, str] = {}  # member -> why it stopped (non-finite numbers)

    @property
    def step(self) -> int:
        return self.collector.step

    @property
    def active(self) -> list[int]:
        """The members still training (not failed)."""
        return [k for k, on in enumerate(self.collector.active) if on]

    def policy_state(self, k: int = 0) -> dict:
        """What ``ramu evaluate`` needs of member k: the policy, the observation normaliser and the step."""
        return {
            "policy": {key: t.clone() for key, t in self.learner.members[k].policy.state_dict().items()},
            "obs_mean": self.learner.obs_mean[k].cpu().clone(),
            "obs_std": self.learner.obs_std[k].cpu().clone(),
            "step": self.step,
        }

    def state_dict(self, k: int, log_sizes: dict[str, int]) -> dict:
        """Member k's full state in the single-run checkpoint format."""
        c = self.collector
        return {
            "config": asdict(self.configs[k]),
            "learner": self.learner.state_dict(k),
            "buffer": self.buffers[k].state_dict(),
            "obs_stats": self.obs_stats[k].state_dict(),
            "return_stats": self.return_stats[k].state_dict(),
            "collector": {"episode": c.episodes[k], "step": c.step,
                          "actor_generator": self.actor.generators[k].get_state()},
            "rng": {"python": random.getstate(), "numpy": numpy_rng_state(), "torch": torch.get_rng_state()},
            "log_sizes": log_sizes,
            **({} if self.adversary is None else {"adversary": {
                "learner": self.adversary.state_dict(), "mixing": self.mixed_actor.state_dict(),
                "actor_generator": self.adversary_actor.generators[0].get_state(),
            }}),
        }  # fmt: skip

    def load_state_dicts(self, states: Sequence[dict]) -> None:
        """Restore every member from its checkpoint (all taken at the same step)."""
        steps = [int(s["collector"]["step"]) for s in states]
        if len(set(steps)) != 1:
            where = ", ".join(f"seed {c.seed}: {n}" for c, n in zip(self.configs, steps))
            raise ValueError(f"the checkpoints of the stacked runs are at different steps ({where}); "
                             "resume them separately (--resume on each run directory)")  # fmt: skip
        self.learner.load_state_dict([s["learner"] for s in states])
        c = self.collector
        for k, state in enumerate(states):
            self.buffers[k].load_state_dict(state["buffer"])
            self.obs_stats[k].load_state_dict(state["obs_stats"])
            self.return_stats[k].load_state_dict(state["return_stats"])
            c.episodes[k] = int(state["collector"]["episode"])
            self.actor.generators[k].set_state(state["collector"]["actor_generator"])
        c.step = steps[0]
        if self.adversary is not None:
            adv = states[0]["adversary"]
            self.adversary.load_state_dict(adv["learner"])
            self.mixed_actor.load_state_dict(adv["mixing"])
            self.adversary_actor.generators[0].set_state(adv["actor_generator"])
        rng = states[0]["rng"]
        random.setstate(rng["python"])
        set_numpy_rng_state(rng["numpy"])
        torch.set_rng_state(rng["torch"])
        self.last_checkpoint = self.step

    def block_length(self) -> tuple[int, bool]:
        """(steps to collect next, whether they belong to the initial no-update phase)."""
        cfg = self.config
        initial = self.step < cfg.initial_steps
        length = cfg.initial_steps - self.step if initial else cfg.block
        return min(length, cfg.steps - self.step), initial

    def run_block(self, on_step: Callable | None) -> list[tuple[list, dict] | None]:
        """Collect one block (all members in lockstep), merge normalisers, fill the buffers, then one
        stacked update per collected step. Returns per member (finished episodes, blocks.csv row), or
        None for a member that failed before this block. The rates in the row are per run: the
        process as a whole collects and updates K times as much."""
        length, initial = self.block_length()
        learner, adv = self.learner, self.adversary
        self.actor.sync([m.policy for m in learner.members], learner.obs_mean, learner.obs_std)
        if adv is not None:
            self.adversary_actor.sync([adv.policy], learner.obs_mean, learner.obs_std)
        start = time.perf_counter()
        collected = self.collector.collect(length, on_step)
        collect_time = time.perf_counter() - start
        for k, block in enumerate(collected):
            if block is None:
                continue
            self.buffers[k].extend(block.rows)
            self.obs_stats[k].update(block.rows["obs"])
            self.return_stats[k].update(block.returns)
            learner.set_normalizers(self.obs_stats[k].mean, self.obs_stats[k].std(self.hp.obs_std_floor),
                                    self.return_stats[k].std(self.hp.return_std_floor), member=k)  # fmt: skip
        updates = 0 if initial else length
        start = time.perf_counter()
        for _ in range(updates):
            learner.update([b.sample(self.hp.batch_size, g) for b, g in zip(self.buffers, learner.generators)])
            if adv is not None:
                adv.after_agent_update(self.buffers[0], learner.nets.target_critics, learner.state())
        metrics = learner.pop_metrics() if updates else [{} for _ in self.configs]
        if adv is not None:
            metrics[0] |= {"adversary_action_fraction": self.mixed_actor.pop_adversary_steps() / length,
                           **adv.pop_metrics()}  # fmt: skip
        update_time = time.perf_counter() - start
        if updates:
            self.check_finite(metrics)
        rows = []
        for k, block in enumerate(collected):
            row = {
                "step": self.step, "updates": updates, "collect_steps_per_s": length / max(collect_time, 1e-9),
                "updates_per_s": updates / update_time if updates else "", **metrics[k],
            }  # fmt: skip
            rows.append(None if block is None else (block.episodes, row))
        return rows

    def check_finite(self, metrics: list[dict]) -> None:
        """Stop every active member whose parameters or block metrics are no longer finite (recorded in
        ``failures``); the other members go on."""
        finite = self.learner.finite_members()
        for k in self.active:
            bad = sorted(name for name, v in metrics[k].items() if isinstance(v, float) and not math.isfinite(v))
            if not finite[k] or bad:
                self.collector.active[k] = False
                self.failures[k] = (
                    f"non-finite numbers in the learner of seed {self.configs[k].seed} at step {self.step} "
                    f"({'metrics ' + ', '.join(bad) if bad else 'parameters'}); the run stopped there, its last "
                    f"checkpoint is from step {self.last_checkpoint}"
                )  # fmt: skip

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
    config: RunConfig | Sequence[RunConfig], run_dir: Path | Sequence[Path], resume: bool = False,
    on_block: Callable[[int], None] | None = None, progress: bool = True,
    env: gym.Env | Sequence[gym.Env] | None = None,
) -> Run:  # fmt: skip
    """Train (or, with ``resume``, continue from each run_dir/checkpoint.pt) until ``config.steps``.

    ``config`` / ``run_dir``: one run, or K runs that differ only by seed with one directory each
    (``ramu train --seeds``): they train stacked in this process, each writing a complete run
    directory. A member whose numbers become non-finite stops with run_dir/error.json (and is listed
    in the returned Run's ``failures``); the others go on. ``on_block(step)`` is called after every
    block (and after its checkpoint, if one was due). ``env`` replaces ``envs.make(config.task)``
    (one env per run; tests use small fake environments).
    """
    configs = [config] if isinstance(config, RunConfig) else list(config)
    run_dirs = [Path(run_dir)] if isinstance(run_dir, (str, Path)) else [Path(d) for d in run_dir]
    if len(run_dirs) != len(configs):
        raise ValueError(f"need one run directory per run, got {len(run_dirs)} for {len(configs)} runs")
    for c in configs:
        c.validate()
    run = Run(configs, env)
    logs = [{"episodes": d / "episodes.csv", "blocks": d / "blocks.csv"} for d in run_dirs]
    for d in run_dirs:
        d.mkdir(parents=True, exist_ok=True)
    if resume:
        states = [load_checkpoint(d / "checkpoint.pt") for d in run_dirs]
        run.load_state_dicts(states)
        for paths, state in zip(logs, states):
            for name, path in paths.items():
                CsvLog.truncate(path, state["log_sizes"][name])
    else:
        for path in (p for paths in logs for p in paths.values()):
            path.unlink(missing_ok=True)
    seeds = [c.seed for c in configs]
    for c, d in zip(configs, run_dirs):
        (d / ERROR_FILE).unlink(missing_ok=True)
        atomic_text(json.dumps({**c.record(), "stacked_seeds": seeds}, indent=2) + "\n", d / "config.json")
    fields_ = ADV_BLOCK_FIELDS if configs[0].algo == "adv" else BLOCK_FIELDS
    episode_logs = [CsvLog(paths["episodes"], EPISODE_FIELDS) for paths in logs]
    block_logs = [CsvLog(paths["blocks"], fields_) for paths in logs]
    events = [board.BoardLog(d, {"episode": paths["episodes"], "block": paths["blocks"]})
              for d, paths in zip(run_dirs, logs)] if configs[0].tensorboard else None  # fmt: skip
    plots = [curves.TrainingPlot(d, c) for d, c in zip(run_dirs, configs)]
    started = time.time()
    total = configs[0].steps
    bar = tqdm(total=total, initial=run.step, unit="step", disable=not progress, dynamic_ncols=True)
    postfix: dict[str, str] = {} if len(configs) == 1 else {"runs": str(len(configs))}
    reported: set[int] = set()

    def on_step(episode) -> None:
        bar.update(1)
        if episode is not None:
            postfix.update(ep_reward=f"{episode.reward:.1f}", ep_cost=f"{episode.cost:.0f}")
            bar.set_postfix(postfix, refresh=False)

    try:
        while run.step < total and run.active:
            results = run.run_block(on_step)
            wall = time.time() - started
            for k, result in enumerate(results):
                if result is None:
                    continue
                episodes, block = result
                for ep in episodes:
                    row = {"episode": ep.index, "step": ep.end_step, "reward": ep.reward, "cost": ep.cost,
                           "length": ep.length, "wall_time": wall}  # fmt: skip
                    episode_logs[k].write(row)
                    if events is not None:
                        events[k].add("episode", row)
                if k in run.failures:  # this block made it non-finite: its rows stay out of the logs
                    continue
                block_logs[k].write({**block, "wall_time": wall})
                if events is not None:
                    events[k].add("block", {**block, "wall_time": wall})
            for k in set(run.failures) - reported:
                write_error(run_dirs[k], run.failures[k], step=run.step)
                reported.add(k)
            shown = next((r[1] for r in results if r is not None), None)
            if shown is not None and shown["updates"]:  # the process's aggregate rate
                postfix["upd/s"] = f"{shown['updates_per_s'] * len(configs):.1f}"
                bar.set_postfix(postfix, refresh=False)
            if run.active and run.checkpoint_due():
                files = []
                for k in run.active:
                    sizes = {"episodes": episode_logs[k].size(), "blocks": block_logs[k].size()}
                    files += [(run_dirs[k] / "checkpoint.pt", run.state_dict(k, sizes)),
                              (run_dirs[k] / "policy.pt", run.policy_state(k))]  # fmt: skip
                atomic_torch_save_all(files)  # all members' files appear together
                run.last_checkpoint = run.step
            for k in run.active:
                plots[k].update()  # training.png, at most once per block and per PLOT_EVERY_SECONDS
            if on_block is not None:
                on_block(run.step)
        atomic_torch_save_all([(run_dirs[k] / "policy.pt", run.policy_state(k)) for k in run.active])
        for k in run.active:
            plots[k].update(force=True)
    finally:
        bar.close()
        for log in (*episode_logs, *block_logs, *(events or ())):
            log.close()
    return run
