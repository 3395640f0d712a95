"""``ramu evaluate`` and ``deep.run.evaluate.evaluate`` on any perturbation parameter of the task and any
range: the environments built, the rows and the recorded protocol, and the refusals."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from deep import envs
from deep.cli import main
from deep.config import EvalSettings, RunConfig
from deep.run import evaluate as ev
from deep.run.train import train

TINY = dict(hidden=32, batch_size=32, action_samples=8)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    path = tmp_path_factory.mktemp("run")
    config = RunConfig("cartpole_swingup", algo="safe", steps=20, initial_steps=20, block=20, episode_steps=10,
                       checkpoint_every=20, **TINY)  # fmt: skip
    train(config, path, progress=False)
    return path


@pytest.fixture
def made(monkeypatch):
    """(keyword arguments, env) of every test environment the evaluation builds (not the one that
    only reads the task's dimensions)."""
    calls = []
    original = envs.make

    def spy(task, **kwargs):
        env = original(task, **kwargs)
        if "perturbation" in kwargs:
            calls.append((kwargs, env))
        return env

    monkeypatch.setattr(ev.envs, "make", spy)
    return calls


def rows(path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


def test_cli_evaluates_pole_mass_over_a_given_range(run_dir, made, tmp_path):
    out = tmp_path / "mass"
    main(["evaluate", str(run_dir), "--param", "pole_mass", "--range", "0.05", "0.15", "--grid", "3",
          "--episodes", "1", "--max-steps", "5", "--out", str(out), "--no-progress"])  # fmt: skip
    got = rows(out / "evaluation.csv")
    assert [r["parameter"] for r in got] == ["pole_mass"] * 3
    assert [float(r["value"]) for r in got] == pytest.approx([0.05, 0.10, 0.15])
    # the physics really carries each mass, and nothing else moved from nominal
    assert [env.parameters["pole_mass"] for _, env in made] == pytest.approx([0.05, 0.10, 0.15])
    assert all(kw["perturbation"].keys() == {"pole_mass"} for kw, _ in made)
    assert all(env.parameters["pole_length"] == 1.0 for _, env in made)
    recorded = json.loads((out / "evaluation.json").read_text())
    assert (recorded["parameter"], recorded["low"], recorded["high"], recorded["grid"]) == ("pole_mass", 0.05, 0.15, 3)
    assert recorded["nominal"] == pytest.approx(0.1)  # the suite's pole mass at length 1: L / 10
    assert recorded["policy_step"] == 20 and recorded["episodes"] == 1 and recorded["max_steps"] == 5


def test_python_api_evaluates_a_stress_range_of_the_test_parameter(run_dir, made, tmp_path):
    settings = EvalSettings(episodes=1, grid=3, max_steps=5, low=0.5, high=1.5)  # wider than [0.75, 1.25]
    csv_path = ev.evaluate(run_dir, settings, tmp_path / "stress", progress=False)
    assert [float(r["value"]) for r in rows(csv_path)] == pytest.approx([0.5, 1.0, 1.5])
    assert {r["parameter"] for r in rows(csv_path)} == {"pole_length"}
    assert [env.parameters["pole_length"] for _, env in made] == pytest.approx([0.5, 1.0, 1.5])
    recorded = json.loads((tmp_path / "stress" / "evaluation.json").read_text())
    assert (recorded["low"], recorded["high"], recorded["nominal"]) == (0.5, 1.5, 1.0)


def test_default_protocol_is_the_tasks_test_range_and_is_recorded_resolved(run_dir, tmp_path):
    ev.evaluate(run_dir, EvalSettings(episodes=1, grid=2, max_steps=5), tmp_path / "e", progress=False)
    recorded = json.loads((tmp_path / "e" / "evaluation.json").read_text())
    test = envs.TASKS["cartpole_swingup"].test
    assert (recorded["parameter"], recorded["low"], recorded["high"]) == (test.parameter, test.low, test.high)
    assert sorted(float(r["value"]) for r in rows(tmp_path / "e" / "evaluation.csv")) == [test.low, test.high]


def test_test_values_are_evenly_spaced_with_endpoints_and_the_nominal_for_one():
    test = envs.TestPerturbation("pole_length", 1.0, 0.5, 1.5)
    assert ev.test_values(test, 21) == pytest.approx(0.5 + 0.05 * np.arange(21))
    assert list(ev.test_values(test, 1)) == [1.0]
    paper = envs.TASKS["cartpole_swingup"].test
    assert tuple(ev.test_values(paper, envs.GRID_SIZE)) == pytest.approx(paper.grid)


@pytest.mark.parametrize(
    "settings, message",
    [
        (EvalSettings(parameter="pole_colour"), "--param: cartpole_swingup has no parameter 'pole_colour'"),
        (EvalSettings(parameter="pole_mass"), "give --range LOW HIGH"),
        (EvalSettings(parameter="pole_mass", low=-0.1, high=0.2), "--range: pole_mass must be > 0"),
        (EvalSettings(low=0.5), "--range needs both ends"),
        (EvalSettings(low=1.5, high=0.5), "low < high"),
        (EvalSettings(low=0.5, high=float("nan")), "finite"),
        (EvalSettings(low=0.5, high=1.5, grid=1), "--grid >= 2"),
        (EvalSettings(parameter=3), "--parameter must be a str"),
        (EvalSettings(low="0.5", high=1.0), "--low must be a float"),
    ],
)
def test_bad_perturbation_settings_are_refused_naming_the_option(run_dir, settings, message, tmp_path):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace("+", r"\+")):
        ev.evaluate(run_dir, settings, tmp_path / "x", progress=False)
    assert not (tmp_path / "x" / "evaluation.csv").exists()


def test_cli_refuses_another_parameter_without_a_range(run_dir, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["evaluate", str(run_dir), "--param", "pole_mass", "--no-progress"])
    assert exit_info.value.code == 2
    assert "test range is for pole_length; give --range LOW HIGH" in capsys.readouterr().err


def test_a_study_can_evaluate_on_another_range():
    from deep.studies.study import parse_study

    study = parse_study({"tasks": ["cartpole_swingup"], "algos": ["safe"], "steps": 100,
                         "evaluate": {"low": 0.5, "high": 1.5, "parameter": "pole_length"}})  # fmt: skip
    assert EvalSettings(**study.evaluate).validate().low == 0.5
    with pytest.raises(ValueError, match="parameter must be of type str"):
        parse_study({"tasks": ["cartpole_swingup"], "algos": ["safe"], "steps": 100, "evaluate": {"parameter": 1}})


def test_an_existing_evaluation_is_replaced_only_when_forced_and_the_old_one_kept(run_dir, tmp_path, capsys):
    out = tmp_path / "e"
    first = EvalSettings(episodes=1, grid=2, max_steps=5)
    ev.evaluate(run_dir, first, out, progress=False)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    with pytest.raises(ValueError, match="already holds an evaluation .*--force replaces it"):
        ev.evaluate(run_dir, EvalSettings(episodes=1, grid=3, max_steps=5), out, progress=False)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # nothing changed
    with pytest.raises(SystemExit) as exit_info:  # the CLI says it in one line
        main(["evaluate", str(run_dir), "--grid", "3", "--episodes", "1", "--out", str(out), "--no-progress"])
    assert exit_info.value.code == 2 and "already holds an evaluation" in capsys.readouterr().err
    main(["evaluate", str(run_dir), "--grid", "3", "--episodes", "1", "--max-steps", "5", "--out", str(out),
          "--force", "--no-progress"])  # fmt: skip
    assert len(rows(out / "evaluation.csv")) == 3
    for name in ("evaluation.csv", "evaluation.json", "evaluation.png"):
        (kept,) = out.glob(f"{name}.previous-*")
        assert kept.read_bytes() == before[name], name
