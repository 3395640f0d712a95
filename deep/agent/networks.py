"""Networks: ensemble MLPs for the twin critics and the diagonal Gaussian policy (docs/deep.md, *The algorithm as implemented*).

Every network is an *ensemble* MLP: its parameters carry a leading member axis E, and one batched
product per layer (``affine``) evaluates all members at once. The critic of the constrained learner is a
single ensemble of 4 members (reward twin 0, reward twin 1, cost twin 0, cost twin 1), so one pass
serves both objectives and both twins; the policy is an ensemble of 1. Stacking several seeds later
means growing E, not a second code path.

Architecture (paper Table 5): 3 hidden layers of 256 (the width is a knob for quick tests); the first is Linear -> LayerNorm -> tanh, the
others Linear -> ELU.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from deep.agent import devices
from deep.agent.targets import pessimistic
from deep.config import TWINS  # how Critics.values combines the twins

INIT_STD = 0.3  # initial policy standard deviation (the authors' code's, as its std head gives at 0)
MIN_STD = 1e-4  # floor of the policy standard deviation (at most the authors' 1e-3)
# softplus(raw + offset) + MIN_STD equals INIT_STD at raw = 0.
_STD_OFFSET = math.log(math.expm1(INIT_STD - MIN_STD))
ALL = slice(None)
REFERENCE_MIN_STD = 1e-3  # the authors' floor of the policy standard deviation


@dataclass(frozen=True)
class NetworkStyle:
    """How a learner mode (deep.config.FIDELITIES) builds its networks.

    ``init``: "torch" (``nn.Linear``'s uniform +-1/sqrt(fan_in) for weights and biases, the output
    layer times its scale) or "variance-scaling" (Keras VarianceScaling(scale, mode="fan_out",
    distribution="uniform"): weights uniform in +-sqrt(3 scale / fan_out), ``hidden_scale`` for the
    hidden layers and the output scale for the last; biases zero). ``std_head``: "offset"
    (std = softplus(raw + c) + MIN_STD) or "scaled" (std = max(softplus(raw) INIT_STD / log 2, 1e-3)).
    """

    layer_norm_eps: float
    init: str
    critic_output_scale: float
    policy_output_scale: float
    std_head: str
    hidden_scale: float = 1.0


STYLES = {
    "paper": NetworkStyle(1e-5, "torch", 1.0, 1e-2, "offset"),  # F.layer_norm's default epsilon
    # The authors' code: Keras LayerNormalization's epsilon, Acme's initialisation, final gain 1e-4.
    "reference": NetworkStyle(1e-3, "variance-scaling", 1e-4, 1e-4, "scaled", hidden_scale=0.333),
}


class EnsembleLinear(nn.Module):
    """Parameters of E independent affine maps in -> out (applied by ``mlp_forward``), initialised
    per ``init`` (see ``NetworkStyle``) with ``scale``."""

    def __init__(self, members: int, in_features: int, out_features: int, scale: float = 1.0, init: str = "torch") -> None:
        super().__init__()
        if init == "torch":
            bound = scale / math.sqrt(in_features)
            self.weight = nn.Parameter(torch.empty(members, in_features, out_features).uniform_(-bound, bound))
            self.bias = nn.Parameter(torch.empty(members, 1, out_features).uniform_(-bound, bound))
        elif init == "variance-scaling":
            bound = math.sqrt(3.0 * scale / out_features)
            self.weight = nn.Parameter(torch.empty(members, in_features, out_features).uniform_(-bound, bound))
            self.bias = nn.Parameter(torch.zeros(members, 1, out_features))
        else:
            raise ValueError(f"init must be 'torch' or 'variance-scaling', got {init!r}")


class MlpParams(NamedTuple):
    """The tensors of an ensemble MLP: per layer (weight (E, in, out), bias (E, 1, out)), then the
    first layer's LayerNorm scale and shift (E, 1, width), and its epsilon."""

    layers: tuple[tuple[torch.Tensor, torch.Tensor], ...]
    norm_weight: torch.Tensor
    norm_bias: torch.Tensor
    norm_eps: float


def mlp_forward(
    params: MlpParams, x: torch.Tensor, dtype: torch.dtype | None = None, rows: torch.Tensor | None = None
) -> torch.Tensor:
    """Linear -> LayerNorm -> tanh, then (Linear -> ELU) x 2, then Linear, for every member at once.

    Ensemble tensors (E, in, out): x (R, in) shared by all members, or (E, R, in) -> (E, R, out).
    Single-network tensors (``single(params)``: weights (in, out)): x (R, in) -> (R, out) with plain
    ``addmm``, which the actor uses for its one-row calls. A pure function of the tensors, so the
    learner (module parameters) and the actor (a per-block snapshot) run the same code.

    ``rows`` (R, in_r) (or (E, R, in_r)) completes a split input: row r of the network's input is
    [x[r % R0], rows[r]] with x (R0, in - in_r) and R a multiple of R0. The first layer is then
    x W_x + rows W_r, so x's part is computed once for the R / R0 rows that share it (the critics'
    input is [state, action]; in the E-step N actions share each state).

    ``dtype`` is the compute dtype (``--precision``): with ``torch.bfloat16`` the parameters are cast
    from their float32 masters (autograd sends float32 gradients back to them) and the matmuls and
    activations run in bf16 (LayerNorm's statistics accumulate in float32 inside the kernel); the
    output is always float32, so everything downstream of a network (risk, E-step, losses) is float32.
    """
    if dtype is not None and dtype != x.dtype:
        params, x = cast(params, dtype), x.to(dtype)
        rows = None if rows is None else rows.to(dtype)
    (w0, b0), *hidden, (w_out, b_out) = params.layers
    members = w0.dim() == 3
    if members and x.dim() == 2:  # the same rows for every member (e.g. critic inputs)
        x = x.expand(w0.shape[0], -1, -1)
    width = (w0.shape[-1],)
    if rows is None:
        h = F.layer_norm(affine(x, w0, b0), width, eps=params.norm_eps)
    else:
        split, shared = x.shape[-1], x.shape[-2]
        per_row = torch.matmul(rows.unflatten(-2, (-1, shared)), w0[..., split:, :].unsqueeze(-3))  # (.., R/R0, R0, H)
        # normalised before the flatten: the same rows (eager: the same bits), and Inductor's kernel for
        # the E-step's first layer runs ~13% faster (benchmarks/README.md)
        h = F.layer_norm(per_row + affine(x, w0[..., :split, :], b0).unsqueeze(-3), width, eps=params.norm_eps)
        h = h.flatten(-3, -2)
    h = tanh(torch.addcmul(params.norm_bias, h, params.norm_weight))
    for w, b in hidden:
        h = elu(affine(h, w, b))
    return affine(h, w_out, b_out).float()


def affine(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """x w + b: ensemble tensors x (E, R, in), w (E, in, out), b (E, 1, out) -> (E, R, out), or
    single-network x (R, in), w (in, out), b (1, out) -> (R, out) (``addmm``).

    One output (the critics' last layer) is a dot product per row, sum_i x_i w_i + b: a batched matmul
    with one column runs at a small fraction of its speed on the CPU (the E-step's (4, 5120, 64) x
    (4, 64, 1) took 1.6 ms, half of a 64-wide hidden layer; benchmarks/README.md), and under
    ``torch.compile`` the product fuses into the kernel of the activation before it. Under
    ``torch.compile`` on the CPU the bias is added after a plain ``bmm``, so that it fuses into the
    next elementwise kernel instead of being broadcast into the output before the product. Each form
    rounds differently from ``baddbmm`` by float32 ulps.
    """
    if w.dim() == 2:
        return torch.addmm(b, x, w)
    if w.shape[-1] == 1:
        return (x * w.mT).sum(dim=-1, keepdim=True) + b
    if x.device.type == "cpu" and torch.compiler.is_compiling():
        return torch.bmm(x, w) + b
    return torch.baddbmm(b, x, w)


# tanh x = x P(x^2) / Q(x^2) on |x| <= TANH_CLAMP (a rational fit of the relative error, degree 4 over 4 in x^2,
# made by scripts/fit_tanh.py; benchmarks/README.md): within 3.1 float32 ulps of tanh everywhere once |x| is clamped, since float32
# tanh rounds to within 3 ulps of 1 beyond the clamp. Coefficients from the lowest power up.
TANH_P = (0.9999999976285247, 0.13460606730275892, 0.003591031357015731, 2.223161843467134e-05, 1.5745733502848916e-08)
TANH_Q = (1.0, 0.46793936401663777, 0.0262375490027031, 0.00034437336753139814, 8.722052039263526e-07)
TANH_CLAMP = 7.90531110763549805


def tanh(x: torch.Tensor) -> torch.Tensor:
    """tanh(x), with faster routes on the CPU. Eager float32: NumPy's tanh on the ``numpy_route``
    (no autograd), else torch.tanh; eager bf16 is computed in float32 and rounded once (torch's bf16
    tanh runs ~5x slower than its float32 one, 4.5 vs 0.9 ms on 5.2M values, benchmarks/README.md).
    Under ``torch.compile``, where Inductor's tanh runs ~4x slower than an exp on the same values
    (benchmarks/README.md): float32 takes ``tanh_rational`` (within 3.1 float32 ulps of tanh,
    tests/test_deep_precision.py); bf16 takes tanh x = 1 - 2 / (1 + exp(2x)), whose absolute error,
    <= 2e-7, is far below bf16's resolution. Any dtype on CUDA takes torch.tanh.
    """
    if x.device.type != "cpu":
        return torch.tanh(x)
    if torch.compiler.is_compiling():
        if x.dtype == torch.float32:
            return tanh_rational(x)
        if x.dtype == torch.bfloat16:
            return 1.0 - 2.0 / (1.0 + torch.exp(2.0 * x))
    if x.dtype == torch.bfloat16:
        return torch.tanh(x.float()).to(x.dtype)
    if NUMPY_TANH and numpy_route(x):
        return in_numpy(np.tanh, x)
    return torch.tanh(x)


def numpy_simd(function: str) -> bool:
    """Whether NumPy's float32 loop of the ufunc ``function`` runs a SIMD target on this CPU, not its
    baseline (NumPy >= 2's dispatch table; False where NumPy cannot say)."""
    try:
        from numpy.lib.introspect import opt_func_info
    except ImportError:
        return False
    loops = opt_func_info(func_name=f"^{function}$", signature="float32").get(function, {})
    return bool(loops) and all(not loop["current"].startswith("baseline") for loop in loops.values())


# Whether tanh and ELU may take NumPy (``numpy_route``): NumPy's float32 tanh is vectorized from AVX2
# up, its expm1 (ELU's) from AVX-512 up.
NUMPY_TANH = numpy_simd("tanh")
NUMPY_EXPM1 = numpy_simd("expm1")


def elu(x: torch.Tensor) -> torch.Tensor:
    """ELU (alpha 1). Eager float32 on the ``numpy_route`` with one torch thread, where NumPy's expm1
    is vectorized (``NUMPY_EXPM1``): ``numpy_elu`` (x itself for x > 0, NumPy's expm1 for x <= 0):
    1.4x faster than torch's ELU on the E-step's rows on EPYC4 (1.65 against 2.36 ms on 1.3M values,
    torch's expm1 being the slow part; benchmarks/README.md). With more threads torch's ELU runs
    in parallel and NumPy's would not; with autograd, under ``torch.compile``, inside vmap and on
    CUDA, torch's own."""
    if NUMPY_EXPM1 and numpy_route(x) and torch.get_num_threads() == 1:
        return in_numpy(numpy_elu, x)
    return F.elu(x)


def numpy_elu(a: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """ELU (alpha 1) in NumPy: max(expm1(min(a, 0)), a), which is a for a > 0 (expm1 0 = 0) and
    expm1 a for a <= 0 (where expm1 a >= a): one transcendental pass and two cheap ones, none of
    which overflows, into ``out`` if given. NaN stays NaN, +-inf go to +inf and -1 as in ``F.elu``."""
    out = np.minimum(a, 0, out=out)
    np.expm1(out, out=out)
    return np.maximum(out, a, out=out)


def in_numpy(function, x: torch.Tensor) -> torch.Tensor:
    """``function(a, out=...)`` of a NumPy elementwise function on ``x``'s float32 CPU values, into a
    new tensor (the ``numpy_route``'s tanh and ELU)."""
    out = torch.empty_like(x)
    function(x.numpy(), out=out.numpy())
    return out


def numpy_route(x: torch.Tensor) -> bool:
    """Whether ``tanh`` or ``elu`` of ``x`` may run in NumPy (where ``NUMPY_TANH`` or ``NUMPY_EXPM1``
    says its loop is vectorized): eager float32 on the CPU, outside autograd (``x`` needs no
    gradient: the E-step's and the targets' passes), not traced by ``torch.compile`` nor wrapped by
    ``torch.func`` (a stacked learner's vmap), contiguous. torch's CPU tanh runs ~7x slower than
    NumPy's vectorized loop on EPYC4 (1.3M float32 values: 3.8 vs 0.53 ms, benchmarks/README.md),
    faster than torch's even on two threads, and NumPy's is within 1.4 ulps of the float64 tanh (tests/test_deep_precision.py). The
    actor's ``numpy_forward`` uses the same NumPy tanh."""
    return (
        x.device.type == "cpu" and x.dtype == torch.float32 and not x.requires_grad and x.is_contiguous()
        and not torch.compiler.is_compiling() and not torch._C._functorch.is_functorch_wrapped_tensor(x)
    )  # fmt: skip


def tanh_rational(
    x: torch.Tensor, p_coef: tuple[float, ...] = TANH_P, q_coef: tuple[float, ...] = TANH_Q
) -> torch.Tensor:
    """tanh as x P(x^2) / Q(x^2) (``p_coef``, ``q_coef`` from the lowest power up: TANH_P, TANH_Q, or a
    candidate fit's in scripts/fit_tanh.py) on x clamped to +-TANH_CLAMP: fused multiply-adds and one
    division, which Inductor vectorizes into the loop around it (its own tanh costs 3.6x an exp of the
    same values on the CPU). The clamp makes the derivative 0 beyond it (tanh's is < 5e-7 there)."""
    x = x.clamp(-TANH_CLAMP, TANH_CLAMP)
    square = x * x
    p, q = torch.full_like(x, p_coef[-1]), torch.full_like(x, q_coef[-1])
    for a, b in zip(reversed(p_coef[:-1]), reversed(q_coef[:-1])):
        p, q = p * square + a, q * square + b
    return x * p / q


def cast(params: MlpParams, dtype: torch.dtype) -> MlpParams:
    """Every tensor of ``params`` in ``dtype`` (differentiable: gradients flow back in float32)."""
    to = lambda t: t.to(dtype)  # noqa: E731
    return MlpParams(tuple((to(w), to(b)) for w, b in params.layers), to(params.norm_weight), to(params.norm_bias),
                     params.norm_eps)  # fmt: skip


def single(params: MlpParams, member: int = 0) -> MlpParams:
    """Detached CPU copies of one member's tensors, without the member axis (for ``mlp_forward``)."""
    copy = lambda t: t[member].detach().cpu().clone()  # noqa: E731
    return MlpParams(tuple((copy(w), copy(b)) for w, b in params.layers), copy(params.norm_weight),
                     copy(params.norm_bias), params.norm_eps)  # fmt: skip


class NumpyMlp(NamedTuple):
    """One member's tensors as float32 numpy arrays for ``numpy_forward``: per layer (weight (in, out),
    bias (out,)), then the LayerNorm scale and shift (width,) and its epsilon."""

    layers: tuple[tuple[np.ndarray, np.ndarray], ...]
    norm_weight: np.ndarray
    norm_bias: np.ndarray
    norm_eps: float


def to_numpy(params: MlpParams, member: int = 0) -> NumpyMlp:
    """Contiguous float32 numpy copies of one member (for the actor's ``numpy_forward``)."""
    copy = lambda t: np.ascontiguousarray(devices.host(t[member]), dtype=np.float32).copy()  # noqa: E731
    flat = lambda t: copy(t).reshape(-1)  # noqa: E731
    return NumpyMlp(tuple((copy(w), flat(b)) for w, b in params.layers), flat(params.norm_weight),
                    flat(params.norm_bias), params.norm_eps)  # fmt: skip


def stack_numpy(members: Sequence[NumpyMlp]) -> NumpyMlp:
    """K single networks -> one NumpyMlp whose arrays carry a leading K axis (for a batched actor)."""
    stack = lambda arrays: np.ascontiguousarray(np.stack(arrays))  # noqa: E731
    layers = tuple((stack([m.layers[i][0] for m in members]), stack([m.layers[i][1] for m in members]))
                   for i in range(len(members[0].layers)))  # fmt: skip
    return NumpyMlp(layers, stack([m.norm_weight for m in members]), stack([m.norm_bias for m in members]),
                    members[0].norm_eps)  # fmt: skip


def numpy_forward(params: NumpyMlp, x: np.ndarray) -> np.ndarray:
    """``mlp_forward`` of K networks on one input row each, in float32 numpy: x (K, in) -> (K, out)
    with ``stack_numpy``'s arrays (weights (K, in, out)); x (in,) -> (out,) with one network's.

    The actor's per-step forward: on a single row, torch's per-op dispatch (~5-15 us per op on this
    CPU) costs more than the arithmetic, numpy's ufuncs about a third of that; a stacked run's K
    policies take one batched call per step. Tested equal to ``mlp_forward``
    (tests/test_deep_actor.py). LayerNorm as in ``F.layer_norm`` (biased variance, the network's epsilon);
    ELU by ``numpy_elu``.
    """
    (w0, b0), *hidden, (w_out, b_out) = params.layers
    linear = lambda h, w, b: (h[..., None, :] @ w)[..., 0, :] + b  # noqa: E731
    h = linear(x, w0, b0)
    width = h.shape[-1]
    h -= h.sum(axis=-1, keepdims=True) / width
    h *= params.norm_weight / np.sqrt((h * h).sum(axis=-1, keepdims=True) / width + np.float32(params.norm_eps))
    h = np.tanh(h + params.norm_bias)
    for w, b in hidden:
        h = numpy_elu(linear(h, w, b))
    return linear(h, w_out, b_out)


class EnsembleMLP(nn.Module):
    """Ensemble of MLPs (see ``mlp_forward``): input (R, in) or (E, R, in); output (E, R, out).

    ``members`` evaluates a subset of the members only (e.g. one twin per objective).
    """

    def __init__(
        self, members: int, in_features: int, out_features: int, hidden: int, output_scale: float = 1.0,
        style: NetworkStyle = STYLES["paper"],
    ) -> None:  # fmt: skip
        super().__init__()
        sizes = (in_features, hidden, hidden, hidden)
        self.hidden = nn.ModuleList(EnsembleLinear(members, i, o, style.hidden_scale, style.init)
                                    for i, o in zip(sizes[:-1], sizes[1:]))  # fmt: skip
        self.norm_weight = nn.Parameter(torch.ones(members, 1, hidden))
        self.norm_bias = nn.Parameter(torch.zeros(members, 1, hidden))
        self.output = EnsembleLinear(members, hidden, out_features, output_scale, style.init)
        self.norm_eps = style.layer_norm_eps

    def params(self, members: slice = ALL) -> MlpParams:
        layers = tuple((layer.weight[members], layer.bias[members]) for layer in (*self.hidden, self.output))
        return MlpParams(layers, self.norm_weight[members], self.norm_bias[members], self.norm_eps)

    def forward(
        self, x: torch.Tensor, members: slice = ALL, dtype: torch.dtype | None = None, rows: torch.Tensor | None = None
    ) -> torch.Tensor:
        return mlp_forward(self.params(members), x, dtype, rows)


def gaussian_head(out: torch.Tensor, action_dim: int, std_head: str = "offset") -> tuple[torch.Tensor, torch.Tensor]:
    """Policy network output (..., 2A) -> (mean, std), each (..., A); std per ``NetworkStyle.std_head``:
    "offset": softplus(raw + offset) + MIN_STD; "scaled": max(softplus(raw) INIT_STD / log 2, 1e-3)
    (the authors' log std = log softplus(raw) + log INIT_STD - log log 2, floored at log 1e-3).
    Both equal INIT_STD at raw = 0."""
    mean, raw_std = out.split(action_dim, dim=-1)
    if std_head == "scaled":
        return mean, (F.softplus(raw_std) * (INIT_STD / math.log(2.0))).clamp_min(REFERENCE_MIN_STD)
    return mean, F.softplus(raw_std + _STD_OFFSET) + MIN_STD


def numpy_std(raw_std: np.ndarray, std_head: str = "offset") -> np.ndarray:
    """``gaussian_head``'s std in float32 numpy (the actor's per-step path; tests/test_deep_actor.py)."""
    if std_head == "scaled":
        scaled = np.logaddexp(np.float32(0.0), raw_std) * np.float32(INIT_STD / math.log(2.0))
        return np.maximum(scaled, np.float32(REFERENCE_MIN_STD))
    return np.logaddexp(np.float32(0.0), raw_std + np.float32(_STD_OFFSET)) + np.float32(MIN_STD)


class GaussianPolicy(nn.Module):
    """Diagonal Gaussian policy pi(a|s) = N(mean(s), diag(std(s)^2)), std from ``gaussian_head``.

    The output layer starts small (``style.policy_output_scale``), so the initial policy has mean ~0
    and std ~INIT_STD. ``fidelity``: the learner mode whose ``NetworkStyle`` builds it.
    """

    def __init__(self, obs_dim: int, action_dim: int, hidden: int, fidelity: str = "paper") -> None:
        super().__init__()
        self.obs_dim, self.action_dim = obs_dim, action_dim
        style = STYLES[fidelity]
        self.std_head = style.std_head
        self.net = EnsembleMLP(1, obs_dim, 2 * action_dim, hidden, style.policy_output_scale, style)

    def forward(self, obs: torch.Tensor, dtype: torch.dtype | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """obs (R, obs_dim) normalised -> (mean, std), each (R, action_dim) in float32 (``dtype``: compute dtype)."""
        return gaussian_head(self.net(obs, dtype=dtype)[0], self.action_dim, self.std_head)


class Critics(nn.Module):
    """Twin Q-networks for each objective in one ensemble: Q(s, a) -> (objectives, 2, R).

    Objective 0 is the reward, objective 1 (if present) the cost; members are ordered
    (objective, twin), so a stride-2 slice selects twin 0 of every objective.
    """

    def __init__(self, obs_dim: int, action_dim: int, objectives: int, hidden: int, fidelity: str = "paper") -> None:
        super().__init__()
        self.objectives = objectives
        style = STYLES[fidelity]
        self.net = EnsembleMLP(2 * objectives, obs_dim + action_dim, 1, hidden, style.critic_output_scale, style)

    def forward(
        self, obs: torch.Tensor, action: torch.Tensor, dtype: torch.dtype | None = None, scale: torch.Tensor | None = None
    ) -> torch.Tensor:  # fmt: skip
        """obs (R0, obs_dim) normalised, action (R, action_dim) in [-1, 1] -> (objectives, 2, R) float32.

        Row r is Q(obs[r % R0], action[r]): R0 = R for one action per state, or R = N R0 for N actions
        per state (flattened action-major, (N, R0)), whose state part of the first layer is computed once.
        ``scale`` (objectives,): Q = scale x network output (the authors' critics learn values in units
        of the running return std; ``deep.agent.update.value_scale``), else Q = the output.
        """
        q = self.net(obs, dtype=dtype, rows=action).view(self.objectives, 2, -1)
        return q if scale is None else q * scale[:, None, None]

    def values(
        self, obs: torch.Tensor, action: torch.Tensor, twins: str, objective: int | None = None,
        dtype: torch.dtype | None = None, scale: torch.Tensor | None = None,
    ) -> torch.Tensor:  # fmt: skip
        """One value per objective: (R0, obs_dim), (R, A) -> (objectives, R), or (R,) for one ``objective``
        (rows and ``scale`` as in ``forward``; the scale is positive, so it commutes with the twins' min / max).

        ``twins="pessimistic"``: min over the reward twins, max over the cost twins (both twins of each
        objective are evaluated); ``"first"``: twin 0 of each objective only (half the work).
        """
        if twins not in TWINS:
            raise ValueError(f"twins must be one of {TWINS}, got {twins!r}")
        first = 0 if objective is None else 2 * objective
        stop = 2 * self.objectives if objective is None else first + 2
        members = slice(first, stop, 2 if twins == "first" else 1)
        q = self.net(obs, members, dtype, rows=action)[..., 0]  # (members, R)
        if twins != "first":
            q = pessimistic(q.view(-1, 2, q.shape[-1]), tuple(range(self.objectives)) if objective is None else (objective,))
        if scale is not None:
            q = q * (scale[:, None] if objective is None else scale[objective])
        return q if objective is None else q[0]


def polyak_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    """target <- target + tau (online - target), for every parameter, in one fused op."""
    with torch.no_grad():
        torch._foreach_lerp_(list(target.parameters()), list(online.parameters()), tau)
