"""``ramu sweep STUDY --out DIR``: every run of a study (train, then evaluate), resumable, in parallel.

Layout: DIR/study.json (the expanded study), DIR/runs/<run_id>/ holding the run files of deep/run/train.py
(config.json, episodes.csv, blocks.csv, checkpoint.pt, policy.pt, eval/evaluation.csv, eval/*.png) plus:

- ``spec.json``  the run's identity (settings), written before it starts; a later sweep whose study
  gives the same id different settings refuses to touch the directory (reported as a failure);
- ``done.json``  the completion marker, written atomically after the evaluation: finished runs are
  skipped;
- ``error.json`` why the last attempt failed (removed when an attempt starts);
- ``worker.log`` the process's stdout/stderr (the first run of a stacked group holds it).

and DIR/parts.csv, one row when a part (one ``ramu sweep`` that has runs to do) starts and one when it
ends: the code's commit, start and end (UTC), wall seconds, the outcome and the CPU model. A part
killed with its process (a machine restart, a session's end) leaves only its start row; the next part
closes it with a ``killed`` row timed at the last file its runs wrote.

A run with a ``checkpoint.pt`` but no ``done.json`` was interrupted: it resumes from the checkpoint
(``train(..., resume=True)`` continues exactly). A failure is recorded and the others go on;
the sweep exits non-zero if any run failed.

Packing: runs that differ only by seed train stacked in one process, up to ``[resources]
seeds_per_process`` (``--seeds-per-process``; default 1) of them, with the same files per run as
when trained alone (deep/run/train.py). Skipping, resuming and failures stay per run: a group is
formed from the runs still to do whose checkpoints are at the same step, and a run whose numbers
go non-finite fails alone while the rest of its group finishes. ``adv`` runs are never stacked.

Placement (``plan_placement``, printed at the start and recorded in every done.json): unless the
study's ``num_cpus`` or ``--num-cpus`` / ``--workers`` say otherwise, as many processes run side by
side as the machine has idle usable CPUs, and the idle CPUs are shared out among them as torch
threads (1 run on 2 idle cores: 2 threads; 2 or more: 2 at a time, 1 thread each; the rest queue).

Backends: ``local`` starts one fresh 'spawn' process per group, at most the placement's processes at
a time (a group that dies, e.g. killed for memory, costs only itself, unlike a concurrent.futures
pool, which breaks for every queued run; and each process's replay buffers and MuJoCo models are
freed when it ends). ``--workers 0`` runs in this process (debugging). ``ray`` submits every group as
a Ray task with ``num_cpus`` (default 1) / ``num_gpus`` (one fresh worker per task), on
``--ray-address`` or a local instance. ``num_cpus``/``num_gpus`` are per process (group); each
process uses that many torch threads on either backend.
"""

from __future__ import annotations

import argparse
import calendar
import csv
import dataclasses
import json
import multiprocessing
import os
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from multiprocessing.connection import wait
from pathlib import Path

from tqdm import tqdm

from deep.config import EvalSettings, RunConfig
from deep.io import ERROR_FILE, UTC_FORMAT, append_row, atomic_text, read_json, utc, write_error
from deep.run import hardware, rundir
from deep.run.process import busy_cpus, die_with_parent, keep_freed_memory, threads_for, usable_cpus
from deep.studies.study import Resources, RunSpec, Study, load_study, select, shipped_studies

SPEC_FILE, DONE_FILE, LOG_FILE, PARTS_FILE = "spec.json", "done.json", "worker.log", "parts.csv"
PART_FIELDS = ("event", "commit", "start_utc", "end_utc", "wall_s", "outcome", "cpu")
EVAL_DIR = "eval"
POLL_SECONDS = 2.0

# (specs, run_dirs, resume, device) -> {run_id: error} for the runs of the group that failed alone.
# A group is up to seeds_per_process runs that differ only by seed, trained stacked in one process.
Runner = Callable[[Sequence[RunSpec], Sequence[Path], bool, str], dict[str, str]]


@dataclass(frozen=True)
class Outcome:
    """How one run of a sweep ended: "done", "skipped" (finished before) or "failed" (with why)."""

    run_id: str
    status: str
    seconds: float = 0.0
    error: str = ""


# --- functional core -----------------------------------------------------------------------------
def run_dir_of(out: Path, spec: RunSpec) -> Path:
    return Path(out) / "runs" / spec.run_id


def is_finished(run_dir: Path, spec: RunSpec) -> bool:
    """Whether the run's completion marker exists and belongs to these settings."""
    done = read_json(Path(run_dir) / DONE_FILE)
    return done is not None and done.get("spec") == spec.identity()


def changed_settings(old: dict, new: dict) -> list[str]:
    """Lines "section.key: old -> new" for every setting that differs between two RunSpec identities."""
    changes = []
    for section in ("train", "evaluate", "axes"):
        before, after = old.get(section, {}), new.get(section, {})
        changes += [f"{section}.{k}: {before.get(k)!r} -> {after.get(k)!r}"
                    for k in sorted(set(before) | set(after)) if before.get(k) != after.get(k)]  # fmt: skip
    return changes


def settings_conflict(run_dir: Path, spec: RunSpec) -> str:
    """A message if ``run_dir`` holds a run with other settings than ``spec``, else ""."""
    old = read_json(Path(run_dir) / SPEC_FILE)
    if old is None or old == spec.identity():
        return ""
    changes = "; ".join(changed_settings(old, spec.identity()))
    return f"{run_dir} holds this run with other settings ({changes}); delete it or sweep into another --out"


def threads_per_run(resources: Resources) -> int | None:
    """Torch threads of one run: the CPUs it was given (so local and Ray runs compute alike); None
    (torch's count stays) where the placement has not set them."""
    return resources.num_cpus


@dataclass(frozen=True)
class Placement:
    """Where a sweep's processes run: up to ``processes`` side by side (the other groups queue; 0: as
    Ray schedules them), ``threads`` torch threads each, up to ``seeds_per_process`` runs stacked in
    each; ``groups`` processes to run; ``why``: what the plan came from. Printed at the start and
    recorded in every run's done.json; the runs' ids and settings do not depend on it."""

    processes: int
    threads: int
    seeds_per_process: int
    groups: int
    why: str

    def describe(self) -> str:
        side = max(1, min(self.processes, self.groups))
        where = "as Ray schedules them" if not self.processes else f"{side} side by side, {-(-self.groups // side)} round(s)"
        return (f"placement: {self.groups} process(es), {where}; {self.threads} torch thread(s) and up to "
                f"{self.seeds_per_process} seed(s) each ({self.why})")  # fmt: skip


def plan_placement(groups: int, resources: Resources, workers: int | None, usable: int, busy: float,
                   backend: str = "local") -> Placement:  # fmt: skip
    """The measured rule (benchmarks/README.md "Placement of a sweep"): one process per group, as many
    side by side as there are idle usable CPUs (``usable`` minus the ``busy`` that other processes
    keep busy, at least one), and the idle CPUs shared out among them as torch threads. On 2 idle
    cores: 1 run gets 2 threads; 2 or more run 2 at a time on 1 thread each (2 single-seed processes
    trained 2 seeds 1.6-1.7x faster than a stack of 2 on 2 threads). A study's ``num_cpus`` (or
    ``--num-cpus``) fixes the threads, ``--workers`` the processes; stacking (``seeds_per_process``)
    is only ever what the study or ``--seeds-per-process`` says. On Ray the cluster places the
    processes: ``num_cpus`` each (default 1)."""
    given = [name for name, value in (("num_cpus", resources.num_cpus), ("--workers", workers)) if value]
    if backend == "ray":
        return Placement(0, resources.num_cpus or 1, resources.seeds_per_process, groups,
                         "Ray's scheduler; " + (", ".join(given) + " given" if given else "num_cpus 1 each"))  # fmt: skip
    idle = threads_for(usable, busy)
    if resources.num_cpus is not None:
        threads = resources.num_cpus
        processes = workers or max(1, min(groups, idle // threads))
    else:
        processes = workers or max(1, min(groups, idle))
        threads = max(1, idle // processes)
    why = f"{usable} usable CPU(s), {busy:.1f} kept busy by other processes"
    return Placement(processes, threads, resources.seeds_per_process, groups,
                     why + (f"; {', '.join(given)} given" if given else ""))  # fmt: skip


def status_line(outcomes: Sequence[Outcome], running: int) -> str:
    counts = {s: sum(o.status == s for o in outcomes) for s in ("done", "skipped", "failed")}
    return f"running {running}, done {counts['done']}, skipped {counts['skipped']}, failed {counts['failed']}"


def failure_summary(outcomes: Sequence[Outcome], out: Path) -> str:
    """One line per failed run: its id, the error's last line and where the full traceback is."""
    failed = [o for o in outcomes if o.status == "failed"]
    lines = [f"{len(failed)} run(s) failed:"]
    for o in failed:
        lines.append(f"  {o.run_id}: {o.error.strip().splitlines()[-1] if o.error.strip() else '?'}")
        lines.append(f"    see {Path(out) / 'runs' / o.run_id / ERROR_FILE}")
    return "\n".join(lines)


def stack_key(spec: RunSpec) -> str:
    """What a run is apart from its seed: runs with equal keys can train stacked in one process."""
    train = {k: v for k, v in spec.train.items() if k != "seed"}
    return json.dumps({"train": train, "evaluate": dict(spec.evaluate), "axes": dict(spec.axes)}, sort_keys=True)


def checkpoint_step(run_dir: Path) -> int:
    """The environment step of run_dir/checkpoint.pt (0 if there is none). Memory-mapped: the replay
    buffer inside is not read."""
    path = Path(run_dir) / "checkpoint.pt"
    if not path.exists():
        return 0
    from deep.run.checkpoint import load_checkpoint  # torch: only where a checkpoint is read

    try:
        return int(load_checkpoint(path, mmap=True)["collector"]["step"])
    except (ValueError, KeyError, RuntimeError, OSError):
        return -1  # unreadable: its own group, where the run's resume reports what is wrong


def pack(specs: Sequence[RunSpec], seeds_per_process: int, steps: Callable[[RunSpec], int]) -> list[list[RunSpec]]:
    """Groups of at most ``seeds_per_process`` runs that differ only by seed and whose checkpoints are
    at the same step (``steps(spec)``; 0 for a fresh run), in run order. ``adv`` runs are never
    stacked (their adversary learner is one seed's)."""
    groups: dict[tuple, list[list[RunSpec]]] = {}
    order: list[list[RunSpec]] = []
    for spec in specs:
        size = 1 if spec.algo == "adv" else seeds_per_process
        chunks = groups.setdefault((stack_key(spec), steps(spec)), [])
        if not chunks or len(chunks[-1]) >= size:
            chunks.append([])
            order.append(chunks[-1])
        chunks[-1].append(spec)
    return order


# --- one group of runs -----------------------------------------------------------------------------
def train_and_evaluate(specs: Sequence[RunSpec], run_dirs: Sequence[Path], resume: bool,
                       device: str = "cpu") -> dict[str, str]:  # fmt: skip
    """The real runner: train the group stacked (resuming if asked), then evaluate each run into
    run_dir/eval. A run that fails alone (non-finite numbers, its evaluation) is returned with its
    error; the others finish."""
    from deep.run.evaluate import evaluate  # torch: the worker's side
    from deep.run.train import train

    configs = [RunConfig(**spec.train, device=device).validate() for spec in specs]
    settings = [EvalSettings(**spec.evaluate).validate() for spec in specs]
    run = train(configs, run_dirs, resume=resume, progress=False, overwrite=True)  # the sweep's own run dirs
    errors = {specs[k].run_id: message for k, message in run.failures.items()}
    for spec, run_dir, setting in zip(specs, run_dirs, settings):
        if spec.run_id not in errors:
            try:
                evaluate(run_dir, setting, Path(run_dir) / EVAL_DIR, progress=False, force=True)  # unfinished: redone
            except Exception:
                errors[spec.run_id] = traceback.format_exc()
    return errors


@dataclass(frozen=True)
class EachRun:
    """A Runner made of a function of one run ``fn(spec, run_dir, resume, device)`` called for each
    run of the group in turn (an exception fails that run only). Picklable, for worker processes."""

    fn: Callable[[RunSpec, Path, bool, str], None]

    def __call__(self, specs, run_dirs, resume, device) -> dict[str, str]:
        errors = {}
        for spec, run_dir in zip(specs, run_dirs):
            try:
                self.fn(spec, run_dir, resume, device)
            except Exception:
                errors[spec.run_id] = traceback.format_exc()
        return errors


def remove_spare_checkpoint(run_dir: Path) -> None:
    """Remove a finished run's checkpoint, left by a close-out killed between its done.json and the
    removal (a sweep without keep_checkpoints keeps only policy.pt; the checkpoint holds the replay
    buffer, ~GB at 1e6 steps)."""
    (Path(run_dir) / "checkpoint.pt").unlink(missing_ok=True)


def record_failure(run_dir: Path, spec: RunSpec, error: str) -> Outcome:
    """A failed Outcome, its error saved in run_dir/error.json, unless another live process holds the
    run directory (a worker of an earlier sweep): then nothing is written and the Outcome says so."""
    try:
        with rundir.exclusive([run_dir], "ramu sweep"):
            write_error(run_dir, error, run_id=spec.run_id)
    except rundir.RunDirectoryBusy as busy:
        return Outcome(spec.run_id, "failed", error=f"not written: {busy}")
    return Outcome(spec.run_id, "failed", error=error)


def execute_group(specs: Sequence[RunSpec], run_dirs: Sequence[Path | str], runner: Runner = train_and_evaluate,
                  resources: Resources | None = None, keep_checkpoint: bool = False,
                  placement: Placement | None = None) -> list[Outcome]:  # fmt: skip
    """Run a group of study runs to completion in this process, stacked (skip the finished ones,
    resume if interrupted); never raises for the runs' own errors: each is saved in its
    run_dir/error.json and returned as a failed Outcome. One Outcome per run, in order. The sweep's
    ``placement`` goes into each done.json."""
    run_dirs, resources = [Path(d) for d in run_dirs], resources or Resources()
    outcomes: dict[str, Outcome] = {}
    todo: list[tuple[RunSpec, Path]] = []
    for spec, run_dir in zip(specs, run_dirs):
        if is_finished(run_dir, spec):
            if not keep_checkpoint:
                remove_spare_checkpoint(run_dir)
            outcomes[spec.run_id] = Outcome(spec.run_id, "skipped")
            continue
        run_dir.mkdir(parents=True, exist_ok=True)
        conflict = settings_conflict(run_dir, spec)
        if conflict:
            outcomes[spec.run_id] = record_failure(run_dir, spec, conflict)
            continue
        (run_dir / ERROR_FILE).unlink(missing_ok=True)
        atomic_text(json.dumps(spec.identity(), indent=2) + "\n", run_dir / SPEC_FILE)
        todo.append((spec, run_dir))
    if todo:
        group, dirs = [s for s, _ in todo], [d for _, d in todo]
        import torch  # the worker's side: a sweep that only plans or lists never imports it

        start, threads = time.perf_counter(), torch.get_num_threads()
        run_threads = threads_per_run(resources) or threads
        try:
            torch.set_num_threads(run_threads)
            errors = runner(group, dirs, (dirs[0] / "checkpoint.pt").exists(), resources.device)
        except Exception:  # the group's failure must not stop the sweep: save it, report it
            errors = dict.fromkeys((s.run_id for s in group), traceback.format_exc())
        finally:  # --workers 0 runs in the caller's process: leave its thread count as it was
            torch.set_num_threads(threads)
        seconds = time.perf_counter() - start
        for spec, run_dir in todo:
            if spec.run_id in errors:
                outcomes[spec.run_id] = record_failure(run_dir, spec, errors[spec.run_id])
                continue
            marker = {"spec": spec.identity(), "seconds": seconds, "finished": time.time(),
                      "evaluation": f"{EVAL_DIR}/evaluation.csv", "stacked_with": [s.run_id for s in group],
                      "torch_threads": run_threads,
                      "placement": dataclasses.asdict(placement) if placement else None}  # fmt: skip
            # done.json first: a kill between the two leaves a finished run with a spare checkpoint (removed
            # by the next sweep), never an unfinished run without one (which would retrain from scratch).
            atomic_text(json.dumps(marker, indent=2) + "\n", run_dir / DONE_FILE)
            if not keep_checkpoint:  # full state incl. replay buffer (~GB at 1e6 steps); policy.pt stays
                (run_dir / "checkpoint.pt").unlink(missing_ok=True)
            outcomes[spec.run_id] = Outcome(spec.run_id, "done", seconds)
    return [outcomes[spec.run_id] for spec in specs]


def outcome_after_exit(run_dir: Path, spec: RunSpec, exitcode: int | None) -> Outcome:
    """What a finished worker process left behind: its marker, its error, or only its exit code."""
    if is_finished(run_dir, spec):
        done = read_json(run_dir / DONE_FILE) or {}
        return Outcome(spec.run_id, "done", float(done.get("seconds", 0.0)))
    saved = read_json(run_dir / ERROR_FILE)
    if saved is not None and exitcode == 0:
        return Outcome(spec.run_id, "failed", error=saved["error"])
    return record_failure(
        run_dir, spec, f"worker process died (exit code {exitcode}); rerun the sweep to resume"
    )


def _process_main(specs: Sequence[RunSpec], run_dirs: Sequence[str], runner: Runner, resources: Resources,
                  keep: bool, placement: Placement | None = None, parent_pid: int | None = None) -> list[Outcome]:  # fmt: skip
    """Entry point of a worker process (local or Ray, one per group): output goes to the first run's
    worker.log; the others' worker.log says where. ``parent_pid`` (the local backend's sweep): the
    worker dies with it (die_with_parent). The runs' directories stay locked for the worker's life;
    if another live process holds one, the worker writes nothing and exits."""
    if parent_pid is not None:
        die_with_parent(parent_pid)
    try:
        with rundir.exclusive([Path(d) for d in run_dirs], "ramu sweep worker"):
            return _worker(specs, run_dirs, runner, resources, keep, placement)
    except rundir.RunDirectoryBusy as busy:
        return [Outcome(spec.run_id, "failed", error=f"not written: {busy}") for spec in specs]


def _worker(specs: Sequence[RunSpec], run_dirs: Sequence[str], runner: Runner, resources: Resources,
            keep: bool, placement: Placement | None) -> list[Outcome]:  # fmt: skip
    keep_freed_memory()
    for i, run_dir in enumerate(run_dirs):
        Path(run_dir).mkdir(parents=True, exist_ok=True)
        if i:
            with open(Path(run_dir) / LOG_FILE, "a") as log:
                log.write(f"trained stacked with {specs[0].run_id}; output in {Path(run_dirs[0]) / LOG_FILE}\n")
    with open(Path(run_dirs[0]) / LOG_FILE, "a") as log:
        sys.stdout.flush(), sys.stderr.flush()
        os.dup2(log.fileno(), 1)
        os.dup2(log.fileno(), 2)
    return execute_group(specs, run_dirs, runner, resources, keep, placement)


# --- backends ------------------------------------------------------------------------------------
def trained_steps(run_dir: Path) -> int:
    """Environment steps a run has logged so far (last row of its blocks.csv), 0 if none."""
    try:
        with open(Path(run_dir) / "blocks.csv", "rb") as f:
            f.seek(max(0, f.seek(0, os.SEEK_END) - 4096))
            last = f.read().decode(errors="replace").strip().splitlines()[-1]
        return int(last.split(",")[0])
    except (OSError, IndexError, ValueError):  # absent, empty, or only the header so far
        return 0


class Progress:
    """tqdm over runs; its status line counts runs by state and the running runs' steps."""

    def __init__(self, total: int, out: Path, enabled: bool) -> None:
        self.out, self.outcomes = Path(out), []
        self.bar = tqdm(total=total, unit="run", disable=not enabled, dynamic_ncols=True, file=sys.stderr)

    def finish(self, outcome: Outcome, running: Sequence[RunSpec] = ()) -> None:
        self.outcomes.append(outcome)
        self.bar.update(1)
        if outcome.status == "failed":
            self.bar.write(f"FAILED {outcome.run_id} (see {self.out / 'runs' / outcome.run_id / ERROR_FILE})")
        self.show(running)

    def show(self, running: Sequence[RunSpec]) -> None:
        if self.bar.disable:
            return
        line = status_line(self.outcomes, len(running))
        if running:
            done = sum(trained_steps(run_dir_of(self.out, s)) for s in running)
            line += f"; running runs at {done:,}/{sum(s.train['steps'] for s in running):,} steps"
        self.bar.set_postfix_str(line, refresh=True)

    def close(self) -> list[Outcome]:
        self.bar.close()
        return self.outcomes


def run_inline(groups: Sequence[Sequence[RunSpec]], out: Path, runner: Runner, resources: Resources, keep: bool,
               placement: Placement, progress: Progress) -> None:  # fmt: skip
    """--workers 0: every group in this process, one after the other (debugging; no isolation)."""
    for group in groups:
        progress.show(group)
        for outcome in execute_group(group, [run_dir_of(out, s) for s in group], runner, resources, keep, placement):
            progress.finish(outcome)


def run_local(groups: Sequence[Sequence[RunSpec]], out: Path, runner: Runner, resources: Resources, keep: bool,
              placement: Placement, progress: Progress) -> None:  # fmt: skip
    """At most ``placement.processes`` groups at a time, each in a fresh 'spawn' process."""
    context = multiprocessing.get_context("spawn")  # no forked torch/MuJoCo state; CUDA-safe
    queue, running = list(groups), {}
    running_specs = lambda: [s for group, _ in running.values() for s in group]  # noqa: E731
    try:
        while queue or running:
            while queue and len(running) < placement.processes:
                group = queue.pop(0)
                args = (group, [str(run_dir_of(out, s)) for s in group], runner, resources, keep, placement, os.getpid())
                process = context.Process(target=_process_main, args=args, name=group[0].run_id)
                process.start()
                running[process.sentinel] = (group, process)
            progress.show(running_specs())
            for sentinel in wait(list(running), timeout=POLL_SECONDS):
                group, process = running.pop(sentinel)
                process.join()
                for spec in group:
                    progress.finish(outcome_after_exit(run_dir_of(out, spec), spec, process.exitcode), running_specs())
    finally:  # interrupted: stop the children; their checkpoints let the next sweep resume them
        for _, process in running.values():
            process.terminate()
            process.join()


def run_ray(groups: Sequence[Sequence[RunSpec]], out: Path, runner: Runner, resources: Resources, keep: bool,
            placement: Placement, address: str | None, workers: int | None, progress: Progress) -> None:  # fmt: skip
    """Every group a Ray task needing the study's CPUs/GPUs; ``out`` must be visible to every node."""
    try:
        import ray
    except ImportError:
        raise ValueError("--backend ray needs Ray: pip install 'ramu[ray]'") from None
    started_here = not ray.is_initialized()
    if started_here:  # joins ADDRESS, or starts a local instance (sized by --workers if given)
        local_cpus = workers * resources.num_cpus if address is None and workers else None
        ray.init(address=address, num_cpus=local_cpus, include_dashboard=False, log_to_driver=False)
    # A fresh worker per group (max_calls=1) frees its memory and GPU afterwards; no automatic retries:
    # rerunning the sweep resumes interrupted runs from their checkpoints.
    options = {
        "num_cpus": resources.num_cpus,
        "num_gpus": resources.num_gpus,
        "max_calls": 1,
        "max_retries": 0,
    }
    task = ray.remote(**options)(_process_main)
    running_specs = lambda: [s for group in pending.values() for s in group]  # noqa: E731
    try:
        pending = {
            task.remote(group, [str(run_dir_of(out, s)) for s in group], runner, resources, keep, placement): group
            for group in groups
        }
        while pending:
            progress.show(running_specs())
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=POLL_SECONDS)
            for ref in ready:
                group = pending.pop(ref)
                try:
                    outcomes = ray.get(ref)
                except Exception as e:  # the worker itself died (node lost, killed for memory)
                    outcomes = [record_failure(run_dir_of(out, s), s, f"Ray task failed: {e}") for s in group]
                for outcome in outcomes:
                    progress.finish(outcome, running_specs())
    finally:
        if started_here:
            ray.shutdown()


def sweep(study: Study, out: Path, backend: str = "local", workers: int | None = None,
          ray_address: str | None = None, runner: Runner = train_and_evaluate, only: Sequence[str] = (),
          progress: bool = True) -> list[Outcome]:  # fmt: skip
    """Run every (selected) run of ``study`` under ``out``; returns one Outcome per run, in run order.

    Runs that differ only by seed are packed into groups of up to ``study.resources.seeds_per_process``
    (``pack``), one process each. ``runner(specs, run_dirs, resume, device)`` does the work of one
    group (default: train stacked, then evaluate each run); tests inject fakes. Finished runs are
    skipped before any process starts.
    """
    if backend not in ("local", "ray"):
        raise ValueError(f"--backend must be local or ray, got {backend!r}")
    if workers is not None and workers < 0:
        raise ValueError(f"--workers must be >= 0, got {workers}")
    out = Path(out)
    specs = select(study.runs(), only)
    if not specs:
        raise ValueError(f"no run of study {study.name!r} matches --only {' '.join(only)}")
    with rundir.exclusive([out], "ramu sweep"):
        return _sweep(study, out, specs, backend, workers, ray_address, runner, progress)


def changed_study_keys(old: dict, new: dict) -> list[str]:
    """The top-level keys of two study records (study.json) whose values differ; where the runs execute
    (resources) may change."""
    return sorted(k for k in (set(old) | set(new)) - {"resources"} if old.get(k) != new.get(k))


def _sweep(study: Study, out: Path, specs: Sequence[RunSpec], backend: str, workers: int | None,
           ray_address: str | None, runner: Runner, progress: bool) -> list[Outcome]:  # fmt: skip
    """sweep()'s work, holding the sweep directory's lock."""
    record = json.loads(json.dumps(study_record(study)))  # as study.json holds it (lists, not tuples)
    old = read_json(out / "study.json")
    changed = changed_study_keys(old, record) if old is not None else []
    if changed:
        raise ValueError(f"{out} holds a sweep of another version of this study (changed: {', '.join(changed)}); "
                         "nothing was changed: sweep into another --out, or put the study back as it was")  # fmt: skip
    atomic_text(json.dumps(record, indent=2) + "\n", out / "study.json")
    bar = Progress(len(specs), out, progress)
    todo = []
    for spec in specs:
        if is_finished(run_dir_of(out, spec), spec):
            if not study.keep_checkpoints:
                remove_spare_checkpoint(run_dir_of(out, spec))
            bar.finish(Outcome(spec.run_id, "skipped"))
        else:
            todo.append(spec)
    keep = study.keep_checkpoints
    groups = pack(todo, study.resources.seeds_per_process, lambda s: checkpoint_step(run_dir_of(out, s)))
    placement = plan_placement(len(groups), study.resources, 1 if workers == 0 else workers, usable_cpus(),
                               busy_cpus() if groups and backend == "local" else 0.0, backend)  # fmt: skip
    resources = dataclasses.replace(study.resources, num_cpus=placement.threads)
    if groups:
        print(f"ramu sweep: {placement.describe()}", flush=True)
        close_killed_parts(out)
        part = {"commit": rundir.source_commit() or "", "start_utc": utc(time.time()), "cpu": hardware.cpu()[0]}
        append_part(out, {"event": "start", **part})
        start = time.monotonic()
    ending = "stopped"  # an exception (a Ctrl-C included) leaves the part on the way out
    try:
        if backend == "ray":
            run_ray(groups, out, runner, resources, keep, placement, ray_address, workers, bar)
        elif workers == 0:
            run_inline(groups, out, runner, resources, keep, placement, bar)
        else:
            run_local(groups, out, runner, resources, keep, placement, bar)
        ending = "finished"
    finally:
        outcomes = bar.close()
        if groups:
            append_part(out, {"event": "end", **part, "end_utc": utc(time.time()),
                              "wall_s": round(time.monotonic() - start),
                              "outcome": f"{ending}: {status_line(outcomes, 0).removeprefix('running 0, ')}"})  # fmt: skip
    order = {s.run_id: i for i, s in enumerate(specs)}
    return sorted(outcomes, key=lambda o: order[o.run_id])


def read_parts(out: Path) -> list[dict]:
    """DIR/parts.csv's rows (none before the first part)."""
    path = Path(out) / PARTS_FILE
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def append_part(out: Path, row: dict) -> None:
    """One row of DIR/parts.csv, flushed to disk."""
    append_row(Path(out) / PARTS_FILE, PART_FIELDS, row)


def close_killed_parts(out: Path) -> None:
    """Close every part that has a start row and no other: it died with its process. Its ``killed`` row
    ends at the last time a file under DIR/runs was written, at or after its start (the start itself
    if none was); its wall time runs to there."""
    rows = read_parts(out)
    closed = {r["start_utc"] for r in rows if r["event"] != "start"}
    died = [r for r in rows if r["event"] == "start" and r["start_utc"] not in closed]
    if not died:  # the usual case: no need to look at the runs' files
        return
    last = max((p.stat().st_mtime for p in (Path(out) / "runs").rglob("*") if p.is_file()), default=0.0)
    for row in died:
        began = calendar.timegm(time.strptime(row["start_utc"], UTC_FORMAT))
        end = max(int(last), began)
        append_part(out, {**row, "event": "killed", "end_utc": utc(end), "wall_s": end - began,
                          "outcome": "killed: no end row"})  # fmt: skip


def study_record(study: Study) -> dict:
    """The study as JSON (saved as DIR/study.json for the report and for people)."""
    record = dataclasses.asdict(study)
    record["runs"] = [s.run_id for s in study.runs()]
    return record


# --- command line --------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("study", help=f"shipped study name ({', '.join(shipped_studies())}) or a TOML path")
    parser.add_argument("--out", type=Path, required=True, help="sweep directory (created; reused to resume)")
    parser.add_argument("--backend", choices=("local", "ray"), default="local")
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        help="local: processes side by side (default: by the placement rule; 0 = in this process)",
    )
    parser.add_argument(
        "--ray-address", default=None, help="Ray cluster to join (e.g. auto); default a local instance"
    )
    parser.add_argument("--num-cpus", type=int, default=None,
                        help="CPUs (and torch threads) per process (default: the study's, else the placement rule)")  # fmt: skip
    parser.add_argument(
        "--num-gpus", type=float, default=None, help="GPUs per process (Ray; fractions share a GPU)"
    )
    parser.add_argument(
        "--seeds-per-process", type=int, default=None,
        help="train up to this many runs that differ only by seed stacked in one process (study default 1)",
    )  # fmt: skip
    parser.add_argument(
        "--device", default=None, help="cpu or cuda for every run (not part of a run's identity)"
    )
    parser.add_argument(
        "--only",
        action="append",
        default=[],
        metavar="GLOB",
        help="only runs whose id matches (repeatable), e.g. 'walker_run__*__seed0'",
    )
    parser.add_argument("--list", action="store_true", help="print the run ids and exit")
    parser.add_argument("--no-progress", action="store_true")


def study_from_args(args: argparse.Namespace) -> Study:
    study = load_study(args.study)
    overrides = {k: v for k in ("num_cpus", "num_gpus", "device", "seeds_per_process")
                 if (v := getattr(args, k)) is not None}  # fmt: skip
    if args.device is not None and args.device.startswith("cuda") and args.num_gpus is None:
        overrides.setdefault("num_gpus", max(study.resources.num_gpus, 1.0))
    return study.with_settings(resources=dataclasses.replace(study.resources, **overrides))


def run_command(args: argparse.Namespace) -> int:
    """Handler of ``ramu sweep``: 0 if every run finished, 1 if any failed."""
    study = study_from_args(args)
    if args.list:
        print("\n".join(s.run_id for s in select(study.runs(), args.only)))
        return 0
    outcomes = sweep(study, args.out, args.backend, args.workers, args.ray_address, only=args.only,
                     progress=not args.no_progress)  # fmt: skip
    print(status_line(outcomes, 0))
    if any(o.status == "failed" for o in outcomes):
        print(failure_summary(outcomes, args.out), file=sys.stderr)
        return 1
    print(f"all runs finished; next: ramu report {args.out}")
    return 0


def add_subcommands(subparsers) -> None:
    """Add ``sweep`` to the ``ramu`` CLI's subparsers (handler in ``func``)."""
    parser = subparsers.add_parser("sweep", help="run a study: train + evaluate every run, resumable")
    add_arguments(parser)
    parser.set_defaults(func=run_command)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="ramu sweep", description=__doc__.splitlines()[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run_command(args)
    except ValueError as e:
        parser.exit(2, f"ramu sweep: error: {e}\n")


if __name__ == "__main__":
    sys.exit(main())
