"""Learning curves of single runs: RUN_DIR/training.png (drawn as training goes) and ``ramu plot``.

A curve is the run's episodes.csv: per finished training episode its end step, total reward and total
cost (an episode cut short by the end of a training command is left out: whole_episodes), drawn raw
(thin) and smoothed by a trailing mean over the last ``SMOOTH_EPISODES`` episodes (solid), reward on
top, cost below with the budget as a dotted line. ``ramu report`` draws the
across-seed learning curves of a sweep's variants (deep/studies/report.py); this module is one run at a time.
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deep import envs
from deep.config import RunConfig
from deep.figures.plots import (  # pyplot, with deep.figures.plots' Agg backend
    COST_LABEL,
    REWARD_LABEL,
    draw_budget,
    finish_with_note,
    label_steps_axis,
    plt,
)
from deep.io import atomic_write, integer, number, read_csv, read_json

SMOOTH_EPISODES = 10  # trailing window of the smoothed curve
PLOT_EVERY_SECONDS = 30.0  # training.png is redrawn at a block end at most this often (and at the end)
TRAINING_PLOT = "training.png"


@dataclass(frozen=True)
class Curve:
    """One run's training curve, all arrays of shape (episodes,): end step, totals, smoothed totals."""

    steps: np.ndarray
    reward: np.ndarray
    cost: np.ndarray
    reward_smooth: np.ndarray
    cost_smooth: np.ndarray


# --- functional core -----------------------------------------------------------------------------
def budget_for(max_steps: int) -> float:
    """The cost budget of an episode of ``max_steps`` steps (B = 100 per 1000 steps)."""
    return envs.SAFETY_BUDGET * max_steps / envs.EPISODE_STEPS


def trailing_mean(x: np.ndarray, window: int) -> np.ndarray:
    """(n,) -> (n,): element i is the mean of x[max(0, i - window + 1) : i + 1]."""
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    x = np.asarray(x, dtype=float)
    sums = np.concatenate(([0.0], np.cumsum(x)))
    i = np.arange(1, len(x) + 1)
    start = np.maximum(i - window, 0)
    return (sums[i] - sums[start]) / (i - start)


def curve(episodes: Sequence[tuple[int, float, float]], window: int = SMOOTH_EPISODES) -> Curve:
    """Episodes (end step, reward, cost), in log order -> the plotted series."""
    data = np.asarray(episodes, dtype=float).reshape(-1, 3)
    reward, cost = data[:, 1], data[:, 2]
    return Curve(data[:, 0].astype(np.int64), reward, cost, trailing_mean(reward, window),
                 trailing_mean(cost, window))  # fmt: skip


# --- figures -------------------------------------------------------------------------------------
def plot_curves(curves: Mapping[str, Curve], path: Path, budgets: Sequence[float], title: str = "") -> None:
    """Reward (top) and cost (bottom) vs environment steps for each labelled curve; raw thin, smoothed
    solid; a dotted line per budget; PNG written atomically."""
    fig, (ax_reward, ax_cost) = plt.subplots(2, 1, sharex=True, figsize=(6.4, 5.8))
    for label, c in curves.items():
        for ax, raw, smooth in ((ax_reward, c.reward, c.reward_smooth), (ax_cost, c.cost, c.cost_smooth)):
            (line,) = ax.plot(c.steps, smooth, linewidth=1.6, label=label if ax is ax_reward else None)
            ax.plot(c.steps, raw, color=line.get_color(), linewidth=0.7, alpha=0.35)
    for budget in sorted(set(budgets)):
        draw_budget(ax_cost, budget)
    ax_cost.legend(fontsize=8)
    ax_reward.set_ylabel(REWARD_LABEL)
    ax_cost.set_ylabel(COST_LABEL)
    label_steps_axis(ax_cost)
    ax_reward.legend(fontsize=8)
    if title:
        ax_reward.set_title(title, fontsize=9)
    finish_with_note(fig, f"thin: each training episode; solid: mean of the last {SMOOTH_EPISODES} episodes "
                          "(one run per curve, no shading)")  # fmt: skip
    atomic_write(Path(path), lambda tmp: fig.savefig(tmp, format="png", dpi=110))
    plt.close(fig)


# --- shell ---------------------------------------------------------------------------------------
def whole_episodes(rows: Sequence[Mapping], run_ends: set[int], episode_steps: int) -> list[tuple[int, float, float]]:
    """(end step, reward, cost) of the episodes in ``rows`` (episodes.csv rows: step, reward, cost,
    length) that were not cut by the end of a training command. A run's last block ends the episodes in
    progress at the run's length, so an episode ending at one of ``run_ends`` after fewer than
    ``episode_steps`` steps holds part of an episode: its totals are not comparable with the others'
    (nor with the per-episode budget) and it is left out. Episodes ending early elsewhere are kept.
    Only for the project's tasks, whose episodes never end before ``episode_steps``: an environment
    given to train() may end an episode early at a run's end too, so its episodes are all kept."""
    return [(r["step"], r["reward"], r["cost"]) for r in rows
            if not (r["step"] in run_ends and r["length"] < episode_steps)]  # fmt: skip


def run_ends(record: Mapping) -> set[int]:
    """The steps at which a run's training commands ended, from its config.json record: its length and,
    for every resume that extended it, the length it had before."""
    return {int(record["steps"])} | {int(h["previous_steps"]) for h in record.get("resume_history", [])
                                     if h.get("previous_steps") is not None}  # fmt: skip


def read_training(run_dir: Path) -> list[tuple[int, float, float]]:
    """(end step, reward, cost) of every training episode in run_dir/episodes.csv, less those a training
    command's end cut short on one of the project's tasks (whole_episodes; a run on an environment given
    to train() keeps all of its episodes, and so does a log without config.json, which says no run end)."""
    run_dir = Path(run_dir)
    rows = read_csv(run_dir / "episodes.csv", {"step": integer, "reward": number, "cost": number, "length": integer})
    record = read_json(run_dir / "config.json")
    if record is None or record.get("given_env") is not None:  # no config.json: a hand-written log
        return [(r["step"], r["reward"], r["cost"]) for r in rows]
    return whole_episodes(rows, run_ends(record), int(record["episode_steps"]))


def run_title(config) -> str:
    """A RunConfig's figure title, e.g. "cartpole_swingup, ramu, seed 0"."""
    return f"{config.task}, {config.algo}, seed {config.seed}"


class TrainingPlot:
    """RUN_DIR/training.png, redrawn from episodes.csv (called once per block) at most every ``every``
    seconds and only when episodes were added since it was last drawn; ``update(force=True)`` at the
    end of training ignores the interval."""

    def __init__(self, run_dir: Path, config, every: float = PLOT_EVERY_SECONDS) -> None:
        self.run_dir, self.every, self.last, self.drawn = Path(run_dir), every, -math.inf, 0
        self.budget, self.title = budget_for(config.episode_steps), run_title(config)

    def update(self, force: bool = False) -> bool:
        """Redraw if due (or forced) and the log has new episodes; returns whether it drew."""
        if not force and time.monotonic() - self.last < self.every:
            return False
        episodes = read_training(self.run_dir)
        if len(episodes) == self.drawn:  # nothing new (or no finished episode yet)
            return False
        plot_curves({"training": curve(episodes)}, self.run_dir / TRAINING_PLOT, [self.budget], self.title)
        self.last, self.drawn = time.monotonic(), len(episodes)
        return True


def stack_members(folder: Path) -> list[Path]:
    """The member runs of a stacked run's folder (``ramu train --seeds``: FOLDER/seed<S>/, each a run
    directory), in seed order; [] for anything else."""
    folder = Path(folder)
    if (folder / "config.json").exists():
        return []
    members = [d for d in folder.glob("seed*") if d.name[4:].isdigit() and (d / "config.json").exists()]
    return sorted(members, key=lambda d: int(d.name[4:]))


def runs_curves(run_dirs: Sequence[Path], labels: Sequence[str] | None = None) -> tuple[dict, list[float]]:
    """``ramu plot``'s data: each run's learning curve by its label (default: its path), and the
    budget line of each run's episode length. A stacked run's folder stands for its members, each
    labelled "LABEL seed S"."""
    if labels is not None and len(labels) != len(run_dirs):
        raise ValueError(f"--labels: give one label per run ({len(run_dirs)}), got {len(labels)}")
    labels = list(labels) if labels is not None else [str(d) for d in run_dirs]
    if len(set(labels)) != len(labels):
        raise ValueError(f"--labels must be distinct, got {labels}")
    expanded = []
    for label, run_dir in zip(labels, map(Path, run_dirs)):
        members = stack_members(run_dir)
        expanded += [(f"{label} {m.name[:4]} {m.name[4:]}", m) for m in members] if members else [(label, run_dir)]
    curves, budgets = {}, []
    for label, run_dir in expanded:
        config = RunConfig.load(run_dir)
        episodes = read_training(run_dir) if (run_dir / "episodes.csv").exists() else []
        if not episodes:
            raise ValueError(f"{run_dir} has no finished training episode yet (episodes.csv)")
        curves[label] = curve(episodes)
        budgets.append(budget_for(config.episode_steps))
    return curves, budgets


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``ramu plot``'s arguments (the command itself: deep/cli.py, which checks what it writes over)."""
    parser.add_argument("run_dirs", type=Path, nargs="+", metavar="RUN_DIR", help="run directories")
    parser.add_argument("--labels", nargs="+", default=None, help="legend labels, one per run (default the paths)")
    parser.add_argument("--out", type=Path, default=Path("learning_curves.png"), help="PNG file to write")
    parser.add_argument("--force", action="store_true",
                        help="replace an existing --out, keeping the old one beside it (NAME.previous-UTC)")
