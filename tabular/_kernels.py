"""Numba kernels of a RAMU sweep: rho over the K models for every state-action row.

The distortion is never evaluated per sweep: it is folded into a table built once per MDP and
distortion, and the kernels only compare, index and multiply-add, in blocks of rows laid out so the
comparisons vectorize across rows. One block routine (`_risk_block`) serves both tables:

- order codes (mu shared by all pairs, K <= 6): the K(K-1)/2 pairwise comparisons form a code;
  W[code, k] holds the greedy weight of model k for the order that code describes.
- subsets (any mu): G[m, A] = g(mu_m(A)) over all 2^K subsets; the weight of model k is
  G[above_k + k] - G[above_k], with above_k the set of models ranking above it.

Ranking rule (a strict total order, so ties are harmless: the Choquet sum telescopes): model j ranks
above model k iff (x_j, j) > (x_k, k) lexicographically.

Two drivers feed it. Dense models: BLAS computes X[n, k] = (P_k V)(n), then `risk_rows` applies rho.
Sparse models: `sweep_csr` forms each block's X from the pair-major CSR operator in L1, applies rho and
writes signal + gamma * rho, so X never reaches memory (`csr_product` is its product alone, a
benchmark baseline). `checked_values` validates Q and pi while it forms V. Each driver exists serial
and threaded (`[False]` / `[True]`). `ramu_ref.risk` is the reference all are tested against.
"""

from __future__ import annotations

from itertools import combinations

import numpy as np
from numba import njit, prange

_BLOCK = 256  # rows per task: the block's scratch stays in L1
# Threads pay off only on large sweeps; on small MDPs waking them costs more than the sweep itself.
PARALLEL_MIN_ROWS = 65_536
MAX_ORDER_K = 6  # 2^(K(K-1)/2) * K table entries: 30 KiB at K = 5, 1.5 MiB at K = 6


@njit(cache=True)
def _order_block(y, m, W, pj, pk, code, res):
    """res[t] = sum_k W[code(t), k] * y[k, t] for the first m columns of y: (K, _BLOCK)."""
    K = y.shape[0]
    code[:m] = 0
    for p in range(pj.shape[0]):
        j, k, bit = pj[p], pk[p], np.int32(1 << p)
        for t in range(m):
            code[t] += bit * np.int32(y[j, t] > y[k, t])  # j < k: j above k iff strictly larger
    for t in range(m):
        acc = 0.0
        for k in range(K):
            acc += W[code[t], k] * y[k, t]
        res[t] = acc


@njit(cache=True)
def _subset_block(y, m, n0, Gf, stride, above, res):
    """res[t] = sum_k (G[above_k + k] - G[above_k]) * y[k, t], G the row n0 + t of Gf (stride 0: shared)."""
    K = y.shape[0]
    res[:m] = 0.0
    # Stream the block's table rows in first, in order: the lookups below then hit L1/L2, not DRAM.
    warm = 0.0
    for i in range(n0 * stride, (n0 + m) * stride, 8):
        warm += Gf[i]
    res[0] = 0.0 * warm  # keeps the loads (0 * x is not folded: x may be inf or NaN)
    for k in range(K):
        above[:m] = 0
        for j in range(K):
            bit = np.int32(1 << j)
            if j > k:  # ties: the larger index ranks above
                for t in range(m):
                    above[t] += bit * np.int32(y[j, t] >= y[k, t])
            elif j < k:
                for t in range(m):
                    above[t] += bit * np.int32(y[j, t] > y[k, t])
        for t in range(m):
            base = (n0 + t) * stride + above[t]
            res[t] += (Gf[base + (1 << k)] - Gf[base]) * y[k, t]


@njit(cache=True)
def _risk_block(y, m, n0, use_order, W, pj, pk, Gf, stride, code, res):
    """rho over the K models (rows of y) for the block's m pairs, from the order-code or the subset table."""
    if use_order:
        _order_block(y, m, W, pj, pk, code, res)
    else:
        _subset_block(y, m, n0, Gf, stride, code, res)


@njit(cache=True)
def _row_dot(indptr, indices, data, V, r):
    """(P V)(r) for CSR row r, summed in storage order (as scipy's product does)."""
    acc = 0.0
    for i in range(indptr[r], indptr[r + 1]):
        acc += data[i] * V[np.uint64(indices[i])]  # unsigned: no negative-index wraparound per entry
    return acc


def _make_rows_kernel(parallel: bool):
    blocks = prange if parallel else range  # a closure cell: keys the serial and threaded caches apart

    @njit(parallel=parallel, cache=True)
    def risk_rows(X, sign, use_order, W, pj, pk, Gf, stride, out):
        """out[n] = sign * rho(sign * X[n, :]) for X: (N, K) materialized per-model expectations."""
        N, K = X.shape
        for b in blocks((N + _BLOCK - 1) // _BLOCK):
            n0 = b * _BLOCK
            m = min(_BLOCK, N - n0)
            y = np.empty((K, _BLOCK))
            code = np.empty(_BLOCK, dtype=np.int32)  # scratch: order codes or subset masks (int32 lanes)
            res = np.empty(_BLOCK)
            for k in range(K):
                for t in range(m):
                    y[k, t] = sign * X[n0 + t, k]
            _risk_block(y, m, n0, use_order, W, pj, pk, Gf, stride, code, res)
            for t in range(m):
                out[n0 + t] = sign * res[t]

    return risk_rows


def _make_sweep_kernel(parallel: bool):
    blocks = prange if parallel else range  # a closure cell: keys the serial and threaded caches apart

    @njit(parallel=parallel, cache=True)
    def sweep_csr(indptr, indices, data, V, K, sign, use_order, W, pj, pk, Gf, stride, signal, scale, out):
        """The fused sparse sweep: out[n] = signal[n] + scale * rho(sign * (P_k V)(n), k < K).

        The operator is pair-major CSR (row n*K + k holds P_k(. | pair n)); each block's K x _BLOCK
        expectations are formed in L1 and consumed there, never written to memory.
        """
        N = out.shape[0]
        for b in blocks((N + _BLOCK - 1) // _BLOCK):
            n0 = b * _BLOCK
            m = min(_BLOCK, N - n0)
            y = np.empty((K, _BLOCK))
            code = np.empty(_BLOCK, dtype=np.int32)  # scratch: order codes or subset masks (int32 lanes)
            res = np.empty(_BLOCK)
            for t in range(m):
                r = (n0 + t) * K
                for k in range(K):
                    y[k, t] = sign * _row_dot(indptr, indices, data, V, r + k)
            _risk_block(y, m, n0, use_order, W, pj, pk, Gf, stride, code, res)
            for t in range(m):
                out[n0 + t] = signal[n0 + t] + scale * res[t]

    return sweep_csr


def _make_product_kernel(parallel: bool):
    blocks = prange if parallel else range  # a closure cell: keys the serial and threaded caches apart

    @njit(parallel=parallel, cache=True)
    def csr_product(indptr, indices, data, V, K, reduce, out):
        """The fused sweep's CSR product alone, same blocks and threads (a benchmark baseline).

        reduce False: out[n*K + k] = (P_k V)(n), the (S*A*K,) expectations. reduce True: out[n] = sum_k
        (P_k V)(n), the same reads with one write per pair (the sweep's streaming floor).
        """
        N = (indptr.shape[0] - 1) // K
        for b in blocks((N + _BLOCK - 1) // _BLOCK):
            n0 = b * _BLOCK
            m = min(_BLOCK, N - n0)
            if reduce:
                for n in range(n0, n0 + m):
                    acc = 0.0
                    for r in range(n * K, n * K + K):
                        acc += _row_dot(indptr, indices, data, V, r)
                    out[n] = acc
            else:
                for r in range(n0 * K, (n0 + m) * K):
                    out[r] = _row_dot(indptr, indices, data, V, r)

    return csr_product


def _make_values_kernel(parallel: bool):
    blocks = prange if parallel else range  # a closure cell: keys the serial and threaded caches apart

    @njit(parallel=parallel, cache=True)
    def checked_values(Q, pi, mode, tol, V):
        """V[s] = sum_a pi[s, a] Q[s, a] (mode 0), max_a Q[s, a] (1) or min_a Q[s, a] (2), in one pass.

        Returns False when any entry needs the full checks (`tabular.bellman.check_q`, `check_policy`):
        a non-finite Q or pi, a negative pi, or a pi row sum farther than `tol` from 1.
        """
        S, A = Q.shape
        bad = 0
        for b in blocks((S + _BLOCK - 1) // _BLOCK):
            nbad = 0
            for s in range(b * _BLOCK, min(S, (b + 1) * _BLOCK)):
                # A non-finite entry makes its row's sum non-finite (0 * inf and x + nan are nan), and so
                # does an overflow: rejected either way, and the full checks then decide.
                if mode == 0:
                    acc, total, low = 0.0, 0.0, 0.0
                    for a in range(A):
                        p = pi[s, a]
                        acc += p * Q[s, a]
                        total += p
                        low = min(low, p)
                    nbad += (acc - acc != 0.0) | (not abs(total - 1.0) <= tol) | (low < 0.0)
                    V[s] = acc
                else:
                    best, total = Q[s, 0], 0.0
                    for a in range(A):
                        q = Q[s, a]
                        total += q
                        best = max(best, q) if mode == 1 else min(best, q)
                    nbad += total - total != 0.0
                    V[s] = best
            bad += nbad
        return bad == 0

    return checked_values


risk_rows = {p: _make_rows_kernel(p) for p in (False, True)}
sweep_csr = {p: _make_sweep_kernel(p) for p in (False, True)}
csr_product = {p: _make_product_kernel(p) for p in (False, True)}
checked_values = {p: _make_values_kernel(p) for p in (False, True)}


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


_NO_W, _NO_PAIRS, _NO_G = np.zeros((1, 1)), np.zeros(0, dtype=np.int64), np.zeros(1)


def table_args(table) -> tuple:
    """The kernels' (use_order, W, pj, pk, Gf, stride) for a `tabular.bellman.risk_table` table."""
    if isinstance(table, tuple):
        W, pj, pk = table
        return True, W, pj, pk, _NO_G, 0
    return False, _NO_W, _NO_PAIRS, _NO_PAIRS, table.ravel(), table.shape[1] if table.shape[0] > 1 else 0
