"""Compiled kernel of the regression area mean (numba; imported only through `regression_mean._kernels`).

The same estimator as the array code of `regression_mean` (which runs where numba is not importable, or for
little work), in a few passes over the simplices without its (n, d, d) and (n, Q) temporaries: the cells'
counts, centroid means and scatter matrices S_c, each used cell's g_c = S_c^-1 (m_c - ybar_c) (Gaussian
elimination with partial pivoting, as numpy's solve), the weights w_i, and per quantity the weighted mean, the
plain standard deviation and the stratified standard error about the cell means. The sums run in the
simplices' order, not numpy's pairwise order: the same numbers to rounding (tests/test_regression_mean.py).
Single-threaded on purpose: the worker shares the machine with the simulation.
"""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _solve_small(A, b):
    """x with A x = b for a small square A (copied): Gaussian elimination with partial pivoting."""
    d = b.shape[0]
    M = A.copy()
    x = b.copy()
    for k in range(d):
        p = k
        for i in range(k + 1, d):
            if abs(M[i, k]) > abs(M[p, k]):
                p = i
        if p != k:
            for j in range(d):
                t = M[k, j]
                M[k, j] = M[p, j]
                M[p, j] = t
            t = x[k]
            x[k] = x[p]
            x[p] = t
        for i in range(k + 1, d):
            f = M[i, k] / M[k, k]
            for j in range(k, d):
                M[i, j] -= f * M[k, j]
            x[i] -= f * x[k]
    for k in range(d - 1, -1, -1):
        s = x[k]
        for j in range(k + 1, d):
            s -= M[k, j] * x[j]
        x[k] = s / M[k, k]
    return x


@njit(cache=True)
def _det(S):
    d = S.shape[0]
    if d == 3:
        return (S[0, 0] * (S[1, 1] * S[2, 2] - S[1, 2] * S[2, 1])
                - S[0, 1] * (S[1, 0] * S[2, 2] - S[1, 2] * S[2, 0])
                + S[0, 2] * (S[1, 0] * S[2, 1] - S[1, 1] * S[2, 0]))
    if d == 2:
        return S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]
    return np.linalg.det(S)


@njit(cache=True)
def regression_fit(c, y, G, W, M, min_count):
    """The regression area mean of the columns of G (n, Q) for simplices in cells c (n,) centred at y (n, d);
    W (n_cells,) the cells' material, M (n_cells, d) their material centroids (NaN: the plain cell mean).

    Returns (w (n,), mean (Q,), std (Q,), sem (Q,)): `regression_mean`'s weights, the weighted mean (NaN when
    no weight), the plain standard deviation (ddof 1) and the stratified standard error about the cell means
    (a cell of one simplex takes the pooled variance). n >= 1."""
    n, d = y.shape
    Q = G.shape[1]
    C = W.shape[0]
    counts = np.zeros(C)
    ybar = np.zeros((C, d))
    for i in range(n):
        k = c[i]
        counts[k] += 1.0
        for a in range(d):
            ybar[k, a] += y[i, a]
    for k in range(C):
        if counts[k] > 0.0:
            for a in range(d):
                ybar[k, a] /= counts[k]
    S = np.zeros((C, d, d))
    for i in range(n):
        k = c[i]
        for a in range(d):
            da = y[i, a] - ybar[k, a]
            for b in range(d):
                S[k, a, b] += da * (y[i, b] - ybar[k, b])
    g = np.zeros((C, d))
    delta = np.empty(d)
    for k in range(C):
        if counts[k] < min_count:
            continue
        tr = 0.0
        fin = True
        for a in range(d):
            for b in range(d):
                S[k, a, b] /= counts[k]
            tr += S[k, a, a]
            delta[a] = M[k, a] - ybar[k, a]
            if not np.isfinite(delta[a]):
                fin = False
        if not (fin and tr > 0.0):
            continue
        if not abs(_det(S[k])) > 1e-9 * tr ** d:
            continue
        gk = _solve_small(S[k], delta)
        for a in range(d):
            g[k, a] = gk[a]
    sw = 0.0
    for k in range(C):
        if counts[k] > 0.0:
            sw += W[k]
    w = np.zeros(n)
    mean = np.full(Q, np.nan)
    if sw > 0.0:
        total = 0.0
        for i in range(n):
            k = c[i]
            t = 1.0
            for a in range(d):
                t += (y[i, a] - ybar[k, a]) * g[k, a]
            w[i] = W[k] / (sw * counts[k]) * t
            total += w[i]
        if total > 0.0:
            for q in range(Q):
                s = 0.0
                for i in range(n):
                    s += w[i] * G[i, q]
                mean[q] = s
    # the plain standard deviation and the scatter about the cell means
    std = np.full(Q, np.nan)
    sem = np.full(Q, np.nan)
    if n < 2:
        return w, mean, std, sem
    w2 = np.zeros(C)
    for i in range(n):
        w2[c[i]] += w[i] * w[i]
    gbar = np.zeros(C)
    ss = np.zeros(C)
    dof_all = 0.0
    for k in range(C):
        if counts[k] > 1.0:
            dof_all += counts[k] - 1.0
    for q in range(Q):
        m = 0.0
        for i in range(n):
            m += G[i, q]
        m /= n
        v = 0.0
        for i in range(n):
            e = G[i, q] - m
            v += e * e
        std[q] = np.sqrt(v / (n - 1))
        gbar[:] = 0.0
        ss[:] = 0.0
        for i in range(n):
            gbar[c[i]] += G[i, q]
        for k in range(C):
            if counts[k] > 0.0:
                gbar[k] /= counts[k]
        for i in range(n):
            e = G[i, q] - gbar[c[i]]
            ss[c[i]] += e * e
        pooled = std[q] * std[q]
        if dof_all > 0.0:
            pooled = 0.0
            for k in range(C):
                if counts[k] > 1.0:
                    pooled += ss[k]
            pooled /= dof_all
        s = 0.0
        for k in range(C):
            if counts[k] > 1.0:
                s += ss[k] / (counts[k] - 1.0) * w2[k]
            elif counts[k] > 0.0:
                s += pooled * w2[k]
        sem[q] = np.sqrt(s)
    return w, mean, std, sem
