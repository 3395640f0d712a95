"""scripts/study/finish.py, a plan's steps after its sweep, decides as the committed robustness study's
extension went (docs/results.md, *The robustness study*): seed 0 past CRPO's early phase at the planned
100,000 steps, seed 1 extended to the cap of 127,000 and still in it there (RAMU's reward share 0.04),
its evaluation at the cap already logged in extensions.csv."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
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
