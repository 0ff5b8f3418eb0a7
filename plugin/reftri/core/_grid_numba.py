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


def _stencil(d: int) -> np.ndarray:
    """The 3^d neighbour offsets (3 columns), nearest first: the own cell, faces, edges, corners (the best
    distance found shrinks early, so that more of the farther cells are skipped)."""
    o = np.stack(np.meshgrid(*[np.arange(-1, 2)] * d, indexing="ij"), -1).reshape(-1, d)
    o = o[np.argsort((o != 0).sum(axis=1), kind="stable")]
    return np.concatenate([o, np.zeros((o.shape[0], 3 - d), dtype=o.dtype)], axis=1).astype(np.int64)


_STENCIL2 = _stencil(2)
_STENCIL3 = _stencil(3)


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
def quaternion_rotation(w, qx, qy, qz, R):
    """The rotation matrix of the unit quaternion (w, qx, qy, qz) into R[:3, :3] (the sampler's and the field
    fans' random orientations)."""
    R[0, 0] = 1 - 2 * (qy * qy + qz * qz)
    R[0, 1] = 2 * (qx * qy - qz * w)
    R[0, 2] = 2 * (qx * qz + qy * w)
    R[1, 0] = 2 * (qx * qy + qz * w)
    R[1, 1] = 1 - 2 * (qx * qx + qz * qz)
    R[1, 2] = 2 * (qy * qz - qx * w)
    R[2, 0] = 2 * (qx * qz - qy * w)
    R[2, 1] = 2 * (qy * qz + qx * w)
    R[2, 2] = 1 - 2 * (qx * qx + qy * qy)


@njit(cache=True, inline="always")
def _widen(t, lo, hi):
    """(lo, hi) widened to hold t; NaN never counts (`bounds`, `screen`: the extremes stay in registers)."""
    if t < lo:
        lo = t
    if t > hi:
        hi = t
    return lo, hi


@njit(cache=True)
def bounds(x, cand):
    """(lo, hi) per axis of the rows x[cand] (all rows if cand is empty; NaN never counts) in one pass, the
    2D and 3D extremes kept in registers (numpy's x.min(axis=0) reads (N, 3) columns strided; a loop over
    the axes that updates lo[a], hi[a] in memory is 4-5 times slower at 10^6 rows)."""
    d = x.shape[1]
    lo = np.full(d, np.inf)
    hi = np.full(d, -np.inf)
    every = cand.shape[0] == 0
    n = x.shape[0] if every else cand.shape[0]
    if d == 2:
        l0, l1, h0, h1 = np.inf, np.inf, -np.inf, -np.inf
        for p in range(n):
            q = p if every else cand[p]
            a, b = x[q, 0], x[q, 1]
            l0, h0 = _widen(a, l0, h0)
            l1, h1 = _widen(b, l1, h1)
        lo[0], lo[1], hi[0], hi[1] = l0, l1, h0, h1
    elif d == 3:
        l0, l1, l2, h0, h1, h2 = np.inf, np.inf, np.inf, -np.inf, -np.inf, -np.inf
        for p in range(n):
            q = p if every else cand[p]
            a, b, c = x[q, 0], x[q, 1], x[q, 2]
            l0, h0 = _widen(a, l0, h0)
            l1, h1 = _widen(b, l1, h1)
            l2, h2 = _widen(c, l2, h2)
        lo[0], lo[1], lo[2], hi[0], hi[1], hi[2] = l0, l1, l2, h0, h1, h2
    else:
        for p in range(n):
            q = p if every else cand[p]
            for a in range(d):
                t = x[q, a]
                if t < lo[a]:
                    lo[a] = t
                if t > hi[a]:
                    hi[a] = t
    return lo, hi


@njit(cache=True)
def screen(x, radii):
    """One pass over the particles for `sample_simplices`' input checks and box: (lo, hi, positions all finite,
    radii all finite and positive). lo, hi as `bounds` gives them over all rows (NaN never counts)."""
    n, d = x.shape
    lo = np.full(d, np.inf)
    hi = np.full(d, -np.inf)
    fin = True
    rok = True
    if d == 2:
        l0, l1, h0, h1 = np.inf, np.inf, -np.inf, -np.inf
        for p in range(n):
            a, b = x[p, 0], x[p, 1]
            l0, h0 = _widen(a, l0, h0)
            l1, h1 = _widen(b, l1, h1)
            if not (a - a == 0.0 and b - b == 0.0):  # NaN or infinite
                fin = False
            r = radii[p]
            if not (r > 0.0 and r - r == 0.0):
                rok = False
        lo[0], lo[1], hi[0], hi[1] = l0, l1, h0, h1
    else:
        l0, l1, l2, h0, h1, h2 = np.inf, np.inf, np.inf, -np.inf, -np.inf, -np.inf
        for p in range(n):
            a, b, c = x[p, 0], x[p, 1], x[p, 2]
            l0, h0 = _widen(a, l0, h0)
            l1, h1 = _widen(b, l1, h1)
            l2, h2 = _widen(c, l2, h2)
            if not (a - a == 0.0 and b - b == 0.0 and c - c == 0.0):
                fin = False
            r = radii[p]
            if not (r > 0.0 and r - r == 0.0):
                rok = False
        lo[0], lo[1], lo[2], hi[0], hi[1], hi[2] = l0, l1, l2, h0, h1, h2
    return lo, hi, fin, rok


@njit(cache=True)
def build(x, cand, lo, inv_g, dims, bits, inv_c, cdims, occ):
    """Counting sort of the particles x[cand] by cell. Returns (starts (T+1,), pid (n,)).

    The particles of cell c are x[pid[starts[c]:starts[c+1]]]. dims (3,): the dense grid's cells per axis (1 for
    an absent third axis); bits > 0: hashed, 2^bits buckets. With cdims[0] > 0, also marks in `occ` the cells of
    a coarser dense grid (side 1/inv_c, same corner lo) that hold a particle: the sampler's support. Two
    passes that compute each particle's cell again rather than store it.
    """
    n = cand.shape[0]
    d = x.shape[1]
    n_cells = (np.int64(1) << bits) if bits > 0 else dims[0] * dims[1] * dims[2]
    starts = np.zeros(n_cells + 1, np.int64)
    coarse = cdims[0] > 0
    for p in range(n):
        q = cand[p]
        i = _coord(x[q, 0], lo[0], inv_g)
        j = _coord(x[q, 1], lo[1], inv_g)
        k = _coord(x[q, 2], lo[2], inv_g) if d == 3 else np.int64(0)
        if bits == 0:  # rounding at the far edge of the box
            i = min(max(i, 0), dims[0] - 1)
            j = min(max(j, 0), dims[1] - 1)
            k = min(max(k, 0), dims[2] - 1)
        starts[_cell_id(i, j, k, dims, bits) + 1] += 1
        if coarse:
            ci = min(max(_coord(x[q, 0], lo[0], inv_c), 0), cdims[0] - 1)
            cj = min(max(_coord(x[q, 1], lo[1], inv_c), 0), cdims[1] - 1)
            ck = min(max(_coord(x[q, 2], lo[2], inv_c), 0), cdims[2] - 1) if d == 3 else np.int64(0)
            occ[(ci * cdims[1] + cj) * cdims[2] + ck] = True
    for c in range(n_cells):
        starts[c + 1] += starts[c]
    fill = starts[:-1].copy()
    pid = np.empty(n, np.int64)
    for p in range(n):
        q = cand[p]
        i = _coord(x[q, 0], lo[0], inv_g)
        j = _coord(x[q, 1], lo[1], inv_g)
        k = _coord(x[q, 2], lo[2], inv_g) if d == 3 else np.int64(0)
        if bits == 0:
            i = min(max(i, 0), dims[0] - 1)
            j = min(max(j, 0), dims[1] - 1)
            k = min(max(k, 0), dims[2] - 1)
        c = _cell_id(i, j, k, dims, bits)
        pid[fill[c]] = q
        fill[c] += 1
    return starts, pid


@njit(cache=True)
def count_cells(x, cand, every, lo, inv_g, dims, inv_c, cdims, occ):
    """The first pass of `build` on a dense grid, alone: (starts (T+1,), cell (n,) int32, each candidate's cell,
    fill (T,), a copy of starts[:-1] for `place`). every: the candidates are every row of x (0, 1, ..., N-1; cand
    is not read).

    The particles are then placed by `place`, all of them or only those of the cells asked for (`request`): the
    same cell list as `build`'s wherever it is read. Marks the coarse grid's occupied cells in `occ` as `build`
    does (cdims[0] > 0). The grids' corners and sizes are read into locals once (numba cannot know that the
    stores to starts and occ leave them alone; 2D at 10^6 particles: 6.3 -> 4.5 ms).
    """
    n = x.shape[0] if every else cand.shape[0]
    d = x.shape[1]
    n_cells = dims[0] * dims[1] * dims[2]
    starts = np.zeros(n_cells + 1, np.int64)
    cell = np.empty(n, np.int32)
    coarse = cdims[0] > 0
    n0, n1, n2 = dims[0] - 1, dims[1] - 1, dims[2] - 1
    l0 = lo[0]
    l1 = lo[1]
    l2 = lo[2]
    d1 = dims[1]
    d2 = dims[2]
    c0, c1, c2 = cdims[0] - 1, cdims[1] - 1, cdims[2] - 1
    e1 = cdims[1]
    e2 = cdims[2]
    if d == 2:
        for p in range(n):
            q = p if every else cand[p]
            u = x[q, 0]
            v = x[q, 1]
            i = min(max(_coord(u, l0, inv_g), 0), n0)
            j = min(max(_coord(v, l1, inv_g), 0), n1)
            c = i * d1 + j
            cell[p] = c
            starts[c + 1] += 1
            if coarse:
                ci = min(max(_coord(u, l0, inv_c), 0), c0)
                cj = min(max(_coord(v, l1, inv_c), 0), c1)
                occ[ci * e1 + cj] = True
    else:
        for p in range(n):
            q = p if every else cand[p]
            u = x[q, 0]
            v = x[q, 1]
            w = x[q, 2]
            i = min(max(_coord(u, l0, inv_g), 0), n0)
            j = min(max(_coord(v, l1, inv_g), 0), n1)
            k = min(max(_coord(w, l2, inv_g), 0), n2)
            c = (i * d1 + j) * d2 + k
            cell[p] = c
            starts[c + 1] += 1
            if coarse:
                ci = min(max(_coord(u, l0, inv_c), 0), c0)
                cj = min(max(_coord(v, l1, inv_c), 0), c1)
                ck = min(max(_coord(w, l2, inv_c), 0), c2)
                occ[(ci * e1 + cj) * e2 + ck] = True
    fill = np.empty(n_cells, np.int64)
    acc = np.int64(0)
    for c in range(n_cells):
        fill[c] = acc
        acc += starts[c + 1]
        starts[c + 1] = acc
    return starts, cell, fill


@njit(cache=True)
def place(x, cand, every, cell, fill, state, gen, pid, xs):
    """The second pass of the counting sort (`count_cells`): each candidate of a cell with state `gen` (of every
    cell if gen is 0) goes to the cell's next slot (`fill`, from starts[:-1]): its index to `pid`, its coordinates
    to `xs` (the cell-ordered copy `_snap_dense` reads), in candidate order as `build` places them. every: the
    candidates are every row of x."""
    n = cell.shape[0]
    d = x.shape[1]
    for p in range(n):
        c = cell[p]
        if gen == 0 or state[c] == gen:
            f = fill[c]
            q = p if every else cand[p]
            pid[f] = q
            xs[f, 0] = x[q, 0]
            xs[f, 1] = x[q, 1]
            if d == 3:
                xs[f, 2] = x[q, 2]
            fill[c] = f + 1


@njit(cache=True)
def request(ideal, ok, d3, lo, inv_g, dims, state, gen):
    """Mark (state 0 -> gen) the cells a dense snap (`_snap_dense`) of each ideal vertex of the proposals `ok`
    reads: the 3^d block around its cell, clipped to the grid. Returns how many cells were marked."""
    B, n_v, _ = ideal.shape
    n0, n1, n2 = dims[0], dims[1], dims[2]
    m = 0
    for b in range(B):
        if not ok[b]:
            continue
        for v in range(n_v):
            ci = _axis_cell(ideal[b, v, 0], lo[0], inv_g, 1.0)[0]
            cj = _axis_cell(ideal[b, v, 1], lo[1], inv_g, 1.0)[0]
            ck = _axis_cell(ideal[b, v, 2], lo[2], inv_g, 1.0)[0] if d3 else np.int64(0)
            for i in range(max(ci - 1, 0), min(ci + 1, n0 - 1) + 1):
                for j in range(max(cj - 1, 0), min(cj + 1, n1 - 1) + 1):
                    for k in range(max(ck - 1, 0), min(ck + 1, n2 - 1) + 1):
                        c = (i * n1 + j) * n2 + k
                        if state[c] == 0:
                            state[c] = gen
                            m += 1
    return m


@njit(cache=True)
def _snap(p, starts, pid, x, lo, inv_g, dims, bits, r2, k_near, score_radius, inv_edge, prefer, bd, bi, gap):
    """Index (into x) of the particle point p snaps to, or -1; its squared distance in bd[0].

    k_near = 1: the nearest within sqrt(r2) (ties: the lowest index); k_near > 1: of the k_near nearest
    within it, the one minimizing distance/edge - prefer * score_radius. The point's own cell is scanned
    first; a neighbouring cell is skipped when its nearest point is farther than the k-th best so far.
    (One function, nothing called per cell: numba passes arrays to a call with reference counting.)
    """
    d = x.shape[1]
    kb = max(k_near, 1)
    g = 1.0 / inv_g
    t0 = (p[0] - lo[0]) * inv_g
    t1 = (p[1] - lo[1]) * inv_g
    t2 = (p[2] - lo[2]) * inv_g if d == 3 else 0.5
    lim = _COORD_LIMIT
    t0 = min(max(t0, -lim), lim)
    t1 = min(max(t1, -lim), lim)
    t2 = min(max(t2, -lim), lim)
    ci = np.int64(np.floor(t0))
    cj = np.int64(np.floor(t1))
    ck = np.int64(np.floor(t2))
    gap[0] = (t0 - ci) * g
    gap[1] = (ci + 1 - t0) * g
    gap[2] = (t1 - cj) * g
    gap[3] = (cj + 1 - t1) * g
    gap[4] = (t2 - ck) * g
    gap[5] = (ck + 1 - t2) * g
    nb = 0
    stencil = _STENCIL3 if d == 3 else _STENCIL2
    for o in range(stencil.shape[0]):
        di = stencil[o, 0]
        dj = stencil[o, 1]
        dk = stencil[o, 2]
        if o > 0:
            gi = 0.0 if di == 0 else (gap[0] if di < 0 else gap[1])
            gj = 0.0 if dj == 0 else (gap[2] if dj < 0 else gap[3])
            gk = 0.0 if dk == 0 else (gap[4] if dk < 0 else gap[5])
            limit = bd[kb - 1] if nb == kb else r2
            if gi * gi + gj * gj + gk * gk > limit:
                continue
        i = ci + di
        j = cj + dj
        k = ck + dk
        if bits > 0:
            h = np.uint64(i) * _M1 + np.uint64(j) * _M2 + np.uint64(k) * _M3
            h ^= h >> np.uint64(29)
            h *= _MIX
            c = np.int64(h >> np.uint64(64 - bits))
        else:
            if i < 0 or j < 0 or k < 0 or i >= dims[0] or j >= dims[1] or k >= dims[2]:
                continue
            c = (i * dims[1] + j) * dims[2] + k
        for s in range(starts[c], starts[c + 1]):
            idx = pid[s]
            dd = 0.0
            for a in range(d):
                t = x[idx, a] - p[a]
                dd += t * t
            if dd > r2:
                continue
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
    if nb == 0:
        return -1
    pick = 0
    if k_near > 1:
        best = np.inf
        for u in range(nb):
            sc = np.sqrt(bd[u]) * inv_edge - prefer * score_radius[bi[u]]
            if sc < best:
                best = sc
                pick = u
    if pick > 0:
        bd[0] = bd[pick]
    return bi[pick]


@njit(cache=True, inline="always")
def _axis_cell(v, lo, inv_g, g):
    """(cell, gap below, gap above) of coordinate v on a grid of side g (1/inv_g) from lo, as `_snap` has them."""
    t = (v - lo) * inv_g
    t = min(max(t, -_COORD_LIMIT), _COORD_LIMIT)
    c = np.int64(np.floor(t))
    return c, (t - c) * g, (c + 1 - t) * g


@njit(cache=True, inline="always")
def _scan_nearest(s0, s1, xs, pid, px, py, pz, d3, best, bi):
    """The nearest of the sorted particles s0..s1-1 (coordinates xs[s], indices pid[s]) against (best, bi):
    squared distance at most best, ties to the lowest index."""
    for s in range(s0, s1):
        t = xs[s, 0] - px
        dd = t * t
        t = xs[s, 1] - py
        dd += t * t
        if d3:
            t = xs[s, 2] - pz
            dd += t * t
        if dd <= best:
            if dd < best or bi < 0 or pid[s] < bi:
                best = dd
                bi = pid[s]
    return best, bi


#: a run of cells is skipped when its gap exceeds the best squared distance by more than this factor: the gap is
#: computed from the point's cell coordinate with rounding, and a particle at exactly the best distance (a tie,
#: decided by the lower index) must not be skipped because its cell's gap came out an ulp too long
_PRUNE = 1.0 + 1e-12


@njit(cache=True, inline="always")
def _scan_run(base, c, c0, c1, a, gl, gh, starts, xs, pid, px, py, pz, d3, best, bi):
    """`_scan_nearest` over the run of cells base + c0 .. base + c1 along the last axis (the point's cell there: c),
    whose gap across the other axes is `a` (squared): the point's own cell first, then the one below (gap a + gl)
    and the one above (a + gh) unless farther than the best so far (`_PRUNE`). The cells are next to each other
    in the cell list: the same particles as one scan of the run, in another order (the nearest, ties to the
    lowest index, does not depend on the order)."""
    if c0 <= c <= c1:
        best, bi = _scan_nearest(starts[base + c], starts[base + c + 1], xs, pid, px, py, pz, d3, best, bi)
    if c0 < c and a + gl <= best * _PRUNE:
        best, bi = _scan_nearest(starts[base + c - 1], starts[base + c], xs, pid, px, py, pz, d3, best, bi)
    if c1 > c and a + gh <= best * _PRUNE:
        best, bi = _scan_nearest(starts[base + c + 1], starts[base + c + 2], xs, pid, px, py, pz, d3, best, bi)
    return best, bi


@njit(cache=True)
def _snap_dense(px, py, pz, d3, starts, xs, pid, lo, inv_g, g, dims, r2):
    """`_snap` for k_near = 1 on a dense grid (bits = 0): the same answer (the nearest particle within sqrt(r2),
    ties to the lowest index; -1 if none), and its squared distance, 2-3x faster. The 3^d block is read as 3^(d-1)
    runs of 3 cells along the last axis, which lie next to each other in the cell list (so, as in memory, the
    particles' coordinates `xs` sorted by cell; in 2D, 3 runs along y): the point's own run first, then the
    others unless their gap (squared distance from the point to the run's cells) exceeds the best so far
    (`_PRUNE`: exact ties, e.g. on a lattice, go to the lowest index, where `_snap` could skip one by rounding);
    in 2D, in each run the point's own cell first, then the two beside it unless farther (`_scan_run`); in 3D,
    those across a face first, each as a range of the cell list that is empty where skipped (`_run_beside`; in
    2D the same made the captured 2D frames' sampling 5 % slower). (Tried in 3D and dropped, the same answers
    but slower on the captured 3D frames: the cells of a run pruned along z as well, branchless or not; the
    particles of a cell sorted along the run's axis and read outwards from the point with an early stop; pruning
    the runs in nested loops, which mispredicts; a whole proposal fused into one loop with its ideal vertices.)"""
    ci, gl0, gh0 = _axis_cell(px, lo[0], inv_g, g)
    cj, gl1, gh1 = _axis_cell(py, lo[1], inv_g, g)
    n0 = dims[0]
    n1 = dims[1]
    n2 = dims[2]
    best = r2
    bi = np.int64(-1)
    if not d3:  # runs of 3 cells along y, one for each x
        j0 = max(cj - 1, 0)
        j1 = min(cj + 1, n1 - 1)
        if j0 > j1:
            return bi, best
        gl0 *= gl0
        gh0 *= gh0
        gl1 *= gl1
        gh1 *= gh1
        if 0 <= ci < n0:
            best, bi = _scan_run(ci * n1, cj, j0, j1, 0.0, gl1, gh1, starts, xs, pid, px, py, pz, d3, best, bi)
        for i in range(max(ci - 1, 0), min(ci + 1, n0 - 1) + 1):
            if i == ci:
                continue
            a = gl0 if i < ci else gh0
            if a > best * _PRUNE:
                continue
            best, bi = _scan_run(i * n1, cj, j0, j1, a, gl1, gh1, starts, xs, pid, px, py, pz, d3, best, bi)
        return bi, best
    ck = _axis_cell(pz, lo[2], inv_g, g)[0]  # (in 3D, pruning cells within a run costs more than it saves)
    k0 = max(ck - 1, 0)
    k1 = min(ck + 1, n2 - 1)
    if k0 > k1:
        return bi, best
    gl0 *= gl0
    gh0 *= gh0
    gl1 *= gl1
    gh1 *= gh1
    if 0 <= ci < n0 and 0 <= cj < n1:  # the point's own run, whole
        base = (ci * n1 + cj) * n2
        best, bi = _scan_nearest(starts[base + k0], starts[base + k1 + 1], xs, pid, px, py, pz, d3, best, bi)
    # the 8 runs around it, those across a face first (nearer): each one a range of the cell list, empty where
    # outside the grid or farther than the best so far (selects, not branches: which runs are read depends on
    # the point, and a mispredicted branch cost more than the range; 10-15 % faster than nested loops)
    best, bi = _run_beside(ci - 1, cj, gl0, n0, n1, n2, k0, k1, starts, xs, pid, px, py, pz, d3, best, bi)
    best, bi = _run_beside(ci + 1, cj, gh0, n0, n1, n2, k0, k1, starts, xs, pid, px, py, pz, d3, best, bi)
    best, bi = _run_beside(ci, cj - 1, gl1, n0, n1, n2, k0, k1, starts, xs, pid, px, py, pz, d3, best, bi)
    best, bi = _run_beside(ci, cj + 1, gh1, n0, n1, n2, k0, k1, starts, xs, pid, px, py, pz, d3, best, bi)
    best, bi = _run_beside(ci - 1, cj - 1, gl0 + gl1, n0, n1, n2, k0, k1, starts, xs, pid, px, py, pz, d3, best, bi)
    best, bi = _run_beside(ci - 1, cj + 1, gl0 + gh1, n0, n1, n2, k0, k1, starts, xs, pid, px, py, pz, d3, best, bi)
    best, bi = _run_beside(ci + 1, cj - 1, gh0 + gl1, n0, n1, n2, k0, k1, starts, xs, pid, px, py, pz, d3, best, bi)
    best, bi = _run_beside(ci + 1, cj + 1, gh0 + gh1, n0, n1, n2, k0, k1, starts, xs, pid, px, py, pz, d3, best, bi)
    return bi, best


@njit(cache=True, inline="always")
def _run_beside(i, j, a, n0, n1, n2, k0, k1, starts, xs, pid, px, py, pz, d3, best, bi):
    """`_snap_dense`'s 3D run of cells k0..k1 along z at (i, j), gap a (squared) from the point: scanned unless
    outside the grid or farther than the best so far (`_PRUNE`), then an empty range."""
    read = 0 <= i < n0 and 0 <= j < n1 and a <= best * _PRUNE
    base = (i * n1 + j) * n2 if read else 0
    s0 = starts[base + k0] if read else 0
    s1 = starts[base + k1 + 1] if read else 0
    return _scan_nearest(s0, s1, xs, pid, px, py, pz, d3, best, bi)


@njit(cache=True)
def nearest(q, starts, pid, x, lo, inv_g, dims, bits, r2, k_near, score_radius, inv_edge, prefer):
    """For each query point, the particle it snaps to (`_snap`): (index into x or -1, distance)."""
    m = q.shape[0]
    res = np.full(m, -1, np.int64)
    dist = np.full(m, np.inf)
    kb = max(k_near, 1)
    bd = np.empty(kb)
    bi = np.empty(kb, np.int64)
    gap = np.zeros(6)
    for v in range(m):
        i = _snap(q[v], starts, pid, x, lo, inv_g, dims, bits, r2, k_near, score_radius, inv_edge, prefer,
                  bd, bi, gap)
        if i >= 0:
            res[v] = i
            dist[v] = np.sqrt(bd[0])
    return res, dist


@njit(cache=True)
def ideal_vertices(centres, turns, template, reach_lo, reach_hi, raw):
    """The ideal vertices (B, d+1, 3) of the proposals (the regular simplex `template` rotated by `turns`, 2D:
    angles, 3D: unit quaternions (w, x, y, z), about each centre; a zero third coordinate in 2D), and whether each
    proposal may snap (B,): no ideal vertex outside [reach_lo, reach_hi] (the candidates' box widened by the
    snap radius). The 2D and 3D arithmetic is written out (the same operations in the same order as the loops
    over axes it replaced). raw: the 3D turns are `_random_turns`' normal draws not yet divided by their norm,
    divided here as numpy does it (sqrt(((w^2 + x^2) + y^2) + z^2): the same unit quaternions)."""
    B, d = centres.shape
    d3 = d == 3
    n_v = d + 1
    ideal = np.zeros((B, n_v, 3))
    good = np.zeros(B, np.bool_)
    R = np.zeros((3, 3))
    rlo0, rlo1, rhi0, rhi1 = reach_lo[0], reach_lo[1], reach_hi[0], reach_hi[1]
    rlo2 = reach_lo[2] if d3 else 0.0
    rhi2 = reach_hi[2] if d3 else 0.0
    for b in range(B):
        ok = True
        c0 = centres[b, 0]
        c1 = centres[b, 1]
        if d3:
            w = turns[b, 0]
            qx = turns[b, 1]
            qy = turns[b, 2]
            qz = turns[b, 3]
            if raw:
                nq = w * w
                nq += qx * qx
                nq += qy * qy
                nq += qz * qz
                nq = np.sqrt(nq)
                w = w / nq
                qx = qx / nq
                qy = qy / nq
                qz = qz / nq
            quaternion_rotation(w, qx, qy, qz, R)
            r00 = R[0, 0]
            r01 = R[0, 1]
            r02 = R[0, 2]
            r10 = R[1, 0]
            r11 = R[1, 1]
            r12 = R[1, 2]
            r20 = R[2, 0]
            r21 = R[2, 1]
            r22 = R[2, 2]
            c2 = centres[b, 2]
            for k in range(4):  # the ideal vertices; none may lie beyond the snap radius of the particles' box
                u0 = template[k, 0]
                u1 = template[k, 1]
                u2 = template[k, 2]
                t0 = c0 + r00 * u0 + r01 * u1 + r02 * u2
                t1 = c1 + r10 * u0 + r11 * u1 + r12 * u2
                t2 = c2 + r20 * u0 + r21 * u1 + r22 * u2
                ideal[b, k, 0] = t0
                ideal[b, k, 1] = t1
                ideal[b, k, 2] = t2
                if t0 < rlo0 or t0 > rhi0 or t1 < rlo1 or t1 > rhi1 or t2 < rlo2 or t2 > rhi2:
                    ok = False
        else:
            cs = np.cos(turns[b, 0])
            sn = np.sin(turns[b, 0])
            ms = -sn
            for k in range(3):
                u0 = template[k, 0]
                u1 = template[k, 1]
                t0 = c0 + cs * u0 + ms * u1
                t1 = c1 + sn * u0 + cs * u1
                ideal[b, k, 0] = t0
                ideal[b, k, 1] = t1
                if t0 < rlo0 or t0 > rhi0 or t1 < rlo1 or t1 > rhi1:
                    ok = False
        good[b] = ok
    return ideal, good


@njit(cache=True)
def snap_proposals(ideal, good, starts, pid, x, lo, inv_g, dims, bits, r2, k_near, score_radius, inv_edge, prefer,
                   min_quality, xs, order):
    """The rest of `propose` for the proposals `good` with ideal vertices `ideal` (`ideal_vertices`): snap each
    vertex, and keep the simplex if its vertices are distinct particles and |quality| >= min_quality
    (`kinematics.simplex_quality`), reoriented positively (vertices 1 and 2 swapped). Returns (B, d+1) particle
    indices, rows of -1 where rejected; with `order` (B,), only the rows kept, in that order (`_in_order`). `xs`: the
    particles' coordinates in cell order, read by `_snap_dense`
    where it applies (k_near = 1 on a dense grid; the same answers as `_snap`): only the cells a proposal's snaps
    read need be in place (`request`, `place`)."""
    B, n_v, _ = ideal.shape
    d = n_v - 1
    fast = k_near <= 1 and bits == 0
    d3 = d == 3
    g = 1.0 / inv_g
    out = np.full((B, n_v), -1, np.int64)
    kb = max(k_near, 1)
    bd = np.empty(kb)
    bi = np.empty(kb, np.int64)
    gap = np.zeros(6)
    p = np.zeros(3)
    vid = np.empty(n_v, np.int64)
    for b in range(B):
        if not good[b]:
            continue
        ok = True
        for k in range(n_v):
            if fast:
                i = _snap_dense(ideal[b, k, 0], ideal[b, k, 1], ideal[b, k, 2], d3, starts, xs, pid, lo, inv_g, g,
                                dims, r2)[0]
            else:
                for a in range(d):
                    p[a] = ideal[b, k, a]
                i = _snap(p, starts, pid, x, lo, inv_g, dims, bits, r2, k_near, score_radius, inv_edge, prefer,
                          bd, bi, gap)
            if i < 0:
                ok = False
                break
            vid[k] = i
            for u in range(k):
                if vid[u] == vid[k]:
                    ok = False
            if not ok:
                break
        if not ok:
            continue
        v0 = vid[0]
        if d3:
            a00 = x[vid[1], 0] - x[v0, 0]
            a01 = x[vid[1], 1] - x[v0, 1]
            a02 = x[vid[1], 2] - x[v0, 2]
            a10 = x[vid[2], 0] - x[v0, 0]
            a11 = x[vid[2], 1] - x[v0, 1]
            a12 = x[vid[2], 2] - x[v0, 2]
            a20 = x[vid[3], 0] - x[v0, 0]
            a21 = x[vid[3], 1] - x[v0, 1]
            a22 = x[vid[3], 2] - x[v0, 2]
            sq = 0.0  # the squared edge lengths, in the order of the loops this replaced
            sq += a00 * a00
            sq += a01 * a01
            sq += a02 * a02
            sq += a10 * a10
            sq += a11 * a11
            sq += a12 * a12
            sq += a20 * a20
            sq += a21 * a21
            sq += a22 * a22
            t = a10 - a00
            sq += t * t
            t = a11 - a01
            sq += t * t
            t = a12 - a02
            sq += t * t
            t = a20 - a00
            sq += t * t
            t = a21 - a01
            sq += t * t
            t = a22 - a02
            sq += t * t
            t = a20 - a10
            sq += t * t
            t = a21 - a11
            sq += t * t
            t = a22 - a12
            sq += t * t
            det = (a00 * (a11 * a22 - a12 * a21)
                   - a01 * (a10 * a22 - a12 * a20)
                   + a02 * (a10 * a21 - a11 * a20))
            q = np.sqrt(2.0) * det / (sq / 6.0) ** 1.5
        else:
            a00 = x[vid[1], 0] - x[v0, 0]
            a01 = x[vid[1], 1] - x[v0, 1]
            a10 = x[vid[2], 0] - x[v0, 0]
            a11 = x[vid[2], 1] - x[v0, 1]
            sq = 0.0
            sq += a00 * a00
            sq += a01 * a01
            sq += a10 * a10
            sq += a11 * a11
            t = a10 - a00
            sq += t * t
            t = a11 - a01
            sq += t * t
            det = a00 * a11 - a10 * a01
            q = 2.0 * np.sqrt(3.0) * det / sq
        if not abs(q) >= min_quality:
            continue
        if q < 0:
            t = vid[1]
            vid[1] = vid[2]
            vid[2] = t
        for k in range(n_v):
            out[b, k] = vid[k]
    if order.shape[0] == B and B > 0:
        return _in_order(out, order)
    return out


@njit(cache=True)
def _in_order(out, order):
    """The rows out[order] not rejected (first entry >= 0), in that order: `sample_simplices`' random order."""
    m = 0
    for j in range(order.shape[0]):
        if out[order[j], 0] >= 0:
            m += 1
    res = np.empty((m, out.shape[1]), np.int64)
    m = 0
    for j in range(order.shape[0]):
        b = order[j]
        if out[b, 0] >= 0:
            for k in range(out.shape[1]):
                res[m, k] = out[b, k]
            m += 1
    return res


@njit(cache=True)
def propose(centres, turns, template, starts, pid, x, lo, inv_g, dims, bits, r2, k_near, score_radius,
            inv_edge, prefer, min_quality, reach_lo, reach_hi, xs, raw, order):
    """The whole proposal of `sample_simplices` for each centre, compiled: `ideal_vertices` (an ideal vertex
    beyond the snap radius of the candidates' box drops the proposal before any search; raw: 3D turns not yet
    divided by their norm), then `snap_proposals`. Returns (B, d+1) particle indices, rows of -1 where rejected;
    with `order` (B,), only the rows kept, in that order."""
    ideal, good = ideal_vertices(centres, turns, template, reach_lo, reach_hi, raw)
    return snap_proposals(ideal, good, starts, pid, x, lo, inv_g, dims, bits, r2, k_near, score_radius, inv_edge,
                          prefer, min_quality, xs, order)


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


@njit(cache=True)
def jittered_grid(n_axis, start, step, u, lo, hi, anchor, side, dense, ddims):
    """`sampling._Support.stratified` over a whole grid, compiled: the point start + (i + u) * step in each cell
    i of the grid with n_axis cells per axis (row-major, the last axis fastest; u (cells, d) uniform in [0, 1)),
    kept where `_Support.contains` holds (inside [lo, hi] and in a supported cell of the dense grid `dense`,
    flat, `ddims` cells per axis from `anchor`, side `side`). The same operations as the array code it replaced.
    """
    m, d = u.shape
    out = np.empty((m, d))
    kept = 0
    idx = np.zeros(d, np.int64)
    for g in range(m):
        inside = True
        flat = np.int64(0)
        for a in range(d):
            v = start[a] + (idx[a] + u[g, a]) * step[a]
            out[kept, a] = v
            if not (v >= lo[a] and v <= hi[a]):
                inside = False
            c = np.floor((v - anchor[a]) / side)
            if not (c >= 0 and c < ddims[a]):
                inside = False
            else:
                flat = flat * ddims[a] + np.int64(c)
        if inside and dense[flat]:
            kept += 1
        a = d - 1  # the next cell, row-major
        while a >= 0:
            idx[a] += 1
            if idx[a] < n_axis[a]:
                break
            idx[a] = 0
            a -= 1
    return out[:kept]


@njit(cache=True)
def support_cells(occ, dims, anchor, side, lo, hi):
    """`sampling._Support` on a dense grid, compiled: the occupied cells `occ` (flat, `dims` (d,) cells per axis,
    row-major) dilated by one cell (the 3^d neighbourhood), and for each supported cell, in row-major order, its
    part of the box [lo, hi] (cell_lo, cell_hi, volume; cells missing the box left out). The same operations as
    the array code it replaced (anchor + coordinate * side; the volume the product of the extents in axis order).
    Returns (dense (flat bool), cell_lo, cell_hi, volume).

    The dilation axis by axis (the same cells as the 3^d block around each occupied one), and each axis' part of
    the box computed once per coordinate, not per cell (the same numbers: 2D at 10^6 particles, 72,000 cells,
    2.4 -> 1.3 ms CPU for 268 x 268 cells, 30 % occupied)."""
    d = dims.shape[0]
    n0 = dims[0]
    n1 = dims[1]
    n2 = dims[2] if d == 3 else 1
    m_all = n0 * n1 * n2
    dense = np.zeros(m_all, np.bool_)
    tmp = np.zeros(m_all, np.bool_)
    # along the last axis (k), then j, then i: a cell is supported if some cell within one step per axis is occupied
    for r in range(n0 * n1):
        b = r * n2
        for k in range(n2):
            if occ[b + k]:
                tmp[b + k] = True
                if k > 0:
                    tmp[b + k - 1] = True
                if k + 1 < n2:
                    tmp[b + k + 1] = True
    for i in range(n0):
        for j in range(n1):
            b = (i * n1 + j) * n2
            for k in range(n2):
                if tmp[b + k]:
                    dense[b + k] = True
                    if j > 0:
                        dense[b - n2 + k] = True
                    if j + 1 < n1:
                        dense[b + n2 + k] = True
    tmp[:] = False
    row = n1 * n2
    for i in range(n0):
        b = i * row
        for t in range(row):
            if dense[b + t]:
                tmp[b + t] = True
                if i > 0:
                    tmp[b - row + t] = True
                if i + 1 < n0:
                    tmp[b + row + t] = True
    dense = tmp
    # each axis' coordinates' parts of the box: u = max(anchor + c * side, lo), w = min(that + side, hi)
    nmax = max(n0, max(n1, n2))
    axu = np.empty((3, nmax))
    axw = np.empty((3, nmax))
    axe = np.empty((3, nmax))
    for a in range(d):
        for c in range(dims[a]):
            cl = anchor[a] + c * side
            u = max(cl, lo[a])
            w = min(cl + side, hi[a])
            axu[a, c] = u
            axw[a, c] = w
            axe[a, c] = w - u
    m = 0
    for c in range(m_all):
        if dense[c]:
            m += 1
    cell_lo = np.empty((m, d))
    cell_hi = np.empty((m, d))
    vol = np.empty(m)
    kept = 0
    c = -1
    for i in range(n0):
        e0 = axe[0, i]
        for j in range(n1):
            e1 = axe[1, j]
            for k in range(n2):
                c += 1
                if not dense[c]:
                    continue
                if d == 3:
                    e2 = axe[2, k]
                    if not (e0 >= 0 and e1 >= 0 and e2 >= 0):
                        continue
                    cell_lo[kept, 0] = axu[0, i]
                    cell_lo[kept, 1] = axu[1, j]
                    cell_lo[kept, 2] = axu[2, k]
                    cell_hi[kept, 0] = axw[0, i]
                    cell_hi[kept, 1] = axw[1, j]
                    cell_hi[kept, 2] = axw[2, k]
                    v = e0 * e1
                    vol[kept] = v * e2
                else:
                    if not (e0 >= 0 and e1 >= 0):
                        continue
                    cell_lo[kept, 0] = axu[0, i]
                    cell_lo[kept, 1] = axu[1, j]
                    cell_hi[kept, 0] = axw[0, i]
                    cell_hi[kept, 1] = axw[1, j]
                    vol[kept] = e0 * e1
                kept += 1
    return dense, cell_lo[:kept], cell_hi[:kept], vol[:kept]


@njit(cache=True)
def uniform_points(cum, u, w, cell_lo, cell_hi):
    """`sampling._Support.uniform`, compiled: for each uniform u[i] (in [0, 1)) the supported cell
    min(searchsorted(cum, u[i] * cum[-1], side="right"), size - 1) (cum: the cells' cumulative volumes), the cells
    sorted, and in the i-th the point cell_lo + w[i] * (cell_hi - cell_lo) (w (batch, d) uniform): the numbers of
    the array code it replaced."""
    m = u.shape[0]
    n = cum.shape[0]
    d = cell_lo.shape[1]
    total = cum[n - 1]
    c = np.empty(m, np.int64)
    for i in range(m):
        v = u[i] * total
        a = 0
        b = n
        while a < b:  # the first cumulative volume above v
            h = (a + b) >> 1
            if cum[h] <= v:
                a = h + 1
            else:
                b = h
        c[i] = min(a, n - 1)
    c.sort()
    out = np.empty((m, d))
    for i in range(m):
        k = c[i]
        for a in range(d):
            lo = cell_lo[k, a]
            out[i, a] = lo + w[i, a] * (cell_hi[k, a] - lo)
    return out


@njit(cache=True)
def dense_contains(p, lo, hi, anchor, side, dense, ddims):
    """`sampling._Support.contains` on its dense grid, compiled."""
    m, d = p.shape
    ok = np.zeros(m, np.bool_)
    for g in range(m):
        inside = True
        flat = np.int64(0)
        for a in range(d):
            v = p[g, a]
            if not (v >= lo[a] and v <= hi[a]):
                inside = False
                break
            c = np.floor((v - anchor[a]) / side)
            if not (c >= 0 and c < ddims[a]):
                inside = False
                break
            flat = flat * ddims[a] + np.int64(c)
        if inside and dense[flat]:
            ok[g] = True
    return ok


@njit(cache=True)
def simplex_keys(s, n):
    """One int64 per simplex (row of vertex indices < n): the sorted indices packed in base n
    (`sampling._canonical`'s key; n^(d+1) < 2^62)."""
    m, k = s.shape
    out = np.empty(m, np.int64)
    v = np.empty(k, np.int64)
    for r in range(m):
        for a in range(k):
            t = s[r, a]
            b = a
            while b > 0 and v[b - 1] > t:  # insertion sort of 3-4 indices
                v[b] = v[b - 1]
                b -= 1
            v[b] = t
        key = v[0]
        for a in range(1, k):
            key = key * n + v[a]
        out[r] = key
    return out


@njit(cache=True, inline="always")
def _slot(key, mask):
    h = np.uint64(key) * _M1
    h ^= h >> np.uint64(31)
    return np.int64(h & np.uint64(mask))


@njit(cache=True)
def keyset_insert(table, keys):
    """Insert non-negative int64 keys into an open-addressing set (`table`, a power-of-two length, -1 = empty,
    at most half full after the call); True where a key was not there before (in the set or earlier in `keys`):
    np.unique's first occurrences. Returns (fresh, number inserted)."""
    mask = table.shape[0] - 1
    fresh = np.zeros(keys.shape[0], np.bool_)
    added = 0
    for r in range(keys.shape[0]):
        key = keys[r]
        j = _slot(key, mask)
        while True:
            t = table[j]
            if t == key:
                break
            if t < 0:
                table[j] = key
                fresh[r] = True
                added += 1
                break
            j = (j + 1) & mask
    return fresh, added


@njit(cache=True)
def keyset_grow(table, size):
    """The keys of `table` in a new empty set of `size` slots (a power of two)."""
    new = np.full(size, -1, np.int64)
    mask = size - 1
    for t in table:
        if t >= 0:
            j = _slot(t, mask)
            while new[j] >= 0:
                j = (j + 1) & mask
            new[j] = t
    return new


@njit(cache=True)
def keyset_add(table, s, n, size):
    """`sampling._KeySet.insert` in one call: the simplices' keys (`simplex_keys`), the set grown (doubled,
    `keyset_grow`) until at most half full after them (`size` keys in it now), then `keyset_insert`. Returns
    (table, fresh, number inserted)."""
    keys = simplex_keys(s, n)
    while 2 * (size + keys.shape[0]) > table.shape[0]:
        table = keyset_grow(table, 2 * table.shape[0])
    fresh, added = keyset_insert(table, keys)
    return table, fresh, added
