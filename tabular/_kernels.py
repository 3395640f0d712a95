"""Numba kernels for the risk part of a RAMU sweep: rho over the K models for every state-action row.

A sweep first computes X[n, k] = (P_k V)(n) with one BLAS or sparse product; these kernels then apply
rho_g along k. The distortion is never evaluated per sweep: it is folded into a table built once per
MDP and distortion, and the kernels only compare, index and multiply-add, in blocks of rows laid out
so the comparisons vectorize across rows.

Ranking rule (a strict total order, so ties are harmless: the Choquet sum telescopes): model j ranks
above model k iff (x_j, j) > (x_k, k) lexicographically.

- `risk_rows_order` (mu shared by all pairs, K <= 6): the K(K-1)/2 pairwise comparisons form a code;
  W[code, k] holds the greedy weight of model k for the order that code describes.
- `risk_rows_subset` (any mu): G[m, A] = g(mu_m(A)) over all 2^K subsets; the weight of model k is
  G[above_k + k] - G[above_k], with above_k the set of models ranking above it.

`ramu_ref.risk` is the reference both are tested against.
"""

from __future__ import annotations

from itertools import combinations

import numpy as np
from numba import njit, prange

_BLOCK = 256  # rows per task: the block's scratch stays in L1
# Threads pay off only on large sweeps; on small MDPs waking them costs more than the sweep itself.
PARALLEL_MIN_ROWS = 65_536
MAX_ORDER_K = 6  # 2^(K(K-1)/2) * K table entries: 30 KiB at K = 5, 1.5 MiB at K = 6


def _make_order_kernel(parallel: bool):
    @njit(parallel=parallel, cache=True)
    def risk_rows_order(X, sign, W, pj, pk, out):
        """out[n] = sign * sum_k W[code(n), k] * sign * X[n, k]; X: (N, K), W: (2^P, K), pj/pk: (P,)."""
        N, K = X.shape
        for b in prange((N + _BLOCK - 1) // _BLOCK):
            n0 = b * _BLOCK
            m = min(_BLOCK, N - n0)
            y = np.empty((K, _BLOCK))
            code = np.zeros(_BLOCK, dtype=np.int64)
            for k in range(K):
                for t in range(m):
                    y[k, t] = sign * X[n0 + t, k]
            for p in range(pj.shape[0]):
                j, k, bit = pj[p], pk[p], 1 << p
                for t in range(m):
                    code[t] += bit * (y[j, t] > y[k, t])  # j < k: j above k iff strictly larger
            for t in range(m):
                acc = 0.0
                for k in range(K):
                    acc += W[code[t], k] * y[k, t]
                out[n0 + t] = sign * acc

    return risk_rows_order


def _make_subset_kernel(parallel: bool):
    @njit(parallel=parallel, cache=True)
    def risk_rows_subset(X, sign, G, out):
        """out[n] = sign * rho(sign * X[n, :]) with G: (1 or N, 2^K) subset values g(mu(A))."""
        N, K = X.shape
        Gf = G.ravel()
        stride = G.shape[1] if G.shape[0] > 1 else 0
        for b in prange((N + _BLOCK - 1) // _BLOCK):
            n0 = b * _BLOCK
            m = min(_BLOCK, N - n0)
            y = np.empty((K, _BLOCK))
            above = np.empty(_BLOCK, dtype=np.int64)
            acc = np.zeros(_BLOCK)
            for k in range(K):
                for t in range(m):
                    y[k, t] = sign * X[n0 + t, k]
            for k in range(K):
                above[:m] = 0
                for j in range(K):
                    bit = 1 << j
                    if j > k:  # ties: the larger index ranks above
                        for t in range(m):
                            above[t] += bit * (y[j, t] >= y[k, t])
                    elif j < k:
                        for t in range(m):
                            above[t] += bit * (y[j, t] > y[k, t])
                for t in range(m):
                    base = (n0 + t) * stride + above[t]
                    acc[t] += (Gf[base + (1 << k)] - Gf[base]) * y[k, t]
            for t in range(m):
                out[n0 + t] = sign * acc[t]

    return risk_rows_subset


risk_rows_order = {p: _make_order_kernel(p) for p in (False, True)}
risk_rows_subset = {p: _make_subset_kernel(p) for p in (False, True)}


def subset_table(mu_rows: np.ndarray, g) -> np.ndarray:
    """G[m, A] = g(sum_{k in A} mu_rows[m, k]) for every subset bitmask A of the K models: (M, 2^K)."""
    K = mu_rows.shape[1]
    bits = (np.arange(2**K)[:, None] >> np.arange(K)[None, :]) & 1  # (2^K, K)
    G = g._g_unchecked(mu_rows @ bits.T.astype(np.float64))
    G[:, 0], G[:, -1] = 0.0, 1.0  # g(0) = 0, g(1) = 1 exactly, whatever the float sums gave
    return np.ascontiguousarray(G)


def order_table(mu: np.ndarray, g) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Greedy weights per comparison code for a shared mu: (K,) -> (W: (2^P, K), pj: (P,), pk: (P,)).

    Bit p of a code says whether model pj[p] ranks above model pk[p] (pj < pk). Codes of cyclic
    tournaments never arise from real numbers; they get the weights of some order, never read.
    """
    K = mu.shape[0]
    pairs = np.array(list(combinations(range(K), 2)), dtype=np.int64).reshape(-1, 2)
    codes = np.arange(1 << len(pairs))
    j_wins = (codes[:, None] >> np.arange(len(pairs))[None, :]) & 1  # (codes, P)
    wins = np.zeros((len(codes), K), dtype=np.int64)
    np.add.at(wins.T, pairs[:, 0], j_wins.T)
    np.add.at(wins.T, pairs[:, 1], 1 - j_wins.T)
    top_first = np.argsort(-wins, axis=1, kind="stable")  # models from highest rank down
    g_top = g._g_unchecked(np.minimum(np.cumsum(mu[top_first], axis=1), 1.0))
    g_top[:, -1] = 1.0
    W = np.empty((len(codes), K))
    np.put_along_axis(W, top_first, np.diff(g_top, axis=1, prepend=0.0), axis=1)
    return W, np.ascontiguousarray(pairs[:, 0]), np.ascontiguousarray(pairs[:, 1])
