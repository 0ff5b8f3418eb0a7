"""Compiled grid kernels (numba; imported only when first needed, through `neighbours.numba_kernels`).

For `reftri.core.neighbours` and the sampler, a cell list: the candidate particles sorted by cell with a counting sort (one pass to count, one to place),
on a dense grid over their bounding box, or on a hashed one when that grid would be too large (particles
spread far apart); and a nearest-particle query that scans the 3^d cells around each query point. Cells have
the side of the search radius, so the 3^d block holds every particle within it. For `reftri.core.tiling`,
the occupancy of a fine grid by the particle centres.
Single-threaded on purpose: the worker shares the machine with the simulation.
"""
from __future__ import annotations

import numpy as np
from numba import njit

_M1 = np.uint64(0x9E3779B97F4A7C15)
_M2 = np.uint64(0xC2B2AE3D27D4EB4F)
_M3 = np.uint64(0x165667B19E3779F9)
_MIX = np.uint64(0xBF58476D1CE4E5B9)
_COORD_LIMIT = 2.0 ** 40  # cell coordinates are clipped to +-this (far particles share border cells)


@njit(cache=True)
def _coord(value, lo, inv_g):
    t = (value - lo) * inv_g
    if t > _COORD_LIMIT:
        t = _COORD_LIMIT
    elif t < -_COORD_LIMIT:
        t = -_COORD_LIMIT
    return np.int64(np.floor(t))


@njit(cache=True)
def _hash(i, j, k, bits):
    h = np.uint64(i) * _M1 + np.uint64(j) * _M2 + np.uint64(k) * _M3
    h ^= h >> np.uint64(29)
    h *= _MIX
    return np.int64(h >> np.uint64(64 - bits))


@njit(cache=True)
def _cell_id(i, j, k, dims, bits):
    """Cell number of integer cell (i, j, k): row-major on the dense grid (-1 outside it), or the hash bucket."""
    if bits > 0:
        return _hash(i, j, k, bits)
    if i < 0 or j < 0 or k < 0 or i >= dims[0] or j >= dims[1] or k >= dims[2]:
        return np.int64(-1)
    return (i * dims[1] + j) * dims[2] + k


@njit(cache=True)
def build(x, cand, lo, inv_g, dims, bits):
    """Counting sort of the particles x[cand] by cell. Returns (starts (T+1,), order (n,), xs (n, d)).

    The particles of cell c are order[starts[c]:starts[c+1]] (indices into `cand`), at xs[starts[c]:...].
    dims (3,): the dense grid's cells per axis (1 for an absent third axis); bits > 0: hashed, 2^bits buckets.
    """
    n = cand.shape[0]
    d = x.shape[1]
    n_cells = (np.int64(1) << bits) if bits > 0 else dims[0] * dims[1] * dims[2]
    cell = np.empty(n, np.int64)
    starts = np.zeros(n_cells + 1, np.int64)
    for p in range(n):
        q = cand[p]
        i = _coord(x[q, 0], lo[0], inv_g)
        j = _coord(x[q, 1], lo[1], inv_g)
        k = _coord(x[q, 2], lo[2], inv_g) if d == 3 else np.int64(0)
        if bits == 0:  # rounding at the far edge of the box
            i = min(max(i, 0), dims[0] - 1)
            j = min(max(j, 0), dims[1] - 1)
            k = min(max(k, 0), dims[2] - 1)
        c = _cell_id(i, j, k, dims, bits)
        cell[p] = c
        starts[c + 1] += 1
    for c in range(n_cells):
        starts[c + 1] += starts[c]
    fill = starts[:-1].copy()
    order = np.empty(n, np.int64)
    xs = np.empty((n, d))
    for p in range(n):
        c = cell[p]
        s = fill[c]
        fill[c] = s + 1
        order[s] = p
        q = cand[p]
        for a in range(d):
            xs[s, a] = x[q, a]
    return starts, order, xs


@njit(cache=True)
def _scan(v, q, c, starts, order, xs, bits, r2, kb, bd, bi, nb):
    """Offer the particles of cell c to the sorted list (bd, bi) of the kb nearest within sqrt(r2)."""
    d = q.shape[1]
    for s in range(starts[c], starts[c + 1]):
        dd = 0.0
        for a in range(d):
            t = xs[s, a] - q[v, a]
            dd += t * t
        if dd > r2:
            continue
        idx = order[s]
        if nb == kb and (dd > bd[nb - 1] or (dd == bd[nb - 1] and idx > bi[nb - 1])):
            continue
        if bits > 0:  # a bucket seen twice (two cells of the stencil hashed alike)
            seen = False
            for u in range(nb):
                if bi[u] == idx:
                    seen = True
            if seen:
                continue
        u = nb if nb < kb else kb - 1
        while u > 0 and (bd[u - 1] > dd or (bd[u - 1] == dd and bi[u - 1] > idx)):
            bd[u] = bd[u - 1]
            bi[u] = bi[u - 1]
            u -= 1
        bd[u] = dd
        bi[u] = idx
        if nb < kb:
            nb += 1
    return nb


@njit(cache=True)
def nearest(q, starts, order, xs, lo, inv_g, dims, bits, r2, k_near, score_radius, inv_edge, prefer):
    """For each query point, the candidate within sqrt(r2) chosen as `sample_simplices` snaps a vertex.

    k_near = 1: the nearest (ties: the lowest index). k_near > 1: among the k_near nearest within the radius,
    the one minimizing distance/edge - prefer * score_radius[i] (prefer_large). Returns (index into the
    candidates or -1, distance or inf). The query's own cell is scanned first; a neighbouring cell is skipped
    when its nearest point is farther than the k-th best found so far.
    """
    m, d = q.shape
    res = np.full(m, -1, np.int64)
    dist = np.full(m, np.inf)
    kb = max(k_near, 1)
    bd = np.empty(kb)
    bi = np.empty(kb, np.int64)
    kr = 1 if d == 3 else 0
    g = 1.0 / inv_g
    gap_lo = np.empty(3)
    gap_hi = np.empty(3)
    for v in range(m):
        t0 = (q[v, 0] - lo[0]) * inv_g
        t1 = (q[v, 1] - lo[1]) * inv_g
        t2 = (q[v, 2] - lo[2]) * inv_g if d == 3 else 0.0
        ci = _coord(q[v, 0], lo[0], inv_g)
        cj = _coord(q[v, 1], lo[1], inv_g)
        ck = _coord(q[v, 2], lo[2], inv_g) if d == 3 else np.int64(0)
        # distance from the point to the lower and upper face of its cell, per axis
        gap_lo[0] = (t0 - ci) * g
        gap_hi[0] = (ci + 1 - t0) * g
        gap_lo[1] = (t1 - cj) * g
        gap_hi[1] = (cj + 1 - t1) * g
        gap_lo[2] = (t2 - ck) * g
        gap_hi[2] = (ck + 1 - t2) * g
        nb = 0
        c = _cell_id(ci, cj, ck, dims, bits)
        if c >= 0:
            nb = _scan(v, q, c, starts, order, xs, bits, r2, kb, bd, bi, nb)
        for di in range(-1, 2):
            gi = 0.0 if di == 0 else (gap_lo[0] if di < 0 else gap_hi[0])
            gi *= gi
            for dj in range(-1, 2):
                gj = 0.0 if dj == 0 else (gap_lo[1] if dj < 0 else gap_hi[1])
                gij = gi + gj * gj
                for dk in range(-kr, kr + 1):
                    if di == 0 and dj == 0 and dk == 0:
                        continue
                    gk = 0.0 if dk == 0 else (gap_lo[2] if dk < 0 else gap_hi[2])
                    g2 = gij + gk * gk
                    limit = bd[kb - 1] if nb == kb else r2
                    if g2 > limit:
                        continue
                    c = _cell_id(ci + di, cj + dj, ck + dk, dims, bits)
                    if c >= 0:
                        nb = _scan(v, q, c, starts, order, xs, bits, r2, kb, bd, bi, nb)
        if nb == 0:
            continue
        pick = 0
        if k_near > 1:
            best = np.inf
            for u in range(nb):
                sc = np.sqrt(bd[u]) * inv_edge - prefer * score_radius[bi[u]]
                if sc < best:
                    best = sc
                    pick = u
        res[v] = bi[pick]
        dist[v] = np.sqrt(bd[pick])
    return res, dist


@njit(cache=True)
def mark_cells(x, cand, lo, inv_c, dims, occ):
    """occ[cell] = True for the coarse cell (side 1/inv_c, dense grid `dims`) of every particle x[cand]."""
    d = x.shape[1]
    for p in range(cand.shape[0]):
        q = cand[p]
        i = min(max(_coord(x[q, 0], lo[0], inv_c), 0), dims[0] - 1)
        j = min(max(_coord(x[q, 1], lo[1], inv_c), 0), dims[1] - 1)
        k = min(max(_coord(x[q, 2], lo[2], inv_c), 0), dims[2] - 1) if d == 3 else np.int64(0)
        occ[(i * dims[1] + j) * dims[2] + k] = True


@njit(cache=True)
def occupancy(x, lo, inv_f, offset, dims, grid):
    """grid[cell] = 1 for the fine cell (sides 1/inv_f, shifted by `offset` cells, dense `dims`) of every x."""
    n, d = x.shape
    for p in range(n):
        i = np.int64(np.floor((x[p, 0] - lo[0]) * inv_f[0])) + offset[0]
        j = np.int64(np.floor((x[p, 1] - lo[1]) * inv_f[1])) + offset[1]
        k = (np.int64(np.floor((x[p, 2] - lo[2]) * inv_f[2])) + offset[2]) if d == 3 else np.int64(0)
        if 0 <= i < dims[0] and 0 <= j < dims[1] and 0 <= k < dims[2]:
            grid[(i * dims[1] + j) * dims[2] + k] = 1
