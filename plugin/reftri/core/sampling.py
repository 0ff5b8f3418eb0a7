"""Choosing reference simplices (method.md sec. 5).

`sample_simplices` places random, randomly oriented regular simplices of the requested edge length and snaps
their vertices to nearby eligible particles (large ones preferred, rattlers excluded), rejecting poor,
duplicate and out-of-region results. `delaunay_simplices` is the smallest-possible baseline.

Where centres are proposed. A centre can give a simplex only if every vertex, at the circumradius R_c from it,
finds an eligible particle within the snap distance r_s = snap_tolerance * edge: so only within R_c + r_s of an
eligible particle. Centres are uniform over the sampling box (the region's bounds, else the eligible
particles' bounding box), but drawn only in the cells of side R_c + r_s that hold an eligible particle and in
their neighbours (`_Support`): a superset of where a centre can succeed, so the simplices accepted have the
distribution of uniform centres over the whole box, while nothing is spent on empty space. (A particle flung
to x = 1e10 used to stretch the box and the work with it; it now adds a few empty cells, and, having no
neighbours, is never a vertex.) The first round is stratified, one uniform point in each cell of a grid over
the box with as many cells as centres wanted (counting only the support); refills are uniform.

Snapping asks `neighbours.SnapIndex` for the nearest eligible particle within r_s of each ideal vertex (a
cell list, compiled with numba where available; else scipy's cKDTree, with the same answers). The cell list is
counted over every candidate (the pass that also marks the support) but, where the rounds' snaps reach well under
its cells (a large 2D specimen), its candidates are placed only in the cells each round's vertices read
(`SnapIndex(lazy=...)`); the answers are the same.
"""
from __future__ import annotations

import functools
import math
import numbers
import operator
import warnings
from typing import Optional, Tuple, Union

import numpy as np

from reftri.core.kinematics import simplex_quality
from reftri.core.neighbours import CellKeys, SnapIndex, column_bounds, grid_dims, numba_kernels, typical_point

SeedLike = Union[None, int, np.random.Generator]

#: a refill round that finds fresh simplices for fewer than this share of its accepted ones ends the sampling:
#: the particles support hardly any simplex not drawn yet (e.g. count = 10^6 on 400 particles)
SATURATED_SHARE = 0.02


def rattler_mask(coordination: np.ndarray, dim: int, min_contacts: Optional[int] = None) -> np.ndarray:
    """True for rattlers: particles with fewer than `min_contacts` contacts (default d, i.e. 2 in 2D, 3 in 3D).

    Rattlers move fast inside voids and give gradients 10-100x the rest (method.md sec. 5).
    """
    c = np.asarray(coordination)
    return c < (dim if min_contacts is None else min_contacts)


def _regular_simplex(d: int, edge: float) -> np.ndarray:
    """Vertices (d+1, d) of a regular simplex of edge `edge` centred at the origin, positively oriented."""
    if d == 2:
        ang = np.array([0.0, 2.0, 4.0]) * np.pi / 3.0
        r = edge / np.sqrt(3.0)
        return np.stack([r * np.cos(ang), r * np.sin(ang)], axis=1)
    v = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=float) * (edge / (2.0 * np.sqrt(2.0)))
    E = v[1:] - v[0]
    if np.linalg.det(E) < 0:
        v = v[[0, 2, 1, 3]]
    return v


@functools.lru_cache(maxsize=32)
def _template(d: int, edge: float) -> Tuple[np.ndarray, float]:
    """`_regular_simplex(d, edge)` and its circumradius, the largest vertex norm: kept, as a worker samples with
    the same edge every step (its determinant and norms cost more than the rest of a round's set-up). Shared:
    not to be written to (left writeable: the kernels would compile a second, read-only variant)."""
    t = _regular_simplex(d, edge)
    return t, float(np.linalg.norm(t, axis=1).max())


def _random_turns(rng: np.random.Generator, count: int, d: int) -> np.ndarray:
    """Parameters of uniform random rotations: 2D (count, 1) angles, 3D (count, 4) unit quaternions (w, x, y, z)."""
    if d == 2:
        return rng.uniform(0.0, 2.0 * np.pi, count)[:, None]
    q = rng.normal(size=(count, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q


def _rotations(turns: np.ndarray, d: int) -> np.ndarray:
    """Rotation matrices (count, d, d) of `_random_turns`."""
    if d == 2:
        c, s = np.cos(turns[:, 0]), np.sin(turns[:, 0])
        return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    w, x, y, z = turns.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def eligible_particles(
    radii: np.ndarray,
    *,
    exclude: Optional[np.ndarray] = None,
    radius_quantile: float = 0.0,
) -> np.ndarray:
    """Boolean mask of particles that may carry a vertex: not excluded, radius at or above the quantile."""
    radii = np.asarray(radii, dtype=float)
    ok = np.ones(radii.shape[0], dtype=bool)
    if exclude is not None:
        exclude = np.asarray(exclude, dtype=bool)
        if exclude.shape != ok.shape:
            raise ValueError(f"exclude mask has shape {exclude.shape}, expected ({radii.shape[0]},)")
        ok &= ~exclude
    if not 0.0 <= radius_quantile < 1.0:
        raise ValueError(f"radius_quantile must be in [0, 1), got {radius_quantile}")
    if radius_quantile > 0 and ok.any():
        ok &= radii >= np.quantile(radii[ok], radius_quantile)
    return ok


# ---------------------------------------------------------------------------------------------- input checks
def _whole_count(count, name: str = "count") -> int:
    """`count` as an int; a fractional, infinite, NaN, boolean or non-numeric count is an error (2.7 is not 2)."""
    if isinstance(count, (bool, np.bool_)) or not isinstance(count, numbers.Real):
        raise ValueError(f"{name} must be a whole number, got {count!r}")
    if isinstance(count, numbers.Integral):
        return operator.index(count)
    f = float(count)
    if not (math.isfinite(f) and f == math.floor(f)):
        raise ValueError(f"{name} must be a whole number, got {count!r}")
    return int(f)


def _count_or_zero(count) -> float:
    """`count` as a number for the work estimate (0 when it is not one: `_whole_count` then says why)."""
    try:
        f = float(count)
    except (TypeError, ValueError):
        return 0.0
    return f if math.isfinite(f) and f > 0 else 0.0


def _name_particles(indices: np.ndarray, values: Optional[np.ndarray] = None, limit: int = 10) -> str:
    shown = [f"index {int(i)}" + ("" if values is None else f" ({values[i]:g})") for i in indices[:limit]]
    more = len(indices) - limit
    return ", ".join(shown) + (f" and {more} more" if more > 0 else "")


def _check_radii(radii: np.ndarray, n: int) -> np.ndarray:
    """Radii as floats, each finite and positive (as `Frame` requires), else ValueError naming the particles."""
    radii = np.asarray(radii, dtype=float)
    if radii.shape != (n,):
        raise ValueError(f"radii must have shape ({n},), got {radii.shape}")
    bad = np.flatnonzero(~np.isfinite(radii))
    if bad.size:
        raise ValueError(f"sample_simplices: non-finite radius for particle {_name_particles(bad, radii)}")
    bad = np.flatnonzero(radii <= 0)
    if bad.size:
        raise ValueError(f"sample_simplices: non-positive radius for particle {_name_particles(bad, radii)}")
    return radii


def _flatness(points: np.ndarray) -> Tuple[float, str]:
    """(thickness, 'a point' / 'a line' / 'a plane' / ''): the spread of `points` across their flattest direction.

    For messages only (a failure path): singular values of the centred points (of 10^5 of them at most).
    """
    p = points[:: max(1, len(points) // 100000)]
    p = p - p.mean(axis=0)
    w = np.linalg.svd(p, compute_uv=False) / np.sqrt(max(len(p), 1))  # descending standard deviations
    scale = float(w[0]) if w.size else 0.0
    rank = int(np.sum(w > 1e-9 * scale)) if scale > 0 else 0
    names = {0: "a point", 1: "a line", 2: "a plane"}
    return float(w[-1]), (names.get(rank, "") if rank < points.shape[1] else "")


# --------------------------------------------------------------------------------------------- where centres go
class _Support:
    """Cells of side `side` (>= R_c + r_s) holding an eligible particle, and their neighbours, cut by the box.

    Dense grid over the eligible particles' bounding box when that takes at most a few cells per particle;
    otherwise the occupied cells are listed (`np.unique`), relative to a typical particle. `cell_lo`,
    `cell_hi`, `volume`: each supported cell's part of the sampling box [lo, hi].
    """

    def __init__(self, x: np.ndarray, cand: np.ndarray, blo: np.ndarray, bhi: np.ndarray, side: float,
                 lo: np.ndarray, hi: np.ndarray, dims: Optional[np.ndarray], occ: Optional[np.ndarray] = None,
                 kernels=None):
        """dims: the dense grid's cells per axis (`grid_dims`), None for the sparse form; occ: its occupied
        cells, when already marked (`SnapIndex(mark=...)`); kernels: the compiled module (`SnapIndex.kernels`),
        which then places the grid's centres and tests them (the same points as the array code)."""
        d = x.shape[1]
        self.d, self.side, self.lo, self.hi = d, float(side), lo, hi
        self._dense = None
        self._k = kernels
        if dims is not None and occ is not None and kernels is not None:
            self.anchor = np.asarray(blo, dtype=float)
            ddims = np.ascontiguousarray(dims[:d], dtype=np.int64)
            self._dense_flat, self.cell_lo, self.cell_hi, self.volume = kernels.support_cells(
                occ, ddims, self.anchor, self.side, np.asarray(lo, dtype=float), np.asarray(hi, dtype=float))
            self._dense = self._dense_flat.reshape(tuple(dims[:d]))
            self._dense_dims = ddims
            return
        if dims is not None:
            self.anchor = np.asarray(blo, dtype=float)
            if occ is None:
                occ = np.zeros(int(np.prod(dims)), dtype=bool)
                c = np.floor((x[cand] - blo) / side).astype(np.int64)
                np.clip(c, 0, dims[:d] - 1, out=c)
                occ[np.ravel_multi_index(tuple(c.T), tuple(dims[:d]))] = True
            grid = occ.reshape(tuple(dims[:d]))
            for a in range(d):  # dilation by one cell, axis by axis: the 3^d neighbourhood
                g = grid.copy()
                lead = [slice(None)] * d
                trail = [slice(None)] * d
                lead[a], trail[a] = slice(1, None), slice(None, -1)
                g[tuple(lead)] |= grid[tuple(trail)]
                g[tuple(trail)] |= grid[tuple(lead)]
                grid = g
            self._dense = grid
            self._dense_flat = np.ascontiguousarray(grid).ravel()
            self._dense_dims = np.asarray(grid.shape, dtype=np.int64)
            coords = np.argwhere(grid).astype(np.int64)
        else:
            self.anchor = typical_point(x[cand])
            self._keys_of = CellKeys(self.anchor, side, d)
            c = self._keys_of.unpack(np.unique(self._keys_of.keys_of(x[cand])))
            offs = np.stack(np.meshgrid(*[np.arange(-1, 2)] * d, indexing="ij"), -1).reshape(-1, d)
            self._keys = np.unique(self._keys_of.pack((c[:, None, :] + offs[None]).reshape(-1, d)))
            coords = self._keys_of.unpack(self._keys)
        cl = self.anchor + coords * side
        a = np.maximum(cl, lo)
        b = np.minimum(cl + side, hi)
        ext = b - a
        keep = np.all(ext >= 0, axis=1)
        vol = np.prod(ext[keep], axis=1)
        self.cell_lo, self.cell_hi, self.volume = a[keep], b[keep], vol

    @property
    def total(self) -> float:
        """The supported volume (computed once: the sampling loop asks every round)."""
        t = self.__dict__.get("_total")
        if t is None:
            t = self._total = float(self.volume.sum())
        return t

    def contains(self, p: np.ndarray) -> np.ndarray:
        """Whether points lie in a supported cell and in the box."""
        if self._dense is not None and self._k is not None:
            return self._k.dense_contains(np.ascontiguousarray(p, dtype=float), self.lo, self.hi, self.anchor,
                                          self.side, self._dense_flat, self._dense_dims)
        inbox = np.all((p >= self.lo) & (p <= self.hi), axis=1)
        if self._dense is not None:
            with np.errstate(over="ignore", invalid="ignore"):
                c = np.floor((p - self.anchor) / self.side)
            dims = np.asarray(self._dense.shape)
            ok = inbox & np.all((c >= 0) & (c < dims), axis=1)
            c = np.where(ok[:, None], c, 0).astype(np.int64)
            return ok & self._dense[tuple(c.T)]
        key = self._keys_of.keys_of(p)
        pos = np.minimum(np.searchsorted(self._keys, key), self._keys.size - 1)
        return inbox & (self._keys[pos] == key)

    def stratified(self, rng: np.random.Generator, batch: int) -> np.ndarray:
        """About `batch` centres, one uniform point in each cell of a grid over the box, kept where supported.

        The grid is the one a grid of `batch` cells over the whole box would be, with cells of the same size:
        side s with (supported volume) / s^d = batch, axes narrower than s taking one cell. Only the grid
        cells meeting the support are visited. Returned in grid order (neighbours together).
        """
        d = self.d
        span = self.hi - self.lo
        V = self.total
        active = span > 0
        s = np.inf
        for _ in range(d + 1):
            if not active.any():
                break
            thin = float(np.prod(span[~active]))
            s = (V / (batch * thin)) ** (1.0 / active.sum())
            now = active & (span >= s)
            if np.array_equal(now, active):
                break
            active = now
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            n_axis = np.maximum(1.0, np.round(span / s))
        # the grid tiles the box exactly (as many cells per axis as fit); along an axis of the box so long that
        # it would need more than 2^40 cells (a stray particle at 1e300), cells of side s from a typical particle
        far = ~np.isfinite(n_axis) | (n_axis > 2.0 ** 40)
        n_axis = np.where(far, 1.0, n_axis)
        start = np.where(far, self.anchor, self.lo)
        step = np.where(far, s, span / n_axis)
        flat = ~(step > 0)
        safe = np.where(flat, 1.0, step)
        step = np.where(flat, 0.0, step)
        if not far.any() and float(np.prod(n_axis)) <= 4.0 * batch:
            # the support fills most of the box (a compact specimen): every cell of the grid, then the test
            if self._dense is not None and self._k is not None:
                u = rng.random((int(np.prod(n_axis)), d))
                return self._k.jittered_grid(n_axis.astype(np.int64), start, step, u, self.lo, self.hi, self.anchor,
                                             self.side, self._dense_flat, self._dense_dims)
            grid = np.stack(np.meshgrid(*[np.arange(int(k)) for k in n_axis], indexing="ij"), -1).reshape(-1, d)
            pts = start + (grid + rng.random(grid.shape)) * step
            return pts[self.contains(pts)]
        # the grid cells meeting each supported cell
        i0 = np.floor((self.cell_lo - start) / safe)
        i1 = np.maximum(np.ceil((self.cell_hi - start) / safe) - 1, i0)
        bottom = np.where(far, -np.inf, 0.0)
        top = np.where(far, np.inf, n_axis - 1)
        i0 = np.where(flat, 0.0, np.clip(i0, bottom, top)).astype(np.int64)
        i1 = np.where(flat, 0.0, np.clip(i1, bottom, top)).astype(np.int64)
        width = i1 - i0 + 1
        cnt = np.prod(width, axis=1)
        total = int(cnt.sum())
        if total == 0:
            return np.empty((0, d))
        cell = np.repeat(np.arange(cnt.size), cnt)
        local = np.arange(total) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        idx = np.empty((total, d), dtype=np.int64)
        for a in range(d - 1, -1, -1):
            w = width[cell, a]
            idx[:, a] = i0[cell, a] + local % w
            local //= w
        idx = _unique_rows(idx)
        pts = start + (idx + rng.random(idx.shape)) * step
        return pts[self.contains(pts)]

    def uniform(self, rng: np.random.Generator, batch: int) -> np.ndarray:
        """`batch` independent uniform points over the supported part of the box (sorted by cell)."""
        cum = self.__dict__.get("_cum")
        if cum is None:  # (once: every refill round draws from it)
            cum = self._cum = np.cumsum(self.volume)
        if self._k is not None:  # the same numbers in one compiled pass (the same draws, in the same order)
            u = rng.random(batch)
            return self._k.uniform_points(cum, u, rng.random((batch, self.d)), self.cell_lo, self.cell_hi)
        c = np.sort(np.minimum(np.searchsorted(cum, rng.random(batch) * cum[-1], side="right"), cum.size - 1))
        lo = self.cell_lo[c]
        return lo + rng.random((batch, self.d)) * (self.cell_hi[c] - lo)


def _unique_rows(a: np.ndarray) -> np.ndarray:
    """Distinct rows of an int64 array, in sorted order (packed into one key when the ranges allow)."""
    if a.shape[0] == 0:
        return a
    lo = a.min(axis=0)
    rng = a.max(axis=0) - lo + 1
    if float(np.prod(rng.astype(float))) < 2.0 ** 62:
        key = a[:, 0] - lo[0]
        for k in range(1, a.shape[1]):
            key = key * rng[k] + (a[:, k] - lo[k])
        _, first = np.unique(key, return_index=True)
        return a[first]
    return np.unique(a, axis=0)


class _KeySet:
    """The vertex sets of simplices seen so far (`_canonical`'s int64 keys, n^(d+1) < 2^62) in a compiled hash set:
    `insert` says which simplices of a batch are new (not seen, nor earlier in the batch: np.unique's first
    occurrences) in one pass, instead of sorting everything taken so far again each round."""

    def __init__(self, kernels, n: int, expected: int):
        self._k, self.n = kernels, int(n)
        self.table = np.full(1 << max(6, int(math.ceil(math.log2(2 * max(expected, 1))))), -1, dtype=np.int64)
        self.size = 0

    def insert(self, s: np.ndarray) -> np.ndarray:
        self.table, fresh, added = self._k.keyset_add(self.table, np.ascontiguousarray(s, dtype=np.int64), self.n,
                                                      self.size)
        self.size += int(added)
        return fresh


def _canonical(s: np.ndarray, n: int) -> np.ndarray:
    """One key per simplex for duplicate tests: sorted vertex indices packed into an int64 when n^(d+1) fits,
    else the sorted rows viewed as one opaque byte string each."""
    srt = np.sort(s, axis=1).astype(np.int64)
    d1 = srt.shape[1]
    if float(n) ** d1 < 2.0 ** 62:
        key = srt[:, 0].copy()
        for k in range(1, d1):
            key = key * n + srt[:, k]
        return key
    return np.ascontiguousarray(srt).view(np.dtype((np.void, 8 * d1))).ravel()


def sample_simplices(
    x: np.ndarray,
    radii: np.ndarray,
    edge_length: float,
    count: int,
    *,
    seed: SeedLike = None,
    region=None,
    exclude: Optional[np.ndarray] = None,
    radius_quantile: float = 0.0,
    prefer_large: float = 0.0,
    min_quality: float = 0.6,
    snap_tolerance: float = 0.3,
    avoid: Optional[np.ndarray] = None,
    max_rounds: int = 60,
    stratified: bool = True,
    warn: bool = True,
) -> np.ndarray:
    """Random near-equilateral reference simplices attached to particles (method.md sec. 5).

    Parameters
    ----------
    x : (N, d) particle centres; radii : (N,) radii, finite and positive.
    edge_length : requested edge length (the resolution knob: 4-6 mean diameters resolve a band).
    count : number of simplices wanted (a whole number).
    seed : int or Generator, for reproducible samples.
    region : Box or Polygon (or anything with `contains`): all vertices must lie inside it.
    exclude : (N,) bool, particles that may not be vertices (e.g. rattlers, `rattler_mask`).
    radius_quantile : only particles with radius at or above this quantile may be vertices.
    prefer_large : weight in [0, inf): each vertex snaps to the candidate among its 4
        nearest minimizing distance/edge - prefer_large * radius/max_radius.
    min_quality : reject simplices below this quality (1 = equilateral).
    snap_tolerance : reject if a vertex had to move more than this fraction of the edge.
    avoid : (K, d+1) simplices to treat as already taken (no duplicates of them are returned).
    max_rounds : at most this many rounds of proposals (each at most 32 per eligible particle); sampling also
        ends when a round finds almost only simplices already drawn (`SATURATED_SHARE`).
    stratified : the first round's centres are jittered-grid (one uniform point per cell of a grid
        over the sampling box) rather than independent uniform points: still random and
        overlapping, but every part of the region gets its share, which lowers the variance of
        region means when the field is localized (a band); later rounds (refills) are uniform.

    Returns
    -------
    (M, d+1) int64 particle indices, M <= count, positively oriented, no two
    simplices sharing the same vertex set, in random order (any first k are a random subset).
    Warns if fewer than `count` were found, saying why.
    """
    x = np.ascontiguousarray(x, dtype=float)  # (a copy only of a strided view, e.g. x[:, :2] of a 3D frame)
    if x.ndim != 2 or x.shape[1] not in (2, 3):
        raise ValueError(f"positions must have shape (N, 2) or (N, 3), got {x.shape}")
    n, d = x.shape
    # the input checks and the particles' box in one compiled pass where the kernels are loaded (or worth it)
    kern = numba_kernels(n + (d + 1) * 1.25 * _count_or_zero(count))
    screened = None
    r_arr = np.asarray(radii)
    if kern is not None and r_arr.shape == (n,) and r_arr.dtype == np.float64 and n > 0:
        screened = kern.screen(x, np.ascontiguousarray(r_arr))
    if screened is not None and screened[3]:
        radii = r_arr
    else:
        radii = _check_radii(radii, n)
    if not (np.isfinite(edge_length) and edge_length > 0):
        raise ValueError(f"edge_length must be positive, got {edge_length}")
    count = _whole_count(count)
    if count < 0:
        raise ValueError(f"count must be >= 0, got {count}")
    if not (np.isfinite(snap_tolerance) and snap_tolerance > 0):
        raise ValueError(f"snap_tolerance must be positive, got {snap_tolerance}")
    if not np.isfinite(min_quality):
        raise ValueError(f"min_quality must be finite, got {min_quality}")
    max_rounds = _whole_count(max_rounds, "max_rounds")
    if not (screened[2] if screened is not None else np.isfinite(x).all()):
        bad = np.flatnonzero(~np.isfinite(x).all(axis=1))
        raise ValueError(f"non-finite positions for particle indices {bad[:10].tolist()}")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)

    ok = eligible_particles(radii, exclude=exclude, radius_quantile=radius_quantile)
    if region is not None:
        ok &= region.contains(x)
    cand = np.flatnonzero(ok)
    empty = np.empty((0, d + 1), dtype=np.int64)
    if cand.size < d + 1 or count == 0:
        if warn and count > 0:
            warnings.warn(f"sample_simplices: only {cand.size} eligible particles, no simplex possible", RuntimeWarning)
        return empty
    if screened is not None and cand.size == n:
        blo, bhi = screened[0], screened[1]  # (all finite: what column_bounds(x) gives)
    else:
        blo, bhi = column_bounds(x, None if cand.size == n else cand)
    lo, hi = blo.copy(), bhi.copy()
    if region is not None and hasattr(region, "bounds"):
        rlo, rhi = (np.asarray(b, dtype=float) for b in region.bounds)
        k = min(rlo.size, d)  # a 2D box over 3D points bounds x and y only
        lo[:k] = np.maximum(lo[:k], rlo[:k])
        hi[:k] = np.minimum(hi[:k], rhi[:k])
    span = hi - lo
    if min_quality > 0 and np.any(span < 1e-9 * edge_length):
        if warn:
            a = int(np.argmin(span))
            warnings.warn(
                f"sample_simplices: the {cand.size} eligible particles are flat (they span {span[a]:g} along "
                f"axis {a}, the edge is {edge_length:g}): no simplex of quality >= {min_quality:g} exists",
                RuntimeWarning)
        return empty

    template, circumradius = _template(d, float(edge_length))
    snap = snap_tolerance * edge_length
    reach = circumradius + snap  # circumradius + snap distance
    coarse = grid_dims(blo, bhi, reach, limit=max(4 * cand.size, 1 << 16))
    k_near = 1 if prefer_large <= 0 else min(4, cand.size)
    # lazy: the candidates are sorted into the snap cells only where a proposal's vertices come near
    index = SnapIndex(x, cand, snap, lo=blo, hi=bhi, mark=None if coarse is None else (reach, coarse),
                      work=cand.size + (d + 1) * 1.25 * count, lazy=(d + 1) * 1.25 * count if k_near == 1 else 0.0,
                      every_row=cand.size == n)
    support = _Support(x, cand, blo, bhi, reach, lo, hi, coarse, index.marked, kernels=index.kernels)
    score_radius = radii / radii[cand].max() if k_near > 1 else None

    avoid = np.empty((0, d + 1), dtype=np.int64) if avoid is None else np.asarray(avoid, dtype=np.int64)
    n_avoid = avoid.shape[0]
    # the vertex sets drawn so far (and avoided): a compiled hash set of packed keys, else sorted keys
    seen = _KeySet(index.kernels, n, n_avoid + 2 * count + 64) if index.compiled and float(n) ** (d + 1) < 2.0 ** 62 \
        else None
    if seen is not None:
        seen.insert(avoid)
    else:
        taken = _canonical(avoid, n)
    cap = max(4096, 32 * cand.size)
    chosen = []
    have = 0
    rounds = 0
    dry = 0  # consecutive rounds without a fresh simplex
    why = ""
    while rounds < max_rounds and have < count and support.total > 0:
        need = count - have
        # first round: in a dense packing about 85 % of the candidates pass (the rest reach past the
        # boundary); refills: whatever is missing, twice over
        batch = min(int(need * (2.0 if rounds else 1.25)) + 32, cap)
        centres = support.stratified(rng, batch) if (stratified and rounds == 0) else support.uniform(rng, batch)
        rounds += 1
        B = centres.shape[0]
        if B == 0:
            dry += 1
            if dry >= 2:
                break
            continue
        if index.compiled:  # the whole proposal in one compiled pass
            # `_random_turns`' draws (3D: the normal quaternions, divided by their norm in the kernel)
            turns = rng.normal(size=(B, 4)) if d == 3 else _random_turns(rng, B, d)
            order = rng.permutation(B)  # proposed in grid order (neighbours together), used in random order
            s = index.propose(centres, turns, template, min_quality, k=k_near, score_radius=score_radius,
                              edge=edge_length, prefer=prefer_large, raw=d == 3, order=order)
        else:
            turns = _random_turns(rng, B, d)
            order = rng.permutation(B)
            ideal = centres[:, None, :] + np.matmul(_rotations(turns, d), template.T).transpose(0, 2, 1)
            nbr, _ = index.query(ideal.reshape(-1, d), k=k_near, score_radius=score_radius, edge=edge_length,
                                 prefer=prefer_large)
            nbr = nbr.reshape(B, d + 1)[order]
            s = nbr[np.all(nbr >= 0, axis=1)]
            srt = np.sort(s, axis=1)
            s = s[np.all(srt[:, 1:] != srt[:, :-1], axis=1)]
            if s.shape[0]:
                q = simplex_quality(x, s)
                flip = q < 0
                s[flip, 1], s[flip, 2] = s[flip, 2].copy(), s[flip, 1].copy()
                s = s[np.abs(q) >= min_quality]
        accepted = s.shape[0]
        if accepted and seen is not None:
            # drop duplicates, within the batch and against what is taken (first occurrence wins); the fresh
            # ones beyond `need` enter the set too, but then the sampling ends
            fresh = seen.insert(s)
            n_fresh = int(fresh.sum())
            s = s[fresh][:need]
            chosen.append(s)
            have += s.shape[0]
        elif accepted:
            # drop duplicates, within the batch and against what is taken (first occurrence wins)
            allc = np.concatenate([taken, _canonical(s, n)])
            _, first = np.unique(allc, return_index=True)
            fresh = np.zeros(allc.shape[0], dtype=bool)
            fresh[first] = True
            fresh = fresh[taken.shape[0]:]
            n_fresh = int(fresh.sum())
            s = s[fresh][:need]
            chosen.append(s)
            taken = np.concatenate([taken, _canonical(s, n)])
            have += s.shape[0]
        else:
            n_fresh = 0
        dry = dry + 1 if n_fresh == 0 else 0
        if dry >= 2:
            why = "; two rounds in a row found no new simplex"
            break
        if rounds > 1 and have < count and n_fresh < SATURATED_SHARE * accepted:
            why = (f"; the particles support hardly any other simplex of this edge ({accepted - n_fresh} of "
                   f"{accepted} in the last round were drawn already)")
            break
    out = np.concatenate(chosen) if chosen else empty
    if warn and out.shape[0] < count:
        hint = why
        if out.shape[0] == 0:
            t, shape = _flatness(x[cand])
            if shape:
                hint = f"; the eligible particles lie on {shape} (thickness {t:.3g}): every simplex is flat"
        warnings.warn(
            f"sample_simplices: found {out.shape[0]} of {count} simplices of edge {edge_length:g} "
            f"({cand.size} eligible particles, {n_avoid} avoided) in {rounds} rounds{hint}; the region may be "
            "too small or the edge too short for the particle spacing",
            RuntimeWarning,
        )
    return out.astype(np.int64)


def delaunay_simplices(x: np.ndarray, *, positive: bool = True) -> np.ndarray:
    """Delaunay simplices of all centres (scipy.spatial.Delaunay): the extreme small baseline (sec. 5).

    Returned positively oriented; slivers are kept (the kinematics flags them degenerate). Points that
    cannot be triangulated (all on a line, or in 3D all in a plane) are a ValueError saying so.
    """
    x = np.asarray(x, dtype=float)
    if x.ndim != 2 or x.shape[1] not in (2, 3):
        raise ValueError(f"positions must have shape (N, 2) or (N, 3), got {x.shape}")
    if x.shape[0] < x.shape[1] + 1:
        raise ValueError(f"Delaunay needs at least {x.shape[1] + 1} points, got {x.shape[0]}")
    bad = np.flatnonzero(~np.isfinite(x).all(axis=1))
    if bad.size:
        raise ValueError(f"delaunay_simplices: non-finite positions for particle indices {bad[:10].tolist()}")
    from scipy.spatial import Delaunay, QhullError  # here: importing scipy.spatial costs a worker ~0.1 s

    try:
        s = Delaunay(x).simplices.astype(np.int64)
    except QhullError:
        t, shape = _flatness(x)
        where = f"lie on {shape} (thickness {t:.3g})" if shape else f"are nearly flat (thickness {t:.3g})"
        raise ValueError(f"delaunay_simplices: the {x.shape[0]} points {where}: no {x.shape[1]}D triangulation "
                         "exists") from None
    if positive:
        q = simplex_quality(x, s)
        flip = q < 0
        s[flip, 1], s[flip, 2] = s[flip, 2].copy(), s[flip, 1].copy()
    return s


# the tilings of the material moved to reftri.core.tiling; these names stay importable from here
from reftri.core.tiling import material_tiling, material_tiling_simplices, tiling_measure  # noqa: E402,F401
