"""The sweep driver: skip finished runs, resume killed ones, report failures without stopping, and the
Ray backend producing the same files as the local one."""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from deep.io import utc
from deep.run import hardware, rundir
from deep.run.train import MACHINE_FIELDS, train
from deep.studies.study import Resources, load_study, parse_study
from deep.studies.sweep import (
    DONE_FILE,
    ERROR_FILE,
    EVAL_DIR,
    SPEC_FILE,
    EachRun,
    Placement,
    append_part,
    execute_group,
    main,
    plan_placement,
    read_parts,
    run_dir_of,
    sweep,
    train_and_evaluate,
)

# Real training small enough for CI: one checkpoint at 1,000 steps (checkpoints fall on episode ends),
# then 100 updates of tiny networks; evaluation on 3 test environments x 1 episode of 50 steps.
TINY_TRAIN = {"initial_steps": 1000, "block": 100, "checkpoint_every": 1000, "buffer_size": 1100,
              "hidden": 16, "batch_size": 16, "action_samples": 4}  # fmt: skip
TINY_EVAL = {"episodes": 1, "grid": 3, "max_steps": 50}


def tiny_smoke(**fields):
    """The shipped smoke study with CI-sized settings."""
    return load_study("smoke").with_settings(train=TINY_TRAIN, evaluate=TINY_EVAL, steps=1100, **fields)


# --- a fake runner: behaviour chosen by algorithm, every call logged in the run dir ---------------
FAKE = {"tasks": ["cartpole_swingup"], "algos": ["safe", "ramu", "dr", "adv"], "seeds": [0], "steps": 10}


def calls(run_dir: Path) -> list[str]:
    path = run_dir / "calls.txt"
    return path.read_text().split() if path.exists() else []


def fake_runner(spec, run_dir, resume, device):
    """safe/ramu succeed; dr raises; adv is killed (SIGKILL) after its first checkpoint, then resumes."""
    with open(run_dir / "calls.txt", "a") as f:
        f.write(f"resume={resume}\n")
    if spec.algo == "dr":
        raise RuntimeError("boom: the learner failed")
    if spec.algo == "adv" and not resume:
        (run_dir / "checkpoint.pt").write_text("half-way")
        os.kill(os.getpid(), signal.SIGKILL)
    (run_dir / "result.txt").write_text("resumed" if resume else "fresh")


def never_called(spec, run_dir, resume, device):
    raise AssertionError(f"{spec.run_id} was run again")


def by_id(outcomes):
    return {o.run_id.split("__")[1]: o for o in outcomes}


def test_failures_are_reported_killed_runs_resume_and_finished_runs_are_skipped(tmp_path):
    study = parse_study(FAKE)
    first = by_id(sweep(study, tmp_path, workers=2, runner=EachRun(fake_runner), progress=False))
    assert {k: o.status for k, o in first.items()} == {
        "safe": "done",
        "ramu": "done",
        "dr": "failed",
        "adv": "failed",
    }
    assert "boom: the learner failed" in first["dr"].error
    assert "exit code -9" in first["adv"].error
    runs = {r.algo: run_dir_of(tmp_path, r) for r in study.runs()}
    for algo in ("dr", "adv"):
        assert json.loads((runs[algo] / ERROR_FILE).read_text())["error"] == first[algo].error
        assert not (runs[algo] / DONE_FILE).exists()
    for algo in ("safe", "ramu"):  # the others were not stopped
        assert (runs[algo] / DONE_FILE).exists() and calls(runs[algo]) == ["resume=False"]

    second = by_id(sweep(study, tmp_path, workers=2, runner=EachRun(fake_runner), progress=False))
    assert {k: o.status for k, o in second.items()} == {
        "safe": "skipped",
        "ramu": "skipped",
        "dr": "failed",
        "adv": "done",
    }
    assert calls(runs["safe"]) == ["resume=False"]  # finished: no second call
    assert calls(runs["adv"]) == ["resume=False", "resume=True"]  # killed: resumed once, not restarted
    assert (runs["adv"] / "result.txt").read_text() == "resumed" and not (runs["adv"] / ERROR_FILE).exists()
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == sorted(r.run_id for r in study.runs())

    finished = [r.run_id for r in study.runs() if r.algo != "dr"]
    third = sweep(study, tmp_path, workers=0, runner=EachRun(never_called), only=finished, progress=False)
    assert [o.status for o in third] == ["skipped"] * 3


def test_every_part_is_logged_and_a_killed_part_is_closed_at_its_last_write(tmp_path):
    """parts.csv: a start and an end row for each sweep that had runs to do, with the code's commit and
    the CPU; a part that died (only its start row) is closed by the next one with a ``killed`` row at
    the last time a file of the runs was written."""
    study = parse_study(FAKE | {"algos": ["safe", "dr"]})  # dr fails every time: each sweep has work
    sweep(study, tmp_path, workers=0, runner=EachRun(fake_runner), progress=False)
    (start, end) = read_parts(tmp_path)
    assert (start["event"], end["event"]) == ("start", "end")
    assert start["commit"] == end["commit"] == (rundir.source_commit() or "")
    assert start["cpu"] == end["cpu"] == hardware.cpu()[0] and end["start_utc"] == start["start_utc"]
    assert end["outcome"] == "finished: done 1, skipped 0, failed 1" and int(end["wall_s"]) >= 0
    assert end["end_utc"] >= start["start_utc"]

    died = 1_700_000_000  # a part that started then, wrote its last file 600 s later, and was killed
    append_part(tmp_path, {"event": "start", "commit": "abc1234", "start_utc": utc(died), "cpu": "X"})
    for path in (tmp_path / "runs").rglob("*"):
        os.utime(path, (died + 600, died + 600))
    sweep(study, tmp_path, workers=0, runner=EachRun(fake_runner), progress=False)
    rows = read_parts(tmp_path)
    assert [r["event"] for r in rows] == ["start", "end", "start", "killed", "start", "end"]
    assert rows[3] == {"event": "killed", "commit": "abc1234", "start_utc": utc(died),
                      "end_utc": utc(died + 600), "wall_s": "600", "outcome": "killed: no end row", "cpu": "X"}
    assert rows[5]["outcome"] == "finished: done 0, skipped 1, failed 1"
    sweep(study, tmp_path, workers=0, runner=EachRun(fake_runner), progress=False)
    assert [r["event"] for r in read_parts(tmp_path)][6:] == ["start", "end"]  # closed once, not again


@pytest.mark.parametrize("groups, num_cpus, workers, usable, busy, expected", [
    (1, None, None, 2, 0.0, (1, 2)),  # one run: both idle cores as its threads
    (2, None, None, 2, 0.0, (2, 1)),  # the measured best on 2 cores: side by side, 1 thread each
    (6, None, None, 2, 0.0, (2, 1)),  # the rest queue
    (2, None, None, 2, 1.0, (1, 1)),  # one core kept busy by another job
    (3, None, None, 8, 0.0, (3, 2)),  # spare cores shared out as threads
    (2, 2, None, 2, 0.0, (1, 2)),  # the study's num_cpus fixes the threads
    (4, 1, None, 4, 0.0, (4, 1)),
    (4, None, 1, 2, 0.0, (1, 2)),  # --workers 1: one at a time, on the idle cores
    (4, 2, 3, 2, 0.0, (3, 2)),  # both given: as given
])  # fmt: skip
def test_placement_rule(groups, num_cpus, workers, usable, busy, expected):
    plan = plan_placement(groups, Resources(num_cpus=num_cpus, seeds_per_process=3), workers, usable, busy)
    assert (plan.processes, plan.threads) == expected
    assert plan.seeds_per_process == 3 and plan.groups == groups  # stacking is never the rule's choice
    ray = plan_placement(groups, Resources(num_cpus=num_cpus), workers, usable, busy, backend="ray")
    assert (ray.processes, ray.threads) == (0, num_cpus or 1)


def record_threads(spec, run_dir, resume, device):
    """A fake run that records its torch threads and its span. It waits (up to 30 s) until a second
    run has begun, so that two runs placed side by side overlap however slowly their worker processes
    start; runs placed one after the other never do."""
    began = time.time()
    (run_dir / "began").touch()
    while len(list(run_dir.parent.glob("*/began"))) < 2 and time.time() < began + 30:
        time.sleep(0.05)
    time.sleep(0.5)
    (run_dir / "threads.json").write_text(json.dumps([torch.get_num_threads(), began, time.time()]))


def test_sweep_places_runs_by_the_rule_prints_it_and_records_it(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("deep.studies.sweep.usable_cpus", lambda: 2)
    monkeypatch.setattr("deep.studies.sweep.busy_cpus", lambda: 0.0)
    study = parse_study(FAKE | {"algos": ["safe", "ramu", "dr"]})
    assert study.resources.num_cpus is None
    outcomes = sweep(study, tmp_path, runner=EachRun(record_threads), progress=False)
    assert [o.status for o in outcomes] == ["done"] * 3
    assert "placement: 3 process(es), 2 side by side, 2 round(s); 1 torch thread(s)" in capsys.readouterr().out
    spans = []
    for spec in study.runs():
        run_dir = run_dir_of(tmp_path, spec)
        threads, began, ended = json.loads((run_dir / "threads.json").read_text())
        done = json.loads((run_dir / DONE_FILE).read_text())
        assert threads == done["torch_threads"] == 1
        assert Placement(**done["placement"]) == plan_placement(3, study.resources, None, 2, 0.0)
        spans.append((began, ended))
    overlapping = max(sum(b <= t < e for b, e in spans) for t, _ in spans)
    assert overlapping == 2  # two side by side, never three


def test_changed_settings_are_refused_not_mixed(tmp_path):
    sweep(parse_study(FAKE | {"algos": ["safe"]}), tmp_path, workers=0, runner=EachRun(fake_runner), progress=False)
    changed = parse_study(FAKE | {"algos": ["safe"], "steps": 20})
    with pytest.raises(ValueError, match=r"another version of this study \(changed: steps\)"):
        sweep(changed, tmp_path, workers=0, runner=EachRun(never_called), progress=False)


def test_cli_exit_code_and_failure_summary(tmp_path, capsys, monkeypatch):
    """A setting RunConfig rejects is refused when the study is read, before any run (exit 2, naming
    it); a run that fails while training gives exit code 1 and a summary naming it and its error."""
    import deep.run.train as train_module

    bad = tmp_path / "bad.toml"
    bad.write_text('tasks = ["cartpole_swingup"]\nalgos = ["ramu"]\nseeds = 1\nsteps = 10\n[train]\neps = 0.7\n')
    with pytest.raises(SystemExit) as exit_:
        main([str(bad), "--out", str(tmp_path / "bad"), "--workers", "0", "--no-progress"])
    assert exit_.value.code == 2 and "--eps must lie in" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
    study = tmp_path / "fails.toml"
    study.write_text('tasks = ["cartpole_swingup"]\nalgos = ["safe"]\nseeds = 1\nsteps = 10\n')

    def diverges(*args, **kwargs):
        raise FloatingPointError("the critic loss is NaN")

    monkeypatch.setattr(train_module, "train", diverges)  # the runner imports it at each call
    assert main([str(study), "--out", str(tmp_path / "out"), "--workers", "0", "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "1 run(s) failed" in err and "cartpole_swingup__safe__seed0" in err and "the critic loss is NaN" in err
    assert main([str(study), "--out", str(tmp_path / "out"), "--list"]) == 0
    assert capsys.readouterr().out.split() == ["cartpole_swingup__safe__seed0"]


# --- real training -------------------------------------------------------------------------------
class Killed(Exception):
    pass


def test_real_run_killed_after_its_checkpoint_resumes_without_duplicates(tmp_path):
    """Short twin of the slow subprocess-kill test: a real tiny run stops right after its step-1000
    checkpoint; the sweep resumes it (resume=True), keeps the logged rows and adds each step once."""
    study = tiny_smoke()
    spec = study.runs()[0]
    run_dir = run_dir_of(tmp_path, spec)

    def killed_after_checkpoint(spec, run_dir, resume, device):
        def stop(step):
            raise Killed(step)

        train(train_config(spec), run_dir, resume=resume, on_block=stop, progress=False, overwrite=True)

    (outcome,) = execute_group([spec], [run_dir], EachRun(killed_after_checkpoint))
    assert outcome.status == "failed" and "Killed: 1000" in outcome.error
    before = (run_dir / "blocks.csv").read_text()
    resumed = []

    def recording(spec, run_dir, resume, device):  # a group runner: lists of one here
        resumed.append(resume)
        return train_and_evaluate(spec, run_dir, resume, device)

    (outcome,) = sweep(study, tmp_path, workers=0, runner=recording, only=[spec.run_id], progress=False)
    assert outcome.status == "done" and resumed == [True]
    after = (run_dir / "blocks.csv").read_text()
    assert after.startswith(before)  # the pre-kill row (with its timings) kept: resumed, not restarted
    assert [int(r["step"]) for r in csv.DictReader(after.splitlines())] == [1000, 1100]
    assert (run_dir / "eval" / "evaluation.csv").exists() and not (run_dir / "checkpoint.pt").exists()


def test_a_kill_between_done_json_and_the_checkpoint_removal_loses_no_finished_run(tmp_path, monkeypatch):
    """The close-out writes done.json, then removes checkpoint.pt: a kill at the removal leaves a run
    that counts as finished (the next sweep skips it, never retrains it) and removes the spare
    checkpoint then. In the other order the same kill would leave an unfinished run without its
    checkpoint, which the next sweep would train again from step 0."""
    spec = parse_study(FAKE).runs()[0]  # safe: the fake runner succeeds
    run_dir = run_dir_of(tmp_path, spec)

    def trained(spec, run_dir, resume, device):
        (run_dir / "checkpoint.pt").write_text("final state")

    real_unlink = Path.unlink

    def killed_at_the_removal(self, missing_ok=False):
        if self.name == "checkpoint.pt":
            raise Killed("at the checkpoint's removal")
        return real_unlink(self, missing_ok=missing_ok)

    monkeypatch.setattr(Path, "unlink", killed_at_the_removal)
    with pytest.raises(Killed):
        execute_group([spec], [run_dir], EachRun(trained))
    assert (run_dir / "done.json").exists() and (run_dir / "checkpoint.pt").exists()
    monkeypatch.setattr(Path, "unlink", real_unlink)
    (outcome,) = execute_group([spec], [run_dir], EachRun(never_called))
    assert outcome.status == "skipped" and not (run_dir / "checkpoint.pt").exists()


def train_config(spec):
    from deep.run.train import RunConfig

    return RunConfig(**spec.train)


@pytest.mark.slow
def test_sweep_process_killed_mid_training_resumes(tmp_path):
    """The real thing: SIGKILL the whole `python -m deep.studies.sweep` process group after a checkpoint, mid
    training, then sweep again: the run resumes from step 1000 and logs every episode exactly once."""
    study_file = tmp_path / "kill.toml"
    study_file.write_text(
        'tasks = ["cartpole_swingup"]\nalgos = ["safe"]\nseeds = 1\nsteps = 3000\n'
        "[train]\ninitial_steps = 1000\nblock = 250\ncheckpoint_every = 1000\nbuffer_size = 3000\n"
        "hidden = 16\nbatch_size = 16\naction_samples = 4\n[evaluate]\nepisodes = 1\ngrid = 3\nmax_steps = 50\n"
    )
    out = tmp_path / "out"
    run_dir = out / "runs" / "cartpole_swingup__safe__seed0"
    cmd = [
        sys.executable,
        "-m",
        "deep.studies.sweep",
        str(study_file),
        "--out",
        str(out),
        "--workers",
        "1",
        "--no-progress",
    ]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    while not (run_dir / "checkpoint.pt").exists() and time.time() < deadline:
        time.sleep(0.2)
    time.sleep(1.0)  # into the updates of the next block
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert (run_dir / "checkpoint.pt").exists() and not (run_dir / DONE_FILE).exists()
    (outcome,) = sweep(load_study(study_file), out, workers=1, progress=False)
    assert outcome.status == "done"
    with open(run_dir / "episodes.csv") as f:
        assert [int(r["episode"]) for r in csv.DictReader(f)] == [0, 1, 2]


def comparable(run_dir: Path) -> dict[str, object]:
    """Every file of a run dir, reduced to what is deterministic: timings and logs dropped."""
    files = {}
    for path in sorted(p for p in run_dir.rglob("*") if p.is_file()):
        name = str(path.relative_to(run_dir))
        if name.endswith(".csv"):
            rows = list(csv.DictReader(path.read_text().splitlines()))
            files[name] = [
                {k: v for k, v in r.items() if k not in MACHINE_FIELDS} for r in rows
            ]
        elif name.endswith(".pt"):
            state = torch.load(path, weights_only=True)
            files[name] = {k: v.tolist() for k, v in state["policy"].items()}
        elif name in (SPEC_FILE, "config.json"):
            files[name] = json.loads(path.read_text())
        elif name == DONE_FILE:
            files[name] = json.loads(path.read_text())["spec"]
        else:  # PNG, worker.log: present, content not compared
            files[name] = None
    return files


def test_ray_backend_makes_the_same_files_as_the_local_backend(tmp_path):
    import ray  # a test dependency: this test must run, never skip

    """Both backends pack the two seeds of a run into one process (seeds_per_process = 2)."""
    study = tiny_smoke(seeds=(0, 1), resources=Resources(num_cpus=1, seeds_per_process=2))
    first = [r.run_id for r in study.runs() if r.algo == "safe" and r.task == "cartpole_swingup"]
    local = sweep(study, tmp_path / "local", backend="local", workers=2, only=first, progress=False)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        remote = sweep(study, tmp_path / "ray", backend="ray", only=first, progress=False)
    finally:
        ray.shutdown()
    assert [o.status for o in local] == [o.status for o in remote] == ["done", "done"]
    for run in first:
        a, b = comparable(tmp_path / "local" / "runs" / run), comparable(tmp_path / "ray" / "runs" / run)
        assert sorted(a) == sorted(b)
        assert {"eval/evaluation.csv", "eval/evaluation.png", "policy.pt", DONE_FILE} <= set(a)
        assert a == b
        for backend in ("local", "ray"):
            done = json.loads((tmp_path / backend / "runs" / run / DONE_FILE).read_text())
            assert done["stacked_with"] == first, backend


def test_subcommands_plug_into_the_ramu_parser(tmp_path, capsys):
    """The contract deep/cli.py wires: add_subcommands(subparsers) + dispatch on args.func."""
    import argparse

    from deep.studies import report
    from deep.studies import sweep as sweep_module

    parser = argparse.ArgumentParser(prog="ramu")
    sub = parser.add_subparsers(dest="command", required=True)
    sweep_module.add_subcommands(sub)
    report.add_subcommands(sub)
    args = parser.parse_args(
        ["sweep", "eps", "--out", str(tmp_path), "--list", "--only", "walker_run__*__seed0"]
    )
    assert args.func(args) == 0
    assert len(capsys.readouterr().out.split()) == 4
    args = parser.parse_args(["report", str(tmp_path), "--out", str(tmp_path / "r")])
    assert args.func is report.run_command and args.sweep_dirs == [tmp_path]


# --- the smoke study: what CI runs --------------------------------------------------------------
def smoke_then_report(tmp_path, only):
    from deep.studies.report import report

    study = tiny_smoke()
    outcomes = sweep(study, tmp_path, workers=2, only=only, progress=False)
    failed = {o.run_id: o.error for o in outcomes if o.status != "done"}
    assert not failed, failed
    written = report([tmp_path], allow_missing=bool(only))  # a subset leaves the study's other runs missing
    assert written["runs"] == len(outcomes)
    ran = {(spec.task, spec.algo) for spec in study.runs() if not only or spec.run_id in only}
    assert {(s.task, s.algo) for s in written["summary"]} == ran
    assert {"figure4_ramu_vs_safe.png", "figure5_domain_randomization.png", "figure6_adversarial.png",
            "learning_curves.png"} <= set(written["figures"])  # fmt: skip
    for spec in study.runs():  # every run drew its own learning curve while training
        if not only or spec.run_id in only:
            assert (run_dir_of(tmp_path, spec) / "training.png").exists(), spec.run_id
    for s in written["summary"]:  # rows are normalized where their task's Safe RL baseline ran
        assert (s.normalized_reward is not None) == ((s.task, "safe") in ran), s
    return study


def test_smoke_study_every_algorithm_and_every_task_trains_evaluates_and_reports(tmp_path):
    """CI's cut of the smoke study: each of the 7 algorithms once and each of the 5 tasks at least once
    (safe on cartpole_swingup, the report's baseline there), real tiny training + evaluation, then the
    report."""
    study = tiny_smoke()
    tasks, algos = study.tasks, study.algos
    pairs = {(tasks[i % len(tasks)], algo) for i, algo in enumerate(algos)}
    only = [r.run_id for r in study.runs() if (r.task, r.algo) in pairs]
    assert len(only) == len(pairs) == 7 and {t for t, _ in pairs} == set(tasks) and ("cartpole_swingup", "safe") in pairs
    smoke_then_report(tmp_path, only)


@pytest.mark.slow
def test_whole_smoke_study_trains_evaluates_and_reports(tmp_path):
    """All 35 runs of the smoke study (about 95 s on 2 quiet cores at these sizes)."""
    study = smoke_then_report(tmp_path, only=())
    assert len(study.runs()) == 35


def worker_pid(run_dir: Path, deadline: float) -> int:
    """The pid of the sweep worker holding ``run_dir`` (its lock file names it), once it does."""
    while time.time() < deadline:
        lock = run_dir / ".lock"
        text = lock.read_text() if lock.exists() else ""
        if "sweep worker" in text:
            return int(text.split()[1])
        time.sleep(0.1)
    raise AssertionError(f"no sweep worker took {run_dir}")


def test_a_sweep_worker_dies_with_its_sweep_and_a_rerun_never_writes_into_a_held_run(tmp_path, capsys):
    """Killing only the sweep's main process ends its worker too (else it trains unsupervised); a run
    directory another live process holds gets nothing written by a rerun (no error.json beside a
    finished run), and the rerun names the holder."""
    study_file = tmp_path / "orphan.toml"
    study_file.write_text(
        'tasks = ["cartpole_swingup"]\nalgos = ["safe"]\nseeds = 1\nsteps = 100000\n'
        "[train]\ninitial_steps = 1000\nblock = 250\ncheckpoint_every = 1000\nbuffer_size = 3000\n"
        "hidden = 16\nbatch_size = 16\naction_samples = 4\n"
    )
    out = tmp_path / "out"
    run_dir = out / "runs" / "cartpole_swingup__safe__seed0"
    cmd = [sys.executable, "-m", "deep.studies.sweep", str(study_file), "--out", str(out), "--workers", "1", "--no-progress"]
    main = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    worker = worker_pid(run_dir, time.time() + 120)
    os.kill(main.pid, signal.SIGKILL)  # the main process only
    main.wait()
    deadline = time.time() + 20
    while time.time() < deadline:
        try:
            os.kill(worker, 0)
        except ProcessLookupError:
            break
        time.sleep(0.1)
    else:
        os.kill(worker, signal.SIGKILL)
        raise AssertionError("the worker outlived its sweep")
    # A run held by another live process (a holder standing in for an orphan of an older version).
    code = ("import sys, time\nfrom deep.run import rundir\nwith rundir.exclusive([sys.argv[1]], 'an old worker'):\n"
            "    print('locked', flush=True)\n    time.sleep(300)\n")  # fmt: skip
    holder = subprocess.Popen([sys.executable, "-c", code, str(run_dir)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        before = {p.name: p.read_bytes() for p in run_dir.iterdir() if p.is_file() and p.name != ".lock"}
        (outcome,) = sweep(load_study(study_file), out, workers=1, progress=False)
        assert outcome.status == "failed" and f"pid {holder.pid} (an old worker)" in outcome.error
        assert {p.name: p.read_bytes() for p in run_dir.iterdir() if p.is_file() and p.name != ".lock"} == before
        assert not (run_dir / "error.json").exists()
    finally:
        holder.kill()
        holder.wait()


def closing_runner(spec, run_dir, resume, device):
    """Leaves what a trained and evaluated run leaves (a checkpoint, a policy, an evaluation), counting its calls."""
    from deep.io import atomic_csv

    with open(run_dir / "calls.txt", "a") as f:
        f.write(f"resume={resume}\n")
    (run_dir / "checkpoint.pt").write_bytes(b"state")
    (run_dir / "policy.pt").write_bytes(b"policy")
    (run_dir / EVAL_DIR).mkdir(exist_ok=True)
    atomic_csv(run_dir / EVAL_DIR / "evaluation.csv", ("value", "reward", "cost"), [(1.0, 2.0, 3.0)])


def test_a_sweep_killed_at_each_step_of_its_close_out_loses_no_finished_run(tmp_path, monkeypatch):
    """Kill (in process) at every file-system step of a two-run sweep, then sweep again: every run ends
    finished exactly once, a run that had its done.json is never run again, none ends with error.json
    or a spare checkpoint."""
    from test_rundir import each_kill

    study = parse_study({"tasks": ["cartpole_swingup"], "algos": ["safe", "ramu"], "seeds": [0], "steps": 10})
    out = tmp_path / "out"

    def check(killed):
        finished = {d: calls(d) for d in out.glob("runs/*") if (d / DONE_FILE).exists()}
        outcomes = sweep(study, out, workers=0, runner=EachRun(closing_runner), progress=False)
        assert all(o.status in ("done", "skipped") for o in outcomes)
        for run_dir in (out / "runs").iterdir():
            assert (run_dir / DONE_FILE).exists() and not (run_dir / "error.json").exists()
            assert not (run_dir / "checkpoint.pt").exists()
        for run_dir, before in finished.items():  # finished before the rerun: not run again
            assert calls(run_dir) == before
        shutil.rmtree(out)

    steps = each_kill(monkeypatch, lambda: sweep(study, out, workers=0, runner=EachRun(closing_runner), progress=False),
                      check)  # fmt: skip
    assert steps >= 8  # per run: spec.json, evaluation, done.json, checkpoint removal; and the study's own files


def test_a_risk_measure_study_with_a_user_distortion_and_its_safe_baseline_runs_and_reports(tmp_path, monkeypatch):
    """One study file: Safe RL and RAMU over risk_cost = [Wang 0.75, CVaR 0.5, a user g by module], real tiny
    training in worker processes, then Figure 4 with a legend entry per variant naming its risk measures."""
    import deep.studies.report as report_module

    study_file = tmp_path / "risk.toml"
    study_file.write_text(
        'tasks = ["cartpole_swingup"]\nalgos = ["safe", "ramu"]\nseeds = 1\nsteps = 1100\n'
        '[axes]\nrisk_cost = ["wang:0.75", "cvar:0.5", "user:user_distortions:exp2"]\n'
        "[train]\n" + "".join(f"{k} = {v}\n" for k, v in TINY_TRAIN.items())
        + "[evaluate]\n" + "".join(f"{k} = {v}\n" for k, v in TINY_EVAL.items())
    )
    outcomes = sweep(load_study(study_file), tmp_path / "out", workers=2, progress=False)
    assert [o.status for o in outcomes] == ["done"] * 4, [o.error for o in outcomes]
    recorded = json.loads((tmp_path / "out/runs/cartpole_swingup__ramu__risk_costuser-user_distortions-exp2__seed0"
                           "/config.json").read_text())  # fmt: skip
    assert recorded["risk_cost"] == "user:user_distortions:exp2" and set(recorded["user_distortions"]) == {"risk_cost"}
    drawn = {}
    save = report_module._save

    def record(fig, path, suptitle, note):
        drawn[path.stem] = [line.get_label() for line in fig.axes[0].get_lines() if not line.get_label().startswith("_")]
        save(fig, path, suptitle, note)

    monkeypatch.setattr(report_module, "_save", record)
    result = report_module.report([tmp_path / "out"])
    assert "figure4_ramu_vs_safe.png" in result["figures"]
    assert [label for label in drawn["figure4_ramu_vs_safe"] if "nominal" not in label] == [
        "Safe RL", "RAMU (reward Wang 0.75, cost CVaR 0.5)", "RAMU (reward Wang 0.75, cost user user_distortions:exp2)",
        "RAMU (Wang 0.75)"]  # fmt: skip (the algorithms' order, then the axis values')
    summary = (tmp_path / "out" / "report" / "summary.md").read_text()
    assert "| RAMU (reward Wang 0.75, cost CVaR 0.5) | ramu risk_cost=cvar:0.5 |" in summary
    assert all(s.normalized_reward is not None for s in result["summary"])  # every RAMU variant against Safe RL
