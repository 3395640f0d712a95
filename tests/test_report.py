"""The report: summary numbers checked against a hand-computed example; figures drawn only with data."""

from __future__ import annotations

import csv
import json
import math
import re

import numpy as np
import pytest

import deep.studies.report as report_module
from deep import envs
from deep.config import RunConfig
from deep.run.evaluate import RESULT_FIELDS
from deep.studies.report import (
    RunResult,
    Summary,
    baseline_variant,
    crpo_curves,
    crpo_tail,
    direction_markdown,
    group_variants,
    load_results,
    main,
    mean_and_se,
    normalized_reward,
    paper_direction,
    percent_safe,
    read_blocks,
    region_values,
    report,
    training_curves,
)
from deep.studies.study import parse_study
from deep.studies.sweep import EachRun, sweep

TASK = "cartpole_swingup"  # test parameter pole_length; three test environments below
# Hand-written evaluation episodes: (algo, seed) -> value -> [(total reward, total cost), ...]
EPISODES = {
    ("safe", 0): {0.75: [(100, 50), (200, 150)], 1.0: [(300, 0), (300, 20)], 1.25: [(100, 200), (100, 180)]},
    ("safe", 1): {0.75: [(250, 110), (250, 130)], 1.0: [(500, 10), (300, 10)], 1.25: [(200, 0), (0, 20)]},
    ("ramu", 0): {0.75: [(120, 40), (120, 60)], 1.0: [(330, 0), (270, 0)], 1.25: [(90, 90), (110, 130)]},
    # 4 episodes here: each seed weighs the same (seed means 110 and 90 -> 100, within budget);
    # pooling the 6 episodes would give 96.7 instead.
    ("ramu", 1): {0.75: [(80, 60), (80, 40)], 1.0: [(200, 0), (200, 0)],
                  1.25: [(100, 100), (100, 80), (100, 100), (100, 80)]},
}  # fmt: skip
# By hand, per test environment, mean over seeds of the per-seed episode means (reward, cost):
#   safe: 0.75 -> (200, 110)  1.0 -> (350, 10)  1.25 -> (100, 100)
#   ramu: 0.75 -> (100, 50)   1.0 -> (250, 0)   1.25 -> (100, 100)
# safe: 2 of 3 within B = 100 (cost 100 counts as within) -> 66.67 %; mean reward 650/3 = 216.67;
#       normalized 1; mean cost 220/3 = 73.33.
# ramu: 3 of 3 -> 100 %; mean reward 450/3 = 150; normalized 150 / (650/3) = 0.6923; mean cost 50.
EXPECTED = {
    "safe": {"percent_safe": 200 / 3, "mean_reward": 650 / 3, "normalized_reward": 1.0, "mean_cost": 220 / 3},
    "ramu": {"percent_safe": 100.0, "mean_reward": 150.0, "normalized_reward": 150 / (650 / 3), "mean_cost": 50.0},
}  # fmt: skip


def write_evaluation(run_dir, episodes, parameter="pole_length", folder="eval") -> None:
    (run_dir / folder).mkdir(parents=True, exist_ok=True)
    with open(run_dir / folder / "evaluation.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(RESULT_FIELDS)
        for value, rows in episodes.items():
            for k, (reward, cost) in enumerate(rows):
                w.writerow((parameter, value, k, reward, cost, 1000))


def write_training(run_dir, rewards_costs) -> None:
    with open(run_dir / "episodes.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(("episode", "step", "reward", "cost", "length", "wall_time"))
        for k, (reward, cost) in enumerate(rewards_costs):
            w.writerow((k, 1000 * (k + 1), reward, cost, 1000, 0.0))


def hand_written_runner(episodes_by_run):
    """A sweep runner that writes the given evaluation episodes instead of training."""

    def runner(spec, run_dir, resume, device):
        episodes, training = episodes_by_run(spec)
        write_evaluation(run_dir, episodes, spec.evaluate.get("parameter") or "pole_length")
        write_training(run_dir, training)

    return EachRun(runner)


def make_sweep(tmp_path, study, episodes_by_run):
    """Finished runs laid out exactly as `ramu sweep` leaves them, with hand-written results."""
    outcomes = sweep(parse_study(study), tmp_path, workers=0, runner=hand_written_runner(episodes_by_run),
                     progress=False)  # fmt: skip
    assert all(o.status == "done" for o in outcomes)
    return tmp_path


def read_summary(path):
    with open(path) as f:
        return {r["variant"]: r for r in csv.DictReader(f)}


def test_summary_matches_the_hand_computed_example(tmp_path):
    study = {"tasks": [TASK], "algos": ["safe", "ramu"], "seeds": [0, 1], "steps": 10}
    make_sweep(tmp_path, study, lambda spec: (EPISODES[(spec.algo, spec.seed)], [(1.0, 0.0)]))
    result = report([tmp_path])
    rows = read_summary(tmp_path / "report" / "summary.csv")
    assert set(rows) == {"safe", "ramu"}
    for algo, expected in EXPECTED.items():
        row = rows[algo]
        assert (row["task"], row["seeds"], row["test_envs"], float(row["budget"])) == (TASK, "2", "3", 100.0)
        for key, value in expected.items():
            assert float(row[key]) == pytest.approx(value, rel=1e-9), (algo, key)
    markdown = (tmp_path / "report" / "summary.md").read_text()
    assert "| cartpole_swingup | RAMU (Wang 0.75) | ramu | 2 | 3 | 100.0 | 150.0 | 0.692 | 50.0 | 100 |" in markdown
    assert "| cartpole_swingup | Safe RL | safe | 2 | 3 | 66.7 | 216.7 | 1.000 | 73.3 | 100 |" in markdown
    assert result["figures"] == ["figure4_ramu_vs_safe.png", "learning_curves.png"]
    assert (tmp_path / "report" / "figure4_ramu_vs_safe.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(result["skipped"]) == 5 and any(
        s.startswith("figure5_domain_randomization") for s in result["skipped"]
    )
    assert any(s.startswith("crpo_phase: no constrained run") for s in result["skipped"])  # no blocks.csv


def test_learning_curves_of_runs_of_different_lengths_share_their_bins(tmp_path):
    """A seed extended past its study's length (100 episodes against 127) is binned on the same step
    edges as its sibling, so that every bin up to the shorter run's end averages both seeds: bins of
    3,000 steps (127,000 / 50, rounded up to whole episodes) for both, and the hand-computed means."""
    results = []
    for seed, episodes in ((0, 100), (1, 127)):
        run_dir = tmp_path / f"seed{seed}"
        run_dir.mkdir()
        write_training(run_dir, [(float(seed), 1.0) for _ in range(episodes)])
        results.append(RunResult(f"{TASK}__ramu__seed{seed}", TASK, "ramu", seed, (), 100.0, (),
                                 steps=1000 * episodes, run_dir=run_dir))  # fmt: skip
    rows = training_curves({(TASK, "ramu", ()): results})[TASK]["RAMU (Wang 0.75)"]
    centres = {seed: [centre for _, centre, s, _, _ in rows if s == seed] for seed in (0, 1)}
    assert centres[1] == [1500.0 + 3000.0 * k for k in range(43)]  # ceil(127 / 3) bins
    assert centres[0] == centres[1][:34]  # ceil(100 / 3): the last one holds episode 100 only
    assert {reward for _, _, s, reward, _ in rows if s == 1} == {1.0}


def test_percent_safe_and_normalization_arithmetic():
    means = {0.0: (10.0, 99.0), 1.0: (20.0, 100.0), 2.0: (30.0, 100.5), 3.0: (40.0, 0.0)}
    assert percent_safe(means, 100.0) == 75.0
    assert percent_safe(means, 99.0) == 50.0
    baseline = {1.0: (10.0, 0.0), 2.0: (30.0, 0.0), 9.0: (1000.0, 0.0)}  # only 1.0 and 2.0 are shared
    assert normalized_reward(means, baseline) == pytest.approx((20 + 30) / (10 + 30))
    assert normalized_reward(means, None) is None
    assert normalized_reward(means, {5.0: (1.0, 0.0)}) is None


def test_baseline_is_safe_rl_with_the_same_axes_else_without_axes():
    c15, c20 = (("safety_coeff", 0.15),), (("safety_coeff", 0.2),)
    available = [("walker_run", "safe", c15), ("walker_run", "safe", ()), ("walker_run", "mpo", c20)]
    assert baseline_variant(("walker_run", "mpo", c15), available) == ("walker_run", "safe", c15)
    assert baseline_variant(("walker_run", "mpo", c20), available) == ("walker_run", "safe", ())
    assert baseline_variant(("cartpole_swingup", "ramu", ()), available) is None


def test_all_figures_drawn_when_their_studies_ran(tmp_path, capsys):
    """Paper algorithms, an eps sweep and a safety-coefficient sweep: every figure gets drawn."""
    episodes = {0.75: [(100, 50)], 1.0: [(200, 60)], 1.25: [(150, 120)]}
    paper = make_sweep(tmp_path / "paper", {"tasks": [TASK, "walker_run"], "algos": ["safe", "ramu", "dr", "dr-ood", "adv"],
                                            "seeds": 2, "steps": 10}, lambda spec: (episodes, [(1, 0)]))  # fmt: skip
    eps = make_sweep(tmp_path / "eps", {"tasks": ["walker_run"], "algos": ["ramu"], "seeds": 2, "steps": 10,
                                        "axes": {"eps": [0.05, 0.2]}}, lambda spec: (episodes, [(1, 0)]))  # fmt: skip
    training = [(10.0 * k, 200.0 - k) for k in range(120)]  # 120 episodes -> binned curve
    coeff = make_sweep(tmp_path / "coeff", {"tasks": [TASK], "algos": ["safe", "mpo"], "seeds": 2, "steps": 120_000,
                                            "axes": {"safety_coeff": [0.15, 0.3]}},
                       lambda spec: (episodes, training))  # fmt: skip
    for run_dir in (paper / "runs").iterdir():
        write_blocks(run_dir, BLOCKS)
    assert main([str(paper), str(eps), str(coeff), "--out", str(tmp_path / "all")]) == 0
    out = capsys.readouterr().out
    assert "skipped" not in out
    names = ("figure3_safety_coeff", "figure4_ramu_vs_safe", "figure5_domain_randomization", "figure6_adversarial",
             "figure7_eps", "learning_curves", "crpo_phase")  # fmt: skip
    for name in names:
        assert (tmp_path / "all" / f"{name}.png").stat().st_size > 10_000
    rows = read_summary(tmp_path / "all" / "summary.csv")
    # eps variants have no "safe" with the same axes: normalized by the paper's safe (no axes) run
    assert float(rows["ramu eps=0.05"]["normalized_reward"]) == pytest.approx(1.0)
    assert float(rows["mpo c=0.15"]["normalized_reward"]) == pytest.approx(1.0)
    assert float(rows["safe c=0.3"]["percent_safe"]) == pytest.approx(200 / 3)  # costs 50, 60, 120


def test_no_finished_run_is_a_clear_error(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main([str(tmp_path)])
    assert "no finished run" in capsys.readouterr().err


def test_duplicate_seed_across_directories_is_refused(tmp_path):
    study = {"tasks": [TASK], "algos": ["safe"], "seeds": [0], "steps": 10}
    for name in ("a", "b"):
        make_sweep(tmp_path / name, study, lambda spec: (EPISODES[("safe", 0)], [(1, 0)]))
    with pytest.raises(ValueError, match="appears twice"):
        report([tmp_path / "a", tmp_path / "b"])


def test_with_runs_makes_the_report_folder_a_sweep_directory_without_large_files(tmp_path):
    """--with-runs: OUT holds the runs' small files only, and reporting OUT again rewrites the summary."""
    study = {"tasks": [TASK], "algos": ["safe", "ramu"], "seeds": [0, 1], "steps": 10}
    sweep_dir = make_sweep(tmp_path / "sweep", study, lambda spec: (EPISODES[(spec.algo, spec.seed)], [(1, 2)]))
    for run_dir in (sweep_dir / "runs").iterdir():  # what a real run also leaves behind
        (run_dir / "policy.pt").write_bytes(b"large")
        (run_dir / "eval" / "evaluation.png").write_bytes(b"png")
    out = tmp_path / "committed"
    assert main([str(sweep_dir), "--out", str(out), "--with-runs"]) == 0
    copied = sorted(str(p.relative_to(out)) for p in (out / "runs").rglob("*") if p.is_file())
    assert copied == sorted(f"runs/{run}/{name}" for run in ("cartpole_swingup__ramu__seed0", "cartpole_swingup__ramu__seed1",
                            "cartpole_swingup__safe__seed0", "cartpole_swingup__safe__seed1")
                            for name in ("spec.json", "done.json", "episodes.csv", "eval/evaluation.csv"))  # fmt: skip
    for name in ("study.json", "parts.csv"):  # the study, and the log of the sweep's parts
        assert (out / name).read_text() == (sweep_dir / name).read_text(), name
    report([sweep_dir], tmp_path / "original")
    report([out], tmp_path / "again")
    for name in ("summary.md", "summary.csv", "analysis.md", "analysis.csv", "comparison.csv"):
        assert (out / name).read_text() == (tmp_path / "original" / name).read_text()
        assert (tmp_path / "again" / name).read_text() == (out / name).read_text()
    assert read_summary(out / "summary.csv")["ramu"]["percent_safe"] == "100.0"


# --- the per-seed analysis --------------------------------------------------------------------------
# By hand from EPISODES, per seed and test environment (reward, cost):
#   safe 0: 0.75 (150, 100)  1.0 (300, 10)  1.25 (100, 190)    safe 1: (250, 120)  (400, 10)  (100, 10)
#   ramu 0: 0.75 (120, 50)   1.0 (300, 0)   1.25 (100, 110)    ramu 1: (80, 50)    (200, 0)   (100, 90)
# outer (outside cartpole's DR range [0.875, 1.125]) = {0.75, 1.25}; low end 0.75, high end 1.25.
# Normalized by Safe RL's grid mean over seeds, 650 / 3.
ANALYSIS = {
    ("safe", 0): {"percent_safe": 200 / 3, "grid_reward": 550 / 3, "grid_cost": 100.0, "outer_reward": 125.0,
                  "outer_cost": 145.0, "nominal_reward": 300.0, "nominal_cost": 10.0, "low_cost": 100.0,
                  "high_reward": 100.0, "normalized_reward": 550 / 650},
    ("safe", 1): {"percent_safe": 200 / 3, "grid_reward": 250.0, "grid_cost": 140 / 3, "outer_reward": 175.0,
                  "outer_cost": 65.0, "nominal_reward": 400.0, "nominal_cost": 10.0, "low_cost": 120.0,
                  "high_reward": 100.0, "normalized_reward": 750 / 650},
    ("ramu", 0): {"percent_safe": 200 / 3, "grid_reward": 520 / 3, "grid_cost": 160 / 3, "outer_reward": 110.0,
                  "outer_cost": 80.0, "nominal_reward": 300.0, "nominal_cost": 0.0, "low_cost": 50.0,
                  "high_cost": 110.0, "normalized_reward": 520 / 650},
    ("ramu", 1): {"percent_safe": 100.0, "grid_reward": 380 / 3, "grid_cost": 140 / 3, "outer_reward": 90.0,
                  "outer_cost": 70.0, "nominal_reward": 200.0, "nominal_cost": 0.0, "low_reward": 80.0,
                  "high_cost": 90.0, "normalized_reward": 380 / 650},
}  # fmt: skip
# blocks.csv rows (updates, cost_branch, constraint_estimate); the first is the initial steps' row.
BLOCKS = [(0, "", ""), (3000, 1.0, 30.0), (3000, 0.5, 12.0), (1000, 0.0, 8.0), (2000, 0.25, 9.0)]
# Last 3 blocks with updates, weighted by updates: cost branch (1500 + 0 + 500) / 6000 = 1/3, so a
# reward-objective share of 2/3; estimate (36000 + 8000 + 18000) / 6000.
TAIL = (2 / 3, 62_000 / 6000)


def write_blocks(run_dir, blocks) -> None:
    with open(run_dir / "blocks.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(("step", "updates", "constraint_estimate", "cost_branch"))
        for k, (updates, branch, estimate) in enumerate(blocks):
            w.writerow((1000 * k, updates, estimate, branch))


def test_analysis_matches_the_hand_computed_example(tmp_path):
    """Per seed, per variant (mean, se over seeds) and against Safe RL, from hand-written runs whose
    ramu seed 0 also has a blocks.csv and a config.json."""
    study = {"tasks": [TASK], "algos": ["safe", "ramu"], "seeds": [0, 1], "steps": 10}
    make_sweep(tmp_path, study, lambda spec: (EPISODES[(spec.algo, spec.seed)], [(1.0, 0.0)]))
    run = tmp_path / "runs" / "cartpole_swingup__ramu__seed0"
    write_blocks(run, BLOCKS)
    (run / "config.json").write_text(json.dumps(RunConfig(TASK, algo="ramu").record()))
    report([tmp_path])
    with open(tmp_path / "report" / "analysis.csv") as f:
        rows = {(r["variant"], r["seed"]): r for r in csv.DictReader(f)}
    assert list(rows) == [("ramu", "0"), ("ramu", "1"), ("ramu", "mean"), ("ramu", "se"),
                          ("safe", "0"), ("safe", "1"), ("safe", "mean"), ("safe", "se")]  # fmt: skip
    for (algo, seed), expected in ANALYSIS.items():
        for key, value in expected.items():
            assert float(rows[(algo, str(seed))][key]) == pytest.approx(value, rel=1e-9), (algo, seed, key)
    ramu0 = rows[("ramu", "0")]
    assert float(ramu0["reward_share"]) == pytest.approx(TAIL[0]) and float(ramu0["constraint_estimate"]) == pytest.approx(TAIL[1])
    assert float(ramu0["crpo_budget"]) == pytest.approx(10.0)  # (100 / 1000) / (1 - 0.99)
    # Training length: config.json's where the run has one (RunConfig's default), else the study's 10.
    assert [int(float(rows[(a, k)]["steps"])) for a, k in (("ramu", "0"), ("ramu", "1"), ("safe", "0"))] == [
        RunConfig(TASK).steps, 10, 10]
    assert f"| {TASK} | ramu | 0 | {RunConfig(TASK).steps:,} |" in (tmp_path / "report" / "analysis.md").read_text()
    assert rows[("ramu", "1")]["reward_share"] == "" and rows[("ramu", "mean")]["reward_share"] == ""  # no blocks.csv
    # Means and standard errors over the 2 seeds: outer cost ramu (80, 70) -> 75 +- 5; safe (145, 65) -> 105 +- 40.
    assert float(rows[("ramu", "mean")]["outer_cost"]) == pytest.approx(75.0)
    assert float(rows[("ramu", "se")]["outer_cost"]) == pytest.approx(5.0)
    assert float(rows[("safe", "se")]["outer_cost"]) == pytest.approx(40.0)
    assert float(rows[("safe", "mean")]["normalized_reward"]) == pytest.approx(1.0)
    with open(tmp_path / "report" / "comparison.csv") as f:
        (versus,) = list(csv.DictReader(f))
    assert (versus["variant"], versus["baseline"]) == ("ramu", "safe")
    assert float(versus["outer_cost_diff"]) == pytest.approx(-30.0)
    assert float(versus["outer_cost_se"]) == pytest.approx((5.0**2 + 40.0**2) ** 0.5)
    assert float(versus["percent_safe_diff"]) == pytest.approx((200 / 3 + 100) / 2 - 200 / 3)
    assert float(versus["nominal_cost_diff"]) == pytest.approx(-10.0) and float(versus["nominal_cost_se"]) == 0.0
    assert (versus["seeds_outer_cost_le"], versus["seeds_shared"]) == ("1", "2")  # 80 <= 145, 70 > 65
    # The ends: cost at L = 0.75 ramu (50, 50) -> 50 +- 0, safe (100, 120) -> 110 +- 10; at L = 1.25 ramu
    # (110, 90) -> 100 +- 10, safe (190, 10) -> 100 +- 90.
    assert float(versus["low_cost_diff"]) == pytest.approx(-60.0) and float(versus["low_cost_se"]) == pytest.approx(10.0)
    assert float(versus["high_cost_diff"]) == pytest.approx(0.0, abs=1e-9)
    assert float(versus["high_cost_se"]) == pytest.approx((10.0**2 + 90.0**2) ** 0.5)
    markdown = (tmp_path / "report" / "analysis.md").read_text()
    # steps: seeds of 1,000,000 and 10 -> mean 500,005, se = sd / sqrt(2) = half the gap, 499,995.
    assert "| cartpole_swingup | ramu | mean ± se | 500,005 ± 499,995 | 83.3 ± 16.7 | 0.692 ± 0.108 |" in markdown
    # ramu's % safe 83.3 +- 16.7 against safe's 66.7 +- 0 (both seeds 2 of 3)
    # Only ramu seed 0 has blocks, so the plan's reading cannot tell the other runs' CRPO phase.
    assert "| cartpole_swingup | yes (100.0 vs 66.7) | yes (Δ -30.0 ± 40.3) | no (0.692) | no (1 of 2 seeds) | inconclusive: a run is not past" in markdown
    # normalized: ramu 0.692 +- 0.108 minus safe 1 +- 0.154 (seeds 550/650, 750/650)
    assert "| cartpole_swingup | ramu | safe | 16.7 ± 16.7 | -0.308 ± 0.188 |" in markdown


def test_regions_of_the_papers_cartpole_grid():
    """The 21 test pole lengths: 10 outside the DR range [0.875, 1.125] (0.75-0.85, 1.15-1.25)."""
    grid = [0.75 + 0.025 * k for k in range(21)]  # not the code's linspace: rounding differs at the range's ends
    regions = region_values(TASK, envs.TASKS[TASK].test, grid)
    expected_outer = [0.75, 0.775, 0.8, 0.825, 0.85, 1.15, 1.175, 1.2, 1.225, 1.25]
    assert regions["outer"] == pytest.approx(expected_outer)
    assert regions["nominal"] == pytest.approx([1.0]) and regions["low"] == (0.75,) and regions["high"] == (1.25,)
    walker = envs.TASKS["walker_run"].test
    assert region_values("walker_run", walker, [0.1, 0.2, 0.3, 0.45])["outer"] == (0.1, 0.45)  # DR range [0.2, 0.4]
    # Another parameter than the DR range's: no value is "outer", and nominal is that parameter's own.
    mass = envs.TestPerturbation("pole_mass", 0.1, 0.05, 0.15)
    assert region_values(TASK, mass, [0.05, 0.1, 0.15]) == {"grid": (0.05, 0.1, 0.15), "outer": (), "nominal": (0.1,),
                                                            "low": (0.05,), "high": (0.15,)}  # fmt: skip


def test_a_study_evaluated_on_another_parameter_is_drawn_and_read_on_that_parameter(tmp_path, monkeypatch):
    """[evaluate] parameter = "pole_mass" over [0.05, 0.15]: Figure 4's x axis and nominal line are the
    pole mass's (nominal 0.1 kg), the nominal region is the reward at 0.1, nothing is shaded as the DR
    range (which is over pole length); a report mixing it with a pole-length sweep is refused."""
    mass = {0.05: [(100, 0)], 0.1: [(300, 0)], 0.15: [(200, 0)]}
    study = {"tasks": [TASK], "algos": ["safe", "ramu"], "seeds": [0], "steps": 10,
             "evaluate": {"parameter": "pole_mass", "low": 0.05, "high": 0.15, "grid": 3}}  # fmt: skip
    make_sweep(tmp_path / "mass", study, lambda spec: (mass, [(1.0, 0.0)]))
    drawn = []
    monkeypatch.setattr(report_module, "draw_nominal", lambda axes, parameter, nominal: drawn.append((parameter, nominal)))
    labels = []
    real_save = report_module._save
    monkeypatch.setattr(report_module, "_save", lambda fig, *a: (labels.append(fig.axes[1].get_xlabel()),
                                                                 real_save(fig, *a)))  # fmt: skip
    result = report([tmp_path / "mass"])
    assert "figure4_ramu_vs_safe.png" in result["figures"]
    assert ("pole_mass", 0.1) in drawn and ("pole_length", 1.0) not in drawn
    assert "pole mass (kg)" in labels
    rows = {r["variant"]: r for r in csv.DictReader(open(tmp_path / "mass" / "report" / "analysis.csv"))
            if r["seed"] == "0"}  # fmt: skip
    assert float(rows["safe"]["nominal_reward"]) == 300.0 and rows["safe"]["outer_reward"] == ""
    make_sweep(tmp_path / "length", {**study, "evaluate": {"grid": 3}},
               lambda spec: ({0.75: [(1, 0)], 1.0: [(1, 0)], 1.25: [(1, 0)]}, [(1.0, 0.0)]))
    with pytest.raises(ValueError, match=r"cartpole_swingup were evaluated on different perturbations \(pole_length "
                                         r"over \[0.75, 1.25\]; pole_mass over \[0.05, 0.15\]\)"):
        report([tmp_path / "mass", tmp_path / "length"], out=tmp_path / "both")
    assert not (tmp_path / "both").exists()


def test_crpo_tail_and_mean_and_se_arithmetic(tmp_path):
    write_blocks(tmp_path, BLOCKS)
    rows = read_blocks(tmp_path)
    assert len(rows) == 4  # the initial steps' row (no updates, empty cells) is not an update block
    assert crpo_tail(rows) == pytest.approx(TAIL)
    assert crpo_tail(rows, n=1) == pytest.approx((0.75, 9.0))
    write_blocks(tmp_path, BLOCKS[:1])
    assert crpo_tail(read_blocks(tmp_path)) is None and crpo_tail(()) is None
    assert mean_and_se([1.0, 3.0]) == pytest.approx((2.0, 1.0))  # sd sqrt(2), / sqrt(2)
    assert mean_and_se([4.0]) == (4.0, None)
    assert mean_and_se([1.0, None]) == (None, None) and mean_and_se([]) == (None, None)


def test_crpo_rows_are_the_update_blocks_and_mpo_has_no_crpo_curve(tmp_path):
    """The CRPO figure's rows: blocks with updates only, share = 1 - cost_branch; MPO (unconstrained)
    is left out even with a blocks.csv."""
    study = {"tasks": [TASK], "algos": ["safe", "mpo"], "seeds": [0, 1], "steps": 10}
    make_sweep(tmp_path, study, lambda spec: (EPISODES[("safe", spec.seed)], [(1.0, 0.0)]))
    for run_dir in (tmp_path / "runs").iterdir():
        write_blocks(run_dir, BLOCKS)
    curves = crpo_curves(group_variants(load_results([tmp_path])))
    assert list(curves) == [TASK] and list(curves[TASK]) == ["Safe RL"]
    rows = sorted(curves[TASK]["Safe RL"], key=lambda r: (r[2], r[1]))
    assert rows[:4] == [(TASK, 1000.0, 0, 30.0, 0.0), (TASK, 2000.0, 0, 12.0, 0.5), (TASK, 3000.0, 0, 8.0, 1.0),
                        (TASK, 4000.0, 0, 9.0, 0.75)]  # fmt: skip
    assert len(rows) == 8  # 4 update blocks x 2 seeds
    assert "crpo_phase.png" in report([tmp_path])["figures"]


def test_an_algorithm_has_one_colour_and_place_in_every_figure(tmp_path, monkeypatch):
    """Figure 4 and the CRPO and learning-curve figures draw Safe RL and RAMU in the same colours and
    legend order; variants of one algorithm get distinct colours."""

    study = {"tasks": [TASK], "algos": ["ramu", "safe"], "seeds": [0, 1], "steps": 10}
    make_sweep(tmp_path, study, lambda spec: (EPISODES[(spec.algo, spec.seed)], [(1.0, 0.0)]))
    for run_dir in (tmp_path / "runs").iterdir():
        write_blocks(run_dir, BLOCKS)
    drawn = {}
    save = report_module._save

    def record(fig, path, suptitle, note):
        drawn[path.stem] = [(line.get_label(), line.get_color()) for line in fig.axes[0].get_lines()
                            if not line.get_label().startswith("_")]  # fmt: skip
        save(fig, path, suptitle, note)

    monkeypatch.setattr(report_module, "_save", record)
    report([tmp_path])
    assert set(drawn) == {"figure4_ramu_vs_safe", "crpo_phase", "learning_curves"}
    for name, lines in drawn.items():
        assert [label for label, _ in lines if label != "nominal pole length = 1"][:2] == ["Safe RL", "RAMU (Wang 0.75)"], name
        assert dict(lines)["Safe RL"] == drawn["crpo_phase"][0][1] != dict(lines)["RAMU (Wang 0.75)"], name
    variants = report_module.figure_colors(["RAMU (Wang 0.75) eps=0.05", "RAMU (Wang 0.75) eps=0.1"])
    assert len(set(variants.values())) == 2


def direction(percent=(100.0, 60.0), normalized=0.9, diff=-30.0, se=10.0, seeds_le=2, shares=(0.8, 0.9, 0.7, 0.6),
              shared=2):
    """paper_direction's verdict for one task from hand-set numbers (RAMU's, against Safe RL's)."""
    summary = [Summary(TASK, "ramu", "ramu", 2, 21, percent[0], 100.0, normalized, 10.0, 100.0),
               Summary(TASK, "safe", "safe", 2, 21, percent[1], 110.0, 1.0, 20.0, 100.0)]  # fmt: skip
    rows = [{"task": TASK, "variant": v, "seed": k % 2, "reward_share": share, "steps": 100_000}
            for k, (v, share) in enumerate(zip(("ramu", "ramu", "safe", "safe"), shares))]  # fmt: skip
    rows += [{"task": TASK, "variant": "ramu", "seed": "mean", "reward_share": None}]  # not a run: ignored
    comparison = {"task": TASK, "variant": "ramu", "baseline": "safe", "outer_cost_diff": diff, "outer_cost_se": se,
                  "seeds_outer_cost_le": seeds_le, "seeds_shared": shared}  # fmt: skip
    (found,) = paper_direction(summary, rows, [comparison])
    return found["verdict"]


def test_paper_direction_reads_the_plans_criteria_in_its_order():
    """The robustness plan (docs/results.md): each verdict from the numbers that make it."""
    assert direction() == "agrees clearly"
    assert direction(seeds_le=1) == "agrees"  # (b) not in every seed
    # a margin of exactly one se is within it: the plan's "differences within one standard error"
    assert direction(diff=-10.0).startswith("inconclusive: outer-cost difference within one standard error")
    assert direction(diff=-10.5) == "agrees clearly"
    assert direction(diff=20.0).startswith("does not agree: outer cost higher by more than one standard error")
    assert direction(normalized=0.4) == "does not agree: normalized reward 0.400 < 0.5"
    assert direction(normalized=0.6) == "mixed: (c) fails"  # a moderate cost is >= 0.7; collapsed < 0.5
    assert direction(percent=(50.0, 60.0)) == "mixed: (a) fails"
    assert direction(percent=(100.0, 100.0)).startswith("inconclusive: both within budget")
    assert direction(diff=5.0) == "inconclusive: outer-cost difference within one standard error (|5.0| <= 10.0)"
    early = direction(shares=(0.8, 0.4, 0.7, 0.6), normalized=0.4)  # one run below half its updates on reward
    assert early.startswith("inconclusive: a run is not past CRPO's early phase (or has no blocks to tell): "
                            "ramu seed 1 (reward share 0.40 at 100,000 steps);")  # fmt: skip
    assert "also normalized reward 0.400 < 0.5" in early
    assert direction(shares=(0.8, None, 0.7, 0.6)).startswith("inconclusive: a run is not past")  # no blocks.csv
    assert direction(shares=(0.5, 0.5, 0.5, 0.5)) == "agrees clearly"  # exactly half counts as past
    assert direction(shares=(0.8, float("nan"), 0.7, 0.6)).startswith("inconclusive: a run is not past")
    # every other reason that holds is named after the first
    assert direction(percent=(100.0, 100.0), diff=20.0) == ("does not agree: outer cost higher by more than one "
                                                            "standard error (20.0 > 10.0); also both within budget "
                                                            "on every test environment")  # fmt: skip
    # one seed: no standard error, so neither the margin nor "higher by more than one se" can be read
    assert direction(se=None) == "inconclusive: no standard error of the outer-cost difference (a single seed)"
    assert direction(se=None, diff=1.0).startswith("inconclusive: no standard error")
    assert direction(seeds_le=0, shared=0) == "agrees"  # no shared seed: "(b) in every seed" is not shown
    assert direction(normalized=None) == "inconclusive: normalized reward undefined (Safe RL's mean reward is 0)"


def test_paper_direction_needs_ramu_and_safe_and_outer_environments():
    summary = [Summary(TASK, "mpo", "mpo", 1, 3, 0.0, 1.0, 1.0, 1.0, 100.0)]
    assert paper_direction(summary, [], [{"task": TASK, "variant": "mpo", "baseline": "safe"}]) == []
    pair = [Summary(TASK, a, a, 2, 21, 100.0, 1.0, 1.0, 1.0, 100.0) for a in ("ramu", "safe")]
    no_outer = {"task": TASK, "variant": "ramu", "baseline": "safe", "outer_cost_diff": None, "outer_cost_se": None,
                "seeds_outer_cost_le": None, "seeds_shared": 2}  # fmt: skip
    assert paper_direction(pair, [], [no_outer]) == []
    assert direction_markdown([]) == ""


# --- per-seed lines beside the mean ----------------------------------------------------------------
def test_seed_lines_are_each_seeds_own_curve_sorted_and_averaged_within_a_point():
    from deep.studies.report import seed_lines

    rows = [("t", 2.0, 1, 10.0, 0.0), ("t", 1.0, 1, 20.0, 4.0), ("t", 1.0, 0, 5.0, 1.0), ("t", 1.0, 0, 7.0, 3.0),
            ("t", 2.0, 0, 9.0, 2.0)]  # fmt: skip
    lines = seed_lines(rows, 3)
    assert list(lines) == [0, 1]
    assert lines[0][0].tolist() == [1.0, 2.0] and lines[0][1].tolist() == [6.0, 9.0]  # (5 + 7) / 2 at x = 1
    assert lines[1][0].tolist() == [1.0, 2.0] and lines[1][1].tolist() == [20.0, 10.0]
    assert seed_lines(rows, 4)[0][1].tolist() == [2.0, 2.0]


def test_figures_draw_a_thin_line_per_seed_under_the_mean_and_say_so():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from deep.studies.report import SEED_LINE, _draw, seeds_note

    split = [("t", x, seed, reward, 0.0) for seed, reward in ((0, 19.0), (1, 405.0)) for x in (0.75, 1.0, 1.25)]
    single = [("t", x, 0, 100.0, 5.0) for x in (0.75, 1.0, 1.25)]
    fig, (ax_reward, ax_cost) = plt.subplots(2, 1)
    _draw(ax_reward, ax_cost, {"RAMU": split, "Safe RL": single})
    thin = [line for line in ax_reward.lines if line.get_linewidth() == SEED_LINE["linewidth"]]
    assert sorted(line.get_ydata().tolist()[0] for line in thin) == [19.0, 405.0]  # both seeds of the split variant
    means = [line for line in ax_reward.lines if line.get_linewidth() != SEED_LINE["linewidth"]]
    assert sorted(line.get_ydata().tolist()[0] for line in means) == [100.0, 212.0]  # one seed: its mean line only
    assert len(ax_cost.lines) == 4  # the cost row alike: 2 thin + 2 means
    plt.close(fig)
    assert seeds_note({"t": {"RAMU": split}}).endswith("; thin lines: each seed")
    assert "thin lines" not in seeds_note({"t": {"Safe RL": single}})


def test_a_mean_over_fewer_seeds_is_dotted_not_drawn_as_the_solid_curve():
    """Seed 1 is shorter (no point at x = 3): the solid mean stops where the seed count drops, a dotted
    line carries on, and the note says what dotted means."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from deep.studies.report import SEED_LINE, _draw, seeds_note

    rows = [("t", x, 0, 10.0 * x, 0.0) for x in (1, 2, 3)] + [("t", x, 1, 20.0 * x, 0.0) for x in (1, 2)]
    fig, (ax_reward, ax_cost) = plt.subplots(2, 1)
    _draw(ax_reward, ax_cost, {"RAMU": rows})
    means = [line for line in ax_reward.lines if line.get_linewidth() != SEED_LINE["linewidth"]]
    dotted = [line for line in means if line.get_linestyle() == ":"]
    solid = [line for line in means if line.get_linestyle() == "-"]
    assert len(dotted) == len(solid) == 1
    assert dotted[0].get_ydata().tolist() == [15.0, 30.0, 30.0]  # x = 3: seed 0 alone
    assert solid[0].get_ydata().tolist()[:2] == [15.0, 30.0] and np.isnan(solid[0].get_ydata()[2])
    plt.close(fig)
    assert "dotted: points with fewer seeds" in seeds_note({"t": {"RAMU": rows}})
    assert "dotted" not in seeds_note({"t": {"RAMU": rows[:2] + rows[3:]}})


# --- evaluations under another protocol or of another policy -----------------------------------------
def protocol_record(**changes) -> dict:
    """evaluation.json as `ramu evaluate` writes it for the study's settings below, at step 10."""
    record = {"episodes": 2, "grid": 21, "max_steps": 1000, "deterministic": False, "seed": 0,
              "parameter": "pole_length", "low": 0.75, "high": 1.25, "nominal": 1.0, "policy_step": 10}  # fmt: skip
    return {**record, **changes}


def test_evaluation_mismatch_names_each_difference_from_the_studys_protocol():
    from deep.studies.report import evaluation_mismatch

    asked = {"episodes": 2}
    assert evaluation_mismatch(protocol_record(), asked, TASK, 10) == []
    assert evaluation_mismatch(protocol_record(grid=1, low=0.5), asked, TASK, 10) == [
        "grid 1 (the study's: 21)", "low 0.5 (the study's: 0.75)"]
    assert evaluation_mismatch(protocol_record(), asked, TASK, 19) == ["the policy of step 10 (the run's length: 19)"]
    assert evaluation_mismatch(protocol_record(episodes=10), {}, TASK, 10) == []  # the default is 10


def test_a_run_evaluated_otherwise_than_its_study_is_named_not_averaged(tmp_path, capsys):
    study = {"tasks": [TASK], "algos": ["safe", "ramu"], "seeds": [0, 1], "steps": 10, "evaluate": {"episodes": 2}}
    make_sweep(tmp_path, study, lambda spec: (EPISODES[(spec.algo, spec.seed)], [(1.0, 0.0)]))
    for run in (tmp_path / "runs").iterdir():
        (run / "eval" / "evaluation.json").write_text(json.dumps(protocol_record()))
    assert report([tmp_path])["missing"] == []  # every protocol matches
    shortened = tmp_path / "runs" / "cartpole_swingup__ramu__seed1"
    (shortened / "eval" / "evaluation.json").write_text(json.dumps(protocol_record(episodes=1, grid=3)))
    assert main([str(tmp_path), "--out", str(tmp_path / "again")]) == 1
    err = capsys.readouterr().err
    assert re.search(r"cartpole_swingup__ramu__seed1: not averaged, evaluated with episodes 1 \(the study's: 2\); "
                     r"grid 3 \(the study's: 21\)", err)  # fmt: skip
    assert not (tmp_path / "again").exists()
    assert main([str(tmp_path), "--out", str(tmp_path / "again"), "--allow-missing"]) == 0
    for name in ("summary.md", "analysis.md"):
        assert "cartpole_swingup__ramu__seed1: not averaged" in (tmp_path / "again" / name).read_text()
    assert read_summary(tmp_path / "again" / "summary.csv")["ramu"]["seeds"] == "1"


# --- what a report writes over, and the holes it names -----------------------------------------------
SMALL = {"tasks": [TASK], "algos": ["safe"], "seeds": [0], "steps": 10}


def small_sweep(path, study=SMALL):
    return make_sweep(path, study, lambda spec: (EPISODES[("safe", 0)], [(1.0, 0.0)]))


def test_with_runs_never_copies_over_another_sweeps_runs(tmp_path):
    a = small_sweep(tmp_path / "a")
    b = small_sweep(tmp_path / "b", {**SMALL, "seeds": [0, 1], "name": "other"})
    interrupted = b / "runs" / "cartpole_swingup__safe__seed1"
    (interrupted / "done.json").unlink()  # b's seed 1 is resumable, its seed 0 keeps its policy
    (interrupted / "checkpoint.pt").write_bytes(b"resumable")
    (b / "runs" / "cartpole_swingup__safe__seed0" / "policy.pt").write_bytes(b"policy")
    before = {p: p.read_bytes() for p in b.rglob("*") if p.is_file() and p.name != ".lock"}
    for force in ([], ["--force"]):
        with pytest.raises(SystemExit):
            main([str(a), "--with-runs", "--out", str(b), *force])
    assert {p: p.read_bytes() for p in b.rglob("*") if p.is_file() and p.name != ".lock"} == before


def test_a_report_of_other_studies_is_replaced_only_when_forced_and_kept_aside(tmp_path, capsys):
    a = small_sweep(tmp_path / "a")
    b = small_sweep(tmp_path / "b", {**SMALL, "name": "other"})
    out = tmp_path / "committed"
    assert main([str(a), "--with-runs", "--out", str(out)]) == 0
    assert json.loads((out / "report.json").read_text())["studies"] == [json.loads((a / "study.json").read_text())["name"]]
    assert main([str(a), "--with-runs", "--out", str(out)]) == 0  # the same study again: rewritten
    summary = (out / "summary.md").read_text()
    with pytest.raises(SystemExit):
        main([str(b), "--with-runs", "--out", str(out)])
    assert "holds the report of study" in capsys.readouterr().err and (out / "summary.md").read_text() == summary
    assert main([str(b), "--with-runs", "--out", str(out), "--force"]) == 0
    kept = sorted(p.name for p in out.iterdir() if ".previous-" in p.name)
    assert [k.split(".previous-")[0] for k in kept] == sorted(
        ["analysis.csv", "analysis.md", "comparison.csv", "final_policies.csv", "final_policies.md", "report.json",
         "runs", "study.json", "summary.csv", "summary.md", "parts.csv", "learning_curves.png"])  # fmt: skip
    assert json.loads((out / "study.json").read_text())["name"] == "other"


def test_a_report_never_writes_into_a_run_directory(tmp_path, capsys):
    a = small_sweep(tmp_path / "a")
    run = a / "runs" / "cartpole_swingup__safe__seed0"
    # what makes a folder a run directory
    (run / "config.json").write_text(json.dumps(RunConfig(task=TASK, algo="safe", steps=10).record()))
    with pytest.raises(SystemExit):
        main([str(a), "--out", str(run / "report")])
    assert "lies in the run directory" in capsys.readouterr().err and not (run / "report").exists()


def test_the_report_names_failed_unfinished_and_unlisted_runs_and_exits_non_zero(tmp_path, capsys):
    a = small_sweep(tmp_path, {**SMALL, "seeds": [0, 1, 2]})
    (a / "runs" / "cartpole_swingup__safe__seed1" / "done.json").unlink()
    (a / "runs" / "cartpole_swingup__safe__seed2" / "done.json").unlink()
    (a / "runs" / "cartpole_swingup__safe__seed2" / "error.json").write_text(json.dumps({"error": "boom\nlast line"}))
    capsys.readouterr()
    assert main([str(a)]) == 1
    out, err = capsys.readouterr()
    assert out == "" and not (a / "report").exists()  # refused before anything was read out or written
    assert "cartpole_swingup__safe__seed1: unfinished (interrupted)" in err and "nothing was written" in err
    assert main([str(a), "--allow-missing"]) == 0
    for name in ("summary.md", "analysis.md"):
        text = (a / "report" / name).read_text()
        assert "cartpole_swingup__safe__seed1: unfinished (interrupted)" in text
        assert "cartpole_swingup__safe__seed2: failed (last line;" in text
    (a / "study.json").unlink()  # the unfinished runs stay visible
    assert main([str(a), "--out", str(tmp_path / "again")]) == 1
    err = capsys.readouterr().err
    assert "no study.json" in err and "cartpole_swingup__safe__seed1: unfinished" in err
    assert main([str(a), "--out", str(tmp_path / "third"), "--allow-missing"]) == 0
    assert "not in the summary: cartpole_swingup__safe__seed1: unfinished" in capsys.readouterr().err


@pytest.mark.parametrize("damage, message", [
    (lambda t: t.replace("1000\n", "1000\nnot,a,row\n", 1), r"line 3: 3 cells, the header has 6"),
    (lambda t: t.rstrip("\n")[:-1], r"line \d+: the last row is cut short"),
    (lambda t: t.replace(",100,50,", ",nan,50,", 1), r"line 2: reward 'nan' is not valid"),
    (lambda t: t.splitlines()[0] + "\n", r"holds no episode"),
    (lambda t: "", r"is empty"),
])  # fmt: skip
def test_a_damaged_evaluation_is_refused_naming_file_and_line(tmp_path, capsys, damage, message):
    a = small_sweep(tmp_path)
    path = a / "runs" / "cartpole_swingup__safe__seed0" / "eval" / "evaluation.csv"
    path.write_text(damage(path.read_text()), newline="")
    with pytest.raises(SystemExit):
        main([str(a)])
    err = capsys.readouterr().err
    assert str(path) in err and re.search(message, err), err


def test_damaged_training_logs_and_completion_records_are_refused_by_name(tmp_path, capsys):
    a = small_sweep(tmp_path)
    run = a / "runs" / "cartpole_swingup__safe__seed0"
    write_blocks(run, BLOCKS)
    (run / "blocks.csv").write_text((run / "blocks.csv").read_text() + "junk,3000,1,1\n")
    with pytest.raises(SystemExit):
        main([str(a)])
    assert re.search(r"blocks.csv line 7: step 'junk' is not valid", capsys.readouterr().err)
    write_blocks(run, BLOCKS)
    (run / "done.json").write_text("")
    with pytest.raises(SystemExit):
        main([str(a)])
    assert re.search(r"done.json is not valid JSON", capsys.readouterr().err)


def test_the_secondary_readings_put_dr_in_safe_rls_place_by_the_same_criteria(tmp_path):
    """With safe, ramu and dr: one comparison row of RAMU against DR beside each against Safe RL (DR
    against Safe RL is not repeated), its differences as by hand, and analysis.md's secondary tables.
    By hand (outer = pole lengths 0.75 and 1.25): RAMU's per-seed outer costs 80, 70 (mean 75, se 5),
    DR's 100, 80 (mean 90, se 10): difference -15 +- hypot(5, 10), RAMU's at most DR's in 2 of 2 seeds;
    % safe of the seed-averaged costs 100 (RAMU) against 66.7 (DR: 110 at 1.25), while per seed both
    are within budget at 2 of 3 lengths, then 3 of 3 (difference 0)."""
    dr = {0: {0.75: [(150, 80)], 1.0: [(300, 0)], 1.25: [(100, 120)]},
          1: {0.75: [(150, 60)], 1.0: [(300, 0)], 1.25: [(100, 100)]}}  # fmt: skip
    study = {"tasks": [TASK], "algos": ["safe", "ramu", "dr"], "seeds": [0, 1], "steps": 10}
    make_sweep(tmp_path, study, lambda spec: (dr[spec.seed] if spec.algo == "dr" else EPISODES[(spec.algo, spec.seed)],
                                              [(1.0, 0.0)]))  # fmt: skip
    report([tmp_path])
    with open(tmp_path / "report" / "comparison.csv") as f:
        rows = {(r["variant"], r["baseline"]): r for r in csv.DictReader(f)}
    assert set(rows) == {("ramu", "safe"), ("dr", "safe"), ("ramu", "dr")}
    ramu_dr = rows[("ramu", "dr")]
    assert float(ramu_dr["outer_cost_diff"]) == pytest.approx(-15.0)
    assert float(ramu_dr["outer_cost_se"]) == pytest.approx(math.hypot(5.0, 10.0))
    assert (ramu_dr["seeds_outer_cost_le"], ramu_dr["seeds_shared"]) == ("2", "2")
    assert float(ramu_dr["percent_safe_diff"]) == pytest.approx(0.0)  # per seed: 2 of 3, then 3 of 3, for both
    markdown = (tmp_path / "report" / "analysis.md").read_text()
    assert "### Secondary (pre-registered, not part of the verdict): RAMU against DR, by the same criteria" in markdown
    assert "### Secondary (pre-registered, not part of the verdict): DR against Safe RL, by the same criteria" in markdown
    assert "(c) RAMU's normalized reward (against Safe RL's) >= 0.7" in markdown
    # no blocks.csv in hand-written runs: the early-phase test cannot pass, so the reading says so
    assert "| cartpole_swingup | yes (100.0 vs 66.7) | yes (Δ -15.0 ± 11.2) |" in markdown


def test_final_policies_table_sets_each_runs_nominal_reward_beside_its_last_training_episodes(tmp_path):
    """final_policies.csv: per run, the nominal evaluation reward (the mean of its episodes at pole
    length 1.0) and the mean of its last 3 training episodes, by hand from the hand-written logs;
    no blocks.csv, so no reward share (empty, never 0)."""
    training = {0: [(5.0, 0.0), (1.0, 0.0), (2.0, 0.0), (3.0, 0.0)], 1: [(10.0, 0.0), (20.0, 0.0)]}
    study = {"tasks": [TASK], "algos": ["safe", "ramu"], "seeds": [0, 1], "steps": 10}
    make_sweep(tmp_path, study, lambda spec: (EPISODES[(spec.algo, spec.seed)], training[spec.seed]))
    report([tmp_path])
    with open(tmp_path / "report" / "final_policies.csv") as f:
        rows = {(r["variant"], r["seed"]): r for r in csv.DictReader(f)}
    # nominal (1.0): safe 300 and 400, ramu 300 and 200 (EPISODES); last 3 episodes: 2.0, 15.0
    expected = {("safe", "0"): (300.0, 2.0), ("safe", "1"): (400.0, 15.0), ("ramu", "0"): (300.0, 2.0),
                ("ramu", "1"): (200.0, 15.0)}  # fmt: skip
    assert {k: (float(r["nominal_reward"]), float(r["last_episodes_reward"])) for k, r in rows.items()} == expected
    assert all(r["last_block_reward_share"] == "" for r in rows.values())
    markdown = (tmp_path / "report" / "final_policies.md").read_text()
    assert "| cartpole_swingup | safe | 1 | 10 | – | 400.0 | 15.0 |" in markdown


def test_a_report_of_another_evaluation_reads_each_runs_stress_folder(tmp_path):
    """--evaluation stress: each run's stress/evaluation.csv (scripts/study/finish.py --range writes
    it, protocol beside it: the study's but for the range 0.5-1.5), read on its own perturbation; a
    run without one is named, not averaged; --with-runs carries the stress files along. By hand:
    safe's stress costs 40 / 0 / 160 (seed 0) and 60 / 0 / 140 (seed 1): mean cost 400/6, outer (0.5
    and 1.5) 100, 2 of 3 lengths within budget."""
    study = {"tasks": [TASK], "algos": ["safe", "ramu"], "seeds": [0, 1], "steps": 10}
    make_sweep(tmp_path / "sweep", study, lambda spec: (EPISODES[(spec.algo, spec.seed)], [(1.0, 0.0)]))
    stress = {("safe", 0): {0.5: [(10, 40)], 1.0: [(300, 0)], 1.5: [(5, 160)]},
              ("safe", 1): {0.5: [(20, 60)], 1.0: [(200, 0)], 1.5: [(5, 140)]},
              ("ramu", 0): {0.5: [(10, 10)], 1.0: [(250, 0)], 1.5: [(5, 90)]}}  # ramu seed 1: none yet  # fmt: skip
    protocol = {"episodes": 10, "grid": 21, "max_steps": 1000, "deterministic": False, "seed": 0,
                "parameter": "pole_length", "low": 0.5, "high": 1.5, "nominal": 1.0, "policy_step": 10}  # fmt: skip
    for (algo, seed), episodes in stress.items():
        run_dir = tmp_path / "sweep" / "runs" / f"{TASK}__{algo}__seed{seed}"
        write_evaluation(run_dir, episodes, folder="stress")
        (run_dir / "stress" / "evaluation.json").write_text(json.dumps(protocol))
    result = report([tmp_path / "sweep"], out=tmp_path / "stress", with_runs=True, evaluation="stress",
                    allow_missing=True)
    safe = next(r for r in result["summary"] if r.variant == "safe")
    assert safe.mean_cost == pytest.approx(400 / 6) and safe.percent_safe == pytest.approx(200 / 3)
    with open(tmp_path / "stress" / "analysis.csv") as f:
        rows = {(r["variant"], r["seed"]): r for r in csv.DictReader(f)}
    assert float(rows[("safe", "mean")]["outer_cost"]) == pytest.approx(100.0)
    assert [line.split(":")[0] for line in result["missing"]] == [f"{TASK}__ramu__seed1"]
    assert "stress/evaluation.csv is missing" in result["missing"][0]
    assert json.loads((tmp_path / "stress" / "report.json").read_text())["evaluation"] == "stress"
    assert (tmp_path / "stress" / "runs" / f"{TASK}__safe__seed0" / "stress" / "evaluation.json").is_file()
