"""CRPO's constraint estimate of a run's checkpoint, split by when each replay state was stored.

CRPO (docs/deep.md, *The algorithm as implemented*) takes the cost branch while its estimate, the mean over
replay states and N target-policy actions of the target cost Q, exceeds the discounted budget d.
The paper's buffer (1e6 slots) keeps every transition of a CPU-scale run, so the states of the
first, violating steps stay in that mean for the whole run, whatever the policy does now. Split by
the step that stored each state, the estimate says which states hold a run in the cost phase
(docs/results.md, the robustness study). ``ramu crpo-estimate RUN_DIR`` prints it.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from deep.agent.learner import Learner
from deep.agent.update import compute_dtype, estep_values, normalize, value_scale
from deep.config import RunConfig
from deep.run.checkpoint import load_checkpoint
from deep.run.train import target_spec_of
from deep.seeding import stream_seed

FIELDS = ("first_step", "end_step", "states", "estimate", "share_of_estimate", "cost_share")


def buffer_steps(size: int, cursor: int, capacity: int, step: int) -> tuple[np.ndarray, np.ndarray]:
    """(slots oldest first (size,), the environment step (0-based) that stored each of them (size,)).

    A ring of ``capacity`` slots written at ``cursor`` after ``step`` transitions: until it wraps,
    slot i holds step i; after, the oldest slot is the cursor's.
    """
    if not 0 <= size <= min(capacity, step) or not 0 <= cursor < capacity:
        raise ValueError(f"buffer state (size {size}, cursor {cursor}) does not fit capacity {capacity} at step {step}")
    slots = np.arange(size) if size < capacity else (cursor + np.arange(size)) % capacity
    return slots, np.arange(step - size, step)


def bucket_rows(steps: np.ndarray, q: np.ndarray, cost: np.ndarray, bucket: int) -> list[dict]:
    """Per span of ``bucket`` steps (aligned to multiples of it), the mean of ``q`` (the estimate over
    that span's states), its share of the whole buffer's sum of ``q``, and the share of those
    transitions that were violations (``cost``). steps, q, cost: (M,), steps ascending."""
    total, rows = float(q.sum()), []
    for start in range(steps[0] // bucket * bucket, int(steps[-1]) + 1, bucket):
        inside = (steps >= start) & (steps < start + bucket)
        rows.append({
            "first_step": int(steps[inside][0]), "end_step": int(steps[inside][-1]) + 1, "states": int(inside.sum()),
            "estimate": float(q[inside].mean()), "share_of_estimate": float(q[inside].sum()) / total if total else 0.0,
            "cost_share": float(cost[inside].mean()),
        })  # fmt: skip
    return rows


def estimate_by_age(run_dir: Path, bucket: int = 10_000, seed: int = 0, chunk: int = 4096) -> tuple[list[dict], float, float]:
    """CRPO's estimate over all of ``run_dir``'s checkpointed replay states, and by storing step.

    The target cost Q of ``action_samples`` target-policy actions per state, with the run's E-step
    critic (``estep_critic``) and precision, as ``deep/agent/update.py`` computes it in every update (there
    on a batch; here on every stored state). The actions' noise comes from stream "crpo_estimate".

    Returns:
        (rows, one per ``bucket`` steps, keyed by ``FIELDS``; the estimate over the whole buffer; d).
    """
    if bucket < 1:
        raise ValueError(f"bucket must be a positive number of steps, got {bucket}")
    config = RunConfig.load(run_dir)
    spec = target_spec_of(config, config.hyperparameters())  # precision does not change the spec
    if not spec.constrained:  # refused before the (large) checkpoint is read
        raise ValueError(f"{run_dir}: algorithm {config.algo!r} has no CRPO constraint to estimate")
    state = load_checkpoint(Path(run_dir) / "checkpoint.pt")
    config = dataclasses.replace(config, precision=state["config"]["precision"], device="cpu")
    hp, buffer = config.hyperparameters(), state["buffer"]
    obs_all, cost_all = buffer["data"]["obs"], buffer["data"]["cost"]
    obs_dim, action_dim = obs_all.shape[1], buffer["data"]["action"].shape[1]
    if int(buffer["size"]) == 0:
        raise ValueError(f"{run_dir}'s checkpoint holds no replay states")
    learner = Learner(obs_dim, action_dim, spec, hp, "cpu", config.seed)
    learner.load_state_dict(state["learner"])
    step = int(state["collector"]["step"])
    slots, steps = buffer_steps(int(buffer["size"]), int(buffer["cursor"]), config.buffer_size, step)
    slots_t = torch.from_numpy(slots)
    generator = torch.Generator().manual_seed(stream_seed("crpo_estimate", seed))
    nets, member = learner.nets, learner.state()
    q = []
    with torch.no_grad():
        for i in range(0, len(slots), chunk):
            obs = normalize(obs_all[slots_t[i : i + chunk]], member)
            mean, std = nets.target_policy(obs, compute_dtype(hp))
            noise = torch.randn((hp.action_samples, *mean.shape), generator=generator)
            q.append(estep_values(nets.target_critics, obs, mean + std * noise, hp, 1, value_scale(member, hp)).mean(dim=0))
    values = torch.cat(q).double().numpy()
    rows = bucket_rows(steps, values, cost_all[slots_t].double().numpy(), bucket)
    return rows, float(values.mean()), spec.budget


def format_rows(rows: list[dict], estimate: float, budget: float) -> str:
    """The rows as a text table under the whole buffer's estimate and the branch it gives."""
    branch = "cost" if estimate > budget else "reward"  # crpo.select_objective's strict comparison
    lines = [f"estimate over the buffer's {sum(r['states'] for r in rows):,} states: {estimate:.2f} "
             f"(d = {budget:g}: the {branch} branch)",
             f"{'steps':>17}  {'estimate':>8}  {'share of it':>11}  {'violations':>10}"]  # fmt: skip
    lines += [f"{r['first_step']:>8,}-{r['end_step']:<8,} {r['estimate']:>8.2f}  {r['share_of_estimate']:>11.3f}  "
              f"{r['cost_share']:>10.3f}" for r in rows]  # fmt: skip
    return "\n".join(lines)
