"""``ramu sweep STUDY --out DIR``: every run of a study (train, then evaluate), resumable, in parallel.

Layout: DIR/study.json (the expanded study), DIR/runs/<run_id>/ holding issue 4's run files
(config.json, episodes.csv, blocks.csv, checkpoint.pt, policy.pt, eval/evaluation.csv, eval/*.png) plus:

- ``spec.json``  the run's identity (settings), written before it starts; a later sweep whose study
  gives the same id different settings refuses to touch the directory (reported as a failure);
- ``done.json``  the completion marker, written atomically after the evaluation: finished runs are
  skipped;
- ``error.json`` why the last attempt failed (removed when an attempt starts);
- ``worker.log`` the run's stdout/stderr (local backend).

A run with a ``checkpoint.pt`` but no ``done.json`` was interrupted: it resumes from the checkpoint
(issue 4's ``train(..., resume=True)`` continues exactly). A failure is recorded and the others go on;
the sweep exits non-zero if any run failed.

Backends: ``local`` starts one fresh 'spawn' process per run, at most ``--workers`` at a time (a run
that dies, e.g. killed for memory, costs only itself, unlike a concurrent.futures pool, which breaks
for every queued run; and each run's replay buffer and MuJoCo models are freed when it ends).
``--workers 0`` runs in this process (debugging). ``ray`` submits every run as a Ray task with the
study's ``num_cpus``/``num_gpus`` (one fresh worker per task), on ``--ray-address`` or a local instance.
Each run uses ``num_cpus`` torch threads on either backend.
"""

from __future__ import annotations

import argparse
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

import torch
from tqdm import tqdm

from deep.io import atomic_text
from deep.study import Resources, RunSpec, Study, load_study, select

SPEC_FILE, DONE_FILE, ERROR_FILE, LOG_FILE = "spec.json", "done.json", "error.json", "worker.log"
EVAL_DIR = "eval"
POLL_SECONDS = 2.0

Runner = Callable[[RunSpec, Path, bool, str], None]  # (spec, run_dir, resume, device)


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


def read_json(path: Path) -> dict | None:
    """The JSON object in ``path``, or None if the file is absent."""
    return json.loads(path.read_text()) if path.exists() else None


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


def threads_per_run(resources: Resources) -> int:
    """Torch threads of one run: the CPUs it was given (so local and Ray runs compute alike)."""
    return resources.num_cpus


def default_workers(resources: Resources, cpus: int | None = None) -> int:
    """Concurrent local runs: as many as the machine's CPUs hold (num_cpus each), at least one."""
    return max(1, (cpus or os.cpu_count() or 1) // resources.num_cpus)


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


# --- one run -------------------------------------------------------------------------------------
def train_and_evaluate(spec: RunSpec, run_dir: Path, resume: bool, device: str = "cpu") -> None:
    """The real runner: issue 4's train (resuming if asked), then its evaluation into run_dir/eval."""
    from deep.evaluate import EvalSettings, evaluate
    from deep.train import RunConfig, train

    config = RunConfig(**spec.train, device=device).validate()
    settings = EvalSettings(**spec.evaluate).validate()
    train(config, run_dir, resume=resume, progress=False)
    evaluate(run_dir, settings, run_dir / EVAL_DIR, progress=False)


def record_failure(run_dir: Path, spec: RunSpec, error: str) -> Outcome:
    atomic_text(json.dumps({"run_id": spec.run_id, "error": error, "time": time.time()}, indent=2) + "\n",
                Path(run_dir) / ERROR_FILE)  # fmt: skip
    return Outcome(spec.run_id, "failed", error=error)


def execute_run(spec: RunSpec, run_dir: Path | str, runner: Runner = train_and_evaluate,
                resources: Resources | None = None, keep_checkpoint: bool = False) -> Outcome:  # fmt: skip
    """Run one study run to completion (skip if finished, resume if interrupted); never raises for
    the run's own errors: they are saved in run_dir/error.json and returned as a failed Outcome."""
    run_dir, resources = Path(run_dir), resources or Resources()
    if is_finished(run_dir, spec):
        return Outcome(spec.run_id, "skipped")
    run_dir.mkdir(parents=True, exist_ok=True)
    conflict = settings_conflict(run_dir, spec)
    if conflict:
        return record_failure(run_dir, spec, conflict)
    (run_dir / ERROR_FILE).unlink(missing_ok=True)
    atomic_text(json.dumps(spec.identity(), indent=2) + "\n", run_dir / SPEC_FILE)
    start, threads = time.perf_counter(), torch.get_num_threads()
    try:
        torch.set_num_threads(threads_per_run(resources))
        runner(spec, run_dir, (run_dir / "checkpoint.pt").exists(), resources.device)
    except Exception:  # a run's failure must not stop the sweep: save it, report it
        return record_failure(run_dir, spec, traceback.format_exc())
    finally:  # --workers 0 runs in the caller's process: leave its thread count as it was
        torch.set_num_threads(threads)
    seconds = time.perf_counter() - start
    if not keep_checkpoint:  # full state incl. replay buffer (~GB at 1e6 steps); policy.pt stays
        (run_dir / "checkpoint.pt").unlink(missing_ok=True)
    marker = {"spec": spec.identity(), "seconds": seconds, "finished": time.time(),
              "evaluation": f"{EVAL_DIR}/evaluation.csv"}  # fmt: skip
    atomic_text(json.dumps(marker, indent=2) + "\n", run_dir / DONE_FILE)
    return Outcome(spec.run_id, "done", seconds)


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


def _process_main(spec: RunSpec, run_dir: str, runner: Runner, resources: Resources, keep: bool) -> Outcome:
    """Entry point of a worker process (local or Ray, one per run): output goes to run_dir/worker.log."""
    Path(run_dir).mkdir(parents=True, exist_ok=True)
    with open(Path(run_dir) / LOG_FILE, "a") as log:
        sys.stdout.flush(), sys.stderr.flush()
        os.dup2(log.fileno(), 1)
        os.dup2(log.fileno(), 2)
    return execute_run(spec, run_dir, runner, resources, keep)


# --- backends ------------------------------------------------------------------------------------
def trained_steps(run_dir: Path) -> int:
    """Environment steps a run has logged so far (last row of issue 4's blocks.csv), 0 if none."""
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


def run_inline(specs: Sequence[RunSpec], out: Path, runner: Runner, resources: Resources, keep: bool,
               progress: Progress) -> None:  # fmt: skip
    """--workers 0: every run in this process, one after the other (debugging; no isolation)."""
    for spec in specs:
        progress.show([spec])
        progress.finish(execute_run(spec, run_dir_of(out, spec), runner, resources, keep))


def run_local(specs: Sequence[RunSpec], out: Path, runner: Runner, resources: Resources, keep: bool,
              workers: int, progress: Progress) -> None:  # fmt: skip
    """At most ``workers`` runs at a time, each in a fresh 'spawn' process."""
    context = multiprocessing.get_context("spawn")  # no forked torch/MuJoCo state; CUDA-safe
    queue, running = list(specs), {}
    try:
        while queue or running:
            while queue and len(running) < workers:
                spec = queue.pop(0)
                args = (spec, str(run_dir_of(out, spec)), runner, resources, keep)
                process = context.Process(target=_process_main, args=args, name=spec.run_id)
                process.start()
                running[process.sentinel] = (spec, process)
            progress.show([s for s, _ in running.values()])
            for sentinel in wait(list(running), timeout=POLL_SECONDS):
                spec, process = running.pop(sentinel)
                process.join()
                outcome = outcome_after_exit(run_dir_of(out, spec), spec, process.exitcode)
                progress.finish(outcome, [s for s, _ in running.values()])
    finally:  # interrupted: stop the children; their checkpoints let the next sweep resume them
        for _, process in running.values():
            process.terminate()
            process.join()


def run_ray(specs: Sequence[RunSpec], out: Path, runner: Runner, resources: Resources, keep: bool,
            address: str | None, workers: int | None, progress: Progress) -> None:  # fmt: skip
    """Every run a Ray task needing the study's CPUs/GPUs; ``out`` must be visible to every node."""
    try:
        import ray
    except ImportError:
        raise ValueError("--backend ray needs Ray: pip install 'ramu[ray]'") from None
    started_here = not ray.is_initialized()
    if started_here:  # joins ADDRESS, or starts a local instance (sized by --workers if given)
        local_cpus = workers * resources.num_cpus if address is None and workers else None
        ray.init(address=address, num_cpus=local_cpus, include_dashboard=False, log_to_driver=False)
    # A fresh worker per run (max_calls=1) frees its memory and GPU afterwards; no automatic retries:
    # rerunning the sweep resumes interrupted runs from their checkpoints.
    options = {
        "num_cpus": resources.num_cpus,
        "num_gpus": resources.num_gpus,
        "max_calls": 1,
        "max_retries": 0,
    }
    task = ray.remote(**options)(_process_main)
    try:
        pending = {
            task.remote(spec, str(run_dir_of(out, spec)), runner, resources, keep): spec for spec in specs
        }
        while pending:
            progress.show(list(pending.values()))
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=POLL_SECONDS)
            for ref in ready:
                spec = pending.pop(ref)
                try:
                    outcome = ray.get(ref)
                except Exception as e:  # the worker itself died (node lost, killed for memory)
                    outcome = record_failure(run_dir_of(out, spec), spec, f"Ray task failed: {e}")
                progress.finish(outcome, list(pending.values()))
    finally:
        if started_here:
            ray.shutdown()


def sweep(study: Study, out: Path, backend: str = "local", workers: int | None = None,
          ray_address: str | None = None, runner: Runner = train_and_evaluate, only: Sequence[str] = (),
          progress: bool = True) -> list[Outcome]:  # fmt: skip
    """Run every (selected) run of ``study`` under ``out``; returns one Outcome per run, in run order.

    ``runner(spec, run_dir, resume, device)`` does the work of one run (default: issue 4's train, then
    evaluate); tests inject fakes. Finished runs are skipped before any process starts.
    """
    if backend not in ("local", "ray"):
        raise ValueError(f"--backend must be local or ray, got {backend!r}")
    if workers is not None and workers < 0:
        raise ValueError(f"--workers must be >= 0, got {workers}")
    out = Path(out)
    specs = select(study.runs(), only)
    if not specs:
        raise ValueError(f"no run of study {study.name!r} matches --only {' '.join(only)}")
    out.mkdir(parents=True, exist_ok=True)
    atomic_text(json.dumps(study_record(study), indent=2) + "\n", out / "study.json")
    bar = Progress(len(specs), out, progress)
    todo = []
    for spec in specs:
        if is_finished(run_dir_of(out, spec), spec):
            bar.finish(Outcome(spec.run_id, "skipped"))
        else:
            todo.append(spec)
    resources, keep = study.resources, study.keep_checkpoints
    try:
        if backend == "ray":
            run_ray(todo, out, runner, resources, keep, ray_address, workers, bar)
        elif workers == 0:
            run_inline(todo, out, runner, resources, keep, bar)
        else:
            run_local(todo, out, runner, resources, keep, workers or default_workers(resources), bar)
    finally:
        outcomes = bar.close()
    order = {s.run_id: i for i, s in enumerate(specs)}
    return sorted(outcomes, key=lambda o: order[o.run_id])


def study_record(study: Study) -> dict:
    """The study as JSON (saved as DIR/study.json for the report and for people)."""
    record = dataclasses.asdict(study)
    record["runs"] = [s.run_id for s in study.runs()]
    return record


# --- command line --------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("study", help="shipped study name (paper, safety-coeff, eps, smoke) or a TOML path")
    parser.add_argument("--out", type=Path, required=True, help="sweep directory (created; reused to resume)")
    parser.add_argument("--backend", choices=("local", "ray"), default="local")
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        help="local: concurrent runs (default CPUs // num_cpus; 0 = in this process)",
    )
    parser.add_argument(
        "--ray-address", default=None, help="Ray cluster to join (e.g. auto); default a local instance"
    )
    parser.add_argument("--num-cpus", type=int, default=None, help="CPUs (and torch threads) per run")
    parser.add_argument(
        "--num-gpus", type=float, default=None, help="GPUs per run (Ray; fractions share a GPU)"
    )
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
    overrides = {k: v for k in ("num_cpus", "num_gpus", "device") if (v := getattr(args, k)) is not None}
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
