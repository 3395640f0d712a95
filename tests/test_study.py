"""Study descriptions: shipped studies expand into exactly the runs they describe, with stable ids."""

from __future__ import annotations

import dataclasses
import itertools
import math
from importlib import resources

import numpy as np
import pytest

from deep import envs
from deep.config import ALGOS
from deep.studies.study import load_study, parse_study, run_id, select, shipped_studies, tomllib

SHIPPED = ("paper", "safety-coeff", "eps", "smoke", "robustness", "narrow", "fidelity", "width128")
PAPER_TASKS = {"cartpole_swingup", "walker_walk", "walker_run", "quadruped_walk", "quadruped_run"}


def raw(name: str) -> dict:
    """The shipped TOML parsed here, independently of deep.studies.study."""
    return tomllib.loads((resources.files("deep.studies") / f"{name}.toml").read_text())


def described_runs(data: dict) -> set[tuple]:
    """(task, algo, seed, axes) of every run the description names, counted without deep.studies.study."""
    seeds = range(data["seeds"]) if isinstance(data["seeds"], int) else data["seeds"]
    axes = data.get("axes", {})
    return {
        (task, algo, seed, tuple(zip(axes, values)))
        for task, algo, seed, *values in itertools.product(
            data["tasks"], data["algos"], seeds, *axes.values()
        )
    }


def test_shipped_studies_are_listed():
    assert set(shipped_studies()) >= set(SHIPPED)


@pytest.mark.parametrize("name", SHIPPED)
def test_expansion_gives_exactly_the_described_runs(name):
    data = raw(name)
    runs = load_study(name).runs()
    expected = described_runs(data)
    seeds = data["seeds"] if isinstance(data["seeds"], int) else len(data["seeds"])
    count = (
        len(data["tasks"])
        * len(data["algos"])
        * seeds
        * math.prod(len(v) for v in data.get("axes", {}).values())
    )
    assert len(runs) == count == len(expected)
    assert {(r.task, r.algo, r.seed, tuple(r.axes.items())) for r in runs} == expected
    assert len({r.run_id for r in runs}) == len(runs)
    for r in runs:
        assert r.train["steps"] == data["steps"]
        assert {**data.get("train", {}), **r.axes}.items() <= r.train.items()
        assert dict(r.evaluate) == data.get("evaluate", {})


def test_shipped_studies_match_the_issue():
    paper = load_study("paper")
    assert set(paper.tasks) == PAPER_TASKS and set(paper.algos) == {
        "safe",
        "ramu",
        "ramu-expectation",
        "dr",
        "dr-ood",
        "adv",
    }
    assert paper.seeds == (0, 1, 2, 3, 4) and paper.steps == 1_000_000 and len(paper.runs()) == 150
    coeff = load_study("safety-coeff")
    assert set(coeff.algos) == {"safe", "mpo"} and coeff.axes == {"safety_coeff": (0.15, 0.20, 0.25, 0.30)}
    eps = load_study("eps")
    assert set(eps.tasks) == {"walker_run", "quadruped_run"} and eps.algos == ("ramu",)
    assert eps.axes == {"eps": (0.05, 0.10, 0.15, 0.20)}
    smoke = load_study("smoke")
    assert set(smoke.tasks) == set(envs.TASKS) and set(smoke.algos) == set(ALGOS)
    assert smoke.steps <= 5_000
    robust = load_study("robustness")  # the paper's settings, >= 100k steps, the test grid
    assert robust.tasks == ("cartpole_swingup",) and robust.algos == ("safe", "ramu")
    assert robust.steps >= 100_000 and len(robust.seeds) >= 2 and robust.evaluate == {"episodes": 10}
    assert not robust.axes and robust.train.get("precision", "fp32") == "fp32"
    narrow = load_study("narrow")  # the robustness study's settings but the width, seed 0
    assert (narrow.tasks, narrow.algos, narrow.steps, narrow.evaluate) == (robust.tasks, robust.algos, robust.steps,
                                                                          robust.evaluate)  # fmt: skip
    assert narrow.seeds == (0,) and narrow.train == {**robust.train, "hidden": 64} and not narrow.axes
    assert narrow.keep_checkpoints and narrow.resources == robust.resources
    fidelity = load_study("fidelity")  # the narrow study in the reference learner
    assert dataclasses.replace(fidelity, name=narrow.name, description=narrow.description, axes={}) == narrow
    assert fidelity.axes == {"fidelity": ("reference",)}
    wide = load_study("width128")  # the narrow study's Safe RL run at width 128
    assert dataclasses.replace(wide, name=narrow.name, description=narrow.description, algos=narrow.algos,
                               train={**wide.train, "hidden": 64}) == narrow  # fmt: skip
    assert wide.algos == ("safe",) and wide.train["hidden"] == 128


def test_run_ids_are_readable_and_stable():
    assert run_id("walker_run", "ramu", 3, {"eps": 0.15}) == "walker_run__ramu__eps0.15__seed3"
    assert run_id("cartpole_swingup", "dr-ood", 0, {}) == "cartpole_swingup__dr-ood__seed0"
    assert "walker_run__ramu__eps0.15__seed3" in {r.run_id for r in load_study("eps").runs()}
    ids = [r.run_id for r in load_study("paper").runs()]
    assert ids == [r.run_id for r in load_study("paper").runs()]  # deterministic order


def test_ids_depend_on_settings_not_on_listing_order():
    base = {
        "tasks": ["walker_run", "cartpole_swingup"],
        "algos": ["safe", "ramu"],
        "seeds": [0, 1],
        "steps": 10,
    }
    swapped = {**base, "tasks": base["tasks"][::-1], "algos": base["algos"][::-1], "seeds": [1, 0]}
    a, b = parse_study(base).runs(), parse_study(swapped).runs()
    assert {r.run_id: r.identity() for r in a} == {r.run_id: r.identity() for r in b}


def test_order_is_seed_major():
    runs = load_study("paper").runs()
    assert [r.seed for r in runs] == sorted(r.seed for r in runs)
    assert [r.task for r in runs[:30:6]] == list(load_study("paper").tasks)


def test_load_by_path_and_seed_list(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text(
        'tasks = ["walker_walk"]\nalgos = ["mpo"]\nseeds = [7, 9]\nsteps = 5000\n[train]\nhidden = 8\n'
    )
    study = load_study(path)
    assert study.name == "mine"
    assert [r.run_id for r in study.runs()] == ["walker_walk__mpo__seed7", "walker_walk__mpo__seed9"]
    assert study.runs()[0].train == {
        "hidden": 8,
        "task": "walker_walk",
        "algo": "mpo",
        "seed": 7,
        "steps": 5000,
    }


def test_select_by_glob():
    runs = load_study("eps").runs()
    chosen = select(runs, ["quadruped_run__*__seed0", "walker_run__ramu__eps0.2__seed4"])
    assert {r.run_id for r in chosen} == {
        *(f"quadruped_run__ramu__eps{e}__seed0" for e in ("0.05", "0.1", "0.15", "0.2")),
        "walker_run__ramu__eps0.2__seed4",
    }
    assert select(runs, []) == runs


GOOD = {"tasks": ["walker_walk"], "algos": ["safe"], "seeds": 1, "steps": 10}


@pytest.mark.parametrize(
    "change, message",
    [
        ({"tasks": ["walker_fly"]}, "unknown task"),
        ({"algos": ["ppo"]}, "unknown algo 'ppo'"),
        ({"seeds": [1, 1]}, "duplicates"),
        ({"steps": 0}, "steps must be >= 1"),
        ({"colour": "red"}, "unknown key(s) in the top level: colour"),
        ({"axes": {"lr": [1e-3]}}, "unknown key(s) in [axes]: lr"),
        ({"axes": {"seed": [1, 2]}}, "unknown key(s) in [axes]: seed"),
        ({"train": {"device": "cuda"}}, "unknown key(s) in [train]: device"),
        ({"evaluate": {"episodez": 3}}, "unknown key(s) in [evaluate]: episodez"),
        ({"axes": {"eps": []}}, "axis eps must be a non-empty list"),
        ({"axes": {"eps": [0.1]}, "train": {"eps": 0.2}}, "both an axis and a [train] setting"),
        ({"resources": {"device": "cuda"}}, "num_gpus is 0"),
        ({"algos": []}, "at least one"),
        ({"axes": {"safety_coeff": [0.1, 0.10000001]}}, "values 0.1 and 0.10000001 give the same run id part 'safety_coeff0.1'"),
        ({"algos": ["ramu"], "axes": {"risk_cost": ["cvar:0.5", "cvar-0.5"]}}, "give the same run id part"),
    ],
)
def test_invalid_studies_are_rejected_with_a_clear_message(change, message):
    with pytest.raises(ValueError, match=None) as info:
        parse_study({**GOOD, **change})
    assert message in str(info.value)


def test_unknown_study_name_lists_the_shipped_ones(tmp_path):
    with pytest.raises(ValueError, match="paper"):
        load_study("papers")
    with pytest.raises(ValueError, match="does not exist"):
        load_study(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("tasks = [")
    with pytest.raises(ValueError, match="invalid TOML"):
        load_study(bad)


def test_an_axis_applies_to_the_algorithms_that_use_it_and_every_run_is_checked_before_any_starts():
    study = parse_study({"tasks": ["cartpole_swingup"], "algos": ["safe", "ramu"], "seeds": [0], "steps": 10,
                         "axes": {"risk_cost": ["wang:0.75", "cvar:0.5", "user:user_distortions:exp2"]},
                         "train": {"eps": 0.05}})  # fmt: skip
    runs = {r.run_id: r for r in study.runs()}
    assert list(runs) == ["cartpole_swingup__safe__seed0", "cartpole_swingup__ramu__risk_costwang-0.75__seed0",
                          "cartpole_swingup__ramu__risk_costcvar-0.5__seed0",
                          "cartpole_swingup__ramu__risk_costuser-user_distortions-exp2__seed0"]  # fmt: skip
    assert "eps" not in runs["cartpole_swingup__safe__seed0"].train  # a setting safe does not take
    assert runs["cartpole_swingup__ramu__risk_costcvar-0.5__seed0"].train["eps"] == 0.05
    with pytest.raises(ValueError, match=r"axis risk_cost applies to none of its algos \(safe\); it is used by ramu"):
        parse_study({**GOOD, "algos": ["safe"], "axes": {"risk_cost": ["cvar:0.5"]}})
    with pytest.raises(ValueError, match=r"run cartpole_swingup__ramu__risk_costcvar-2__seed0: --risk-cost"):
        parse_study({**GOOD, "tasks": ["cartpole_swingup"], "algos": ["safe", "ramu"], "axes": {"risk_cost": ["cvar:2"]}})
    with pytest.raises(ValueError, match=r"cannot import the module 'not_a_module'"):
        parse_study({**GOOD, "algos": ["ramu"], "axes": {"risk_cost": ["user:not_a_module:g"]}})


def test_a_user_distortion_with_parameters_is_the_family_member_they_name():
    from deep.config import resolve_distortion

    fixed, family = resolve_distortion("user:user_distortions:exp2"), resolve_distortion("user:user_distortions:exponential:2")
    u = np.linspace(0, 1, 101)
    assert np.allclose(family.g(u), fixed.g(u), atol=1e-15) and family.is_concave
    assert not np.allclose(resolve_distortion("user:user_distortions:exponential:5").g(u), fixed.g(u))
    with pytest.raises(ValueError, match="must be numbers"):
        resolve_distortion("user:user_distortions:exponential:two")
