"""`reftri validate RUN_DIR` on a 3D run: every principal rate against the walls, an exact tiling, eq. 14 in 3D.

The boundary estimate in 3D (method.md eq. 17 generalized). Between two plane walls normal to axis i at
gap s_i(t), the volume average of D_ii over a region that spans the gap is, by the divergence theorem,

    (1/V) int_V D_ii dV = (1/V) oint v_i n_i dS = d ln s_i / dt,

because only the region's two faces on the walls have n_i != 0 and the material there moves with the walls,
whatever localizes inside. So each axis is checked on a region that spans it: the requested region (the
`middle` window: the central part in x, the whole height and depth) for the axes it spans, else the whole
specimen ('all', which spans every axis between six rigid walls). An axis whose walls do not move (plane
strain) is trivially zero and is not checked. The rate of a statistics row is that of its interval:
rate='increment' rows cover [t - dt/2, t + dt/2], so the rate is ln(s(t + dt/2) / s(t - dt/2)) / dt from the
raw wall gaps of the scene's boundary table (`boundary.csv` / `boundary.txt`, sampled at the frames' own times);
without one, from the rows' own gap columns (midpoint means in increment mode: a centred difference over two
rows, i.e. the increments' rates smoothed 1:2:1).

Wall gap or centre layers? The simplices' vertices are particle centres, so the material they can sample ends
at the centres of the particles touching the walls, half a diameter inside each wall; if those particles move
with the walls, that material shortens at ds/dt / s_c (s_c the distance between the centres of the two
wall-touching layers), i.e. s / s_c times faster than d ln s/dt. The exact answer for the material the
simplices sample is the volume average of the piecewise-linear velocity field over an exact tiling of the
region (Delaunay tetrahedra of all centres, `sampling.material_tiling_simplices`, the same tiling that weighs
the area means' cells): sum over the tetrahedra of int L dV = (1/6) V adj(X) (no inverse, exact for slivers)
divided by their volume. It is computed at every VTU step (the VTU holds all particles and, in increment mode,
the increment's midpoint positions and increment / dt as velocity, i.e. exactly the field the simplices saw)
and reported beside the wall ratio and s / s_c. The area mean of the simplices (cells weighted by their volume
of material from the same tiling) is the statistic judged, as in 2D.

Eq. 14 in 3D (`eq14_material_box_3d`): a material box (the central fx x fy x fz part of the first persistent
frame), its surface carried by the particle motion (linear over the Delaunay tetrahedra of the centres at the
first frame); ln(V1/V0) of the volume it encloses against the volume-weighted combination
ln(sum V_i(t) / sum V_i(t) exp(-int tr(L)_i dt)) of the persistent tetrahedra whose centroid is in the box at
the first frame, post-stratified over cells of one edge length as `volumetric.eq14_material_region` does in 2D.
The tetrahedra centred in the box stand for a region that reaches up to 0.61 edge beyond it (a vertex's distance
from the centroid), so where the material's dilation varies within that margin the check reads the larger region:
on the LIGGGHTS prism (1.6 edges of 4.85 d deep; the dilation falls from 0.053 in the central half to 0.037 at
0.9 of the specimen, least at the platens) the default 0.8 box reads -7 % with the statistics' edge and -3.1 to
+1.8 % with 12,000 persistent tetrahedra of 3 d (README, eq. 14 in 3D). Hence the engine's
persistent_edge_diameters and `--eq14-series` (the check on another run's persistent series).

Why the walls and the tiling differ (`wall_layer_profile`, reported for every checked axis). The particles
touching the walls move with them (their relative speed 0.98-1.00 of the walls' on the YADE cuboid and
across the LIGGGHTS prism's servo walls), so the strip between each
wall and the touching centres, half a diameter thick, does not deform along the axis, and all of the walls'
motion is taken up by the material between the centres; that would make it deform at s / s_c of the wall
rate. It does less: the tiling's surface also runs through outer particles that do not touch the walls and lag,
and the gap between the touching layer and the next one (tetrahedra centred within 1 d of the walls, 6-14 %
of the volume) deforms at 1.28-1.55 of the wall rate while the material beyond 2 d deforms at 0.98-1.06 of it.
The exact tiling of the specimen reads 1 + (0.70-0.80) d/s of the wall rate (lateral walls of the YADE cuboid
8.4, 10.5 and 13.2 diameters apart: 1.08-1.09, 1.07 and 1.06); the tetrahedra (edges of about 5 d) cannot
resolve a layer one diameter thick and the area mean reads 1 + (0.49-0.66) d/s, 0-3 % below the exact tiling.
So at these sizes no span measured on the walls (gap, centre layers, radius or overlap of the touching
particles) is the reference for the sampled material, and `choose_reference` ('auto', the default) judges an
axis whose exact tiling is more than 3 % off the wall rate against the exact tiling, which for a region spanning
the gap is the divergence theorem on the sampled material's own surface; the wall figures are still printed.
Against the walls the area mean would meet the 3 % median from about 20-25 diameters between them.

Targets (issue 16): on each checked axis the median ratio within 3 % of 1, and every step within 10 % or its
boundary value inside the step's 95 % CI, judged for all the steps at once: each CI widened to simultaneous
95 % bounds over the judged steps (`analysis.step_criteria`, as in 2D); eq. 14 within 5 % at the end.

Against the exact tiling the interval is that of the difference (`tiling_difference_variances`). The estimate's
particle-block CI is an interval for the region's mean of the smooth velocity field (the walls' rate, for a
region spanning them); the exact tiling is itself a linear function of the particles' velocities, and for a
region spanning the gap all of its weight sits on the tiling's surface particles, whose non-affine motion it
carries at full weight (a standard error of 4-7 % of it on the default `triaxial3d.py` scene, more than the
estimate's 3-5.5 %). Judged against the tiling with the estimate's own CI, (estimate - tiling) / SE scattered
with an SD of 1.08-1.65 over the steps (the CI held the tiling in 71-91 % of them); with the error of the
difference, both sets of weights summed per particle block (so their covariance counts), 0.84-1.00.
"""
from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
from scipy.spatial import Delaunay

from reftri.analysis.step_criteria import STEP_TOLERANCE, step_criteria
from reftri.core.regression_mean import regression_weights
from reftri.core.tiling import (MaterialCells, material_moments, material_tiling, material_tiling_simplices,
                                tiling_measure)
from reftri.core.stats import CellGrid, ParticleBlocks
from reftri.io import schema
from reftri.io.boundary import BoundaryTable
from reftri.io.vtu import read_csv, read_pvd

AXES = ("x", "y", "z")
#: the boundary column of the wall gap along each axis (`schema.BOUNDARY_ALIASES`: span_x is also W, ...)
SPAN_COLUMNS = ("span_x", "span_y", "span_z")
MEDIAN_TOLERANCE = 0.03
#: `choose_reference`'s bracket [1, s / s_c] is widened by this many standard errors of the tiling's median ratio
BRACKET_SE = 2.0
EQ14_TOLERANCE = 0.05
#: an axis whose median |d ln s/dt| is below this fraction of the largest axis's is trivially zero (fixed walls)
TRIVIAL_FRACTION = 1e-3
BOUNDARY_FILES = ("boundary.csv", "boundary.txt", "dumps/boundary.txt", "../boundary.csv")


# ------------------------------------------------------------------------------------------- reading
def _read_vtu(path: Path) -> Dict[str, Any]:
    """Points, point arrays, tetrahedra and cell arrays of one VTU (meshio; never inside YADE)."""
    import meshio

    m = meshio.read(path)
    cells = m.cells_dict.get("tetra")
    return {"points": np.asarray(m.points, dtype=float), "point_data": {k: np.asarray(v) for k, v in
                                                                        m.point_data.items()},
            "tetra": None if cells is None else np.asarray(cells, dtype=np.int64),
            "cell_data": {k: np.asarray(v[0]) for k, v in m.cell_data.items()}}


def run_folder(run_dir: Path) -> Path:
    """The folder holding the tracker's files: `run_dir` itself or its ``reftri`` subfolder (as `validation`)."""
    run_dir = Path(run_dir)
    for cand in (run_dir, run_dir / "reftri"):
        if (cand / schema.STATS_NAME).exists():
            return cand
    return run_dir


def is_3d_run(run_dir: Path) -> bool:
    """Whether a run folder's series holds tetrahedra (its first VTU)."""
    pvd = run_folder(run_dir) / schema.PVD_NAME
    if not pvd.exists():
        return False
    entries = read_pvd(pvd)
    if not entries:
        return False
    try:
        return _read_vtu(entries[0][1])["tetra"] is not None
    except Exception:  # an unreadable file: not ours to judge here, the 2D path reports it
        return False


def find_boundary_table(run_dir: Path, given: Optional[str] = None) -> Optional[BoundaryTable]:
    """The scene's raw boundary table: `given`, else the first of BOUNDARY_FILES beside the run."""
    cands = [Path(given)] if given else [Path(run_dir) / f for f in BOUNDARY_FILES]
    for p in cands:
        if p.exists():
            return BoundaryTable.read(p)
    if given:
        raise FileNotFoundError(f"no boundary table {given}")
    return None


# ------------------------------------------------------------------------------------- wall rates
def wall_rates(c: Dict[str, np.ndarray], table: Optional[BoundaryTable]) -> Dict[int, Dict[str, Any]]:
    """d ln s_i/dt of every axis with a recorded wall gap, one value per statistics row.

    Returns axis -> {"rate": (rows,), "source": text, "span": (rows,) the gap at the row's time}.
    """
    t = np.asarray(c["time"], dtype=float)
    dt = c.get("dt")
    increment = dt is not None and np.isfinite(dt).any()
    out: Dict[int, Dict[str, Any]] = {}
    for axis, name in enumerate(SPAN_COLUMNS):
        span_t, col_t = (schema.boundary_column(table.columns, name) if table is not None else (None, None))
        if span_t is not None and "time" in table.columns and np.all(span_t > 0):
            tb = np.asarray(table.columns["time"], dtype=float)
            order = np.argsort(tb)
            tb, ls = tb[order], np.log(span_t[order])
            if increment:
                rate = (np.interp(t + 0.5 * dt, tb, ls) - np.interp(t - 0.5 * dt, tb, ls)) / dt
                outside = (t - 0.5 * dt < tb[0] - 1e-12 * abs(tb[-1])) | (t + 0.5 * dt > tb[-1] * (1 + 1e-12))
                rate[outside] = np.nan
                src = f"{Path(table.source).name}:{col_t}, ln s(t + dt/2) - ln s(t - dt/2) over dt"
            else:
                rate = np.interp(t, tb, np.gradient(ls, tb))
                src = f"{Path(table.source).name}:{col_t}, d ln s/dt at the frame (centred differences)"
            out[axis] = {"rate": rate, "source": src, "span": np.exp(np.interp(t, tb, ls))}
            continue
        span_r, col_r = schema.boundary_column(c, name)
        if span_r is None or not np.all(span_r[np.isfinite(span_r)] > 0) or t.size < 2:
            continue
        ls = np.log(span_r)
        rate = np.gradient(ls, t)  # increment rows hold midpoint means: this is the 1:2:1-smoothed rate
        src = (f"stats.csv:{col_r}" + (" (midpoint means: rates of the increments smoothed 1:2:1)"
                                        if increment else ", centred differences"))
        out[axis] = {"rate": rate, "source": src, "span": span_r}
    return out


def span_consistency(c: Dict[str, np.ndarray], table: Optional[BoundaryTable]) -> Optional[Tuple[float, str]]:
    """How well the rows' H matches the table's H: (largest relative difference, 'midpoint mean' or 'end').

    The rows hold the frame's value (rate='velocity'), the mean of the increment's two frames (the Tracker's
    alignment in rate='increment') or, from adapters that sample their scalars at another time, the value at the
    increment's end or start; the best match is reported. The wall rates come from the table, so this only says
    whether the rows' own boundary columns are where they should be. None when not both have H.
    """
    if table is None or "time" not in table.columns:
        return None
    hr, _ = schema.boundary_column(c, "span_y")
    ht, _ = schema.boundary_column(table.columns, "span_y")
    if hr is None or ht is None:
        return None
    tb = np.asarray(table.columns["time"], dtype=float)
    t, dt = c["time"], c.get("dt")
    cands = {"frame": np.interp(t, tb, ht)}
    if dt is not None and np.isfinite(dt).any():
        cands = {"midpoint mean": 0.5 * (np.interp(t - 0.5 * dt, tb, ht) + np.interp(t + 0.5 * dt, tb, ht)),
                 "end": np.interp(t + 0.5 * dt, tb, ht), "start": np.interp(t - 0.5 * dt, tb, ht)}
    best = None
    for name, h in cands.items():
        ok = np.isfinite(hr) & np.isfinite(h)
        if ok.any():
            d = float(np.max(np.abs(hr[ok] / h[ok] - 1)))
            if best is None or d < best[0]:
                best = (d, name)
    return best


# ------------------------------------------------------------------------------------ regions
def spans_axis(region: Any, axis: int, x: np.ndarray, tol: float) -> bool:
    """Whether `region` (None: the whole specimen; a Box) reaches across the particles along `axis`."""
    if region is None:
        return True
    if not hasattr(region, "lo"):
        return False
    lo, hi = np.asarray(region.lo, dtype=float), np.asarray(region.hi, dtype=float)
    if axis >= lo.size:  # a 2D box over 3D points spans z
        return True
    return bool(lo[axis] <= x[:, axis].min() + tol and hi[axis] >= x[:, axis].max() - tol)


# ------------------------------------------------------------------------------------ exact tiling
def integrated_gradient(x: np.ndarray, v: np.ndarray, s: np.ndarray) -> np.ndarray:
    """int L dV over each tetrahedron (or int L dA over each triangle) of a piecewise-linear field: (K, d, d).

    L vol = V X^-1 det(X) / d! = V adj(X) / d!, with X, V the edge and velocity-difference matrices (method.md
    eq. 1): exact, with no inverse, so slivers contribute their (small) share instead of a NaN.
    """
    d = x.shape[1]
    e = [x[s[:, k]] - x[s[:, 0]] for k in range(1, d + 1)]
    V = np.stack([v[s[:, k]] - v[s[:, 0]] for k in range(1, d + 1)], axis=2)  # columns
    if d == 3:
        adj = np.stack([np.cross(e[1], e[2]), np.cross(e[2], e[0]), np.cross(e[0], e[1])], axis=1)  # rows
        return V @ adj / 6.0
    adj = np.stack([np.stack([e[1][:, 1], -e[1][:, 0]], 1), np.stack([-e[0][:, 1], e[0][:, 0]], 1)], axis=1)
    return V @ adj / 2.0


def exact_tiling(x: np.ndarray, v: np.ndarray, radii: np.ndarray, simplices: Optional[np.ndarray] = None
                 ) -> Optional[Tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The material tiling's tetrahedra: (centroids (K, 3), volumes (K,), int D dV (K, 3, 3)), or None.
    `simplices`: the tiling's vertex rows when already made (`material_tiling_simplices`)."""
    s = material_tiling_simplices(x, radii) if simplices is None else simplices
    if s is None:
        return None
    cen, vol = tiling_measure(x, s)
    LV = integrated_gradient(x, v, s)
    return cen, vol, 0.5 * (LV + LV.transpose(0, 2, 1))


def exact_region_means(x: np.ndarray, v: np.ndarray, radii: np.ndarray,
                       regions: Dict[str, Any], tiling: Optional[Tuple[np.ndarray, np.ndarray, np.ndarray]] = None
                       ) -> Dict[str, np.ndarray]:
    """Volume average of D (d x d) over the tetrahedra of the material tiling whose centroid is in each region."""
    tiling = exact_tiling(x, v, radii) if tiling is None else tiling
    if tiling is None:
        return {}
    cen, vol, DV = tiling
    out = {}
    for name, reg in regions.items():
        inside = np.ones(len(cen), dtype=bool) if reg is None else reg.contains(cen)
        out[name] = DV[inside].sum(axis=0) / vol[inside].sum() if inside.any() else np.full(DV.shape[1:], np.nan)
    return out


def estimator_weights(x: np.ndarray, simplices: np.ndarray, valid: np.ndarray, region: Any, *, estimator: str,
                      cell: Optional[float], rmax: float, regression: bool = False) -> Tuple[np.ndarray, np.ndarray]:
    """The simplices (rows) of a region's mean and their weights: the plain mean 1/n, the area mean
    W_c / (n_c sum W) in cell c (cells of side `cell` over the region's centres weighted by their volume of
    material, `tiling.MaterialCells`, as the Tracker's `region_stats`), or with `regression` the regression
    area mean's (`regression_mean.regression_weights`, the cells' material centroids from
    `tiling.material_moments`). Rows: valid simplices centred in it."""
    cen = x[simplices].mean(axis=1)
    rows = np.flatnonzero(valid & (np.ones(len(cen), dtype=bool) if region is None else region.contains(cen)))
    if rows.size == 0:
        return rows, np.zeros(0)
    if estimator != "area" or not cell:
        return rows, np.full(rows.size, 1.0 / rows.size)
    gp = x if region is None else x[region.contains(x)]
    grid = MaterialCells(1).grid("r", gp, cell, rmax)
    u, inv, cnt = np.unique(grid.index(cen[rows]), return_inverse=True, return_counts=True)
    W = grid.weight[u]
    if not W.sum() > 0:
        return rows, np.full(rows.size, 1.0 / rows.size)
    if regression and not grid.sparse:
        return rows, regression_weights(grid.index(cen[rows]), cen[rows], grid.weight,
                                        material_moments(grid, gp, rmax)[1])
    return rows, (W / W.sum())[inv.ravel()] / cnt[inv.ravel()]


def uses_regression(summary: Dict[str, Any], d: int = 3) -> bool:
    """Whether a run's area means are the regression ones (`TrackerConfig.area_mean`; runs written before the
    option: the cell means)."""
    m = summary.get("config", {}).get("area_mean", "cells")
    return m == "regression" or (m == "auto" and d == 3)


def tiling_difference_variances(x: np.ndarray, v: np.ndarray, simplices: np.ndarray, valid: np.ndarray,
                                tiling_simplices: np.ndarray, tiling: Tuple[np.ndarray, np.ndarray, np.ndarray],
                                checks: Sequence[Tuple[Any, Any, Any]], *, estimator: str, cell: Optional[float],
                                block: float, rmax: float, regression: bool = False
                                ) -> Dict[Any, Tuple[float, float, float]]:
    """The particle-block noise variances of a region mean, of its exact tiling and of their difference.

    Both are linear in the particles' velocities: the estimate E = sum_p w_p . v_p (`stats.particle_block_sem`),
    the exact tiling T = sum_p w'_p . v_p with w'_p from the tiling's tetrahedra weighted by volume / the
    region's volume (for a region spanning the gap w'_p is nonzero only on the tiling's surface particles: the
    divergence theorem). T is no fixed answer: it carries the non-affine motion of those surface particles at
    full weight. So E - T is judged with the standard error of the difference, var(E - T) = var_E + var_T -
    2 cov, the noise part summed per particle block with weights w - w' (same blocks, same smooth field as the
    Tracker's errors). `checks`: (key, region, axis: D_aa, or a (d, d) array: the component sum_ij A_ij L_ij).
    Any dimension (the tiling's triangles in 2D). Returns key -> (noise variance of E on these simplices,
    of T, of E - T); the trend part (where the simplices sit in the smooth field) is E's alone.
    """
    cen_t, vol_t, _ = tiling
    pb = ParticleBlocks(x, v, np.concatenate([simplices, tiling_simplices]), cell=block)
    n = simplices.shape[0]
    out: Dict[Any, Tuple[float, float, float]] = {}
    for key, region, axis in checks:
        rows, a = estimator_weights(x, simplices, valid, region, estimator=estimator, cell=cell, rmax=rmax,
                                    regression=regression)
        inside = np.ones(len(cen_t), dtype=bool) if region is None else region.contains(cen_t)
        if rows.size < 2 or not inside.any():
            out[key] = (np.nan, np.nan, np.nan)
            continue
        rt = n + np.flatnonzero(inside)
        wt = vol_t[inside] / vol_t[inside].sum()
        if np.ndim(axis) == 0:
            A = np.zeros((1, x.shape[1], x.shape[1]))
            A[0, axis, axis] = 1.0
        else:
            A = np.asarray(axis, dtype=float)[None]
        e = pb.sem_columns(rows, a, A)[0].noise_sem
        t = pb.sem_columns(rt, wt, A)[0].noise_sem
        dif = pb.sem_columns(np.r_[rows, rt], np.r_[a, -wt], A)[0].noise_sem
        out[key] = (e * e, t * t, dif * dif)
    return out


#: the wall layers of `wall_layer_profile`, in mean particle diameters from the particles' outer surface
NEAR_WALL = 1.0
INTERIOR = 2.0


def wall_layer_profile(x: np.ndarray, v: np.ndarray, radii: np.ndarray, axis: int,
                       tiling: Tuple[np.ndarray, np.ndarray, np.ndarray], inside: Optional[np.ndarray] = None,
                       tol: float = 0.05) -> Dict[str, float]:
    """Where the exact tiling's D_aa sits across the gap along `axis`, and how the wall-touching particles move.

    The walls are taken at the particles' outer surface (max of x + r, min of x - r). Returns the volume
    averages of D_aa over the tiling's tetrahedra (of the region: `inside`, a mask of them) whose centroid is
    within NEAR_WALL mean diameters of either wall (the gap between the wall-touching centres and the next
    layer) and beyond INTERIOR of both, their volume fractions, and ``layer_dv``: the mean velocity along
    `axis` of the particles touching the upper wall minus that of those touching the lower one (within `tol`
    mean radii of the wall, `wall_touching`), to be compared with the walls' ds/dt.
    """
    cen, vol, DV = tiling
    d = 2.0 * float(np.mean(radii))
    top, bot, lo, hi = wall_touching(x, radii, axis, tol)
    dist = np.minimum(cen[:, axis] - lo, hi - cen[:, axis]) / d
    sel = np.ones(len(cen), dtype=bool) if inside is None else np.asarray(inside, dtype=bool)
    near, far = sel & (dist < NEAR_WALL), sel & (dist > INTERIOR)
    V = vol[sel].sum()

    def mean(m: np.ndarray) -> float:
        return float(DV[m, axis, axis].sum() / vol[m].sum()) if m.any() else float("nan")

    return {"near_wall": mean(near), "interior": mean(far), "near_fraction": float(vol[near].sum() / V),
            "interior_fraction": float(vol[far].sum() / V),
            "layer_dv": float(v[top, axis].mean() - v[bot, axis].mean())}


def centre_layer_gap(x: np.ndarray, radii: np.ndarray, axis: int, tol: float = 0.05) -> float:
    """Distance between the mean centres of the particles touching the two walls normal to `axis`.

    A wall is taken at the outermost particle surface (max of x + r, min of x - r); particles within
    `tol` mean radii of it touch it (contact overlaps are about 1 % of a radius).
    """
    top, bot, _, _ = wall_touching(x, radii, axis, tol)
    return float(x[top, axis].mean() - x[bot, axis].mean())


def wall_touching(x: np.ndarray, radii: np.ndarray, axis: int, tol: float = 0.05
                  ) -> Tuple[np.ndarray, np.ndarray, float, float]:
    """The particles touching the two walls normal to `axis` (masks: upper, lower) and the walls (lo, hi).

    A wall is taken at the outermost particle surface (max of x + r, min of x - r); particles within
    `tol` mean radii of it touch it (contact overlaps are about 1 % of a radius).
    """
    r = np.asarray(radii, dtype=float)
    upper, lower = x[:, axis] + r, x[:, axis] - r
    lo, hi = float(lower.min()), float(upper.max())
    eps = tol * float(r.mean())
    return upper >= hi - eps, lower <= lo + eps, lo, hi


# ------------------------------------------------------------------------------------ criteria
def criteria(bc: np.ndarray, m: np.ndarray, lo: np.ndarray, hi: np.ndarray, sel: np.ndarray) -> Dict[str, Any]:
    """The figures of one check (`step_criteria`): median ratio within 3 %, every step within 10 % or its
    reference inside the step's 95 % CI widened to simultaneous 95 % bounds over the judged steps."""
    return step_criteria(bc, m, lo, hi, sel, median_tolerance=MEDIAN_TOLERANCE)


def _stat(c: Dict[str, np.ndarray], region: str, q: str, stat: str, est: str) -> Optional[np.ndarray]:
    col = schema.stat_column(region, q, stat, est)
    return np.asarray(c[col], dtype=float) if col in c else None


def _interval(c: Dict[str, np.ndarray], region: str, q: str, est: str, ci: str) -> Tuple[np.ndarray, np.ndarray]:
    """The 95 % CI columns of a mean: the particle-block ones (`ci` 'block', when recorded) or the simplices' own."""
    if ci == "block" and _stat(c, region, q, "block_ci_lo", est) is not None:
        return _stat(c, region, q, "block_ci_lo", est), _stat(c, region, q, "block_ci_hi", est)
    return _stat(c, region, q, "ci_lo", est), _stat(c, region, q, "ci_hi", est)


# ------------------------------------------------------------------------------------ validation
REFERENCES = ("auto", "walls", "tiling")


def choose_reference(requested: str, exact: Optional[Dict[str, Any]]) -> Tuple[str, str]:
    """The reference an axis is judged against, and why: ('walls' | 'tiling', a sentence).

    'walls' and 'tiling' are taken as asked. 'auto' (the default) takes the walls where they are a valid
    reference for the material the simplices sample: where the exact tiling of the region (the exact answer for
    that material) itself meets the median target against the wall rate. Where it does not, a perfect estimator
    would fail the wall check, so the wall rate cannot validate one, and the axis is judged against the exact
    tiling, which for a region spanning the gap is the divergence theorem on the sampled material's own surface
    (through the outer particles' centres) instead of on the walls. Only when the offset is the wall layers'
    (README, "3D runs"): the exact tiling's median ratio to the wall rate between 1 (the wall gap) and s / s_c
    (the centre layers, as if all the walls' motion were taken up between the wall-touching centres). An
    offset outside that bracket is not explained by the wall layers (a wrong dt, a sign, a missing wall) and
    the walls stay the reference, so the check fails. Without an exact tiling: the walls.
    """
    if requested in ("walls", "tiling"):
        return requested, "as asked (--reference)"
    if not exact:
        return "walls", "no exact tiling to arbitrate (no VTU step with velocities)"
    ew, sc = exact["median_ratio"], exact["centre_layer_ratio_median"]
    se = float(exact.get("median_ratio_se", 0.0) or 0.0)
    if not np.isfinite(se):
        se = 0.0
    if abs(ew - 1.0) <= MEDIAN_TOLERANCE:
        return "walls", f"the exact tiling reads {ew:.4f} of the wall rate: the walls are a valid reference"
    # the bracket is judged with the median's own sampling error (BRACKET_SE of them): the exact tiling's ratio to
    # the wall rate scatters by 5-6 % from step to step, so its median over ~100 steps is uncertain by ~0.7 %,
    # more than seed 1's 0.3 % beyond s / s_c (README, "3D runs")
    lo, hi = 1.0 - BRACKET_SE * se, sc + BRACKET_SE * se
    if not lo <= ew <= hi:
        return "walls", (f"the exact tiling reads {ew:.4f} of the wall rate, outside [1, s / s_c = {sc:.4f}] widened "
                         f"by {BRACKET_SE:g} standard errors of its median ({se:.4f}): not the wall layers' offset, so "
                         "the walls stay the reference")
    return "tiling", (f"not checkable against the walls at this size: the material the simplices sample (between "
                      f"the outer centres) deforms at {ew:.4f} of the wall rate (exact tiling, median's standard "
                      f"error {se:.4f}; the centre layers would say {sc:.4f}), more than "
                      f"{100 * MEDIAN_TOLERANCE:.0f} % off")


def validate_3d(run_dir: Path, *, after: float = 0.01, region: str = "middle", estimator: str = "auto",
                boundary: Optional[str] = None, exact_every: int = 1, reference: str = "auto", ci: str = "block",
                eq14_box: Optional[Sequence[float]] = (0.8, 0.8, 0.8),
                eq14_series: Optional[Path] = None) -> Dict[str, Any]:
    """The numbers of the 3D validation (module docstring). eq14_series: the persistent series (a PVD or a run
    folder) of the eq. 14 check when it is not this run's (e.g. a second run of the same scene with smaller
    persistent tetrahedra); default the run's persistent/ series, else its own when it is persistent."""
    run_dir = run_folder(run_dir)
    stats_csv = run_dir / schema.STATS_NAME
    if not stats_csv.exists():
        raise FileNotFoundError(f"no {schema.STATS_NAME} in {run_dir}")
    c = read_csv(stats_csv)
    if "time" not in c or not len(c["time"]):
        raise ValueError(f"{stats_csv}: no rows")
    summary_path = run_dir / schema.SUMMARY_NAME
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    regions: Dict[str, Any] = {"all": None}
    regions.update(schema.summary_regions(summary))
    if region not in regions:
        raise ValueError(f"{run_dir}: no region {region!r} (regions: {', '.join(regions)})")
    if estimator == "auto":
        estimator = "area" if schema.stat_column(region, "D22", "mean", "area") in c else "plain"
    if estimator not in schema.ESTIMATORS:
        raise ValueError(f"estimator must be 'area', 'plain' or 'auto', got {estimator!r}")
    if reference not in REFERENCES:
        raise ValueError(f"reference must be one of {', '.join(REFERENCES)}, got {reference!r}")
    if ci == "auto":  # the CI whose coverage is nearer nominal in 3D (README, Confidence intervals)
        ci = "block"
    if ci not in ("block", "simplices"):
        raise ValueError(f"ci must be 'block' or 'simplices', got {ci!r}")
    if ci == "block" and schema.stat_column(region, "D22", "block_ci_lo", estimator) not in c:
        ci = "simplices"  # a run written before the particle-block errors
    table = find_boundary_table(run_dir, boundary)
    rates = wall_rates(c, table)
    if not rates:
        raise ValueError(f"{run_dir}: no wall gaps (boundary columns {', '.join(SPAN_COLUMNS)} or W, H, D) in "
                         f"{schema.STATS_NAME} or a boundary table beside it")
    ea, _ = schema.boundary_column(c, "axial_strain")
    sel = np.ones(len(c["time"]), dtype=bool) if ea is None else (ea > after)
    out: Dict[str, Any] = {"run": str(run_dir), "estimator": estimator, "after": after, "ci": ci,
                           "boundary_source": {AXES[a]: r["source"] for a, r in rates.items()}}
    out["table_time_check"] = span_consistency(c, table)

    pvd = run_dir / schema.PVD_NAME
    entries = read_pvd(pvd) if pvd.exists() else []
    first = _read_vtu(entries[0][1]) if entries else None
    x_first = None if first is None else first["points"]
    r_first = None if first is None else first["point_data"].get("radius")
    tol = float(np.mean(r_first)) if r_first is not None else 0.0

    medians = {a: float(np.nanmedian(np.abs(r["rate"][sel]))) if sel.any() else float("nan")
               for a, r in rates.items()}
    top = max((m for m in medians.values() if np.isfinite(m)), default=0.0)
    specs: List[Tuple[int, str, str]] = []  # (axis, quantity, region)
    skipped: Dict[str, str] = {}
    for axis in range(3):
        q = f"D{axis + 1}{axis + 1}"
        if axis not in rates:
            skipped[AXES[axis]] = "no wall gap recorded"
            continue
        if not medians[axis] > TRIVIAL_FRACTION * top:
            note = "walls fixed: d ln s/dt = 0, trivially zero"
            m = _stat(c, region, q, "mean", estimator)
            ref = rates.get(1, {}).get("rate")
            if m is not None and ref is not None:
                note += (f"; {region} {q} median {float(np.nanmedian(m[sel])):.3g} = "
                         f"{float(np.nanmedian(m[sel] / np.abs(ref[sel]))):+.3f} of |d ln H/dt|")
            skipped[AXES[axis]] = note
            continue
        reg = region if x_first is None or spans_axis(regions[region], axis, x_first, tol) else "all"
        if _stat(c, reg, q, "mean", estimator) is None:
            skipped[AXES[axis]] = f"no column {schema.stat_column(reg, q, 'mean', estimator)} (quantities of the run)"
            continue
        specs.append((axis, q, reg))

    # the exact tiling of each checked region and the centre layers, at the VTU steps
    t = np.asarray(c["time"], dtype=float)
    exact = {(reg, axis): np.full(t.size, np.nan) for axis, _, reg in specs}
    layer = {axis: np.full(t.size, np.nan) for axis, _, _ in specs}
    profile_keys = ("near_wall", "interior", "near_fraction", "interior_fraction", "layer_motion")
    profile = {axis: {key: np.full(t.size, np.nan) for key in profile_keys} for axis, _, _ in specs}
    # the standard error of estimate - exact tiling (`tiling_difference_variances`): what the tiling's own
    # error and its covariance with the estimate add to the estimate's recorded variance, and the tiling's own
    extra = {(reg, axis): np.full(t.size, np.nan) for axis, _, reg in specs}
    tiling_var = {(reg, axis): np.full(t.size, np.nan) for axis, _, reg in specs}
    diff_var = {(reg, axis): np.full(t.size, np.nan) for axis, _, reg in specs}
    edge = float(summary.get("edge_length") or 0.0)
    area_cell = float(summary.get("config", {}).get("area_cell", 1.0) or 0.0)
    block_cell = float(summary.get("config", {}).get("block_cell") or (area_cell if area_cell > 0 else 1.0))
    for k in range(0, len(entries), max(1, int(exact_every))) if specs else ():
        time, path = entries[k]
        i = int(np.argmin(np.abs(t - time)))
        if not (abs(t[i] - time) <= 1e-9 * max(1.0, abs(time)) and sel[i]):
            continue
        snap = first if k == 0 else _read_vtu(path)
        vel = snap["point_data"].get("velocity")
        if vel is None:
            continue
        xs, rs = snap["points"], snap["point_data"]["radius"]
        vs = np.asarray(vel, dtype=float)[:, :3]
        tiling_s = material_tiling_simplices(xs, rs)
        tiling = None if tiling_s is None else exact_tiling(xs, vs, rs, tiling_s)
        if tiling is None:
            continue
        tet = snap["tetra"]
        if ci == "block" and tet is not None and len(tet) and edge > 0:
            Lc = snap["cell_data"].get("L")
            valid = (np.isfinite(np.asarray(Lc, dtype=float).reshape(len(tet), -1)).all(axis=1) if Lc is not None
                     else np.ones(len(tet), dtype=bool))
            var = tiling_difference_variances(
                xs, vs, tet, valid, tiling_s, tiling, [((reg, axis), regions[reg], axis) for axis, _, reg in specs],
                estimator=estimator, cell=area_cell * edge if area_cell > 0 else None,
                block=block_cell * edge, rmax=float(np.max(rs)), regression=uses_regression(summary))
            for key, (ve, vt, vd) in var.items():
                extra[key][i] = vd - ve
                tiling_var[key][i] = vt
                diff_var[key][i] = vd
        means = exact_region_means(xs, vs, rs, {reg: regions[reg] for _, _, reg in specs}, tiling=tiling)
        for axis, _, reg in specs:
            if reg in means:
                exact[(reg, axis)][i] = means[reg][axis, axis]
            layer[axis][i] = rates[axis]["span"][i] / centre_layer_gap(xs, rs, axis)
            inside = None if regions[reg] is None else regions[reg].contains(tiling[0])
            prof = wall_layer_profile(xs, vs, rs, axis, tiling, inside)
            bc = rates[axis]["rate"][i]
            for key in ("near_wall", "interior"):
                profile[axis][key][i] = prof[key] / bc
            profile[axis]["near_fraction"][i] = prof["near_fraction"]
            profile[axis]["interior_fraction"][i] = prof["interior_fraction"]
            profile[axis]["layer_motion"][i] = prof["layer_dv"] / (bc * rates[axis]["span"][i])

    checks: List[Dict[str, Any]] = []
    for axis, q, reg in specs:
        m = _stat(c, reg, q, "mean", estimator)
        lo, hi = _interval(c, reg, q, estimator, ci)
        bc = rates[axis]["rate"]
        ex = exact[(reg, axis)]
        chk: Dict[str, Any] = {"axis": AXES[axis], "quantity": q, "region": reg,
                               "why_region": "spans the gap" if reg == region else f"{region} does not span {AXES[axis]}",
                               "boundary_source": rates[axis]["source"]}
        chk["walls"] = criteria(bc, m, lo, hi, sel)
        other = "plain" if estimator == "area" else "area"
        mo = _stat(c, reg, q, "mean", other)
        if mo is not None:
            chk["walls_" + other] = criteria(bc, mo, *_interval(c, reg, q, other, ci), sel)
        have = np.isfinite(ex) & sel
        if have.any():
            e_over_w = ex[have] / bc[have]
            se = _stat(c, reg, q, "block_sem", estimator) if ci == "block" else None
            if se is not None and np.isfinite(extra[(reg, axis)][have]).any():
                # judged with the interval of the difference (`tiling_difference_variances`): the estimate's
                # interval widened by SE(E - T) / SE(E) about its mean
                # (at least the difference's noise variance: the recorded error's weights may differ a little
                # from these, e.g. cell weights or centroids carried between recomputations, and se^2 - ve is the
                # estimate's trend part, never negative)
                k = np.sqrt(np.maximum(se ** 2 + extra[(reg, axis)], diff_var[(reg, axis)])) / se
                k = np.where(np.isfinite(k), k, 1.0)
                chk["tiling"] = criteria(ex, m, m - k * (m - lo), m + k * (hi - m), have)
                chk["tiling"]["interval"] = "difference"
                chk["tiling_own_ci"] = criteria(ex, m, lo, hi, have)
                z = ((m - ex) / (se * k))[have]
                z = z[np.isfinite(z)]
                chk["tiling_errors"] = {
                    "median_rel_sem_estimate": float(np.nanmedian(np.abs(se[have] / ex[have]))),
                    "median_rel_sem_tiling": float(np.nanmedian(np.sqrt(tiling_var[(reg, axis)][have]) /
                                                                np.abs(ex[have]))),
                    "median_widening": float(np.nanmedian(k[have])),
                    "z_mean": float(z.mean()) if z.size else float("nan"),
                    "z_sd": float(z.std(ddof=1)) if z.size > 1 else float("nan")}
            else:
                chk["tiling"] = criteria(ex, m, lo, hi, have)
                chk["tiling"]["interval"] = "estimate"
            sd_ratio = float(e_over_w.std(ddof=1)) if e_over_w.size > 1 else float("nan")
            chk["exact_tiling"] = {"steps": int(have.sum()), "median_ratio": float(np.median(e_over_w)),
                                   "sd_ratio": sd_ratio,
                                   # the median's standard error, sqrt(pi/2) sd / sqrt(n) (normal steps)
                                   "median_ratio_se": float(np.sqrt(np.pi / 2) * sd_ratio / np.sqrt(e_over_w.size)),
                                   "centre_layer_ratio_median": float(np.nanmedian(layer[axis][have])),
                                   **{key: float(np.nanmedian(val[have])) for key, val in profile[axis].items()}}
        elif reference == "tiling":
            raise ValueError(f"{run_dir}: no VTU step with velocities for the exact tiling (--reference tiling)")
        chk["reference"], chk["reference_why"] = choose_reference(reference, chk.get("exact_tiling"))
        chk.update(chk[chk["reference"]])
        checks.append(chk)
    out["checks"] = checks
    out["skipped"] = skipped

    if eq14_box is not None:
        pers = run_dir / schema.PERSISTENT_DIR / schema.PVD_NAME
        series = pers if pers.exists() else (pvd if pvd.exists() else None)
        if eq14_series is not None:
            given = Path(eq14_series)
            series = given if given.suffix == ".pvd" else next(
                (c for c in (given / schema.PERSISTENT_DIR / schema.PVD_NAME, given / schema.PVD_NAME,
                             given / "reftri" / schema.PVD_NAME) if c.exists()), given / schema.PVD_NAME)
            if not series.exists():
                raise FileNotFoundError(f"--eq14-series: no {series}")
        if series is not None:
            try:
                out["eq14"] = eq14_material_box_3d(series, fractions=tuple(eq14_box))
            except ValueError as exc:
                out["eq14_error"] = str(exc)
    out["failures"] = verdict(out)
    out["passed"] = not out["failures"] and bool(checks)
    return out


def verdict(v: Dict[str, Any]) -> List[str]:
    """The targets the run misses, as sentences (empty: it passes)."""
    fails = []
    for ch in v.get("checks", []):
        tag = f"{ch['region']} {ch['quantity']} ({ch['axis']})"
        if ch["steps"] == 0:
            fails.append(f"{tag}: no step to judge")
            continue
        if not ch["median_ok"]:
            fails.append(f"{tag}: median ratio {ch['median_ratio']:.4f} is not within {100 * MEDIAN_TOLERANCE:.0f} % "
                         "of 1")
        if not ch["each_step_ok"]:
            fails.append(f"{tag}: {100 * (1 - ch['frac_pass_each_step']):.1f} % of the steps are neither within "
                         f"{100 * STEP_TOLERANCE:.0f} % nor inside the simultaneous 95 % bounds")
    e = v.get("eq14")
    if e is not None and not abs(e["relative_difference"]) <= EQ14_TOLERANCE:
        fails.append(f"eq. 14: {100 * e['relative_difference']:+.1f} % at the end (target within "
                     f"{100 * EQ14_TOLERANCE:.0f} %)")
    return fails


# ---------------------------------------------------------------------------------------- eq. 14 in 3D
def _box_surface(lo: np.ndarray, hi: np.ndarray, n: int) -> Tuple[np.ndarray, np.ndarray]:
    """The surface of the box [lo, hi] as outward-oriented triangles: (points (P, 3), triangles (T, 3))."""
    pts, tris = [], []
    g = np.linspace(0.0, 1.0, n + 1)
    u, w = np.meshgrid(g, g, indexing="ij")
    u, w = u.ravel(), w.ravel()
    quad = np.array([[i * (n + 1) + j, (i + 1) * (n + 1) + j, (i + 1) * (n + 1) + j + 1, i * (n + 1) + j + 1]
                     for i in range(n) for j in range(n)])
    centre = 0.5 * (lo + hi)
    for axis in range(3):
        a, b = [k for k in range(3) if k != axis]
        for side in (lo[axis], hi[axis]):
            p = np.empty((u.size, 3))
            p[:, axis] = side
            p[:, a] = lo[a] + u * (hi[a] - lo[a])
            p[:, b] = lo[b] + w * (hi[b] - lo[b])
            t = np.r_[quad[:, [0, 1, 2]], quad[:, [0, 2, 3]]] + sum(len(q) for q in pts)
            pts.append(p)
            tris.append(t)
    P, T = np.concatenate(pts), np.concatenate(tris)
    normal = np.cross(P[T[:, 1]] - P[T[:, 0]], P[T[:, 2]] - P[T[:, 0]])
    flip = np.einsum("ij,ij->i", normal, P[T].mean(axis=1) - centre) < 0
    T[flip] = T[flip][:, [0, 2, 1]]
    return P, T


def enclosed_volume(P: np.ndarray, T: np.ndarray) -> float:
    """Volume enclosed by a closed, outward-oriented triangle surface (divergence theorem)."""
    return float(np.einsum("ij,ij->i", P[T[:, 0]], np.cross(P[T[:, 1]], P[T[:, 2]])).sum() / 6.0)


def material_box_volume_change(x0: np.ndarray, ids0: np.ndarray, x1: np.ndarray, ids1: np.ndarray,
                               lo: np.ndarray, hi: np.ndarray, per_edge: int = 24) -> float:
    """ln(V1/V0) of the material box [lo, hi] at the first frame, from the particle positions.

    The particle motion is interpolated linearly over the Delaunay tetrahedra of the centres at the first
    frame (particles present at both frames); the box surface, each face a grid of per_edge x per_edge squares
    cut into two triangles, is carried by that map and the volume it encloses taken by the divergence theorem.
    """
    order = np.argsort(ids1)
    pos = np.minimum(np.searchsorted(ids1[order], ids0), len(ids1) - 1)
    found = ids1[order][pos] == ids0
    p0, p1 = x0[found], x1[order][pos][found]
    P, T = _box_surface(np.asarray(lo, float), np.asarray(hi, float), per_edge)
    tri = Delaunay(p0)
    simplex = tri.find_simplex(P)
    if (simplex < 0).any():
        raise ValueError("the material box reaches outside the particles' convex hull; use a smaller box")
    Tr = tri.transform[simplex]
    b3 = np.einsum("nij,nj->ni", Tr[:, :3], P - Tr[:, 3])
    bary = np.c_[b3, 1.0 - b3.sum(axis=1)]
    moved = np.einsum("nk,nkd->nd", bary, p1[tri.simplices[simplex]])
    return float(np.log(enclosed_volume(moved, T) / enclosed_volume(P, T)))


def _increment_dt(pvd: Path, time: float) -> float:
    """The step's dt from the series' stats.csv when L came from position increments, else 0 (see
    `volumetric._increment_dt`: a frame's points are the increment's midpoints, its integrals run to its end)."""
    csv = pvd.parent / schema.STATS_NAME
    if not csv.exists():
        return 0.0
    c = read_csv(csv)
    if "dt" not in c or "time" not in c or not len(c["time"]):
        return 0.0
    i = int(np.argmin(np.abs(c["time"] - time)))
    return float(c["dt"][i]) if np.isfinite(c["dt"][i]) else 0.0


def eq14_material_box_3d(series: Path, *, fractions: Tuple[float, float, float] = (0.8, 0.8, 0.8), first: int = 0,
                         last: int = -1, ci: float = 0.95, n_boot: int = 2000, seed: Optional[int] = 0,
                         cell: float = 1.0) -> Dict[str, Any]:
    """Eq. 14 on a material box between two frames of a persistent-tetrahedron series (module docstring)."""
    series = Path(series)
    pvd = series if series.suffix == ".pvd" else series / schema.PVD_NAME
    entries = read_pvd(pvd)
    if len(entries) < 2:
        raise ValueError(f"{pvd}: needs at least two frames, has {len(entries)}")
    (t0, f0), (t1, f1) = entries[first], entries[last]
    a, b = _read_vtu(f0), _read_vtu(f1)
    for snap, f in ((a, f0), (b, f1)):
        if snap["tetra"] is None:
            raise ValueError(f"{f}: no tetrahedra (eq. 14 in 3D)")
        for k in ("simplex_id", "int_tr_L"):
            if k not in snap["cell_data"]:
                raise ValueError(f"{f}: no cell array {k!r} (not a persistent-simplex series?)")
        if "id" not in snap["point_data"]:
            raise ValueError(f"{f}: no point array 'id'")
    dt0, dt1 = _increment_dt(pvd, t0), _increment_dt(pvd, t1)
    zero = np.zeros_like(a["points"])
    x0 = a["points"] + 0.5 * dt0 * a["point_data"].get("velocity", zero)[:, :3]
    x1 = b["points"] + 0.5 * dt1 * b["point_data"].get("velocity", np.zeros_like(b["points"]))[:, :3]
    t0, t1 = t0 + 0.5 * dt0, t1 + 0.5 * dt1
    ids0, ids1 = a["point_data"]["id"].astype(np.int64), b["point_data"]["id"].astype(np.int64)
    lo, hi = x0.min(axis=0), x0.max(axis=0)
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo) * np.asarray(fractions, dtype=float)
    inside0 = np.all(np.abs(x0 - mid) <= half, axis=1)
    reference = material_box_volume_change(x0, ids0, x1, ids1, mid - half, mid + half)

    sid0, sid1 = a["cell_data"]["simplex_id"].astype(np.int64), b["cell_data"]["simplex_id"].astype(np.int64)
    _, i0, i1 = np.intersect1d(sid0, sid1, return_indices=True)
    s0, s1 = a["tetra"][i0], b["tetra"][i1]
    sel = np.all(np.abs(x0[s0].mean(axis=1) - mid) <= half, axis=1)
    dI = (b["cell_data"]["int_tr_L"][i1] - a["cell_data"]["int_tr_L"][i0])[sel]
    V1 = np.abs(tiling_measure(x1, s1[sel])[1])
    ok = np.isfinite(dI) & (V1 > 0)
    dI, V1 = dI[ok], V1[ok]
    if dI.size < 2:
        raise ValueError(f"{pvd}: fewer than two persistent tetrahedra in the box")
    V0 = V1 * np.exp(-dI)  # eq. 14 per tetrahedron
    s_first = s0[sel][ok]
    edge = float(np.median(np.linalg.norm(x0[s_first[:, 1]] - x0[s_first[:, 0]], axis=1)))
    radius = np.asarray(a["point_data"].get("radius", np.zeros(len(x0))), dtype=float)
    tiling = material_tiling(x0, radius if radius.max() > 0 else np.full(len(x0), 0.5 * edge))
    if tiling is None:
        raise ValueError(f"{f0}: the particle centres cannot be tiled")
    tc, tv = tiling
    inbox = np.all(np.abs(tc - mid) <= half, axis=1)
    grid = CellGrid.over(x0[inside0], cell * edge, tc[inbox], tv[inbox])
    cells = grid.index(x0[s_first].mean(axis=1))
    u, inv, counts = np.unique(cells, return_inverse=True, return_counts=True)
    W = grid.weight[u]

    def combined(v1: np.ndarray, v0: np.ndarray, label: np.ndarray = inv) -> float:
        r = np.bincount(label, weights=v1, minlength=u.size) / np.bincount(label, weights=v0, minlength=u.size)
        return float(np.log(np.dot(W, r) / W.sum()))

    estimate = combined(V1, V0)
    rng = np.random.default_rng(seed)
    by_cell = np.argsort(inv, kind="stable")
    start = np.r_[0, np.cumsum(counts)[:-1]]
    boots = np.empty(n_boot)
    for k in range(n_boot):  # stratified bootstrap: resample the tetrahedra inside each cell
        pick = by_cell[start[inv[by_cell]] + (rng.random(dI.size) * counts[inv[by_cell]]).astype(np.int64)]
        boots[k] = combined(V1[pick], V0[pick], inv[pick])
    q = (1.0 - ci) / 2.0
    lo_ci, hi_ci = (float(v) for v in np.quantile(boots, [q, 1.0 - q]))
    return {
        "series": str(pvd), "time_first": t0, "time_last": t1, "box_fraction": [float(f) for f in fractions],
        "particles_in_box": int(inside0.sum()), "tetrahedra_in_box": int(dI.size),
        "edge_diameters": edge / float(2.0 * np.mean(radius)) if radius.max() > 0 else float("nan"),
        "box_size_edges": [float(v) for v in 2.0 * half / edge],
        "reference_ln_volume_ratio": reference, "volume_weighted_int_tr_L": estimate, "ci": [lo_ci, hi_ci],
        "relative_difference": (estimate - reference) / abs(reference) if reference != 0 else float("nan"),
        "plain_mean_int_tr_L": float(dI.mean()),
        "tetrahedra_volumes_ln_ratio": combined(V1, np.abs(tiling_measure(x0, s_first)[1])),
    }


# ------------------------------------------------------------------------------------------- output
def format_table(v: Dict[str, Any]) -> str:
    est = "area mean (cells weighted by their volume of material)" if v["estimator"] == "area" else "plain mean"
    cis = ("particle-block CIs (stats.particle_block_sem)" if v.get("ci") == "block" else
           "the simplices' own CIs (plain / stratified)")
    lines = [f"3D run {v['run']}: principal rates against the walls, {est}, {cis}, steps after "
             f"{100 * v['after']:g} % axial strain"]
    if v.get("table_time_check") is not None:
        d, where = v["table_time_check"]
        lines.append(f"  the rows' H is the table's H at the {where} of each interval (largest relative difference "
                     f"{d:.1e})" + ("" if where in ("midpoint mean", "frame") else
                                    ": the adapter's scalars are not aligned with the rows (the wall rates here come "
                                    "from the table)"))
    def figures(o: Dict[str, Any]) -> str:
        return (f"median ratio {o['median_ratio']:.4f}, range {o['min_ratio']:.3f}-{o['max_ratio']:.3f}; within 10 %: "
                f"{100 * o['frac_within_10pct']:.1f} %, reference inside the step's 95 % CI: "
                f"{100 * o['frac_bc_inside_ci95']:.1f} %, inside the simultaneous bounds (CI x "
                f"{o['simultaneous_widening']:.2f}): {100 * o['frac_bc_inside_simultaneous']:.1f} %, "
                f"either: {100 * o['frac_pass_each_step']:.1f} %; median CI half-width "
                f"{100 * o['median_rel_halfwidth_ci95']:.1f} %")

    for ch in v["checks"]:
        w = ch["walls"]
        lines.append(f"  {ch['region']} {ch['quantity']} ({ch['why_region']}), {w['steps']} steps; judged against "
                     + ("the walls" if ch["reference"] == "walls" else "the exact tiling") + ":")
        lines.append(f"    vs d ln s_{ch['axis']}/dt of the walls ({ch['boundary_source']}): {figures(w)}")
        for key in ("walls_plain", "walls_area"):
            if key in ch:
                o = ch[key]
                lines.append(f"    {key[6:]} mean vs the walls: median ratio {o['median_ratio']:.4f}, within 10 %: "
                             f"{100 * o['frac_within_10pct']:.1f} %, inside CI: {100 * o['frac_bc_inside_ci95']:.1f} %")
        e = ch.get("exact_tiling")
        if e:
            lines.append(f"    exact tiling of the region (Delaunay of all centres, {e['steps']} steps): median "
                         f"{e['median_ratio']:.4f} of the wall rate (sd {e['sd_ratio']:.3f} over the steps); centre "
                         f"layers s / s_c: {e['centre_layer_ratio_median']:.4f}")
            if "layer_motion" in e:
                lines.append(f"    across the gap (medians, of the wall rate): the wall-touching particles' relative speed "
                             f"{e['layer_motion']:.4f} of the walls'; exact tiling within {NEAR_WALL:g} d of the walls "
                             f"({100 * e['near_fraction']:.0f} % of the volume) {e['near_wall']:.3f}, beyond "
                             f"{INTERIOR:g} d ({100 * e['interior_fraction']:.0f} %) {e['interior']:.3f}")
            if ch["tiling"].get("interval") == "difference":
                te, own = ch["tiling_errors"], ch["tiling_own_ci"]
                lines.append(f"    the exact tiling's own error (its surface particles' non-affine motion, particle blocks): "
                             f"median {100 * te['median_rel_sem_tiling']:.1f} % of it, the estimate's "
                             f"{100 * te['median_rel_sem_estimate']:.1f} %; the estimate's own 95 % CI holds the tiling "
                             f"at {100 * own['frac_bc_inside_ci95']:.1f} % of the steps, so the steps are judged with "
                             f"the interval of the difference (median {te['median_widening']:.2f} x the estimate's; "
                             f"(estimate - tiling) / its SE: mean {te['z_mean']:+.2f}, sd {te['z_sd']:.2f})")
            lines.append(f"    vs the exact tiling: {figures(ch['tiling'])}")
        lines.append(f"    reference: {'the walls' if ch['reference'] == 'walls' else 'the exact tiling'} "
                     f"({ch.get('reference_why', '')})")
        verdict_ok = ch["median_ok"] and ch["each_step_ok"]
        lines.append(f"    -> median {'within' if ch['median_ok'] else 'NOT within'} {100 * MEDIAN_TOLERANCE:.0f} %, "
                     f"every step {'passes' if ch['each_step_ok'] else 'does NOT pass'}"
                     + ("" if verdict_ok else " (target missed)") + "; against the walls: "
                     + ("met" if ch["walls"]["median_ok"] and ch["walls"]["each_step_ok"] else "missed"))
    for axis, why in v.get("skipped", {}).items():
        lines.append(f"  axis {axis}: not checked ({why})")
    if "eq14" in v:
        e = v["eq14"]
        fx, fy, fz = e["box_fraction"]
        size = (f", edge {e['edge_diameters']:.2f} d, the box {' x '.join(f'{b:.1f}' for b in e['box_size_edges'])} "
                "edges" if "box_size_edges" in e else "")
        lines.append(f"  eq. 14 on the central {fx:g} x {fy:g} x {fz:g} material box ({e['particles_in_box']} particles, "
                     f"{e['tetrahedra_in_box']} persistent tetrahedra{size}; {e['series']}), time "
                     f"{e['time_first']:.4g} to {e['time_last']:.4g}:")
        lines.append(f"    ln(V/V0) of the box surface carried by the particles = {e['reference_ln_volume_ratio']:.5f}; "
                     f"volume-weighted int tr(L) dt = {e['volume_weighted_int_tr_L']:.5f} [{e['ci'][0]:.5f}, "
                     f"{e['ci'][1]:.5f}] ({100 * e['relative_difference']:+.1f} %)")
        lines.append(f"    plain mean of int tr(L) dt = {e['plain_mean_int_tr_L']:.5f}; the tetrahedra's own volume "
                     f"change = {e['tetrahedra_volumes_ln_ratio']:.5f}")
    elif "eq14_error" in v:
        lines.append(f"  eq. 14: not checked ({v['eq14_error']})")
    if v["failures"]:
        lines.append("  FAILED: " + "; ".join(v["failures"]))
    else:
        lines.append("  passed: every checked axis meets both targets" + (" and eq. 14" if "eq14" in v else ""))
    return "\n".join(lines)


def add_options(p: argparse.ArgumentParser) -> None:
    """The options of `reftri validate` that only 3D runs use."""
    p.add_argument("--boundary", default=None,
                   help="3D: the scene's raw boundary table with the wall gaps (default: boundary.csv / boundary.txt "
                        "/ dumps/boundary.txt beside the run)")
    p.add_argument("--eq14-box", nargs=3, type=float, default=(0.8, 0.8, 0.8), metavar=("FX", "FY", "FZ"),
                   help="3D: the material box of the eq. 14 check, the central FX x FY x FZ of the first persistent "
                        "frame (default 0.8 0.8 0.8)")
    p.add_argument("--eq14-series", default=None, metavar="PATH",
                   help="3D: the persistent series of the eq. 14 check (a PVD, or a run folder: its persistent/ "
                        "series, else its own), e.g. a second run with smaller persistent tetrahedra (README, eq. 14 "
                        "in 3D); default: this run's persistent/ series, else its own if persistent")
    p.add_argument("--reference", choices=list(REFERENCES), default="auto",
                   help="3D: judge the region means against d ln(span)/dt of the walls, against the exact tiling of "
                        "the region (the volume average of the particles' piecewise-linear velocity field), or auto "
                        "(default): the walls on each axis where the exact tiling itself reads within 3 %% of the wall "
                        "rate, else, where the offset is the wall layers' (exact / walls between 1 and s / s_c), the exact "
                        "tiling (the walls are then no reference for the sampled material)")
    p.add_argument("--ci", choices=["auto", "block", "simplices"], default="auto",
                   help="judge the steps with the particle-block 95 %% CIs (when the run recorded them) or with the "
                        "simplices' own (plain or stratified); auto (default): block in 3D, simplices in 2D, the "
                        "one whose measured coverage is nearer 95 %% (README, Confidence intervals)")
    p.add_argument("--exact-every", type=int, default=1,
                   help="3D: the exact tiling at every N-th VTU step (default 1)")


def run(args: argparse.Namespace) -> int:
    """`reftri validate` on a 3D run: prints the table; exit 0 passed, 1 a target missed, 2 unreadable."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            v = validate_3d(Path(args.run_dir), after=args.after, region=args.region, estimator=args.estimator,
                            boundary=getattr(args, "boundary", None), exact_every=getattr(args, "exact_every", 1),
                            reference=getattr(args, "reference", "auto"), ci=getattr(args, "ci", "auto"),
                            eq14_box=getattr(args, "eq14_box", (0.8, 0.8, 0.8)),
                            eq14_series=getattr(args, "eq14_series", None))
    except (OSError, ValueError) as exc:
        print(f"reftri validate: {exc}", file=sys.stderr)
        return 2
    print(format_table(v))
    if getattr(args, "json", None):
        Path(args.json).write_text(json.dumps(v, indent=2, default=float) + "\n")
    return 0 if v["passed"] or getattr(args, "report_only", False) else 1
