"""What the machine can do natively: the CPU model and whether bf16 matrix work runs in hardware.

bf16 is native on CPUs with AMX (``amx_bf16``) or AVX512-BF16 (``avx512_bf16``) and on CUDA devices of
compute capability 8.0 or newer; elsewhere oneDNN emulates it, measured 2.5x slower than float32 for
the RAMU update on a 2-core Xeon without either flag (benchmarks/README.md). ``precision = "auto"``
(deep/config.py) picks bf16 where it is native, else fp32; every run records what it ran on.
"""

from __future__ import annotations

import platform
from functools import cache
from pathlib import Path

BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")
SHOWN_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")  # what a speed figure depends on
EMULATED_BF16_SLOWDOWN = 2.5  # fp32 / bf16 update time on a CPU without bf16 units (benchmarks/README.md)


def parse_cpuinfo(text: str) -> tuple[str, frozenset[str]]:
    """(CPU, flags) from the text of /proc/cpuinfo (the first processor's entries).

    The CPU is the model name followed by "(family F, model M)" where cpuinfo gives them: virtual
    machines often show a bare "AMD EPYC" for Zen 1, 2 and 3 alike, which only the family and model
    tell apart.
    """
    fields: dict[str, str] = {}
    for line in text.splitlines():
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    model, family, number = fields.get("model name", ""), fields.get("cpu family"), fields.get("model")
    if family and number:
        model = f"{model} (family {family}, model {number})"
    return model, frozenset(fields.get("flags", "").split())


@cache
def cpu() -> tuple[str, frozenset[str]]:
    """This machine's (CPU model, flags); flags are empty where /proc/cpuinfo does not exist."""
    path = Path("/proc/cpuinfo")
    if not path.exists():
        return platform.processor() or platform.machine(), frozenset()
    return parse_cpuinfo(path.read_text(errors="replace"))


def cpu_bf16_native(flags: frozenset[str]) -> bool:
    return any(flag in flags for flag in BF16_CPU_FLAGS)


def bf16_native(device: str) -> bool:
    """Whether bf16 matrix work runs in hardware on ``device`` ("cpu", "cuda", "cuda:N")."""
    if device.startswith("cuda"):
        import torch  # only asked where the device is used

        return torch.cuda.is_available() and torch.cuda.get_device_capability(device) >= (8, 0)
    return cpu_bf16_native(cpu()[1])


def resolve_precision(precision: str, device: str) -> str:
    """``"auto"`` -> "bf16" where it is native on ``device``, else "fp32"; other values unchanged."""
    if precision != "auto":
        return precision
    return "bf16" if bf16_native(device) else "fp32"


def describe(device: str) -> dict:
    """What config.json records of the machine a run (or a part of it) ran on."""
    model, flags = cpu()
    return {"cpu": model, "cpu_flags": [f for f in SHOWN_FLAGS if f in flags], "device": device,
            "bf16_native": bf16_native(device)}  # fmt: skip


def bf16_warning(precision: str, device: str) -> str | None:
    """A warning for bf16 requested where it is emulated, with the measured cost and the alternative."""
    if precision != "bf16" or bf16_native(device):
        return None
    model = cpu()[0] or "this CPU"
    return (f"--precision bf16 on {model}, which has no bf16 units ({' / '.join(BF16_CPU_FLAGS)}): bf16 is emulated "
            f"there, measured {EMULATED_BF16_SLOWDOWN}x slower than fp32 for the RAMU update; use --precision fp32 "
            "(or auto), which is also the reference")  # fmt: skip
