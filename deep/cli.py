"""Command line: ``ramu train``, ``evaluate``, ``video``, ``plot``, ``sweep``, ``report`` (also
``python -m deep.cli``).

See docs/deep.md and docs/reproduction.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from deep import curves, envs, report, sweep, video
from deep.io import ERROR_FILE
from deep.learner import PRECISIONS
from deep.networks import TWINS
from deep.train import ALGOS, RunConfig

RISK_ALGOS = ("ramu",)  # only these take --risk-reward / --risk-cost
PERTURBATION_ALGOS = ("ramu", "ramu-expectation")  # only these use --eps / --samples


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ramu", description="RAMU deep learner (CRPO + MPO) on safe dm_control tasks")
    sub = parser.add_subparsers(dest="command", required=True)

    train = sub.add_parser("train", help="train a policy (or --resume a run)")
    train.add_argument("task", nargs="?", choices=sorted(envs.TASKS), help="task id (omit with --resume)")
    train.add_argument(
        "--algo", choices=ALGOS, default=None,
        help="ramu (default), ramu-expectation, safe, mpo; baselines: dr / dr-ood (domain randomization over "
        "the task's in- / out-of-distribution range), adv (action-robust adversary, probability 0.1)",
    )  # fmt: skip
    train.add_argument("--risk-reward", default=None, help="ramu_ref distortion for rewards (default wang:0.75)")
    train.add_argument("--risk-cost", default=None, help="ramu_ref distortion for costs (default wang:0.75)")
    train.add_argument("--eps", type=float, default=None, help="RAMU perturbation scale: x ~ U[-2 eps, 2 eps] (0.1)")
    train.add_argument("--samples", type=int, default=None, help="perturbed next states per transition (RAMU, 5)")
    train.add_argument("--steps", type=int, default=None, help="environment steps in total (default 1e6)")
    train.add_argument("--seed", type=int, default=None, help="seed of the run (default 0)")
    train.add_argument("--seeds", type=seed_list, default=None, metavar="S,S,...",
                       help="train these seeds stacked in one process: --out DIR gets DIR/seed<S> per seed, each "
                       "a complete run directory (e.g. --seeds 0,1,2,3,4 or 0-4)")  # fmt: skip
    train.add_argument("--device", default="cpu", help="cpu or cuda")
    train.add_argument("--safety-coeff", type=float, default=None, help="constraint coefficient c (task default)")
    train.add_argument("--out", type=Path, help="run directory (new run)")
    train.add_argument("--resume", type=Path, metavar="DIR",
                       help="continue the run in DIR from its checkpoint (or every DIR/seed* run of a --seeds run)")
    small = train.add_argument_group("schedule and quick-run knobs (paper values by default)")
    small.add_argument("--initial-steps", type=int, default=10_000, help="steps before the first update")
    small.add_argument("--block", type=int, default=3_000, help="steps collected, then updates, per block")
    small.add_argument("--checkpoint-every", type=int, default=50_000, help="steps between checkpoints")
    small.add_argument("--buffer-size", type=int, default=1_000_000)
    small.add_argument("--hidden", type=int, default=256, help="width of the 3 hidden layers")
    small.add_argument("--batch-size", type=int, default=256)
    small.add_argument("--action-samples", type=int, default=20, help="E-step actions per state (N)")
    small.add_argument("--learning-rate", type=float, default=1e-4, help="Adam, policy and critics (paper: 1e-4)")
    small.add_argument("--tau", type=float, default=5e-3, help="Polyak rate of the target networks (paper: 5e-3)")
    small.add_argument("--init-log-alpha-std", type=float, default=1000.0,
                       help="softplus-raw initial covariance-KL multiplier of the M-step (Acme's: 1000)")
    small.add_argument("--episode-steps", type=int, default=1000, help="time limit per episode (<= 1000)")
    small.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    small.add_argument("--compile", action="store_true", default=None,
                       help="torch.compile the update (~30-40 s once, then ~1.3x faster updates on CPU)")
    speed = train.add_argument_group("speed options that change the numbers (recorded in config.json)")
    speed.add_argument("--precision", choices=sorted(PRECISIONS), default=None,
                       help="compute dtype of the update's network passes: fp32 (default, reference) or bf16 "
                       "(mixed precision: float32 weights, Adam, risk, temperature solve and losses)")
    speed.add_argument("--estep-critic", choices=TWINS, default=None,
                       help="E-step / CRPO / adversary values: pessimistic twins (default, reference) or twin 0 "
                       "only (first: half the E-step critic pass)")
    train.add_argument("--tensorboard", action="store_true", default=None,
                       help="also write the CSV logs as TensorBoard events in DIR/tensorboard (pip install "
                       "'ramu[tensorboard]'); with --resume, turns them on for the rest of the run")
    train.add_argument("--no-progress", action="store_true", help="no progress bar")

    ev = sub.add_parser("evaluate", help="evaluate a run on the task's test grid")
    ev.add_argument("run_dir", type=Path)
    ev.add_argument("--episodes", type=int, default=10, help="episodes per test environment")
    ev.add_argument("--deterministic", action="store_true", help="mean action instead of sampling")
    ev.add_argument("--grid", type=int, default=envs.GRID_SIZE, help="test environments (21 in the paper)")
    ev.add_argument("--max-steps", type=int, default=envs.EPISODE_STEPS, help="episode length cap")
    ev.add_argument("--seed", type=int, default=0, help="seed of the evaluation episodes")
    ev.add_argument("--out", type=Path, default=None, help="output folder (default RUN_DIR/eval)")
    ev.add_argument("--no-progress", action="store_true")

    sweep.add_subcommands(sub)
    report.add_subcommands(sub)
    video.add_subcommands(sub)
    curves.add_subcommands(sub)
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


def _train_config(args: argparse.Namespace, parser: argparse.ArgumentParser) -> tuple[list[RunConfig], list[Path], bool]:
    if args.resume is not None:
        if any(v is not None for v in (args.out, args.task, args.algo, args.precision, args.estep_critic, args.seed,
                                       args.seeds)):  # fmt: skip
            parser.error("--resume DIR takes no TASK, --out, --algo, --seed(s), --precision or --estep-critic "
                         "(the run's config.json is reused)")
        if (args.resume / "checkpoint.pt").exists():
            run_dirs = [args.resume]
        else:
            run_dirs, failed = resumable_members(args.resume)
            for d in failed:
                print(f"ramu: not resuming {d}: it failed ({d / ERROR_FILE}); resume it alone with --resume {d}",
                      file=sys.stderr)  # fmt: skip
            if not run_dirs:
                parser.error(f"--resume: {args.resume} has no checkpoint.pt (nor seed*/checkpoint.pt) to resume from")
        configs = [RunConfig.load(d) for d in run_dirs]
        if args.steps is not None:
            configs = [dataclasses.replace(c, steps=args.steps) for c in configs]
        if args.tensorboard:
            configs = [dataclasses.replace(c, tensorboard=True) for c in configs]
        return configs, run_dirs, True
    if args.task is None or args.out is None:
        parser.error("train needs TASK and --out DIR (or --resume DIR)")
    if args.seed is not None and args.seeds is not None:
        parser.error("give --seed or --seeds, not both")
    run_dirs = [args.out] if args.seeds is None else [member_dir(args.out, s) for s in args.seeds]
    for d in run_dirs:
        if (d / "checkpoint.pt").exists():
            parser.error(f"--out: {d} already holds a run; use --resume {args.out} or another folder")
    algo = args.algo or RunConfig.algo
    if algo not in RISK_ALGOS and (args.risk_reward or args.risk_cost):
        parser.error(f"--risk-reward/--risk-cost apply to --algo ramu only, not {algo}")
    if algo not in PERTURBATION_ALGOS and (args.eps is not None or args.samples is not None):
        parser.error(f"--eps/--samples apply to --algo ramu or ramu-expectation only, not {algo}")
    if algo == "adv" and args.seeds is not None and len(args.seeds) > 1:
        parser.error("--algo adv trains one seed per process (its adversary is not stacked): give one --seed")
    names = [f.name for f in dataclasses.fields(RunConfig)]
    values = {k: v for k, v in vars(args).items() if k in names and v is not None}
    seed = values.pop("seed", 0)
    seeds = args.seeds if args.seeds is not None else [seed]
    return [RunConfig(**values, seed=s) for s in seeds], run_dirs, False


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``ramu`` console script."""
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        if hasattr(args, "func"):  # sweep, report
            return args.func(args)
        if args.command == "train":
            from deep.train import train

            configs, run_dirs, resume = _train_config(args, parser)
            for config in configs:
                config.validate()
            run = train(configs, run_dirs, resume=resume, progress=not args.no_progress)
            for k, d in enumerate(run_dirs):
                print(f"run {'FAILED' if k in run.failures else 'written'}: {d}")
            if run.failures:
                for k, why in run.failures.items():
                    print(f"ramu: {run_dirs[k]}: {why} (see {run_dirs[k] / ERROR_FILE})", file=sys.stderr)
                return 1
        else:
            from deep.evaluate import EvalSettings, evaluate

            settings = EvalSettings(args.episodes, args.grid, args.max_steps, args.deterministic, args.seed)
            settings.validate()
            csv_path = evaluate(args.run_dir, settings, args.out, progress=not args.no_progress)
            print(f"results: {csv_path}\nfigure:  {csv_path.with_suffix('.png')}")
    except ValueError as e:
        parser.exit(2, f"ramu: error: {e}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
