"""Figure-4-style plot: mean total reward (top) and total cost (bottom) vs the perturbation value,
shading half a standard error, nominal value as a vertical dotted line, budget as a horizontal one;
and the pieces every figure of the project shares (legend entries of those lines, the note saying what
the shading is, axis labels with units)."""

from __future__ import annotations

import textwrap
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import EngFormatter  # noqa: E402

from deep import envs  # noqa: E402
from deep.io import atomic_write  # noqa: E402

# Units of the test perturbations' parameters (deep.envs.tasks), for axis labels; friction has none.
REWARD_LABEL = "total reward per episode"
COST_LABEL = "total cost per episode\n(steps violating the constraint)"


def parameter_label(parameter: str) -> str:
    """Axis label of a perturbation parameter, e.g. "pole length (m)", "contact friction"."""
    unit = envs.PARAMETER_UNITS.get(parameter)
    return parameter.replace("_", " ") + (f" ({unit})" if unit else "")


def format_value(x: float) -> str:
    return f"{x:g}"


def draw_budget(ax, budget: float) -> None:
    """The budget as a horizontal dotted line, labelled for the legend."""
    ax.axhline(budget, color="black", linestyle=":", linewidth=1, label=f"budget B = {format_value(budget)}")


def draw_nominal(axes: Iterable, parameter: str, nominal: float) -> None:
    """The nominal (training) value as a vertical dotted line on each of ``axes``, labelled on the first."""
    for i, ax in enumerate(axes):
        label = f"nominal {parameter_label(parameter).split(' (')[0]} = {format_value(nominal)}" if i == 0 else None
        ax.axvline(nominal, color="gray", linestyle=":", linewidth=1, label=label)


def group_sizes(rows: Sequence[tuple]) -> list[int]:
    """How many rows share each perturbation value (rows[i][1]): the n behind each plotted mean."""
    counts: dict[float, int] = defaultdict(int)
    for row in rows:
        counts[float(row[1])] += 1
    return list(counts.values())


def shading_note(unit: str, sizes: Iterable[int]) -> str:
    """What the shading is, e.g. "shading: ±½ standard error over 3 seeds per point" (``unit`` plural:
    "seeds", "episodes"; a range "2–3" when the points differ); no shading below two per point."""
    sizes = list(sizes)
    if not sizes:
        raise ValueError("sizes: no point drawn")
    low, high = min(sizes), max(sizes)
    if high < 2:
        return f"no shading: 1 {unit.rstrip('s')} per point (a standard error needs two)"
    count = str(low) if low == high else f"{low}–{high}"
    return f"mean over {unit}; shading: ±½ standard error over {count} {unit} per point"


def finish_with_note(fig, text: str) -> None:
    """``text`` in small print under the axes, wrapped to the figure's width, then tight_layout
    keeping clear of it."""
    fontsize = 7
    width = int(fig.get_figwidth() * 72 / (fontsize * 0.55))  # characters per line, ~0.55 em each
    lines = textwrap.wrap(text, width=width)
    fig.text(0.01, 0.005, "\n".join(lines), fontsize=fontsize, color="dimgray", ha="left", va="bottom")
    line_height = 1.25 * fontsize / 72 / fig.get_figheight()  # as a fraction of the figure
    fig.tight_layout(rect=(0, 0.01 + line_height * len(lines), 1, 1))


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
    """results: label -> rows (parameter, value, episode, reward, cost, length), one row per episode;
    the mean over episodes per value, shaded ±½ standard error over those episodes (said under the
    axes); PNG written atomically."""
    fig, (ax_reward, ax_cost) = plt.subplots(2, 1, sharex=True, figsize=(5, 6.2))
    for label, rows in results.items():
        for ax, column in ((ax_reward, 3), (ax_cost, 4)):
            x, mean, half_se = mean_and_half_se(rows, column)
            (line,) = ax.plot(x, mean, marker="o", markersize=3, label=label if ax is ax_reward else None)
            ax.fill_between(x, mean - half_se, mean + half_se, color=line.get_color(), alpha=0.25)
    draw_nominal((ax_reward, ax_cost), parameter, nominal)
    draw_budget(ax_cost, budget)
    ax_reward.set_ylabel(REWARD_LABEL)
    ax_cost.set_ylabel(COST_LABEL)
    ax_cost.set_xlabel(parameter_label(parameter))
    for ax in (ax_reward, ax_cost):
        ax.legend(fontsize=7)
    if title:
        ax_reward.set_title(title, fontsize=9)
    finish_with_note(fig, shading_note("episodes", [n for rows in results.values() for n in group_sizes(rows)]))
    atomic_write(Path(path), lambda tmp: fig.savefig(tmp, format="png", dpi=120))
    plt.close(fig)
