"""Tabular sweep benchmark: one RAMU Bellman sweep vs its bare data movement, the LP route, memory bandwidth.

    python benchmarks/tabular.py            # S = 500 and 2,000 dense (A = 8), S = 100,000 sparse (A = 4), K = 5
    python benchmarks/tabular.py --quick    # small sizes, a smoke run

All timings of one case are interleaved in the same process (sweep, bare, sweep, bare, ...) and the
median is reported, so the ratios compare like with like. "bare" is the product P_k V alone: BLAS for
dense models; for sparse ones the faster of scipy's product and the numba CSR product kernel that the
fused sweep is built on ("bare by" names it). Targets: sweep <= 1.15x bare; >= 1,000x faster than the LP
route; the dense S = 2,000 sweep reading P at >= 40% of the copy bandwidth.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

# Run as a script, this folder leads sys.path and this file's name would shadow the `tabular` package.
_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _HERE]

import numpy as np
import scipy.sparse as sp

from ramu_ref import wang
from ramu_ref.risk import _rho_last
from tabular import _kernels
from tabular.bellman import check_policy, check_q, checked_values, policy_values, ramu_bellman, risk_table
from tabular.mdp import UncertainMDP, model_expectations
from tabular.robust_lp import robust_bellman_lp

G = wang(0.75)


def dense_mdp(S: int, A: int, K: int, shared_mu: bool, rng) -> UncertainMDP:
    P = rng.random((K, S, A, S))
    P /= P.sum(axis=-1, keepdims=True)
    mu = rng.dirichlet(np.ones(K)) if shared_mu else rng.dirichlet(np.ones(K), size=(S, A))
    return UncertainMDP(P, mu, rng.random((S, A)), rng.random((S, A)), 0.99, np.full(S, 1.0 / S))


def sparse_mdp(S: int, A: int, K: int, successors: int, shared_mu: bool, rng) -> UncertainMDP:
    rows = S * A
    models = []
    for _ in range(K):
        indices = rng.integers(0, S, size=(rows, successors))
        indices.sort(axis=1)
        data = rng.random((rows, successors))
        data /= data.sum(axis=1, keepdims=True)
        indptr = np.arange(0, rows * successors + 1, successors)
        models.append(sp.csr_array((data.ravel(), indices.ravel().astype(np.int32), indptr), shape=(rows, S)))
    mu = rng.dirichlet(np.ones(K)) if shared_mu else rng.dirichlet(np.ones(K), size=(S, A))
    return UncertainMDP(models, mu, rng.random((S, A)), rng.random((S, A)), 0.99, np.full(S, 1.0 / S))


def timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def interleaved(fns: dict, repeats: int) -> dict[str, float]:
    """Median seconds of each function, run round-robin so load changes hit all of them alike."""
    for fn in fns.values():
        fn()  # warm-up: JIT compilation, caches, page faults
    samples = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            samples[name].append(timed(fn))
    return {name: statistics.median(ts) for name, ts in samples.items()}


def copy_bandwidth(n_bytes: int, repeats: int) -> float:
    """Bytes moved per second (read + write) by a large numpy array copy."""
    src = np.ones(n_bytes // 8)
    dst = np.empty_like(src)
    t = interleaved({"copy": lambda: np.copyto(dst, src)}, repeats)["copy"]
    return 2 * src.nbytes / t


def operator_bytes(mdp: UncertainMDP) -> int:
    P = mdp.stacked
    return P.data.nbytes + P.indices.nbytes + P.indptr.nbytes if mdp.is_sparse else P.nbytes


def numba_product(mdp: UncertainMDP, reduce: bool = False):
    """The fused sparse sweep's CSR product alone (same blocks, same threading): a second bare baseline.

    reduce=True writes sum_k P_k V, one value per pair, instead of the K expectations: the same reads
    as the sweep without its risk, a floor for the breakdown (not a baseline: it does not produce P_k V).
    """
    P, K = mdp.stacked, mdp.n_models
    out = np.empty(P.shape[0] // K if reduce else P.shape[0])
    kernel = _kernels.csr_product[mdp.n_states * mdp.n_actions >= _kernels.PARALLEL_MIN_ROWS]
    return lambda V: kernel(P.indptr, P.indices, P.data, V, K, reduce, out)


def bench_case(name: str, mdp: UncertainMDP, repeats: int, lp_pairs: int, rng) -> dict:
    """Sweep vs bare: dense bare is the BLAS product; sparse bare is the faster of scipy's product and
    the numba CSR product kernel, both timed in the same interleaved rounds."""
    S, A = mdp.n_states, mdp.n_actions
    Q = rng.random((S, A))
    pi = np.full((S, A), 1.0 / A)
    V = np.einsum("sa,sa->s", pi, Q)
    fns = {
        "sweep": lambda: ramu_bellman(mdp, Q, pi, G, "cost"),
        "bare": lambda: model_expectations(mdp, V),
    }
    if mdp.is_sparse:
        product = numba_product(mdp)
        fns["bare numba"] = lambda: product(V)
    t = interleaved(fns, repeats)
    bare_by = "BLAS" if not mdp.is_sparse else "scipy" if t["bare"] <= t["bare numba"] else "numba"
    bare = min(t["bare"], t.get("bare numba", np.inf))
    pairs = np.stack([rng.integers(0, S, lp_pairs), rng.integers(0, A, lp_pairs)], axis=1)
    t_lp = timed(lambda: robust_bellman_lp(mdp, Q, pi, G, "cost", pairs=pairs)) / lp_pairs * S * A
    nbytes = operator_bytes(mdp)
    return {
        "case": name,
        "sweep_ms": 1e3 * t["sweep"],
        "bare_ms": 1e3 * bare,
        "bare_by": bare_by,
        "ratio": t["sweep"] / bare,
        "lp_s": t_lp,
        "lp_speedup": t_lp / t["sweep"],
        "sweep_GBps": nbytes / t["sweep"] / 1e9,
        "bare_GBps": nbytes / bare / 1e9,
        "P_GB": nbytes / 1e9,
    }


def breakdown(mdp: UncertainMDP, repeats: int, rng) -> dict[str, float]:
    """Median ms of each stage of one sparse sweep, the unfused stages it replaces, and the numpy
    reference risk the kernels replace."""
    S, A, K = mdp.n_states, mdp.n_actions, mdp.n_models
    Q, pi = rng.random((S, A)), np.full((S, A), 1.0 / A)
    V = policy_values(Q, pi)
    X = model_expectations(mdp, V).reshape(S * A, K)
    args = _kernels.table_args(risk_table(mdp, G))
    P, out, signal = mdp.stacked, np.empty(S * A), mdp.cost.ravel()
    product, floor = numba_product(mdp), numba_product(mdp, reduce=True)
    parallel = S * A >= _kernels.PARALLEL_MIN_ROWS
    stages = {
        "validate + V, fused": lambda: checked_values(mdp, Q, pi, "cost"),
        "fused kernel (P_k V, risk, c + gamma risk)": lambda: _kernels.sweep_csr[parallel](
            P.indptr, P.indices, P.data, V, K, 1.0, *args, signal, mdp.gamma, out
        ),
        "P_k V (bare) scipy": lambda: model_expectations(mdp, V),
        "P_k V numba product": lambda: product(V),
        "P_k V numba, sum_k written (read floor)": lambda: floor(V),
        "unfused: validate Q and pi": lambda: (check_q(mdp, Q), check_policy(mdp, pi)),
        "unfused: V = pi . Q": lambda: policy_values(Q, pi),
        "unfused: risk kernel, 1 thread": lambda: _kernels.risk_rows[False](X, 1.0, *args, out),
        "unfused: risk kernel, threaded": lambda: _kernels.risk_rows[True](X, 1.0, *args, out),
        "unfused: c + gamma * risk": lambda: mdp.cost + mdp.gamma * out.reshape(S, A),
        "numpy reference risk": lambda: _rho_last(X, mdp.mu_sak.reshape(S * A, K), G),
    }
    return {name: 1e3 * t for name, t in interleaved(stages, repeats).items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="small sizes (smoke run)")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--lp-pairs", type=int, default=8, help="state-action pairs solved by the LP route")
    parser.add_argument("--breakdown", action="store_true", help="also time each stage of the sparse sweeps")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    scale = 10 if args.quick else 1
    cases = []
    for shared in (True, False):
        mu_label = "shared mu (K,)" if shared else "per-pair mu (S,A,K)"
        for S in (500 // scale, 2000 // scale):
            cases.append(
                (f"dense S={S} A=8 K=5, {mu_label}", lambda S=S, sh=shared: dense_mdp(S, 8, 5, sh, rng))
            )
        S = 100_000 // scale
        cases.append(
            (
                f"sparse S={S} A=4 K=5 (10 succ.), {mu_label}",
                lambda S=S, sh=shared: sparse_mdp(S, 4, 5, 10, sh, rng),
            )
        )
    bw = copy_bandwidth((1 << 27) if args.quick else (1 << 30), args.repeats)
    print(
        f"memory bandwidth (numpy copy of {'128 MiB' if args.quick else '1 GiB'}, read+write): {bw / 1e9:.2f} GB/s"
    )
    header = f"{'case':<44} {'sweep ms':>9} {'bare ms':>9} {'bare by':>7} {'ratio':>6} {'LP s (scaled)':>14} {'LP/sweep':>10} {'sweep GB/s':>10} {'% copy bw':>9}"
    print(header)
    print("-" * len(header))
    for name, make in cases:
        mdp = make()
        r = bench_case(name, mdp, args.repeats, args.lp_pairs, rng)
        print(
            f"{r['case']:<44} {r['sweep_ms']:>9.2f} {r['bare_ms']:>9.2f} {r['bare_by']:>7} {r['ratio']:>6.3f} {r['lp_s']:>14.1f} "
            f"{r['lp_speedup']:>10.0f} {r['sweep_GBps']:>10.2f} {100 * r['sweep_GBps'] * 1e9 / bw:>8.0f}%"
        )
        if args.breakdown and mdp.is_sparse:
            for stage, ms in breakdown(mdp, args.repeats, rng).items():
                print(f"    {stage:<44} {ms:8.2f} ms")


if __name__ == "__main__":
    main()
