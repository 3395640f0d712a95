"""The committed results (docs/results.md): each docs/results/<study>/ is a sweep directory
holding the runs' small files, its summary is what `ramu report` computes from them, its runs are
the shipped study's, and (slow) a rerun of one run of `learning` lands within the committed
seed-to-seed band."""

from __future__ import annotations

import csv
import json
import statistics
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import pytest

from deep import envs
from deep.config import EvalSettings
from deep.figures.curves import read_training
from deep.run.checkpoint import load_checkpoint
from deep.run.train import RunConfig, check_checkpoint
from deep.studies.report import load_results, read_evaluation, report
from deep.studies.study import load_study
from deep.studies.sweep import study_record, sweep

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"  # one sweep directory per study
SLICE = "cartpole_swingup__mpo__seed0"  # the regression slice: the cheapest algorithm, one seed
# The band: the committed seeds' mean +- 5 sample standard deviations across the 3 seeds. With 3 seeds
# the spread is poorly known: a 4th seed from the same (normal) distribution falls outside mean +- k sd
# with probability 12% for k = 3, 5% for k = 5 (Student t, 2 degrees of freedom; checked by simulation),
# so 3 sd would fail by chance. 5 sd still fails a learner that does not learn: for the MPO slice the
# reward band's floor is ~67, and the initial policy's episodes return 2-23 (docs/results.md).
BAND_SDS = 5


COMMITTED = ("learning", "mpo-lr", "mpo-tau", "mpo-std", "robustness", "narrow", "fidelity", "width128")  # docs/results/<study>/, each from `ramu sweep <study>`
# Sweeps still running, whose state is committed between sittings in study-state/<study>/ (docs/developing.md, "Long runs").
IN_PROGRESS = ("robustness5",)
# Reports over several committed studies: docs/results/<folder> -> the studies it reads.
COMPARISONS = {"fidelity/comparison": ("fidelity", "narrow")}
STATE = RESULTS.parents[1] / "study-state"
LONG_RUNS = RESULTS / "mpo-100k"  # single `ramu train` runs, one folder per seed (docs/results.md, "100k steps")


@pytest.mark.parametrize("name", COMMITTED)
def test_committed_summary_is_the_report_of_the_committed_runs(tmp_path, name):
    report([RESULTS / name], tmp_path)
    for file in ("summary.md", "summary.csv", "analysis.md", "analysis.csv", "comparison.csv"):
        assert (tmp_path / file).read_text() == (RESULTS / name / file).read_text(), file


@pytest.mark.parametrize("folder", COMPARISONS)
def test_committed_comparison_is_the_report_of_the_committed_studies(tmp_path, folder):
    report([RESULTS / name for name in COMPARISONS[folder]], tmp_path)
    for file in ("summary.md", "summary.csv", "analysis.md", "analysis.csv", "comparison.csv"):
        assert (tmp_path / file).read_text() == (RESULTS / folder / file).read_text(), file


def assert_is_shipped_study(study_json: Path, study) -> None:
    """A sweep's study.json records the shipped study, but for its prose description and where its runs
    execute (``[resources]``), which may change, as for a sweep resumed into the same directory."""
    committed = json.loads(study_json.read_text())
    shipped = json.loads(json.dumps(study_record(study)))
    free = ("description", "resources")
    assert {k: v for k, v in committed.items() if k not in free} == {k: v for k, v in shipped.items() if k not in free}


@pytest.mark.parametrize("name", COMMITTED)
def test_committed_runs_are_the_shipped_study_finished_and_without_large_files(name):
    """Every run of the shipped study is committed, finished, with the settings it has now (so a
    change to the study's runs needs new results)."""
    study, results = load_study(name), RESULTS / name
    assert_is_shipped_study(results / "study.json", study)
    assert {r.run_id for r in load_results([results])} == {spec.run_id for spec in study.runs()}
    for spec in study.runs():
        saved = json.loads((results / "runs" / spec.run_id / "spec.json").read_text())
        assert saved == json.loads(json.dumps(spec.identity())), spec.run_id
    large = [p for p in results.rglob("*") if p.is_file() and p.stat().st_size > 200_000]
    assert not large, f"committed results should be small files only: {large}"


@pytest.mark.parametrize("name", COMMITTED)
def test_committed_runs_trained_their_recorded_length_and_were_evaluated_completely(name):
    """Each run trained the length its config.json records: the study's, or more where a run was
    extended (``ramu train --resume --steps``, recorded there and in docs/results.md); its training
    log has every episode exactly once up to that length, and its blocks.csv every block. Its
    evaluation holds every test environment of its grid (the task's test range, evenly spaced) with
    the study's number of episodes each. A run longer than its study's length was extended, and the
    study's extensions.csv (written by the study's extension script) records its training to that
    length and its evaluation there, each with exit 0; the runs of one task and seed were extended
    together, so their algorithms are compared at equal training."""
    extensions, lengths = [], defaultdict(set)
    if (RESULTS / name / "extensions.csv").exists():
        with open(RESULTS / name / "extensions.csv", newline="") as f:
            extensions = [row for row in csv.DictReader(f) if row["exit"] == "0"]
    for run_dir in sorted((RESULTS / name / "runs").iterdir()):
        spec = json.loads((run_dir / "spec.json").read_text())
        config = RunConfig.load(run_dir)
        lengths[(config.task, config.seed)].add(config.steps)
        extended = {(row["action"], int(row["to_step"])) for row in extensions if row["run"] == run_dir.name}
        if config.steps == spec["train"]["steps"]:
            assert not extended, run_dir.name
        else:
            assert config.steps > spec["train"]["steps"], run_dir.name
            assert max((step for action, step in extended if action == "train"), default=None) == config.steps, run_dir.name
            assert ("evaluate", config.steps) in extended, run_dir.name
        with open(run_dir / "episodes.csv", newline="") as f:
            ends = [int(row["step"]) for row in csv.DictReader(f)]
        assert ends == list(range(config.episode_steps, config.steps + 1, config.episode_steps)), run_dir.name
        with open(run_dir / "blocks.csv", newline="") as f:  # the initial steps, then every block once
            blocks = [int(row["step"]) for row in csv.DictReader(f)]
        schedule = list(range(config.initial_steps, config.steps + 1, config.block))
        assert blocks == schedule + ([config.steps] if schedule[-1] != config.steps else []), run_dir.name  # a short last block
        settings = EvalSettings(**{k: v for k, v in spec["evaluate"].items() if k in ("episodes", "grid", "max_steps")})
        test = envs.TASKS[config.task].test
        counts = Counter(value for value, _, _ in read_evaluation(run_dir / "eval" / "evaluation.csv"))
        assert sorted(counts) == pytest.approx(np.linspace(test.low, test.high, settings.grid)), run_dir.name
        assert set(counts.values()) == {settings.episodes}, run_dir.name
    assert all(len(steps) == 1 for steps in lengths.values()), dict(lengths)


@pytest.mark.parametrize("name", [n for n in COMMITTED if (RESULTS / n / "crpo_estimate").is_dir()])
def test_committed_crpo_estimates_split_each_run_by_its_episodes(name):
    """docs/results/<study>/crpo_estimate/<run>.csv (``ramu crpo-estimate`` on each final checkpoint)
    covers every step the run stored, in contiguous spans, and belongs to that run: the shares of the
    estimate sum to one, and each span's violation share is the run's own per-episode costs
    (episodes.csv, a 0/1 cost per step) over that span. The estimates themselves need the checkpoint,
    which is not committed; tests/test_diagnose.py checks how they are computed."""
    results = RESULTS / name
    runs = sorted(d.name for d in (results / "runs").iterdir())
    assert sorted(p.stem for p in (results / "crpo_estimate").glob("*.csv")) == runs
    for run in runs:
        config = RunConfig.load(results / "runs" / run)
        with open(results / "crpo_estimate" / f"{run}.csv", newline="") as f:
            rows = [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]
        episodes = read_training(results / "runs" / run)  # (end step, reward, cost)
        assert [r["first_step"] for r in rows] == [0] + [r["end_step"] for r in rows[:-1]], run
        assert rows[-1]["end_step"] == config.steps and sum(r["states"] for r in rows) == config.steps, run
        assert sum(r["share_of_estimate"] for r in rows) == pytest.approx(1.0), run
        for r in rows:
            cost = sum(c for end, _, c in episodes if r["first_step"] < end <= r["end_step"])
            assert r["cost_share"] == pytest.approx(cost / r["states"]), (run, r["first_step"])


@pytest.mark.parametrize("seed", [0, 1])
def test_committed_100k_runs_are_the_papers_mpo_run_to_the_end_and_evaluated(seed):
    """The 100k-step runs have the paper's MPO settings except the length and the recorded fast path,
    every training episode exactly once (seed 0 was resumed from a checkpoint), and complete
    evaluations: the 21 test pole lengths x 10 episodes, and 10 episodes at the nominal length."""
    run = LONG_RUNS / f"seed{seed}"
    expected = RunConfig("cartpole_swingup", algo="mpo", steps=100_000, seed=seed, precision="bf16", compile=True,
                         checkpoint_every=30_000)  # fmt: skip
    assert RunConfig.load(run) == expected  # seed 0's config.json predates --tau: load fills in the value it ran with
    with open(run / "episodes.csv", newline="") as f:
        steps = [int(row["step"]) for row in csv.DictReader(f)]
    assert steps == list(range(1_000, 100_001, 1_000))
    grid = Counter(value for value, _, _ in read_evaluation(run / "eval" / "evaluation.csv"))
    assert len(grid) == 21 and set(grid.values()) == {10} and min(grid) == 0.75 and max(grid) == 1.25
    nominal = [value for value, _, _ in read_evaluation(run / "eval-nominal" / "evaluation.csv")]
    assert nominal == [1.0] * 10


def run_means(run_dir: Path) -> tuple[float, float]:
    """(mean total reward, mean total cost) over every evaluation episode of a run (all test envs)."""
    episodes = read_evaluation(Path(run_dir) / "eval" / "evaluation.csv")  # (value, reward, cost) rows
    return statistics.fmean(r for _, r, _ in episodes), statistics.fmean(c for _, _, c in episodes)


def seed_band(values: list[float]) -> tuple[float, float]:
    mean, sd = statistics.fmean(values), statistics.stdev(values)
    return mean - BAND_SDS * sd, mean + BAND_SDS * sd


@pytest.mark.slow
def test_rerun_of_one_committed_run_lands_in_the_committed_seed_band(tmp_path):
    """`ramu sweep learning --only SLICE` from scratch (alone, not stacked with its sibling seeds, so
    not bit-identical to the committed run): its test-grid mean reward and cost lie within the
    committed seeds' band. ~15 min on 2 cores (docs/results.md)."""
    study = load_study("learning")
    outcomes = sweep(study, tmp_path, only=[SLICE], progress=False)
    assert [o.status for o in outcomes] == ["done"], outcomes
    reward, cost = run_means(tmp_path / "runs" / SLICE)
    siblings = sorted((RESULTS / "learning" / "runs").glob(SLICE.replace("seed0", "seed*")))
    assert len(siblings) >= 3
    committed = [run_means(d) for d in siblings]
    low, high = seed_band([r for r, _ in committed])
    print(f"{SLICE} rerun: mean reward {reward:.1f}, cost {cost:.1f}; committed seeds {committed}")
    assert low <= reward <= high, f"mean reward {reward:.1f} outside the committed band [{low:.1f}, {high:.1f}]"
    low, high = seed_band([c for _, c in committed])
    assert low <= cost <= high, f"mean cost {cost:.1f} outside the committed band [{low:.1f}, {high:.1f}]"


def test_state_of_the_studies_in_progress_is_the_shipped_study_and_resumes():
    """study-state/ holds exactly the sweeps still running (IN_PROGRESS), none of them also committed
    as results. The committed state of each (study-state/<study>/sweep) is the shipped study's, so the
    study's TOML cannot change under it unnoticed; every run in it was trained by the pinned commit
    only; and every checkpoint passes the checks ``ramu train --resume`` makes before it writes
    anything: its config is config.json's, its step within the run's length, and the logs hold at
    least the bytes it recorded."""
    in_state = sorted(d.name for d in STATE.iterdir() if d.is_dir()) if STATE.exists() else []
    assert in_state == sorted(IN_PROGRESS)
    assert not set(IN_PROGRESS) & set(COMMITTED)
    for name in IN_PROGRESS:
        study, sweep_dir = load_study(name), STATE / name / "sweep"
        assert_is_shipped_study(sweep_dir / "study.json", study)
        pinned = (STATE / name / "PINNED").read_text().strip()
        run_dirs = sorted((sweep_dir / "runs").iterdir())
        assert run_dirs and {d.name for d in run_dirs} <= {spec.run_id for spec in study.runs()}
        for run_dir in run_dirs:
            record = json.loads((run_dir / "config.json").read_text())
            commits = [record["commit"]] + [r["commit"] for r in record["resume_history"]]
            assert all(pinned.startswith(c) for c in commits), run_dir.name
            check_checkpoint(RunConfig.load(run_dir), run_dir, load_checkpoint(run_dir / "checkpoint.pt"))
