"""Training loop end to end: learning, exact resume, CLI messages, evaluation outputs."""

from __future__ import annotations

import csv
import dataclasses
import json
import re
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch

from deep import cli
from deep.cli import main
from deep.config import EvalSettings, Hyperparameters
from deep.run.train import MACHINE_FIELDS, Run, RunConfig, train


class ContextualBandit(gym.Env):
    """A fast one-step task: observe s ~ U[-1, 1]^2, reward 1 - |a - s_0|, cost 1 if a > 0.5.

    The initial policy (a ~ N(0, 0.3)) earns about 0.44 per episode; a = s_0 earns 1.
    """

    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.obs = self.np_random.uniform(-1, 1, 2).astype(np.float32)
        return self.obs, {}

    def step(self, action):
        a = float(action[0])
        return self.obs, 1.0 - abs(a - float(self.obs[0])), True, False, {"cost": float(a > 0.5)}


def episode_rewards(run_dir):
    with open(run_dir / "episodes.csv") as f:
        return np.array([float(r["reward"]) for r in csv.DictReader(f)])


def test_short_training_improves_return():
    """Default CI variant: the full loop (schedule, normalisers, buffer, critics, CRPO + MPO) learns a
    contextual bandit in 1,000 updates. Faster target averaging and learning rate (tau 0.05, lr 1e-3)
    make 1,000 updates enough; the paper's values need ~10x more (see the slow cartpole twin)."""
    config = RunConfig("cartpole_swingup", algo="safe", steps=1500, initial_steps=500, block=250, seed=0,
                       threads=2)  # fmt: skip
    hp = Hyperparameters(hidden=32, batch_size=64, action_samples=10, learning_rate=1e-3, tau=0.05)
    run = Run(config, ContextualBandit(), hp)
    rewards = []
    while run.step < config.steps:
        ((episodes, _),) = run.run_block(None)
        rewards += [e.reward for e in episodes]
    rewards = np.array(rewards)
    initial, final = rewards[:500].mean(), rewards[-250:].mean()
    assert initial < 0.5
    assert final > initial + 0.1, (initial, final)


@pytest.mark.slow
def test_cartpole_training_improves_return(tmp_path):
    """Slow twin (~3 min on 2 cores): RAMU on the real cartpole_swingup, paper hyperparameters
    except the quick-run network/batch knobs, 3 seeds stacked in one process: the return rises well
    above the initial policy's. One seed's 10,000 steps are too few to judge alone (CRPO's early phase
    with the pessimistic E-step: float-level differences, e.g. from another BLAS call order, move
    seed 0's last two episodes between ~20 and ~55). Measured (2026-12-15): the mean over the seeds of
    the last 4 episodes exceeds that of the first 2 by 61 (per seed 30, 96, 56); the bound is 25."""
    configs = [RunConfig("cartpole_swingup", algo="ramu", steps=10_000, initial_steps=2_000, block=1_000,
                         checkpoint_every=10**6, seed=seed, hidden=64, batch_size=64, action_samples=10,
                         threads=2) for seed in (0, 1, 2)]  # fmt: skip
    run_dirs = [tmp_path / f"seed{c.seed}" for c in configs]
    train(configs, run_dirs, progress=False)
    rewards = np.array([episode_rewards(d) for d in run_dirs])  # (seeds, episodes)
    assert rewards[:, -4:].mean() > rewards[:, :2].mean() + 25.0, rewards


class Killed(Exception):
    pass


def final_parameters(run) -> dict[str, torch.Tensor]:
    out = {}
    for name, net in run.learner.nets._asdict().items():
        out.update({f"{name}.{k}": v.clone() for k, v in net.state_dict().items()})
    out["log_alphas"] = run.learner.log_alphas.detach().clone()
    return out


def rows_without_machine_columns(path):
    """A log's rows without the columns that measure the machine (deep.run.train.MACHINE_FIELDS)."""
    with open(path) as f:
        return [{k: v for k, v in r.items() if k not in MACHINE_FIELDS} for r in csv.DictReader(f)]


@pytest.mark.parametrize(
    "compile, precision, fidelity",
    [(False, "fp32", "paper"), (False, "bf16", "paper"), (False, "fp32", "reference"),
     pytest.param(True, "fp32", "paper", marks=pytest.mark.slow),
     pytest.param(True, "bf16", "paper", marks=pytest.mark.slow),
     pytest.param(True, "fp32", "reference", marks=pytest.mark.slow)],
)  # fmt: skip
def test_resume_after_kill_matches_uninterrupted_run(tmp_path, compile, precision, fidelity):
    """Also with --compile (slow: compiles the update), in bf16 and in the reference learner (its
    host temperature solve, Keras Adam and episode statistics included): each setting is as
    deterministic across a checkpoint as the eager float32 update."""
    config = RunConfig("cartpole_swingup", algo="ramu", steps=350, initial_steps=100, block=50,
                       checkpoint_every=100, seed=3, episode_steps=50, hidden=32, batch_size=32,
                       action_samples=8, threads=2, compile=compile, precision=precision,
                       fidelity=fidelity)  # fmt: skip
    full = train(config, tmp_path / "full", progress=False)

    def kill(step):
        if step == 250:  # checkpoint at 200; block 250's rows are written, then the process dies
            raise Killed

    with pytest.raises(Killed):
        train(config, tmp_path / "killed", on_block=kill, progress=False)
    resumed = train(config, tmp_path / "killed", resume=True, progress=False)

    expected, got = final_parameters(full), final_parameters(resumed)
    assert expected.keys() == got.keys()
    for k in expected:
        assert torch.equal(expected[k], got[k]), k
    for log in ("episodes.csv", "blocks.csv"):
        assert rows_without_machine_columns(tmp_path / "full" / log) == rows_without_machine_columns(tmp_path / "killed" / log)
    # The run can be extended from its final checkpoint.
    longer = train(dataclasses.replace(config, steps=400), tmp_path / "killed", resume=True, progress=False)
    assert longer.step == 400


def test_blocks_csv_times_every_phase_of_a_block(tmp_path):
    """blocks.csv's machine columns add up: the rates are the counts over the phases' seconds, the time
    spent after a block (here a 0.2 s on_block) is the next row's between_blocks_s, and the rows' wall
    times advance by at least the three phases; an eager run compiles nothing."""
    import time

    config = RunConfig("cartpole_swingup", algo="safe", steps=300, initial_steps=100, block=50,
                       checkpoint_every=100, seed=0, episode_steps=50, hidden=16, batch_size=16,
                       action_samples=4, threads=1)  # fmt: skip
    train(config, tmp_path, on_block=lambda step: time.sleep(0.2), progress=False)
    with open(tmp_path / "blocks.csv") as f:
        rows = list(csv.DictReader(f))
    assert set(MACHINE_FIELDS) <= set(rows[0]) and len(rows) == 5
    for previous, row in zip(rows, rows[1:]):
        updates, update_s = int(row["updates"]), float(row["update_s"])
        assert float(row["updates_per_s"]) == pytest.approx(updates / update_s, rel=1e-9)
        assert float(row["collect_steps_per_s"]) == pytest.approx(config.block / float(row["collect_s"]), rel=1e-9)
        assert 0.2 <= float(row["between_blocks_s"]) < 5.0
        phases = float(row["collect_s"]) + update_s + float(row["between_blocks_s"])
        assert float(row["wall_time"]) - float(previous["wall_time"]) >= phases - 1e-3
        assert row["compiles"] == rows[0]["compiles"]
        assert float(row["rss_mb"]) > 0 and int(row["minor_faults"]) >= 0 and float(row["gc_s"]) >= 0
        assert 0.0 <= float(row["steal_share"]) <= 1.0


def test_cli_train_then_evaluate(tmp_path, capsys):
    run = tmp_path / "run"
    main(["train", "cartpole_swingup", "--algo", "ramu", "--risk-cost", "cvar:0.5", "--steps", "300",
          "--initial-steps", "200", "--block", "100", "--hidden", "32", "--batch-size", "32",
          "--action-samples", "8", "--episode-steps", "100", "--checkpoint-every", "100", "--out", str(run),
          "--no-progress"])  # fmt: skip
    config = RunConfig.load(run)
    assert config.risk_cost == "cvar:0.5" and config.steps == 300
    for name in ("config.json", "episodes.csv", "blocks.csv", "checkpoint.pt", "policy.pt"):
        assert (run / name).exists(), name
    main(["evaluate", str(run), "--grid", "3", "--episodes", "2", "--max-steps", "50", "--no-progress"])
    with open(run / "eval" / "evaluation.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 6
    assert sorted({float(r["value"]) for r in rows}) == [0.75, 1.0, 1.25]
    assert all(int(r["length"]) == 50 for r in rows)
    png = (run / "eval" / "evaluation.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    "argv, message",
    [
        (["train", "cartpole_swingup"], "--out"),
        (["train", "no_such_task", "--out", "x"], "invalid choice"),
        (["train", "cartpole_swingup", "--algo", "ppo", "--out", "x"], "invalid choice"),
        (["train", "cartpole_swingup", "--risk-reward", "wang:-1", "--out", "x"], "eta"),
        (["train", "cartpole_swingup", "--risk-cost", "nope:1", "--out", "x"], "unknown distortion"),
        (["train", "cartpole_swingup", "--algo", "safe", "--risk-cost", "wang:1", "--out", "x"], "--algo ramu only"),
        (["train", "cartpole_swingup", "--eps", "0.7", "--out", "x"], "--eps"),
        (["train", "cartpole_swingup", "--samples", "0", "--out", "x"], "--samples"),
        (["train", "cartpole_swingup", "--steps", "abc", "--out", "x"], "invalid int"),
        (["train", "cartpole_swingup", "--safety-coeff", "1.5", "--out", "x"], "--safety-coeff"),
        (["train", "cartpole_swingup", "--device", "tpu", "--out", "x"], "--device"),
        (["train", "cartpole_swingup", "--episode-steps", "2000", "--out", "x"], "--episode-steps"),
        (["train", "cartpole_swingup", "--action-samples", "1", "--out", "x"], "--action-samples"),
        (["train", "cartpole_swingup", "--learning-rate", "0", "--out", "x"], "--learning-rate"),
        (["train", "cartpole_swingup", "--learning-rate", "nan", "--out", "x"], "--learning-rate"),
        (["train", "cartpole_swingup", "--tau", "0", "--out", "x"], "--tau"),
        (["train", "cartpole_swingup", "--tau", "1.5", "--out", "x"], "--tau"),
        (["train", "cartpole_swingup", "--init-log-alpha-std", "inf", "--out", "x"], "--init-log-alpha-std"),
        (["train", "--resume", "does/not/exist"], "no checkpoint.pt"),
        (["evaluate", "does/not/exist"], "not a run directory"),
        (["evaluate", "does/not/exist", "--grid", "0"], "--grid"),
        # baselines: RAMU-only flags are refused, and --resume reuses the saved algorithm
        (["train", "walker_walk", "--algo", "dr", "--risk-cost", "cvar:0.5", "--out", "x"], "--algo ramu only"),
        (["train", "walker_walk", "--algo", "adv", "--eps", "0.2", "--out", "x"], "--eps/--samples apply"),
        (["train", "walker_walk", "--algo", "dr-ood", "--samples", "3", "--out", "x"], "--eps/--samples apply"),
        (["train", "walker_walk", "--algo", "domain-randomization", "--out", "x"], "invalid choice"),
        (["train", "--resume", "x", "--algo", "adv"], "--algo"),
        (["train", "cartpole_swingup", "--precision", "fp16", "--out", "x"], "invalid choice"),
        (["train", "cartpole_swingup", "--estep-critic", "min", "--out", "x"], "invalid choice"),
        (["train", "--resume", "x", "--precision", "bf16"], "--precision"),
        (["train", "--resume", "x", "--tau", "0.02"], "--tau"),
        (["train", "cartpole_swingup", "--seed", "-1", "--out", "x"], "--seed"),
    ],
)
def test_bad_flags_give_clear_messages(argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err, err


@pytest.mark.parametrize("field, value, message", [
    ("steps", 2.5, "--steps must be an int, got 2.5"), ("hidden", 32.0, "--hidden must be an int"),
    ("buffer_size", 1e6, "--buffer-size must be an int"), ("seed", True, "--seed must be an int, got True (bool)"),
    ("compile", "false", "--compile must be a bool, got 'false'"), ("tensorboard", "no", "--tensorboard must be a bool"),
    ("eps", "0.1", "--eps must be a float"), ("device", "cuda:abc", "--device must be cpu, cuda or cuda:N"),
])  # fmt: skip
def test_the_python_api_gets_the_cli_type_checks(field, value, message):
    """RunConfig.validate refuses by name what the CLI's argument types refuse (a float step count, a
    string for a boolean, a bool for a seed); None stays allowed where the field is optional."""
    with pytest.raises(ValueError, match=re.escape(message)):
        RunConfig("cartpole_swingup", **{field: value}).validate()
    RunConfig("cartpole_swingup", threads=None, safety_coeff=None, learning_rate=1).validate()
    with pytest.raises(ValueError, match="--episodes must be an int"):
        EvalSettings(episodes=2.0).validate()


def test_resume_refuses_every_flag_that_would_change_the_run(tmp_path, capsys):
    """The flags that were silently ignored on --resume are refused, each named; nothing is written."""
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps(RunConfig("cartpole_swingup").record()))
    (run / "checkpoint.pt").write_bytes(b"")
    before = sorted(p.name for p in run.iterdir())
    with pytest.raises(SystemExit) as exit_info:
        main(["train", "--resume", str(run), "--tau", "0.02", "--hidden", "64", "--learning-rate", "3e-4",
              "--batch-size", "32", "--fidelity", "reference", "--risk-weighting", "unsorted-2023", "--threads", "1"])  # fmt: skip
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert all(flag in err for flag in ("--tau", "--hidden", "--learning-rate", "--batch-size", "--fidelity",
                                        "--risk-weighting")), err  # fmt: skip
    assert "--threads" not in err and "Traceback" not in err
    assert sorted(p.name for p in run.iterdir()) == before


def test_resume_honours_process_flags_and_steps(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    original = RunConfig("cartpole_swingup", algo="safe", steps=2000, hidden=32)
    (run / "config.json").write_text(json.dumps(original.record()))
    (run / "checkpoint.pt").write_bytes(b"")
    parser = cli._parser()
    args = parser.parse_args(["train", "--resume", str(run), "--threads", "1", "--steps", "4000", "--tensorboard"])
    (config,), dirs, resume = cli._train_config(args, parser)
    assert resume and dirs == [run]
    assert config == dataclasses.replace(original, threads=1, steps=4000, tensorboard=True)


def test_resume_refuses_steps_below_the_runs_length(tmp_path, monkeypatch):
    """A 2,000-step run killed after its step-1,000 checkpoint: --steps 1100 would end it shorter than
    it was started to be (and unlike the uninterrupted run), so it is refused; its own length is not."""
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps(RunConfig("cartpole_swingup", algo="safe", steps=2000).record()))
    (run / "checkpoint.pt").write_bytes(b"")
    monkeypatch.setattr(cli.sweep, "checkpoint_step", lambda d: 1000)
    parser = cli._parser()
    with pytest.raises(ValueError, match="is a run of 2000 steps; a resume can only extend a run"):
        cli._train_config(parser.parse_args(["train", "--resume", str(run), "--steps", "1100"]), parser)
    (config,), _, _ = cli._train_config(parser.parse_args(["train", "--resume", str(run), "--steps", "2000"]), parser)
    assert config.steps == 2000


def test_new_run_takes_every_unset_flag_from_run_config():
    """One source of defaults: a bare command line gives no field, so RunConfig's defaults apply."""
    parser = cli._parser()
    args = parser.parse_args(["train", "cartpole_swingup", "--out", "x"])
    assert cli.given_fields(args) == {"task": "cartpole_swingup"}
    (config,), _, _ = cli._train_config(args, parser)
    assert config == RunConfig("cartpole_swingup")


def test_existing_run_directory_needs_resume(tmp_path, capsys):
    (tmp_path / "checkpoint.pt").write_bytes(b"")
    with pytest.raises(SystemExit):
        main(["train", "cartpole_swingup", "--out", str(tmp_path)])
    assert "--resume" in capsys.readouterr().err


@pytest.mark.parametrize("fidelity, members", [("reference", 1), pytest.param("paper", 2, marks=pytest.mark.slow)])
def test_compiled_steps_equal_the_eager_steps(fidelity, members):
    """Compiled on the CPU, each optimisation step is one graph (gradients by torch.func, clipping,
    Adam, Polyak: ``fused_step``): after 3 updates it holds the eager learner's parameters, duals,
    Adam moments and metrics up to float reassociation, in reference mode (its two steps around the
    host temperature solve, Keras Adam) and with stacked members (``vmap`` inside the gradient; slow:
    another compile; the short twin is the paper-mode K = 1 test below)."""
    from test_deep_helpers import random_batch, small_hp

    from deep.agent.learner import Learner
    from deep.agent.update import target_spec

    hp = small_hp(temperature_iterations=40).in_mode(fidelity)
    learners = [Learner(3, 2, target_spec("ramu"), hp, "cpu", seeds=range(members), compile=c) for c in (False, True)]
    assert learners[1].fused and not learners[0].fused
    for step in range(3):
        for learner in learners:
            learner.update([random_batch(16, seed=10 * step + k) for k in range(members)])
    eager, compiled = learners
    for name, a in eager.params.items():
        torch.testing.assert_close(a, compiled.params[name], rtol=1e-4, atol=1e-5, msg=name)
    torch.testing.assert_close(eager.log_alphas, compiled.log_alphas)
    for phase, names in eager.trainable.items():  # every stepped tensor's Adam state: critics, policy, duals
        for name, p, q in zip(names, eager.trainable_tensors(phase), compiled.trainable_tensors(phase)):
            for key in ("exp_avg", "exp_avg_sq", "step"):  # to 1e-4 of each moment's largest entry
                a, b = eager.optimizer.state[p][key], compiled.optimizer.state[q][key]
                torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-4 * a.abs().max().item(), msg=f"{name} {key}")
    torch.testing.assert_close(eager.metric_sums, compiled.metric_sums, rtol=1e-4, atol=1e-5)
    fresh = Learner(3, 2, target_spec("ramu"), hp, "cpu", seeds=range(members))
    for name in ("critics.net.output.bias", "policy.net.output.bias", "target_critics.net.output.bias"):
        assert not torch.allclose(fresh.params[name], eager.params[name]), name  # the steps did move them


@pytest.mark.parametrize("estep_critic", ["pessimistic", pytest.param("first", marks=pytest.mark.slow)])
def test_compiled_update_equals_the_eager_update(estep_critic):
    """--compile runs the same ``losses`` through torch.compile: after 3 RAMU updates on the same batches
    both learners hold the same parameters and duals up to float reassociation.

    40 temperature iterations: the first update's solve starts cold (log eta = 0) and with the default
    20 it is only just converged on this tiny problem, so a rounding difference between eager and
    compiled E-step values can stop the two solves at points 3e-4 apart in log eta (measured, with
    pessimistic twins), which the M-step then carries into the policy (4e-5 in a weight). Converged
    solves agree to ~1e-7, which is what this test is about. Dynamo unrolls the solve loop, so the
    compile takes most of the time (measured ~100 s per variant on a Zen 2 guest): CI compiles the
    default E-step critic; "first" (another graph of the same code) is marked slow.
    """
    from test_deep_helpers import random_batch, small_hp

    from deep.agent.learner import Learner
    from deep.agent.update import target_spec

    hp = small_hp(estep_critic=estep_critic, temperature_iterations=40)
    learners = [Learner(3, 2, target_spec("ramu"), hp, "cpu", seeds=0, compile=c) for c in (False, True)]
    assert learners[1].losses is not learners[0].losses
    for step in range(3):
        for learner in learners:
            learner.update([random_batch(16, seed=step)])
    eager, compiled = learners
    for (name, a), (_, b) in zip(eager.nets.critics.named_parameters(), compiled.nets.critics.named_parameters()):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5, msg=name)
    for (name, a), (_, b) in zip(eager.nets.policy.named_parameters(), compiled.nets.policy.named_parameters()):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5, msg=name)
    torch.testing.assert_close(eager.log_alphas, compiled.log_alphas)
    torch.testing.assert_close(eager.log_temperatures, compiled.log_temperatures, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(eager.metric_sums, compiled.metric_sums, rtol=1e-4, atol=1e-5)
    # The parameters did move: the comparison is not between two untouched initialisations.
    fresh = Learner(3, 2, target_spec("ramu"), hp, "cpu", seeds=0)
    assert not torch.allclose(fresh.nets.critics.net.output.bias, eager.nets.critics.net.output.bias)


@pytest.mark.parametrize(
    "flags, field, value, default",
    [(["--compile"], "compile", True, False), (["--tensorboard"], "tensorboard", True, False),
     (["--precision", "bf16"], "precision", "bf16", "fp32"),
     (["--estep-critic", "first"], "estep_critic", "first", "pessimistic"),
     (["--learning-rate", "3e-4"], "learning_rate", 3e-4, 1e-4), (["--tau", "0.02"], "tau", 0.02, 5e-3),
     (["--init-log-alpha-std", "1"], "init_log_alpha_std", 1.0, 1000.0),
     (["--fidelity", "reference"], "fidelity", "reference", "paper"),
     (["--risk-weighting", "unsorted-2023"], "risk_weighting", "unsorted-2023", "sorted")],
)  # fmt: skip
def test_train_flags_reach_the_config(tmp_path, monkeypatch, flags, field, value, default):
    seen = {}
    def fake_train(configs, run_dirs, **kw):
        seen["config"] = configs[0]
        return SimpleNamespace(failures={})

    monkeypatch.setattr("deep.run.train.train", fake_train)
    assert main(["train", "cartpole_swingup", *flags, "--out", str(tmp_path / "a"), "--no-progress"]) == 0
    assert getattr(seen.pop("config"), field) == value
    assert main(["train", "cartpole_swingup", "--out", str(tmp_path / "b"), "--no-progress"]) == 0
    assert getattr(seen.pop("config"), field) == default


def test_learning_rate_reaches_the_policy_and_critic_optimizers():
    from deep.agent.learner import Learner
    from deep.agent.update import target_spec

    hp = RunConfig("cartpole_swingup", algo="mpo", hidden=16, learning_rate=3e-4).hyperparameters()
    learner = Learner(3, 1, target_spec("mpo"), hp, "cpu", seeds=0)
    lrs = [g["lr"] for g in learner.optimizer.param_groups]
    assert lrs[:2] == [3e-4, 3e-4] and lrs[2] == hp.dual_learning_rate  # critics, policy; duals unchanged


def test_tau_and_initial_covariance_multiplier_reach_the_learner():
    """--tau sets the Polyak rate: after one update every target moved by exactly tau of the gap
    to its updated online network; --init-log-alpha-std sets the covariance-KL multiplier's raw start."""
    from deep.agent.learner import Learner
    from deep.agent.replay import Batch
    from deep.agent.update import target_spec

    hp = RunConfig("cartpole_swingup", algo="mpo", hidden=16, tau=0.25, init_log_alpha_std=2.0).hyperparameters()
    learner = Learner(3, 1, target_spec("mpo"), hp, "cpu", seeds=0)
    assert torch.equal(learner.log_alphas[0, 1].detach(), torch.full((1,), 2.0))
    names = [n for n in learner.params if n.startswith("target_")]
    targets = [learner.params[n] for n in names]
    online = [learner.params[n.removeprefix("target_")] for n in names]
    before = [t.detach().clone() for t in targets]
    gen = torch.Generator().manual_seed(0)
    b = hp.batch_size
    obs, action = torch.randn(b, 3, generator=gen), torch.rand(b, 1, generator=gen) * 2 - 1
    learner.update([Batch(obs, action, torch.rand(b, generator=gen), torch.zeros(b), obs + 0.1, torch.ones(b))])
    for target, net, old in zip(targets, online, before):  # target' = old + tau (online' - old)
        torch.testing.assert_close(target, old + 0.25 * (net.detach() - old), rtol=1e-5, atol=1e-6)
    assert any(not torch.equal(t, o) for t, o in zip(targets, before))  # the targets did move


class Exploit:
    """A pickled object whose unpickling would run code (here: create a marker file)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_resume_refuses_a_checkpoint_holding_a_foreign_object(tmp_path, capsys):
    """Checkpoints load with weights_only=True: a run directory from elsewhere cannot run code."""
    config = RunConfig("cartpole_swingup", algo="safe", steps=100, initial_steps=100, block=50,
                       checkpoint_every=100, episode_steps=50, hidden=16, batch_size=16, action_samples=4)  # fmt: skip
    train(config, tmp_path, progress=False)
    state = torch.load(tmp_path / "checkpoint.pt", weights_only=True)  # ours loads safely
    marker = tmp_path / "pwned"
    state["extra"] = Exploit(marker)
    torch.save(state, tmp_path / "checkpoint.pt")
    with pytest.raises(SystemExit) as exit_info:
        main(["train", "--resume", str(tmp_path), "--no-progress"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "checkpoint.pt: refusing to load" in err and "weights_only" in err and "Traceback" not in err, err
    assert not marker.exists()  # the object's code never ran
