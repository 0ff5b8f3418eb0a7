"""Eq. 14 checked on a material region: int tr(L) dt of persistent simplices against the region's area change.

method.md eq. 14: ln[(1 + e(t)) / (1 + e(0))] = int tr(L) dt for one simplex; 1 + e = A / A_solid, so
for a set of simplices with a constant solid area it is ln(A(t)/A(0)). A region's area is the SUM of
its parts' areas, so the region's value is the area-weighted combination

    ln(A/A0)_region = ln( sum_i A_i(t) / sum_i A_i(t) exp(-int_i tr(L) dt) ),

not the plain mean of the per-simplex integrals (their mean is lower by about half their variance,
Jensen's inequality, which is large in a shear band where single simplices dilate by 10-40 %).

The reference is independent of the reference simplices: a material region (the particles whose centres
lie in the central fx x fy part of the first frame's bounding box, away from the platens' dead zones
and the free sides); its outline carried by the particle motion (linear over the Delaunay triangles
of all centres, see `material_box_area_change`); the area it encloses
at two frames, from the particle positions, gives ln(A/A0) of the region, i.e. the change of its area
fraction (the solid area inside does not change). The persistent simplices whose centroids lie in the
region at the first frame are combined as above, with a bootstrap confidence interval over simplices.

Input: the persistent simplices' VTU/PVD series (`persistent/reftri.pvd`, written by the YADE engine
with persistent_count, or by any tracker in mode='persistent'), read with `reftri.analysis.rundata.read_snapshot`
and the names of `reftri.io.schema`.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Optional

import numpy as np
from scipy.spatial import Delaunay

from reftri.analysis.rundata import read_snapshot
from reftri.core.sampling import material_tiling, tiling_measure
from reftri.core.stats import CellGrid
from reftri.io import schema
from reftri.io.vtu import read_pvd


def _read(path: Path):
    """Points (N, 2), ids, triangles, cell arrays, radii and velocities of one step of a persistent 2D series."""
    snap = read_snapshot(path)
    if snap.dim != 2 or not snap.cells.size:
        raise ValueError(f"{path}: no triangle cells (eq. 14 check is 2D)")
    for k in ("simplex_id", "int_tr_L"):
        if k not in snap.cell_data:
            raise ValueError(f"{path}: no cell array {k!r} (not a persistent-simplex series?)")
    if "id" not in snap.point_data:
        raise ValueError(f"{path}: no point array 'id'")
    n = snap.x.shape[0]
    radius = snap.radii if "radius" in snap.point_data else np.zeros(n)
    velocity = snap.velocity if snap.velocity is not None else np.zeros((n, 2))
    return snap.x, snap.ids, snap.cells, snap.cell_data, radius, velocity


def _increment_dt(pvd: Path, time: float) -> float:
    """The step's dt from the series' stats.csv when L came from position increments, else 0.

    With rate='increment' a frame's points are the midpoints of an increment and its integrals run to
    the increment's END (eq. 16), so positions are moved on by dt/2 along the increment to match.
    """
    from reftri.io.vtu import read_csv

    csv = pvd.parent / schema.STATS_NAME
    if not csv.exists():
        return 0.0
    c = read_csv(csv)
    if "dt" not in c or "time" not in c or not len(c["time"]):
        return 0.0
    i = int(np.argmin(np.abs(c["time"] - time)))
    return float(c["dt"][i]) if np.isfinite(c["dt"][i]) else 0.0


def material_box_area_change(x0: np.ndarray, ids0: np.ndarray, x1: np.ndarray, ids1: np.ndarray,
                             lo: np.ndarray, hi: np.ndarray, per_edge: int = 400) -> float:
    """ln(A1/A0) of the material box [lo, hi] at the first frame, from the particle positions.

    The particle motion is interpolated linearly over the Delaunay triangles of the centres at the first
    frame (particles present at both frames); the box outline, sampled at `per_edge` points per side, is
    carried by that map to the second frame and its area taken with the shoelace formula. This is the
    same region the simplices are selected in (centroid inside the box), so the two measure one thing;
    a tiling of the particles inside the box would instead measure a jagged polygon about half a particle
    spacing smaller on every side, whose relative change is larger by about that margin over the size.
    """
    order = np.argsort(ids1)
    pos = np.minimum(np.searchsorted(ids1[order], ids0), len(ids1) - 1)
    found = ids1[order][pos] == ids0
    p0, p1 = x0[found], x1[order][pos][found]
    t = np.linspace(0.0, 1.0, per_edge, endpoint=False)[:, None]
    c = [np.array([lo[0], lo[1]]), np.array([hi[0], lo[1]]), np.array([hi[0], hi[1]]), np.array([lo[0], hi[1]])]
    outline = np.concatenate([c[k] + t * (c[(k + 1) % 4] - c[k]) for k in range(4)])
    tri = Delaunay(p0)
    simplex = tri.find_simplex(outline)
    if (simplex < 0).any():
        raise ValueError("the material box reaches outside the particles' convex hull; use a smaller region")
    T = tri.transform[simplex]
    bary2 = np.einsum("nij,nj->ni", T[:, :2], outline - T[:, 2])
    bary = np.c_[bary2, 1.0 - bary2.sum(axis=1)]
    moved = np.einsum("nk,nkd->nd", bary, p1[tri.simplices[simplex]])

    def shoelace(q: np.ndarray) -> float:
        return 0.5 * float(np.dot(q[:, 0], np.roll(q[:, 1], -1)) - np.dot(q[:, 1], np.roll(q[:, 0], -1)))

    return float(np.log(shoelace(moved) / shoelace(outline)))


def eq14_material_region(series: Path, *, fx: float = 0.7, fy: float = 0.8, first: int = 0, last: int = -1,
                         ci: float = 0.95, n_boot: int = 2000, seed: Optional[int] = 0,
                         cell: float = 1.0) -> Dict[str, Any]:
    """The numbers of the eq. 14 check between two frames of a persistent-simplex series (module docstring)."""
    series = Path(series)
    pvd = series if series.suffix == ".pvd" else series / schema.PVD_NAME
    entries = read_pvd(pvd)
    if len(entries) < 2:
        raise ValueError(f"{pvd}: needs at least two frames, has {len(entries)}")
    (t0, f0), (t1, f1) = entries[first], entries[last]
    x0, ids0, s0, c0, radius0, v0 = _read(f0)
    x1, ids1, s1, c1, _, v1 = _read(f1)
    dt0, dt1 = _increment_dt(pvd, t0), _increment_dt(pvd, t1)
    x0, x1 = x0 + 0.5 * dt0 * v0, x1 + 0.5 * dt1 * v1  # the ends of the increments (velocity = increment / dt)
    t0, t1 = t0 + 0.5 * dt0, t1 + 0.5 * dt1
    lo, hi = x0.min(axis=0), x0.max(axis=0)
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo) * np.array([fx, fy])
    inside0 = np.all(np.abs(x0 - mid) <= half, axis=1)
    reference = material_box_area_change(x0, ids0, x1, ids1, mid - half, mid + half)

    # persistent simplices present at both frames, centroid in the region at the first one
    sid0, sid1 = c0["simplex_id"].astype(np.int64), c1["simplex_id"].astype(np.int64)
    common, i0, i1 = np.intersect1d(sid0, sid1, return_indices=True)
    cen0 = x0[s0[i0]].mean(axis=1)
    sel = np.all(np.abs(cen0 - mid) <= half, axis=1)
    dI = (c1["int_tr_L"][i1] - c0["int_tr_L"][i0])[sel]  # int tr(L) dt between the two frames
    A1 = np.abs(tiling_measure(x1, s1[i1][sel])[1])
    ok = np.isfinite(dI) & (A1 > 0)
    dI, A1 = dI[ok], A1[ok]
    if dI.size < 2:
        raise ValueError(f"{pvd}: fewer than two persistent simplices in the region")
    A0 = A1 * np.exp(-dI)  # eq. 14 per simplex: A0 = A exp(-int tr(L) dt)

    # post-stratified over cells of about one edge length of the region at the first frame (as
    # stats.area_summary): every cell counts by its area of material, whatever its number of simplices
    s_first = s0[i0][sel][ok]
    edge = float(np.median(np.linalg.norm(x0[s_first[:, 1]] - x0[s_first[:, 0]], axis=1)))
    radius = radius0 if radius0.max() > 0 else np.full(len(x0), 0.5 * edge)
    tiling = material_tiling(x0, radius)  # cells weigh by their area of material inside the box
    if tiling is None:
        raise ValueError(f"{f0}: the particle centres cannot be triangulated")
    tc, ta = tiling
    inbox = np.all(np.abs(tc - mid) <= half, axis=1)
    grid = CellGrid.over(x0[inside0], cell * edge, tc[inbox], ta[inbox])
    cell = grid.index(x0[s_first].mean(axis=1))
    u, inv, counts = np.unique(cell, return_inverse=True, return_counts=True)
    W = grid.weight[u]

    def combined(a1: np.ndarray, a0: np.ndarray, label: np.ndarray = inv) -> float:
        r = np.bincount(label, weights=a1, minlength=u.size) / np.bincount(label, weights=a0, minlength=u.size)
        return float(np.log(np.dot(W, r) / W.sum()))

    estimate = combined(A1, A0)
    # stratified bootstrap: resample the simplices inside each cell
    rng = np.random.default_rng(seed)
    by_cell = np.argsort(inv, kind="stable")
    start = np.r_[0, np.cumsum(counts)[:-1]]
    boots = np.empty(n_boot)
    for b in range(n_boot):
        pick = by_cell[start[inv[by_cell]] + (rng.random(dI.size) * counts[inv[by_cell]]).astype(np.int64)]
        boots[b] = combined(A1[pick], A0[pick], inv[pick])
    a = (1.0 - ci) / 2.0
    lo_ci, hi_ci = (float(q) for q in np.quantile(boots, [a, 1.0 - a]))
    geometric = combined(A1, np.abs(tiling_measure(x0, s_first)[1]))  # the same combination of vertex areas
    return {
        "series": str(pvd), "time_first": t0, "time_last": t1, "region_fraction": [fx, fy],
        "particles_in_region": int(inside0.sum()), "simplices_in_region": int(dI.size),
        "reference_ln_area_ratio": reference,
        "area_weighted_int_tr_L": estimate, "ci": [lo_ci, hi_ci],
        "relative_difference": (estimate - reference) / abs(reference) if reference != 0 else float("nan"),
        "plain_mean_int_tr_L": float(dI.mean()),
        "simplex_areas_ln_ratio": geometric,
    }


def format_eq14(r: Dict[str, Any]) -> str:
    fx, fy = r["region_fraction"]
    return (f"  eq. 14 on the central {fx:g} x {fy:g} material region ({r['particles_in_region']} particles, "
            f"{r['simplices_in_region']} persistent simplices), time {r['time_first']:.4g} to {r['time_last']:.4g}:\n"
            f"    ln(A/A0) from the particle positions (the box outline carried by the particle motion) = "
            f"{r['reference_ln_area_ratio']:.5f}\n"
            f"    area-weighted int tr(L) dt of the simplices = {r['area_weighted_int_tr_L']:.5f} "
            f"[{r['ci'][0]:.5f}, {r['ci'][1]:.5f}] ({100 * r['relative_difference']:+.1f}%)\n"
            f"    plain mean of int tr(L) dt = {r['plain_mean_int_tr_L']:.5f} (lower: Jensen's gap); "
            f"the simplices' own area change = {r['simplex_areas_ln_ratio']:.5f}")
