"""The package's shape: an import graph without cycles or upward arrows, and the commands that only read
results starting without torch. Anyone can rerun the graph check: ``python -m pytest tests/test_structure.py``."""

from __future__ import annotations

import ast
import graphlib
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results"
# Lower layers first; a module imports only from its own layer or below (no upward arrow).
LAYERS = (
    ("deep.envs", "deep.envs.params", "deep.envs.tasks", "deep.envs.env", "deep.board", "deep.io", "deep.seeding",
     "deep.normalizer", "deep.process", "deep.rundir", "deep.hardware"),
    ("deep.config",),
    ("deep.devices", "deep.targets", "deep.crpo", "deep.mpo", "deep.networks", "deep.replay", "deep.update", "deep.checkpoint",
     "deep.plots", "deep.study"),
    ("deep.learner", "deep.actor", "deep.curves"),
    ("deep.adversary",),
    ("deep.train",),
    ("deep.evaluate", "deep.video", "deep.diagnose"),
    ("deep.sweep", "deep.report"),
    ("deep.cli", "deep.__main__"),
)  # fmt: skip


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def deep_imports(path: Path) -> set[str]:
    """Every deep.* module ``path`` imports, at module level or inside functions."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("deep")}
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("deep"):
            for alias in node.names:  # "from deep import envs" names a module; "from deep.x import y" does not
                candidate = f"{node.module}.{alias.name}"
                found.add(candidate if (ROOT / candidate.replace(".", "/")).exists()
                          or (ROOT / f"{candidate.replace('.', '/')}.py").exists() else node.module)  # fmt: skip
    return found - {"deep"}


def import_graph() -> dict[str, set[str]]:
    return {module_name(p): deep_imports(p) - {module_name(p)} for p in sorted((ROOT / "deep").rglob("*.py"))
            if "studies" not in p.parts}  # fmt: skip


def test_every_module_has_a_layer():
    layered = {m for layer in LAYERS for m in layer}
    assert set(import_graph()) - {"deep"} == layered


def test_import_graph_has_no_cycle():
    graphlib.TopologicalSorter(import_graph()).prepare()  # raises CycleError naming the cycle


def test_no_module_imports_from_a_higher_layer():
    rank = {m: i for i, layer in enumerate(LAYERS) for m in layer}
    upward = [(m, dep) for m, deps in import_graph().items() for dep in deps
              if m in rank and dep in rank and rank[dep] > rank[m]]  # fmt: skip
    assert upward == []


def without_torch(code: str) -> subprocess.CompletedProcess:
    """Run ``code`` in a fresh interpreter, then fail if torch got imported."""
    check = "\nimport sys\nassert 'torch' not in sys.modules, 'torch was imported'\n"
    return subprocess.run([sys.executable, "-c", code + check], cwd=ROOT, capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("module", ["deep.config", "deep.report", "deep.study", "deep.sweep", "deep.curves", "deep.cli"])
def test_reading_modules_import_without_torch(module):
    result = without_torch(f"import {module}")
    assert result.returncode == 0, result.stderr


def test_report_plot_and_sweep_list_run_without_torch(tmp_path):
    run = next((RESULTS / "learning" / "runs").iterdir())
    code = (
        "from deep.cli import main\n"
        f"assert main(['sweep', 'smoke', '--out', {str(tmp_path / 'sweep')!r}, '--list']) == 0\n"
        f"assert main(['report', {str(RESULTS / 'learning')!r}, '--out', {str(tmp_path / 'report')!r}]) == 0\n"
        f"assert main(['plot', {str(run)!r}, '--out', {str(tmp_path / 'plot.png')!r}]) == 0\n"
    )
    result = without_torch(code)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "report" / "summary.md").exists() and (tmp_path / "plot.png").exists()
