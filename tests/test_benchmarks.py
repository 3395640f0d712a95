"""The benchmark scripts keep running: each at its smallest size, as a user would start it.

They measure speed and assert none (benchmarks/README.md holds the figures); these tests only fail
when a script breaks, e.g. after an API change in the code it times.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(
    "script, args, expected",
    [
        ("tabular.py", ["--quick"], ["memory bandwidth", "sparse S=10000", "per-pair mu"]),
        ("envs.py", ["--repeats", "1", "--tasks", "cartpole_swingup"], ["cartpole_swingup", "cached perturbation switch"]),
        ("stacking.py", ["--members", "2", "--steps", "300", "--initial-steps", "100", "--block", "100", "--task", "cartpole_swingup",
                         "--precision", "fp32", "--quick"], ["K = 2 stacked", "2 single runs in sequence", "RSS"]),
        ("learner.py", ["--repeats", "1", "--updates", "2", "--steps", "100", "--floor", "--quick"], ["ramu fp32 pessimistic updates/s", "ramu bf16 pessimistic updates/s", "collect steps/s", "floor ramu fp32 pessimistic:"]),
        ("profile_update.py", ["--quick"], ["ms per update:", "aten::bmm", "Self CPU time total"]),
        ("profile_update.py", ["--quick", "--elementwise"], ["torch.tanh", "networks.tanh", "compiled", "layer + output, affine", "numpy expm1"]),
        ("profile_update.py", ["--quick", "--shapes"], ["aten::bmm", "per update  inputs [[", "matrix products:"]),
        ("placement.py", ["--runs", "2", "--updates", "10", "--small", "--only", "stacked"],  # the rule: test_sweep.py
         ["N = 2: stacked", "placement: 1 process(es)", "up to 2 seed(s)"]),
        ("gpu_check.py", ["--device", "cpu", "--quick"], ["parity fp32: PASS", "parity bf16: PASS", "no host sync per update: n/a on cpu",
                                                          "throughput K=1: figure", "throughput target:", "train/kill/resume/evaluate: PASS",
                                                          "no step failed"]),
    ],
)
def test_benchmark_script_runs(script, args, expected):
    done = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    for text in expected:
        assert text in done.stdout, (text, done.stdout[-2000:])


def test_slowdown_diagnosis_runs_and_summarizes(tmp_path):
    run = [sys.executable, str(ROOT / "benchmarks" / "slowdown.py")]
    small = ["--out", str(tmp_path), "--algo", "safe", "--steps", "300", "--initial-steps", "100", "--block", "100",
             "--episode-steps", "100", "--hidden", "16", "--threads", "1", "--profile-blocks", "3",
             "--profile-seconds", "1", "--no-progress"]  # fmt: skip
    done = subprocess.run([*run, *small], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    with open(tmp_path / "diagnostics.csv") as f:
        assert len(f.read().splitlines()) == 1 + 3  # a row per block (the initial one and 2 of updates)
    done = subprocess.run([*run, "--summarize", str(tmp_path)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "update blocks: 2" in done.stdout and "last-3 mean" in done.stdout, done.stdout


def test_watch_samples_a_process_until_it_ends(tmp_path):
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(1.5)"])
    out = tmp_path / "watch.csv"
    done = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "watch.py"), str(sleeper.pid), "--every", "0.2",
                           "--out", str(out)], capture_output=True, text=True, timeout=60)  # fmt: skip
    sleeper.wait()
    assert done.returncode == 0, done.stderr
    lines = out.read_text().splitlines()
    assert lines[0].startswith("time,pid,cpu_s") and len(lines) >= 4
    assert all(line.split(",")[1] == str(sleeper.pid) for line in lines[1:])
