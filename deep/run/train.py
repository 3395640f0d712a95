"""Training loop: the paper's schedule, CSV logs, atomic checkpoints and exact resume.

Schedule (the authors' code's facts, docs/deep.md, *The algorithm as implemented*): ``initial_steps`` (10,000) environment steps with the
initial policy and no updates, then blocks of ``block`` (3,000) collected steps each followed by as
many updates (1 update per environment step). Normalisers are merged after each block's collection.

Checkpoints are written at block ends that are also episode boundaries (with the paper's settings
every block end is one: all five tasks have fixed 1000-step episodes). There, no episode is in
progress, and the next episode's reset seed depends only on (seed, episode index), so restoring the
networks, optimizer, duals, normalisers, replay buffer and RNG states continues the run exactly: on
CPU a resumed run ends with bit-identical parameters to an uninterrupted one.

Baselines (docs/deep.md, *Baselines*): ``dr`` / ``dr-ood`` train the ``safe`` learner on envs that
re-draw the task's ``dr_in`` / ``dr_out`` parameter uniformly at every reset (the draw comes from the
env's generator, reseeded by each episode's reset seed, so resume stays exact); ``adv`` trains the
``safe`` learner on PR-MDP behaviour with an MPO adversary maximising cost (deep/agent/adversary.py).

Run directory: config.json (the RunConfig, plus the derived training ``randomization``), episodes.csv,
blocks.csv, checkpoint.pt (full state, for --resume), policy.pt (the agent's policy + observation
normaliser, for ``ramu evaluate``; never the adversary), training.png (the learning curve, redrawn
as training goes: deep/figures/curves.py) and, with ``tensorboard``, tensorboard/ (the CSVs as TensorBoard
events: deep/run/board.py).
"""

from __future__ import annotations

import dataclasses
import json
import math
import random
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, fields
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

from deep import envs
from deep.agent import adversary
from deep.agent.actor import Actor, Collector
from deep.agent.learner import Learner
from deep.agent.normalizer import RunningMeanStd
from deep.agent.replay import ReplayBuffer
from deep.agent.update import METRICS, TargetSpec, target_spec
from deep.config import PROCESS_FIELDS, Hyperparameters, RunConfig, check_stackable, discounted_budget
from deep.figures import curves
from deep.io import ERROR_FILE, CsvLog, atomic_text, prefix_digest, utc, write_error
from deep.run import board, hardware, rundir
from deep.run.checkpoint import atomic_torch_save_all, load_checkpoint
from deep.run.process import BlockMeter
from deep.seeding import stream_seed

EPISODE_FIELDS = ("episode", "step", "reward", "cost", "length", "wall_time")
# blocks.csv's columns that measure the machine and the process rather than the learning (they differ
# between otherwise identical runs): rates; seconds collecting, updating, and between the previous
# block's end and this block's start (its log rows, checkpoint, training.png); the BlockMeter's process
# columns; frames torch.compile has compiled in this process so far (a rise is a recompile).
MACHINE_FIELDS = ("collect_steps_per_s", "updates_per_s", "collect_s", "update_s", "between_blocks_s",
                  *BlockMeter.FIELDS, "compiles", "wall_time")  # fmt: skip
BLOCK_FIELDS = ("step", "updates", *METRICS, *MACHINE_FIELDS)


def target_spec_of(config: RunConfig, hp: Hyperparameters) -> TargetSpec:
    """The learner's targets and objective for ``config``'s algorithm (the baselines use safe's)."""
    budget = discounted_budget(envs.SAFETY_BUDGET, envs.EPISODE_STEPS, hp.gamma)
    return target_spec(config.algorithm.learner, config.samples, config.eps, config.risk_reward, config.risk_cost,
                       budget)  # fmt: skip


class Extension:
    """What a baseline adds to a run besides its training envs (``EXTENSIONS``): a behaviour policy
    around the agent's actor, work after each agent update, block metrics and checkpoint state. This
    base adds nothing (every algorithm but ``adv``)."""

    key = ""  # checkpoint entry of the state, if any
    block_fields: tuple[str, ...] = ()

    def __init__(self, run: Run) -> None:
        """Built by Run once its learner and agent actor exist (``EXTENSIONS[algo](run)``)."""

    def behaviour(self, actor: Actor):
        return actor

    def sync(self, learner: Learner) -> None:
        """Before a block's collection."""

    def after_update(self, run: Run) -> None:
        """After every agent update."""

    def pop_metrics(self, length: int) -> dict:
        """The block's metrics (``block_fields``), after its ``length`` collected steps."""
        return {}

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        """Restore from ``state_dict()``."""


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
            obs_dim, action_dim, target_spec_of(config, self.hp), self.hp, config.device, seeds, config.compile
        )
        self.buffers = [ReplayBuffer(config.buffer_size, obs_dim, action_dim, self.learner.device) for _ in configs]
        self.actor = Actor([m.policy for m in self.learner.members], [stream_seed("train_actor", s) for s in seeds])
        self.extension = EXTENSIONS.get(config.algo, Extension)(self)
        behaviour = self.extension.behaviour(self.actor)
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
            "run": self.configs[k].fingerprint(),
        }

    def state_dict(self, k: int, log_sizes: dict[str, int], log_digests: dict[str, str]) -> dict:
        """Member k's full state in the single-run checkpoint format; the CSV logs' sizes and digests
        (deep.io.prefix_digest) at this step."""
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
            "log_digests": log_digests,
            **({self.extension.key: self.extension.state_dict()} if self.extension.key else {}),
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
        if self.extension.key:
            self.extension.load_state_dict(states[0][self.extension.key])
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

    def run_block(self, on_step: Callable | None, on_update: Callable[[int, int], None] | None = None
                  ) -> list[tuple[list, dict] | None]:  # fmt: skip
        """Collect one block (all members in lockstep), merge normalisers, fill the buffers, then one
        stacked update per collected step. Returns per member (finished episodes, blocks.csv row), or
        None for a member that failed before this block. The rates in the row are per run: the
        process as a whole collects and updates K times as much."""
        length, initial = self.block_length()
        learner, extension = self.learner, self.extension
        self.actor.sync([m.policy for m in learner.members], learner.obs_mean, learner.obs_std)
        extension.sync(learner)
        start = time.perf_counter()
        # The run's last block cuts the episodes in progress at its end, so that every run ends at an
        # episode boundary, where it is checkpointed and can be extended.
        collected = self.collector.collect(length, on_step, end_episodes=self.step + length >= self.config.steps)
        collect_time = time.perf_counter() - start
        for k, block in enumerate(collected):
            if block is None:
                continue
            self.buffers[k].extend(block.rows)
            self.obs_stats[k].update(block.rows["obs"])
            # Reference mode: the authors' statistics (rewards-to-go of whole episodes, sample variance).
            hp = self.hp
            self.return_stats[k].update(block.episode_returns if hp.reference else block.returns)
            learner.set_normalizers(self.obs_stats[k].mean, self.obs_stats[k].std(hp.obs_std_floor, hp.reference),
                                    self.return_stats[k].std(hp.return_std_floor, hp.reference), member=k)  # fmt: skip
        updates = 0 if initial else length
        start = time.perf_counter()
        for i in range(updates):
            if on_update is not None:
                on_update(i, updates)
            learner.update([b.sample(self.hp.batch_size, g) for b, g in zip(self.buffers, learner.generators)])
            extension.after_update(self)
        metrics = learner.pop_metrics() if updates else [{} for _ in self.configs]
        metrics[0] |= extension.pop_metrics(length)
        update_time = time.perf_counter() - start
        if updates:
            self.check_finite(metrics)
        rows = []
        for k, block in enumerate(collected):
            row = {
                "step": self.step, "updates": updates, "collect_steps_per_s": length / max(collect_time, 1e-9),
                "updates_per_s": updates / update_time if updates else "", **metrics[k],
                "collect_s": collect_time, "update_s": update_time,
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


EXTENSIONS: dict[str, Callable[[Run], Extension]] = {"adv": adversary.AdversarialTraining}


def compiled_frames() -> int:
    """Frames torch.compile has compiled in this process so far (0 if it never ran). Reads Dynamo's
    counters (not a public API; only ever logged), without importing Dynamo into an eager process."""
    utils = sys.modules.get("torch._dynamo.utils")
    return int(utils.counters["frames"]["ok"]) if utils is not None else 0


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


def check_checkpoint(config: RunConfig, run_dir: Path, state: dict) -> None:
    """Refuse, before anything is written, a checkpoint that is not this run's: its config must equal
    config.json's (but for the process fields and the length), its step must not exceed the run's
    length, and the CSV logs must hold at least the bytes it recorded."""
    saved = {"estep_critic": "first", **state.get("config", {})}  # as RunConfig.load reads old runs
    path = Path(run_dir) / "checkpoint.pt"
    for f in fields(RunConfig):
        if f.name in (*PROCESS_FIELDS, "steps"):
            continue
        theirs, ours = saved.get(f.name, None if f.default is dataclasses.MISSING else f.default), getattr(config, f.name)
        if theirs != ours:
            raise ValueError(f"{path} belongs to another run: its {f.name} is {theirs!r}, config.json's is {ours!r}; "
                             "nothing was changed")  # fmt: skip
    recorded = json.loads((Path(run_dir) / "config.json").read_text()).get("user_distortions") or {}
    for name, fingerprint in config.user_distortions().items():
        if recorded.get(name, fingerprint) != fingerprint:
            raise ValueError(f"--{name.replace('_', '-')} {getattr(config, name)}: its g is not the one this run trained "
                             f"with (fingerprint {fingerprint}, the run's {recorded[name]}); resuming would go on with "
                             "other risk weights; nothing was changed: give the run's g that name again")  # fmt: skip
    step = int(state["collector"]["step"])
    if config.steps < step:
        raise ValueError(f"--steps {config.steps} is below the checkpoint's step {step} ({path}): a resume can only "
                         "extend a run; nothing was changed")  # fmt: skip
    for name, size in state["log_sizes"].items():
        log = Path(run_dir) / f"{name}.csv"
        actual = log.stat().st_size if log.exists() else 0
        if actual < size:
            raise ValueError(f"{log} holds {actual} bytes, fewer than the {size} its checkpoint recorded: it is not "
                             "that checkpoint's log; nothing was changed")  # fmt: skip
        recorded = state.get("log_digests", {}).get(name)  # checkpoints from before digests: sizes only
        if recorded is not None and prefix_digest(log, size) != recorded:
            raise ValueError(f"{log} differs from the log its checkpoint recorded (its first {size} bytes): the "
                             "checkpoint is of another history of this run; nothing was changed")  # fmt: skip


def given_env_record(env) -> dict | None:
    """What config.json can say of an environment given to train() instead of the task's own: its type,
    and for the project's envs the fixed perturbation and safety coefficient (None when none was given)."""
    if env is None:
        return None
    record = {"type": f"{type(env).__module__}.{type(env).__name__}"}
    inner = getattr(env, "unwrapped", env)
    if isinstance(inner, envs.SafeControlEnv):
        record.update(task=inner.task_spec.name, safety_coeff=inner.safety_coeff, perturbation=dict(inner._fixed or {}))
    return record


def config_record(config: RunConfig, run_dir: Path, seeds: Sequence[int], resumed_from: int | None,
                  env=None) -> dict:  # fmt: skip
    """config.json: the RunConfig, the stack, the machine, the code's commit and, for every resume, when,
    from which step, to which length, by which commit; an environment given instead of the task's
    (given_env_record)."""
    previous = json.loads((Path(run_dir) / "config.json").read_text()) if resumed_from is not None else {}
    machine = {**hardware.describe(config.device), "torch_threads": torch.get_num_threads()}
    history = list(previous.get("resume_history", []))
    if resumed_from is not None and resumed_from < config.steps:  # a resume with nothing to train is no part
        history.append({"time": utc(time.time()), "from_step": resumed_from,
                        "previous_steps": previous.get("steps"), "steps": config.steps, "commit": rundir.source_commit(),
                        "hardware": machine})  # fmt: skip
    return {**config.record(), "stacked_seeds": list(seeds), "commit": previous.get("commit", rundir.source_commit()),
            "hardware": previous.get("hardware", machine), "resume_history": history,
            "given_env": given_env_record(env) or previous.get("given_env")}  # fmt: skip


def train(
    config: RunConfig | Sequence[RunConfig], run_dir: Path | Sequence[Path], resume: bool = False,
    on_block: Callable[[int], None] | None = None, progress: bool = True,
    env: gym.Env | Sequence[gym.Env] | None = None, overwrite: bool = False,
) -> Run:  # fmt: skip
    """Train (or, with ``resume``, continue from each run_dir/checkpoint.pt) until ``config.steps``.

    ``config`` / ``run_dir``: one run, or K runs that differ only by seed with one directory each
    (``ramu train --seeds``): they train stacked in this process, each writing a complete run
    directory. A member whose numbers become non-finite stops with run_dir/error.json (and is listed
    in the returned Run's ``failures``); the others go on. ``on_block(step)`` is called after every
    block (and after its checkpoint, if one was due). ``env`` replaces ``envs.make(config.task)``
    (one env per run; tests use small fake environments).

    The run directories follow deep/run/rundir.py's contract: each is locked for the whole call (a second
    writer is refused), a new run needs an empty directory (``overwrite``: a sweep restarting its own
    run that died before its first checkpoint), and a resume first checks each checkpoint against
    config.json (``check_checkpoint``). ``precision="auto"`` becomes bf16 where it is native, else
    fp32 (a resume keeps what the checkpoint ran with).
    """
    configs = [config] if isinstance(config, RunConfig) else list(config)
    run_dirs = [Path(run_dir)] if isinstance(run_dir, (str, Path)) else [Path(d) for d in run_dir]
    if len(run_dirs) != len(configs):
        raise ValueError(f"need one run directory per run, got {len(run_dirs)} for {len(configs)} runs")
    for c in configs:
        c.validate()
    check_stackable(configs)  # before any directory is created or locked
    if not resume and not overwrite:
        for d in run_dirs:
            rundir.require_new(d, "run directory")
    with rundir.exclusive(run_dirs, "ramu train"):
        for d in run_dirs:
            rundir.remove_interrupted_writes(d)
        states = [load_checkpoint(d / "checkpoint.pt") for d in run_dirs] if resume else None
        if states is not None:
            configs = [c if c.precision != "auto" else dataclasses.replace(c, precision=s["config"]["precision"])
                       for c, s in zip(configs, states)]  # fmt: skip
            for c, d, s in zip(configs, run_dirs, states):
                check_checkpoint(c, d, s)
        configs = [dataclasses.replace(c, precision=hardware.resolve_precision(c.precision, c.device)) for c in configs]
        warning = hardware.bf16_warning(configs[0].precision, configs[0].device)
        if warning:
            print(f"ramu: warning: {warning}", file=sys.stderr)
        return _train(configs, run_dirs, states, on_block, progress, env)


def _train(configs: list[RunConfig], run_dirs: list[Path], states: list[dict] | None, on_block, progress: bool,
           env) -> Run:  # fmt: skip
    """train()'s loop, inside the directories' locks; ``states``: the checkpoints to resume from."""
    run = Run(configs, env)
    resume = states is not None
    logs = [{"episodes": d / "episodes.csv", "blocks": d / "blocks.csv"} for d in run_dirs]
    for d in run_dirs:
        d.mkdir(parents=True, exist_ok=True)
    if resume:
        run.load_state_dicts(states)
        for paths, state in zip(logs, states):
            for name, path in paths.items():
                CsvLog.truncate(path, state["log_sizes"][name])
    else:
        for path in (p for paths in logs for p in paths.values()):
            path.unlink(missing_ok=True)
    seeds = [c.seed for c in configs]
    given = env if isinstance(env, (list, tuple)) else [env] * len(configs)
    for c, d, e in zip(configs, run_dirs, given):
        (d / ERROR_FILE).unlink(missing_ok=True)
        resumed_from = int(states[0]["collector"]["step"]) if resume else None
        atomic_text(json.dumps(config_record(c, d, seeds, resumed_from, e), indent=2) + "\n", d / "config.json")
    fields_ = (*BLOCK_FIELDS[:-1], *run.extension.block_fields, BLOCK_FIELDS[-1])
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

    def on_update(done: int, updates: int) -> None:  # the bar counts steps: say that updates run too
        if done % 50 == 0:
            postfix["updating"] = f"{done}/{updates}"
            bar.set_postfix(postfix)

    def on_step(episode) -> None:
        bar.update(1)
        if episode is not None:
            postfix.update(ep_reward=f"{episode.reward:.1f}", ep_cost=f"{episode.cost:.0f}")
            bar.set_postfix(postfix, refresh=False)

    meter, block_end = BlockMeter(), time.perf_counter()
    try:
        while run.step < total and run.active:
            between = time.perf_counter() - block_end
            meter.start()
            results = run.run_block(on_step, on_update if progress else None)
            block_end = time.perf_counter()
            process = {**meter.read(), "between_blocks_s": between, "compiles": compiled_frames()}
            postfix.pop("updating", None)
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
                block = {**block, **process, "wall_time": wall}
                block_logs[k].write(block)
                if events is not None:
                    events[k].add("block", block)
            for k in set(run.failures) - reported:
                write_error(run_dirs[k], run.failures[k], step=run.step)
                reported.add(k)
            shown = next((r[1] for r in results if r is not None), None)
            if shown is not None and shown["updates"]:  # the process's aggregate rate
                postfix["upd/s"] = f"{shown['updates_per_s'] * len(configs):.1f}"
                bar.set_postfix(postfix, refresh=False)
            if run.active and run.checkpoint_due():
                policies, checkpoints = [], []
                for k in run.active:
                    sizes = {"episodes": episode_logs[k].size(), "blocks": block_logs[k].size()}
                    digests = {name: prefix_digest(logs[k][name], size) for name, size in sizes.items()}
                    policies.append((run_dirs[k] / "policy.pt", run.policy_state(k)))
                    checkpoints.append((run_dirs[k] / "checkpoint.pt", run.state_dict(k, sizes, digests)))
                # Written together, renamed policies first: a kill between the renames leaves a policy ahead
                # of its checkpoint, which the resume retrains to and rewrites, never a checkpoint ahead of
                # its policy (a finished run whose policy.pt would be an older step's).
                atomic_torch_save_all(policies + checkpoints)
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
        meter.close()
        for log in (*episode_logs, *block_logs, *(events or ())):
            log.close()
    return run
