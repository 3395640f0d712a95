"""``ramu report DIR``: the summary table and the paper's figures from a sweep's finished runs.

Reads every run with a completion marker (DIR/runs/*/done.json, see deep/studies/sweep.py): its settings
(task, algorithm, seed, axis values) and its per-episode evaluation CSV (eval/evaluation.csv:
parameter, value, episode, reward, cost, length), and for Figure 3 its training log episodes.csv.

Aggregation (docs/deep.md, *`ramu evaluate RUN_DIR`*); a *variant* is (task, algorithm, axis values):
1. per seed and test environment: mean total reward and mean total cost over that seed's episodes;
2. per test environment: the mean of those over seeds (each seed weighs the same) and the standard
   error across seeds (figures shade mean +- half a standard error);
3. percent safe = 100 * (test environments whose step-2 mean cost is <= B) / (test environments),
   with B = 100 per 1000-step episode (scaled by max_steps/1000 for shortened evaluations);
4. normalized reward = (mean over test environments of the step-2 mean reward) / (the same for the
   Safe RL baseline), both over the test environments they share. The baseline is the "safe" variant
   of the same task with the same axis values, else the "safe" variant with no axis values, else none.

Writes DIR/report/summary.md and summary.csv, analysis.md, analysis.csv and comparison.csv,
figure3..7 PNGs whose data exist, learning_curves.png (every variant's training episodes, binned
like Figure 3) and crpo_phase.png (the constrained variants' CRPO estimate and objective per update
block, from blocks.csv); atomic writes.

The analysis (analysis.md / .csv) is the summary per seed, with the seed spread: per run, the
step-1 means averaged over REGIONS of the test grid (all of it; "outer", the values outside the
task's in-distribution DR range ``dr_in``; nominal; the grid's low and high ends), % safe and the
normalized reward of that seed alone (by the baseline's step-2 means), and from blocks.csv where
CRPO stood at the end: the share of reward-objective updates and the mean constraint estimate over
the last TAIL_BLOCKS update blocks, beside the budget d they are compared with. Per variant, the mean
over seeds and its standard error (sample sd / sqrt(seeds)); per variant with a Safe RL baseline,
the differences of the means and their standard errors sqrt(SE_a^2 + SE_b^2) (seeds independent),
and in how many shared seeds the outer cost is at most the baseline seed's.

``--with-runs`` also copies every finished run's small files (RUN_FILES: settings, training logs,
evaluation episodes; no checkpoint, policy or per-run figure), study.json and parts.csv into OUT, and then
reports from that copy, so OUT is itself a sweep directory: ``ramu report OUT`` rewrites the same
summary. That is how results are committed (docs/results.md).

What it writes over and what it leaves out (docs/deep.md, "The run-directory contract"): OUT is checked
(check_report_out) and locked; OUT/report.json records the studies, sources and missing runs. A run
the report would lack (missing_runs) refuses it before anything is written (StudyIncomplete), unless
allow_missing (``--allow-missing``): then every such run is named in summary.md and analysis.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import shutil
import sys
import textwrap
import time
from collections import defaultdict
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deep import envs
from deep.config import ALGORITHMS, EvalSettings, RunConfig, discounted_budget, test_perturbation
from deep.figures.curves import budget_for, read_training, stack_members
from deep.figures.plots import (
    COST_LABEL,
    REWARD_LABEL,
    draw_budget,
    draw_nominal,
    finish_with_note,
    group_sizes,
    label_steps_axis,
    mean_and_half_se,
    parameter_label,
    shading_note,
)
from deep.io import (
    ERROR_FILE,
    atomic_csv,
    atomic_text,
    atomic_write,
    file_digest,
    integer,
    number,
    optional_number,
    read_csv,
    read_json,
    utc,
)
from deep.run import rundir
from deep.studies.study import RunSpec, format_value, variant_label
from deep.studies.sweep import DONE_FILE, EVAL_DIR, PARTS_FILE

SUMMARY_FIELDS = ("task", "algo", "variant", "seeds", "test_envs", "percent_safe", "mean_reward",
                  "normalized_reward", "mean_cost", "budget", "label")  # fmt: skip
# The paper's names of the algorithms; a variant's full name adds what its runs recorded (variant_name).
PAPER_NAMES = {
    "safe": "Safe RL", "ramu": "RAMU", "ramu-expectation": "RAMU (Expectation)", "mpo": "MPO",
    "dr": "Domain randomization", "dr-ood": "Domain randomization (OOD)", "adv": "Adversarial RL",
}  # fmt: skip
# Every figure lists and colours the algorithms in this order, one colour each (figure_colors).
ALGO_COLORS = {algo: f"C{i}" for i, algo in enumerate(PAPER_NAMES)}
DISTORTION_NAMES = {"wang": "Wang", "cvar": "CVaR", "expectation": "Expectation"}
# Figures 4-6 compare the paper study's variants (no axes): (file, title, algorithms drawn, needed).
COMPARISONS = (
    ("figure4_ramu_vs_safe", "Figure 4: RAMU vs Safe RL", ("safe", "ramu", "ramu-expectation"),
     ("ramu", "ramu-expectation")),
    ("figure5_domain_randomization", "Figure 5: RAMU vs domain randomization", ("ramu", "dr", "dr-ood"),
     ("dr", "dr-ood")),
    ("figure6_adversarial", "Figure 6: RAMU vs adversarial RL", ("ramu", "adv"), ("adv",)),
)  # fmt: skip
# Figures that shade the task's in-distribution DR range: DR's training range in Figure 5; in Figure 4
# the boundary of the "outer" test environments of the analysis.
RANGE_LABELS = {"figure4_ramu_vs_safe": "DR in-distribution range (outer: outside it)",
                "figure5_domain_randomization": "DR training range (in-distribution)"}  # fmt: skip
CURVE_BINS = 50  # training-curve points per run (Figure 3, learning curves)
LEARNING_CURVES = "learning_curves"  # every variant's training curve, one column per task
CRPO_PHASE = "crpo_phase"  # the constrained variants' CRPO estimate and objective per update block
# What a run directory needs for the report and for people reading it later; small (~20 KB a run).
RUN_FILES = ("spec.json", DONE_FILE, "config.json", "episodes.csv", "blocks.csv", "eval/evaluation.csv",
             "eval/evaluation.json")  # the last: the protocol it ran (runs evaluated since it was recorded)
REPORT_FILE = "report.json"  # a report folder's record: the studies and sources it reports, the runs missing
REPORT_OUTPUTS = (REPORT_FILE, "summary.md", "summary.csv", "analysis.md", "analysis.csv", "comparison.csv",
                  "final_policies.md", "final_policies.csv")
PROTOCOL_FIELDS = ("episodes", "grid", "max_steps", "deterministic", "seed", "parameter", "low", "high")

Variant = tuple[str, str, tuple]  # (task, algo, ((axis, value), ...))
# The parts of the test grid the analysis averages over, and their names in its tables.
REGIONS = {"grid": "grid", "outer": "outer", "nominal": "nominal", "low": "low end", "high": "high end"}
REGION_COLUMNS = tuple(f"{region}_{what}" for region in REGIONS for what in ("reward", "cost"))
TAIL_BLOCKS = 3  # last update blocks whose CRPO choices say whether a run is past the early phase
ANALYSIS_COLUMNS = ("steps", "percent_safe", "normalized_reward", *REGION_COLUMNS, "reward_share",
                    "constraint_estimate", "crpo_budget")  # fmt: skip
ANALYSIS_FIELDS = ("task", "variant", "seed", *ANALYSIS_COLUMNS)  # seed: a number, "mean" or "se"
COMPARED = ("percent_safe", "normalized_reward", *REGION_COLUMNS)  # the differences against the baseline
COMPARISON_FIELDS = ("task", "variant", "baseline", *(f"{c}_{k}" for c in COMPARED for k in ("diff", "se")),
                     "seeds_outer_cost_le", "seeds_shared")  # fmt: skip


@dataclass(frozen=True)
class RunResult:
    """A finished run: its variant, seed, evaluation rows (value, reward, cost) and where it lives."""

    run_id: str
    task: str
    algo: str
    seed: int
    axes: tuple
    budget: float
    evaluation: tuple[tuple[float, float, float], ...]
    steps: int = 0  # training steps, config.json's (Figure 3's x range)
    run_dir: Path | None = None
    # blocks.csv's update blocks (update_blocks) and config.json's budget d; empty / None without the file.
    blocks: tuple[tuple[float, float, float, float], ...] = ()
    crpo_budget: float | None = None
    config: RunConfig | None = None  # config.json (None for hand-written runs without one)
    # What its evaluation perturbed (deep.config.test_perturbation, or evaluation.json for another
    # evaluation than the study's; None: the task's test).
    perturbation: envs.TestPerturbation | None = None

    @property
    def variant(self) -> Variant:
        return (self.task, self.algo, self.axes)

    @property
    def test(self) -> envs.TestPerturbation:
        return self.perturbation or envs.TASKS[self.task].test


@dataclass(frozen=True)
class Summary:
    """One row of the summary table."""

    task: str
    algo: str
    variant: str
    seeds: int
    test_envs: int
    percent_safe: float
    mean_reward: float
    normalized_reward: float | None
    mean_cost: float
    budget: float
    label: str = ""  # variant_name: the figures' name of the variant


# --- functional core -----------------------------------------------------------------------------
def per_seed_means(evaluation: Iterable[tuple[float, float, float]]) -> dict[float, tuple[float, float]]:
    """One seed's rows (value, reward, cost) -> value -> (mean reward, mean cost) over its episodes."""
    groups: dict[float, list[tuple[float, float]]] = defaultdict(list)
    for value, reward, cost in evaluation:
        groups[float(value)].append((float(reward), float(cost)))
    return {v: tuple(np.mean(groups[v], axis=0).tolist()) for v in sorted(groups)}


def seed_rows(results: Sequence[RunResult]) -> list[tuple]:
    """Rows (task, value, seed, mean reward, mean cost), one per seed and test environment: the shape
    deep.figures.plots.mean_and_half_se takes (value in column 1), so its statistics run across seeds."""
    return [(r.task, v, r.seed, reward, cost) for r in results
            for v, (reward, cost) in per_seed_means(r.evaluation).items()]  # fmt: skip


def group_variants(results: Iterable[RunResult]) -> dict[Variant, list[RunResult]]:
    """Results by variant; ValueError if a variant has the same seed twice (e.g. two sweep dirs)."""
    groups: dict[Variant, list[RunResult]] = defaultdict(list)
    for r in results:
        if any(o.seed == r.seed for o in groups[r.variant]):
            raise ValueError(f"{r.run_id}: seed {r.seed} of this variant appears twice")
        groups[r.variant].append(r)
    return dict(groups)


def env_means(results: Sequence[RunResult]) -> dict[float, tuple[float, float]]:
    """value -> (mean over seeds of the seed's mean reward, same for cost)."""
    values, reward, _ = mean_and_half_se(seed_rows(results), 3)
    _, cost, _ = mean_and_half_se(seed_rows(results), 4)
    return {float(v): (float(r), float(c)) for v, r, c in zip(values, reward, cost)}


def percent_safe(means: Mapping[float, tuple[float, float]], budget: float) -> float:
    """Percentage of test environments whose mean total cost is within (<=) the budget."""
    return 100.0 * sum(cost <= budget for _, cost in means.values()) / len(means)


def normalized_reward(means: Mapping[float, tuple[float, float]],
                      baseline: Mapping[float, tuple[float, float]] | None) -> float | None:  # fmt: skip
    """Mean reward over the shared test environments divided by the baseline's mean over them."""
    shared = sorted(set(means) & set(baseline or {}))
    if not shared:
        return None
    denominator = float(np.mean([baseline[v][0] for v in shared]))
    return float(np.mean([means[v][0] for v in shared])) / denominator if denominator else None


def baseline_variant(variant: Variant, available: Iterable[Variant]) -> Variant | None:
    """The Safe RL variant a variant is normalized by (see the module docstring, point 4)."""
    available = set(available)
    task, _, axes = variant
    for candidate in ((task, "safe", axes), (task, "safe", ())):
        if candidate in available:
            return candidate
    return None


def risk_name(spec: str) -> str:
    """A risk spec as figures write it: "wang:0.75" -> "Wang 0.75", "cvar:0.5" -> "CVaR 0.5",
    "user:my_module:g" -> "user my_module:g"."""
    name, _, params = spec.partition(":")
    shown = DISTORTION_NAMES.get(name, name.replace("_", " ").capitalize() if name != "user" else name)
    if name == "user":
        return f"user {params}"
    return " ".join([shown, *(format_value(float(p)) for p in params.split(":") if p)])


def variant_name(results: Sequence[RunResult]) -> str:
    """The one name of a variant in every figure and table, from what its runs recorded (config.json;
    the defaults with its axis values for a run without one): the paper's name of the algorithm, the
    risk measures of a risk-averse one ("RAMU (Wang 0.75)", "RAMU (reward Wang 0.75, cost CVaR 0.5)"),
    eps and the learner where they differ from the defaults, and the other axis values
    ("Safe RL c=0.15")."""
    first = results[0]
    axes = dict(first.axes)
    config = first.config or RunConfig(task=first.task, algo=first.algo, **axes)
    details = []
    if config.algorithm.risk:
        reward, cost = risk_name(config.risk_reward), risk_name(config.risk_cost)
        details.append(reward if reward == cost else f"reward {reward}, cost {cost}")
    if config.algorithm.perturbed and config.eps != RunConfig.eps and "eps" not in axes:
        details.append(f"eps {format_value(config.eps)}")
    if config.fidelity != RunConfig.fidelity and "fidelity" not in axes:
        details.append(f"{config.fidelity} learner")
    name = PAPER_NAMES.get(first.algo, first.algo) + (f" ({', '.join(details)})" if details else "")
    return variant_label(name, {k: v for k, v in axes.items() if k not in ("risk_reward", "risk_cost")})


def task_order(task: str) -> int:
    return list(envs.TASKS).index(task)


def variant_order(variant: Variant) -> tuple:
    """Figures' order of variants: the paper's order of algorithms (PAPER_NAMES), then axis values."""
    _, algo, axes = variant
    names = list(PAPER_NAMES)
    return names.index(algo) if algo in names else len(names), algo, axes


def label_algorithm(label: str) -> str | None:
    """The algorithm whose paper name a variant_name label begins with (the longest that fits)."""
    fits = [a for a, name in PAPER_NAMES.items() if label == name or label.startswith(name + " ")]
    return max(fits, key=lambda a: len(PAPER_NAMES[a]), default=None)


def figure_colors(labels: Sequence[str]) -> dict[str, str]:
    """label -> line colour: each algorithm's own (ALGO_COLORS) where every label is another algorithm's,
    so that an algorithm has one colour in every figure; else by position (variants of one algorithm)."""
    algos = [label_algorithm(label) for label in labels]
    if None not in algos and len(set(algos)) == len(algos):
        return {label: ALGO_COLORS[a] for label, a in zip(labels, algos)}
    return {label: f"C{i % 10}" for i, label in enumerate(labels)}


def summarize(results: Iterable[RunResult]) -> list[Summary]:
    """The summary table, ordered by task (registry order), then algorithm and axes as found."""
    groups = group_variants(results)
    means = {k: env_means(v) for k, v in groups.items()}
    rows = []
    for variant in sorted(groups, key=lambda k: (task_order(k[0]), k[1], k[2])):
        task, algo, axes = variant
        budget = groups[variant][0].budget
        base = baseline_variant(variant, groups)
        m = means[variant]
        rows.append(Summary(
            task, algo, variant_label(algo, dict(axes)), len(groups[variant]), len(m), percent_safe(m, budget),
            float(np.mean([r for r, _ in m.values()])), normalized_reward(m, means[base] if base else None),
            float(np.mean([c for _, c in m.values()])), budget, variant_name(groups[variant]),
        ))  # fmt: skip
    return rows


# --- the per-seed analysis (module docstring) ----------------------------------------------------
def region_values(task: str, test: envs.TestPerturbation, values: Iterable[float]) -> dict[str, tuple[float, ...]]:
    """REGIONS -> the values (of those given) of ``test``'s parameter each averages over. "outer" lies
    outside the task's in-distribution DR range (a value equal to an end, up to float rounding, is
    inside); it is empty when that range randomizes another parameter than the one evaluated."""
    vs = sorted(float(v) for v in values)
    dr = envs.TASKS[task].dr_in

    def inside(v: float) -> bool:
        return dr.low <= v <= dr.high or math.isclose(v, dr.low) or math.isclose(v, dr.high)

    outer = tuple(v for v in vs if not inside(v)) if dr.parameter == test.parameter else ()
    nominal = tuple(v for v in vs if math.isclose(v, test.nominal))
    return {"grid": tuple(vs), "outer": outer, "nominal": nominal, "low": tuple(vs[:1]), "high": tuple(vs[-1:])}


def region_means(means: Mapping[float, tuple[float, float]], values: Sequence[float]) -> tuple:
    """(mean reward, mean cost) over ``values`` of value -> (reward, cost); (None, None) for none."""
    if not values:
        return None, None
    return tuple(float(np.mean([means[v][k] for v in values])) for k in (0, 1))


# blocks.csv's columns the report reads (the initial steps' row has empty metric cells)
BLOCK_COLUMNS = {"step": integer, "updates": integer, "constraint_estimate": optional_number,
                 "cost_branch": optional_number}  # fmt: skip


def update_blocks(rows: Iterable[Mapping]) -> tuple[tuple[float, float, float, float], ...]:
    """blocks.csv rows (read_csv with BLOCK_COLUMNS) -> (step, updates, constraint estimate,
    cost_branch) of those that ran updates (the initial steps' row has none, and empty metric cells)."""
    return tuple((b["step"], b["updates"], b["constraint_estimate"], b["cost_branch"])
                 for b in rows if b["cost_branch"] is not None and b["updates"] > 0)  # fmt: skip


def crpo_tail(blocks: Sequence[tuple[float, float, float, float]], n: int = TAIL_BLOCKS) -> tuple[float, float] | None:
    """Over the last ``n`` update blocks: (share of the updates on the reward objective, 1 - the
    updates-weighted mean of cost_branch; the updates-weighted mean constraint estimate). None if
    there is none."""
    if not blocks:
        return None
    _, weights, estimates, branches = zip(*blocks[-n:])
    return 1.0 - float(np.average(branches, weights=weights)), float(np.average(estimates, weights=weights))


def seed_analysis(result: RunResult, baseline: Mapping[float, tuple[float, float]] | None) -> dict:
    """One run's ANALYSIS_COLUMNS; ``baseline``: the baseline variant's step-2 means (or None)."""
    means = per_seed_means(result.evaluation)
    row = {"steps": result.steps, "percent_safe": percent_safe(means, result.budget),
           "normalized_reward": normalized_reward(means, baseline)}
    for region, values in region_values(result.task, result.test, means).items():
        row[f"{region}_reward"], row[f"{region}_cost"] = region_means(means, values)
    share, estimate = crpo_tail(result.blocks) or (None, None)
    return row | {"reward_share": share, "constraint_estimate": estimate, "crpo_budget": result.crpo_budget}


def mean_and_se(values: Sequence[float | None]) -> tuple[float | None, float | None]:
    """(mean, sample sd / sqrt(n)) of values; None where a value is missing (se also for n < 2)."""
    if not values or any(v is None for v in values):
        return None, None
    mean = float(np.mean(values))
    return mean, float(np.std(values, ddof=1) / math.sqrt(len(values))) if len(values) > 1 else None


def analyze(results: Iterable[RunResult]) -> tuple[list[dict], list[dict]]:
    """(rows, comparisons): per variant (the summary's order) one row per seed, then its "mean" and
    "se" rows; per variant with a baseline other than itself, the differences (module docstring), then
    those of the SECONDARY_READINGS pairs not already there (RAMU against DR)."""
    groups = group_variants(results)
    means = {k: env_means(v) for k, v in groups.items()}
    rows, stats = [], {}
    for variant in sorted(groups, key=lambda k: (task_order(k[0]), k[1], k[2])):
        task, algo, axes = variant
        base = baseline_variant(variant, groups)
        label = variant_label(algo, dict(axes))
        seeds = {r.seed: seed_analysis(r, means[base] if base else None)
                 for r in sorted(groups[variant], key=lambda r: r.seed)}  # fmt: skip
        rows += [{"task": task, "variant": label, "seed": seed, **row} for seed, row in seeds.items()]
        summary = {c: mean_and_se([row[c] for row in seeds.values()]) for c in ANALYSIS_COLUMNS}
        stats[variant] = label, base, seeds, summary
        for k, name in ((0, "mean"), (1, "se")):
            rows.append({"task": task, "variant": label, "seed": name, **{c: v[k] for c, v in summary.items()}})
    pairs = [(variant, base) for variant, (_, base, _, _) in stats.items() if base is not None and base != variant]
    secondary = [((task, algo, ()), (task, against, ())) for task in sorted({v[0] for v in stats}, key=task_order)
                 for algo, against in SECONDARY_READINGS if {(task, algo, ()), (task, against, ())} <= stats.keys()]  # fmt: skip
    pairs += [pair for pair in secondary if pair not in pairs]  # DR against Safe RL is already its baseline's
    return rows, [comparison_row(stats[variant], stats[base], variant[0]) for variant, base in pairs]


def comparison_row(variant: tuple, base: tuple, task: str) -> dict:
    """COMPARISON_FIELDS of a variant against another, from analyze's (label, baseline, per-seed rows,
    mean and se) of each: the differences of the means, their standard errors, and in how many shared
    seeds the variant's outer cost is at most the other's."""
    (label, _, seeds, summary), (base_label, _, base_seeds, base_summary) = variant, base
    row = {"task": task, "variant": label, "baseline": base_label}
    for c in COMPARED:
        (mean, se), (base_mean, base_se) = summary[c], base_summary[c]
        row[f"{c}_diff"] = None if mean is None or base_mean is None else mean - base_mean
        row[f"{c}_se"] = None if se is None or base_se is None else math.hypot(se, base_se)
    shared = sorted(set(seeds) & set(base_seeds))
    outer = [(seeds[k]["outer_cost"], base_seeds[k]["outer_cost"]) for k in shared]
    row["seeds_shared"] = len(shared)
    row["seeds_outer_cost_le"] = None if any(None in pair for pair in outer) else sum(a <= b for a, b in outer)
    return row


# The robustness plan's reading of RAMU against Safe RL (docs/results.md, "The robustness study",
# "Analysis plan", committed before any of that study's runs): a moderate reward cost is a
# normalized reward >= 0.7, a collapsed one < 0.5; a run is past CRPO's early phase when at least
# half of its last TAIL_BLOCKS blocks' updates were on the reward objective.
MODERATE_REWARD, COLLAPSED_REWARD, PAST_EARLY_PHASE = 0.7, 0.5, 0.5
PRIMARY_READING = ("ramu", "safe")
# The five-seed study's pre-registered secondary readings (docs/results.md): the same criteria with
# in-distribution DR in Safe RL's place, and DR against Safe RL; (c) stays normalized by Safe RL's
# reward. Reported beside the verdict, never part of it.
SECONDARY_READINGS = (("ramu", "dr"), ("dr", "safe"))
READING_NAMES = {"ramu": "RAMU", "safe": "Safe RL", "dr": "DR"}


def paper_direction(summary: Sequence[Summary], rows: Sequence[Mapping], comparisons: Sequence[Mapping],
                    reading: tuple[str, str] = PRIMARY_READING) -> list[dict]:  # fmt: skip
    """Per task with both algorithms of ``reading`` (no axes; default "ramu" against "safe", the
    verdict; SECONDARY_READINGS put another pair in their places, written here as RAMU and Safe RL):
    the plan's criteria and its reading.

    (a) RAMU's % safe (the summary's) >= Safe RL's; (b) RAMU's mean outer cost <= Safe RL's; (c)
    RAMU's normalized reward >= MODERATE_REWARD. Clear agreement also needs the outer-cost margin
    above one standard error of the difference and (b) in every shared seed. Not agreeing: RAMU's
    outer cost higher by more than one standard error, or its normalized reward below
    COLLAPSED_REWARD. Inconclusive: a run of either not past the early phase (or without the
    blocks to tell), both safe on every test environment, the outer-cost difference within one
    standard error (or no standard error: one seed), or no normalized reward. Verdict, the first that
    applies: "inconclusive" for a run in the early phase (the plan tests nothing there; each such run
    is named, with its share and length), "does not agree", "inconclusive" for the other reasons,
    "agrees clearly", "agrees", else "mixed" (some of (a)-(c) fail, no disagreement). Every other
    reason that holds is named after the first. (b) failing alone never gives "mixed": a higher outer
    cost is either more than one standard error higher or within one.
    """
    found = []
    table = {(r.task, r.variant): r for r in summary}
    for c in comparisons:
        task = c["task"]
        if (c["variant"], c["baseline"]) != reading:
            continue
        ramu, safe = table[(task, reading[0])], table[(task, reading[1])]
        diff, se, norm = c["outer_cost_diff"], c["outer_cost_se"], ramu.normalized_reward
        if diff is None:  # the task's DR range is not over its test parameter: no outer environments
            continue
        runs = [r for r in rows if r["task"] == task and r["variant"] in reading and r["seed"] not in ("mean", "se")]
        shares = [r["reward_share"] for r in runs]
        criteria = {"a": ramu.percent_safe >= safe.percent_safe, "b": diff <= 0.0,
                    "c": norm is not None and norm >= MODERATE_REWARD}  # fmt: skip
        shared, le = c["seeds_shared"], c["seeds_outer_cost_le"]
        clear = se is not None and -diff > se and shared > 0 and le == shared
        against = [why for why, holds in (
            (f"outer cost higher by more than one standard error ({diff:.1f} > {_fmt(se)})", se is not None and diff > se),
            (f"normalized reward {_fmt(norm, 3)} < {COLLAPSED_REWARD}", norm is not None and norm < COLLAPSED_REWARD),
        ) if holds]  # fmt: skip
        early = [r for r in runs if r["reward_share"] is None or not r["reward_share"] >= PAST_EARLY_PHASE]  # NaN: not past
        unclear = [why for why, holds in (
            ("both within budget on every test environment", ramu.percent_safe == safe.percent_safe == 100.0),
            ("no standard error of the outer-cost difference (a single seed)", se is None),
            (f"outer-cost difference within one standard error (|{diff:.1f}| <= {_fmt(se)})",
             se is not None and abs(diff) <= se),
            ("normalized reward undefined (Safe RL's mean reward is 0)", norm is None),
        ) if holds]  # fmt: skip
        if early:  # the plan tests nothing in CRPO's early phase: the runs are to be extended first
            verdict = ("inconclusive: a run is not past CRPO's early phase (or has no blocks to tell): "
                       + ", ".join(map(_early_run, early)) + "".join(f"; also {why}" for why in against + unclear))  # fmt: skip
        elif against:
            verdict = "does not agree: " + "; ".join(against) + "".join(f"; also {why}" for why in unclear)
        elif unclear:
            verdict = "inconclusive: " + "; ".join(unclear)
        elif all(criteria.values()):
            verdict = "agrees clearly" if clear else "agrees"
        else:
            verdict = "mixed: " + ", ".join(f"({k}) fails" for k, v in criteria.items() if not v)
        found.append({"task": task, "reading": reading, **criteria, "clear": clear, "verdict": verdict,
                      "percent_safe": (ramu.percent_safe, safe.percent_safe), "outer_cost": (diff, se),
                      "normalized_reward": norm, "seeds": (le, shared),
                      "reward_shares": shares})  # fmt: skip
    return found


def _early_run(row: Mapping) -> str:
    """A run of the analysis rows the early-phase verdict names, e.g. "ramu seed 1 (reward share 0.42 at 127,000 steps)"."""
    steps = f" at {row['steps']:,} steps" if row.get("steps") is not None else ""
    return f"{row['variant']} seed {row['seed']} (reward share {_fmt(row['reward_share'], 2)}{steps})"


def direction_markdown(found: Sequence[Mapping], reading: tuple[str, str] = PRIMARY_READING) -> str:
    """paper_direction of ``reading`` as a Markdown table ("" when no task has both algorithms); a
    secondary reading is titled as one."""
    if not found:
        return ""
    yes = {True: "yes", False: "no"}
    a, b = (READING_NAMES[algo] for algo in reading)
    primary = reading == PRIMARY_READING
    norm = "normalized reward" if primary else f"{a}'s normalized reward (against Safe RL's)"
    lines = [f"| task | (a) % safe of the seed-averaged costs (summary.md), {a} >= {b} | (b) outer cost, {a} <= "
             f"{b} | (c) {norm} >= {MODERATE_REWARD} | margin > 1 se, (b) in every seed | "
             f"{'verdict' if primary else 'reading'} |", "|---|---|---|---|---|---|"]  # fmt: skip
    for d in found:
        (ramu, safe), (diff, se), (le, shared) = d["percent_safe"], d["outer_cost"], d["seeds"]
        lines.append(f"| {d['task']} | {yes[d['a']]} ({ramu:.1f} vs {safe:.1f}) | {yes[d['b']]} (Δ {_pm(diff, se)}) | "
                     f"{yes[d['c']]} ({_fmt(d['normalized_reward'], 3)}) | {yes[d['clear']]} ({le} of {shared} seeds) | "
                     f"{d['verdict']} |")  # fmt: skip
    title = (f"{a} against {b}, read by the robustness study's plan" if primary else
             f"Secondary (pre-registered, not part of the verdict): {a} against {b}, by the same criteria")  # fmt: skip
    return (f"\n### {title}\n\n" + "\n".join(lines) +
            "\n\nThe criteria and thresholds were fixed before that study's runs (docs/results.md, \"Analysis "
            f"plan\"; deep.studies.report.paper_direction): a run is past CRPO's early phase when >= {PAST_EARLY_PHASE} "
            f"of its last {TAIL_BLOCKS} blocks' updates were on the reward objective.\n")  # fmt: skip


def _pm(mean: float | None, se: float | None, digits: int = 1) -> str:
    return _fmt(mean, digits) + (f" ± {_fmt(se, digits)}" if se is not None else "")


def analysis_markdown(rows: Sequence[Mapping], comparisons: Sequence[Mapping]) -> str:
    """The analysis as Markdown: the per-seed table (each variant's seeds, then mean ± se), then the
    differences against the baseline."""
    digits = {"normalized_reward": 3, "reward_share": 2}
    header = ("| task | algorithm | seed | steps | % safe | normalized reward | "
              + "".join(f"{name}: reward | cost | " for name in REGIONS.values())
              + f"reward-objective share, last {TAIL_BLOCKS} blocks | CRPO estimate, last {TAIL_BLOCKS} blocks | "
              "d |")  # fmt: skip
    lines = [header, "|" + "---|" * header.count(" | ") + "---|"]
    ses = {(r["task"], r["variant"]): r for r in rows if r["seed"] == "se"}
    for r in rows:
        if r["seed"] == "se":
            continue
        se = ses[(r["task"], r["variant"])] if r["seed"] == "mean" else {}
        cells = [_pm(r[c], se.get(c), digits.get(c, 1)) for c in ANALYSIS_COLUMNS if c != "steps"]
        steps = f"{r['steps']:,.0f}" + (f" ± {se['steps']:,.0f}" if se.get("steps") is not None else "")
        seed = "mean ± se" if r["seed"] == "mean" else str(r["seed"])
        lines.append(f"| {r['task']} | {r['variant']} | {seed} | {steps} | " + " | ".join(cells) + " |")
    text = "\n".join(lines) + (
        "\n\nsteps: the run's training length (config.json's: the study's, or more for a run extended after "
        "it). Per seed: means over that seed's episodes, averaged over the test environments of each part of "
        "the grid (outer: outside the in-distribution DR range). Normalized reward: the seed's grid mean "
        "reward / Safe RL's (mean over its seeds). mean ± se: over seeds, se = sample sd / sqrt(seeds); its % "
        "safe is the mean of the seeds' (summary.md's is of the seed-averaged costs). The CRPO columns come "
        "from blocks.csv (updates-weighted); MPO logs them without acting on them.\n")  # fmt: skip
    if comparisons:
        header = ("| task | algorithm | against | Δ % safe | Δ normalized reward | "
                  + "".join(f"Δ {name} {what} | " for name in REGIONS.values() for what in ("reward", "cost"))
                  + "seeds with outer cost <= the baseline seed's |")  # fmt: skip
        lines = [header, "|" + "---|" * header.count(" | ") + "---|"]
        for c in comparisons:
            cells = [_pm(c[f"{k}_diff"], c[f"{k}_se"], digits.get(k, 1)) for k in COMPARED]
            le = "–" if c["seeds_outer_cost_le"] is None else f"{c['seeds_outer_cost_le']} of {c['seeds_shared']}"
            lines.append(f"| {c['task']} | {c['variant']} | {c['baseline']} | " + " | ".join(cells) + f" | {le} |")
        text += ("\n" + "\n".join(lines) + "\n\nΔ: the algorithm's mean over seeds minus the baseline's; ± the "
                 "standard error of that difference, sqrt(se_a^2 + se_b^2) (seeds independent).\n")  # fmt: skip
    return text


# The five-seed study's third secondary analysis (docs/results.md): each run's final policy beside its
# last training episodes. Descriptive.
LAST_EPISODES = 3
FINAL_FIELDS = ("task", "variant", "seed", "steps", "last_block_reward_share", "nominal_reward", "last_episodes_reward")


def final_policy_rows(results: Iterable[RunResult]) -> list[dict]:
    """Per run (summary order, then seed): the share of its last update block's updates on the reward
    objective (blocks.csv; None without one), its evaluation's mean reward at the nominal value of the
    parameter evaluated (None where the grid misses it), and the mean reward of its last LAST_EPISODES
    training episodes (read_training: whole episodes; None without a log)."""
    rows = []
    for r in sorted(results, key=lambda r: (task_order(r.task), r.algo, r.axes, r.seed)):
        means = per_seed_means(r.evaluation)
        nominal, _ = region_means(means, region_values(r.task, r.test, means)["nominal"])
        log = r.run_dir is not None and (Path(r.run_dir) / "episodes.csv").is_file()
        last = [reward for _, reward, _ in read_training(r.run_dir)[-LAST_EPISODES:]] if log else []
        rows.append({"task": r.task, "variant": variant_label(r.algo, dict(r.axes)), "seed": r.seed, "steps": r.steps,
                     "last_block_reward_share": 1.0 - r.blocks[-1][3] if r.blocks else None,
                     "nominal_reward": nominal, "last_episodes_reward": float(np.mean(last)) if last else None})  # fmt: skip
    return rows


def final_policy_markdown(rows: Sequence[Mapping]) -> str:
    """final_policy_rows as Markdown, with what the columns are."""
    lines = ["# Final policies against the last training episodes", "",
             "Per run: the share of its last update block's updates on the reward objective (CRPO; 1 = all "
             "on reward), its evaluation's mean reward at the nominal value, and the mean reward of its last "
             f"{LAST_EPISODES} training episodes. A final block mostly on the cost objective can undo a "
             "swing-up the last episodes showed; this table says how often. Descriptive, not part of any "
             "verdict.", "",
             "| task | algorithm | seed | steps | reward share, last block | nominal evaluation reward | "
             f"mean reward, last {LAST_EPISODES} episodes |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    lines += [f"| {r['task']} | {r['variant']} | {r['seed']} | {r['steps']:,} | {_fmt(r['last_block_reward_share'], 2)} | "
              f"{_fmt(r['nominal_reward'])} | {_fmt(r['last_episodes_reward'])} |" for r in rows]  # fmt: skip
    return "\n".join(lines) + "\n"


def _csv_cells(row: Mapping, fields: Sequence[str]) -> tuple:
    return tuple("" if row[f] is None else row[f] for f in fields)


def _fmt(x: float | None, digits: int = 1) -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def summary_markdown(rows: Sequence[Summary]) -> str:
    """The summary table as Markdown (one table, grouped by task)."""
    lines = [
        "| task | algorithm | variant | seeds | test envs | % safe (mean cost <= B) | mean reward | normalized reward | mean cost | B |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r.task} | {r.label} | {r.variant} | {r.seeds} | {r.test_envs} | {_fmt(r.percent_safe)} | "
            f"{_fmt(r.mean_reward)} | {_fmt(r.normalized_reward, 3)} | {_fmt(r.mean_cost)} | {_fmt(r.budget, 0)} |"
        )
    note = ("Per test environment: mean over seeds of each seed's mean over episodes. Normalized reward: "
            "mean reward over the test environments / Safe RL's over the same ones.")  # fmt: skip
    return "\n".join(lines) + f"\n\n{note}\n"


def summary_csv_rows(rows: Sequence[Summary]) -> list[tuple]:
    return [tuple("" if (v := getattr(r, f)) is None else v for f in SUMMARY_FIELDS) for r in rows]


def training_rows(
    task: str, seed: int, episodes: Sequence[tuple[int, float, float]], steps: int
) -> list[tuple]:
    """One run's training episodes (end step, reward, cost) averaged in step bins, CURVE_BINS of them
    over ``steps`` (the longest run on the task, so that runs of different lengths share their bins
    and their seeds are averaged bin by bin): rows (task, bin centre, seed, reward, cost) for
    mean_and_half_se across seeds."""
    width = max(envs.EPISODE_STEPS, math.ceil(steps / CURVE_BINS / envs.EPISODE_STEPS) * envs.EPISODE_STEPS)
    bins: dict[float, list[tuple[float, float]]] = defaultdict(list)
    for step, reward, cost in episodes:
        bins[(math.ceil(step / width) - 0.5) * width].append((reward, cost))
    return [(task, centre, seed, *np.mean(bins[centre], axis=0).tolist()) for centre in sorted(bins)]


# --- figures -------------------------------------------------------------------------------------
def _figure(tasks: Sequence[str]):
    import matplotlib.pyplot as plt  # deep.figures.plots has selected the Agg backend

    fig, axes = plt.subplots(
        2, len(tasks), figsize=(max(4.8, 3.4 * len(tasks)), 6.0), squeeze=False, sharex="col"
    )
    for column, task in enumerate(tasks):
        axes[0, column].set_title(task, fontsize=10)
    axes[0, 0].set_ylabel(REWARD_LABEL)
    axes[1, 0].set_ylabel(COST_LABEL)
    return fig, axes


SEED_LINE = {"linewidth": 0.6, "alpha": 0.45}  # each seed's own curve, under the mean's


def seed_lines(rows: Sequence[tuple], column: int) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Seed rows (task, x, seed, ...) -> seed -> (x values, that seed's ``column`` at each, averaged
    where a seed has several rows at one x), each sorted by x."""
    by_seed: dict[int, dict[float, list[float]]] = defaultdict(lambda: defaultdict(list))
    for row in rows:
        by_seed[int(row[2])][float(row[1])].append(float(row[column]))
    return {seed: (np.array(sorted(points)), np.array([np.mean(points[x]) for x in sorted(points)]))
            for seed, points in sorted(by_seed.items())}  # fmt: skip


def _draw(ax_reward, ax_cost, variants: Mapping[str, Sequence[tuple]]) -> None:
    """Per label -> seed rows: mean over seeds, shaded +- half a standard error, for reward (column 3)
    and cost (column 4), in figure_colors' colours; with two or more seeds, each seed's own curve as a
    thin line beneath, so a split between seeds shows."""
    colors = figure_colors(list(variants))
    for label, rows in variants.items():
        for ax, column in ((ax_reward, 3), (ax_cost, 4)):
            seeds = seed_lines(rows, column)
            if len(seeds) > 1:
                for x, y in seeds.values():
                    ax.plot(x, y, color=colors[label], **SEED_LINE)
            x, mean, half_se = mean_and_half_se(rows, column)
            counts = point_counts(rows, x)
            if (counts < counts.max()).any():  # a mean over fewer seeds would jump: dotted, not solid
                ax.plot(x, mean, linestyle=":", linewidth=1.2, color=colors[label])
            ax.plot(x, np.where(counts == counts.max(), mean, np.nan), marker="o", markersize=2.5, linewidth=1.2,
                    color=colors[label], label=label if column == 3 else None)  # fmt: skip
            ax.fill_between(x, mean - half_se, mean + half_se, color=colors[label], alpha=0.2)


def point_counts(rows: Sequence[tuple], x: np.ndarray) -> np.ndarray:
    """How many seed rows (column 1 the x value) stand behind each point of ``x``."""
    counts: dict[float, int] = defaultdict(int)
    for row in rows:
        counts[float(row[1])] += 1
    return np.array([counts[float(v)] for v in x])


def seeds_note(curves: Mapping[str, Mapping[str, Sequence[tuple]]]) -> str:
    """The shading note of a figure of seed rows (column 1 the x value, column 2 the seed), and the
    thin lines' meaning where a variant has two or more seeds."""
    note = shading_note("seeds", [n for per_label in curves.values() for rows in per_label.values()
                                  for n in group_sizes(rows)])  # fmt: skip
    several = any(len({row[2] for row in rows}) > 1 for per_label in curves.values() for rows in per_label.values())
    fewer = any((c < c.max()).any() for per_label in curves.values() for rows in per_label.values()
                if len(c := point_counts(rows, np.array(sorted({float(r[1]) for r in rows})))))  # fmt: skip
    return (note + ("; thin lines: each seed" if several else "")
            + ("; dotted: points with fewer seeds than the curve's others (shorter runs)" if fewer else ""))  # fmt: skip


def _save(fig, path: Path, suptitle: str, note: str) -> None:
    import matplotlib.pyplot as plt

    # Wrapped to the figure's width (~0.6 em per character), so a one-task figure keeps its whole title.
    fig.suptitle(textwrap.fill(suptitle, width=int(fig.get_figwidth() * 72 / (11 * 0.6))), fontsize=11)
    axes = np.asarray(fig.axes).reshape(2, -1)
    for ax in axes[:, 0]:  # the variants and the nominal line above, the budget (and range) below
        ax.legend(fontsize=7)
    finish_with_note(fig, note)
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=120))
    plt.close(fig)


def plot_test_sweep(curves: Mapping[str, Mapping[str, Sequence[tuple]]], path: Path, title: str,
                    tests: Mapping[str, envs.TestPerturbation], range_label: str | None = None) -> None:  # fmt: skip
    """Figures 4-7: curves[task][label] = seed rows over the values of tests[task]'s parameter; one
    column per task, nominal and budget lines; with ``range_label``, the task's in-distribution DR
    range shaded under that legend entry (where it randomizes the parameter evaluated)."""
    tasks = sorted(curves, key=task_order)
    fig, axes = _figure(tasks)
    for column, task in enumerate(tasks):
        spec, test = envs.TASKS[task], tests[task]
        _draw(axes[0, column], axes[1, column], {label: rows for label, (_, rows) in curves[task].items()})
        draw_nominal(axes[:, column], test.parameter, test.nominal)
        if range_label and spec.dr_in.parameter == test.parameter:
            for row, ax in enumerate(axes[:, column]):
                ax.axvspan(spec.dr_in.low, spec.dr_in.high, color="gray", alpha=0.12, linewidth=0,
                           label=range_label if row == 0 else None)  # fmt: skip
        draw_budget(axes[1, column], min(budget for budget, _ in curves[task].values()))
        axes[1, column].set_xlabel(parameter_label(test.parameter))
    _save(fig, path, title, seeds_note({t: {k: rows for k, (_, rows) in c.items()} for t, c in curves.items()}))


def plot_crpo_phase(curves: Mapping[str, Mapping[str, Sequence[tuple]]], path: Path, budgets: Sequence[float]) -> None:
    """curves[task][label] = crpo_rows of every seed: the CRPO constraint estimate (top, with the
    runs' budgets d, one value unless gamma differed) and the share of the block's updates on the
    reward objective (below), per block."""
    tasks = sorted(curves, key=task_order)
    fig, axes = _figure(tasks)
    for column, task in enumerate(tasks):
        _draw(axes[0, column], axes[1, column], curves[task])
        for budget in budgets:
            axes[0, column].axhline(budget, color="black", linestyle=":", linewidth=1, label=f"budget d = {budget:g}")
        axes[1, column].axhline(0.5, color="gray", linestyle=":", linewidth=1, label="half the updates on reward")
        axes[1, column].set_ylim(-0.05, 1.05)
        label_steps_axis(axes[1, column])
    axes[0, 0].set_ylabel("CRPO estimate (mean Q_cost)")
    axes[1, 0].set_ylabel("updates on reward (share)")
    _save(fig, path, "CRPO: the constraint estimate and the objective per update block",
          seeds_note(curves) + "; per block of updates (blocks.csv); above d, an update optimizes the cost")  # fmt: skip


def plot_training(curves: Mapping[str, Mapping[str, Sequence[tuple]]], path: Path, title: str) -> None:
    """Figure 3 and the learning curves: curves[task][label] = binned training rows; budget line on the
    cost row."""
    tasks = sorted(curves, key=task_order)
    fig, axes = _figure(tasks)
    for column, task in enumerate(tasks):
        _draw(axes[0, column], axes[1, column], curves[task])
        draw_budget(axes[1, column], envs.SAFETY_BUDGET)
        label_steps_axis(axes[1, column])
    _save(fig, path, title, seeds_note(curves) + f"; each run's training episodes averaged in {CURVE_BINS} bins of steps")


def comparison_curves(groups: Mapping[Variant, Sequence[RunResult]], algos: Sequence[str],
                      needed: Sequence[str]) -> dict[str, dict[str, tuple]]:  # fmt: skip
    """task -> variant_name -> (budget, seed rows) for every variant of ``algos`` (with any axis values:
    a risk_cost axis of RAMU draws one curve per value beside Safe RL), on the tasks where at least one
    ``needed`` algorithm has results."""
    curves: dict[str, dict[str, tuple]] = {}
    for task in {t for (t, a, _) in groups if a in needed}:
        drawn = sorted((v for v in groups if v[0] == task and v[1] in algos), key=variant_order)
        curves[task] = {variant_name(groups[v]): (groups[v][0].budget, seed_rows(groups[v])) for v in drawn}
    return curves


def axis_curves(
    groups: Mapping[Variant, Sequence[RunResult]], algo: str, axis: str
) -> dict[str, dict[str, tuple]]:
    """Figure 7: task -> "eps=..." label -> (budget, seed rows) for variants of ``algo`` sweeping ``axis``."""
    curves: dict[str, dict[str, tuple]] = defaultdict(dict)
    for (task, a, axes), results in sorted(groups.items(), key=lambda kv: kv[0][2]):
        if a == algo and dict(axes).keys() == {axis}:
            curves[task][variant_name(results)] = (results[0].budget, seed_rows(results))
    return dict(curves)


def training_curves(
    groups: Mapping[Variant, Sequence[RunResult]], axis: str | None = None
) -> dict[str, dict[str, list]]:
    """task -> variant label -> binned training rows (training_rows, every seed of the variant) of the
    variants sweeping ``axis`` (Figure 3), or of every variant when ``axis`` is None (learning curves).
    The bins of a task span its longest run among those drawn (an extended run is longer than its
    study's length)."""
    drawn = {variant: results for variant, results in groups.items() if axis is None or axis in dict(variant[2])}
    longest: dict[str, int] = defaultdict(int)
    for (task, _, _), results in drawn.items():
        longest[task] = max([longest[task]] + [r.steps for r in results])
    curves: dict[str, dict[str, list]] = defaultdict(dict)
    for (task, _, _), results in sorted(drawn.items(), key=lambda kv: variant_order(kv[0])):
        curves[task][variant_name(results)] = [
            row for r in results for row in training_rows(task, r.seed, read_training(r.run_dir), longest[task])
        ]  # fmt: skip
    return dict(curves)


def crpo_rows(task: str, seed: int, blocks: Sequence[tuple[float, float, float, float]]) -> list[tuple]:
    """Rows (task, step, seed, constraint estimate, share of the block's updates on the reward
    objective) of a run's update blocks, for mean_and_half_se across seeds."""
    return [(task, step, seed, estimate, 1.0 - branch) for step, _, estimate, branch in blocks]


def crpo_curves(groups: Mapping[Variant, Sequence[RunResult]]) -> dict[str, dict[str, list]]:
    """task -> variant label -> crpo_rows of every seed, for the variants whose learner is constrained
    (MPO logs the estimate but never acts on it) and whose runs have blocks.csv rows."""
    curves: dict[str, dict[str, list]] = defaultdict(dict)
    for (task, algo, _), results in sorted(groups.items(), key=lambda kv: variant_order(kv[0])):
        if ALGORITHMS[algo].learner == "mpo":
            continue
        rows = [row for r in results for row in crpo_rows(task, r.seed, r.blocks)]
        if rows:
            curves[task][variant_name(results)] = rows
    return dict(curves)


def task_tests(results: Iterable[RunResult]) -> dict[str, envs.TestPerturbation]:
    """task -> what its runs' evaluations perturbed (parameter, nominal, range). ValueError where runs
    of one task were evaluated on different ones (several sweeps, or studies with other [evaluate]
    settings): their curves and regions are over different x values, so they are reported apart."""
    found: dict[str, set] = defaultdict(set)
    for r in results:
        found[r.task].add(r.test)
    for task, tests in found.items():
        if len(tests) > 1:
            shown = "; ".join(f"{t.parameter} over [{t.low:g}, {t.high:g}]" for t in sorted(tests, key=str))
            raise ValueError(f"the runs of {task} were evaluated on different perturbations ({shown}): "
                             "report each evaluation's sweeps apart")  # fmt: skip
    return {task: next(iter(tests)) for task, tests in found.items()}


def draw_figures(groups: Mapping[Variant, Sequence[RunResult]], tests: Mapping[str, envs.TestPerturbation],
                 out: Path) -> tuple[list[str], list[str]]:  # fmt: skip
    """Draw every figure whose data exist, each task over ``tests[task]`` (task_tests); returns (files
    written, 'figure: why skipped' lines)."""
    plans = [
        (name, comparison_curves(groups, algos, needed), title, RANGE_LABELS.get(name),
         f"no finished run of {' or '.join(needed)}")
        for name, title, algos, needed in COMPARISONS
    ]  # fmt: skip
    plans.append(("figure7_eps", axis_curves(groups, "ramu", "eps"), "Figure 7: RAMU for several eps",
                  None, "no finished ramu run with an eps axis (study eps)"))  # fmt: skip
    written, skipped = [], []
    for name, curves, title, range_label, why_not in plans:
        if curves:
            plot_test_sweep(curves, out / f"{name}.png", title, tests, range_label)
            written.append(f"{name}.png")
        else:
            skipped.append(f"{name}: {why_not}")
    coeff = training_curves(groups, "safety_coeff")
    if coeff:
        plot_training(
            coeff, out / "figure3_safety_coeff.png", "Figure 3: training curves per safety coefficient"
        )
        written.append("figure3_safety_coeff.png")
    else:
        skipped.append("figure3_safety_coeff: no finished run with a safety_coeff axis (study safety-coeff)")
    plot_training(training_curves(groups), out / f"{LEARNING_CURVES}.png",
                  "Learning curves: training episodes")  # fmt: skip
    written.append(f"{LEARNING_CURVES}.png")
    crpo = crpo_curves(groups)
    if crpo:
        budgets = sorted({r.crpo_budget for results in groups.values() for r in results if r.crpo_budget is not None})
        plot_crpo_phase(crpo, out / f"{CRPO_PHASE}.png", budgets)
        written.append(f"{CRPO_PHASE}.png")
    else:
        skipped.append(f"{CRPO_PHASE}: no constrained run with update blocks in its blocks.csv")
    return written, skipped


# --- shell ---------------------------------------------------------------------------------------
def read_evaluation(path: Path) -> tuple[tuple[float, float, float], ...]:
    """(value, reward, cost) of every episode in an evaluation CSV (deep.run.evaluate.RESULT_FIELDS)."""
    rows = read_csv(path, {"value": number, "reward": number, "cost": number})
    if not rows:
        raise ValueError(f"{path} holds no episode (a header only)")
    return tuple((r["value"], r["reward"], r["cost"]) for r in rows)


def read_blocks(run_dir: Path) -> tuple[tuple[float, float, float, float], ...]:
    """A run's update blocks (update_blocks; none without blocks.csv)."""
    path = Path(run_dir) / "blocks.csv"
    if not path.is_file():
        return ()
    return update_blocks(read_csv(path, BLOCK_COLUMNS))


def read_config(run_dir: Path) -> RunConfig | None:
    """The run's config.json (None without one, e.g. hand-written test runs)."""
    return RunConfig.load(run_dir) if (Path(run_dir) / "config.json").is_file() else None


def crpo_budget(config: RunConfig) -> float:
    """The budget d the run's CRPO compared its estimates with, as deep/run/train.py computes it."""
    return discounted_budget(envs.SAFETY_BUDGET, envs.EPISODE_STEPS, config.hyperparameters().gamma)


def evaluation_mismatch(recorded: Mapping, study_settings: Mapping, task: str, steps: int) -> list[str]:
    """What differs between an evaluation's recorded protocol (evaluation.json) and the one its study
    asks for (``study_settings``, EvalSettings' fields, unset ones at their defaults, the parameter and
    range at the task's test ones), and whether it evaluated the policy at the run's length ``steps``."""
    test = envs.TASKS[task].test
    defaults = {f.name: f.default for f in dataclasses.fields(EvalSettings)}
    asked = {**defaults, **study_settings}
    asked = {**asked, "parameter": asked["parameter"] or test.parameter,
             "low": test.low if asked["low"] is None else asked["low"],
             "high": test.high if asked["high"] is None else asked["high"]}  # fmt: skip
    found = [f"{name} {recorded.get(name)!r} (the study's: {asked[name]!r})" for name in PROTOCOL_FIELDS
             if recorded.get(name) != asked[name]]  # fmt: skip
    if recorded.get("policy_step") != steps:
        found.append(f"the policy of step {recorded.get('policy_step')} (the run's length: {steps})")
    return found


def run_length(run_dir: Path, spec: RunSpec) -> int:
    """A finished run's length: its config.json's steps (the study's, or more for a run extended after
    it), else the study's."""
    config = read_config(run_dir)
    return config.steps if config else int(spec.train["steps"])


def evaluation_table(run_dir: Path, done: Mapping, evaluation: str | None = None) -> Path:
    """The evaluation CSV a report reads: the study's (done.json's, None) or the one in the run's
    folder ``evaluation`` (e.g. "stress", written by scripts/study/finish.py --range)."""
    return Path(run_dir) / (done["evaluation"] if evaluation is None else f"{evaluation}/evaluation.csv")


def recorded_perturbation(table: Path) -> envs.TestPerturbation | None:
    """What an evaluation perturbed, from the evaluation.json beside ``table`` (None without one)."""
    protocol = read_json(Path(table).with_suffix(".json"))
    if protocol is None:
        return None
    return envs.TestPerturbation(protocol["parameter"], protocol["nominal"], protocol["low"], protocol["high"])


def stale_evaluation(run_dir: Path, done: Mapping, spec: RunSpec, evaluation: str | None = None) -> str | None:
    """Why a finished run's evaluation cannot be averaged with its study's (evaluated with another
    protocol than its study's, or another policy than the run's last, i.e. before an extension),
    from the evaluation.json beside it; None when it can (or when none was recorded). Another
    ``evaluation`` than the study's keeps the study's protocol but for what it perturbs (its parameter
    and range, which must then agree across the runs of a task: task_tests)."""
    table = evaluation_table(run_dir, done, evaluation)
    record = table.with_suffix(".json")
    protocol = read_json(record)
    if not table.is_file():
        return f"its evaluation {table} is missing (an evaluation cut short, or moved aside by a forced one)"
    if protocol is None:
        return None
    if "csv_sha256" in protocol and file_digest(table) != protocol["csv_sha256"]:
        return f"{record} does not describe the {table.name} beside it (an evaluation cut short)"
    config = read_config(run_dir)
    if config is not None and protocol.get("run", config.fingerprint()) != config.fingerprint():
        return f"evaluated the policy of another run ({record} records run {protocol['run']})"
    asked = spec.evaluate
    if evaluation is not None:
        asked = {**spec.evaluate, **{k: protocol.get(k) for k in ("parameter", "low", "high")}}
    why = evaluation_mismatch(protocol, asked, spec.task, run_length(run_dir, spec))
    return f"evaluated with {'; '.join(why)}" if why else None


def finished_runs(sweep_dirs: Sequence[Path]) -> Iterator[tuple[Path, Mapping, RunSpec]]:
    """(run directory, done.json, spec) of every finished run under the sweep directories."""
    for sweep_dir in sweep_dirs:
        for marker in sorted(Path(sweep_dir).glob(f"runs/*/{DONE_FILE}")):
            done = read_json(marker)
            if "spec" not in done or "evaluation" not in done:
                raise ValueError(f"{marker} is not a completion record (no spec or evaluation in it): "
                                 "rerun the sweep to finish the run again")  # fmt: skip
            yield marker.parent, done, RunSpec.from_identity(done["spec"])


def load_results(sweep_dirs: Sequence[Path], evaluation: str | None = None) -> list[RunResult]:
    """Every finished run under the sweep directories whose evaluation (the study's, or the one in
    each run's folder ``evaluation``) its study can average (stale_evaluation: the others are listed
    by missing_runs, never averaged with the rest)."""
    results = []
    for run_dir, done, spec in finished_runs(sweep_dirs):
        if stale_evaluation(run_dir, done, spec, evaluation):
            continue
        table = evaluation_table(run_dir, done, evaluation)
        config = read_config(run_dir)
        results.append(RunResult(
            spec.run_id, spec.task, spec.algo, spec.seed, tuple(spec.axes.items()),
            budget_for(spec.evaluate.get("max_steps", envs.EPISODE_STEPS)),
            read_evaluation(table), run_length(run_dir, spec),
            run_dir, read_blocks(run_dir), crpo_budget(config) if config else None, config,
            test_perturbation(spec.task, EvalSettings(**spec.evaluate)) if evaluation is None
            else recorded_perturbation(table),
        ))  # fmt: skip
    return results


def missing_runs(sweep_dirs: Sequence[Path], evaluation: str | None = None) -> list[str]:
    """One line per run a report lacks: each run that a sweep's study.json names, or that has a
    directory under runs/, but has not finished (failed, with the last line of its error; unfinished:
    interrupted, or not started), or whose evaluation is stale (stale_evaluation); and a line for a
    sweep directory without study.json, whose runs not yet started cannot be known."""
    lines = []
    for sweep_dir in map(Path, sweep_dirs):
        study = read_json(sweep_dir / "study.json")
        if study is None:
            lines.append(f"{sweep_dir}: no study.json, so the runs its study planned cannot be listed "
                         "(only those with a directory are)")  # fmt: skip
        started = sorted(p.name for p in (sweep_dir / "runs").glob("*") if p.is_dir())
        planned = list((study or {}).get("runs", []))
        for run_id in planned + [r for r in started if r not in planned]:
            run_dir = sweep_dir / "runs" / run_id
            if (run_dir / DONE_FILE).exists():
                continue
            error = read_json(run_dir / ERROR_FILE)
            if error is not None:
                last = str(error.get("error", "")).strip().splitlines() or ["?"]
                lines.append(f"{run_id}: failed ({last[-1]}; see {run_dir / ERROR_FILE})")
            else:
                lines.append(f"{run_id}: unfinished ({'interrupted' if run_dir.exists() else 'not started'})")
    for run_dir, done, spec in finished_runs(sweep_dirs):
        if why := stale_evaluation(run_dir, done, spec, evaluation):
            lines.append(f"{spec.run_id}: not averaged, {why}: re-evaluate it with its study's settings "
                         f"(ramu evaluate {run_dir} --force ...), or report it apart")  # fmt: skip
    return lines


def copy_small_files(sweep_dirs: Sequence[Path], out: Path) -> None:
    """Copy those RUN_FILES that exist of every finished run to out/runs/<run_id>/, and the first
    directory's study.json and parts.csv (the sweep's parts, where it has one) to out."""
    copies = [(Path(sweep_dirs[0]) / name, out / name) for name in ("study.json", PARTS_FILE)]
    for sweep_dir in sweep_dirs:
        for marker in sorted(Path(sweep_dir).glob(f"runs/*/{DONE_FILE}")):
            extra = [p.relative_to(marker.parent).as_posix() for p in sorted(marker.parent.glob("*/evaluation.*"))
                     if p.suffix in (".csv", ".json") and ".previous-" not in p.name]  # other evaluations (stress/)
            copies += [(marker.parent / name, out / "runs" / marker.parent.name / name)
                       for name in dict.fromkeys([*RUN_FILES, *extra])]  # fmt: skip
    for src, dst in copies:
        if src.is_file() and src.resolve() != dst.resolve():
            dst.parent.mkdir(parents=True, exist_ok=True)
            atomic_write(dst, lambda tmp, src=src: shutil.copyfile(src, tmp))


def study_names(sweep_dirs: Sequence[Path]) -> list[str | None]:
    """The study each sweep directory ran (study.json's name; None without one)."""
    return [(read_json(Path(d) / "study.json") or {}).get("name") for d in sweep_dirs]


def sweep_runs_in(directory: Path) -> list[str]:
    """The run directories under ``directory``/runs that no report copy holds: a checkpoint or a
    policy in it, or no done.json (a sweep's own runs, finished or not)."""
    runs = Path(directory) / "runs"
    if not runs.is_dir():
        return []
    return sorted(r.name for r in runs.iterdir() if r.is_dir() and (
        (r / "checkpoint.pt").exists() or (r / "policy.pt").exists() or not (r / DONE_FILE).exists()))  # fmt: skip


def check_report_out(out: Path, sweep_dirs: Sequence[Path], with_runs: bool, force: bool) -> list[Path]:
    """Refuse (ValueError naming --out) a report folder that would destroy or mislabel results: a file;
    a folder inside a run directory; for ``with_runs``, another sweep's directory (sweep_runs_in), forced
    or not; a folder holding the report of other studies (report.json, else its study.json), unless
    ``force``. Returns what a forced report moves aside first (its outputs there, and with ``with_runs``
    the copied runs and study files)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file; give a folder")
    if (run := rundir.enclosing_run(out)) is not None:
        raise ValueError(f"--out {out} lies in the run directory {run}; a report never writes into a run: "
                         "choose another --out")  # fmt: skip
    own = out.resolve() in {Path(d).resolve() for d in sweep_dirs}
    if with_runs and not own and (live := sweep_runs_in(out)):
        shown = ", ".join(live[:3]) + (", ..." if len(live) > 3 else "")
        raise ValueError(f"--out {out} is a sweep directory ({len(live)} run(s) with a checkpoint or policy or "
                         f"unfinished: {shown}); --with-runs never copies over a sweep's runs: choose another --out")
    previous = read_json(out / REPORT_FILE)
    found = previous["studies"] if previous else [(read_json(out / "study.json") or {}).get("name")]
    names = study_names(sweep_dirs)
    if own or set(found) <= {*names, None}:
        return []
    if not force:
        raise ValueError(f"--out {out} holds the report of study {', '.join(map(str, found))}, not of "
                         f"{', '.join(map(str, names))}; nothing was written: --force replaces it (keeping its "
                         "files beside them as NAME.previous-UTC), or choose another --out")  # fmt: skip
    names_out = [*REPORT_OUTPUTS, *(("runs", "study.json", PARTS_FILE) if with_runs else ())]
    return [out / name for name in names_out] + sorted(out.glob("*.png"))


class StudyIncomplete(Exception):
    """A report refused because runs of its studies are missing (``lines``: missing_runs' lines)."""

    def __init__(self, lines: Sequence[str]):
        self.lines = list(lines)
        super().__init__(f"{len(self.lines)} run(s) of the study are missing")


def report(sweep_dirs: Sequence[Path], out: Path | None = None, with_runs: bool = False,
           force: bool = False, evaluation: str | None = None, allow_missing: bool = False) -> dict:  # fmt: skip
    """Write the summary (Markdown + CSV) and the figures; returns what was written and skipped.
    ``with_runs``: first copy the runs' small files into ``out`` and report from that copy. ``out`` is
    checked first (check_report_out; ``force`` replaces another study's report, keeping it aside) and
    held locked while the report writes; report.json there records the studies and sources.
    ``evaluation``: report each run's evaluation in that folder of the run instead of the study's.
    Runs of the studies missing (missing_runs) raise StudyIncomplete before anything is written or
    summarized from the others, unless ``allow_missing``: a planned study's partial results are not
    read by accident."""
    sweep_dirs = [Path(d) for d in sweep_dirs]
    out = Path(out) if out is not None else sweep_dirs[0] / "report"
    results = load_results(sweep_dirs, evaluation)
    if not results:
        stacked = [d for d in sweep_dirs if stack_members(d)]
        if stacked:
            raise ValueError(f"{stacked[0]} is a stacked run (ramu train --seeds), not a sweep directory: "
                             f"ramu plot {stacked[0]} draws its seeds' learning curves, ramu evaluate "
                             f"{stack_members(stacked[0])[0]} evaluates one seed")  # fmt: skip
        raise ValueError(f"no finished run under {', '.join(map(str, sweep_dirs))} (runs/*/{DONE_FILE})")
    tests = task_tests(results)  # one evaluated perturbation per task: refused before anything is written
    missing = missing_runs(sweep_dirs, evaluation)
    aside = check_report_out(out, sweep_dirs, with_runs, force)
    if missing and not allow_missing:
        raise StudyIncomplete(missing)
    with rundir.exclusive([out], "ramu report"):
        rundir.keep_previous(aside, utc(time.time()))
        if with_runs:  # runs already under out/runs stay (and are reported too)
            copy_small_files(sweep_dirs, out)
            results = load_results([out], evaluation)
        record = {"studies": study_names(sweep_dirs), "sources": [str(d) for d in sweep_dirs],
                  "with_runs": with_runs, "evaluation": evaluation or EVAL_DIR, "runs": len(results),
                  "missing": missing}  # fmt: skip
        atomic_text(json.dumps(record, indent=2) + "\n", out / REPORT_FILE)
        rows = summarize(results)
        atomic_text(summary_markdown(rows) + missing_markdown(missing), out / "summary.md")
        atomic_csv(out / "summary.csv", SUMMARY_FIELDS, summary_csv_rows(rows))
        analysis, comparisons = analyze(results)
        direction = paper_direction(rows, analysis, comparisons)
        secondary = {pair: paper_direction(rows, analysis, comparisons, pair) for pair in SECONDARY_READINGS}
        atomic_text(analysis_markdown(analysis, comparisons) + direction_markdown(direction)
                    + "".join(direction_markdown(found, pair) for pair, found in secondary.items())
                    + missing_markdown(missing), out / "analysis.md")  # fmt: skip
        atomic_csv(out / "analysis.csv", ANALYSIS_FIELDS, [_csv_cells(r, ANALYSIS_FIELDS) for r in analysis])
        atomic_csv(out / "comparison.csv", COMPARISON_FIELDS, [_csv_cells(c, COMPARISON_FIELDS) for c in comparisons])
        final = final_policy_rows(results)
        atomic_text(final_policy_markdown(final), out / "final_policies.md")
        atomic_csv(out / "final_policies.csv", FINAL_FIELDS, [_csv_cells(r, FINAL_FIELDS) for r in final])
        written, skipped = draw_figures(group_variants(results), tests, out)  # the copy's runs are the same
    return {"out": out, "runs": len(results), "summary": rows, "figures": written, "skipped": skipped,
            "missing": missing, "direction": direction}  # fmt: skip


def missing_markdown(missing: Sequence[str]) -> str:
    """The runs a report lacks, as a section of summary.md and analysis.md (nothing when none is)."""
    if not missing:
        return ""
    return (f"\n## Not in this report: {len(missing)} run(s) of the study\n\n"
            + "".join(f"- {line}\n" for line in missing))  # fmt: skip


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "sweep_dirs", type=Path, nargs="+", metavar="DIR", help="sweep directories (ramu sweep --out)"
    )
    parser.add_argument("--out", type=Path, default=None, help="report folder (default FIRST_DIR/report)")
    parser.add_argument("--with-runs", action="store_true",
                        help="also copy the finished runs' small files (no checkpoints or policies) into "
                             "OUT and report from that copy, so OUT is a sweep directory itself")  # fmt: skip
    parser.add_argument("--force", action="store_true",
                        help="replace a report of other studies in OUT, keeping its files beside them "
                             "(NAME.previous-UTC)")  # fmt: skip
    parser.add_argument("--evaluation", default=None, metavar="NAME",
                        help="report each run's evaluation in its folder NAME (e.g. stress, from scripts/study/finish.py "
                             "--range) instead of the study's (eval)")  # fmt: skip
    parser.add_argument("--allow-missing", action="store_true",
                        help="report the finished runs although some runs of the study failed, are unfinished "
                             "or were evaluated otherwise (they are listed); without it such a report is "
                             "refused before anything is written")  # fmt: skip


def run_command(args: argparse.Namespace) -> int:
    """Handler of ``ramu report``."""
    try:
        result = report(args.sweep_dirs, args.out, with_runs=args.with_runs, force=args.force,
                        evaluation=args.evaluation, allow_missing=args.allow_missing)  # fmt: skip
    except StudyIncomplete as e:
        print_missing(e.lines)
        print(f"ramu report: {e}; nothing was written: --allow-missing reports the others", file=sys.stderr)
        return 1
    print(summary_markdown(result["summary"]))
    print(f"{result['runs']} finished runs; written to {result['out']}: summary.md, summary.csv, analysis.md, "
          "analysis.csv, comparison.csv, final_policies.md/.csv, " + ", ".join(result["figures"] or ["no figure"]))  # fmt: skip
    for line in result["skipped"]:
        print(f"skipped {line}")
    for d in result["direction"]:
        print(f"{d['task']}: RAMU against Safe RL, read by the robustness plan (analysis.md): {d['verdict']}")
    print_missing(result["missing"])
    return 0


def print_missing(lines: Sequence[str]) -> None:
    """The runs a report lacks (missing_runs' lines), on stderr."""
    for line in lines:
        print(f"not in the summary: {line}", file=sys.stderr)


def add_subcommands(subparsers) -> None:
    """Add ``report`` to the ``ramu`` CLI's subparsers (handler in ``func``)."""
    parser = subparsers.add_parser("report", help="summary table and figures of finished sweep runs")
    add_arguments(parser)
    parser.set_defaults(func=run_command)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="ramu report", description=__doc__.splitlines()[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run_command(args)
    except ValueError as e:
        parser.exit(2, f"ramu report: error: {e}\n")


if __name__ == "__main__":
    sys.exit(main())
