"""Statistics of one output step over its regions (method.md sec. 4): structured, without file names.

For every region ('all' and the configured ones) and quantity: the plain mean over the simplices whose
centroid is inside, with std, standard error and CI (`reftri.core.stats.summarize_columns`); the
post-stratified area mean (cells of `area_cell` edge lengths weighted by their area of material); and the
gdot_max-weighted mean directions of the two conjugate shear families (paper fig. 10, 2D); and, for the
quantities linear in L (L.., D.., W.. components, tr_L), the particle-block standard error of both means
(`reftri.core.stats.particle_block_sem`: the particles, in blocks of one cell, as the units; written as the
``block_sem``, ``block_ci_lo``, ``block_ci_hi`` columns beside the plain and stratified ones).
`reftri.io.schema.stats_row` turns a step's statistics into a stats.csv row.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Callable, Dict, List, Mapping, Optional, Tuple

import numpy as np

from reftri.core.kinematics import SimplexFields
from reftri.core.regression_mean import regression_summaries, regression_weights
from reftri.core.stats import (CellGrid, ParticleBlocks, Summary, _Strata, _summarize_rows, _summary, area_summary,
                               conjugate_direction_means, summarize, summarize_columns)

#: fewer valid simplices than this in a region: its confidence interval is not to be trusted (and is NaN below 2)
MIN_SIMPLICES_FOR_CI = 10


@dataclass
class RegionStatistics:
    """The statistics of one region at one step."""

    n: int  #: simplices whose centroid is inside (valid or not)
    plain: Dict[str, Summary]  #: quantity -> plain mean over the simplices
    area: Optional[Dict[str, Summary]]  #: quantity -> area mean (None when area_cell is 0)
    directions: Optional[Dict[str, float]]  #: conjugate direction means (2D), keys of conjugate_direction_means
    n_valid: int = 0  #: valid simplices inside
    #: quantity -> the plain mean with its particle-block standard error and CI (method 'block'), linear quantities
    plain_block: Optional[Dict[str, Summary]] = None
    #: quantity -> the area mean with its particle-block standard error and CI
    area_block: Optional[Dict[str, Summary]] = None


def linear_component(name: str, d: int) -> Optional[np.ndarray]:
    """The (d, d) matrix A with Q = sum_ij A_ij L_ij for a quantity linear in L, else None (gdot_max, integrals)."""
    A = _linear_component(name, d)
    return None if A is None else A.copy()


@lru_cache(maxsize=256)
def _linear_component(name: str, d: int) -> Optional[np.ndarray]:
    """`linear_component`, made once per name (region_statistics asks every step; the result is only read)."""
    if name == "tr_L":
        return np.eye(d)
    if len(name) == 3 and name[0] in "LDW" and name[1:].isdigit():
        i, j = int(name[1]) - 1, int(name[2]) - 1
        if not (0 <= i < d and 0 <= j < d):
            return None
        A = np.zeros((d, d))
        A[i, j] += 1.0 if name[0] == "L" else 0.5
        if name[0] == "D":
            A[j, i] += 0.5
        elif name[0] == "W":
            A[j, i] -= 0.5
        return A
    return None


@lru_cache(maxsize=64)
def _components(names: Tuple[str, ...], d: int) -> np.ndarray:
    """The (Q, d, d) matrices of linear quantities (`linear_component`), stacked once per set of names (read
    only)."""
    A = np.stack([_linear_component(q, d) for q in names])
    A.flags.writeable = False
    return A


def _block_summaries(blocks: ParticleBlocks, rows: np.ndarray, V: np.ndarray, plain: List[Summary],
                     area: Optional[List[Summary]], components: np.ndarray, cells: Optional[np.ndarray],
                     cell_weight: Optional[np.ndarray], ci: float,
                     strata: Optional[_Strata] = None,
                     area_weights: Optional[Callable[[np.ndarray], np.ndarray]] = None
                     ) -> Tuple[List[Summary], Optional[List[Summary]]]:
    """The plain and area means of one region's linear quantities (rows of the (k, n) array V) with their
    particle-block errors.

    The simplices that count are those valid in every column (invalid simplices are NaN in all of them);
    a column NaN elsewhere too is left out (its block summaries are NaN). `strata`: the area mean's cells as
    `summarize_columns` numbered them, when its simplices are these (every column finite on the same ones).
    `area_weights(ok)`: the area mean's weights of the simplices `ok` (a mask) when they are not W_c / (n_c sum W)
    (the regression area mean).
    """
    n_all = V.shape[1]
    if strata is not None:
        ok = strata.rows
        bad = [False] * V.shape[0]
    else:
        fin = np.isfinite(V)
        ok = fin.all(axis=0)
        bad = (fin != ok).any(axis=1).tolist()
    n = int(np.count_nonzero(ok))
    r = rows if n == n_all else rows[ok]

    def summaries(means: List[float], errs, nan_sem: bool = False) -> List[Summary]:
        out = []
        for j, (m, e) in enumerate(zip(means, errs)):
            lo, hi = e.interval(m, ci) if not bad[j] else (np.nan, np.nan)
            out.append(_summary((n, n_all - n, m, plain[j].std, np.nan if bad[j] else e.sem, lo, hi, ci, "block")))
        return out

    pb = summaries([p.mean for p in plain], blocks.sem_columns(r, np.full(n, 1.0 / max(n, 1)), components))
    if area is None or cells is None:
        return pb, None
    if strata is not None:
        inv, cnt, W, total = strata.cell, strata.count, strata.weight, strata.total
    else:
        c = np.asarray(cells, dtype=np.int64)[ok]
        # np.unique(c, return_inverse=True, return_counts=True) of cell numbers, by counting (no sort)
        counts = np.bincount(c) if c.size else np.zeros(0, dtype=np.int64)
        u = np.flatnonzero(counts)
        remap = np.zeros(counts.size, dtype=np.int64)
        remap[u] = np.arange(u.size)
        inv, cnt = remap[c], counts[u]
        W = np.ones(u.size) if cell_weight is None else np.asarray(cell_weight, dtype=float)[u]
        total = W.sum()
    if not (n and total > 0):
        nan = [Summary(n, int(n_all - n), a.mean, p.std, np.nan, np.nan, np.nan, ci, "block")
               for a, p in zip(area, plain)]
        return pb, nan
    inv = inv.ravel()
    a = (W / total)[inv] / cnt[inv] if area_weights is None else area_weights(ok)
    return pb, summaries([x.mean for x in area], blocks.sem_columns(r, a, components, strata=inv))


def region_statistics(
    values: Mapping[str, np.ndarray],
    centroids: np.ndarray,
    fields: SimplexFields,
    regions: Mapping[str, Optional[object]],
    *,
    ci: float,
    ci_method: str,
    cell_size: Optional[float],
    points: np.ndarray,
    tiling: Optional[Callable[[], Tuple[Optional[np.ndarray], Optional[np.ndarray]]]] = None,
    cell_grid: Optional[Callable[[str, np.ndarray], CellGrid]] = None,
    velocities: Optional[np.ndarray] = None,
    simplices: Optional[np.ndarray] = None,
    block_size: Optional[float] = None,
    grid_points: Optional[np.ndarray] = None,
    same_block: Optional[np.ndarray] = None,
    cell_centroids: Optional[Callable[[str, CellGrid, np.ndarray], np.ndarray]] = None,
) -> Dict[str, RegionStatistics]:
    """Statistics of every region.

    `values`: quantity -> per-simplex values (NaN where invalid); `regions`: name -> resolved region (None:
    the whole specimen); `cell_size`: side of the area means' cells (None: no area means). The cells' weights:
    `cell_grid(region name, the region's particle centres)` gives the weighted `CellGrid` (the Tracker's,
    `tiling.MaterialCells`); or `tiling()` gives (centroids, areas) of a tiling of all centres, called at most
    once, or (None, None) (cells then weigh by particle count).
    With `velocities` and `simplices` (the (N, d) velocities and (M, d+1) vertex rows the simplices' L came
    from) and `block_size` (the side of the smooth field's cells and of the particle blocks), the linear
    quantities also get their particle-block errors.
    In a periodic cell `points` hold the particles and the image copies the simplices use: `grid_points` (the
    particles wrapped into the cell) are what the area means' cells cover, and `same_block` maps each point to
    the particle whose block it shares (an image moves with its particle's non-affine motion).
    `cell_centroids(region name, grid, the region's particle centres)`: the cells' material centroids; with it
    the area means are the regression area means (`regression_mean`: each cell's fit read at its centroid).
    """
    out: Dict[str, RegionStatistics] = {}
    names: List[str] = list(values)
    whole_tiling = None
    d = points.shape[1]
    linear = [j for j, q in enumerate(names) if _linear_component(q, d) is not None]
    blocks = None
    gp = points if grid_points is None else grid_points
    if velocities is not None and simplices is not None and block_size and linear and len(centroids):
        blocks = ParticleBlocks(points, velocities, simplices, cell=block_size, same_block=same_block)
        components = _components(tuple(names[j] for j in linear), d)
        every_linear = len(linear) == len(names)
    # every quantity as a row of VT, once (a region takes its columns): the (Q, n) table laid out as
    # summarize_columns reads it (quantity by quantity, contiguous)
    VT_all = np.stack([np.asarray(values[q], dtype=float) for q in names]) if names else np.empty((0, len(centroids)))
    valid = fields.valid
    for rname, reg in regions.items():
        if reg is None:  # the whole specimen: no masks, no copies
            inside = None
            at, VT, region_points = centroids, VT_all, gp
        else:
            inside = reg.contains(centroids)
            # compress, not VT_all[:, inside] (2-3x dearer, and laid out column-major): contiguous rows, as the
            # reductions' sums need
            at, VT, region_points = centroids[inside], VT_all.compress(inside, axis=1), gp[reg.contains(gp)]
        grid = cells = None
        if cell_size is not None and cell_grid is not None:
            grid = cell_grid(rname, region_points)
            cells = grid.index(at)
        elif cell_size is not None:
            if whole_tiling is None:
                whole_tiling = tiling()
            tc, ta = whole_tiling
            if reg is not None and tc is not None:
                keep = reg.contains(tc)
                tc, ta = tc[keep], ta[keep]
            grid = CellGrid.over(region_points, cell_size, tc, ta)
            cells = grid.index(at)
        strata = None
        regression = cells is not None and cell_centroids is not None  # the area means made below instead
        if ci_method == "t":  # all quantities at once
            plain, area, every, strata = _summarize_rows(VT, ci, None if regression else cells,
                                                         None if grid is None else grid.weight)
            if not every or regression:
                strata = None
        else:
            plain = [summarize(VT[j], ci=ci, method=ci_method) for j in range(len(names))]
            area = None if cells is None or regression else [area_summary(VT[j], cells, grid.weight, ci=ci)
                                                             for j in range(len(names))]
        area_weights = None
        if regression:
            cm = cell_centroids(rname, grid, region_points)
            area, w_reg, rows_reg = regression_summaries(VT.T, cells, at, grid.weight, cm, ci=ci)

            def area_weights(ok: np.ndarray, cells=cells, at=at, W=grid.weight, cm=cm, w=w_reg, rows=rows_reg
                             ) -> np.ndarray:  # the same simplices (the usual case): the summaries' weights
                if np.count_nonzero(ok) == rows.size and ok[rows].all():
                    return w
                return regression_weights(np.asarray(cells)[ok], at[ok], W, cm)
        ok = valid if inside is None else inside & valid
        directions = None
        if fields.theta is not None:
            directions = conjugate_direction_means(fields.theta[ok], fields.gdot_max[ok])
        plain_block = area_block = None
        if blocks is not None:
            rows = np.arange(len(centroids)) if inside is None else np.flatnonzero(inside)
            pbs, abs_ = _block_summaries(blocks, rows, VT if every_linear else VT[linear], [plain[j] for j in linear],
                                         None if area is None else [area[j] for j in linear], components, cells,
                                         None if grid is None else grid.weight, ci, strata, area_weights)
            plain_block = {names[j]: pbs[k] for k, j in enumerate(linear)}
            area_block = None if abs_ is None else {names[j]: abs_[k] for k, j in enumerate(linear)}
        out[rname] = RegionStatistics(
            n=len(centroids) if inside is None else int(np.count_nonzero(inside)),
            plain={q: plain[j] for j, q in enumerate(names)},
            area=None if area is None else {q: area[j] for j, q in enumerate(names)},
            directions=directions,
            n_valid=int(np.count_nonzero(ok)),
            plain_block=plain_block,
            area_block=area_block,
        )
    return out
