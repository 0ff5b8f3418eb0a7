"""Compiled kernels of the particle-block standard error (numba; imported only through `stats._block_kernels`).

The same sums as the array code of `stats.ParticleBlocks` (which runs where numba is not importable), in single
passes without the temporaries: per step the smooth field's gradient per simplex, and per region and estimator
the particles' weight vectors w_p, the blocks' sums of w_p . dv_p, and each simplex's value on the smooth field.
Single-threaded on purpose: the worker shares the machine with the simulation.
"""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def field_gradient(field, simplices, G):
    """(M, d*d): sum_k field[s_k] (outer) G[s, k] per simplex (the smooth field's L)."""
    M, n_v = simplices.shape
    d = field.shape[1]
    out = np.zeros((M, d * d))
    for s in range(M):
        for k in range(n_v):
            p = simplices[s, k]
            for i in range(d):
                f = field[p, i]
                for j in range(d):
                    out[s, i * d + j] += f * G[s, k, j]
    return out


@njit(cache=True)
def noise_block_sums(rows, a, simplices, G, noise, label, n_labels, vec):
    """Per block b and quantity q, sum over the block's particles of w_p . (A_q dv_p), with w_p = sum over the
    simplices rows[i] having p as vertex k of a[i] G[s, k]; and the number of blocks holding such a particle.

    Returns (sums (n_labels, Q), n_used_blocks)."""
    N, d = noise.shape
    n_v = simplices.shape[1]
    Q = vec.shape[1]
    w = np.zeros((N, d))
    touched = np.zeros(N, np.bool_)
    for i in range(rows.shape[0]):
        s = rows[i]
        ai = a[i]
        for k in range(n_v):
            p = simplices[s, k]
            touched[p] = True
            for j in range(d):
                w[p, j] += ai * G[s, k, j]
    nz_j, nz_q, nz_v, n_nz = _nonzeros(vec)
    sums = np.zeros((n_labels, Q))
    used = np.zeros(n_labels, np.bool_)
    n_used = 0
    for p in range(N):
        if not touched[p]:
            continue
        b = label[p]
        if not used[b]:
            used[b] = True
            n_used += 1
        for u in range(n_nz):
            j = nz_j[u]
            sums[b, nz_q[u]] += noise[p, j // d] * w[p, j % d] * nz_v[u]
    return sums, n_used


@njit(cache=True)
def _nonzeros(vec):
    """The nonzero entries (row, column, value) of vec (a component matrix has one to three)."""
    dd, Q = vec.shape
    nz_j = np.empty(dd * Q, np.int64)
    nz_q = np.empty(dd * Q, np.int64)
    nz_v = np.empty(dd * Q)
    n = 0
    for j in range(dd):
        for q in range(Q):
            if vec[j, q] != 0.0:
                nz_j[n] = j
                nz_q[n] = q
                nz_v[n] = vec[j, q]
                n += 1
    return nz_j, nz_q, nz_v, n


@njit(cache=True)
def shape_gradients(x, simplices):
    """(M, d+1, d) gradients of the barycentric coordinates (the adjugate over the determinant), NaN where the
    determinant is 0 (`stats.shape_gradients`)."""
    M, n_v = simplices.shape
    d = x.shape[1]
    out = np.empty((M, n_v, d))
    e = np.empty((3, 3))
    for s in range(M):
        p0 = simplices[s, 0]
        for k in range(d):
            for a in range(d):
                e[k, a] = x[simplices[s, k + 1], a] - x[p0, a]
        if d == 3:
            r00 = e[1, 1] * e[2, 2] - e[1, 2] * e[2, 1]
            r01 = e[1, 2] * e[2, 0] - e[1, 0] * e[2, 2]
            r02 = e[1, 0] * e[2, 1] - e[1, 1] * e[2, 0]
            r10 = e[2, 1] * e[0, 2] - e[2, 2] * e[0, 1]
            r11 = e[2, 2] * e[0, 0] - e[2, 0] * e[0, 2]
            r12 = e[2, 0] * e[0, 1] - e[2, 1] * e[0, 0]
            r20 = e[0, 1] * e[1, 2] - e[0, 2] * e[1, 1]
            r21 = e[0, 2] * e[1, 0] - e[0, 0] * e[1, 2]
            r22 = e[0, 0] * e[1, 1] - e[0, 1] * e[1, 0]
            det = e[0, 0] * r00 + e[0, 1] * r01 + e[0, 2] * r02
            inv = 1.0 / det if det != 0 else np.nan
            out[s, 1, 0] = r00 * inv
            out[s, 1, 1] = r01 * inv
            out[s, 1, 2] = r02 * inv
            out[s, 2, 0] = r10 * inv
            out[s, 2, 1] = r11 * inv
            out[s, 2, 2] = r12 * inv
            out[s, 3, 0] = r20 * inv
            out[s, 3, 1] = r21 * inv
            out[s, 3, 2] = r22 * inv
        else:
            det = e[0, 0] * e[1, 1] - e[0, 1] * e[1, 0]
            inv = 1.0 / det if det != 0 else np.nan
            out[s, 1, 0] = e[1, 1] * inv
            out[s, 1, 1] = -e[1, 0] * inv
            out[s, 2, 0] = -e[0, 1] * inv
            out[s, 2, 1] = e[0, 0] * inv
        for a in range(d):
            t = 0.0
            for k in range(1, n_v):
                t += out[s, k, a]
            out[s, 0, a] = -t
    return out


@njit(cache=True)
def trend_variance(rows, a, strata, n_strata, field_gradient, vec):
    """(Q,) the stratified variance sum_c (sum_{s in c} a_s)^2 s_c^2 / n_c of the simplices' values on the smooth
    field (field_gradient[rows] @ vec), s_c^2 the within-stratum variance (the pooled one for strata of one simplex)."""
    m = rows.shape[0]
    dd, Q = vec.shape
    nz_j, nz_q, nz_v, n_nz = _nonzeros(vec)
    cnt = np.zeros(n_strata)
    W = np.zeros(n_strata)
    mean = np.zeros((n_strata, Q))
    t = np.zeros((m, Q))
    for i in range(m):
        s = rows[i]
        c = strata[i]
        cnt[c] += 1.0
        W[c] += a[i]
        for u in range(n_nz):
            t[i, nz_q[u]] += field_gradient[s, nz_j[u]] * nz_v[u]
        for q in range(Q):
            mean[c, q] += t[i, q]
    for c in range(n_strata):
        if cnt[c] > 0:
            for q in range(Q):
                mean[c, q] /= cnt[c]
    ss = np.zeros((n_strata, Q))
    for i in range(m):
        c = strata[i]
        for q in range(Q):
            u = t[i, q] - mean[c, q]
            ss[c, q] += u * u
    dof = 0.0
    pooled = np.zeros(Q)
    for c in range(n_strata):
        if cnt[c] > 1:
            dof += cnt[c] - 1.0
            for q in range(Q):
                pooled[q] += ss[c, q]
    if dof > 0:
        for q in range(Q):
            pooled[q] /= dof
    out = np.zeros(Q)
    for c in range(n_strata):
        if cnt[c] == 0:
            continue
        f = W[c] * W[c] / cnt[c]
        for q in range(Q):
            out[q] += f * (ss[c, q] / (cnt[c] - 1.0) if cnt[c] > 1 else pooled[q])
    return out


@njit(cache=True)
def affine_field(x, v, lo, span, shape, h, centre, cell, reach, at):
    """`stats.local_affine_field` after its grid is chosen (lo, span, shape (d,), h, centre): the cells' moments,
    their (2 reach + 1)^d block sums, the regularized fits (Gaussian elimination without pivoting, as
    `stats._solve_spd`) and the multilinear blend of the fits at the particles `at` (empty: all). Returns
    (len(at) or n, d)."""
    n, d = x.shape
    p = d + 1
    s3 = np.ones(3, np.int64)
    for a in range(d):
        s3[a] = shape[a]
    C = s3[0] * s3[1] * s3[2]
    z1 = np.empty((n, p))
    u = np.empty((n, d))
    XX = np.zeros((C, p, p))
    XV = np.zeros((C, p, d))
    XXg = np.zeros((p, p))
    XVg = np.zeros((p, d))
    inv_cell = 1.0 / cell
    kk = np.zeros(3, np.int64)  # (no allocation inside the loops: numba's allocations cost ~0.1 us each)
    for i in range(n):
        z1[i, 0] = 1.0
        for a in range(d):
            t = x[i, a] - centre[a]
            if t < -span[a]:
                t = -span[a]
            elif t > span[a]:
                t = span[a]
            z1[i, a + 1] = t * inv_cell
            w = (x[i, a] - lo[a]) / h[a]
            if w < -1.0:
                w = -1.0
            elif w > shape[a] + 1.0:
                w = shape[a] + 1.0
            u[i, a] = w
            c = np.int64(np.floor(w))
            if c < 0:
                c = 0
            elif c > shape[a] - 1:
                c = shape[a] - 1
            kk[a] = c
        f = (kk[0] * s3[1] + kk[1]) * s3[2] + kk[2]
        for a in range(p):
            for b in range(p):
                XX[f, a, b] += z1[i, a] * z1[i, b]
            for b in range(d):
                XV[f, a, b] += z1[i, a] * v[i, b]
    for i in range(n):
        for a in range(p):
            for b in range(p):
                XXg[a, b] += z1[i, a] * z1[i, b]
            for b in range(d):
                XVg[a, b] += z1[i, a] * v[i, b]
    prior = (d + 1) / float(n)
    r0 = reach if d >= 1 else 0
    r2 = reach if d >= 3 else 0
    coef = np.zeros((C, p, d))
    M = np.empty((p, p + d))
    for ci in range(s3[0]):
        for cj in range(s3[1]):
            for ck in range(s3[2]):
                M[:, :] = 0.0
                for oi in range(-r0, r0 + 1):
                    i = ci + oi
                    if i < 0 or i >= s3[0]:
                        continue
                    for oj in range(-reach, reach + 1):
                        j = cj + oj
                        if j < 0 or j >= s3[1]:
                            continue
                        for ok in range(-r2, r2 + 1):
                            k = ck + ok
                            if k < 0 or k >= s3[2]:
                                continue
                            g = (i * s3[1] + j) * s3[2] + k
                            for a in range(p):
                                for b in range(p):
                                    M[a, b] += XX[g, a, b]
                                for b in range(d):
                                    M[a, p + b] += XV[g, a, b]
                for a in range(p):
                    for b in range(p):
                        M[a, b] += prior * XXg[a, b]
                    for b in range(d):
                        M[a, p + b] += prior * XVg[a, b]
                for kq in range(p):
                    piv = M[kq, kq]
                    for b in range(p + d):
                        M[kq, b] /= piv
                    for i2 in range(kq + 1, p):
                        fct = M[i2, kq]
                        for b in range(p + d):
                            M[i2, b] -= fct * M[kq, b]
                for kq in range(p - 1, -1, -1):
                    for i2 in range(kq):
                        fct = M[i2, kq]
                        for b in range(p + d):
                            M[i2, b] -= fct * M[kq, b]
                c = (ci * s3[1] + cj) * s3[2] + ck
                for a in range(p):
                    for b in range(d):
                        coef[c, a, b] = M[a, p + b]
    every = at.shape[0] == 0
    m = n if every else at.shape[0]
    out = np.zeros((m, d))
    base = np.zeros(3, np.int64)
    frac = np.zeros(3)
    bl = np.zeros((p, d))
    n_corner = 1 << d
    node = np.zeros(3, np.int64)
    for row in range(m):
        i = row if every else at[row]
        for a in range(d):
            t = u[i, a] - 0.5
            b0 = np.int64(np.floor(t))
            if b0 < 0:
                b0 = 0
            elif b0 > shape[a] - 1:
                b0 = shape[a] - 1
            base[a] = b0
            fr = t - b0
            if fr < 0.0:
                fr = 0.0
            elif fr > 1.0:
                fr = 1.0
            frac[a] = fr
        bl[:, :] = 0.0
        for corner in range(n_corner):
            wgt = 1.0
            for a in range(d):
                bit = (corner >> (d - 1 - a)) & 1  # np.ndindex order: the last axis fastest
                node[a] = min(base[a] + bit, shape[a] - 1)
                wgt *= frac[a] if bit == 1 else 1.0 - frac[a]
            c = (node[0] * s3[1] + node[1]) * s3[2] + node[2]
            for a in range(p):
                for b in range(d):
                    bl[a, b] += wgt * coef[c, a, b]
        for b in range(d):
            t = 0.0
            for a in range(p):
                t += z1[i, a] * bl[a, b]
            out[row, b] = t
    return out
