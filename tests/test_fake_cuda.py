"""The fake accelerator (deep/agent/devices.py) and ``benchmarks/gpu_check.py --fake-cuda``: the CUDA path
traced on data-less tensors of a device apart from the CPU. Each check runs in a fresh interpreter:
registering the fake backend renames torch's PrivateUse1 backend for the rest of a process."""

from __future__ import annotations

import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def isolated(code: str, tmp_path: Path, files: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """Run ``code`` in a new interpreter, with benchmarks/ and ``tmp_path`` (holding ``files``) importable."""
    for name, text in (files or {}).items():
        (tmp_path / name).write_text(textwrap.dedent(text))
    env_path = f"{REPO / 'benchmarks'}:{tmp_path}"
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, cwd=REPO,
                          env={"PYTHONPATH": env_path, "PATH": "/usr/bin:/bin"}, timeout=600)  # fmt: skip


def test_the_fake_device_is_a_device_apart_whose_data_dependent_ops_raise(tmp_path):
    result = isolated(
        """
        import torch
        from deep.agent import devices
        from torch._subclasses.fake_tensor import DataDependentOutputException
        print("available outside:", devices.available("fakecuda"))
        with devices.fake_accelerator() as dev:
            print("available inside:", devices.available(dev))
            a = torch.ones(3, device=dev)
            layer = devices.to_device(torch.nn.Linear(3, 2), dev)
            loss = layer(a).sum()
            loss.backward()
            print("grad device:", layer.weight.grad.device)
            for name, op in [("mix", lambda: a + torch.ones(3)), ("item", lambda: a.sum().item()),
                             ("branch", lambda: bool(a.sum() > 0))]:
                try:
                    op()
                    print(name, "ran")
                except Exception as e:
                    print(name, "raised", type(e).__name__)
            print("0-dim cpu operand:", (a + torch.tensor(2.0)).device)
            g = devices.generator(dev, 3)
            print("generator stands for:", devices.generator_device(g), "draws on:", torch.rand(2, generator=g,
                  device=devices.generator_device(g)).device)
            print("host stand-in:", devices.host(a).tolist(), devices.host(a > 0).dtype)
            with devices.no_host_copies():
                for name, op in [("cpu", lambda: a.cpu()), ("to cpu", lambda: a.to("cpu")),
                                 ("copy_ to cpu", lambda: torch.empty(3).copy_(a)), ("host", lambda: devices.host(a)),
                                 ("to float", lambda: a.to(torch.float64))]:
                    try:
                        op()
                        print(name, "ran")
                    except devices.HostCopy as e:
                        print(name, "HostCopy:", e)
        print("real again:", type(torch.ones(1)).__name__, torch.ones(1).item())
        """,
        tmp_path,
    )
    out = result.stdout
    assert result.returncode == 0, result.stderr[-3000:]
    assert "available outside: False" in out and "available inside: True" in out
    assert "grad device: fakecuda:0" in out
    assert "mix raised FakeTensorDeviceMismatchError" in out
    assert "item raised DataDependentOutputException" in out and "branch raised DataDependentOutputException" in out
    assert "0-dim cpu operand: fakecuda:0" in out  # as CUDA allows
    assert "generator stands for: fakecuda:0 draws on: fakecuda:0" in out
    assert "host stand-in: [1.0, 1.0, 1.0] bool" in out
    for name in ("cpu", "to cpu", "copy_ to cpu", "host"):
        assert f"{name} HostCopy:" in out, name
    assert "to float ran" in out  # a dtype change on the device is no host copy
    assert "real again: Tensor 1.0" in out


def test_a_cuda_learner_refuses_to_start_without_a_device_and_the_fake_one_outside_its_context(tmp_path):
    result = isolated(
        """
        from deep.config import Hyperparameters
        from deep.agent.learner import Learner
        from deep.agent.update import target_spec
        for device in ("cuda", "fakecuda"):
            try:
                Learner(5, 1, target_spec("safe"), Hyperparameters(hidden=8), device, seeds=0)
            except ValueError as e:
                print(e)
        """,
        tmp_path,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "--device cuda requested but torch sees no such device" in result.stdout
    assert "--device fakecuda requested but torch sees no such device" in result.stdout


@pytest.mark.parametrize(
    "plant, expected",
    [
        ("out + torch.ones(out.shape[-1])", "FakeTensorDeviceMismatchError"),  # a CPU tensor meets the device
        ("out * out.sum().item()", "HostCopy: Tensor.item of a fakecuda tensor"),  # a host sync
        # a Python branch on a value (vmap, which stacks K = 2 members, refuses it first)
        ("out if out.sum() > 0 else -out",
         "DataDependentOutputException: aten._local_scalar_dense.default|vmap: .* data-dependent control flow"),
        ("out.cpu().to(out.device)", "HostCopy: Tensor.cpu of a fakecuda tensor"),  # a device-to-host copy
    ],
)
def test_a_planted_device_mismatch_or_host_sync_in_the_update_fails_the_trace_naming_op_and_line(
    plant, expected, tmp_path
):  # fmt: skip
    files = {"plant.py": f"""
        import torch
        import deep.agent.update

        original = deep.agent.update.perturbed_next_states

        def planted(*args, **kwargs):
            out = original(*args, **kwargs)
            return {plant}

        deep.agent.update.perturbed_next_states = planted
        """}
    result = isolated(
        """
        import gpu_check
        gpu_check.run_step("clean", lambda: gpu_check.trace_pure_update("ramu", "fp32", "paper"))
        import plant
        for fidelity in ("paper", "reference"):
            gpu_check.run_step(f"planted {fidelity}", lambda: gpu_check.trace_pure_update("ramu", "fp32", fidelity))
        gpu_check.run_step("planted learner", lambda: gpu_check.trace_learner(2, "paper"))
        """,
        tmp_path,
        files,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    lines = result.stdout.splitlines()
    assert lines[0].startswith("fake pure update ramu fp32 paper: PASS"), lines[0]
    planted_line = f"/plant.py:9: return {plant})"
    assert [line.split(":")[0] for line in lines[1:]] == ["planted paper", "planted reference", "planted learner"]
    for line in lines[1:]:
        assert ": FAIL " in line and re.search(expected, line) and planted_line in line, line


def test_the_fake_cuda_check_passes_and_covers_every_step():
    result = subprocess.run([sys.executable, "benchmarks/gpu_check.py", "--fake-cuda"], capture_output=True,
                            text=True, cwd=REPO, timeout=900)  # fmt: skip
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    out = result.stdout
    assert out.rstrip().endswith("no step failed")
    for algo in ("ramu", "safe", "mpo", "adv"):
        for precision in ("fp32", "bf16"):
            assert f"fake pure update {algo} {precision} paper: PASS" in out
            if algo != "adv":
                assert f"fake pure update {algo} {precision} reference: PASS" in out
    for fidelity in ("paper", "reference"):
        for k in (1, 5):
            assert f"fake learner K={k} ramu {fidelity}: PASS" in out
    assert "fake learner K=5 ramu reference: PASS 2 updates, 5 member(s)' metrics read at the block's end; 1 designed" in out
    assert "fake replay and actor: PASS" in out
    assert "fake Run blocks ramu: PASS" in out
    assert "fake Run blocks adv: PASS 20 initial steps, then 10 steps and updates and 1 adversary update" in out
