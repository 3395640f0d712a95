"""Evaluation protocol: the trained policy on evenly spaced test environments over the task's test
range (or any parameter of the task over any range), several episodes each, stochastic by default.

Writes <out>/evaluation.csv (one row per episode, atomically), <out>/evaluation.json (the protocol,
resolved: what was perturbed over which range, episodes, seed, the policy's step) and
<out>/evaluation.png (Figure-4 style: total reward and total cost vs the perturbation value).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from deep import envs
from deep.agent.actor import Actor, single_threaded
from deep.agent.networks import GaussianPolicy
from deep.config import EvalSettings, RunConfig, test_perturbation
from deep.figures.plots import plot_evaluation
from deep.io import atomic_write_many, csv_text, text_digest, utc
from deep.run import rundir
from deep.run.checkpoint import load_checkpoint
from deep.seeding import stream_seed

RESULT_FIELDS = ("parameter", "value", "episode", "reward", "cost", "length")
PROTOCOL_FILE = "evaluation.json"


def test_values(test: envs.TestPerturbation, grid: int) -> np.ndarray:
    """``grid`` evenly spaced values over ``test``'s range, endpoints included (21: the paper's grid);
    grid 1: the nominal value."""
    return np.linspace(test.low, test.high, grid) if grid > 1 else np.asarray([test.nominal])


def load_actor(run_dir: Path) -> tuple[RunConfig, Actor, int]:
    """The run's config and an Actor holding its latest saved policy (policy.pt); also its step."""
    config = RunConfig.load(run_dir)
    path = Path(run_dir) / "policy.pt"
    if not path.exists():
        raise ValueError(f"{run_dir} has no policy.pt yet (the run has not reached a checkpoint)")
    state = load_checkpoint(path)
    recorded = state.get("run")  # policies saved before fingerprints carry none
    if recorded is not None and recorded != config.fingerprint():
        raise ValueError(f"{path} is the policy of another run (its run fingerprint {recorded}, config.json's "
                         f"{config.fingerprint()}); nothing was evaluated")  # fmt: skip
    env = envs.make(config.task)
    policy = GaussianPolicy(env.observation_space.shape[0], env.action_space.shape[0], config.hidden, config.fidelity)
    try:
        policy.load_state_dict(state["policy"])
    except (RuntimeError, KeyError) as e:
        first = str(e).strip().splitlines()[0]
        raise ValueError(f"{path} does not fit the network config.json describes ({config.task}, hidden "
                         f"{config.hidden}): {first}") from None  # fmt: skip
    actor = Actor([policy], [stream_seed("eval_actor", config.seed)])
    actor.sync([policy], state["obs_mean"][None], state["obs_std"][None])
    return config, actor, int(state["step"])


def protocol(settings: EvalSettings, test: envs.TestPerturbation, step: int, run: str, csv_digest: str) -> dict:
    """What an evaluation ran, resolved (written beside its CSV): the settings with the parameter and
    range filled in, the nominal value, the policy's step and run (RunConfig.fingerprint), and the
    digest of the CSV it describes (so a CSV and a record of different evaluations are told apart)."""
    resolved = dataclasses.replace(settings, parameter=test.parameter, low=test.low, high=test.high)
    return {**dataclasses.asdict(resolved), "nominal": test.nominal, "policy_step": step, "run": run,
            "csv_sha256": csv_digest}  # fmt: skip


def run_episode(env, actor: Actor, seed: int, max_steps: int, deterministic: bool) -> tuple[float, float, int]:
    """(total reward, total cost, length) of one episode of at most ``max_steps`` steps."""
    obs, _ = env.reset(seed=seed)
    reward_total = cost_total = 0.0
    length = 0
    while length < max_steps:
        obs, reward, terminated, truncated, info = env.step(actor.act(obs[None], deterministic)[0])
        reward_total, cost_total, length = reward_total + reward, cost_total + float(info["cost"]), length + 1
        if terminated or truncated:
            break
    return reward_total, cost_total, length


def evaluate(run_dir: Path, settings: EvalSettings, out: Path | None = None, progress: bool = True,
             force: bool = False) -> Path:  # fmt: skip
    """Evaluate the run's policy over the test grid; returns the CSV path (figure beside it). Holds the
    write lock of the run directory that ``out`` (the folder, as ``--out``; default RUN_DIR/eval) lies in
    (or of ``out`` outside every run) meanwhile. An existing evaluation in ``out`` is refused, unless ``force``: then it is kept
    beside the new one (evaluation.*.previous-UTC)."""
    settings.validate()
    run_dir = Path(run_dir)
    out_dir = Path(out) if out is not None else run_dir / "eval"
    if not (run_dir / "config.json").exists():
        raise ValueError(f"{run_dir} is not a run directory (no config.json)")
    with rundir.exclusive([rundir.writer_directory(run_dir, out_dir)], "ramu evaluate"):
        rundir.remove_interrupted_writes(out_dir)
        existing = out_dir / "evaluation.csv"
        if existing.exists() and not force:
            raise ValueError(f"{out_dir} already holds an evaluation ({existing}); nothing was changed: --force "
                             "replaces it (keeping the old files beside it as evaluation.*.previous-UTC), or give "
                             "another --out")  # fmt: skip
        csv_path = _evaluate(run_dir, settings, out_dir, progress, force)
    return csv_path


def _evaluate(run_dir: Path, settings: EvalSettings, out_dir: Path, progress: bool, force: bool) -> Path:
    config, actor, step = load_actor(run_dir)
    test = test_perturbation(config.task, settings)
    values = test_values(test, settings.grid)
    rows = []
    bar = tqdm(total=len(values) * settings.episodes, unit="episode", disable=not progress, dynamic_ncols=True)
    for i, value in enumerate(values):
        env = envs.make(config.task, safety_coeff=config.safety_coeff, perturbation=test.at(value))
        for k in range(settings.episodes):
            seed = stream_seed("eval_reset", settings.seed, i, k)
            with single_threaded():
                reward, cost, length = run_episode(env, actor, seed, settings.max_steps, settings.deterministic)
            rows.append((test.parameter, float(value), k, reward, cost, length))
            bar.update(1)
            bar.set_postfix(value=f"{value:.3g}", reward=f"{reward:.1f}", cost=f"{cost:.0f}", refresh=False)
        env.close()
    bar.close()
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path = out_dir / "evaluation.csv"
    if force:  # the episodes ran: only now is the old result moved aside
        rundir.keep_previous([csv_path, out_dir / PROTOCOL_FILE, csv_path.with_suffix(".png")], utc(time.time()))
    table = csv_text(RESULT_FIELDS, rows)
    record = json.dumps(protocol(settings, test, step, config.fingerprint(), text_digest(table)), indent=1) + "\n"
    # The record replaces its file first: a kill between the two leaves a record whose digest does not
    # match the CSV beside it (the report names it), never an old record above a new CSV.
    atomic_write_many([(out_dir / PROTOCOL_FILE, lambda tmp: tmp.write_text(record)),
                       (csv_path, lambda tmp: tmp.write_bytes(table.encode()))])  # fmt: skip
    budget = envs.SAFETY_BUDGET * settings.max_steps / envs.EPISODE_STEPS
    title = f"{config.task}, {config.algo}, seed {config.seed}, step {step}"
    plot_evaluation(
        {config.algo: rows}, out_dir / "evaluation.png", parameter=test.parameter, nominal=test.nominal,
        budget=budget, title=title,
    )  # fmt: skip
    return csv_path
