"""Study descriptions (TOML) and their expansion into a deterministic list of runs.

A study names tasks, algorithms, seeds, the training length, sweep axes (RunConfig fields such as
``eps`` or ``safety_coeff``, each a list: the runs are the Cartesian product), shared training and
evaluation settings, and the resources one run needs. Shipped studies live in ``deep/studies/``
(``paper``, ``safety-coeff``, ``eps``, ``smoke``); :func:`load_study` takes such a name or a path.

Everything here is pure data: no training, no files written. See docs/reproduction.md.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from deep.config import ALGOS, EvalSettings, RunConfig, algos_taking, takes, takes_setting
from deep.envs.tasks import task_spec

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

# RunConfig fields set by the study's top level (task, algo, seed, steps) or by resources (device,
# threads: where a run executes is not part of what it is, so a study resumes on another machine).
TOP_LEVEL = ("task", "algo", "seed", "steps")
PLACEMENT = ("device", "threads")
STUDY_KEYS = ("name", "description", "tasks", "algos", "seeds", "steps", "axes", "train", "evaluate",
              "resources", "sweep")  # fmt: skip
ABBREVIATIONS = {"safety_coeff": "c"}  # short axis names in figure labels


@dataclass(frozen=True)
class Resources:
    """What one process (one run, or ``seeds_per_process`` runs packed) needs from the machine that
    executes it (Ray task options; local thread count)."""

    # CPUs and torch threads per process. None: ``ramu sweep`` places the runs by its measured rule
    # (deep/studies/sweep.py ``plan_placement``: one process per idle core, spare cores as threads).
    num_cpus: int | None = None
    num_gpus: float = 0.0
    device: str = "cpu"
    # Runs that differ only by seed train stacked in one process, up to this many (deep/studies/sweep.py);
    # num_cpus / num_gpus are then per process. 1 = one run per process (the measured CPU default,
    # benchmarks/README.md "Stacked seeds"; use 5 on a GPU). Stacking is never chosen for a study:
    # the placement rule only decides processes and threads.
    seeds_per_process: int = 1

    def validate(self) -> Resources:
        if self.num_cpus is not None and self.num_cpus < 1:
            raise ValueError(f"resources.num_cpus must be >= 1, got {self.num_cpus}")
        if self.seeds_per_process < 1:
            raise ValueError(f"resources.seeds_per_process must be >= 1, got {self.seeds_per_process}")
        if self.num_gpus < 0:
            raise ValueError(f"resources.num_gpus must be >= 0, got {self.num_gpus}")
        if self.device.startswith("cuda") and self.num_gpus == 0:
            raise ValueError(
                "resources.device is cuda but num_gpus is 0: give each run a GPU share (e.g. 0.25)"
            )
        return self


@dataclass(frozen=True)
class RunSpec:
    """One run of a study: its id (also its directory name) and the settings that define it.

    ``train`` holds RunConfig keyword arguments (task, algo, seed, steps, the axis values and the
    study's shared overrides; defaults are RunConfig's); ``evaluate`` holds EvalSettings ones.
    """

    run_id: str
    train: Mapping[str, Any]
    evaluate: Mapping[str, Any]
    axes: Mapping[str, Any] = field(default_factory=dict)

    @property
    def task(self) -> str:
        return self.train["task"]

    @property
    def algo(self) -> str:
        return self.train["algo"]

    @property
    def seed(self) -> int:
        return self.train["seed"]

    def identity(self) -> dict[str, Any]:
        """The JSON-able settings that make two runs the same run (compared before resuming)."""
        return {"run_id": self.run_id, "train": dict(self.train), "evaluate": dict(self.evaluate),
                "axes": dict(self.axes)}  # fmt: skip

    @classmethod
    def from_identity(cls, data: Mapping[str, Any]) -> RunSpec:
        return cls(data["run_id"], dict(data["train"]), dict(data["evaluate"]), dict(data.get("axes", {})))


@dataclass(frozen=True)
class Study:
    """A parsed study description (see the module docstring and deep/studies/*.toml)."""

    name: str
    tasks: tuple[str, ...]
    algos: tuple[str, ...]
    seeds: tuple[int, ...]
    steps: int
    axes: Mapping[str, tuple] = field(default_factory=dict)
    train: Mapping[str, Any] = field(default_factory=dict)
    evaluate: Mapping[str, Any] = field(default_factory=dict)
    resources: Resources = Resources()
    keep_checkpoints: bool = False
    description: str = ""

    def runs(self) -> list[RunSpec]:
        """Every run, seed-major (so a partial sweep already holds whole comparisons for the first
        seeds), then task, algorithm and the axes in the order written."""
        return expand(self)

    def with_settings(self, train: Mapping[str, Any] | None = None, evaluate: Mapping[str, Any] | None = None,
                      **fields_: Any) -> Study:  # fmt: skip
        """A copy with training/evaluation settings merged in and other fields replaced (tests, CLI)."""
        merged = dataclasses.replace(
            self,
            train={**self.train, **(train or {})},
            evaluate={**self.evaluate, **(evaluate or {})},
            **fields_,
        )
        return validate_study(merged)


def format_value(value: Any) -> str:
    """A stable short text for an axis value: 0.1 -> "0.1", 1e-05 -> "1e-05", "wang:0.75" as is."""
    return f"{value:g}" if isinstance(value, float) else str(value)


def run_id(task: str, algo: str, seed: int, axes: Mapping[str, Any]) -> str:
    """Directory-safe id from what distinguishes a run within a study, e.g.
    ``walker_run__ramu__eps0.15__seed3`` (task ids use "_", algorithm names "-": "__" separates)."""
    parts = [task, algo, *(f"{k}{format_value(v)}".replace(":", "-") for k, v in axes.items()), f"seed{seed}"]
    return "__".join(parts)


def variant_label(algo: str, axes: Mapping[str, Any]) -> str:
    """Human label of an (algorithm, axis values) variant, e.g. "safe c=0.15" or "ramu eps=0.05"."""
    return " ".join([algo, *(f"{ABBREVIATIONS.get(k, k)}={format_value(v)}" for k, v in axes.items())])


def expand(study: Study) -> list[RunSpec]:
    """The study's runs in a deterministic order (see Study.runs). An axis or [train] setting applies
    to the algorithms that use it (deep.config.takes_setting): ``[axes] risk_cost = [...]`` with
    algos safe and ramu gives one ramu run per value and one safe run, the baseline of them all."""
    runs = []
    for seed, task, algo in itertools.product(study.seeds, study.tasks, study.algos):
        names = [k for k in study.axes if takes_setting(algo, k)]
        settings = {k: v for k, v in study.train.items() if takes_setting(algo, k)}
        for values in itertools.product(*(study.axes[k] for k in names)):
            axes = dict(zip(names, values))
            train = {**settings, "task": task, "algo": algo, "seed": seed, "steps": study.steps, **axes}
            runs.append(RunSpec(run_id(task, algo, seed, axes), train, dict(study.evaluate), axes))
    return runs


def select(runs: Sequence[RunSpec], patterns: Sequence[str]) -> list[RunSpec]:
    """The runs whose id matches any of the shell-style ``patterns`` (all runs when none is given)."""
    if not patterns:
        return list(runs)
    return [r for r in runs if any(fnmatch.fnmatchcase(r.run_id, p) for p in patterns)]


def _check_keys(section: str, keys, allowed: Sequence[str]) -> None:
    unknown = sorted(set(keys) - set(allowed))
    if unknown:
        raise ValueError(
            f"study: unknown key(s) in {section}: {', '.join(unknown)}; allowed: {', '.join(allowed)}"
        )


def validate_study(study: Study) -> Study:
    """Raise ValueError naming the offending entry; return the study unchanged."""
    if not study.tasks or not study.algos or not study.seeds:
        raise ValueError(f"study {study.name!r}: tasks, algos and seeds must each name at least one entry")
    for task in study.tasks:
        task_spec(task)
    for algo in study.algos:
        if algo not in ALGOS:
            raise ValueError(f"study {study.name!r}: unknown algo {algo!r}; choose from {', '.join(ALGOS)}")
    for name, values in (("tasks", study.tasks), ("algos", study.algos), ("seeds", study.seeds)):
        if len(set(values)) != len(values):
            raise ValueError(f"study {study.name!r}: {name} has duplicates: {list(values)}")
    if study.steps < 1:
        raise ValueError(f"study {study.name!r}: steps must be >= 1, got {study.steps}")
    settable = [f.name for f in dataclasses.fields(RunConfig) if f.name not in TOP_LEVEL + PLACEMENT]
    _check_keys("[axes]", study.axes, settable)
    _check_keys("[train]", study.train, settable)
    _check_keys("[evaluate]", study.evaluate, [f.name for f in dataclasses.fields(EvalSettings)])
    for name, values in study.axes.items():
        if not values or len(set(values)) != len(values):
            raise ValueError(f"study {study.name!r}: axis {name} must be a non-empty list without duplicates")
        if name in study.train:
            raise ValueError(f"study {study.name!r}: {name} is both an axis and a [train] setting")
        shown: dict[str, Any] = {}
        for value in values:  # each value names its runs' directories: two that print alike would share one
            token = run_id("", "", 0, {name: value})
            if token in shown:
                raise ValueError(f"study {study.name!r}: axis {name} values {shown[token]!r} and {value!r} give the "
                                 f"same run id part {token.split('__')[2]!r} (numbers are written with 6 "
                                 "significant digits), so their runs would share a directory: make them differ there")
            shown[token] = value
    for name in [*study.axes, *study.train]:
        if not any(takes_setting(algo, name) for algo in study.algos):
            kind = "axis" if name in study.axes else "[train] setting"
            raise ValueError(f"study {study.name!r}: {kind} {name} applies to none of its algos "
                             f"({', '.join(study.algos)}); it is used by {', '.join(algos_taking(name))}")  # fmt: skip
    study.resources.validate()
    for spec in expand(study):  # every run as RunConfig.validate sees it, before any starts
        try:
            RunConfig(**spec.train).validate()
        except (TypeError, ValueError) as e:
            raise ValueError(f"study {study.name!r}: run {spec.run_id}: {e}") from None
    return study


def _is_int(value: Any) -> bool:
    return takes("int", value)


def check_types(section: str, values: Mapping[str, Any], cls) -> None:
    """Raise ValueError naming the first value of ``section`` whose TOML type ``cls``'s field does not
    take (deep.config.takes, the rule RunConfig.validate applies)."""
    annotations = {f.name: str(f.type) for f in dataclasses.fields(cls)}
    for key, value in values.items():
        if key in annotations and not takes(annotations[key], value):
            raise ValueError(f"study: {section} {key} must be of type {annotations[key]}, got {value!r}")


def _table(data: Mapping[str, Any], key: str) -> dict:
    """The study's [key] table (empty if absent); ValueError unless it is one."""
    value = data.get(key, {})
    if not isinstance(value, dict):
        raise ValueError(f"study: {key} must be a table ([{key}] with settings under it), got {value!r}")
    return dict(value)


def _list_of(key: str, value: Any, annotation: str, what: str) -> tuple:
    if not isinstance(value, list) or not all(takes(annotation, v) for v in value):
        raise ValueError(f"study: {key} must be a list of {what}, got {value!r}")
    return tuple(value)


def parse_study(data: Mapping[str, Any], name: str = "study") -> Study:
    """A Study from the dict of a parsed TOML file (``seeds`` may be a count n, meaning 0..n-1). Every
    value's type is checked: nothing is truncated or coerced silently."""
    _check_keys("the top level", data, STUDY_KEYS)
    seeds = data.get("seeds", 1)
    if _is_int(seeds):
        seeds = tuple(range(seeds))
    elif isinstance(seeds, list) and all(_is_int(s) for s in seeds):
        seeds = tuple(seeds)
    else:
        raise ValueError(f"study: seeds must be a count (an integer) or a list of integer seeds, got {seeds!r}")
    if not _is_int(data.get("steps", 1)):
        raise ValueError(f"study: steps must be an integer, got {data['steps']!r}")
    tasks = _list_of("tasks", data.get("tasks", []), "str", "task names")
    algos = _list_of("algos", data.get("algos", []), "str", "algorithm names")
    axes = _table(data, "axes")
    for axis, values in axes.items():
        if not isinstance(values, list):
            raise ValueError(f"study: axis {axis} must be a list of values, got {values!r}")
        for value in values:
            check_types("[axes]", {axis: value}, RunConfig)
    sweep = _table(data, "sweep")
    _check_keys("[sweep]", sweep, ("keep_checkpoints",))
    if not takes("bool", sweep.get("keep_checkpoints", False)):
        raise ValueError(f"study: [sweep] keep_checkpoints must be true or false, got {sweep['keep_checkpoints']!r}")
    resources_ = _table(data, "resources")
    _check_keys("[resources]", resources_, [f.name for f in dataclasses.fields(Resources)])
    train, evaluate = _table(data, "train"), _table(data, "evaluate")
    for section, values, cls in (("[train]", train, RunConfig),
                                 ("[evaluate]", evaluate, EvalSettings),
                                 ("[resources]", resources_, Resources)):  # fmt: skip
        check_types(section, values, cls)
    study = Study(
        name=str(data.get("name", name)),
        description=str(data.get("description", "")).strip(),
        tasks=tasks,
        algos=algos,
        seeds=seeds,
        steps=data.get("steps", 1_000_000),
        axes={k: tuple(v) for k, v in axes.items()},
        train=train,
        evaluate=evaluate,
        resources=Resources(**resources_),
        keep_checkpoints=sweep.get("keep_checkpoints", False),
    )
    return validate_study(study)


def shipped_studies() -> list[str]:
    """Names of the studies shipped in deep/studies/."""
    return sorted(p.name.removesuffix(".toml") for p in resources.files("deep.studies").iterdir()
                  if p.name.endswith(".toml"))  # fmt: skip


def study_text(name_or_path: str | Path) -> tuple[str, str]:
    """(text, name) of a shipped study name (e.g. "paper") or of a TOML file path."""
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists():
        if not path.exists():
            raise ValueError(f"study file {path} does not exist")
        return path.read_text(), path.stem
    shipped = resources.files("deep.studies") / f"{name_or_path}.toml"
    if not shipped.is_file():
        raise ValueError(
            f"unknown study {name_or_path!r}: give a TOML path or one of {', '.join(shipped_studies())}"
        )
    return shipped.read_text(), str(name_or_path)


def load_study(name_or_path: str | Path) -> Study:
    """Parse a shipped study (by name) or a study file (by path)."""
    text, name = study_text(name_or_path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"study {name}: invalid TOML: {e}") from None
    return parse_study(data, name)
