"""E-step critic option (pessimistic twins by default) and ``--precision bf16`` (mixed precision).

The independent oracle for the critics is ``reference_q``: every member evaluated one at a time with
``torch.nn.functional`` on the concatenated [state, action] input, in float64 — not ``mlp_forward``
(which splits the first layer and batches the members).
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from test_deep_helpers import ACTION_DIM, OBS_DIM, random_batch, small_hp, small_learner

from deep.agent import mpo
from deep.agent.adversary import Adversary, adversary_losses
from deep.agent.learner import Learner
from deep.agent.networks import (
    NUMPY_EXPM1,
    NUMPY_TANH,
    TANH_CLAMP,
    TANH_P,
    TANH_Q,
    Critics,
    elu,
    numpy_elu,
    numpy_route,
    tanh,
)
from deep.agent.update import critic_targets, estep_values, losses, normalize, sample_noise, target_spec
from deep.config import Hyperparameters
from deep.run.train import RunConfig, train


def reference_q(critics: Critics, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """Q of every member (objectives, twins, R) for rows [obs[r], action[r]], member by member, float64."""
    net, x = critics.net, torch.cat([obs, action], dim=-1).double()
    out = []
    for m in range(net.norm_weight.shape[0]):
        layers = [(layer.weight[m].double(), layer.bias[m, 0].double()) for layer in (*net.hidden, net.output)]
        (w0, b0), *hidden, (wo, bo) = layers
        h = F.layer_norm(x @ w0 + b0, (w0.shape[1],), net.norm_weight[m, 0].double(), net.norm_bias[m, 0].double())
        h = torch.tanh(h)
        for w, b in hidden:
            h = F.elu(h @ w + b)
        out.append((h @ wo + bo)[:, 0])
    return torch.stack(out).view(critics.objectives, 2, -1)


def estep_inputs(learner: Learner, b: int = 16, seed: int = 0):
    batch = random_batch(b, seed=seed)
    state = learner.state()
    noise = sample_noise(learner.spec, learner.hp, OBS_DIM, ACTION_DIM, torch.Generator().manual_seed(seed))
    _, actions, _, _ = critic_targets(learner.nets, state, batch, noise, learner.hp)
    return batch, state, noise, normalize(batch.obs, state), actions


def trained_learner(hp: Hyperparameters, updates: int = 20) -> Learner:
    """Updates move the twins apart (at initialisation they differ only by their random init)."""
    learner = small_learner(hp=hp)
    for i in range(updates):
        learner.update([random_batch(hp.batch_size, seed=100 + i)])
    return learner


@pytest.mark.parametrize("objective", [None, 0, 1])
def test_estep_values_are_min_reward_and_max_cost_of_the_twins(objective):
    learner = trained_learner(small_hp())
    assert learner.hp.estep_critic == "pessimistic"  # the reference code's choice is the default
    _, _, _, obs, actions = estep_inputs(learner)
    n, b = actions.shape[:2]
    q = reference_q(learner.nets.target_critics, obs.repeat(n, 1), actions.clamp(-1, 1).reshape(n * b, -1))
    expected = torch.stack([q[0].amin(dim=0), q[1].amax(dim=0)]).view(2, n, b)
    got = estep_values(learner.nets.target_critics, obs, actions, learner.hp, objective)
    expected = expected if objective is None else expected[objective]
    torch.testing.assert_close(got.double(), expected, rtol=1e-5, atol=1e-6)
    # The twins do differ here, so min/max is not trivially twin 0.
    assert (q[:, 0] - q[:, 1]).abs().max() > 1e-3


def test_first_twin_option_uses_twin_zero_only():
    hp = small_hp(estep_critic="first")
    learner = trained_learner(hp)
    _, _, _, obs, actions = estep_inputs(learner)
    n, b = actions.shape[:2]
    q = reference_q(learner.nets.target_critics, obs.repeat(n, 1), actions.clamp(-1, 1).reshape(n * b, -1))
    got = estep_values(learner.nets.target_critics, obs, actions, hp)
    torch.testing.assert_close(got.double(), q[:, 0].view(2, n, b), rtol=1e-5, atol=1e-6)


def test_the_option_changes_exactly_the_estep_values():
    """Same networks, batch and noise: the critic targets and the critic loss are identical under both
    settings; the CRPO estimate is the mean of the E-step cost values (max twin, or twin 0)."""
    learner = trained_learner(small_hp())
    batch, state, noise, obs, actions = estep_inputs(learner)
    results = {}
    for twins in ("pessimistic", "first"):
        hp = dataclasses.replace(learner.hp, estep_critic=twins)
        targets = critic_targets(learner.nets, state, batch, noise, hp)[0]
        _, _, metrics = losses(learner.nets, state, batch, noise, learner.spec, hp)
        results[twins] = targets, metrics
    assert torch.equal(results["pessimistic"][0], results["first"][0])
    critic_loss = 0  # METRICS order: critic_loss first
    assert results["pessimistic"][1][critic_loss] == results["first"][1][critic_loss]
    n, b = actions.shape[:2]
    q = reference_q(learner.nets.target_critics, obs.repeat(n, 1), actions.clamp(-1, 1).reshape(n * b, -1))
    estimate = -2  # METRICS: ..., "constraint_estimate", "cost_branch"
    torch.testing.assert_close(results["pessimistic"][1][estimate].double(), q[1].amax(dim=0).mean(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(results["first"][1][estimate].double(), q[1, 0].mean(), rtol=1e-5, atol=1e-6)
    assert results["pessimistic"][1][estimate] > results["first"][1][estimate]  # max twin >= twin 0


@pytest.mark.parametrize("twins", ["pessimistic", "first"])
def test_adversary_maximises_the_same_cost_values_as_the_agent_estep(twins):
    hp = small_hp(estep_critic=twins)
    learner = trained_learner(hp)
    adversary = Adversary(OBS_DIM, ACTION_DIM, hp, torch.device("cpu"), seed=1)
    batch = random_batch(hp.batch_size, seed=7)
    action_noise = torch.randn(hp.action_samples, hp.batch_size, ACTION_DIM, generator=torch.Generator().manual_seed(3))
    _, _, metrics = adversary_losses(adversary.policy, adversary.target_policy, learner.nets.target_critics,
                                     adversary.state(learner.state()), batch, action_noise, hp)  # fmt: skip
    obs = normalize(batch.obs, learner.state())
    with torch.no_grad():
        mean, std = adversary.target_policy(obs)
    actions = (mean + std * action_noise).clamp(-1, 1)
    q = reference_q(learner.nets.target_critics, obs.repeat(hp.action_samples, 1), actions.reshape(-1, ACTION_DIM))
    expected = q[1].amax(dim=0) if twins == "pessimistic" else q[1, 0]
    torch.testing.assert_close(metrics[1].double(), expected.mean(), rtol=1e-5, atol=1e-6)  # adversary_q_cost


def test_bad_settings_are_refused_with_their_name():
    with pytest.raises(ValueError, match="estep_critic"):
        Hyperparameters(estep_critic="second")
    with pytest.raises(ValueError, match="precision"):
        Hyperparameters(precision="fp16")
    with pytest.raises(ValueError, match="--precision"):
        RunConfig("cartpole_swingup", precision="half").validate()
    with pytest.raises(ValueError, match="--estep-critic"):
        RunConfig("cartpole_swingup", estep_critic="min").validate()


# --- bf16 ------------------------------------------------------------------------------------------
def test_bf16_tanh_routes():
    """Eager: exactly float32 tanh rounded once to bf16. Compiled: 1 - 2 / (1 + exp(2x)), within 2e-7 of the
    float64 tanh (before its rounding to bf16, i.e. far below bf16's ~4e-3 relative resolution)."""
    x = torch.cat([torch.linspace(-12, 12, 100_001), torch.logspace(-8, 1, 1000), -torch.logspace(-8, 1, 1000)])
    xb = x.bfloat16()
    assert torch.equal(tanh(xb), torch.tanh(xb.float()).bfloat16())
    assert tanh(xb).dtype == torch.bfloat16
    assert torch.equal(tanh(x), torch.from_numpy(np.tanh(x.numpy())) if NUMPY_TANH else torch.tanh(x))

    compiled = torch.compile(tanh, dynamic=False)
    got = compiled(xb).double()
    exact = torch.tanh(xb.double())
    # One bf16 rounding of a value within 2e-7 of tanh: at most one bf16 ulp (2^-8 relative) away.
    assert ((got - exact).abs() <= exact.abs() * 2.0**-8 + 2e-7).all()


def test_compiled_float32_tanh_is_within_four_ulps_of_tanh_with_its_derivative():
    """Under torch.compile on the CPU, float32 tanh is tanh_rational: within 3.1 float32 ulps of the
    float64 tanh over [-20, 20] and down to 1e-30 (measured 2.7), its derivative within 1e-6 of
    1 - tanh^2 and finite everywhere (0 beyond the clamp, where tanh's is < 5e-7); eager is torch.tanh."""
    x = torch.cat([torch.linspace(-20, 20, 400_001), torch.logspace(-30, 1.3, 20_000), -torch.logspace(-30, 1.3, 20_000),
                   torch.tensor([0.0, TANH_CLAMP, -TANH_CLAMP, 1e4, -1e4])]).requires_grad_(True)  # fmt: skip
    got = torch.compile(tanh, dynamic=False)(x)
    exact = torch.tanh(x.detach().double())
    ulp = torch.finfo(torch.float32).eps * exact.float().double().abs().clamp(min=torch.finfo(torch.float32).tiny)
    assert ((got.detach().double() - exact).abs() <= 4 * ulp).all()
    got.sum().backward()
    assert torch.isfinite(x.grad).all() and (x.grad.double() - (1 - exact**2)).abs().max() < 1e-6
    assert torch.equal(tanh(x.detach().requires_grad_(True)), torch.tanh(x.detach()))  # eager with autograd: torch's


def float32_ulps(got: torch.Tensor, exact: torch.Tensor) -> torch.Tensor:
    """|got - exact| in float32 ulps of exact (exact float64, rounded to float32 for its spacing)."""
    spacing = np.spacing(np.abs(exact.float().numpy())).astype(np.float64)
    return (got.double() - exact).abs() / torch.from_numpy(spacing)


def test_eager_float32_tanh_without_autograd_takes_numpy_within_one_and_a_half_ulps():
    """Eager float32 tanh of a tensor that needs no gradient runs in NumPy (``numpy_route``) where its
    loop is vectorized (``NUMPY_TANH``): within 1.5 float32 ulps of the float64 tanh (measured 1.36 on
    EPYC4) over [-20, 20] and down to 1e-30, the input untouched; with autograd, torch's tanh and its
    gradient; inside vmap, torch's own."""
    x = torch.cat([torch.linspace(-20, 20, 400_001), torch.logspace(-30, 1.3, 20_000), -torch.logspace(-30, 1.3, 20_000),
                   torch.tensor([0.0, -0.0, 1e4, -1e4])])  # fmt: skip
    kept = x.clone()
    assert numpy_route(x) and not numpy_route(x.clone().requires_grad_(True))
    exact = torch.tanh(x.double())
    got = tanh(x)
    assert torch.equal(x, kept)
    assert torch.equal(got, torch.from_numpy(np.tanh(x.numpy())) if NUMPY_TANH else torch.tanh(x))
    assert float32_ulps(got, exact).max() <= 1.5

    with_grad = x.clone().requires_grad_(True)
    out = tanh(with_grad)
    out.sum().backward()
    assert torch.equal(out.detach(), torch.tanh(x))
    torch.testing.assert_close(with_grad.grad.double(), 1 - exact**2)
    rows = x[:440_000].view(4, -1)
    routes = []
    batched = torch.func.vmap(lambda v: routes.append(numpy_route(v)) or tanh(v))(rows)
    assert routes == [False] and torch.equal(batched, torch.tanh(rows))


def test_eager_float32_elu_without_autograd_and_on_one_thread_takes_numpy_within_two_and_a_half_ulps():
    """Eager float32 ELU of a tensor that needs no gradient, with one torch thread, runs in NumPy
    (``numpy_elu``) where its expm1 is vectorized (``NUMPY_EXPM1``): x itself for x > 0, within 2.5
    float32 ulps of the float64 expm1 for x <= 0 (measured 2.15 on EPYC4; torch's: 1.0), F.elu's
    values at +-0, +-inf and NaN, no overflow warning where expm1 overflows, the input untouched. With
    autograd, with two threads and inside vmap: torch's F.elu, its values and gradient exactly."""
    import warnings

    x = torch.cat([torch.linspace(-30, 30, 600_001), torch.logspace(-30, 1.5, 20_000), -torch.logspace(-30, 1.5, 20_000),
                   torch.tensor([0.0, -0.0, 88.8, 89.0, 1e4, -1e4, -1e-45])])  # fmt: skip
    special = torch.tensor([float("inf"), -float("inf"), float("nan")])
    kept = x.clone()
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            got, got_special = elu(x), elu(special)
        assert torch.equal(x, kept)
        assert torch.equal(got, torch.from_numpy(numpy_elu(x.numpy())) if NUMPY_EXPM1 else F.elu(x))
        assert torch.equal(got[x > 0], x[x > 0])
        exact = torch.where(x.double() > 0, x.double(), torch.expm1(x.double()))
        assert float32_ulps(got, exact).max() <= 2.5
        assert torch.equal(got_special[:2], torch.tensor([float("inf"), -1.0])) and got_special[2].isnan()

        with_grad = x.clone().requires_grad_(True)
        out = elu(with_grad)
        out.sum().backward()
        reference = x.clone().requires_grad_(True)
        F.elu(reference).sum().backward()
        assert torch.equal(out.detach(), F.elu(x)) and torch.equal(with_grad.grad, reference.grad)
        rows = x[:640_000].view(4, -1)
        assert torch.equal(torch.func.vmap(elu)(rows), F.elu(rows))
        torch.set_num_threads(2)
        assert numpy_route(x) and torch.equal(elu(x), F.elu(x))
    finally:
        torch.set_num_threads(threads)


def test_numpy_tanh_follows_numpys_dispatch():
    """NUMPY_TANH reads NumPy's own dispatch table: with NumPy's AVX-512 targets disabled (as on an
    AVX2-only CPU) its float32 tanh is still vectorized where NumPy has an AVX2 loop for this CPU;
    with AVX2 disabled as well it is the scalar baseline and the route is off."""
    import os
    import subprocess
    import sys

    from numpy.lib.introspect import opt_func_info

    def numpy_tanh(disabled: str) -> str:
        probe = "from deep.agent.networks import NUMPY_TANH; print(NUMPY_TANH)"
        env = {**os.environ, "NPY_DISABLE_CPU_FEATURES": disabled}
        return subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True,
                              check=True).stdout.strip()  # fmt: skip

    avx512 = "AVX512F AVX512CD AVX512_SKX AVX512_CLX AVX512_CNL AVX512_ICL AVX512_SPR X86_V4"
    avx2 = "AVX2 FMA3 X86_V3"
    avx2_loop = "X86_V3" in opt_func_info(func_name="^tanh$", signature="float32")["tanh"]["ff"]["available"]
    assert numpy_tanh(avx512) == str(avx2_loop)
    assert numpy_tanh(f"{avx512} {avx2}") == "False"


def test_the_rational_tanh_coefficients_are_the_fit_that_scripts_fit_tanh_makes():
    """TANH_P and TANH_Q are what scripts/fit_tanh.py's fit of tanh's relative error returns (so the
    constants can be re-derived, not only trusted), to below float32's resolution (the fit's last
    digits follow the CPU's LAPACK path: 2.3e-9 relative apart on Zen 3 and Zen 4), and its float32
    error is within 3.1 ulps."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / "fit_tanh.py"
    spec = importlib.util.spec_from_file_location("fit_tanh", path)
    fit_tanh = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(fit_tanh)
    p, q = fit_tanh.fit()
    half_float32_ulp = 2.0**-24
    np.testing.assert_allclose(p, TANH_P, rtol=half_float32_ulp)
    np.testing.assert_allclose(q, TANH_Q, rtol=half_float32_ulp)
    assert fit_tanh.CLAMP == TANH_CLAMP and fit_tanh.max_ulps(p, q) <= 3.1


def test_bf16_keeps_float32_masters_and_float32_outputs():
    learner = trained_learner(small_hp(precision="bf16"), updates=3)
    params = [p for g in learner.optimizer.param_groups for p in g["params"]]
    assert all(p.dtype == torch.float32 for p in params)
    assert all(v.dtype == torch.float32 for s in learner.optimizer.state.values() for v in s.values()
               if torch.is_tensor(v) and v.dim() > 0)  # fmt: skip
    _, _, _, obs, actions = estep_inputs(learner)
    assert estep_values(learner.nets.target_critics, obs, actions, learner.hp).dtype == torch.float32
    assert learner.nets.policy(obs, torch.bfloat16)[0].dtype == torch.float32


def test_bf16_agrees_with_float32_on_fixed_inputs():
    """Paper shapes (3x256, batch 256, N = 20, n = 5, walker dimensions); the same networks, batch and
    noise through both precisions. Measured (torch 2.13 CPU): bootstrap part of the targets 0.5% relative
    error, E-step values 0.65%, mean total-variation distance of the E-step weights 0.43%, log
    temperature 1.2e-3, gradient cosine >= 0.99996 (critics) / 0.9996 (policy). The bounds are ~3-4x
    those: bf16 keeps 8 significant bits (unit roundoff 2^-9 = 0.2%), compounded over 4 layers; a
    genuinely wrong bf16 path (wrong weights, a lost bias, a dtype mix-up) is off by far more.
    """
    hp32 = Hyperparameters()
    hp16 = dataclasses.replace(hp32, precision="bf16")
    learner = Learner(24, 6, target_spec("ramu"), hp32, "cpu", seeds=0)
    for i in range(30):  # trained a little, so values and gradients are not those of the initialisation
        learner.update([random_batch(256, seed=100 + i, obs_dim=24, action_dim=6)])
    batch = random_batch(256, seed=1, obs_dim=24, action_dim=6)
    noise = sample_noise(learner.spec, hp32, 24, 6, torch.Generator().manual_seed(5))
    state = learner.state()
    params = [*learner.nets.critics.parameters(), *learner.nets.policy.parameters(), learner.log_alphas]
    out = {}
    for hp in (hp32, hp16):
        targets, actions, _, _ = critic_targets(learner.nets, state, batch, noise, hp)
        q = estep_values(learner.nets.target_critics, normalize(batch.obs, state), actions, hp)
        loss, log_temperatures, _ = losses(learner.nets, state, batch, noise, learner.spec, hp)
        out[hp.precision] = targets, q, log_temperatures, torch.autograd.grad(loss, params)
    (t32, q32, lt32, g32), (t16, q16, lt16, g16) = out["fp32"], out["bf16"]
    signals = torch.stack([batch.reward, batch.cost])

    def rel(a, b):
        return ((a - b).norm() / a.norm()).item()

    assert 0 < rel(t32 - signals, t16 - signals) < 0.02  # > 0: the bf16 path really ran
    assert rel(q32, q16) < 0.02
    assert (lt32 - lt16).abs().max() < 0.01
    w32, _ = mpo.weights_and_kl(q32[:1], lt32[:1])
    w16, _ = mpo.weights_and_kl(q16[:1], lt16[:1])
    assert (0.5 * (w32 - w16).abs().sum(dim=1)).mean() < 0.02
    n_critic = len(list(learner.nets.critics.parameters()))
    for i, (a, b) in enumerate(zip(g32, g16)):
        cosine = F.cosine_similarity(a.flatten(), b.flatten(), dim=0)
        assert cosine > (0.9995 if i < n_critic else 0.998), (i, cosine)


def test_precision_and_estep_are_recorded_and_kept_on_resume(tmp_path):
    config = RunConfig("cartpole_swingup", algo="ramu", steps=200, initial_steps=100, block=50, checkpoint_every=100,
                       episode_steps=50, hidden=16, batch_size=16, action_samples=4, precision="bf16",
                       estep_critic="first", threads=2)  # fmt: skip
    run = train(config, tmp_path, progress=False)
    assert run.learner.hp.precision == "bf16" and run.learner.hp.estep_critic == "first"
    saved = json.loads((tmp_path / "config.json").read_text())
    assert saved["precision"] == "bf16" and saved["estep_critic"] == "first"
    assert RunConfig.load(tmp_path) == config
    # A config.json written before the option existed resumes with the E-step it was trained with.
    del saved["estep_critic"], saved["precision"]
    (tmp_path / "config.json").write_text(json.dumps(saved))
    legacy = RunConfig.load(tmp_path)
    assert legacy.estep_critic == "first" and legacy.precision == "fp32"
    assert RunConfig("cartpole_swingup").estep_critic == "pessimistic"


def final_returns(run_dir, episodes: int) -> tuple[float, float]:
    """Mean reward and cost of the last ``episodes`` training episodes of a run."""
    import csv

    with open(run_dir / "episodes.csv") as f:
        rows = list(csv.DictReader(f))[-episodes:]
    return sum(float(r["reward"]) for r in rows) / len(rows), sum(float(r["cost"]) for r in rows) / len(rows)


@pytest.mark.slow
def test_bf16_training_matches_float32_within_seed_noise(tmp_path):
    """Slow (~8 min on 2 cores): RAMU on the real cartpole_swingup, 3 seeds in each precision, paper
    hyperparameters except the quick-run sizes and 12,000 steps. bf16 must not change what is learned:
    per precision, the mean over seeds of the last 3 episodes' reward and cost; the two means must
    differ by less than 2.5 standard errors of their difference (plus a floor of 15 reward / 30 cost
    for seeds that happen to agree closely). The runs and the table are in docs/deep.md. At 12,000
    steps RAMU is still in CRPO's early phase (cost branch while the buffer holds the exploration's
    violations), so the returns are low in both precisions; what is compared is what was learned.
    """
    import statistics

    results: dict[str, list[tuple[float, float]]] = {"fp32": [], "bf16": []}
    for precision in results:
        for seed in range(3):
            config = RunConfig("cartpole_swingup", algo="ramu", steps=12_000, initial_steps=2_000, block=1_000,
                               checkpoint_every=10**6, seed=seed, hidden=64, batch_size=64, action_samples=10,
                               precision=precision, threads=2)  # fmt: skip
            train(config, tmp_path / f"{precision}_s{seed}", progress=False)
            results[precision].append(final_returns(tmp_path / f"{precision}_s{seed}", 3))
    print("\nprecision  seed  reward  cost")
    for precision, rows in results.items():
        for seed, (reward, cost) in enumerate(rows):
            print(f"{precision:9s} {seed:5d} {reward:7.1f} {cost:5.1f}")
    for column, floor in ((0, 15.0), (1, 30.0)):
        a = [r[column] for r in results["fp32"]]
        b = [r[column] for r in results["bf16"]]
        se = (statistics.variance(a) / len(a) + statistics.variance(b) / len(b)) ** 0.5
        diff = statistics.mean(a) - statistics.mean(b)
        print(f"column {column}: fp32 {statistics.mean(a):.1f}, bf16 {statistics.mean(b):.1f}, se {se:.1f}")
        assert abs(diff) < 2.5 * se + floor, (column, a, b)
