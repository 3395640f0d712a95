"""What a run is: the algorithm registry, the hyperparameters, ``RunConfig`` and the stacking rule.

Pure data, importable without torch (``ramu report``, ``ramu plot``, ``ramu sweep --list`` and the
study parser read runs through this module). Every default lives here once: ``Hyperparameters``
holds the paper's values (paper Table 5), ``RunConfig`` takes its knobs' defaults from
it, and the CLI's flags default to None so that a flag's absence is visible (deep/cli.py).
Validation that needs torch (a CUDA device present) happens where the device is used (deep/agent/learner.py).
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.util
import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

import ramu_ref
from deep import envs
from deep.io import read_json


@dataclass(frozen=True)
class Algorithm:
    """How an algorithm of the reproduction trains (docs/deep.md, *Baselines*).

    ``learner``: whose targets and objective the learner uses (ramu, ramu-expectation, safe, mpo);
    ``risk``: takes risk_reward / risk_cost; ``perturbed``: takes eps / samples (RAMU's perturbed next
    states); ``randomization``: the task's range that the training envs re-draw at every reset
    (``dr_in`` / ``dr_out``), or None; ``adversary``: trains against an action adversary (one seed
    per process: the adversary learner is not stacked).
    """

    learner: str
    risk: bool = False
    perturbed: bool = False
    randomization: str | None = None
    adversary: bool = False


ALGORITHMS = {
    "ramu": Algorithm("ramu", risk=True, perturbed=True),
    "ramu-expectation": Algorithm("ramu-expectation", perturbed=True),
    "safe": Algorithm("safe"),
    "mpo": Algorithm("mpo"),
    "dr": Algorithm("safe", randomization="dr_in"),
    "dr-ood": Algorithm("safe", randomization="dr_out"),
    "adv": Algorithm("safe", adversary=True),
}
ALGOS = tuple(ALGORITHMS)
# The settings only some algorithms take, by the Algorithm attribute that says which.
ALGORITHM_FIELDS = {"risk_reward": "risk", "risk_cost": "risk", "risk_weighting": "risk", "eps": "perturbed",
                    "samples": "perturbed"}  # fmt: skip


def takes_setting(algo: str, name: str) -> bool:
    """Whether runs of ``algo`` use the RunConfig setting ``name`` (ALGORITHM_FIELDS; all others: yes)."""
    uses = ALGORITHM_FIELDS.get(name)
    return uses is None or bool(getattr(ALGORITHMS[algo], uses))


def algos_taking(name: str) -> list[str]:
    """The algorithms whose runs use the setting ``name``."""
    return [a for a in ALGOS if takes_setting(a, name)]
PRECISIONS = ("fp32", "bf16")  # compute dtype of the update's network passes (deep/agent/update.py)
# What a run may ask for: "auto" is bf16 where it is native, else fp32 (deep/run/hardware.py), resolved when
# the run starts and recorded in its config.json.
PRECISION_CHOICES = (*PRECISIONS, "auto")
TWINS = ("pessimistic", "first")  # how the E-step combines the critic twins (deep/agent/networks.py)
# The learner around RAMU's math: "paper" (this project's reading of the paper) or "reference" (the
# authors' published code, each of the differences in docs/deep.md, "Learner fidelity").
FIDELITIES = ("paper", "reference")
# How the n risk weights meet the n samples: "sorted" (the paper's estimator, ramu_ref.sample_risk) or
# "unsorted-2023" (the authors' first published code, ramu_ref.sample_risk_unsorted_2023).
RISK_WEIGHTINGS = ("sorted", "unsorted-2023")


def discounted_budget(episode_budget: float, episode_length: int, gamma: float) -> float:
    """CRPO's per-step budget d = (B / T) / (1 - gamma) (deep/agent/crpo.py): 10 for B = 100, T = 1000,
    gamma = 0.99. Here, torch-free, because ``ramu report`` prints it beside the logged estimates."""
    return (episode_budget / episode_length) / (1.0 - gamma)


@dataclass(frozen=True)
class Hyperparameters:
    """Paper Table 5 and the reference-code facts (docs/deep.md, *The algorithm as implemented*)."""

    hidden: int = 256  # width of the 3 hidden layers (smaller only for quick tests/demos)
    gamma: float = 0.99
    tau: float = 5e-3  # Polyak rate of every target network (critics and policy)
    batch_size: int = 256
    action_samples: int = 20  # N, E-step actions per state
    learning_rate: float = 1e-4  # Adam, policy and critics
    dual_learning_rate: float = 1e-2  # Adam, M-step Lagrange multipliers
    eps_kl: float = 0.1  # E-step KL bound
    eps_penalty: float = 1e-3  # action-penalty objective's KL bound
    eps_mean: float = 0.01  # total mean-KL bound, divided by the action dimension
    eps_std: float = 1e-5  # total covariance-KL bound, divided by the action dimension
    grad_clip: float = 0.5  # policy gradient norm
    temperature_iterations: int = 20
    init_log_alpha_mean: float = 10.0  # softplus-raw M-step duals: Acme (JAX) MPO's initial values
    init_log_alpha_std: float = 1000.0
    obs_std_floor: float = 1e-3
    return_std_floor: float = 1e-2
    # E-step / CRPO estimate / adversary values: "pessimistic" twins (reference code: min reward,
    # max cost) or "first" (twin 0 of each objective: half the largest critic pass, not the reference).
    estep_critic: str = "pessimistic"
    precision: str = "fp32"  # compute dtype of the network passes: "fp32" or "bf16" (PRECISIONS)
    risk_weighting: str = "sorted"  # RISK_WEIGHTINGS
    # The learner's structure (FIDELITIES); the numbers below that differ between the modes take
    # REFERENCE's values in "reference" mode (RunConfig.hyperparameters).
    fidelity: str = "paper"
    init_temperature: float = 1.0  # E-step temperatures (objective, action penalty) before the first solve
    adam_eps: float = 1e-8
    grad_clip_eps: float = 1e-6  # scale = min(1, grad_clip / (norm + grad_clip_eps)), torch's clip_grad_norm_

    def __post_init__(self) -> None:
        for name, choices in (("estep_critic", TWINS), ("precision", PRECISIONS), ("fidelity", FIDELITIES),
                              ("risk_weighting", RISK_WEIGHTINGS)):  # fmt: skip
            if getattr(self, name) not in choices:
                raise ValueError(f"{name} must be one of {', '.join(choices)}, got {getattr(self, name)!r}")

    @property
    def reference(self) -> bool:
        """Whether the learner is the authors' (``fidelity="reference"``)."""
        return self.fidelity == "reference"

    def in_mode(self, fidelity: str) -> Hyperparameters:
        """These hyperparameters in the learner mode ``fidelity``: "reference" takes REFERENCE's values."""
        if fidelity not in FIDELITIES:
            raise ValueError(f"fidelity must be one of {', '.join(FIDELITIES)}, got {fidelity!r}")
        return dataclasses.replace(self, **REFERENCE) if fidelity == "reference" else self


PAPER = Hyperparameters()
# The authors' code's values where they differ from PAPER's (robust_safe_rl at commit 2d742f5; the
# table in docs/deep.md, "Learner fidelity"; their networks' facts are deep/agent/networks.py's STYLES).
# Their duals and temperatures are softplus-raw variables initialised to soft_value(x) = log(expm1(x))
# for x < 100, else x.
REFERENCE = {
    "fidelity": "reference",
    "init_temperature": 10.0,
    "adam_eps": 1e-7,  # Keras Adam's default, added outside the bias correction (deep/agent/learner.py)
    "grad_clip_eps": 0.0,  # tf.clip_by_global_norm
    "init_log_alpha_mean": math.log(math.expm1(10.0)),
    "init_log_alpha_std": 100.0,
    "obs_std_floor": 1e-8,
    "return_std_floor": 1e-8,
}
USER_PREFIX = "user:"  # a risk spec naming a registered user distortion, e.g. "user:sqrt"
USER_DISTORTIONS: dict[str, ramu_ref.Distortion] = {}


def distortion_spec(distortion: ramu_ref.Distortion) -> str:
    """The spec a run records for ``distortion``: "wang:0.75" for a built-in (``parse_distortion``
    reads it back exactly), "user:NAME" for a user-supplied g (``register_distortion``)."""
    if not isinstance(distortion, ramu_ref.Distortion):
        raise ValueError(f"expected a ramu_ref.Distortion or a spec string, got {type(distortion).__name__}")
    if distortion.identity is not None:  # ramu_ref.distortion(g, name): a user's g
        return register_distortion(distortion)
    return ":".join([distortion.name, *(repr(float(v)) for _, v in distortion.params)])


def register_distortion(distortion: ramu_ref.Distortion) -> str:
    """Make a user distortion (``ramu_ref.distortion(g, name)``) known to runs by its name; returns its
    spec "user:NAME". A run that records it can be resumed or evaluated in another process once the
    same g is registered there again (``resolve_distortion`` says so when it is not)."""
    if distortion.identity is None:
        return distortion_spec(distortion)
    known = USER_DISTORTIONS.get(distortion.name)
    if known is not None and known != distortion:
        raise ValueError(f"another user distortion is already registered as {distortion.name!r}; give this one "
                         "its own name")  # fmt: skip
    USER_DISTORTIONS[distortion.name] = distortion
    return USER_PREFIX + distortion.name


def import_distortion(name: str) -> ramu_ref.Distortion:
    """The user distortion "MODULE:ATTR" names: ATTR of the importable module MODULE, a
    ramu_ref.Distortion or a vectorized g (checked by ramu_ref.distortion, named "MODULE:ATTR").
    "MODULE:ATTR:P1:P2..." calls ATTR(P1, P2, ...) (numbers) for the distortion or g: a family with
    parameters. Any process can resolve it, so sweeps, workers and resumes take it like a built-in."""
    module_name, _, rest = name.partition(":")
    attr, *params = rest.split(":")
    try:
        args = [float(p) for p in params]
    except ValueError:
        raise ValueError(f"user:{name}: the parameters after {attr!r} must be numbers, got {params}") from None
    try:
        module = importlib.import_module(module_name)
    except ImportError as e:
        raise ValueError(f"user:{name}: cannot import the module {module_name!r} ({e}); it must be importable "
                         "(on PYTHONPATH, or installed) where the run trains") from None  # fmt: skip
    if not hasattr(module, attr):
        raise ValueError(f"user:{name}: the module {module_name!r} has no {attr!r}")
    found = getattr(module, attr)
    if args:
        found = found(*args)
    return found if isinstance(found, ramu_ref.Distortion) else ramu_ref.distortion(found, name)


def distortion_fingerprint(distortion: ramu_ref.Distortion) -> str:
    """A digest of g's values on a fine grid of [0, 1] (10,001 points, to 12 digits): a user distortion
    is recorded by name, and this tells whether the g behind the name is still the run's."""
    values = np.asarray(distortion.g(np.linspace(0.0, 1.0, 10_001)), dtype=np.float64)
    return hashlib.sha256(np.round(values, 12).tobytes()).hexdigest()[:16]


def resolve_distortion(spec: str) -> ramu_ref.Distortion:
    """The distortion of a recorded spec: a built-in (``ramu_ref.parse_distortion``), a user one by
    module ("user:MODULE:ATTR", import_distortion) or a registered one ("user:NAME")."""
    if isinstance(spec, str) and spec.startswith(USER_PREFIX):
        name = spec.removeprefix(USER_PREFIX)
        if ":" in name:
            if name not in USER_DISTORTIONS:
                USER_DISTORTIONS[name] = import_distortion(name)
            return USER_DISTORTIONS[name]
        if name not in USER_DISTORTIONS:
            raise ValueError(f"{spec!r} is a user distortion that this process does not know: call "
                             f"deep.config.register_distortion(ramu_ref.distortion(g, {name!r})) with the run's g "
                             "first")  # fmt: skip
        return USER_DISTORTIONS[name]
    return ramu_ref.parse_distortion(spec)


def check_sample_weights(distortion: ramu_ref.Distortion, n: int, atol: float = 1e-9) -> None:
    """Refuse a distortion whose weights for n samples (ramu_ref.sample_weights, the ones the critic
    targets use) are not those of a coherent risk measure: each non-negative, summing to one, and
    non-decreasing towards the upper tail (what concavity of g gives, Lemma 2). A g checked concave on
    a grid can still break this between the grid's points (u + 0.3 sin(2000 pi u) does, for n = 3)."""
    w = ramu_ref.sample_weights(distortion, n)
    shown = "[" + ", ".join(f"{x:.4g}" for x in w) + "]"
    if np.any(w < -atol) or abs(w.sum() - 1.0) > 1e-6 or np.any(np.diff(w) < -atol):
        raise ValueError(f"{distortion.label}'s weights for {n} samples are {shown}: not non-negative, summing to "
                         "one and non-decreasing towards the upper tail, so g is not a concave distortion at those "
                         "points")  # fmt: skip


# Fields that say where and how a run executes, not what it is: a resume may change them (deep/cli.py).
PROCESS_FIELDS = ("device", "threads", "tensorboard")


@dataclass(frozen=True)
class RunConfig:
    """Everything that defines a run (saved as config.json; --resume reads it back)."""

    task: str
    algo: str = "ramu"
    # A spec string ("wang:0.75", "cvar:0.5", "user:NAME") or a ramu_ref.Distortion, recorded as its spec.
    risk_reward: str = "wang:0.75"
    risk_cost: str = "wang:0.75"
    eps: float = 0.1
    samples: int = 5
    steps: int = 1_000_000
    seed: int = 0
    device: str = "cpu"
    safety_coeff: float | None = None
    initial_steps: int = 10_000
    block: int = 3_000
    checkpoint_every: int = 50_000
    buffer_size: int = 1_000_000
    threads: int | None = None
    compile: bool = False  # torch.compile the update's losses (faster after a ~30-40 s compile)
    precision: str = PAPER.precision  # fp32 (reference) or bf16
    estep_critic: str = PAPER.estep_critic  # E-step / CRPO twins: pessimistic (reference) or first (faster)
    fidelity: str = PAPER.fidelity  # the learner: "paper" or "reference" (the authors' code), FIDELITIES
    risk_weighting: str = PAPER.risk_weighting  # RAMU's risk estimator: "sorted" or "unsorted-2023"
    # Quick-run knobs (paper values by default): network width, batch size, E-step actions.
    hidden: int = PAPER.hidden
    batch_size: int = PAPER.batch_size
    action_samples: int = PAPER.action_samples
    learning_rate: float = PAPER.learning_rate  # Adam, policy and critics; other values are not the paper's
    # Diagnostic knobs of docs/results.md's MPO sanity check; other values are not the paper's.
    tau: float = PAPER.tau  # Polyak rate of every target network
    init_log_alpha_std: float = PAPER.init_log_alpha_std  # softplus-raw initial covariance-KL multiplier
    episode_steps: int = envs.EPISODE_STEPS  # truncate episodes earlier (time limit, not terminal)
    tensorboard: bool = False  # also write the CSV logs as TensorBoard events (deep/run/board.py)

    def __post_init__(self) -> None:
        for name in ("risk_reward", "risk_cost"):
            value = getattr(self, name)
            if isinstance(value, ramu_ref.Distortion):
                object.__setattr__(self, name, distortion_spec(value))

    @property
    def algorithm(self) -> Algorithm:
        return ALGORITHMS[self.algo]

    def validate(self) -> RunConfig:
        """Raise ValueError with a readable message for any invalid field; return self. The CLI and
        the Python API both go through here (flags are named as on the command line)."""
        check_field_types(self)
        if self.task not in envs.TASKS:
            raise ValueError(f"unknown task {self.task!r}; choose from {', '.join(sorted(envs.TASKS))}")
        if self.algo not in ALGORITHMS:
            raise ValueError(f"unknown algo {self.algo!r}; choose from {', '.join(ALGOS)}")
        for name in ("samples", "steps", "block", "checkpoint_every", "buffer_size", "hidden", "batch_size",
                     "episode_steps"):  # fmt: skip
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        for name in ("risk_reward", "risk_cost"):
            try:
                distortion = resolve_distortion(getattr(self, name))
                if self.algorithm.risk:
                    distortion.require_concave("RAMU's risk measure (Theorem 1)")
                    check_sample_weights(distortion, self.samples)
            except ValueError as e:
                raise ValueError(f"--{name.replace('_', '-')}: {e}") from None
        if not 0.0 <= self.eps < 0.5:
            raise ValueError(f"--eps must lie in [0, 0.5) (factors 1 +- 2 eps stay positive), got {self.eps}")
        if self.initial_steps < 0:
            raise ValueError(f"--initial-steps must be >= 0, got {self.initial_steps}")
        if self.seed < 0:
            raise ValueError(f"--seed must be >= 0, got {self.seed}")
        if self.episode_steps > envs.EPISODE_STEPS:
            raise ValueError(f"--episode-steps must be <= {envs.EPISODE_STEPS}, got {self.episode_steps}")
        if self.tensorboard and not tensorboard_available():
            raise ValueError(f"--tensorboard needs the tensorboard package: {TENSORBOARD_HINT}")
        if not (math.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise ValueError(f"--learning-rate must be a finite number > 0, got {self.learning_rate}")
        if not (math.isfinite(self.tau) and 0.0 < self.tau <= 1.0):
            raise ValueError(f"--tau must lie in (0, 1] (1 = copy the online networks), got {self.tau}")
        if not math.isfinite(self.init_log_alpha_std):
            raise ValueError(f"--init-log-alpha-std must be a finite number, got {self.init_log_alpha_std}")
        if self.action_samples < 2:
            raise ValueError(f"--action-samples must be >= 2, got {self.action_samples}")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"--threads must be >= 1, got {self.threads}")
        if self.safety_coeff is not None and not 0.0 <= self.safety_coeff <= 1.0:
            raise ValueError(f"--safety-coeff must lie in [0, 1], got {self.safety_coeff}")
        # FAKE_ACCELERATOR: the data-less stand-in for CUDA that traces the GPU path (deep/agent/devices.py)
        if self.device not in ("cpu", "cuda", FAKE_ACCELERATOR) and not (
            self.device.startswith("cuda:") and self.device[5:].isdigit()
        ):
            raise ValueError(f"--device must be cpu, cuda or cuda:N, got {self.device!r}")
        if self.precision not in PRECISION_CHOICES:
            raise ValueError(f"--precision must be one of {', '.join(PRECISION_CHOICES)}, got {self.precision!r}")
        for name, choices in (("estep_critic", TWINS), ("fidelity", FIDELITIES), ("risk_weighting", RISK_WEIGHTINGS)):
            if getattr(self, name) not in choices:
                flag = f"--{name.replace('_', '-')}"
                raise ValueError(f"{flag} must be one of {', '.join(choices)}, got {getattr(self, name)!r}")
        if self.fidelity == "reference":
            if self.algorithm.adversary:
                raise ValueError(f"--fidelity reference is not available for --algo {self.algo}: its adversary "
                                 "learner has the paper mode only")  # fmt: skip
            if self.init_log_alpha_std != RunConfig.init_log_alpha_std:
                raise ValueError("--init-log-alpha-std is a paper-mode knob; --fidelity reference starts the std "
                                 f"dual at the authors' {REFERENCE['init_log_alpha_std']:g}")  # fmt: skip
        for flags in (("risk_reward", "risk_cost"), ("risk_weighting",), ("eps", "samples")):
            given = [f for f in flags if getattr(self, f) != getattr(RunConfig, f)]
            if given and not takes_setting(self.algo, flags[0]):
                names = "/".join(f"--{f.replace('_', '-')}" for f in flags)
                raise ValueError(f"{names} apply to --algo {' or '.join(algos_taking(flags[0]))} only, not {self.algo}")
        return self

    def randomization(self) -> dict[str, tuple[float, float]] | None:
        """The training envs' per-reset randomization (``dr``: the task's dr_in, ``dr-ood``: dr_out)."""
        which = self.algorithm.randomization
        return None if which is None else getattr(envs.TASKS[self.task], which).as_randomization()

    def record(self) -> dict:
        """config.json's content: the fields (null for the settings the algorithm does not use:
        takes_setting), plus the derived training randomization (null if none), the fingerprint of each
        user distortion the run uses (distortion_fingerprint) and the values the run resolved
        (``resolved``: the task's safety coefficient where the field is null)."""
        fields_ = {k: (v if takes_setting(self.algo, k) else None) for k, v in asdict(self).items()}
        resolved = {"safety_coeff": envs.TASKS[self.task].safety_coeff if self.safety_coeff is None else self.safety_coeff}
        return {**fields_, "randomization": self.randomization(), "user_distortions": self.user_distortions(),
                "resolved": resolved}  # fmt: skip

    def user_distortions(self) -> dict[str, str]:
        """{field: distortion_fingerprint} of the risk settings that name a user distortion the run uses."""
        if not self.algorithm.risk:
            return {}
        return {name: distortion_fingerprint(resolve_distortion(getattr(self, name)))
                for name in ("risk_reward", "risk_cost") if getattr(self, name).startswith(USER_PREFIX)}  # fmt: skip

    def fingerprint(self) -> str:
        """A digest of what the run is: every field but the process fields and the length (those a
        resume may change). policy.pt and evaluation.json carry it, so a file of another run is told
        apart from this run's own."""
        identity = {k: v for k, v in asdict(self).items() if k not in (*PROCESS_FIELDS, "steps")}
        return hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:16]

    def hyperparameters(self) -> Hyperparameters:
        """The paper's hyperparameters with this run's knobs."""
        knobs = ("hidden", "batch_size", "action_samples", "learning_rate", "tau", "init_log_alpha_std",
                 "estep_critic", "precision", "risk_weighting")  # fmt: skip
        return dataclasses.replace(PAPER, **{k: getattr(self, k) for k in knobs}).in_mode(self.fidelity)

    @classmethod
    def load(cls, run_dir: Path) -> RunConfig:
        path = Path(run_dir) / "config.json"
        data = read_json(path)
        if data is None:
            raise ValueError(f"{run_dir} is not a run directory (no config.json)")
        # Runs from before the option used twin 0 in the E-step: a resume continues them as they were.
        data.setdefault("estep_critic", "first")
        # ... and were the paper's learner with the sorted risk estimator.
        data.setdefault("fidelity", "paper")
        data.setdefault("risk_weighting", "sorted")
        known = {f.name for f in fields(cls)}
        # A setting the algorithm does not use is recorded as null: it stands at its default.
        unused = {k for k in ALGORITHM_FIELDS if data.get(k, "") is None}
        try:
            config = cls(**{k: v for k, v in data.items() if k in known and k not in unused})
            check_field_types(config)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{path}: {e}") from None
        return config


# What each annotated type admits: an int is a float too, a bool is neither (True would train as seed 1).
TENSORBOARD_HINT = "pip install 'ramu[tensorboard]'"


def tensorboard_available() -> bool:
    """Whether the tensorboard package (needed by torch.utils.tensorboard, deep/run/board.py) is installed."""
    return importlib.util.find_spec("tensorboard") is not None


FAKE_ACCELERATOR = "fakecuda"  # deep/agent/devices.py: the fake accelerator's device type
_FIELD_TYPES = {"int": (int,), "float": (int, float), "bool": (bool,), "str": (str,)}


def takes(annotation: str, value) -> bool:
    """Whether a field annotated ``annotation`` (``int``, ``float``, ``bool``, ``str``, each optionally
    ``| None``; other annotations are not checked here) takes ``value``: a bool is not an int, an int
    is a float. The one type rule of RunConfig, EvalSettings, Resources and study files."""
    annotation = str(annotation)
    base, optional = annotation.removesuffix(" | None"), annotation.endswith(" | None")
    allowed = _FIELD_TYPES.get(base)
    if allowed is None:
        return True
    if value is None:
        return optional
    return isinstance(value, allowed) and not (isinstance(value, bool) and bool not in allowed)


def check_field_types(config) -> None:
    """Raise ValueError naming the first field of the dataclass ``config`` whose value its annotation
    does not take (``takes``): the Python API and study files get the CLI's type checks (steps=2.5,
    compile="false" and seed=True are refused)."""
    for f in fields(config):
        value, annotation = getattr(config, f.name), str(f.type)
        if not takes(annotation, value):
            base, optional = annotation.removesuffix(" | None"), annotation.endswith(" | None")
            flag = f"--{f.name.replace('_', '-')}"
            raise ValueError(f"{flag} must be {'an' if base == 'int' else 'a'} {base}{' or None' if optional else ''}, "
                             f"got {value!r} ({type(value).__name__})")  # fmt: skip


def check_stackable(configs: Sequence[RunConfig]) -> None:
    """Raise ValueError unless ``configs`` are runs that differ only by seed (they can share a process)."""
    if not configs:
        raise ValueError("no run to train")
    seeds = [c.seed for c in configs]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds has duplicates: {seeds}")
    first = dataclasses.replace(configs[0], seed=0)
    for c in configs[1:]:
        if dataclasses.replace(c, seed=0) != first:
            diff = [f.name for f in fields(RunConfig) if f.name != "seed" and getattr(c, f.name) != getattr(first, f.name)]
            raise ValueError(f"stacked runs must differ only by seed; seed {c.seed} differs in {', '.join(diff)}")
    if configs[0].algorithm.adversary and len(configs) > 1:
        raise ValueError(f"--algo {configs[0].algo} trains one seed per process (its adversary learner is not "
                         "stacked); give one --seed")  # fmt: skip


@dataclass(frozen=True)
class EvalSettings:
    """episodes per test environment, grid size, episode length cap, deterministic (mean) actions, the
    episodes' seed, and what is perturbed: ``parameter`` (None: the task's test parameter) over
    [``low``, ``high``] (None: the task's test range; required for any other parameter). The values
    a task allows are checked against the task by ``deep.run.evaluate.test_perturbation``."""

    episodes: int = 10
    grid: int = envs.GRID_SIZE
    max_steps: int = envs.EPISODE_STEPS
    deterministic: bool = False
    seed: int = 0
    parameter: str | None = None
    low: float | None = None
    high: float | None = None

    def validate(self) -> EvalSettings:
        check_field_types(self)
        for name in ("episodes", "grid", "max_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.max_steps > envs.EPISODE_STEPS:
            raise ValueError(f"--max-steps must be <= {envs.EPISODE_STEPS}, got {self.max_steps}")
        if (self.low is None) != (self.high is None):
            raise ValueError(f"--range needs both ends (low and high), got low={self.low}, high={self.high}")
        if self.low is not None:
            if not (math.isfinite(self.low) and math.isfinite(self.high) and self.low < self.high):
                raise ValueError(f"--range must be finite with low < high, got {self.low} {self.high}")
            if self.grid < 2:
                raise ValueError("--grid 1 evaluates the nominal value only; with --range give --grid >= 2")
        return self


def test_perturbation(task: str, settings: EvalSettings) -> envs.TestPerturbation:
    """What ``settings`` perturbs on ``task``: its parameter (default the task's test parameter), that
    parameter's nominal value, and the range (default the task's test range, which only the test
    parameter has). Raises ValueError naming the option for an unknown parameter, a missing range or a
    value the parameter cannot take."""
    spec = envs.TASKS[task]
    name = settings.parameter if settings.parameter is not None else spec.test.parameter
    if name not in spec.parameters:
        raise ValueError(f"--param: {task} has no parameter {name!r}; it has {', '.join(sorted(spec.parameters))}")
    if settings.low is None:
        if name != spec.test.parameter:
            raise ValueError(f"--param {name}: {task}'s test range is for {spec.test.parameter}; give --range LOW HIGH")
        return spec.test
    parameter = spec.parameters[name]
    low, high = (parameter.check(v, "--range") for v in (settings.low, settings.high))
    return envs.TestPerturbation(name, parameter.nominal, low, high)
