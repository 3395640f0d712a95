"""Command line: ``ramu train``, ``evaluate``, ``crpo-estimate``, ``video``, ``plot``, ``sweep``, ``report`` (also
``python -m deep.cli``).

See docs/deep.md and docs/reproduction.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

from deep import envs
from deep.config import (
    ALGOS,
    FIDELITIES,
    PRECISION_CHOICES,
    PROCESS_FIELDS,
    RISK_WEIGHTINGS,
    TWINS,
    EvalSettings,
    RunConfig,
)
from deep.figures import curves
from deep.io import ERROR_FILE, atomic_csv, utc
from deep.run import rundir, video
from deep.run.process import default_threads, keep_freed_memory
from deep.studies import report, sweep


def _default(name: str) -> str:
    """A flag's default, as RunConfig holds it (the one source; flags themselves default to None)."""
    return f"default {getattr(RunConfig, name)}"


def plot_command(args: argparse.Namespace) -> int:
    """Handler of ``ramu plot``: the learning curves of several runs overlaid in one PNG, written as every
    command writes (never over a run's own file, an existing file only with --force and kept beside,
    holding the lock of the run it lies in)."""
    if args.out.suffix.lower() != ".png":
        raise ValueError(f"--out must be a .png file, got {args.out}")
    rundir.check_output_file(args.out, "--out", args.force)
    data, budgets = curves.runs_curves(args.run_dirs, args.labels)  # read before anything is moved aside
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with rundir.exclusive([rundir.writer_directory(args.out.parent, args.out.parent)], "ramu plot"):
        rundir.check_output_file(args.out, "--out", args.force)  # again, now under the lock
        rundir.keep_previous([args.out], utc(time.time()))
        curves.plot_curves(data, args.out, budgets, "learning curves")
    print(f"figure: {args.out}")
    return 0


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ramu", description="RAMU deep learner (CRPO + MPO) on safe dm_control tasks")
    sub = parser.add_subparsers(dest="command", required=True)
    d = _default

    # Every run-shape flag defaults to None, so that a flag given with --resume is seen (and refused).
    train = sub.add_parser("train", help="train a policy (or --resume a run)")
    train.add_argument("task", nargs="?", choices=sorted(envs.TASKS), help="task id (omit with --resume)")
    train.add_argument(
        "--algo", choices=ALGOS, default=None,
        help=f"ramu ({d('algo')}), ramu-expectation, safe, mpo; baselines: dr / dr-ood (domain randomization "
        "over the task's in- / out-of-distribution range), adv (action-robust adversary, probability 0.1)",
    )  # fmt: skip
    train.add_argument("--risk-reward", help=f"ramu_ref distortion for rewards ({d('risk_reward')})")
    train.add_argument("--risk-cost", help=f"ramu_ref distortion for costs ({d('risk_cost')})")
    train.add_argument("--eps", type=float, help=f"RAMU perturbation scale: x ~ U[-2 eps, 2 eps] ({d('eps')})")
    train.add_argument("--samples", type=int, help=f"perturbed next states per transition (RAMU, {d('samples')})")
    train.add_argument("--steps", type=int,
                       help=f"environment steps in total ({d('steps')}); with --resume: extend the run to this many")
    train.add_argument("--seed", type=int, help=f"seed of the run ({d('seed')})")
    train.add_argument("--seeds", type=seed_list, metavar="S,S,...",
                       help="train these seeds stacked in one process: --out DIR gets DIR/seed<S> per seed, each "
                       "a complete run directory (e.g. --seeds 0,1,2,3,4 or 0-4)")  # fmt: skip
    train.add_argument("--device", help=f"cpu or cuda ({d('device')}; may change on --resume)")
    train.add_argument("--safety-coeff", type=float, help="constraint coefficient c (task default)")
    train.add_argument("--out", type=Path, help="run directory (new run)")
    train.add_argument("--resume", type=Path, metavar="DIR",
                       help="continue the run in DIR from its checkpoint (or every DIR/seed* run of a --seeds run)")
    small = train.add_argument_group("schedule and quick-run knobs (paper values by default)")
    small.add_argument("--initial-steps", type=int, help=f"steps before the first update ({d('initial_steps')})")
    small.add_argument("--block", type=int, help=f"steps collected, then updates, per block ({d('block')})")
    small.add_argument("--checkpoint-every", type=int, help=f"steps between checkpoints ({d('checkpoint_every')})")
    small.add_argument("--buffer-size", type=int, help=d("buffer_size"))
    small.add_argument("--hidden", type=int, help=f"width of the 3 hidden layers ({d('hidden')})")
    small.add_argument("--batch-size", type=int, help=d("batch_size"))
    small.add_argument("--action-samples", type=int, help=f"E-step actions per state N ({d('action_samples')})")
    small.add_argument("--learning-rate", type=float, help=f"Adam, policy and critics (paper: {RunConfig.learning_rate})")
    small.add_argument("--tau", type=float, help=f"Polyak rate of the target networks (paper: {RunConfig.tau})")
    small.add_argument("--init-log-alpha-std", type=float,
                       help=f"softplus-raw initial covariance-KL multiplier of the M-step (Acme's: "
                       f"{RunConfig.init_log_alpha_std})")  # fmt: skip
    small.add_argument("--episode-steps", type=int, help=f"time limit per episode ({d('episode_steps')}, at most)")
    small.add_argument("--threads", type=int, help="torch CPU threads (default: the CPUs this process may use minus "
                       "those other processes keep busy, at least 1; may change on --resume)")  # fmt: skip
    small.add_argument("--compile", action="store_true", default=None,
                       help="torch.compile the update (~30-40 s once, then ~1.3x faster updates on CPU)")
    speed = train.add_argument_group("speed options that change the numbers (recorded in config.json)")
    speed.add_argument("--precision", choices=PRECISION_CHOICES,
                       help="compute dtype of the update's network passes: fp32 (default, reference), bf16 "
                       "(mixed precision: float32 weights, Adam, risk, temperature solve and losses) or auto (bf16 "
                       "where the hardware has bf16 units, else fp32; what ran is recorded in config.json)")
    train.add_argument("--fidelity", choices=FIDELITIES,
                       help=f"the learner: paper (this project's) or reference (the authors' code; docs/deep.md, "
                            f"'Learner fidelity'; {d('fidelity')})")
    train.add_argument("--risk-weighting", choices=RISK_WEIGHTINGS,
                       help=f"RAMU's risk estimator: sorted (the paper's) or unsorted-2023 (the authors' first "
                            f"published code; {d('risk_weighting')})")
    speed.add_argument("--estep-critic", choices=TWINS,
                       help="E-step / CRPO / adversary values: pessimistic twins (default, reference) or twin 0 "
                       "only (first: half the E-step critic pass)")
    train.add_argument("--tensorboard", action="store_true", default=None,
                       help="also write the CSV logs as TensorBoard events in DIR/tensorboard (pip install "
                       "'ramu[tensorboard]'); with --resume, turns them on for the rest of the run")
    train.add_argument("--no-progress", action="store_true", help="no progress bar")

    ev = sub.add_parser("evaluate", help="evaluate a run on the task's test grid (or any parameter and range)")
    ev_default = EvalSettings()
    ev.add_argument("run_dir", type=Path)
    ev.add_argument("--episodes", type=int, default=ev_default.episodes,
                    help=f"episodes per test environment (default {ev_default.episodes})")
    ev.add_argument("--deterministic", action="store_true", help="mean action instead of sampling")
    ev.add_argument("--grid", type=int, default=ev_default.grid,
                    help=f"test environments (default {ev_default.grid}, the paper's)")
    ev.add_argument("--max-steps", type=int, default=ev_default.max_steps,
                    help=f"episode length cap (default {ev_default.max_steps})")
    ev.add_argument("--seed", type=int, default=ev_default.seed,
                    help=f"seed of the evaluation episodes (default {ev_default.seed})")
    ev.add_argument("--param", default=None, metavar="NAME",
                    help="the perturbed model parameter, e.g. pole_mass (default: the task's test parameter)")
    ev.add_argument("--range", type=float, nargs=2, default=None, metavar=("LOW", "HIGH"),
                    help="the values' range, endpoints included (default: the task's test range; "
                         "required with another --param)")
    ev.add_argument("--out", type=Path, default=None, help="output folder (default RUN_DIR/eval)")
    ev.add_argument("--force", action="store_true", help="replace an existing evaluation in the output folder, "
                    "keeping the old files beside it (evaluation.*.previous-UTC)")  # fmt: skip
    ev.add_argument("--no-progress", action="store_true")

    est = sub.add_parser("crpo-estimate", help="CRPO's constraint estimate of a run's checkpoint, by when its "
                         "replay states were stored (why a run stays in the cost phase)")
    est.add_argument("run_dir", type=Path)
    est.add_argument("--bucket", type=int, default=10_000, help="steps per row (default 10000)")
    est.add_argument("--seed", type=int, default=0, help="seed of the sampled actions' noise")
    est.add_argument("--out", type=Path, default=None, help="also write the rows to this CSV file (never a file "
                     "of a run directory; an existing file only with --force)")  # fmt: skip
    est.add_argument("--force", action="store_true", help="replace an existing --out file, keeping the old one "
                     "beside it (NAME.previous-UTC)")  # fmt: skip

    sweep.add_subcommands(sub)
    report.add_subcommands(sub)
    video.add_subcommands(sub)
    plot = sub.add_parser("plot", help="overlay the learning curves of chosen runs")
    curves.add_arguments(plot)
    plot.set_defaults(func=plot_command)
    return parser


def seed_list(text: str) -> list[int]:
    """--seeds: "0,1,2", "0-4" or a mix ("0-2,7") -> the seeds, in order, without duplicates."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            low, _, high = part.strip().partition("-")
            seeds += list(range(int(low), int(high) + 1)) if high else [int(low)]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seeds like 0,1,2 or 0-4, got {text!r}") from None
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise argparse.ArgumentTypeError(f"expected distinct non-negative seeds, got {text!r}")
    return seeds


def member_dir(out: Path, seed: int) -> Path:
    """Run directory of seed ``seed`` of a ``--seeds`` run."""
    return out / f"seed{seed}"


def resumable_members(folder: Path) -> tuple[list[Path], list[Path]]:
    """(run directories of a --seeds folder to resume, those skipped because they failed)."""
    members = sorted((d for d in folder.glob("seed*") if (d / "checkpoint.pt").exists()),
                     key=lambda d: int(d.name.removeprefix("seed")) if d.name[4:].isdigit() else -1)  # fmt: skip
    failed = [d for d in members if (d / ERROR_FILE).exists()]
    return [d for d in members if d not in failed], failed


def given_fields(args: argparse.Namespace) -> dict:
    """The RunConfig fields the command line gave (every run-shape flag defaults to None)."""
    names = [f.name for f in dataclasses.fields(RunConfig)]
    return {k: v for k, v in vars(args).items() if k in names and v is not None}


def _train_config(args: argparse.Namespace, parser: argparse.ArgumentParser) -> tuple[list[RunConfig], list[Path], bool]:
    given = given_fields(args)
    if args.resume is not None:
        # What the run is stays as config.json says; where and how it runs may change.
        shape = [f"--{k.replace('_', '-')}" for k in given if k not in (*PROCESS_FIELDS, "steps")]
        shape += [flag for flag, v in (("TASK", args.task), ("--out", args.out), ("--seeds", args.seeds)) if v is not None]
        if shape:
            parser.error(f"--resume {args.resume}: {', '.join(shape)} would change what the run is (its config.json "
                         "keeps it); resume without them, or train a new run with --out")  # fmt: skip
        if (args.resume / "checkpoint.pt").exists():
            run_dirs = [args.resume]
        else:
            run_dirs, failed = resumable_members(args.resume)
            for d in failed:
                print(f"ramu: not resuming {d}: it failed ({d / ERROR_FILE}); resume it alone with --resume {d}",
                      file=sys.stderr)  # fmt: skip
            if not run_dirs and (args.resume / "policy.pt").exists():
                parser.error(f"--resume: {args.resume} is a trained run whose checkpoint was removed (a finished sweep "
                             "run without keep_checkpoints), so it cannot be extended: train a longer run anew")  # fmt: skip
            if not run_dirs and (args.resume / "config.json").exists():
                parser.error(f"--resume: {args.resume} was stopped before its first checkpoint, so nothing of it can be "
                             f"resumed: remove it (rm -r {args.resume}) and train it again")  # fmt: skip
            if not run_dirs:
                parser.error(f"--resume: {args.resume} has no checkpoint.pt (nor seed*/checkpoint.pt) to resume from")
        changes = {k: v for k, v in given.items() if k in (*PROCESS_FIELDS, "steps")}
        configs = [RunConfig.load(d) for d in run_dirs]
        for d, length in zip(run_dirs, (c.steps for c in configs)) if args.steps is not None else ():
            step = sweep.checkpoint_step(d)
            if args.steps < step:
                raise ValueError(f"--steps {args.steps}: {d}'s checkpoint is at step {step}; a resume can only extend a "
                             f"run (--steps > {step})")  # fmt: skip
            if args.steps < length:  # a killed run would end shorter than it was started to be
                raise ValueError(f"--steps {args.steps}: {d} is a run of {length} steps; a resume can only extend a "
                                 f"run (--steps >= {length})")  # fmt: skip
        return [dataclasses.replace(c, **changes) for c in configs], run_dirs, True
    if args.task is None or args.out is None:
        parser.error("train needs TASK and --out DIR (or --resume DIR)")
    if args.seed is not None and args.seeds is not None:
        parser.error("give --seed or --seeds, not both")
    run_dirs = [args.out] if args.seeds is None else [member_dir(args.out, s) for s in args.seeds]
    for d in run_dirs:
        rundir.require_new(d)
    seed = given.pop("seed", RunConfig.seed)
    seeds = args.seeds if args.seeds is not None else [seed]
    return [RunConfig(**given, seed=s) for s in seeds], run_dirs, False


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``ramu`` console script."""
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        if hasattr(args, "func"):  # sweep, report
            return args.func(args)
        if args.command == "train":
            from deep.run.train import train  # torch: imported only by the commands that train

            configs, run_dirs, resume = _train_config(args, parser)
            for config in configs:  # before the process settings and the thread message
                config.validate()
            if resume and all(sweep.checkpoint_step(d) >= c.steps for c, d in zip(configs, run_dirs)):
                # The same resume command again after it finished (or after a kill past its last checkpoint).
                for c, d in zip(configs, run_dirs):
                    print(f"ramu: {d} is at step {c.steps}, its length: nothing to do (--steps N extends it)")
                return 0
            keep_freed_memory()
            if configs[0].threads is None:  # a sweep worker's threads come from its study instead
                import torch

                threads, why = default_threads()
                torch.set_num_threads(threads)
                print(f"ramu: {threads} torch thread(s): {why} (--threads N overrides)", file=sys.stderr)
            run = train(configs, run_dirs, resume=resume, progress=not args.no_progress)
            for k, d in enumerate(run_dirs):
                print(f"run {'FAILED' if k in run.failures else 'written'}: {d}")
            if run.failures:
                for k, why in run.failures.items():
                    print(f"ramu: {run_dirs[k]}: {why} (see {run_dirs[k] / ERROR_FILE})", file=sys.stderr)
                return 1
        elif args.command == "crpo-estimate":
            from deep.run.diagnose import FIELDS, estimate_by_age, format_rows

            if args.out is not None:  # before the estimate: a refused --out costs nothing
                rundir.check_output_file(args.out, "--out", args.force)
            rows, estimate, budget = estimate_by_age(args.run_dir, args.bucket, args.seed)
            print(format_rows(rows, estimate, budget))
            if args.out is not None:
                args.out.parent.mkdir(parents=True, exist_ok=True)
                with rundir.exclusive([rundir.writer_directory(args.run_dir, args.out.parent)], "ramu crpo-estimate"):
                    rundir.check_output_file(args.out, "--out", args.force)  # again, now under the lock
                    rundir.keep_previous([args.out], utc(time.time()))
                    atomic_csv(args.out, FIELDS, ([r[f] for f in FIELDS] for r in rows))
                print(f"rows: {args.out}")
        else:
            from deep.run.evaluate import evaluate

            low, high = args.range if args.range is not None else (None, None)
            settings = EvalSettings(args.episodes, args.grid, args.max_steps, args.deterministic, args.seed,
                                    args.param, low, high)  # fmt: skip
            settings.validate()
            csv_path = evaluate(args.run_dir, settings, args.out, progress=not args.no_progress, force=args.force)
            print(f"results: {csv_path}\nfigure:  {csv_path.with_suffix('.png')}")
    except ValueError as e:
        parser.exit(2, f"ramu: error: {e}\n")
    except OSError as e:  # the file system refused a write: read-only, immutable, not ours, or full
        parser.exit(2, f"ramu: error: {e}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
