"""Tilings of the material: what the area (volume) means weigh their cells by (method.md sec. 6).

A boundary estimate such as D22 = -2 v_bc / H is an average over the specimen's area, voids included, so the
post-stratified means (`stats.area_summary`) weigh each cell by its area of material.

- `MaterialCells` (the Tracker's): the area (volume) of material in each cell, from a fine grid (side at most
  the largest radius) marking the cells that hold a centre, morphologically closed over gaps of about two
  largest radii (the Delaunay tiling below keeps edges up to two largest diameters) and counted per cell.
  Voids between particles are material; space farther than that from every centre, outside the specimen or
  in a large hole, is not. Cost: a few passes over a grid of 4-8 cells per particle (10^6 particles: 0.1 s
  in 2D, 0.15-0.2 s in 3D on the 2-core machine this was written on, under load), against a Delaunay tiling of
  all centres that took 1.3 s for 10^5 points in 2D and 4.6 s in 3D there: beyond any per-step budget at
  10^6. Weights are recomputed every `every` steps (the Tracker's `tiling_every`), at once when the particles
  change. Against the Delaunay tiling on the shipped LIGGGHTS biaxial dumps, a disk and a cylinder
  (tests/test_tiling.py): the material ends about half a fine cell beyond the outermost centres where the
  tiling ends at them, so cells on the specimen's edge weigh 2-4 % more; interior cells weigh their full
  area (the tiling's, which assigns whole triangles by centroid, scatter by +-3 %). On the default YADE
  biaxial run, the middle region's area mean of D22 with these weights is 1.001 (0.976-1.033 over 12
  frames) of the one with the tiling's, on the same triangles.
- `material_tiling`: the Delaunay simplices of the centres whose edges are all shorter than two largest
  diameters, with their centroids and signed areas (volumes): exact, and what `analysis.volumetric` uses.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional

import numpy as np

from reftri.core.neighbours import numba_kernels
from reftri.core.stats import CellGrid

#: the closing bridges gaps up to this many largest radii on each side of a fine cell
MATERIAL_REACH = 2.0


def material_tiling_simplices(x: np.ndarray, radii: np.ndarray, inside: Optional[np.ndarray] = None):
    """The simplices of `material_tiling`: (K, d+1) vertex indices, positively oriented, or None.

    Delaunay simplices of the centres whose vertices are all `inside` (default: all) and whose edges are
    all shorter than two largest diameters (neighbours, not the long chords and slivers of the convex
    hull). None when the centres cannot be triangulated (fewer than d + 1, or all in a plane in 3D).
    """
    x = np.asarray(x, dtype=float)
    d = x.shape[1]
    if x.shape[0] < d + 1:
        return None
    from scipy.spatial import Delaunay, QhullError  # here: importing scipy.spatial costs a worker ~0.1 s

    try:
        s = Delaunay(x).simplices.astype(np.int64)
    except QhullError:  #: flat or degenerate point sets (e.g. a 3D frame of coplanar centres)
        return None
    if inside is not None:
        s = s[np.asarray(inside, dtype=bool)[s].all(axis=1)]
    max_edge = 4.0 * float(np.max(radii))
    longest = np.zeros(s.shape[0])
    for i in range(d + 1):
        for j in range(i + 1, d + 1):
            longest = np.maximum(longest, np.linalg.norm(x[s[:, i]] - x[s[:, j]], axis=1))
    s = s[longest <= max_edge]
    flip = tiling_measure(x, s)[1] < 0
    s[flip, 1], s[flip, 2] = s[flip, 2].copy(), s[flip, 1].copy()
    return s


def tiling_measure(x: np.ndarray, s: np.ndarray):
    """Centroids and signed areas (volumes) of tiling simplices `s` at positions `x`.

    A tiling computed at an earlier step and carried by the particles stays a tiling of the same material
    as long as it does not fold (simplices of negative measure); the signed sum is the area (volume) of the
    carried outline. The tracker re-triangulates when the folded part exceeds 0.1 %.
    """
    x = np.asarray(x, dtype=float)
    v = [x[s[:, k]] for k in range(s.shape[1])]
    centroids = sum(v[1:], v[0]) / len(v)
    if x.shape[1] == 2:
        a, b = v[1] - v[0], v[2] - v[0]
        return centroids, 0.5 * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])
    return centroids, np.einsum("ij,ij->i", v[1] - v[0], np.cross(v[2] - v[0], v[3] - v[0])) / 6.0


def material_tiling(x: np.ndarray, radii: np.ndarray, inside: Optional[np.ndarray] = None):
    """Centroids and areas (volumes) of a tiling of the material (`material_tiling_simplices`).

    Voids between particles are part of the material's area; that is what a boundary measure such as
    H x W counts. (Weights of the post-stratified means, `stats.area_summary`.) None when the centres
    cannot be triangulated: the caller then weighs cells by their particle count.
    """
    s = material_tiling_simplices(x, radii, inside)
    if s is None:
        return None
    return tiling_measure(x, s)


# ------------------------------------------------------------------------------------------- material cells
def _dilate_numpy(g: np.ndarray, axis: int, radius: int, outside: bool) -> np.ndarray:
    """OR of g over +-radius cells along `axis`; cells beyond the grid count as `outside`."""
    out = g.copy()
    n = g.shape[axis]
    for k in range(1, radius + 1):
        a = [slice(None)] * g.ndim
        b = list(a)
        if k < n:
            a[axis], b[axis] = slice(k, None), slice(None, -k)
            out[tuple(a)] |= g[tuple(b)]
            out[tuple(b)] |= g[tuple(a)]
        if outside:
            e = [slice(None)] * g.ndim
            e[axis] = slice(max(n - k, 0), None)
            out[tuple(e)] = True
            e[axis] = slice(0, min(k, n))
            out[tuple(e)] = True
    return out


@dataclass
class _Box:
    """A block of grid cells whose material is computed on one fine grid."""

    c0: np.ndarray  #: first cell (coordinates) of the block
    n: np.ndarray  #: cells per axis


def _boxes(coords: np.ndarray) -> List[_Box]:
    """Blocks covering the listed cells of a sparse grid: split at gaps of more than two empty cells while a
    block is mostly empty (a stray particle far from the rest gets a block of its own)."""
    out: List[_Box] = []
    stack = [coords]
    while stack:
        c = stack.pop()
        lo, hi = c.min(axis=0), c.max(axis=0)
        n = hi - lo + 1
        if float(np.prod(n.astype(float))) <= 8.0 * c.shape[0] + 64:
            out.append(_Box(lo, n))
            continue
        best = None
        for a in range(c.shape[1]):
            u = np.unique(c[:, a])
            if u.size > 1:
                gaps = np.diff(u)
                j = int(np.argmax(gaps))
                if gaps[j] > 2 and (best is None or gaps[j] > best[0]):
                    best = (gaps[j], a, u[j])
        if best is None:  # mostly empty yet without a gap: one block all the same
            out.append(_Box(lo, n))
            continue
        _, a, cut = best
        left = c[:, a] <= cut
        stack += [c[left], c[~left]]
    return out


def _fine_grid(size: np.ndarray, n: np.ndarray, rmax: float, cap: int):
    """The fine grid over n coarse cells of `size` (0 along a flat axis): m fine cells per coarse cell, of side
    fs = size / m <= f (f = rmax, grown by 1.5 until the grid has at most `cap` cells or m is 1); the closing's
    reach R = round(MATERIAL_REACH rmax / fs) fine cells, the margin M = R + 1 and the grid's shape
    F = n m + 2 M (flat axes: m = 1, R = M = 0). Returns (m, fs, R, M, F)."""
    flat_axis = ~(size > 1e-300)
    f = float(rmax)
    while True:
        m = np.where(flat_axis, 1, np.maximum(1, np.ceil(size / f))).astype(np.int64)
        fs = size / m
        R = np.where(flat_axis, 0, np.maximum(1, np.round(MATERIAL_REACH * rmax / np.where(flat_axis, 1, fs))))
        R = R.astype(np.int64)
        M = R + np.where(flat_axis, 0, 1)
        F = n * m + 2 * M
        if float(np.prod(F.astype(float))) <= cap or np.all(m == 1):
            return m, fs, R, M, F
        f *= 1.5


def material_volumes(grid: CellGrid, points: np.ndarray, rmax: float, *, max_fine_cells: Optional[int] = None,
                     use_numba: Optional[bool] = None) -> np.ndarray:
    """Area (volume) of material in each cell of `grid` (aligned with `grid.weight`; see the module docstring).

    A fine grid of sides cell/m <= rmax over each block of cells (the whole grid, unless sparse), with a margin;
    occupied where it holds one of `points`; dilated by R = round(MATERIAL_REACH rmax / side) cells along each
    axis, then the complement dilated by R too (a closing with a box of half-side R): what is left is the
    material. A fine grid larger than `max_fine_cells` (default 16 per point, at least 2^20) is coarsened.
    """
    p = np.ascontiguousarray(points, dtype=float)
    d = p.shape[1]
    out = np.zeros(grid.n_cells)
    if p.shape[0] == 0 or not rmax > 0:
        return out
    cap = max(16 * p.shape[0], 1 << 20) if max_fine_cells is None else int(max_fine_cells)
    kern = numba_kernels(None if use_numba else p.shape[0]) if use_numba is not False else None
    if use_numba and kern is None:
        raise RuntimeError("use_numba=True but numba is not importable (Debian: apt-get install python3-numba)")
    if grid.sparse:
        listed = grid.coords_of_keys()
        boxes = _boxes(listed)
        coords = grid.coords(p)
    else:
        listed = None
        boxes = [_Box(np.zeros(d, dtype=np.int64), np.asarray(grid.shape, dtype=np.int64))]
        coords = None
    size = np.asarray(grid.size, dtype=float)
    flat_axis = ~(size > 1e-300)
    for box in boxes:
        m, fs, R, M, F = _fine_grid(size, box.n, rmax, cap)
        origin = grid.lo + box.c0 * size - M * fs
        if coords is None:
            q = p
        else:
            g = np.ceil(M / m).astype(np.int64)
            sel = np.all((coords >= box.c0 - g) & (coords <= box.c0 + box.n - 1 + g), axis=1)
            q = p[sel]
        fine_vol = float(np.prod(np.where(flat_axis, 1.0, fs)))
        counts = _closed_counts(q, origin, fs, F, R, M, m, box.n, kern)
        if listed is None:
            out[:] = counts.ravel() * fine_vol
        else:
            inside = np.all((listed >= box.c0) & (listed < box.c0 + box.n), axis=1)
            rel = listed[inside] - box.c0
            out[np.flatnonzero(inside)] = counts[tuple(rel.T)] * fine_vol
    return out


def _left_out(q: np.ndarray, origin, fs, F, R, M, m, cells, kern) -> np.ndarray:
    """The fine cells the closing leaves out (not material), as a bool array over the coarse cells' fine
    cells (shape cells * m), of the fine grid F around points q: the occupancy compiled where numba is (one
    pass over the points), the dilations numpy's OR of shifted bool arrays (3x faster here than a compiled
    running-window pass): the occupied cells dilated by R, then their complement dilated by R."""
    d = q.shape[1]
    with np.errstate(divide="ignore"):
        inv = np.where(fs > 1e-300, 1.0 / np.where(fs > 1e-300, fs, 1.0), 0.0)
    F = np.asarray(F, dtype=np.int64)
    if kern is not None:
        dims = np.ones(3, dtype=np.int64)
        dims[:d] = F
        o3, i3 = np.zeros(3), np.zeros(3)
        o3[:d], i3[:d] = origin, inv
        flat = np.zeros(int(np.prod(dims)), dtype=np.uint8)
        kern.occupancy(q, o3, i3, np.zeros(3, np.int64), dims, flat)
        occ = flat.view(bool).reshape(tuple(F))
    else:
        k = np.floor((q - origin) * inv).astype(np.int64)
        k = k[np.all((k >= 0) & (k < F), axis=1)]
        occ = np.zeros(tuple(F), dtype=bool)
        occ[tuple(k.T)] = True
    D = occ
    for a in range(d):
        if R[a] > 0:
            D = _dilate_numpy(D, a, int(R[a]), False)
    Z = ~D
    del D
    for a in range(d):
        if R[a] > 0:
            Z = _dilate_numpy(Z, a, int(R[a]), True)
    return Z[tuple(slice(M[a], M[a] + cells[a] * m[a]) for a in range(d))]


def _closed_counts(q: np.ndarray, origin, fs, F, R, M, m, cells, kern) -> np.ndarray:
    """Closed fine cells per coarse cell (array of shape `cells`) of the fine grid F around points q: the count
    subtracts the cells the closing leaves out (`_left_out`; few: space outside the specimen) from full cells."""
    d = q.shape[1]
    out = _left_out(q, origin, fs, F, R, M, m, cells, kern)
    # the fine cells left out per coarse cell: none at all (a specimen filling its box) is the common case; else
    # sums over each coarse cell's fine cells, axis by axis (whatever their number; np.nonzero of a strided
    # view walks every fine cell and then every one left out: 10^6 particles, 4.5 M fine cells in 2D, none
    # left out, 8.2 against 0.1 ms; 8.9 M in 3D, 30 % left out, 106 against 7 ms)
    if not out.any():
        n_out = np.zeros(int(np.prod(cells)), dtype=np.int64)
    else:
        split = []
        for a in range(d):
            split += [int(cells[a]), int(m[a])]
        n_out = out.view(np.uint8).reshape(split)
        for a in range(d):  # the first sum fits in a byte (at most m[0] ones): byte adds, the fastest
            n_out = np.add.reduce(n_out, axis=a + 1, dtype=np.uint8 if a == 0 and m[0] < 256 else np.int64)
        n_out = n_out.astype(np.int64).ravel()
    return (int(np.prod(m)) - n_out).reshape(tuple(cells))


def _same_place(old: CellGrid, shape) -> np.ndarray:
    """The cell of the dense grid `old` at the centre of each cell of a dense grid of `shape` over the same box,
    relative to it: old.index(old.lo + centres * old.span), centres = (coordinates + 1/2) / shape, axis by axis
    (a dense grid's cell number is its coordinates' np.ravel_multi_index, each coordinate clipped from its own
    axis): the same numbers without the (cells, d) arrays of every centre."""
    shape = np.asarray(shape, dtype=np.int64)
    d = shape.size
    # row k: the k-th centre along every axis (an axis with fewer cells repeats its last, never read)
    centres = np.minimum(np.arange(int(shape.max()))[:, None] + 0.5, shape - 0.5) / shape
    per = old.coords(old.lo + centres * old.span)
    flat = per[:shape[0], 0]
    for a in range(1, d):
        flat = (flat[:, None] * old.shape[a] + per[:shape[a], a][None, :]).ravel()
    return flat


class MaterialCells:
    """The Tracker's cell weights for the area means, per region, recomputed every `every` steps.

    `grid(name, points, cell, rmax, ids, step)`: the `CellGrid` over `points` (a region's particle centres) with
    each cell's area (volume) of material (`material_volumes`). In between recomputations each cell keeps its
    share of material, as a fraction of its current size: the grid follows the particles' bounding box, so
    a specimen that shortens carries its cells along (when the grid gains or loses a row, each new cell takes
    the share of the old cell at the same place relative to the box). Computed anew every `every` steps and
    when the particles (`ids`) change.
    """

    def __init__(self, every: int = 10):
        if int(every) < 1:
            raise ValueError(f"every must be >= 1, got {every}")
        self.every = int(every)
        self._cache: Dict[str, tuple] = {}
        self.computed: Dict[str, int] = {}  #: region -> step at which its weights were last computed

    def grid(self, name: str, points: np.ndarray, cell: float, rmax: float, *, ids: Optional[np.ndarray] = None,
             step: int = 0) -> CellGrid:
        g = CellGrid.geometry(points, cell)
        c = self._cache.get(name)
        if (c is not None and step - c[0] < self.every and not g.sparse and not c[1].sparse
                and (ids is None) == (c[2] is None) and (ids is None or np.array_equal(ids, c[2]))):
            old, fraction = c[1], c[3]
            if old.shape != g.shape:  # the same place relative to the bounding box
                fraction = fraction[_same_place(old, g.shape)]
        else:
            fraction = material_volumes(g, points, rmax) / g.cell_volume
            self._cache[name] = (step, g, None if ids is None else np.array(ids, copy=True), fraction)
            self.computed[name] = step
        return g.with_weight(fraction * g.cell_volume)


# --------------------------------------------------------------------------- material centroids (regression area mean)
def _closed_mask(q: np.ndarray, origin, fs, F, R, M, m, cells, kern) -> np.ndarray:
    """`_closed_counts`' material (the closed fine cells) as a bool array over the coarse cells' fine cells
    (shape cells * m): the same occupancy and closing, not counted."""
    return ~_left_out(q, origin, fs, F, R, M, m, cells, kern)


def material_moments(grid: CellGrid, points: np.ndarray, rmax: float, *, max_fine_cells: Optional[int] = None,
                     use_numba: Optional[bool] = None):
    """Volume and centroid of the material in each cell of a dense `grid`: ((n_cells,), (n_cells, d)).

    The material of `material_volumes` (the same fine grid and closing; its volumes to rounding), with the
    first moments of its fine cells: where in each cell the material sits. A cell with no material has a NaN
    centroid. Sparse grids: None (the regression area mean falls back to the cell means there).
    """
    p = np.ascontiguousarray(points, dtype=float)
    d = p.shape[1]
    if grid.sparse:
        return None
    vol = np.zeros(grid.n_cells)
    cen = np.full((grid.n_cells, d), np.nan)
    if p.shape[0] == 0 or not rmax > 0:
        return vol, cen
    cap = max(16 * p.shape[0], 1 << 20) if max_fine_cells is None else int(max_fine_cells)
    kern = numba_kernels(None if use_numba else p.shape[0]) if use_numba is not False else None
    size = np.asarray(grid.size, dtype=float)
    cells = np.asarray(grid.shape, dtype=np.int64)
    flat_axis = ~(size > 1e-300)
    m, fs, R, M, F = _fine_grid(size, cells, rmax, cap)
    origin = grid.lo - M * fs
    mat = _closed_mask(p, origin, fs, F, R, M, m, cells, kern)
    # per coarse cell, by sums over its fine cells (no index arrays: at 10^6 spheres the fine grid has ~16 M
    # cells, and np.nonzero's three index arrays cost 1.5 s and 0.4 GB): the material's fine cells counted,
    # and along each axis a the sum of their fine index j inside the coarse cell k (integers, exact)
    blocks = mat.reshape(tuple(x for a in range(d) for x in (int(cells[a]), int(m[a]))))
    fine_axes = tuple(2 * a + 1 for a in range(d))
    n = None
    first = []
    for a in range(d):
        # (cells..., with the fine axis j of axis a after k_a: at position a + 1)
        along = blocks.sum(axis=tuple(b for b in fine_axes if b != 2 * a + 1), dtype=np.int64)
        if n is None:
            n = along.sum(axis=a + 1)
        j = np.arange(int(m[a]), dtype=np.int64).reshape([-1 if b == a + 1 else 1 for b in range(along.ndim)])
        first.append((along * j).sum(axis=a + 1))
    n = n.reshape(-1).astype(float)
    fine_vol = float(np.prod(np.where(flat_axis, 1.0, fs)))
    vol[:] = n * fine_vol
    coords = np.unravel_index(np.arange(grid.n_cells), tuple(cells))
    with np.errstate(invalid="ignore", divide="ignore"):
        for a in range(d):
            # the centroid lo + (k m + j + 1/2) fs, j averaged over the material's fine cells
            jbar = first[a].reshape(-1) / np.where(n > 0, n, 1.0)
            cen[:, a] = np.where(n > 0, grid.lo[a] + (coords[a] * m[a] + jbar + 0.5) * fs[a], np.nan)
    return vol, cen
