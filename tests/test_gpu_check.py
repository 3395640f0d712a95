"""The pure helpers of benchmarks/gpu_check.py against closed-form values (the script itself runs in
tests/test_benchmarks.py)."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))  # as the script sees its siblings
import gpu_check  # noqa: E402
from gpu_check import Bound, compare_outputs, difference, hours_for, within  # noqa: E402


def test_hours_for_the_target_rate():
    # 5 seeds x 1e6 updates at 700 updates/s: 5e6 / 700 s = 7142.857 s = 1.984 h
    assert hours_for(700.0) == pytest.approx(5e6 / 700 / 3600)
    assert hours_for(700.0) == pytest.approx(1.98413, abs=1e-5)
    assert hours_for(100.0, seeds=1, steps=360_000) == pytest.approx(1.0)


def test_difference_is_max_abs_and_relative_norm():
    a = torch.tensor([3.0, 4.0])  # ||a|| = 5
    measured = difference(a, torch.tensor([3.0, 4.5]))
    assert measured["abs"] == pytest.approx(0.5)
    assert measured["rel"] == pytest.approx(0.1)
    assert difference(torch.zeros(3), torch.zeros(3)) == {"abs": 0.0, "rel": 0.0}
    assert difference(torch.zeros(1), torch.ones(1))["rel"] == math.inf
    with pytest.raises(ValueError, match="shapes"):
        difference(torch.zeros(2), torch.zeros(3))


def test_bounds_pass_at_the_limit_and_fail_beyond_it_or_on_nan():
    assert within({"abs": 0.01, "rel": 1.0}, Bound("abs", 0.01))
    assert not within({"abs": 0.0101, "rel": 0.0}, Bound("abs", 0.01))
    assert not within({"abs": 0.0, "rel": math.nan}, Bound("rel", 0.02))


def test_compare_outputs_fails_when_one_quantity_exceeds_its_bound():
    bounds = gpu_check.PARITY_BOUNDS["bf16"]
    reference = {name: torch.tensor([3.0, 4.0]) for name in bounds}
    close = {name: torch.tensor([3.0, 4.05]) for name in bounds}  # rel 0.01, abs 0.05
    passed, detail = compare_outputs(reference, close, bounds)
    assert not passed  # log temperatures: abs 0.05 > 0.01
    assert detail.count("EXCEEDED") == 1 and "log temperatures abs 5.00e-02" in detail
    close["log temperatures"] = torch.tensor([3.0, 4.005])
    assert compare_outputs(reference, close, bounds)[0]
    assert not compare_outputs(reference, close, gpu_check.PARITY_BOUNDS["fp32"])[0]  # 1e-4 is far tighter


def test_max_difference_over_dicts():
    expected = {"a": torch.zeros(2), "b": torch.ones(3)}
    assert gpu_check.max_difference(expected, {"a": torch.tensor([0.0, -0.25]), "b": torch.ones(3)}) == 0.25
    with pytest.raises(ValueError, match="different tensors"):
        gpu_check.max_difference(expected, {"a": torch.zeros(2)})


def test_a_step_that_raises_is_reported_as_fail_with_its_reason(capsys):
    message = "CUDA error: device-side assert\nmore lines"

    def broken():
        raise RuntimeError(message)

    (result,) = gpu_check.run_step("parity", broken)
    assert result.status == "FAIL" and result.detail.startswith("RuntimeError: CUDA error: device-side assert")
    assert "more lines" not in result.detail
    assert "(at tests/test_gpu_check.py:" in result.detail and ": raise RuntimeError(message))" in result.detail
    assert "parity: FAIL RuntimeError" in capsys.readouterr().out
    (ok,) = gpu_check.run_step("sync", lambda: [gpu_check.Result("sync", "PASS", "fine")])
    assert ok.status == "PASS"
