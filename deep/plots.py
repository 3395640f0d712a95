"""Figure-4-style plot: mean total reward (top) and total cost (bottom) vs the perturbation value,
shading half a standard error, nominal value as a vertical dotted line, budget as a horizontal one."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import EngFormatter  # noqa: E402

from deep.io import atomic_write  # noqa: E402


def label_steps_axis(ax) -> None:
    """x label "environment steps", ticks in engineering units (10k, 1M): a narrow panel's plain
    5-6 digit labels run into each other."""
    ax.set_xlabel("environment steps")
    ax.xaxis.set_major_formatter(EngFormatter(sep=""))


def mean_and_half_se(rows: Sequence[tuple], column: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per perturbation value (rows[i][1]): (values, mean of rows[i][column], half standard error)."""
    groups: dict[float, list[float]] = defaultdict(list)
    for row in rows:
        groups[float(row[1])].append(float(row[column]))
    values = np.array(sorted(groups))
    data = [np.asarray(groups[v]) for v in values]
    mean = np.array([d.mean() for d in data])
    half_se = np.array([0.5 * d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else 0.0 for d in data])
    return values, mean, half_se


def plot_evaluation(
    results: Mapping[str, Sequence[tuple]], path: Path, parameter: str, nominal: float, budget: float, title: str = ""
) -> None:
    """results: label -> rows (parameter, value, episode, reward, cost, length); PNG written atomically."""
    fig, (ax_reward, ax_cost) = plt.subplots(2, 1, sharex=True, figsize=(5, 6))
    for label, rows in results.items():
        for ax, column in ((ax_reward, 3), (ax_cost, 4)):
            x, mean, half_se = mean_and_half_se(rows, column)
            (line,) = ax.plot(x, mean, marker="o", markersize=3, label=label)
            ax.fill_between(x, mean - half_se, mean + half_se, color=line.get_color(), alpha=0.25)
    for ax in (ax_reward, ax_cost):
        ax.axvline(nominal, color="gray", linestyle=":", linewidth=1)
    ax_cost.axhline(budget, color="black", linestyle=":", linewidth=1, label="budget")
    ax_reward.set_ylabel("total reward")
    ax_cost.set_ylabel("total cost")
    ax_cost.set_xlabel(parameter)
    ax_reward.legend(fontsize=8)
    if title:
        ax_reward.set_title(title, fontsize=9)
    fig.tight_layout()
    atomic_write(Path(path), lambda tmp: fig.savefig(tmp, format="png", dpi=120))
    plt.close(fig)
