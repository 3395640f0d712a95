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
        ("stacking.py", ["--members", "1", "2", "--steps", "300", "--initial-steps", "100", "--block", "100", "--quick"], ["K = 1", "K = 2", "RSS"]),
        ("learner.py", ["--repeats", "1", "--updates", "2", "--steps", "100"], ["ramu fp32 pessimistic updates/s", "ramu bf16 pessimistic updates/s", "collect steps/s"]),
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
