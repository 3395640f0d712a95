"""scripts/study/finish.py, a plan's steps after its sweep, decides as the committed robustness study's
extension went (docs/results.md, *The robustness study*): seed 0 past CRPO's early phase at the planned
100,000 steps, seed 1 extended to the cap of 127,000 and still in it there (RAMU's reward share 0.04),
its evaluation at the cap already logged in extensions.csv."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def finish(sweep: Path, *args: str) -> list[str]:
    result = subprocess.run([sys.executable, str(ROOT / "scripts" / "study" / "finish.py"), str(sweep), *args,
                             "--dry-run"], capture_output=True, text=True, cwd=ROOT, timeout=300)  # fmt: skip
    assert result.returncode == 0, result.stderr
    return result.stdout.splitlines()


def test_finish_applies_the_extension_rule_as_the_committed_study_went(tmp_path):
    sweep = tmp_path / "robustness"
    shutil.copytree(ROOT / "docs" / "results" / "robustness", sweep)
    for run in (sweep / "runs").iterdir():  # the kept final checkpoints, as far as finish.py reads them
        torch.save({"collector": {"step": json.loads((run / "config.json").read_text())["steps"]}}, run / "checkpoint.pt")
    seed0, seed1, stress = finish(sweep, "--extension", "9000", "--cap", "127000", "--range", "0.5", "1.5")
    assert seed0.startswith("finish: cartpole_swingup seed 0: past CRPO's early phase at 100,000 steps")
    assert seed1.startswith("finish: cartpole_swingup seed 1: still in CRPO's early phase at the cap, 127,000 steps")
    assert "cartpole_swingup__ramu__seed1 0.04" in seed1 and "would evaluate" not in seed1  # logged at the cap
    assert stress == "finish: would evaluate 4 of 4 runs over [0.5, 1.5] into RUN/stress"
    # a higher cap: the seed still in the early phase would be extended, all of its runs together
    assert finish(sweep, "--extension", "9000", "--cap", "136000")[1].startswith(
        "finish: cartpole_swingup seed 1: would extend all to 136,000 (reward share at 127,000")


def test_finish_refuses_an_unfinished_sweep(tmp_path):
    sweep = tmp_path / "robustness"
    shutil.copytree(ROOT / "docs" / "results" / "robustness", sweep)
    (sweep / "runs" / "cartpole_swingup__ramu__seed1" / "done.json").unlink()
    result = subprocess.run([sys.executable, str(ROOT / "scripts" / "study" / "finish.py"), str(sweep), "--extension",
                             "9000", "--cap", "127000"], capture_output=True, text=True, cwd=ROOT, timeout=300)  # fmt: skip
    assert result.returncode == 1 and "has not finished cartpole_swingup__ramu__seed1" in result.stderr


def process_state(pid: int) -> str:
    return subprocess.run(["ps", "-o", "stat=", "-p", str(pid)], capture_output=True, text=True).stdout.strip()


def test_a_snapshot_leaves_a_part_paused_by_hand_paused_and_stop_ends_its_whole_session(tmp_path):
    """save.sh (which autosave.sh calls every 40 minutes) pauses the part for its copy and resumes it,
    unless the part was already paused by hand (the full suite, a benchmark): then it stays stopped.
    stop.sh kills the sweep and the workers of its session."""
    repo = tmp_path / "repo"
    shutil.copytree(ROOT / "scripts" / "study", repo / "scripts" / "study")
    (repo / "study-state" / "fake").mkdir(parents=True)  # a study in progress has its folder (PINNED)
    clone = tmp_path / "clone"
    sweep = clone / "runs" / "fake"
    sweep.mkdir(parents=True)
    (sweep / "study.json").write_text("{}")
    env = {**os.environ, "STUDY_CLONE": str(clone)}
    # A part: a "sweep" process and its "worker", in a session of their own, as start.sh runs them.
    part = subprocess.Popen(["setsid", "bash", "-c", 'exec -a "ramu sweep fake --out x" bash -c "sleep 300 & wait"'],
                            start_new_session=True)  # fmt: skip
    try:
        time.sleep(0.5)
        sweep_pid = int(subprocess.run(["pgrep", "-f", "ramu sweep fake "], capture_output=True, text=True).stdout.split()[0])

        def script(name, *args):
            return subprocess.run(["bash", str(repo / "scripts" / "study" / name), "fake", *args], env=env,
                                  capture_output=True, text=True, timeout=60)  # fmt: skip

        assert script("save.sh").returncode == 0
        assert "T" not in process_state(sweep_pid)  # paused for the copy, then resumed
        assert (repo / "study-state" / "fake" / "sweep" / "study.json").exists()
        assert script("pause.sh", "pause", "full suite").returncode == 0
        assert "T" in process_state(sweep_pid)
        assert script("save.sh").returncode == 0
        assert "T" in process_state(sweep_pid)  # still paused: the snapshot did not resume it
        events = [line.split(",")[0] for line in (sweep / "pauses.csv").read_text().splitlines()[1:]]
        assert events == ["pause", "resume", "pause"]
        worker_pid = int(subprocess.run(["pgrep", "-P", str(sweep_pid)], capture_output=True, text=True).stdout.split()[0])
        assert script("stop.sh", "done").returncode == 0
        time.sleep(0.5)
        assert all(process_state(p)[:1] in ("", "Z") for p in (sweep_pid, worker_pid))  # gone (or zombies)
        assert (sweep / "pauses.csv").read_text().splitlines()[-1].startswith("stop,")
    finally:
        try:
            os.killpg(part.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
