"""Compiled loops (numba) for the per-texel box-constrained QPs of `relight.inverse.solve`.

`box_qp` is `solve.box_qp_reference`'s enumeration of free sets, texel by texel: the same free
sets in the same order, the same Cholesky arithmetic in the same order on the free block (the
reference's identity rows for fixed variables add exact zeros), the same KKT tests and the same
choice of the lowest value. Only the Gram-vector products' summation order may differ from
torch's batched matmul, so results agree to float64 rounding. A diagonal G (a texel no pixel
sees: its ridges only) is solved variable by variable, with the same arithmetic per variable
(where the reference's values tie to rounding, a variable within the KKT tolerance of 0 may
come out 0 there and tiny here). It avoids the reference's
2^K passes over [T, K, K] temporaries, which made most of a materials step's time at the
thesis's size (experiments/results/materials_speed.md). Values only, CPU, float64.
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def _box_qp(G, b, upper, out):
    T, K = b.shape
    L = np.zeros((K, K))
    y = np.zeros(K)
    x = np.zeros(K)
    gx = np.zeros(K)
    best = np.zeros(K)
    free = np.zeros(K, np.int64)
    for t in range(T):
        finite = True
        peak = 0.0
        for i in range(K):
            if not math.isfinite(b[t, i]):
                finite = False
            for j in range(K):
                if not math.isfinite(G[t, i, j]):
                    finite = False
            peak = max(peak, abs(G[t, i, i]))
        for i in range(K):
            best[i] = 0.0
        if not finite:  # the reference's identity rows turn inf × 0 into NaN: no free set is feasible
            for i in range(K):
                out[t, i] = min(0.0, upper[i])
            continue
        diagonal = True
        for i in range(K):
            if not G[t, i, i] > 0.0:
                diagonal = False
            for j in range(K):
                if j != i and G[t, i, j] != 0.0:
                    diagonal = False
        if diagonal:  # e.g. a texel no pixel sees (its ridges only): the variables decouple
            for i in range(K):
                root = math.sqrt(G[t, i, i])
                out[t, i] = min(max((b[t, i] / root) / root, 0.0), upper[i])
            continue
        threshold = -(1e-9 * max(peak, 1e-300)) * 1e3
        best_value = 0.0  # x = 0 is feasible with value 0
        for s in range(1, 1 << K):
            n = 0
            for k in range(K):
                if (s >> k) & 1:
                    free[n] = k
                    n += 1
            # Cholesky of the free block, then the two triangular solves (the reference's order)
            ok = True
            for jj in range(n):
                j = free[jj]
                acc = 0.0
                for kk in range(jj):
                    acc += L[jj, kk] * L[jj, kk]
                d = G[t, j, j] - acc
                if not d > 0.0:
                    ok = False
                    break
                L[jj, jj] = math.sqrt(d)
                for ii in range(jj + 1, n):
                    i = free[ii]
                    acc = 0.0
                    for kk in range(jj):
                        acc += L[ii, kk] * L[jj, kk]
                    L[ii, jj] = (G[t, i, j] - acc) / L[jj, jj]
            if not ok:
                continue
            for ii in range(n):
                acc = 0.0
                for kk in range(ii):
                    acc += L[ii, kk] * y[kk]
                y[ii] = (b[t, free[ii]] - acc) / L[ii, ii]
            for i in range(K):
                x[i] = 0.0
            for ii in range(n - 1, -1, -1):
                acc = 0.0
                for kk in range(ii + 1, n):
                    acc += L[kk, ii] * x[free[kk]]
                value = (y[ii] - acc) / L[ii, ii]
                if not math.isfinite(value) or value < -1e-12:  # infeasible: the rest cannot change that
                    ok = False
                    break
                x[free[ii]] = value
            if not ok:
                continue
            feasible = True
            for i in range(K):
                acc = 0.0
                for j in range(K):
                    acc += G[t, i, j] * x[j]
                gx[i] = acc
                if not (s >> i) & 1 and not gx[i] - b[t, i] >= threshold:
                    feasible = False
            if not feasible:
                continue
            quad, lin = 0.0, 0.0
            for i in range(K):
                quad += x[i] * gx[i]
                lin += b[t, i] * x[i]
            value = 0.5 * quad - lin
            if value < best_value:
                best_value = value
                for i in range(K):
                    best[i] = max(x[i], 0.0)
        for i in range(K):
            out[t, i] = min(best[i], upper[i])


def box_qp(gram: np.ndarray, rhs: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """`solve.box_qp_reference` on float64 arrays gram [T, K, K], rhs [T, K], upper [K]."""
    G = np.ascontiguousarray(gram, dtype=np.float64)
    b = np.ascontiguousarray(rhs, dtype=np.float64)
    out = np.empty(b.shape, np.float64)
    _box_qp(G, b, np.ascontiguousarray(upper, dtype=np.float64), out)
    return out
