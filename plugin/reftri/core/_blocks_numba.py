"""Compiled kernels of the particle-block standard error (numba; imported only through `stats._block_kernels`).

The same sums as the array code of `stats.ParticleBlocks` (which runs where numba is not importable), in single
passes without the temporaries: per step the smooth field's gradient per simplex, and per region and estimator
the particles' weight vectors w_p, the blocks' sums of w_p . dv_p, and each simplex's value on the smooth field.
Everything after one read of the particles (their bounds, the vertices' rows, the fits' moments) works on the
simplices' vertices and the cells their smooth field reads, so that its cost grows with the simplices.
Single-threaded on purpose: the worker shares the machine with the simulation.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from reftri.core._grid_numba import bounds


@njit(cache=True)
def vertex_rows(simplices, x, v):
    """The particles that are vertices of `simplices` (sorted), the simplices numbered among them (the
    np.unique(simplices, return_inverse=True), by marking: no sort), the vertices' rows of x and v (what follows
    works on these compact rows), and the bounds (lo, hi) of all rows of x (`neighbours.column_bounds`)."""
    n, d = x.shape
    number = np.zeros(n, np.int32)  # 1 + the vertex number, 0: no vertex (one array: fewer cache lines to miss)
    m = 0
    for s in range(simplices.shape[0]):
        for k in range(simplices.shape[1]):
            q = simplices[s, k]
            if number[q] == 0:
                number[q] = 1
                m += 1
    at = np.empty(m, np.int64)
    xa = np.empty((m, d))
    va = np.empty((m, d))
    lo, hi = bounds(x, np.empty(0, np.int64))
    m = 0
    for p in range(n):
        if number[p] != 0:
            at[m] = p
            m += 1
            number[p] = m
    for r in range(m):
        p = at[r]
        for a in range(d):
            xa[r, a] = x[p, a]
            va[r, a] = v[p, a]
    local = np.empty_like(simplices)
    for s in range(simplices.shape[0]):
        for k in range(simplices.shape[1]):
            local[s, k] = number[simplices[s, k]] - 1
    return at, local, xa, va, lo, hi


@njit(cache=True)
def field_gradient(field, simplices, G):
    """(M, d*d): sum_k field[s_k] (outer) G[s, k] per simplex (the smooth field's L)."""
    M, n_v = simplices.shape
    d = field.shape[1]
    out = np.empty((M, d * d))  # (every entry written below)
    if d == 3 and n_v == 4:  # tetrahedra: the nine sums in registers (a loop storing each partial sum was
        # ~6x slower); the same additions in the same order, from 0.0, so the same numbers
        for s in range(M):
            o00 = o01 = o02 = o10 = o11 = o12 = o20 = o21 = o22 = 0.0
            for k in range(4):
                p = simplices[s, k]
                f0 = field[p, 0]
                f1 = field[p, 1]
                f2 = field[p, 2]
                g0 = G[s, k, 0]
                g1 = G[s, k, 1]
                g2 = G[s, k, 2]
                o00 += f0 * g0
                o01 += f0 * g1
                o02 += f0 * g2
                o10 += f1 * g0
                o11 += f1 * g1
                o12 += f1 * g2
                o20 += f2 * g0
                o21 += f2 * g1
                o22 += f2 * g2
            out[s, 0] = o00
            out[s, 1] = o01
            out[s, 2] = o02
            out[s, 3] = o10
            out[s, 4] = o11
            out[s, 5] = o12
            out[s, 6] = o20
            out[s, 7] = o21
            out[s, 8] = o22
        return out
    if d == 2 and n_v == 3:  # triangles: likewise
        for s in range(M):
            o00 = o01 = o10 = o11 = 0.0
            for k in range(3):
                p = simplices[s, k]
                f0 = field[p, 0]
                f1 = field[p, 1]
                g0 = G[s, k, 0]
                g1 = G[s, k, 1]
                o00 += f0 * g0
                o01 += f0 * g1
                o10 += f1 * g0
                o11 += f1 * g1
            out[s, 0] = o00
            out[s, 1] = o01
            out[s, 2] = o10
            out[s, 3] = o11
        return out
    raise ValueError("field_gradient: triangles in 2D or tetrahedra in 3D")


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
    if d == 2:  # the same sums with the component loop unrolled
        for i in range(rows.shape[0]):
            s = rows[i]
            ai = a[i]
            for k in range(n_v):
                p = simplices[s, k]
                touched[p] = True
                w[p, 0] += ai * G[s, k, 0]
                w[p, 1] += ai * G[s, k, 1]
    elif d == 3:
        for i in range(rows.shape[0]):
            s = rows[i]
            ai = a[i]
            for k in range(n_v):
                p = simplices[s, k]
                touched[p] = True
                w[p, 0] += ai * G[s, k, 0]
                w[p, 1] += ai * G[s, k, 1]
                w[p, 2] += ai * G[s, k, 2]
    else:
        for i in range(rows.shape[0]):
            s = rows[i]
            ai = a[i]
            for k in range(n_v):
                p = simplices[s, k]
                touched[p] = True
                for j in range(d):
                    w[p, j] += ai * G[s, k, j]
    nz_j, nz_q, nz_v, n_nz = _nonzeros(vec)
    nz_r = np.empty(n_nz, np.int64)  # row and column of each nonzero of the (d, d) components (no division below)
    nz_c = np.empty(n_nz, np.int64)
    for u in range(n_nz):
        nz_r[u] = nz_j[u] // d
        nz_c[u] = nz_j[u] % d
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
            sums[b, nz_q[u]] += noise[p, nz_r[u]] * w[p, nz_c[u]] * nz_v[u]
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
    determinant is 0 (`stats.shape_gradients`), and (M,) whether all of a simplex's are finite (the
    np.isfinite(G).all(axis=(1, 2)) of `stats.ParticleBlocks`, whose reduction over the small axes was slow)."""
    M, n_v = simplices.shape
    d = x.shape[1]
    out = np.empty((M, n_v, d))
    valid = np.empty(M, np.bool_)
    if d == 3 and n_v == 4:  # tetrahedra in scalars (a loop through memory was slower): the same
        # products, the same rows and b_0 = -((0 + b_1) + b_2) + b_3), so the same numbers
        for s in range(M):
            p0 = simplices[s, 0]
            p1 = simplices[s, 1]
            p2 = simplices[s, 2]
            p3 = simplices[s, 3]
            x0 = x[p0, 0]
            y0 = x[p0, 1]
            z0 = x[p0, 2]
            e00 = x[p1, 0] - x0
            e01 = x[p1, 1] - y0
            e02 = x[p1, 2] - z0
            e10 = x[p2, 0] - x0
            e11 = x[p2, 1] - y0
            e12 = x[p2, 2] - z0
            e20 = x[p3, 0] - x0
            e21 = x[p3, 1] - y0
            e22 = x[p3, 2] - z0
            r00 = e11 * e22 - e12 * e21
            r01 = e12 * e20 - e10 * e22
            r02 = e10 * e21 - e11 * e20
            r10 = e21 * e02 - e22 * e01
            r11 = e22 * e00 - e20 * e02
            r12 = e20 * e01 - e21 * e00
            r20 = e01 * e12 - e02 * e11
            r21 = e02 * e10 - e00 * e12
            r22 = e00 * e11 - e01 * e10
            det = e00 * r00 + e01 * r01 + e02 * r02
            inv = 1.0 / det if det != 0 else np.nan
            b10 = r00 * inv
            b11 = r01 * inv
            b12 = r02 * inv
            b20 = r10 * inv
            b21 = r11 * inv
            b22 = r12 * inv
            b30 = r20 * inv
            b31 = r21 * inv
            b32 = r22 * inv
            out[s, 1, 0] = b10
            out[s, 1, 1] = b11
            out[s, 1, 2] = b12
            out[s, 2, 0] = b20
            out[s, 2, 1] = b21
            out[s, 2, 2] = b22
            out[s, 3, 0] = b30
            out[s, 3, 1] = b31
            out[s, 3, 2] = b32
            t0 = 0.0
            t0 += b10
            t0 += b20
            t0 += b30
            t1 = 0.0
            t1 += b11
            t1 += b21
            t1 += b31
            t2 = 0.0
            t2 += b12
            t2 += b22
            t2 += b32
            out[s, 0, 0] = -t0
            out[s, 0, 1] = -t1
            out[s, 0, 2] = -t2
            valid[s] = (np.isfinite(t0) and np.isfinite(t1) and np.isfinite(t2) and np.isfinite(b10)
                        and np.isfinite(b11) and np.isfinite(b12) and np.isfinite(b20) and np.isfinite(b21)
                        and np.isfinite(b22) and np.isfinite(b30) and np.isfinite(b31) and np.isfinite(b32))
        return out, valid
    if d == 2 and n_v == 3:  # triangles likewise
        for s in range(M):
            p0 = simplices[s, 0]
            p1 = simplices[s, 1]
            p2 = simplices[s, 2]
            x0 = x[p0, 0]
            y0 = x[p0, 1]
            e00 = x[p1, 0] - x0
            e01 = x[p1, 1] - y0
            e10 = x[p2, 0] - x0
            e11 = x[p2, 1] - y0
            det = e00 * e11 - e01 * e10
            inv = 1.0 / det if det != 0 else np.nan
            b10 = e11 * inv
            b11 = -e10 * inv
            b20 = -e01 * inv
            b21 = e00 * inv
            out[s, 1, 0] = b10
            out[s, 1, 1] = b11
            out[s, 2, 0] = b20
            out[s, 2, 1] = b21
            t0 = 0.0
            t0 += b10
            t0 += b20
            t1 = 0.0
            t1 += b11
            t1 += b21
            out[s, 0, 0] = -t0
            out[s, 0, 1] = -t1
            valid[s] = (np.isfinite(t0) and np.isfinite(t1) and np.isfinite(b10) and np.isfinite(b11)
                        and np.isfinite(b20) and np.isfinite(b21))
        return out, valid
    raise ValueError("shape_gradients: triangles in 2D or tetrahedra in 3D")


@njit(cache=True)
def field_values(field_gradient, vec):
    """(M, Q): each simplex's value on the smooth field of every quantity, field_gradient @ vec summed over the
    nonzeros of vec in their order from 0.0 (what `trend_variance` needs; computed once per step for all
    simplices, then read by every region and estimator)."""
    M = field_gradient.shape[0]
    Q = vec.shape[1]
    nz_j, nz_q, nz_v, n_nz = _nonzeros(vec)
    t = np.zeros((M, Q))
    for s in range(M):
        for u in range(n_nz):
            t[s, nz_q[u]] += field_gradient[s, nz_j[u]] * nz_v[u]
    return t


@njit(cache=True)
def trend_variance(rows, a, strata, n_strata, values):
    """(Q,) the stratified variance sum_c (sum_{s in c} a_s)^2 s_c^2 / n_c of the simplices' values on the smooth
    field (values[rows], `field_values`), s_c^2 the within-stratum variance (the pooled one for strata of one
    simplex)."""
    m = rows.shape[0]
    Q = values.shape[1]
    cnt = np.zeros(n_strata)
    W = np.zeros(n_strata)
    mean = np.zeros((n_strata, Q))
    for i in range(m):
        s = rows[i]
        c = strata[i]
        cnt[c] += 1.0
        W[c] += a[i]
        for q in range(Q):
            mean[c, q] += values[s, q]
    for c in range(n_strata):
        if cnt[c] > 0:
            for q in range(Q):
                mean[c, q] /= cnt[c]
    ss = np.zeros((n_strata, Q))
    for i in range(m):
        s = rows[i]
        c = strata[i]
        for q in range(Q):
            u = values[s, q] - mean[c, q]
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
def affine_field(x, v, lo, span, shape, h, centre, cell, reach, xw):
    """`stats.local_affine_field` after its grid is chosen (lo, span, shape (d,), h, centre), evaluated at the
    positions xw (m, d) of some of the particles (x itself: all). Returns (m, d).

    Only what the values there read is computed: their blend reads the fits of the 2^d cells around each,
    and a fit sums the moments of the (2 reach + 1)^d cells around its cell. So one pass over all particles adds
    the global moments (the fits' regularization) and, for the particles in those cells only, the cells' moments;
    then the regularized fits of the cells read (Gaussian elimination without pivoting, as `stats._solve_spd`)
    and the multilinear blend at `at`. Each value is the same sum in the same order as when every cell is fitted:
    the same numbers to the last bit, at a cost of one read of the particles plus work per wanted particle.
    (Small helpers with array arguments, not one function: numba compiled the corner loops several times slower
    inside the big one.)"""
    n, d = x.shape
    s3 = np.ones(3, np.int64)
    for a in range(d):
        s3[a] = shape[a]
    inv_cell = 1.0 / cell
    base, frac, fit = _blend_nodes(xw, lo, h, shape, s3)
    slot, K = _moment_cells(fit, s3, reach, d)
    flat, glob = _moments(x, v, lo, span, shape, h, centre, inv_cell, slot, s3, K)
    coef = _fits(flat, glob, fit, slot, s3, reach, d, (d + 1) / float(n))
    return _blend(xw, centre, span, inv_cell, base, frac, coef, slot, shape)


@njit(cache=True)
def _blend_nodes(xw, lo, h, shape, s3):
    """Per wanted position its lower blend node (the cell centre (k + 1/2) h below it, clipped into the grid) and
    its fractions between the nodes; and which cells' fits the blend reads (the 2^d nodes around each)."""
    m, d = xw.shape
    base = np.zeros((m, 3), np.int64)
    frac = np.zeros((m, 3))
    fit = np.zeros(s3[0] * s3[1] * s3[2], np.bool_)
    for row in range(m):
        for a in range(d):
            w = (xw[row, a] - lo[a]) / h[a]
            if w < -1.0:
                w = -1.0
            elif w > shape[a] + 1.0:
                w = shape[a] + 1.0
            t = w - 0.5
            b0 = np.int64(np.floor(t))
            if b0 < 0:
                b0 = 0
            elif b0 > shape[a] - 1:
                b0 = shape[a] - 1
            base[row, a] = b0
            fr = t - b0
            if fr < 0.0:
                fr = 0.0
            elif fr > 1.0:
                fr = 1.0
            frac[row, a] = fr
    _mark_nodes(base, shape, d, fit)
    return base, frac, fit


@njit(cache=True)
def _mark_nodes(base, shape, d, fit):
    for row in range(base.shape[0]):
        for corner in range(1 << d):
            f = 0
            for a in range(d):
                k = base[row, a] + ((corner >> (d - 1 - a)) & 1)
                if k > shape[a] - 1:
                    k = shape[a] - 1
                f = f * shape[a] + k
            fit[f] = True


@njit(cache=True)
def _moment_cells(fit, s3, reach, d):
    """Number the cells whose moments the fits of the cells in `fit` read (the (2 reach + 1)^d around each):
    slot (C,) their numbers, -1 elsewhere; and how many."""
    r0 = reach
    r2 = reach if d >= 3 else 0
    slot = np.full(fit.size, -1, np.int64)
    K = 0
    for ci in range(s3[0]):
        for cj in range(s3[1]):
            for ck in range(s3[2]):
                if not fit[(ci * s3[1] + cj) * s3[2] + ck]:
                    continue
                for i in range(max(ci - r0, 0), min(ci + r0, s3[0] - 1) + 1):
                    for j in range(max(cj - reach, 0), min(cj + reach, s3[1] - 1) + 1):
                        for k in range(max(ck - r2, 0), min(ck + r2, s3[2] - 1) + 1):
                            g = (i * s3[1] + j) * s3[2] + k
                            if slot[g] < 0:
                                slot[g] = K
                                K += 1
    return slot, K


@njit(cache=True)
def _fits(flat, glob, fit, slot, s3, reach, d, prior):
    """`_fits_of` with the dimension a constant of the compiled code (its small loops unrolled)."""
    if d == 2:
        return _fits_of(flat, glob, fit, slot, s3, reach, 2, prior)
    return _fits_of(flat, glob, fit, slot, s3, reach, 3, prior)


@njit(cache=True, inline="always")
def _fits_of(flat, glob, fit, slot, s3, reach, d, prior):
    """(K, p * d): the regularized affine fit of each cell in `fit` (by its moment cell number): the moments of the
    cells around it plus prior times the global ones, solved by Gaussian elimination without pivoting.
    The cells around are listed first (in the order of their coordinates, the last axis fastest) and their rows
    added one by one to a row of the constant width of the dimension's moments (kept in registers): per entry
    the same sum in the same order as adding them cell by cell."""
    p = d + 1
    r0 = reach
    r2 = reach if d >= 3 else 0
    width = (p * (p + 1)) // 2 + p * d  # = flat.shape[1], a constant of the compiled code
    pos = _layout(d)  # where each entry of [XX | XV] sits in a moments row
    pg = np.empty(width)
    for u in range(width):
        pg[u] = prior * glob[u]
    coef = np.zeros((flat.shape[0], p * d))
    M = np.empty((p, p + d))
    acc = np.empty(width)
    around = np.empty((2 * r0 + 1) * (2 * reach + 1) * (2 * r2 + 1), np.int64)
    for ci in range(s3[0]):
        for cj in range(s3[1]):
            for ck in range(s3[2]):
                c = (ci * s3[1] + cj) * s3[2] + ck
                if not fit[c]:
                    continue
                m = 0
                for i in range(max(ci - r0, 0), min(ci + r0, s3[0] - 1) + 1):
                    for j in range(max(cj - reach, 0), min(cj + reach, s3[1] - 1) + 1):
                        for k in range(max(ck - r2, 0), min(ck + r2, s3[2] - 1) + 1):
                            around[m] = slot[(i * s3[1] + j) * s3[2] + k]
                            m += 1
                for u in range(width):
                    acc[u] = 0.0
                for q in range(m):
                    g = around[q]
                    for u in range(width):
                        acc[u] += flat[g, u]
                for a in range(p):
                    for b in range(p + d):
                        u = pos[a, b]
                        M[a, b] = acc[u] + pg[u]
                _eliminate(M, p, d)
                g = slot[c]
                for a in range(p):
                    for b in range(d):
                        coef[g, a * d + b] = M[a, p + b]
    return coef


@njit(cache=True, inline="always")
def _eliminate(M, p, d):
    """Gauss-Jordan on [A | B] (p, p + d) in place, no pivoting (A symmetric positive definite): B becomes A^-1 B.
    Only the entries still read are updated: those left of the pivot are zeros (a - a * 1 is 0 exactly), so the
    result is that of the full row operations (`stats._solve_spd`) to the last bit."""
    for kq in range(p):
        piv = M[kq, kq]
        for b in range(kq + 1, p + d):
            M[kq, b] /= piv
        for i2 in range(kq + 1, p):
            fct = M[i2, kq]
            for b in range(kq + 1, p + d):
                M[i2, b] -= fct * M[kq, b]
    for kq in range(p - 1, 0, -1):
        for i2 in range(kq):
            fct = M[i2, kq]
            for b in range(p, p + d):
                M[i2, b] -= fct * M[kq, b]


@njit(cache=True)
def _blend(xw, centre, span, inv_cell, base, frac, coef, slot, shape):
    """The multilinear blend of the fits (K, p * d) of the 2^d nodes around each wanted position, evaluated there
    (`_blend_of` with the dimension a constant of the compiled code)."""
    if xw.shape[1] == 2:
        return _blend_of(xw, centre, span, inv_cell, base, frac, coef, slot, shape, 2)
    return _blend_of(xw, centre, span, inv_cell, base, frac, coef, slot, shape, 3)


@njit(cache=True, inline="always")
def _blend_of(xw, centre, span, inv_cell, base, frac, coef, slot, shape, d):
    m = xw.shape[0]
    p = d + 1
    pd = p * d
    out = np.zeros((m, d))
    bl = np.zeros(pd)
    z = np.zeros(p)
    z[0] = 1.0
    for row in range(m):
        for a in range(d):
            z[a + 1] = _scaled(xw[row, a], centre[a], span[a], inv_cell)
        for u in range(pd):
            bl[u] = 0.0
        for corner in range(1 << d):
            wgt = 1.0
            f = 0
            for a in range(d):
                bit = (corner >> (d - 1 - a)) & 1  # np.ndindex order: the last axis fastest
                k = base[row, a] + bit
                if k > shape[a] - 1:
                    k = shape[a] - 1
                f = f * shape[a] + k
                wgt *= frac[row, a] if bit == 1 else 1.0 - frac[row, a]
            g = slot[f]
            for u in range(pd):
                bl[u] += wgt * coef[g, u]
        for b in range(d):
            t = 0.0
            for a in range(p):
                t += z[a] * bl[a * d + b]
            out[row, b] = t
    return out


@njit(cache=True)
def _cell_axis(xa, lo, h, shape):
    """The cell coordinate along one axis, clipped into the grid (far particles join its edge cells; NaN the
    first): clip(floor((xa - lo) / h), 0, shape - 1), with one truncation inside the grid."""
    w = (xa - lo) / h
    if not w >= 0.0:
        return 0
    if w >= shape:
        return shape - 1
    return np.int64(w)


@njit(cache=True)
def _scaled(xa, centre, span, inv_cell):
    """A coordinate of z1 = (1, (x - centre) / cell), clipped to the grid's span."""
    t = xa - centre
    if t < -span:
        t = -span
    elif t > span:
        t = span
    return t * inv_cell


@njit(cache=True)
def _layout(d):
    """(p, p + d): the column of a moments row (count, sum z, sum z_a z_b for a <= b, sum v, sum z_a v_b) holding
    each entry of [sum z1 z1^T | sum z1 v^T], z1 = (1, z) (z1 z1^T is symmetric: one sum serves both triangles)."""
    p = d + 1
    pos = np.zeros((p, p + d), np.int64)
    u = 1
    for a in range(1, p):
        pos[0, a] = pos[a, 0] = u
        u += 1
    for a in range(1, p):
        for b in range(a, p):
            pos[a, b] = pos[b, a] = u
            u += 1
    for b in range(d):
        pos[0, p + b] = u
        u += 1
    for a in range(1, p):
        for b in range(d):
            pos[a, p + b] = u
            u += 1
    return pos


@njit(cache=True)
def _moments(x, v, lo, span, shape, h, centre, inv_cell, slot, s3, K):
    """One pass over the particles: the moments of the cells numbered in `slot` (-1: not wanted) and of all
    particles, as rows of (count, sum z, sum z_a z_b for a <= b, sum v, sum z_a v_b), z = (x - centre) / cell.
    Each sum is added particle by particle in their order (the array code's order); the global sums stay in
    registers (several times faster than in an array). 2D and 3D (the particles' dimensions)."""
    if x.shape[1] == 3:
        return _moments3(x, v, lo, span, shape, h, centre, inv_cell, slot, s3, K)
    return _moments2(x, v, lo, span, shape, h, centre, inv_cell, slot, s3, K)


@njit(cache=True)
def _moments3(x, v, lo, span, shape, h, centre, inv_cell, slot, s3, K):
    n = x.shape[0]
    flat = np.zeros((K, 22))
    g1 = g2 = g3 = g11 = g12 = g13 = g22 = g23 = g33 = 0.0
    gv0 = gv1 = gv2 = g10 = g11v = g12v = g20 = g21 = g22v = g30 = g31 = g32 = 0.0
    for i in range(n):
        x0, x1, x2 = x[i, 0], x[i, 1], x[i, 2]
        v0, v1, v2 = v[i, 0], v[i, 1], v[i, 2]
        z1 = _scaled(x0, centre[0], span[0], inv_cell)
        z2 = _scaled(x1, centre[1], span[1], inv_cell)
        z3 = _scaled(x2, centre[2], span[2], inv_cell)
        z11, z12, z13, z22, z23, z33 = z1 * z1, z1 * z2, z1 * z3, z2 * z2, z2 * z3, z3 * z3
        a10, a11, a12 = z1 * v0, z1 * v1, z1 * v2
        a20, a21, a22 = z2 * v0, z2 * v1, z2 * v2
        a30, a31, a32 = z3 * v0, z3 * v1, z3 * v2
        g1 += z1
        g2 += z2
        g3 += z3
        g11 += z11
        g12 += z12
        g13 += z13
        g22 += z22
        g23 += z23
        g33 += z33
        gv0 += v0
        gv1 += v1
        gv2 += v2
        g10 += a10
        g11v += a11
        g12v += a12
        g20 += a20
        g21 += a21
        g22v += a22
        g30 += a30
        g31 += a31
        g32 += a32
        f = slot[(_cell_axis(x0, lo[0], h[0], shape[0]) * s3[1] + _cell_axis(x1, lo[1], h[1], shape[1])) * s3[2]
                 + _cell_axis(x2, lo[2], h[2], shape[2])]
        if f < 0:
            continue
        r = flat[f]
        r[0] += 1.0
        r[1] += z1
        r[2] += z2
        r[3] += z3
        r[4] += z11
        r[5] += z12
        r[6] += z13
        r[7] += z22
        r[8] += z23
        r[9] += z33
        r[10] += v0
        r[11] += v1
        r[12] += v2
        r[13] += a10
        r[14] += a11
        r[15] += a12
        r[16] += a20
        r[17] += a21
        r[18] += a22
        r[19] += a30
        r[20] += a31
        r[21] += a32
    glob = np.array([float(n), g1, g2, g3, g11, g12, g13, g22, g23, g33, gv0, gv1, gv2,
                     g10, g11v, g12v, g20, g21, g22v, g30, g31, g32])
    return flat, glob


@njit(cache=True)
def _moments2(x, v, lo, span, shape, h, centre, inv_cell, slot, s3, K):
    n = x.shape[0]
    flat = np.zeros((K, 12))
    g1 = g2 = g11 = g12 = g22 = gv0 = gv1 = g10 = g11v = g20 = g21 = 0.0
    for i in range(n):
        x0, x1 = x[i, 0], x[i, 1]
        v0, v1 = v[i, 0], v[i, 1]
        z1 = _scaled(x0, centre[0], span[0], inv_cell)
        z2 = _scaled(x1, centre[1], span[1], inv_cell)
        z11, z12, z22 = z1 * z1, z1 * z2, z2 * z2
        a10, a11, a20, a21 = z1 * v0, z1 * v1, z2 * v0, z2 * v1
        g1 += z1
        g2 += z2
        g11 += z11
        g12 += z12
        g22 += z22
        gv0 += v0
        gv1 += v1
        g10 += a10
        g11v += a11
        g20 += a20
        g21 += a21
        f = slot[_cell_axis(x0, lo[0], h[0], shape[0]) * s3[1] + _cell_axis(x1, lo[1], h[1], shape[1])]
        if f < 0:
            continue
        r = flat[f]
        r[0] += 1.0
        r[1] += z1
        r[2] += z2
        r[3] += z11
        r[4] += z12
        r[5] += z22
        r[6] += v0
        r[7] += v1
        r[8] += a10
        r[9] += a11
        r[10] += a20
        r[11] += a21
    glob = np.array([float(n), g1, g2, g11, g12, g22, gv0, gv1, g10, g11v, g20, g21])
    return flat, glob


@njit(cache=True)
def cell_moments(G, c, counts):
    """Per row j of G (k, n) and cell b: the mean of G[j] over the values in cell b (c: each value's cell among
    the m = counts.size occupied ones) and the sum of squared deviations from it, (k, m) each.

    `stats.summarize_columns`'s np.bincount sums (in the values' order, from zero), the division by the counts
    and (G - mean)^2, in two passes without the (k, n) temporaries: the same numbers."""
    k, n = G.shape
    m = counts.shape[0]
    mean = np.zeros((k, m))
    ss = np.zeros((k, m))
    for j in range(k):
        for i in range(n):
            mean[j, c[i]] += G[j, i]
        for b in range(m):
            mean[j, b] = mean[j, b] / counts[b]
        for i in range(n):
            u = G[j, i] - mean[j, c[i]]
            ss[j, c[i]] += u * u
    return mean, ss
