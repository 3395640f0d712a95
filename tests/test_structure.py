"""The package's shape: deep/'s parts import one way (root < agent, figures < run < studies < cli: RANKS),
the import graph has no cycle, and the commands that only read results start without torch. Anyone can rerun the graph check: ``python -m pytest tests/test_structure.py``."""

from __future__ import annotations

import ast
import graphlib
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results"
# The declared order of deep/'s parts (deep/__init__.py): a module imports only from its own part or
# from a part of a lower rank; parts of the same rank (agent, figures) do not import each other.
RANKS = {
    "deep.io": 0, "deep.seeding": 0, "deep.envs": 0,  # the root's modules that all parts use
    "deep.config": 1,
    "deep.agent": 2, "deep.figures": 2,  # the learner's math and acting; plots and learning curves
    "deep.run": 3,  # one run: training, checkpoints, evaluation, video, diagnosis
    "deep.studies": 4,  # studies, sweeps, reports
    "deep.cli": 5, "deep.__main__": 6, "deep": 6,  # the entry: the CLI, and `python -m deep` above it
}  # fmt: skip


def part(module: str) -> str | None:
    """The part of deep/ that ``module`` belongs to: the longest RANKS key that is it or its package."""
    keys = [k for k in RANKS if module == k or module.startswith(k + ".")]
    return max(keys, key=len) if keys else None


def module_name(path: Path, root: Path = ROOT) -> str:
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def deep_imports(path: Path, root: Path = ROOT) -> set[str]:
    """Every deep.* module ``path`` imports, at module level or inside functions (``root``: the tree)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("deep")}
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("deep"):
            for alias in node.names:  # "from deep import envs" names a module; "from deep.x import y" does not
                candidate = f"{node.module}.{alias.name}"
                found.add(candidate if (root / candidate.replace(".", "/")).exists()
                          or (root / f"{candidate.replace('.', '/')}.py").exists() else node.module)  # fmt: skip
    return found - {"deep"}


def import_graph(root: Path = ROOT) -> dict[str, set[str]]:
    """module -> the deep.* modules it imports, for every module of ``root``/deep."""
    return {module_name(p, root): deep_imports(p, root) - {module_name(p, root)}
            for p in sorted((root / "deep").rglob("*.py"))}  # fmt: skip


def wrong_imports(graph: dict[str, set[str]]) -> list[tuple[str, str]]:
    """(module, import) pairs that point into another part of the same or a higher rank."""
    return sorted((m, dep) for m, deps in graph.items() for dep in deps
                  if part(dep) != part(m) and RANKS[part(dep)] >= RANKS[part(m)])  # fmt: skip


def test_every_module_belongs_to_a_part():
    assert [m for m in import_graph() if part(m) is None] == []


def test_no_module_imports_from_its_own_rank_or_above():
    assert wrong_imports(import_graph()) == []


@pytest.mark.parametrize(
    "module, planted, expected",
    [
        ("agent/actor.py", "from deep.run.train import Run", ("deep.agent.actor", "deep.run.train")),  # upward
        ("agent/learner.py", "from deep.figures import plots", ("deep.agent.learner", "deep.figures.plots")),  # sideways
        ("figures/curves.py", "import deep.agent.networks", ("deep.figures.curves", "deep.agent.networks")),
        ("run/train.py", "from deep.studies.sweep import DONE_FILE", ("deep.run.train", "deep.studies.sweep")),
        ("config.py", "from deep.run import board", ("deep.config", "deep.run.board")),
    ],
)
def test_a_planted_wrong_import_is_found(tmp_path, module, planted, expected):
    shutil.copytree(ROOT / "deep", tmp_path / "deep", ignore=shutil.ignore_patterns("__pycache__", "*.toml"))
    path = tmp_path / "deep" / module
    path.write_text(path.read_text() + f"\n\ndef _planted():\n    {planted}\n")
    assert wrong_imports(import_graph(tmp_path)) == [expected]


def test_import_graph_has_no_cycle():
    graphlib.TopologicalSorter(import_graph()).prepare()  # raises CycleError naming the cycle


def without_torch(code: str) -> subprocess.CompletedProcess:
    """Run ``code`` in a fresh interpreter, then fail if torch got imported."""
    check = "\nimport sys\nassert 'torch' not in sys.modules, 'torch was imported'\n"
    return subprocess.run([sys.executable, "-c", code + check], cwd=ROOT, capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("module", ["deep.config", "deep.studies.report", "deep.studies.study", "deep.studies.sweep", "deep.figures.curves", "deep.cli"])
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
