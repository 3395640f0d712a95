"""Hardware detection: bf16 counts as native only with AMX or AVX512-BF16 (or CUDA >= 8.0)."""

from __future__ import annotations

import pytest

from deep.run import hardware

SKYLAKE = """processor\t: 0
cpu family\t: 6
model\t\t: 85
model name\t: Intel(R) Xeon(R) Processor @ 2.00GHz
flags\t\t: fpu vme avx2 avx512f avx512dq avx512bw
processor\t: 1
cpu family\t: 6
model\t\t: 85
model name\t: Intel(R) Xeon(R) Processor @ 2.00GHz
flags\t\t: fpu vme avx2 avx512f avx512dq avx512bw
"""
SAPPHIRE_RAPIDS = SKYLAKE.replace("avx512bw", "avx512bw avx512_bf16 amx_bf16 amx_tile")


def test_cpuinfo_is_parsed_from_the_first_processor():
    model, flags = hardware.parse_cpuinfo(SKYLAKE)
    assert model == "Intel(R) Xeon(R) Processor @ 2.00GHz (family 6, model 85)"
    assert flags == {"fpu", "vme", "avx2", "avx512f", "avx512dq", "avx512bw"}


def test_cpu_without_family_and_model_is_its_model_name():
    text = "processor\t: 0\nmodel name\t: AMD EPYC\nflags\t\t: avx2\n"
    assert hardware.parse_cpuinfo(text) == ("AMD EPYC", frozenset({"avx2"}))


@pytest.mark.parametrize("text, native", [(SKYLAKE, False), (SAPPHIRE_RAPIDS, True),
                                          (SKYLAKE.replace("avx512bw", "avx512bw avx512_bf16"), True)])  # fmt: skip
def test_bf16_is_native_only_with_bf16_units(text, native, monkeypatch):
    monkeypatch.setattr(hardware, "cpu", lambda: hardware.parse_cpuinfo(text))
    assert hardware.bf16_native("cpu") is native
    assert hardware.resolve_precision("auto", "cpu") == ("bf16" if native else "fp32")
    assert hardware.resolve_precision("bf16", "cpu") == "bf16" and hardware.resolve_precision("fp32", "cpu") == "fp32"
    warning = hardware.bf16_warning("bf16", "cpu")
    assert (warning is None) is native
    if not native:
        assert "emulated" in warning and "--precision fp32" in warning and "2.00GHz" in warning
    assert hardware.bf16_warning("fp32", "cpu") is None


def test_describe_names_the_cpu_and_its_relevant_flags(monkeypatch):
    monkeypatch.setattr(hardware, "cpu", lambda: hardware.parse_cpuinfo(SAPPHIRE_RAPIDS))
    assert hardware.describe("cpu") == {
        "cpu": "Intel(R) Xeon(R) Processor @ 2.00GHz (family 6, model 85)", "cpu_flags": ["avx2", "avx512f", "avx512_bf16", "amx_bf16",
        "amx_tile"], "device": "cpu", "bf16_native": True,
    }  # fmt: skip
