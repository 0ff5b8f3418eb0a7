"""The regression area mean: each cell's simplices fitted linearly in position and read at the cell's material
centroid (method.md sec. 5-6; README, "3D runs").

The area mean (`stats.area_summary`) gives cell c the weight W_c of its material and the plain mean of the
simplices centred in it, i.e. it reads the cell's field at the mean centroid of those simplices, ybar_c. A
simplex's vertices are particle centres, so its centroid stays about a quarter of its height inside the
outermost centres: in the cells along the specimen's surface ybar_c lies inward of where the cell's material
is, m_c (its centroid), by a fraction of a cell, while the field grows towards walls that the particles next to
them follow (the first layer gap deforms at 1.4-1.5 times the wall rate on the YADE cuboid). The regression
estimator of survey sampling, with the simplices' centroids as the auxiliary variable whose population mean
(m_c) is known, corrects that location to first order:

    est_c = Qbar_c + b_c . (m_c - ybar_c),   b_c = S_c^-1 cov_c(y, Q),   S_c = cov_c(y, y)

    est = sum_c W_c est_c / sum_c W_c                         (occupied cells, as the area mean)

Exact for a field linear inside each cell, the same as the area mean where m_c = ybar_c (interior cells, up to
the scatter of ybar_c), and linear in the simplices' values with weights

    w_i = W_c / (n_c sum W) (1 + (y_i - ybar_c) . S_c^-1 (m_c - ybar_c))           (sum over a cell: W_c / sum W)

so the particle-block standard error (`stats.ParticleBlocks.sem_columns`, any linear weights) applies as it is.
Cells with fewer than MIN_COUNT simplices, or whose centroids do not span d dimensions, keep the plain cell
mean. The simplices' own (stratified) standard error: sum_c s_c^2 sum_{i in c} w_i^2, s_c^2 the scatter about
the cell's mean (pooled for cells of one simplex): `area_summary`'s, with these weights (the same where the
centroids agree). Not about the fits: where a shear band crosses a cell its profile is no straight line, and the
fits' residuals gave intervals that held a band's smooth field in 40 % of the trials of
benchmarks/ci_coverage.py (about the cell means 85 %; in 3D the particle-block errors are the ones to use).

`tiling.material_moments` gives m_c (the same material as the cells' weights); `CellCentroids` carries it
between recomputations as `tiling.MaterialCells` carries the weights.
"""
from __future__ import annotations

from typing import Dict, List, Optional, Tuple

import numpy as np

from reftri.core.stats import CellGrid, Summary, _block_kernels, _t_quantile

#: a cell's fit needs at least this many simplices (d + 1 parameters; fewer: the plain cell mean)
MIN_COUNT = 8

_NUMBA = None


def _kernels(work: float):
    """The compiled kernel (`_regression_numba`) where numba is there and the work (simplices x columns) is worth
    it (`neighbours.COMPILED_MIN_WORK`, by size alone, as `stats._block_kernels`), else None: the array code."""
    global _NUMBA
    if _block_kernels(work) is None:
        return None
    if _NUMBA is None:
        from reftri.core import _regression_numba

        _NUMBA = _regression_numba
    return _NUMBA


def _sums(c: np.ndarray, X: np.ndarray, n_cells: int) -> np.ndarray:
    """Per-cell sums of the columns of X (n, k): (n_cells, k), one bincount."""
    k = X.shape[1]
    idx = (c[:, None] * k + np.arange(k)).ravel()
    return np.bincount(idx, weights=X.ravel(), minlength=n_cells * k).reshape(n_cells, k)


def _det(S: np.ndarray) -> np.ndarray:
    """Determinants of (C, d, d) matrices (d = 2, 3 written out; numpy's otherwise)."""
    d = S.shape[1]
    if d == 3:
        return (S[:, 0, 0] * (S[:, 1, 1] * S[:, 2, 2] - S[:, 1, 2] * S[:, 2, 1])
                - S[:, 0, 1] * (S[:, 1, 0] * S[:, 2, 2] - S[:, 1, 2] * S[:, 2, 0])
                + S[:, 0, 2] * (S[:, 1, 0] * S[:, 2, 1] - S[:, 1, 1] * S[:, 2, 0]))
    if d == 2:
        return S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] * S[:, 1, 0]
    return np.linalg.det(S)


def _cell_fits(cells: np.ndarray, y: np.ndarray, mbar: np.ndarray, n_cells: int):
    """Per cell: counts, dy = y - ybar (per simplex), S, g = S^-1 (m - ybar) (zero where the cell keeps its plain
    mean) and whether the cell's fit is used."""
    n, d = y.shape
    counts = np.bincount(cells, minlength=n_cells).astype(float)
    safe = np.maximum(counts, 1.0)[:, None]
    ybar = _sums(cells, y, n_cells) / safe
    dy = y - ybar[cells]
    S = (_sums(cells, (dy[:, :, None] * dy[:, None, :]).reshape(n, d * d), n_cells) / safe).reshape(n_cells, d, d)
    delta = mbar - ybar
    tr = np.einsum("cii->c", S)
    with np.errstate(invalid="ignore", over="ignore"):
        use = (counts >= MIN_COUNT) & np.all(np.isfinite(delta), axis=1) & (tr > 0)
        use &= np.abs(_det(S)) > 1e-9 * np.where(use, tr, 1.0) ** d
    g = np.zeros((n_cells, d))
    if use.any():
        g[use] = np.linalg.solve(S[use], delta[use][:, :, None])[:, :, 0]
    return counts, dy, S, g, use


def _padded(cells: np.ndarray, cell_weight: np.ndarray, centroids: np.ndarray, d: int):
    n_cells = max(int(cells.max()) + 1, len(cell_weight))
    W = np.zeros(n_cells)
    W[:len(cell_weight)] = cell_weight
    M = np.full((n_cells, d), np.nan)
    k = min(n_cells, len(centroids))
    M[:k] = np.asarray(centroids, dtype=float)[:k]
    return n_cells, W, M


def _weights(cells: np.ndarray, W: np.ndarray, counts: np.ndarray, dy: np.ndarray, g: np.ndarray) -> np.ndarray:
    sw = float(W[counts > 0].sum())
    if not sw > 0:
        return np.zeros(cells.size)
    return W[cells] / (sw * counts[cells]) * (1.0 + np.einsum("ij,ij->i", dy, g[cells]))


def regression_weights(cells: np.ndarray, y: np.ndarray, cell_weight: np.ndarray, centroids: np.ndarray
                       ) -> np.ndarray:
    """The weights w_i of the regression area mean (module docstring) of simplices in `cells` centred at `y`.

    `cell_weight` (n_cells,): the cells' material W_c; `centroids` (n_cells, d): the cells' material centroids
    m_c (NaN: the cell keeps its plain mean). Cells without simplices are left out and the rest renormalized, as
    in the area mean. Sum of the weights: 1 (0 when no cell holds both simplices and material).
    """
    c = np.asarray(cells, dtype=np.int64).ravel()
    y = np.asarray(y, dtype=float)
    if c.size == 0:
        return np.zeros(0)
    n_cells, W, M = _padded(c, np.asarray(cell_weight, dtype=float), centroids, y.shape[1])
    kern = _kernels(c.size * (y.shape[1] + 1))
    if kern is not None:
        return kern.regression_fit(c, np.ascontiguousarray(y), np.zeros((c.size, 0)), W, M, float(MIN_COUNT))[0]
    counts, dy, _, g, _ = _cell_fits(c, y, M, n_cells)
    return _weights(c, W, counts, dy, g)


def regression_summaries(values: np.ndarray, cells: np.ndarray, y: np.ndarray, cell_weight: np.ndarray,
                         centroids: np.ndarray, *, ci: float = 0.95) -> Tuple[List[Summary], np.ndarray, np.ndarray]:
    """The regression area mean of every column of `values` (n, Q): (summaries, weights, rows used).

    Rows with a non-finite value in any column are left out (invalid simplices are NaN in every quantity); a
    column NaN elsewhere too gets NaN. std: the plain standard deviation; sem: the regression's (module
    docstring); CI: mean +- t_{(1+ci)/2, n-1} sem. `weights` are those of the rows used (`rows`), for the
    particle-block errors.
    """
    V = np.asarray(values, dtype=float)
    n_all, Q = V.shape
    fin = np.isfinite(V)
    ok = fin.all(axis=1)
    rows = np.flatnonzero(ok)
    n = rows.size
    bad = (fin != ok[:, None]).any(axis=0)
    if n == 0:
        nan = Summary(0, n_all, np.nan, np.nan, np.nan, np.nan, np.nan, ci, "area")
        return [nan] * Q, np.zeros(0), rows
    c = np.asarray(cells, dtype=np.int64).ravel()[rows]
    yy = np.asarray(y, dtype=float)[rows]
    d = yy.shape[1]
    G = V[rows] if n < n_all else V
    n_cells, W, M = _padded(c, np.asarray(cell_weight, dtype=float), centroids, d)
    kern = _kernels(n * (d + Q))
    if kern is not None:  # the same estimator in a few compiled passes (the same numbers to rounding)
        w, mean, std, sem = kern.regression_fit(c, np.ascontiguousarray(yy), np.ascontiguousarray(G), W, M,
                                                float(MIN_COUNT))
    else:
        w, mean, std, sem = _array_summaries(c, yy, G, W, M, n_cells)
    h = _t_quantile(0.5 + ci / 2.0, n - 1) * sem if n > 1 else np.full(Q, np.nan)
    out = []
    for q in range(Q):
        if bad[q]:
            out.append(Summary(n, n_all - n, np.nan, np.nan, np.nan, np.nan, np.nan, ci, "area"))
        else:
            out.append(Summary(n, n_all - n, float(mean[q]), float(std[q]), float(sem[q]), float(mean[q] - h[q]),
                               float(mean[q] + h[q]), ci, "area"))
    return out, w, rows


def _array_summaries(c: np.ndarray, yy: np.ndarray, G: np.ndarray, W: np.ndarray, M: np.ndarray, n_cells: int):
    """(weights, mean, std, sem) of `regression_summaries` by array code (`_regression_numba.regression_fit`)."""
    n, Q = G.shape
    counts, dy, _, g, _ = _cell_fits(c, yy, M, n_cells)
    w = _weights(c, W, counts, dy, g)
    # einsum, not @: a BLAS gemv starts OpenBLAS's threads, which spin the other core (stats.summarize_columns)
    mean = np.einsum("i,iq->q", w, G) if w.sum() > 0 else np.full(Q, np.nan)
    std = G.std(axis=0, ddof=1) if n > 1 else np.full(Q, np.nan)
    safe = np.maximum(counts, 1.0)[:, None]
    # the scatter about the cell means, as the area mean's stratified error (not about the fits: where a band
    # crosses a cell its profile is no straight line, and the fit's residuals made the interval cover a
    # band's smooth field in 40 % of the trials, benchmarks/ci_coverage.py)
    e = G - (_sums(c, G, n_cells) / safe)[c]
    dof = counts - 1
    ss = _sums(c, e * e, n_cells)
    good = dof > 0
    pooled = ss[good].sum(axis=0) / dof[good].sum() if good.any() else (std * std)
    # a cell of several simplices: its own variance, else the pooled one
    var_c = np.where(good[:, None], ss / np.maximum(dof, 1)[:, None], pooled[None, :])
    sem = np.sqrt(np.einsum("cq,c->q", var_c, _sums(c, (w * w)[:, None], n_cells)[:, 0])) if n > 1 else \
        np.full(Q, np.nan)
    return w, mean, std, sem


class CellCentroids:
    """The material centroid of each cell of a region's area-mean grid, computed with its weights.

    `centroids(name, grid, points, rmax, computed)`: (n_cells, d). Computed (`tiling.material_moments`) when
    `computed` (the step `tiling.MaterialCells` recomputed the region's weights) differs from the last one;
    in between, each centroid keeps its place as a fraction of its cell, so it follows the grid as the
    weights' fractions do (a grid that gained or lost a row takes the fraction of the old cell at the same
    place relative to the box). Sparse grids: NaN (the cells keep their plain means).
    """

    def __init__(self) -> None:
        self._cache: Dict[str, tuple] = {}

    def centroids(self, name: str, grid: CellGrid, points: np.ndarray, rmax: float,
                  computed: Optional[int]) -> np.ndarray:
        from reftri.core.tiling import material_moments

        d = np.asarray(points).shape[1]
        if grid.sparse:
            return np.full((grid.n_cells, d), np.nan)
        c = self._cache.get(name)
        coords = np.stack(np.unravel_index(np.arange(grid.n_cells), grid.shape), axis=1)
        size = np.where(grid.size > 1e-300, grid.size, 1.0)
        if c is None or c[0] != computed or c[1].sparse:
            mm = material_moments(grid, points, rmax)
            m = mm[1] if mm is not None else np.full((grid.n_cells, d), np.nan)
            frac = (m - (grid.lo + coords * grid.size)) / size
            self._cache[name] = (computed, grid, frac)
            return m
        old, frac = c[1], c[2]
        if old.shape != grid.shape:  # as MaterialCells: the old cell at the same place relative to the box
            centres = (coords + 0.5) / np.asarray(grid.shape)
            frac = frac[old.index(old.lo + centres * old.span)]
        return grid.lo + (coords + frac) * grid.size
