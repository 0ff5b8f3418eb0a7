"""Nearest eligible particle within a radius, for snapping simplex vertices (method.md sec. 5).

`SnapIndex(x, cand, radius)` answers, for many query points, "which candidate particle lies nearest, within
`radius`" (or, with `prefer_large`, which of the 4 nearest within it scores best), the one question the sampler
asks. Two implementations give the same answers:

- a cell list (numba, Debian's python3-numba): candidates sorted by cell of side `radius` with a counting sort
  (two passes over the particles), then the 3^d cells around each query scanned, nearest cells first, those
  farther than the best so far skipped. 10^6 particles, 3D, on the 2-core machine this was written on: about
  0.035 s to build, against 0.8 s for a cKDTree (0.35 s unbalanced), and 0.05 s for the 60,000 snaps of a step
  of 12,000 tetrahedra, against 0.3 s of cKDTree queries. `_grid_numba.propose` does a whole proposal
  (rotation, snaps, distinct vertices, quality, orientation) in the same pass; on a dense grid with k = 1 (the
  default sampler) its snaps read the 3^d block as runs of cells along the last axis over the candidates'
  coordinates sorted by cell (`_grid_numba._snap_dense`, 2-3x faster; ties to the lowest index as well).
  On a dense grid the counting sort is two kernels: `count_cells` (each candidate's cell, the counts, the
  sampler's coarse support marked) and `place` (index and coordinates to the cell's slots); with `lazy` the
  sampler's proposals first say which cells their snaps read (`request`) and only those cells' candidates are
  placed, round by round: at 10^6 disks and 12,000 triangles about half of them (the same answers: a snap reads
  only the cells around its point, each complete and in candidate order).
- scipy's cKDTree over the candidates, where numba is not importable (the same answers, several times slower).

The grid is dense over the candidates' bounding box when that takes at most a few cells per particle, else
hashed (particles far apart: a stray particle at x = 1e10 costs nothing more). numba is imported on first use,
never at `import reftri` (the YADE process imports reftri).
"""
from __future__ import annotations

import math
import os
import warnings
from typing import Optional, Tuple

import numpy as np

_KERNELS = None  # the compiled module, False when numba is not importable


#: below this much work (about one unit per particle and per vertex snapped) a call is done without the compiled
#: kernels unless they are loaded already: importing numba and loading them costs about 0.35 s of CPU once, more
#: than the whole sampling of a small scene (a few hundred particles, a hundred simplices); the results are the
#: same either way. (It was 8000: a worker stepping 1,000 tetrahedra among 1,000 spheres, work 6,000, then ran
#: the array code at every step, 17-23 ms per step against 10 ms compiled, dearer than 3,000 tetrahedra.)
COMPILED_MIN_WORK = 2000

#: `SnapIndex(lazy=...)` places the candidates cell by cell when the snaps' blocks of 3^d cells number less than
#: this share of the grid's cells (the blocks overlap: at 0.65, 12,000 triangles over 10^6 disks, they meet
#: half the cells; beyond 1.5 nearly every cell, and the extra pass of asking costs more than it saves)
LAZY_COVER = 1.5

_NO_ORDER = np.empty(0, dtype=np.int64)  # `SnapIndex.propose` without an order: every row, rejected ones as -1


def numba_kernels(work: Optional[float] = None):
    """The compiled kernels module, or None without numba (REFTRI_NO_NUMBA=1 forces None, for tests).

    With `work` below COMPILED_MIN_WORK, None unless the kernels are loaded already.
    """
    global _KERNELS
    if os.environ.get("REFTRI_NO_NUMBA"):
        return None
    if _KERNELS is None and work is not None and work < COMPILED_MIN_WORK:
        return None
    if _KERNELS is None:
        try:
            with warnings.catch_warnings():  # llvmlite's own DeprecationWarning (importlib.resources.path)
                warnings.simplefilter("ignore", DeprecationWarning)
                from reftri.core import _grid_numba as k
            _KERNELS = k
        except ImportError:
            _KERNELS = False
    return _KERNELS or None


def column_bounds(x: np.ndarray, cand: Optional[np.ndarray] = None) -> Tuple[np.ndarray, np.ndarray]:
    """Per-axis (min, max) of x (or of x[cand]): one compiled pass where numba is, else column by column
    (both several times faster than x.min(axis=0) on an (N, 3) array, which reads the columns strided)."""
    x = np.asarray(x, dtype=np.float64)
    kern = numba_kernels(x.shape[0] if cand is None else len(cand))
    if kern is not None and x.flags.c_contiguous:
        if x.shape[0] == 0 or (cand is not None and len(cand) == 0):
            return np.full(x.shape[1], np.inf), np.full(x.shape[1], -np.inf)
        idx = np.empty(0, dtype=np.int64) if cand is None else np.ascontiguousarray(cand, dtype=np.int64)
        return kern.bounds(x, idx)
    xe = x if cand is None else x[cand]
    return (np.array([xe[:, a].min() for a in range(x.shape[1])]),
            np.array([xe[:, a].max() for a in range(x.shape[1])]))


def grid_dims(lo: np.ndarray, hi: np.ndarray, side: float, limit: int) -> Optional[np.ndarray]:
    """Cells per axis (3,) of a dense grid of cells of `side` over [lo, hi], or None if more than `limit`."""
    with np.errstate(over="ignore", invalid="ignore"):
        span = np.maximum(np.asarray(hi, float) - np.asarray(lo, float), 0.0)
        n = np.floor(span / side) + 1.0
        total = float(np.prod(n))
    if not (np.isfinite(total) and total <= limit):
        return None
    dims = np.ones(3, dtype=np.int64)
    dims[: n.size] = n.astype(np.int64)
    return dims


class SnapIndex:
    """Candidates `x[cand]` arranged for "nearest within `radius`" queries (see the module docstring).

    `mark=(side, dims)`: while building the cell list, also mark the cells of a coarser dense grid (cells of
    `side` from the corner `lo`, `dims` per axis) that hold a candidate (`marked`, a flat bool array; None when
    not compiled): the sampler's support, without a second pass over the particles.
    """

    def __init__(self, x: np.ndarray, cand: np.ndarray, radius: float, *, lo: Optional[np.ndarray] = None,
                 hi: Optional[np.ndarray] = None, use_numba: Optional[bool] = None,
                 dense_limit: Optional[int] = None, mark: Optional[Tuple[float, np.ndarray]] = None,
                 work: Optional[float] = None, lazy: float = 0.0, every_row: bool = False):
        """use_numba: None (compiled when numba is there and `work` is worth it, `numba_kernels`), True, False.

        lazy: the number of vertices `propose` is expected to snap. When their 3^d blocks of cells cover well
        under the dense grid, the candidates are counted by cell at once but placed only when `propose` needs
        their cells: the same answers, without sorting the particles no proposal comes near (about half of a
        large 2D specimen at 12,000 triangles; in 3D, or on a small specimen, the blocks cover everything).
        every_row: the caller says cand is 0, 1, ..., N-1 (every particle; the kernels then read no index array).
        """
        x = np.ascontiguousarray(x, dtype=np.float64)  # one compiled variant: C-contiguous float64
        self.x = x
        self.cand = np.ascontiguousarray(cand, dtype=np.int64)
        self.radius = float(radius)
        self.d = x.shape[1]
        self.marked: Optional[np.ndarray] = None
        self._lazy = False
        kern = numba_kernels(None if use_numba else work)
        if use_numba and kern is None:
            raise RuntimeError("use_numba=True but numba is not importable (Debian: apt-get install python3-numba)")
        self._k = kern if use_numba is not False else None
        if self._k is None:
            from scipy.spatial import cKDTree

            self._tree = cKDTree(x[self.cand])
            return
        if lo is None or hi is None:
            pts = x[self.cand]
            lo = np.array([pts[:, a].min() for a in range(self.d)])
            hi = np.array([pts[:, a].max() for a in range(self.d)])
        self._box_lo = np.asarray(lo, dtype=float).copy()
        self._box_hi = np.asarray(hi, dtype=float).copy()
        self._reach_lo = self._box_lo - self.radius  # (where an ideal vertex may still snap)
        self._reach_hi = self._box_hi + self.radius
        n = self.cand.size
        dims = grid_dims(lo, hi, self.radius, limit=max(4 * n, 1 << 16) if dense_limit is None else dense_limit)
        self._lo = np.zeros(3)
        self._inv = 1.0 / self.radius
        if dims is not None:
            self._lo[: self.d] = lo
            self._dims, self._bits = dims, 0
        else:  # hashed: coordinates relative to a typical particle (the clipping keeps the cluster intact)
            self._lo[: self.d] = typical_point(x[self.cand])
            self._dims = np.ones(3, dtype=np.int64)
            self._bits = max(10, int(math.ceil(math.log2(2 * n + 1))))
        cdims = np.zeros(3, dtype=np.int64)
        inv_c = 1.0
        if mark is not None and dims is not None:  # the coarse grid shares the dense grid's corner
            cdims = np.asarray(mark[1], dtype=np.int64)
            inv_c = 1.0 / float(mark[0])
            self.marked = np.zeros(int(np.prod(cdims)), dtype=bool)
        occ = self.marked if self.marked is not None else np.zeros(1, dtype=bool)
        if self._bits == 0 and int(np.prod(self._dims)) < 2 ** 31 - 1:
            # dense (cell numbers in int32): count, then place the candidates (all, or cell by cell: `lazy`);
            # every particle a candidate: the kernels read no index array
            self._every = bool(every_row) and n == x.shape[0]
            self._starts, self._cell, self._fill = kern.count_cells(x, self.cand, self._every, self._lo, self._inv,
                                                                    self._dims, inv_c, cdims, occ)
            self._pid = np.empty(n, dtype=np.int64)
            self._xs = np.empty((n, self.d))  # the candidates' coordinates in cell order (`_grid_numba._snap_dense`)
            self._state = np.zeros(1, dtype=np.uint8)
            self._gen = 0
            if lazy > 0 and lazy * 3 ** self.d < LAZY_COVER * (self._starts.size - 1):
                self._lazy = True
                self._state = np.zeros(self._starts.size - 1, dtype=np.uint8)
            else:
                kern.place(x, self.cand, self._every, self._cell, self._fill, self._state, 0, self._pid, self._xs)
        else:
            self._starts, self._pid = kern.build(x, self.cand, self._lo, self._inv, self._dims, self._bits, inv_c,
                                                 cdims, occ)
            self._xs = x[self._pid] if self._bits == 0 else x  # (the dense snaps read the coordinates in cell order)

    def _place_all(self) -> None:
        """A lazy index's remaining candidates in place (before any query that does not say which cells it reads)."""
        if self._lazy:
            self._gen += 1
            self._state[self._state == 0] = self._gen
            self._k.place(self.x, self.cand, self._every, self._cell, self._fill, self._state, self._gen, self._pid,
                          self._xs)
            self._lazy = False

    @property
    def compiled(self) -> bool:
        return self._k is not None

    @property
    def kernels(self):
        """The compiled kernels module this index uses (`numba_kernels`), None for the cKDTree form."""
        return self._k

    def propose(self, centres: np.ndarray, turns: np.ndarray, template: np.ndarray, min_quality: float, *,
                k: int = 1, score_radius: Optional[np.ndarray] = None, edge: float = 1.0,
                prefer: float = 0.0, raw: bool = False, order: Optional[np.ndarray] = None) -> np.ndarray:
        """Compiled only: the simplices (particle indices) of `sample_simplices`'s proposals
        (`_grid_numba.propose`); score_radius is indexed by particle. (B, d+1), rows of -1 where rejected; with
        `order` (a permutation of the B proposals), only the simplices kept, in that order. raw: 3D turns are
        `_random_turns`' normal draws not yet divided by their norm (the kernels do it, the same numbers)."""
        sr = np.zeros(1) if score_radius is None else np.ascontiguousarray(score_radius, dtype=float)
        kern = self._k
        order = _NO_ORDER if order is None else np.ascontiguousarray(order, dtype=np.int64)
        centres = np.ascontiguousarray(centres, dtype=float)
        turns = np.ascontiguousarray(turns, dtype=float)
        template = np.ascontiguousarray(template, dtype=float)
        if self._lazy and int(k) > 1:
            self._place_all()
        if not self._lazy:
            return kern.propose(centres, turns, template, self._starts, self._pid, self.x, self._lo, self._inv,
                                self._dims, self._bits, self.radius ** 2, int(k), sr, 1.0 / edge, float(prefer),
                                float(min_quality), self._reach_lo, self._reach_hi, self._xs, bool(raw), order)
        ideal, good = kern.ideal_vertices(centres, turns, template, self._reach_lo, self._reach_hi, bool(raw))
        if self._gen == 254:  # (state is uint8: every cell not placed yet, from here on)
            self._place_all()
        else:
            self._gen += 1
            if kern.request(ideal, good, self.d == 3, self._lo, self._inv, self._dims, self._state, self._gen):
                # the candidates of the cells these snaps read, not placed yet
                kern.place(self.x, self.cand, self._every, self._cell, self._fill, self._state, self._gen, self._pid,
                           self._xs)
        return kern.snap_proposals(ideal, good, self._starts, self._pid, self.x, self._lo, self._inv, self._dims,
                                   self._bits, self.radius ** 2, int(k), sr, 1.0 / edge, float(prefer),
                                   float(min_quality), self._xs, order)

    def query(self, q: np.ndarray, k: int = 1, score_radius: Optional[np.ndarray] = None, edge: float = 1.0,
              prefer: float = 0.0) -> Tuple[np.ndarray, np.ndarray]:
        """(particle index into x or -1, distance or inf) of the candidate each query point snaps to.

        k = 1: the nearest within the radius. k > 1: of the k nearest within it, the one minimizing
        distance/edge - prefer * score_radius (score_radius indexed by particle, like x).
        """
        q = np.ascontiguousarray(q, dtype=float)
        r = self.radius
        if self._k is None:
            dist, nbr = self._tree.query(q, k=k, distance_upper_bound=r * 1.0001)
            safe = self.cand[np.minimum(nbr, self.cand.size - 1)]  # misses come back as cand.size, dist inf
            if k > 1:
                ok = dist <= r
                score = np.where(ok, dist / edge - prefer * score_radius[safe], np.inf)
                pick = np.argmin(score, axis=1)
                rows = np.arange(q.shape[0])
                dist, safe = dist[rows, pick], safe[rows, pick]
            miss = ~(dist <= r)
            return np.where(miss, -1, safe).astype(np.int64), np.where(miss, np.inf, dist)
        sr = np.zeros(1) if score_radius is None else np.ascontiguousarray(score_radius, dtype=float)
        self._place_all()
        return self._k.nearest(q, self._starts, self._pid, self.x, self._lo, self._inv, self._dims, self._bits,
                               r * r, int(k), sr, 1.0 / edge, float(prefer))


class CellKeys:
    """Integer cells of side `side` counted from `origin`, packed into one int64 key each (sparse grids).

    Coordinates are clipped to +-(2^19 - 4) cells in 3D (2^29 - 4 in 2D), room for a million cells per axis
    around `origin` (a typical particle); anything farther shares the border cells.
    """

    def __init__(self, origin: np.ndarray, side, d: int):
        self.origin = np.asarray(origin, dtype=float)
        self.side = np.broadcast_to(np.asarray(side, dtype=float), (d,)).copy()
        self.d = d
        self.limit = (1 << 19) - 4 if d == 3 else (1 << 29) - 4
        self.base = 2 * self.limit + 4

    def coords(self, p: np.ndarray) -> np.ndarray:
        with np.errstate(over="ignore", invalid="ignore"):
            t = np.floor((np.asarray(p, dtype=float) - self.origin) / self.side)
        return np.clip(t, -self.limit, self.limit).astype(np.int64)

    def pack(self, c: np.ndarray) -> np.ndarray:
        u = np.asarray(c, dtype=np.int64) + (self.limit + 2)
        key = u[:, 0].copy()
        for a in range(1, self.d):
            key = key * self.base + u[:, a]
        return key

    def unpack(self, key: np.ndarray) -> np.ndarray:
        out = np.empty((key.size, self.d), dtype=np.int64)
        k = np.asarray(key, dtype=np.int64).copy()
        for a in range(self.d - 1, -1, -1):
            out[:, a] = k % self.base
            k //= self.base
        return out - (self.limit + 2)

    def keys_of(self, p: np.ndarray) -> np.ndarray:
        return self.pack(self.coords(p))


def typical_point(x: np.ndarray) -> np.ndarray:
    """A point inside the bulk of x (the median of at most 4096 of them): the origin of sparse grids."""
    return np.median(x[:: max(1, x.shape[0] // 4096)], axis=0)

