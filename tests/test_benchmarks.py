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


def test_common_window_takes_only_the_blocks_both_runs_ran_at_once():
    """run_pair.common_window: after both runs' first block with updates, before either ends; the
    rates from the blocks wholly inside it, worked out by hand below."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from run_pair import common_window

    def rows(times, rates):
        return [{"step": 100.0 * (i + 1), "updates_per_s": r, "wall_time": t} for i, (t, r) in enumerate(zip(times, rates))]

    a = rows([0, 10, 20, 30, 40], [float("nan"), 5, 6, 7, 8])
    b = rows([0, 15, 22, 29, 36, 43], [float("nan"), 1, 2, 3, 4, 9])
    start, end, rates = common_window({"a": a, "b": b})
    assert (start, end) == (15, 40)
    # a: blocks 20-30 and 30-40 (10-20 began before 15); b: 15-22, 22-29, 29-36 (36-43 ends after 40)
    assert rates["a"]["steps"] == 200 and rates["a"]["seconds"] == 20 and rates["a"]["steps_per_s"] == 10
    assert rates["b"]["steps"] == 300 and rates["b"]["seconds"] == 21 and rates["b"]["steps_per_s"] == pytest.approx(300 / 21)
    assert (rates["a"]["updates_per_s_min"], rates["a"]["updates_per_s_max"]) == (7, 8)
    assert (rates["b"]["updates_per_s_min"], rates["b"]["updates_per_s_max"]) == (2, 4)
    with pytest.raises(ValueError, match="no block of run 'b'"):
        common_window({"a": a, "b": rows([0, 15, 45], [float("nan"), 1, 2])})
    with pytest.raises(ValueError, match="at least two blocks"):
        common_window({"a": a, "b": b[:2]})


def test_run_pair_runs_two_trees_side_by_side(tmp_path):
    tiny = ["cartpole_swingup", "--algo", "safe", "--steps", "400", "--initial-steps", "100", "--block", "50",
            "--episode-steps", "100", "--hidden", "16", "--batch-size", "32", "--action-samples", "4", "--threads", "1"]  # fmt: skip
    script = [sys.executable, str(ROOT / "benchmarks" / "run_pair.py"), str(ROOT), str(ROOT), "--out"]
    done = subprocess.run([*script, str(tmp_path / "pair"), "--", *tiny], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:] + done.stdout[-2000:]
    for name in (f"a-{ROOT.name}", f"b-{ROOT.name}"):
        assert (tmp_path / "pair" / name / "blocks.csv").is_file()
        assert f"{name}: " in done.stdout and "steps with updates in the common window" in done.stdout, done.stdout
    assert f"b-{ROOT.name} / a-{ROOT.name}: " in done.stdout
    again = subprocess.run([*script, str(tmp_path / "pair"), "--", *tiny], cwd=ROOT, capture_output=True, text=True,
                           timeout=60)  # fmt: skip
    assert again.returncode != 0 and "exists" in again.stderr
