"""The run-directory contract: one writer at a time, no silent overwrite, checkpoints that match their
run, a strict resume contract, and one clear line for every fault (docs/deep.md)."""

from __future__ import annotations

import csv
import hashlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from deep import io
from deep.cli import main
from deep.config import RunConfig
from deep.run import rundir
from deep.run.train import MACHINE_FIELDS
from deep.studies.study import parse_study, tomllib

TINY = ["--steps", "200", "--episode-steps", "50", "--initial-steps", "100", "--block", "50", "--checkpoint-every",
        "50", "--buffer-size", "200", "--hidden", "8", "--batch-size", "8", "--action-samples", "2", "--threads", "1",
        "--no-progress"]  # fmt: skip


def files(directory: Path) -> dict[str, bytes]:
    """Every file under ``directory`` (but the lock) and its bytes."""
    return {str(p.relative_to(directory)): p.read_bytes() for p in sorted(directory.rglob("*"))
            if p.is_file() and p.name != rundir.LOCK_FILE}  # fmt: skip


@pytest.fixture(scope="module")
def finished_runs(tmp_path_factory) -> dict[str, Path]:
    """A tiny finished safe run and ramu run (200 steps, checkpoints every 50), made once."""
    base = tmp_path_factory.mktemp("runs")
    for algo in ("safe", "ramu"):
        assert main(["train", "cartpole_swingup", "--algo", algo, *TINY, "--out", str(base / algo)]) == 0
    return {algo: base / algo for algo in ("safe", "ramu")}


@pytest.fixture
def run(finished_runs, tmp_path) -> Path:
    """A private copy of the tiny safe run."""
    shutil.copytree(finished_runs["safe"], tmp_path / "run")
    return tmp_path / "run"


def refused(argv: list[str], capsys) -> str:
    """Run the CLI, expect the one-line refusal (exit 2), return stderr."""
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and "Traceback" not in err, err
    assert len(err.strip().splitlines()) == 1, err
    return err


def test_every_finished_run_ends_with_a_checkpoint_at_its_last_step(run):
    state = torch.load(run / "checkpoint.pt", weights_only=True, mmap=True)
    assert state["collector"]["step"] == 200 == torch.load(run / "policy.pt", weights_only=True)["step"]


def hold_lock(directory: Path) -> subprocess.Popen:
    """Another process holding the write lock of ``directory`` until killed."""
    code = ("import sys, time\nfrom deep.run import rundir\nwith rundir.exclusive([sys.argv[1]], 'test holder'):\n"
            "    print('locked', flush=True)\n    time.sleep(300)\n")  # fmt: skip
    holder = subprocess.Popen([sys.executable, "-c", code, str(directory)], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "locked"
    return holder


def test_a_second_writer_is_refused_naming_the_holder_and_touches_nothing(run, tmp_path, capsys):
    holder = hold_lock(run)
    try:
        before = files(run)
        err = refused(["train", "--resume", str(run), "--steps", "250", "--no-progress"], capsys)
        assert f"pid {holder.pid} (test holder)" in err
        refused(["evaluate", str(run), "--episodes", "1", "--grid", "2", "--max-steps", "5", "--no-progress"], capsys)
        assert files(run) == before
    finally:
        holder.kill()
        holder.wait()
    with rundir.exclusive([run], "test"):  # the kernel dropped the killed holder's lock: no stale lock
        assert rundir.holds_lock(run)


def test_two_concurrent_trains_into_one_directory_leave_the_first_intact(tmp_path):
    out = tmp_path / "d"
    argv = [sys.executable, "-m", "deep.cli", "train", "cartpole_swingup", "--algo", "safe", *TINY, "--out", str(out)]
    first = subprocess.Popen([*argv, "--seed", "0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not (out / rundir.LOCK_FILE).exists() and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)
    second = subprocess.run([*argv, "--seed", "1"], capture_output=True, text=True, timeout=300)
    assert first.wait(timeout=300) == 0
    assert second.returncode == 2 and "Traceback" not in second.stderr, second.stderr
    assert "is being written by" in second.stderr or "is not empty" in second.stderr
    assert RunConfig.load(out).seed == 0
    assert torch.load(out / "checkpoint.pt", weights_only=True, mmap=True)["config"]["seed"] == 0
    rows = list(csv.DictReader((out / "blocks.csv").read_text().splitlines()))
    assert [int(r["step"]) for r in rows] == [100, 150, 200]


@pytest.mark.parametrize("what", ["finished run without checkpoint", "user files", "a file"])
def test_out_refuses_anything_but_a_new_or_empty_folder(run, tmp_path, capsys, what):
    target = tmp_path / "target"
    if what == "finished run without checkpoint":
        shutil.copytree(run, target)
        (target / "checkpoint.pt").unlink()
    elif what == "user files":
        target.mkdir()
        (target / "episodes.csv").write_text("my own data\n")
    else:
        target.write_text("not a folder")
    before = target.read_bytes() if target.is_file() else files(target)
    err = refused(["train", "cartpole_swingup", *TINY, "--out", str(target)], capsys)
    assert ("is a file" if what == "a file" else "is not empty") in err
    if what == "finished run without checkpoint":  # a finished sweep run: never told to remove it
        assert "checkpoint was removed" in err and "rm -r" not in err
    assert (target.read_bytes() if target.is_file() else files(target)) == before


def test_a_checkpoint_of_another_run_is_refused_before_anything_is_written(finished_runs, run, capsys):
    shutil.copy(finished_runs["ramu"] / "checkpoint.pt", run / "checkpoint.pt")
    before = files(run)
    err = refused(["train", "--resume", str(run), "--steps", "300", "--no-progress"], capsys)
    assert "belongs to another run" in err and "algo" in err
    assert files(run) == before


def test_resume_steps_below_the_checkpoint_is_refused_and_at_it_does_nothing(run, capsys):
    before = files(run)
    err = refused(["train", "--resume", str(run), "--steps", "100", "--no-progress"], capsys)
    assert "step 200" in err and "extend" in err
    for again in (["--steps", "200"], []):  # the same command after it finished: nothing written
        assert main(["train", "--resume", str(run), *again, "--no-progress"]) == 0
        assert "nothing to do" in capsys.readouterr().out
    assert files(run) == before


def test_extending_a_run_is_recorded_in_its_resume_history(run):
    assert main(["train", "--resume", str(run), "--steps", "250", "--no-progress"]) == 0
    record = json.loads((run / "config.json").read_text())
    assert record["steps"] == 250
    (entry,) = record["resume_history"]
    assert entry["from_step"] == 200 and entry["steps"] == 250 and entry["previous_steps"] == 200
    assert {"time", "commit"} <= set(entry)
    assert torch.load(run / "checkpoint.pt", weights_only=True, mmap=True)["collector"]["step"] == 250


def test_temporary_files_of_killed_writes_are_removed_on_the_next_start(run):
    stale = [run / ".checkpoint.pt.abc123.tmp", run / ".policy.pt.x9.tmp"]
    for path in stale:
        path.write_bytes(b"\0" * 100)
    assert main(["train", "--resume", str(run), "--steps", "250", "--no-progress"]) == 0
    assert not any(p.exists() for p in stale)


def test_damaged_files_give_one_line(run, capsys):
    checkpoint = run / "checkpoint.pt"
    checkpoint.write_bytes(checkpoint.read_bytes()[:1000])
    assert "truncated or damaged" in refused(["train", "--resume", str(run), "--no-progress"], capsys)
    (run / "config.json").write_text("{not json")
    err = refused(["train", "--resume", str(run), "--no-progress"], capsys)
    assert str(run / "config.json") in err and "not valid JSON" in err


def test_a_pickled_object_as_policy_is_refused_in_one_line(run, capsys):
    torch.save({"policy": Path("x")}, run / "policy.pt")
    err = refused(["evaluate", str(run), "--episodes", "1", "--grid", "2", "--max-steps", "5", "--no-progress"],
                  capsys)  # fmt: skip
    assert "refusing to load" in err


def test_disk_full_says_so_and_keeps_the_last_good_checkpoint(run, monkeypatch, capsys):
    good = (run / "checkpoint.pt").read_bytes()

    def full_disk(obj, f, *args, **kwargs):  # what torch.save raises when the device fills up
        raise RuntimeError("[enforce fail at inline_container.cc:664] . unexpected pos 123 vs 456")

    monkeypatch.setattr(torch, "save", full_disk)
    monkeypatch.setattr(io, "free_bytes", lambda path: 0)
    err = refused(["train", "--resume", str(run), "--steps", "300", "--no-progress"], capsys)
    assert "no space left on device" in err and str(run) in err
    assert (run / "checkpoint.pt").read_bytes() == good
    assert not [p for p in run.iterdir() if rundir.TEMPORARY_MARK in p.name]


@pytest.mark.parametrize(
    "text, message",
    [
        ('tasks = ["cartpole_swingup"]\nalgos = ["safe"]\nseeds = 2.5\n', "seeds must be"),
        ('tasks = ["cartpole_swingup"]\nalgos = ["safe"]\nsteps = 600.7\n', "steps must be an integer"),
        ('tasks = ["cartpole_swingup"]\nalgos = ["safe"]\n[axes]\ntau = 0.02\n', "axis tau must be a list"),
        ('tasks = "cartpole_swingup"\nalgos = ["safe"]\n', "tasks must be a list"),
        ('tasks = ["cartpole_swingup"]\nalgos = ["safe"]\n[train]\nhidden = "wide"\n', "[train] hidden"),
    ],
)
def test_study_values_are_type_checked(text, message):
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")):
        parse_study(tomllib.loads(text))


def test_the_python_api_validates_what_the_cli_validates():
    with pytest.raises(ValueError, match="--risk-reward/--risk-cost apply to --algo ramu only, not safe"):
        RunConfig("cartpole_swingup", algo="safe", risk_cost="cvar:0.5").validate()
    with pytest.raises(ValueError, match="--eps/--samples apply to --algo ramu or ramu-expectation only"):
        RunConfig("cartpole_swingup", algo="mpo", samples=3).validate()


def comparable_files(out: Path) -> dict[str, object]:
    """A sweep directory's deterministic content: CSVs without timing columns, evaluations, policies'
    tensors, configs without their provenance (commit, machine, resume history)."""
    found = {}
    for path in sorted(p for p in (out / "runs").rglob("*") if p.is_file()):
        name = str(path.relative_to(out))
        if path.suffix == ".csv":
            rows = list(csv.DictReader(path.read_text().splitlines()))
            found[name] = [{k: v for k, v in r.items() if k not in MACHINE_FIELDS} for r in rows]
        elif path.name == "policy.pt":
            found[name] = {k: v.tolist() for k, v in torch.load(path, weights_only=True)["policy"].items()}
        elif path.name == "config.json":
            found[name] = {k: v for k, v in json.loads(path.read_text()).items()
                           if k not in ("resume_history", "commit", "hardware")}  # fmt: skip
        elif path.name == "done.json":
            found[name] = json.loads(path.read_text())["spec"]
    return found


def test_a_sweep_killed_at_random_moments_ends_as_an_uninterrupted_one(tmp_path):
    study = tmp_path / "faults.toml"
    study.write_text(
        'tasks = ["cartpole_swingup"]\nalgos = ["safe"]\nseeds = 1\nsteps = 300\n'
        "[train]\ninitial_steps = 100\nblock = 50\ncheckpoint_every = 50\nbuffer_size = 300\nepisode_steps = 50\n"
        "hidden = 8\nbatch_size = 8\naction_samples = 2\n[evaluate]\nepisodes = 1\ngrid = 2\nmax_steps = 20\n"
        "[resources]\nnum_cpus = 1\n"  # fixed threads: the placement rule would follow the machine's load
    )
    command = lambda out: [sys.executable, "-m", "deep.studies.sweep", str(study), "--out", str(out), "--no-progress"]  # noqa: E731
    start = time.monotonic()
    subprocess.run(command(tmp_path / "clean"), check=True, capture_output=True, timeout=600)
    whole = time.monotonic() - start  # kill windows scale with this machine's speed
    rng, out, kills = random.Random(0), tmp_path / "killed", 0
    while True:
        sweep = subprocess.Popen(command(out), start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            code = sweep.wait(timeout=rng.uniform(0.2, 0.8) * whole if kills < 3 else 600)
            break
        except subprocess.TimeoutExpired:
            os.killpg(sweep.pid, signal.SIGKILL)
            sweep.wait()
            kills += 1
    assert code == 0 and kills >= 1  # the first window is shorter than a whole sweep; up to 3 kills
    assert comparable_files(out) == comparable_files(tmp_path / "clean")


def test_report_lists_failed_and_unfinished_runs_and_exits_non_zero(tmp_path, capsys):
    out = tmp_path / "sweep"
    shutil.copytree(Path(__file__).resolve().parents[1] / "docs" / "results" / "learning", out)
    failed, unfinished = sorted((out / "runs").iterdir())[:2]
    (failed / "done.json").unlink()
    io.write_error(failed, "Traceback ...\nValueError: non-finite numbers")
    (unfinished / "done.json").unlink()
    assert main(["report", str(out), "--out", str(tmp_path / "r")]) == 1
    err = capsys.readouterr().err
    assert f"{failed.name}: failed (ValueError: non-finite numbers" in err and f"{unfinished.name}: unfinished" in err
    assert main(["report", str(out), "--out", str(tmp_path / "r"), "--allow-missing"]) == 0


def test_a_run_ending_mid_episode_ends_with_a_checkpoint_and_can_be_extended(tmp_path):
    run = tmp_path / "run"
    argv = [*TINY]
    argv[argv.index("--steps") + 1] = "220"  # 4 episodes of 50 steps, then 20 steps of a fifth
    assert main(["train", "cartpole_swingup", "--algo", "safe", *argv, "--out", str(run)]) == 0
    assert torch.load(run / "checkpoint.pt", weights_only=True, mmap=True)["collector"]["step"] == 220
    lengths = [int(r["length"]) for r in csv.DictReader((run / "episodes.csv").read_text().splitlines())]
    assert lengths == [50, 50, 50, 50, 20]  # the last episode is cut at the run's end
    assert main(["train", "--resume", str(run), "--steps", "300", "--no-progress"]) == 0
    rows = list(csv.DictReader((run / "episodes.csv").read_text().splitlines()))
    assert [int(r["length"]) for r in rows] == [50, 50, 50, 50, 20, 50, 30]
    assert [int(r["episode"]) for r in rows] == list(range(7))


# --- results carry their identity -----------------------------------------------------------------------
EVAL = ["--episodes", "1", "--grid", "2", "--max-steps", "5", "--no-progress"]


def test_a_checkpoint_of_another_history_of_the_same_run_is_refused(run, capsys):
    """Same config and log sizes, another history (here one byte of a logged wall time): the checkpoint
    records its logs' digests, not only their sizes."""
    log = run / "episodes.csv"
    data = bytearray(log.read_bytes())
    last_digit = max(i for i, c in enumerate(data) if chr(c).isdigit())
    data[last_digit] = ord(str((int(chr(data[last_digit])) + 1) % 10))
    log.write_bytes(bytes(data))
    before = files(run)
    err = refused(["train", "--resume", str(run), "--steps", "250", "--no-progress"], capsys)
    assert "differs from the log its checkpoint recorded" in err and str(log) in err
    assert files(run) == before


def test_a_policy_of_another_run_or_shape_is_refused_in_one_line(finished_runs, run, capsys):
    shutil.copy(finished_runs["ramu"] / "policy.pt", run / "policy.pt")  # same network shape, another run
    err = refused(["evaluate", str(run), *EVAL], capsys)
    assert "is the policy of another run" in err and not (run / "eval").exists()
    state = torch.load(finished_runs["safe"] / "policy.pt", weights_only=True)
    wider = {k: torch.zeros(*(2 * n for n in v.shape)) for k, v in state["policy"].items()}
    torch.save({**{k: v for k, v in state.items() if k != "run"}, "policy": wider}, run / "policy.pt")
    assert "does not fit the network config.json describes" in refused(["evaluate", str(run), *EVAL], capsys)


def test_an_evaluation_records_its_run_and_the_digest_of_its_table(run):
    assert main(["evaluate", str(run), *EVAL]) == 0
    record = json.loads((run / "eval" / "evaluation.json").read_text())
    assert record["run"] == RunConfig.load(run).fingerprint()
    assert record["csv_sha256"] == hashlib.sha256((run / "eval" / "evaluation.csv").read_bytes()).hexdigest()
    assert record["policy_step"] == 200


def test_evaluation_temporary_files_are_removed_by_the_next_evaluation(run):
    (run / "eval").mkdir()
    stale = run / "eval" / ".evaluation.csv.k1l2.tmp"
    stale.write_text("half")
    assert main(["evaluate", str(run), *EVAL]) == 0
    assert not stale.exists()


# --- fault injection: a kill at each step of a write sequence ------------------------------------------
class Killed(BaseException):
    """What a SIGKILL does to a write sequence, at a chosen step (no except clause catches it as an error)."""


def kill_at(monkeypatch, step: int) -> list[int]:
    """Make the ``step``-th file-system commit (os.replace, os.rename, os.unlink: the steps of every write
    sequence here) raise Killed; returns the counter, so a caller knows whether the step came."""
    count = [0]
    for name in ("replace", "rename", "unlink"):
        real = getattr(os, name)

        def fake(*args, _real=real, **kwargs):
            count[0] += 1
            if count[0] == step:
                raise Killed
            return _real(*args, **kwargs)

        monkeypatch.setattr(os, name, fake)
    return count


def each_kill(monkeypatch, action, check) -> int:
    """Run ``action`` killed at step 1, 2, ... until it runs through; ``check(killed)`` after each."""
    step = 0
    while True:
        step += 1
        with monkeypatch.context() as patch:
            count = kill_at(patch, step)
            try:
                action()
                killed = False
            except Killed:
                killed = True
        check(killed)
        if not killed:
            assert count[0] < step
            return step - 1


def test_a_forced_evaluation_killed_at_each_step_loses_nothing_and_mislabels_nothing(run, monkeypatch):
    from deep.studies.report import stale_evaluation
    from deep.studies.study import RunSpec

    assert main(["evaluate", str(run), *EVAL, "--seed", "0"]) == 0
    eval_dir = run / "eval"
    old = (eval_dir / "evaluation.csv").read_bytes()
    spec = RunSpec("r", {"task": "cartpole_swingup", "steps": 200}, {}, {})
    new = []

    def check(killed):
        tables = [p.read_bytes() for p in eval_dir.glob("evaluation.csv*")]
        assert old in tables  # the old result is never lost: in place, or kept beside
        table, record = eval_dir / "evaluation.csv", eval_dir / "evaluation.json"
        if table.exists() and record.exists() and json.loads(record.read_text())["csv_sha256"] == \
                hashlib.sha256(table.read_bytes()).hexdigest():  # fmt: skip
            seed = json.loads(record.read_text())["seed"]  # a consistent pair is what its record says
            assert (table.read_bytes() == old) == (seed == 0)
            if seed == 1:
                new.append(table.read_bytes())
        else:  # anything else is named by the report, never averaged
            assert stale_evaluation(run, {"evaluation": "eval/evaluation.csv"}, spec) is not None
        if killed:  # the next start of a writer clears what the kill left
            rundir.remove_interrupted_writes(eval_dir)

    steps = each_kill(monkeypatch, lambda: main(["evaluate", str(run), *EVAL, "--seed", "1", "--force"]), check)
    assert steps >= 3 and new  # moved aside, record, table at least


def test_a_resume_killed_at_each_step_ends_as_an_uninterrupted_one(finished_runs, tmp_path, monkeypatch):
    clean = tmp_path / "clean"
    shutil.copytree(finished_runs["safe"], clean)
    assert main(["train", "--resume", str(clean), "--steps", "250", "--no-progress"]) == 0
    killed_run = tmp_path / "killed"
    shutil.copytree(finished_runs["safe"], killed_run)
    resume = ["train", "--resume", str(killed_run), "--steps", "250", "--no-progress"]
    steps = each_kill(monkeypatch, lambda: main(resume), lambda killed: None)
    assert steps >= 3
    def rows(path):
        return [{k: v for k, v in r.items() if k not in MACHINE_FIELDS} for r in csv.DictReader(path.read_text().splitlines())]

    for name in ("episodes.csv", "blocks.csv"):
        assert rows(killed_run / name) == rows(clean / name), name
    policy = lambda d: torch.load(d / "policy.pt", weights_only=True)  # noqa: E731
    assert policy(killed_run)["step"] == 250
    for k, v in policy(clean)["policy"].items():
        assert torch.equal(v, policy(killed_run)["policy"][k]), k


def test_a_report_killed_at_each_step_leaves_its_sources_untouched_and_reruns_whole(tmp_path, monkeypatch):
    from test_report import EPISODES, SMALL, make_sweep

    sweep = make_sweep(tmp_path / "sweep", {**SMALL, "seeds": [0, 1]}, lambda spec: (EPISODES[("safe", spec.seed)], [(1.0, 0.0)]))
    sources = files(sweep)
    assert main(["report", str(sweep), "--with-runs", "--out", str(tmp_path / "clean")]) == 0
    out = tmp_path / "out"

    def check(killed):
        assert files(sweep) == sources
        if killed:
            assert main(["report", str(sweep), "--with-runs", "--out", str(out)]) == 0
            made = {k: v for k, v in files(out).items() if not k.endswith(".png") and k != "report.json"}
            clean = {k: v for k, v in files(tmp_path / "clean").items() if not k.endswith(".png") and k != "report.json"}
            assert made == clean

    assert each_kill(monkeypatch, lambda: main(["report", str(sweep), "--with-runs", "--out", str(out)]), check) >= 5


def test_a_run_killed_before_its_first_checkpoint_says_how_to_start_again(run, capsys):
    (run / "checkpoint.pt").unlink()  # what a kill before the first checkpoint leaves: config.json, logs
    (run / "policy.pt").unlink()
    for argv in (["train", "--resume", str(run), "--no-progress"],
                 ["train", "cartpole_swingup", *TINY, "--out", str(run)]):  # fmt: skip
        with pytest.raises(SystemExit):
            main(argv)
        err = capsys.readouterr().err
        assert "stopped before its first checkpoint" in err and f"rm -r {run}" in err, err


def test_random_bytes_as_a_checkpoint_are_called_damaged(run, capsys):
    (run / "checkpoint.pt").write_bytes(random.Random(0).randbytes(5000))
    err = refused(["train", "--resume", str(run), "--steps", "250", "--no-progress"], capsys)
    assert "not a torch file" in err and "Python objects" not in err


# --- one line, never a traceback ---------------------------------------------------------------------------
def study_file(tmp_path: Path, extra: str) -> str:
    path = tmp_path / "study.toml"
    path.write_text('tasks = ["cartpole_swingup"]\nalgos = ["safe"]\nseeds = 1\nsteps = 10\n' + extra)
    return str(path)


@pytest.mark.parametrize("extra, message", [
    ("train = 5\n", "train must be a table"),
    ("axes = 5\n", "axes must be a table"),
    ('[sweep]\nkeep_checkpoints = "no"\n', "keep_checkpoints must be true or false"),
])  # fmt: skip
def test_malformed_study_files_give_one_line(tmp_path, capsys, extra, message):
    assert message in refused(["sweep", study_file(tmp_path, extra), "--out", str(tmp_path / "s"), "--list"], capsys)


def test_a_file_where_a_folder_is_needed_gives_one_line(run, tmp_path, capsys):
    a_file = tmp_path / "a_file"
    a_file.write_text("mine")
    assert "is a file, not a directory" in refused(["sweep", study_file(tmp_path, ""), "--out", str(a_file)], capsys)
    assert "is a file" in refused(["evaluate", str(run), *EVAL, "--out", str(a_file)], capsys)
    assert a_file.read_text() == "mine"


@pytest.mark.parametrize("field, value", [("hidden", "32"), ("steps", 1750.5)])
def test_a_config_json_of_the_wrong_type_is_named(run, capsys, field, value):
    record = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**record, field: value}))
    err = refused(["evaluate", str(run), *EVAL], capsys)
    assert str(run / "config.json") in err and f"--{field} must be an int" in err


def test_an_impossible_buffer_size_gives_one_line(tmp_path, capsys):
    err = refused(["train", "cartpole_swingup", *TINY, "--buffer-size", "1000000000000", "--out", str(tmp_path / "r")],
                  capsys)  # fmt: skip
    assert "--buffer-size 1000000000000: the replay buffer needs" in err


def test_an_unwritable_folder_gives_one_line(run, tmp_path, capsys, monkeypatch):
    """A read-only or immutable folder (simulated: tests may run as root, whom permissions do not stop)."""
    import tempfile

    def read_only(*args, **kwargs):
        raise OSError(30, "Read-only file system", str(kwargs.get("dir", args[2] if len(args) > 2 else "")))

    monkeypatch.setattr(tempfile, "mkstemp", read_only)
    for argv in (["train", "--resume", str(run), "--steps", "250", "--no-progress"],
                 ["train", "cartpole_swingup", *TINY, "--out", str(tmp_path / "new")],
                 ["evaluate", str(run), *EVAL]):  # fmt: skip
        assert "Read-only file system" in refused(argv, capsys)
    real_open = os.open
    monkeypatch.setattr(os, "open", lambda path, *a, **k: (_ for _ in ()).throw(PermissionError(13, "Permission denied"))
                        if str(path).endswith(rundir.LOCK_FILE) else real_open(path, *a, **k))  # fmt: skip
    assert "cannot write into" in refused(["sweep", study_file(tmp_path, ""), "--out", str(tmp_path / "s")], capsys)


def test_a_user_distortion_changed_behind_its_name_is_refused_on_resume(tmp_path, capsys, monkeypatch):
    import ramu_ref
    from deep import config

    monkeypatch.setattr(config, "USER_DISTORTIONS", {})
    config.register_distortion(ramu_ref.distortion(lambda u: u**0.5, "mine"))
    run = tmp_path / "run"
    assert main(["train", "cartpole_swingup", "--algo", "ramu", "--risk-cost", "user:mine", *TINY, "--out", str(run)]) == 0
    config.USER_DISTORTIONS.clear()  # another process, where another g is registered under the name
    config.register_distortion(ramu_ref.distortion(lambda u: u**0.3, "mine"))
    before = files(run)
    err = refused(["train", "--resume", str(run), "--steps", "250", "--no-progress"], capsys)
    assert "--risk-cost user:mine: its g is not the one this run trained with" in err
    assert files(run) == before


def test_config_json_records_what_a_run_uses_and_resumes_from_it(finished_runs, tmp_path):
    """A Safe RL run records null for RAMU's settings (it does not use them), the safety coefficient it
    resolved (the paper's 0.3 for cartpole), and reads back to the same RunConfig."""
    record = json.loads((finished_runs["safe"] / "config.json").read_text())
    assert {k: record[k] for k in ("risk_reward", "risk_cost", "risk_weighting", "eps", "samples")} == dict.fromkeys(
        ("risk_reward", "risk_cost", "risk_weighting", "eps", "samples"))  # fmt: skip
    assert record["safety_coeff"] is None and record["resolved"] == {"safety_coeff": 0.3}
    assert RunConfig.load(finished_runs["safe"]) == RunConfig(**{k: v for k, v in record.items() if k in {
        "task", "algo", "steps", "seed", "hidden", "batch_size", "action_samples", "buffer_size", "initial_steps",
        "block", "checkpoint_every", "episode_steps", "threads"}})  # fmt: skip
    ramu = json.loads((finished_runs["ramu"] / "config.json").read_text())
    assert ramu["risk_cost"] == "wang:0.75" and ramu["eps"] == 0.1 and ramu["samples"] == 5


def test_an_environment_given_to_train_is_recorded(tmp_path):
    from deep import envs
    from deep.run.train import train

    config = RunConfig(task="cartpole_swingup", algo="safe", steps=100, initial_steps=100, block=50, checkpoint_every=50,
                       buffer_size=100, episode_steps=50, hidden=8, batch_size=8, action_samples=2, threads=1)  # fmt: skip
    env = envs.make("cartpole_swingup", safety_coeff=0.2, perturbation={"pole_length": 1.2})
    train(config, tmp_path / "run", env=env, progress=False)
    given = json.loads((tmp_path / "run" / "config.json").read_text())["given_env"]
    assert given["perturbation"] == {"pole_length": 1.2} and given["safety_coeff"] == 0.2
    assert given["type"].endswith("SafeControlEnv")
