"""Learning curves: training.png drawn as training goes, ``ramu plot`` and the report's curves of every
variant; the plotted series equal the CSVs (the functions preparing them are tested, not pixels)."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
from test_deep_train import ContextualBandit
from test_report import make_sweep

from deep.cli import main
from deep.figures.curves import TRAINING_PLOT, TrainingPlot, curve, read_training, runs_curves, trailing_mean
from deep.figures.plots import group_sizes, mean_and_half_se, parameter_label, plot_evaluation, shading_note
from deep.run.train import RunConfig, train
from deep.studies.report import group_variants, load_results, report, training_curves

PNG = b"\x89PNG\r\n\x1a\n"
# One-step bandit episodes: every environment step ends an episode, so 300 steps log 300 episodes.
BANDIT = RunConfig("cartpole_swingup", algo="safe", steps=300, initial_steps=100, block=100, checkpoint_every=100,
                   hidden=16, batch_size=16, action_samples=4, threads=1)  # fmt: skip


def csv_rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def bandit_run(tmp_path_factory):
    """A tiny real run; records training.png's modification time after each block."""
    run_dir = tmp_path_factory.mktemp("bandit")
    seen = []

    def on_block(step):
        png = run_dir / TRAINING_PLOT
        seen.append((step, png.stat().st_mtime_ns if png.exists() else None))

    train(BANDIT, run_dir, on_block=on_block, progress=False, env=ContextualBandit())
    return run_dir, seen


def test_training_png_is_drawn_during_training_at_most_once_per_block(bandit_run):
    run_dir, seen = bandit_run
    assert [s for s, _ in seen] == [100, 200, 300]
    first = seen[0][1]
    assert first is not None  # drawn after the first block already, while the run goes on
    assert all(t == first for _, t in seen)  # not redrawn within PLOT_EVERY_SECONDS ...
    assert (run_dir / TRAINING_PLOT).stat().st_mtime_ns > first  # ... but again at the end
    assert (run_dir / TRAINING_PLOT).read_bytes()[:8] == PNG
    assert not list(run_dir.glob(".*.tmp"))  # atomic: no temporary file left


def test_plotted_series_equal_the_episode_log(bandit_run):
    run_dir, _ = bandit_run
    rows = csv_rows(run_dir / "episodes.csv")
    assert len(rows) == 300
    c = curve(read_training(run_dir))
    np.testing.assert_array_equal(c.steps, [int(r["step"]) for r in rows])
    reward, cost = np.array([float(r["reward"]) for r in rows]), np.array([float(r["cost"]) for r in rows])
    np.testing.assert_array_equal(c.reward, reward)
    np.testing.assert_array_equal(c.cost, cost)
    window = 10
    for smooth, raw in ((c.reward_smooth, reward), (c.cost_smooth, cost)):
        expected = [raw[max(0, i - window + 1) : i + 1].mean() for i in range(len(raw))]
        np.testing.assert_allclose(smooth, expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(trailing_mean(np.array([1.0, 3.0, 5.0]), 2), [1.0, 2.0, 4.0])


def test_training_plot_redraws_only_when_due(bandit_run, tmp_path):
    run_dir, _ = bandit_run
    plot = TrainingPlot(run_dir, BANDIT, every=3600.0)
    assert plot.update() is True  # first call: drawn
    assert plot.update() is False  # not due
    assert plot.update(force=True) is False  # due, but no new episode
    with open(run_dir / "episodes.csv", "a") as f:
        f.write("300,301,0.5,0.0,1,0.0\n")
    try:
        assert plot.update() is False and plot.update(force=True) is True
    finally:  # the module's run is shared: restore its log
        rows = (run_dir / "episodes.csv").read_text().splitlines(keepends=True)
        (run_dir / "episodes.csv").write_text("".join(rows[:-1]))
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "episodes.csv").write_text("episode,step,reward,cost,length,wall_time\n")
    (empty / "config.json").write_text(json.dumps({"steps": 300, "episode_steps": 1000}))
    assert TrainingPlot(empty, BANDIT).update(force=True) is False and not (empty / TRAINING_PLOT).exists()


def write_run(run_dir, episodes):
    run_dir.mkdir(parents=True)
    (run_dir / "config.json").write_text(json.dumps({"task": "walker_walk", "algo": "ramu", "episode_steps": 500,
                                                         "steps": 500 * len(episodes)}))
    with open(run_dir / "episodes.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(("episode", "step", "reward", "cost", "length", "wall_time"))
        w.writerows((k, 500 * (k + 1), r, c, 500, 0.0) for k, (r, c) in enumerate(episodes))


def test_ramu_plot_overlays_runs(bandit_run, tmp_path, capsys):
    run_dir, _ = bandit_run
    write_run(tmp_path / "other", [(10.0, 60.0), (20.0, 40.0)])
    out = tmp_path / "figs" / "both.png"
    assert main(["plot", str(run_dir), str(tmp_path / "other"), "--labels", "bandit", "walker", "--out", str(out)]) == 0
    assert str(out) in capsys.readouterr().out
    assert out.read_bytes()[:8] == PNG


@pytest.mark.parametrize(
    "args, message",
    [
        (["{tmp}/nope"], "not a run directory"),
        (["{tmp}/young"], "no finished training episode"),
        (["{tmp}/other", "--labels", "a", "b"], "--labels: give one label per run"),
        (["{tmp}/other", "--out", "{tmp}/x.pdf"], "--out must be a .png"),
    ],
)
def test_ramu_plot_bad_input_gives_clear_errors_and_writes_nothing(tmp_path, capsys, args, message):
    write_run(tmp_path / "other", [(1.0, 0.0)])
    (tmp_path / "young").mkdir()
    (tmp_path / "young" / "config.json").write_text('{"task": "cartpole_swingup"}')
    before = sorted(p.name for p in tmp_path.rglob("*"))
    out = [] if "--out" in args else ["--out", "{tmp}/x.png"]
    with pytest.raises(SystemExit) as exit_info:
        main(["plot", *(a.format(tmp=tmp_path) for a in [*args, *out])])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err, err
    assert sorted(p.name for p in tmp_path.rglob("*")) == before


def test_ramu_plot_never_writes_over_a_runs_file_and_replaces_a_figure_only_when_forced(tmp_path, capsys):
    write_run(tmp_path / "run", [(1.0, 0.0), (2.0, 0.0)])
    own = tmp_path / "run" / "training.png"
    own.write_bytes(b"the run's own figure")
    for force in ([], ["--force"]):
        with pytest.raises(SystemExit):
            main(["plot", str(tmp_path / "run"), "--out", str(own), *force])
        assert "is a file of the run directory" in capsys.readouterr().err and own.read_bytes() == b"the run's own figure"
    out = tmp_path / "curves.png"
    out.write_bytes(b"someone's figure")
    with pytest.raises(SystemExit):
        main(["plot", str(tmp_path / "run"), "--out", str(out)])
    assert "exists; nothing was written" in capsys.readouterr().err and out.read_bytes() == b"someone's figure"
    assert main(["plot", str(tmp_path / "run"), "--out", str(out), "--force"]) == 0
    (kept,) = tmp_path.glob("curves.png.previous-*")
    assert kept.read_bytes() == b"someone's figure" and out.read_bytes()[:8] == PNG


# --- ramu report: learning curves of every variant ------------------------------------------------
TASKS, STEPS = ("cartpole_swingup", "walker_run"), 120_000  # 120 1000-step episodes -> 3,000-step bins


def training_log(spec):
    """Different per task, algorithm and seed: reward k + offset, cost 2k (mod 7) + seed."""
    offset = 100 * TASKS.index(spec.task) + (50 if spec.algo == "ramu" else 0)
    return [(k + offset + 3 * spec.seed, float((2 * k) % 7 + spec.seed)) for k in range(120)]


def test_report_learning_curves_of_every_variant_equal_the_csvs(tmp_path):
    evaluation = {0.75: [(1, 0)], 1.0: [(1, 0)], 1.25: [(1, 0)]}
    study = {"tasks": list(TASKS), "algos": ["safe", "ramu"], "seeds": [0, 1, 2], "steps": STEPS}
    make_sweep(tmp_path, study, lambda spec: (evaluation, training_log(spec)))
    results = load_results([tmp_path])
    curves = training_curves(group_variants(results))
    assert {t: sorted(v) for t, v in curves.items()} == {t: ["RAMU (Wang 0.75)", "Safe RL"] for t in TASKS}
    for task in TASKS:
        for algo, label in (("safe", "Safe RL"), ("ramu", "RAMU (Wang 0.75)")):
            # by hand from the CSVs: per seed, the mean of its episodes in each 3,000-step bin; then
            # the mean over seeds and half the standard error across seeds
            per_seed = {}
            for seed in (0, 1, 2):
                rows = csv_rows(tmp_path / "runs" / f"{task}__{algo}__seed{seed}" / "episodes.csv")
                bins = {}
                for r in rows:
                    bins.setdefault(math.ceil(int(r["step"]) / 3000), []).append((float(r["reward"]), float(r["cost"])))
                per_seed[seed] = {(b - 0.5) * 3000: np.mean(v, axis=0) for b, v in bins.items()}
            centres = sorted(per_seed[0])
            assert len(centres) == 40
            for column, which in ((3, 0), (4, 1)):
                x, mean, half_se = mean_and_half_se(curves[task][label], column)
                values = np.array([[per_seed[s][c][which] for s in (0, 1, 2)] for c in centres])  # (bins, seeds)
                np.testing.assert_allclose(x, centres)
                np.testing.assert_allclose(mean, values.mean(axis=1), rtol=1e-12)
                np.testing.assert_allclose(half_se, 0.5 * values.std(axis=1, ddof=1) / np.sqrt(3), rtol=1e-9)
    result = report([tmp_path])
    assert "learning_curves.png" in result["figures"]
    assert (tmp_path / "report" / "learning_curves.png").read_bytes()[:8] == PNG


def test_shading_note_says_over_what_and_how_many():
    assert shading_note("seeds", [3, 3]) == "mean over seeds; shading: ±½ standard error over 3 seeds per point"
    assert "over 2–3 seeds per point" in shading_note("seeds", [3, 2, 3])
    assert shading_note("episodes", [1, 1]).startswith("no shading: 1 episode per point")
    assert group_sizes([("p", 0.5, 0), ("p", 0.5, 1), ("p", 1.0, 0)]) == [2, 1]
    assert parameter_label("torso_density") == "torso density (kg/m³)"
    assert parameter_label("contact_friction") == "contact friction"
    with pytest.raises(ValueError, match="sizes"):
        shading_note("seeds", [])


def test_evaluation_figure_labels_budget_nominal_and_shading(tmp_path, monkeypatch):
    import deep.figures.plots

    drawn = []
    monkeypatch.setattr(deep.figures.plots.plt, "close", drawn.append)
    rows = [("pole_length", v, k, 10.0 * k, 5.0 * k, 1000) for v in (0.75, 1.0, 1.25) for k in range(4)]
    plot_evaluation({"safe": rows}, tmp_path / "e.png", "pole_length", 1.0, 100.0)
    (fig,) = drawn
    ax_reward, ax_cost = fig.axes
    assert [t.get_text() for t in ax_reward.get_legend().get_texts()] == ["safe", "nominal pole length = 1"]
    assert [t.get_text() for t in ax_cost.get_legend().get_texts()] == ["budget B = 100"]
    assert ax_cost.get_xlabel() == "pole length (m)"
    notes = [t.get_text() for t in fig.texts]
    assert notes == ["mean over episodes; shading: ±½ standard error over 4 episodes per point"]
    assert (tmp_path / "e.png").read_bytes()[:8] == PNG


def test_a_stacked_runs_folder_is_plotted_as_its_seeds_and_the_report_says_what_it_is(tmp_path, capsys):
    for seed in (0, 1):
        write_run(tmp_path / "stack" / f"seed{seed}", [(10.0 * (seed + 1), 0.0)])
    out = tmp_path / "stack.png"
    assert main(["plot", str(tmp_path / "stack"), "--labels", "mine", "--out", str(out)]) == 0
    data, _ = runs_curves([tmp_path / "stack"], ["mine"])
    assert list(data) == ["mine seed 0", "mine seed 1"]
    with pytest.raises(SystemExit):
        main(["report", str(tmp_path / "stack")])
    assert "is a stacked run (ramu train --seeds), not a sweep directory" in capsys.readouterr().err



def test_an_episode_cut_by_a_runs_end_is_left_out_of_its_curves(tmp_path):
    """A task run of 1,500 steps logs a 500-step last episode (the run's end cuts it); extended to
    2,500, one more cut at 2,500, while the one cut at 1,500 stays in the log. Neither is drawn, each
    whole episode is, and an environment given to train() keeps all of its episodes."""
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    rows = [(1000, 1.0, 10.0, 1000), (1500, 0.5, 5.0, 500), (2500, 2.0, 20.0, 1000), (3500, 3.0, 30.0, 1000),
            (4000, 9.0, 1.0, 500)]  # fmt: skip
    with open(run_dir / "episodes.csv", "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(["episode", "step", "reward", "cost", "length", "wall_time"])
        w.writerows([(i, s, r, c, n, 0.0) for i, (s, r, c, n) in enumerate(rows)])
    record = {"steps": 4000, "episode_steps": 1000, "given_env": None,
              "resume_history": [{"from_step": 1500, "previous_steps": 1500, "steps": 4000}]}  # fmt: skip
    (run_dir / "config.json").write_text(json.dumps(record))
    assert read_training(run_dir) == [(1000, 1.0, 10.0), (2500, 2.0, 20.0), (3500, 3.0, 30.0)]
    record["resume_history"] = []  # without the resume, step 1500 was no run's end: a whole episode
    (run_dir / "config.json").write_text(json.dumps(record))
    assert (1500, 0.5, 5.0) in read_training(run_dir) and (4000, 9.0, 1.0) not in read_training(run_dir)
    record["given_env"] = {"type": "test.Env"}
    (run_dir / "config.json").write_text(json.dumps(record))
    assert read_training(run_dir) == [(s, r, c) for s, r, c, _ in rows]


def test_a_real_task_run_ending_mid_episode_draws_only_whole_episodes(tmp_path):
    config = RunConfig("cartpole_swingup", algo="mpo", steps=700, initial_steps=300, block=200, checkpoint_every=200,
                       hidden=16, batch_size=16, action_samples=4, threads=1, episode_steps=250)  # fmt: skip
    train(config, tmp_path / "run", progress=False)
    rows = csv_rows(tmp_path / "run" / "episodes.csv")
    assert [(int(r["step"]), int(r["length"])) for r in rows] == [(250, 250), (500, 250), (700, 200)]
    assert [s for s, _, _ in read_training(tmp_path / "run")] == [250, 500]
