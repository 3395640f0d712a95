"""Seeds stacked in one process: member k of a stacked learner / run is the single run with
seed k, its directory is a single run's directory, it resumes (stacked or alone), and it fails alone.

Exactness (measured, recorded here): with the same random streams, one update of a stacked member
from a given state equals the single learner's update from that state to within float32
reassociation in the batched kernels (vmap turns the per-member matmuls and reductions into batched
ones, which MKL and ATen may block and sum in another order). The test compares one update at a
time, from member k's checkpoint, every 25 updates along a 300-update stacked trajectory: the
largest difference is ~0.03 (RAMU) / ~0.01 (Safe) of the tolerance rtol 1e-5, atol 1e-6 on a Zen 2
EPYC guest (~0.005 / ~0.011 on an Intel Skylake-SP guest, measured earlier with the default 20
temperature iterations); a member that reads another member's batch is off by
orders of magnitude more, and the test checks that this control is caught. The random streams
(generator states) are compared exactly.

The test runs the E-step temperature solve for 60 iterations, not the default 20: from the cold
start of update 0 (a fresh critic, nearly equal Q across actions) 20 iterations can stop before
convergence (KL residual ~1e-4), and where an unconverged Newton/bisection path ends depends on the
last bit of its inputs. Measured on the Zen 2 guest (and the CI machine of 2026-12-17): one Safe
member's temperature 5e-4 apart after update 0, moving its weights' KL by 9e-4 and, through Adam's
per-element normalisation, two policy weights by 5% of the learning rate. Converged, the solve's
answer does not depend on the path. Comparing whole 300-update trajectories instead is not a test of
the stacking: the members' rounding differences grow chaotically with the updates, so it fails by
chance.
"""

from __future__ import annotations

import csv
import dataclasses
import json

import numpy as np
import pytest
import torch
from test_deep_helpers import ACTION_DIM, CONVERGED_SOLVE, OBS_DIM, small_hp
from test_deep_train import ContextualBandit, Killed, rows_without_machine_columns

from deep.agent.learner import Learner
from deep.agent.replay import ReplayBuffer
from deep.agent.update import target_spec
from deep.cli import main, seed_list
from deep.run.train import RunConfig, train
from deep.studies.study import RunSpec, parse_study
from deep.studies.sweep import EachRun, execute_group, pack, sweep

RTOL, ATOL = 1e-5, 1e-6  # measured: one update differs by <= ~0.03 of this (module docstring)


def filled_buffer(seed: int, rows: int = 400) -> ReplayBuffer:
    rng = np.random.default_rng(seed)
    buffer = ReplayBuffer(rows, OBS_DIM, ACTION_DIM, torch.device("cpu"))
    buffer.extend({
        "obs": rng.normal(size=(rows, OBS_DIM)), "action": rng.uniform(-1, 1, (rows, ACTION_DIM)),
        "reward": rng.uniform(size=rows), "cost": rng.uniform(size=rows) < 0.3,
        "next_obs": rng.normal(size=(rows, OBS_DIM)), "not_done": rng.uniform(size=rows) < 0.95,
    })  # fmt: skip
    return buffer


def member_parameters(learner: Learner, k: int) -> dict[str, torch.Tensor]:
    out = {f"{name}.{key}": t.clone() for name, net in learner.members[k]._asdict().items()
           for key, t in net.state_dict().items()}  # fmt: skip
    out["log_alphas"] = learner.log_alphas[k].detach().clone()
    return out


def tolerance_used(got: dict[str, torch.Tensor], expected: dict[str, torch.Tensor]) -> dict[str, float]:
    """Per tensor, the largest |got - expected| as a fraction of the tolerance (module docstring)."""
    out = {}
    for name, e in expected.items():
        bound = ATOL + RTOL * e.abs()
        out[name] = ((got[name] - e).abs() / bound).max().item()
    return out


@pytest.mark.parametrize("algo, fidelity", [("ramu", "paper"), ("safe", "paper"), ("ramu", "reference")])
def test_stacked_member_k_is_the_single_learner_with_seed_k(algo, fidelity):
    """Along 300 updates of a K = 3 stack, every 25th update of member k is the single learner's
    update from the same state (member k's checkpoint): the same random streams, the same parameters
    and metrics up to float32 reassociation (module docstring). With the same initialisation, exactly,
    that is the single run with seed k, update by update. A single learner fed the next member's batch
    instead must fall outside the tolerance."""
    hp, seeds, updates, every = small_hp(temperature_iterations=CONVERGED_SOLVE), (4, 0, 7), 300, 25
    if fidelity == "reference":  # the authors' learner: its host temperature solve sees each member alone
        hp, updates = hp.in_mode("reference"), 100
    buffers = [filled_buffer(s) for s in seeds]
    stacked = Learner(OBS_DIM, ACTION_DIM, target_spec(algo), hp, "cpu", seeds)
    singles = [Learner(OBS_DIM, ACTION_DIM, target_spec(algo), hp, "cpu", s) for s in seeds]
    controls = [Learner(OBS_DIM, ACTION_DIM, target_spec(algo), hp, "cpu", s) for s in seeds]
    for k, single in enumerate(singles):  # same initialisation, exactly
        for name, value in member_parameters(single, 0).items():
            assert torch.equal(value, member_parameters(stacked, k)[name]), name
    worst, identical, compared = 0.0, 0, 0
    for t in range(updates + 1):
        check = t % every == 0
        if check and t:
            for k, single in enumerate(singles):
                single.load_state_dict(stacked.state_dict(k))
        stacked.update([b.sample(hp.batch_size, g) for b, g in zip(buffers, stacked.generators)])
        if not check:
            continue
        for k, (single, buffer) in enumerate(zip(singles, buffers)):
            single.update([buffer.sample(hp.batch_size, single.generator)])
            assert torch.equal(stacked.generators[k].get_state(), single.generator.get_state())  # same streams
            expected, got = member_parameters(single, 0), member_parameters(stacked, k)
            used = tolerance_used(got, expected)
            assert max(used.values()) <= 1.0, f"update {t}, member {k}: {used}"
            worst = max(worst, *used.values())
            identical += sum(torch.equal(got[name], expected[name]) for name in expected)
            compared += len(expected)
            torch.testing.assert_close(stacked.metric_sums[k], single.metric_sums[0], rtol=RTOL, atol=ATOL)
            if t == 0:  # the control: member k's first update from the next member's data
                control = controls[k]
                control.update([buffers[(k + 1) % len(seeds)].sample(hp.batch_size, control.generator)])
                caught = max(tolerance_used(member_parameters(control, 0), got).values())
                assert caught > 10.0, f"member {k} fed another member's batch is within {caught:.2f} of the tolerance"
    print(f"{algo}, {updates} updates: largest parameter difference after one update {worst:.3f} of the "
          f"tolerance; {identical} of {compared} tensors bit-identical")  # fmt: skip
    # The members did train apart: the comparison is not between equal untouched networks.
    assert not torch.allclose(member_parameters(stacked, 0)["policy.net.output.bias"],
                              member_parameters(stacked, 1)["policy.net.output.bias"])  # fmt: skip


def test_policy_gradient_is_clipped_per_member():
    """One member's huge policy gradient must not shrink another member's step (per-seed clipping)."""
    from deep.agent.learner import clip_grad_norms_

    grads = [torch.tensor([[3.0, 4.0], [0.03, 0.04]]), torch.tensor([[[0.0]], [[0.0]]])]
    norms = clip_grad_norms_(grads, max_norm=0.5)
    torch.testing.assert_close(norms, torch.tensor([5.0, 0.05]))
    torch.testing.assert_close(grads[0][0], torch.tensor([0.3, 0.4]), atol=1e-6, rtol=1e-6)  # clipped to 0.5
    torch.testing.assert_close(grads[0][1], torch.tensor([0.03, 0.04]))  # below the bound: untouched


TINY = {"hidden": 16, "batch_size": 16, "action_samples": 4}


def tiny(seed: int, **overrides) -> RunConfig:
    fields = {"algo": "ramu", "steps": 300, "initial_steps": 100, "block": 50, "checkpoint_every": 100, "episode_steps": 50,
              "threads": 2, **TINY, **overrides}  # fmt: skip
    return RunConfig("cartpole_swingup", seed=seed, **fields)


def test_stacked_train_writes_single_run_directories_close_to_single_runs(tmp_path):
    seeds = (0, 1)
    dirs = [tmp_path / "stack" / f"seed{s}" for s in seeds]
    run = train([tiny(s) for s in seeds], dirs, progress=False)
    assert not run.failures
    for s, d in zip(seeds, dirs):
        single = train(tiny(s), tmp_path / f"single{s}", progress=False)
        config = json.loads((d / "config.json").read_text())
        assert config["seed"] == s and config["stacked_seeds"] == list(seeds)
        for name in ("episodes.csv", "blocks.csv", "checkpoint.pt", "policy.pt", "training.png"):
            assert (d / name).exists(), name
        # Same file format: the same keys and tensor shapes as the single run's checkpoint.
        a = torch.load(d / "checkpoint.pt", weights_only=True)
        b = torch.load(tmp_path / f"single{s}" / "checkpoint.pt", weights_only=True)
        assert shapes(a) == shapes(b)
        # The first 100 steps (before any update) are the same episodes, exactly; then close.
        got, expected = episodes(d), episodes(tmp_path / f"single{s}")
        assert len(got) == len(expected) == 6
        assert got[:2] == expected[:2]
        np.testing.assert_allclose(np.array(got)[:, 1:], np.array(expected)[:, 1:], rtol=1e-3, atol=1e-3)
        policy = single.learner.nets.policy.state_dict()
        for key, value in run.learner.members[seeds.index(s)].policy.state_dict().items():
            torch.testing.assert_close(value, policy[key], rtol=1e-3, atol=1e-4)


def shapes(tree, prefix=""):
    if isinstance(tree, dict):
        return {k: v for key, sub in tree.items() for k, v in shapes(sub, f"{prefix}/{key}").items()}
    if isinstance(tree, (list, tuple)) and tree and isinstance(tree[0], torch.Tensor):
        return {f"{prefix}/{i}": tuple(t.shape) for i, t in enumerate(tree)}
    return {prefix: tuple(tree.shape)} if isinstance(tree, torch.Tensor) else {prefix: type(tree).__name__}


def episodes(run_dir):
    with open(run_dir / "episodes.csv") as f:
        return [(int(r["episode"]), float(r["reward"]), float(r["cost"])) for r in csv.DictReader(f)]


def test_stacked_resume_is_bit_exact_and_a_member_resumes_alone(tmp_path):
    configs = [tiny(s, steps=350) for s in (2, 5)]
    full = train(configs, [tmp_path / "full" / f"seed{c.seed}" for c in configs], progress=False)

    def kill(step):
        if step == 250:  # checkpoint at 200; block 250's rows are written, then the process dies
            raise Killed

    killed = [tmp_path / "killed" / f"seed{c.seed}" for c in configs]
    with pytest.raises(Killed):
        train(configs, killed, on_block=kill, progress=False)
    resumed = train(configs, killed, resume=True, progress=False)
    for k in range(2):
        expected, got = member_parameters(full.learner, k), member_parameters(resumed.learner, k)
        for name in expected:
            assert torch.equal(expected[name], got[name]), name
        for log in ("episodes.csv", "blocks.csv"):
            assert rows_without_machine_columns(tmp_path / "full" / f"seed{configs[k].seed}" / log) == \
                rows_without_machine_columns(killed[k] / log)  # fmt: skip
    # One member of the stack, resumed alone from its (single-run format) checkpoint.
    alone = train(dataclasses.replace(RunConfig.load(killed[1]), steps=400), killed[1], resume=True, progress=False)
    assert alone.step == 400 and alone.learner.k == 1
    assert json.loads((killed[1] / "config.json").read_text())["stacked_seeds"] == [5]


class BrokenBandit(ContextualBandit):
    """ContextualBandit whose reward turns NaN after ``after`` steps (e.g. a simulator blowing up)."""

    def __init__(self, after: int) -> None:
        self.after, self.steps = after, 0

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        self.steps += 1
        return obs, float("nan") if self.steps > self.after else reward, terminated, truncated, info


def test_a_member_with_non_finite_numbers_fails_alone(tmp_path):
    configs = [tiny(s, steps=300) for s in (0, 1, 2)]
    dirs = [tmp_path / f"seed{c.seed}" for c in configs]
    run = train(configs, dirs, progress=False, env=[ContextualBandit(), BrokenBandit(after=120), ContextualBandit()])
    assert set(run.failures) == {1}
    error = json.loads((dirs[1] / "error.json").read_text())
    assert "non-finite" in error["error"] and "seed 1" in error["error"] and error["step"] == 150, error
    assert [int(r["step"]) for r in csv.DictReader(open(dirs[1] / "blocks.csv"))] == [100]  # nothing after
    assert torch.load(dirs[1] / "checkpoint.pt", weights_only=True)["collector"]["step"] == 100
    for k in (0, 2):  # the others finished, with finite numbers
        rows = list(csv.DictReader(open(dirs[k] / "blocks.csv")))
        assert int(rows[-1]["step"]) == 300 and not (dirs[k] / "error.json").exists()
        assert all(np.isfinite(float(r["critic_loss"])) for r in rows if r["critic_loss"])
        assert torch.load(dirs[k] / "policy.pt", weights_only=True)["step"] == 300


def test_cli_seeds_train_resume_and_evaluate(tmp_path, capsys):
    out = tmp_path / "runs"
    small = ["--steps", "100", "--initial-steps", "50", "--block", "50", "--checkpoint-every", "50",
             "--episode-steps", "50", "--hidden", "16", "--batch-size", "16", "--action-samples", "4"]  # fmt: skip
    assert main(["train", "cartpole_swingup", "--seeds", "0-1", "--out", str(out), "--no-progress", *small]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["seed0", "seed1"]
    assert main(["train", "--resume", str(out), "--steps", "150", "--no-progress"]) == 0
    for s in (0, 1):
        assert torch.load(out / f"seed{s}" / "policy.pt", weights_only=True)["step"] == 150
    assert main(["evaluate", str(out / "seed1"), "--episodes", "1", "--grid", "2", "--max-steps", "20",
                 "--no-progress"]) == 0  # fmt: skip
    assert (out / "seed1" / "eval" / "evaluation.csv").exists()
    with pytest.raises(SystemExit):
        main(["train", "cartpole_swingup", "--seed", "1", "--seeds", "0,1", "--out", str(tmp_path / "x")])
    assert "--seed or --seeds" in capsys.readouterr().err


def test_seed_lists():
    assert seed_list("0,1,2") == [0, 1, 2] and seed_list("0-4") == [0, 1, 2, 3, 4] and seed_list("0-1,7") == [0, 1, 7]
    import argparse

    for bad in ("", "a", "1,1", "3-1", "-1"):
        with pytest.raises(argparse.ArgumentTypeError):
            seed_list(bad)


def test_stacking_refuses_runs_that_differ_in_more_than_the_seed():
    with pytest.raises(ValueError, match="differ only by seed; seed 1 differs in hidden"):
        train([tiny(0), tiny(1, hidden=8)], ["a", "b"], progress=False)
    with pytest.raises(ValueError, match="adv trains one seed per process"):
        train([tiny(0, algo="adv"), tiny(1, algo="adv")], ["a", "b"], progress=False)


# --- sweeps pack seeds ---------------------------------------------------------------------------
def spec(algo: str, seed: int, steps: int = 10) -> RunSpec:
    return RunSpec(f"t__{algo}__seed{seed}", {"task": "cartpole_swingup", "algo": algo, "seed": seed, "steps": steps},
                   {})  # fmt: skip


def test_pack_groups_runs_that_differ_only_by_seed():
    runs = [spec("safe", s) for s in range(5)] + [spec("ramu", 0), spec("adv", 0), spec("adv", 1), spec("ramu", 1)]
    groups = pack(runs, 2, steps=lambda s: 0)
    assert [[r.run_id for r in g] for g in groups] == [
        ["t__safe__seed0", "t__safe__seed1"], ["t__safe__seed2", "t__safe__seed3"], ["t__safe__seed4"],
        ["t__ramu__seed0", "t__ramu__seed1"], ["t__adv__seed0"], ["t__adv__seed1"],
    ]  # fmt: skip
    # Other settings (steps) or checkpoints at other steps never share a process.
    assert len(pack([spec("safe", 0), spec("safe", 1, steps=20)], 5, steps=lambda s: 0)) == 2
    assert len(pack([spec("safe", 0), spec("safe", 1)], 5, steps=lambda s: 100 * s.seed)) == 2
    assert len(pack(runs, 1, steps=lambda s: 0)) == len(runs)


def fails_for_seed_1(spec, run_dir, resume, device):
    if spec.seed == 1:
        raise RuntimeError("boom: seed 1")
    (run_dir / "result.txt").write_text("ok")


def test_a_failing_run_of_a_group_fails_alone(tmp_path):
    group = [spec("safe", s) for s in range(3)]
    outcomes = execute_group(group, [tmp_path / s.run_id for s in group], EachRun(fails_for_seed_1))
    assert [o.status for o in outcomes] == ["done", "failed", "done"] and "boom: seed 1" in outcomes[1].error
    done = json.loads((tmp_path / "t__safe__seed0" / "done.json").read_text())
    assert done["stacked_with"] == [s.run_id for s in group]


def test_real_sweep_packs_seeds_into_one_process(tmp_path):
    study = parse_study({
        "tasks": ["cartpole_swingup"], "algos": ["safe"], "seeds": 2, "steps": 150,
        "train": {"initial_steps": 100, "block": 50, "checkpoint_every": 100, "episode_steps": 50, **TINY},
        "evaluate": {"episodes": 1, "grid": 2, "max_steps": 20}, "resources": {"seeds_per_process": 2},
    })  # fmt: skip
    outcomes = sweep(study, tmp_path, workers=0, progress=False)
    assert [o.status for o in outcomes] == ["done", "done"]
    for s in study.runs():
        run_dir = tmp_path / "runs" / s.run_id
        assert json.loads((run_dir / "config.json").read_text())["stacked_seeds"] == [0, 1]
        assert (run_dir / "eval" / "evaluation.csv").exists() and not (run_dir / "checkpoint.pt").exists()
    from deep.studies.report import report

    written = report([tmp_path])  # the report reads a packed sweep unchanged
    assert written["runs"] == 2 and (tmp_path / "report" / "summary.md").exists()


def test_seeds_per_process_from_the_study_and_the_flag(tmp_path, capsys):
    from deep.studies.sweep import main as sweep_main

    study = tmp_path / "s.toml"
    study.write_text('tasks = ["cartpole_swingup"]\nalgos = ["safe"]\nseeds = 2\nsteps = 10\n'
                     '[resources]\nseeds_per_process = 2\n')  # fmt: skip
    assert parse_study({"tasks": ["cartpole_swingup"], "algos": ["safe"]}).resources.seeds_per_process == 1
    import argparse

    from deep.studies.sweep import add_arguments, study_from_args

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert study_from_args(parser.parse_args([str(study), "--out", "x"])).resources.seeds_per_process == 2
    flagged = study_from_args(parser.parse_args([str(study), "--out", "x", "--seeds-per-process", "5"]))
    assert flagged.resources.seeds_per_process == 5
    with pytest.raises(SystemExit):
        sweep_main([str(study), "--out", str(tmp_path / "o"), "--seeds-per-process", "0"])
    assert "seeds_per_process must be >= 1, got 0" in capsys.readouterr().err
