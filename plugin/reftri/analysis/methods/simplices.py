"""Simplex estimators: the project's random reference simplices, and Delaunay simplices of all centres.

Both compute L = V X^-1 per simplex with the core kernel (method.md eq. 1, 7);
they differ in which simplices, and in how simplex values become values at
query points.

Reference simplices (``reftri``), per query point
-------------------------------------------------
``M = per_point * hull volume / simplex volume`` random near-equilateral
simplices of edge ``edge`` mean particle diameters (reftri's one unit of triangle size, the Tracker's
``edge_diameters``: 2 x the mean radius) are sampled, and their L computed, by one step of a file-less
`reftri.Tracker` (the pipeline of every run; vertices snapped to particles; large particles preferred with
``prefer_large``; rattlers excluded with ``exclude_rattlers``, using the
frame's ``extra['coordination']`` through `reftri.rattler_mask`, i.e. fewer
than d contacts). On average ``per_point`` simplices then cover any point of the
specimen. The value at a query point is the plain mean of L over the valid
simplices that CONTAIN it (barycentric test at the evaluation configuration):
each simplex's L is the average velocity gradient over its own area, so this is
a moving average with a triangle-shaped window of the edge length, the
resolution knob of method.md sec. 5. A point no simplex contains (e^-per_point of
them in the bulk, more near free boundaries) takes the L of the nearest valid
simplex centroid within one edge length (``fallback=True``, counted in
``info['n_fallback']``), else it is invalid. Degenerate simplices (flagged by the
kernel) never contribute.

Incident fans (``reftri`` with ``field='incident'``): the per-particle field product
--------------------------------------------------------------------------------
`reftri.core.particle_fields`: at each particle the combination (``combine``:
'robust', default, or 'mean') of about ``per_point`` simplices of edge ``edge *
d50`` that have the particle as a vertex, drawn as fans sharing their snapped
vertices (compiled with numba when it is importable). The robust combination
leaves out particles whose motion the neighbours' field does not explain
(rattlers without contact data). Edge for edge its kernel is wider than the
containing one: incident simplices of edge 0.7 E have the band accuracy of
containing ones of edge E (and of a least-squares cutoff of E spacings).
At points that are not particles: the mean over the field's simplices
containing the point.

Delaunay simplices (``delaunay``), per query point
---------------------------------------------------
All Delaunay simplices of the centres (the paper's smallest-possible baseline).
At a particle centre: the area-weighted mean of L over the valid simplices
sharing that particle as a vertex (``weight='area'``, the usual nodal average;
``'equal'`` for the plain mean). At an arbitrary point: L of the containing
simplex. Simplices with |quality| below ``min_quality`` are left out (the
kernel's degeneracy threshold always applies). Particles Qhull drops
(duplicate positions) belong to no simplex and are invalid.
"""
from __future__ import annotations

import math
from typing import Any, Dict, Optional

import numpy as np
from scipy.spatial import Delaunay, cKDTree

from reftri.core.kinematics import FLAG_DEGENERATE, gradient_and_quality
from ._common import Estimator, MotionData, accumulate, rattlers_to_exclude, simplex_volume


def _invalid(q: np.ndarray, d: int, reason: str):
    Q = q.shape[0]
    return np.full((Q, d, d), np.nan), np.zeros(Q, bool), np.zeros(Q, np.int64), {"reason": reason}


def _edge_inverse(xs: np.ndarray) -> np.ndarray:
    """Inverse of X = [x^1 - x^0, ...] (columns are edges) per simplex: barycentric coordinates lam = X^-1 (p - x^0)."""
    E = xs[:, 1:, :] - xs[:, :1, :]  # (M, d, d), E[:, k] = edge k
    X = np.swapaxes(E, 1, 2)
    if X.shape[-1] == 2:
        a, b, c, e = X[:, 0, 0], X[:, 0, 1], X[:, 1, 0], X[:, 1, 1]
        det = a * e - b * c
        inv = np.empty_like(X)
        inv[:, 0, 0], inv[:, 0, 1], inv[:, 1, 0], inv[:, 1, 1] = e / det, -b / det, -c / det, a / det
        return inv
    return np.linalg.inv(X)


def _containing_pairs(q: np.ndarray, xs: np.ndarray, eps: float = 1e-9, qtree: Optional[cKDTree] = None,
                      groups: int = 3):
    """Pairs (query index, simplex index) where the simplex (M, d+1, d) contains the point (vectorized).

    Candidates come from sparse distance matrices between the query points and
    the simplex centroids, the simplices split into `groups` by their reach (largest
    centroid-to-vertex distance) so that each group is searched with its own
    radius; then each simplex's own reach, then the barycentric test, component by
    component. `qtree` may be a prebuilt cKDTree of q.
    """
    d = xs.shape[-1]
    centroids = xs.mean(axis=1)
    reach = np.sqrt(((xs - centroids[:, None, :]) ** 2).sum(-1)).max(axis=1)
    qtree = cKDTree(q) if qtree is None else qtree
    order = np.argsort(reach)
    qi_parts, sj_parts = [], []
    for part in np.array_split(order, min(groups, max(1, order.size))):
        if part.size == 0:
            continue
        rmax = float(reach[part[-1]]) * (1 + 1e-12)
        m = qtree.sparse_distance_matrix(cKDTree(centroids[part]), rmax, output_type="ndarray")
        sj = part[m["j"]]
        near = m["v"] <= reach[sj] * (1 + 1e-12)
        qi_parts.append(m["i"][near].astype(np.intp))
        sj_parts.append(sj[near])
    qi = np.concatenate(qi_parts) if qi_parts else np.empty(0, np.intp)
    sj = np.concatenate(sj_parts) if sj_parts else np.empty(0, np.intp)
    if qi.size == 0:
        return qi, sj, centroids
    inv = _edge_inverse(xs)
    rel = [q[:, k].take(qi) - xs[:, 0, k].take(sj) for k in range(d)]
    inside = None
    total = None
    for a in range(d):
        lam = inv[:, a, 0].take(sj) * rel[0]
        for k in range(1, d):
            lam += inv[:, a, k].take(sj) * rel[k]
        ok = lam >= -eps
        inside = ok if inside is None else inside & ok
        total = lam if total is None else total + lam
    inside &= total <= 1.0 + eps
    return qi[inside], sj[inside], centroids


def _orientation(x: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Signed volume factor det[x^1 - x^0, ...] per simplex."""
    xs = x[s]
    E = xs[:, 1:, :] - xs[:, :1, :]
    if E.shape[-1] == 2:
        return E[:, 0, 0] * E[:, 1, 1] - E[:, 0, 1] * E[:, 1, 0]
    return np.einsum("mi,mi->m", E[:, 0], np.cross(E[:, 1], E[:, 2]))


def inverted_between_frames(data: MotionData, s: np.ndarray) -> np.ndarray:
    """True for simplices whose orientation differs between the two frames (turned inside out); all False
    for a single frame with velocities."""
    if data.x0 is None:
        return np.zeros(s.shape[0], dtype=bool)
    return _orientation(data.x0, s) * _orientation(data.x1, s) <= 0.0


def _tracker_simplices(data: MotionData, edge: float, count: int, exclude: Optional[np.ndarray],
                       p: Dict[str, Any]):
    """One step of a file-less `reftri.Tracker` on the data: its simplices (vertex indices), L and kernel flags.

    The same sampler and kernel as every run (`Tracker.step`), at the estimator's seed; rattlers (`exclude`)
    are no vertices. Its statistics are not used here: the estimator averages L at query points instead.
    """
    import warnings

    from reftri.core.frame import Frame
    from reftri.core.tracker import Tracker, TrackerConfig

    if p["snap_tolerance"] is not None and float(p["snap_tolerance"]) != 0.3:
        raise ValueError("reftri: snap_tolerance applies to field='incident' only (the Tracker snaps within 0.3 "
                         "edge lengths)")
    config = TrackerConfig(edge_length=edge, count=count, seed=p["seed"], exclude_rattlers=False,
                           radius_quantile=float(p["radius_quantile"]), prefer_large=float(p["prefer_large"]),
                           min_quality=float(p["min_quality"]), quantities=(), area_cell=0.0)  # no statistics
    frame = Frame(data.ids, data.x, data.v, data.radii,
                  extra={} if exclude is None else {"exclude": np.asarray(exclude, dtype=bool)})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # fewer simplices than asked: n_simplices says so
        r = Tracker(config, sinks=[]).step(frame)
    return r.simplices, r.fields.L, r.fields.flags


class ReferenceSimplices(Estimator):
    """The project's method: random near-equilateral reference simplices (see the module docstring)."""

    name = "reftri"

    @classmethod
    def defaults(cls) -> Dict[str, Any]:
        return dict(
            edge=4.0,  # edge length in mean particle diameters (the Tracker's edge_diameters)
            per_point=8.0,  # mean number of simplices covering a point
            prefer_large=0.0,
            exclude_rattlers=False,
            radius_quantile=0.0,
            min_quality=0.6,
            snap_tolerance=None,  # field='incident' only; None: core.particle_fields.SNAP_TOLERANCE (the Tracker
            # samples field='containing' with the sampler's default, 0.3)
            fallback=True,
            seed=0,
            field="containing",  # or 'incident': the per-particle field product (core.particle_fields)
            combine="robust",  # field='incident' only: 'robust' or 'mean'
        )

    def _compute(self, data: MotionData, q: np.ndarray, at_particles: bool):
        p = self.params
        d = data.dim
        info: Dict[str, Any] = {}
        edge = float(p["edge"]) * data.mean_diameter
        exclude = rattlers_to_exclude(data, p["exclude_rattlers"], info)
        if p["field"] == "incident":
            return self._incident(data, q, at_particles, edge, exclude, info)
        if p["field"] != "containing":
            raise ValueError(f"reftri: field must be 'containing' or 'incident', got {p['field']!r}")
        vol = data.volume
        if vol <= 0:
            return _invalid(q, d, "flat particle set (zero hull volume): no simplex possible")
        count = int(math.ceil(float(p["per_point"]) * vol / simplex_volume(d, edge)))
        s, L, flags = _tracker_simplices(data, edge, count, exclude, p)
        info["n_simplices"] = int(s.shape[0])
        info["n_requested"] = count
        if s.shape[0] == 0:
            return _invalid(q, d, f"no simplex of edge {edge:g} could be placed")
        good = (flags & FLAG_DEGENERATE) == 0
        info["n_degenerate"] = int((~good).sum())
        inverted = inverted_between_frames(data, s)
        info["n_inverted_simplices"] = int(inverted.sum())
        good &= ~inverted
        s, L = s[good], L[good]
        if s.shape[0] == 0:
            return _invalid(q, d, "all simplices degenerate")
        xs = data.x[s]
        qi, sj, centroids = _containing_pairs(q, xs, qtree=data.tree if at_particles else None)
        Q = q.shape[0]
        n = np.bincount(qi, minlength=Q)
        Lq = np.empty((Q, d, d))
        with np.errstate(invalid="ignore", divide="ignore"):
            for a in range(d):
                for b in range(d):
                    Lq[:, a, b] = np.bincount(qi, weights=L[:, a, b].take(sj), minlength=Q) / n
        valid = n > 0
        info["n_fallback"] = 0
        if p["fallback"] and not valid.all():
            miss = np.flatnonzero(~valid)
            dist, near = cKDTree(centroids).query(q[miss], k=1, distance_upper_bound=edge)
            hit = np.isfinite(dist)
            Lq[miss[hit]] = L[near[hit]]
            valid[miss[hit]] = True
            n[miss[hit]] = 1
            info["n_fallback"] = int(hit.sum())
        return Lq, valid, n, info


    def _incident(self, data: MotionData, q: np.ndarray, at_particles: bool, edge: float, exclude, info):
        from reftri.core.particle_fields import SNAP_TOLERANCE, grid_field, particle_field

        p = self.params
        d = data.dim
        snap = SNAP_TOLERANCE if p["snap_tolerance"] is None else float(p["snap_tolerance"])
        pf = particle_field(data.x, data.v, edge, per_point=float(p["per_point"]), exclude=exclude,
                            combine=p["combine"], min_quality=float(p["min_quality"]),
                            snap_tolerance=snap, dt=data.dt, seed=int(p["seed"]),
                            fallback=bool(p["fallback"]))
        info.update(pf.info)
        if at_particles:
            return pf.L, pf.valid, pf.count, info
        # arbitrary points: the clean simplices containing each point
        qi, sj, _ = _containing_pairs(q, data.x[pf.simplices[pf.clean]])
        Lc = pf.simplex_L[pf.clean]
        Q = q.shape[0]
        n = np.bincount(qi, minlength=Q)
        Lq = np.full((Q, d, d), np.nan)
        with np.errstate(invalid="ignore", divide="ignore"):
            for a in range(d):
                for b in range(d):
                    Lq[:, a, b] = np.bincount(qi, weights=Lc[:, a, b].take(sj), minlength=Q) / n
        return Lq, n > 0, n, info


class DelaunaySimplices(Estimator):
    """Delaunay simplices of all centres, averaged onto the particles (see the module docstring)."""

    name = "delaunay"

    @classmethod
    def defaults(cls) -> Dict[str, Any]:
        return dict(min_quality=0.0, weight="area")

    def _compute(self, data: MotionData, q: np.ndarray, at_particles: bool):
        d = data.dim
        try:
            tri = Delaunay(data.x)
        except Exception as exc:  # QhullError on flat or degenerate input
            return _invalid(q, d, f"Delaunay failed: {type(exc).__name__}: {str(exc).splitlines()[0][:80]}")
        s = tri.simplices.astype(np.int64)
        L, quality, flags = gradient_and_quality(data.x, data.v, s)
        ok = ((flags & FLAG_DEGENERATE) == 0) & (np.abs(quality) >= float(self.params["min_quality"]))
        inverted = inverted_between_frames(data, s)
        ok &= ~inverted
        info: Dict[str, Any] = {"n_simplices": int(s.shape[0]), "n_left_out": int((~ok).sum()),
                                "n_inverted_simplices": int(inverted.sum())}
        Q = q.shape[0]
        if at_particles:
            if self.params["weight"] == "area":
                xs = data.x[s]
                E = xs[:, 1:, :] - xs[:, :1, :]
                w = np.abs(np.linalg.det(E)) / math.factorial(d)
            else:
                w = np.ones(s.shape[0])
            w = np.where(ok, w, 0.0)
            Lw = np.where(ok[:, None, None], L, 0.0) * w[:, None, None]
            verts = s.ravel()
            rep = np.repeat(np.arange(s.shape[0]), d + 1)
            wsum = np.bincount(verts, weights=w[rep], minlength=Q)
            n = np.bincount(verts, weights=ok[rep].astype(float), minlength=Q).astype(np.int64)
            total = accumulate(verts, Lw[rep], Q)
            with np.errstate(invalid="ignore", divide="ignore"):
                Lq = total / wsum[:, None, None]
            valid = (n > 0) & (wsum > 0)
            info["n_not_in_triangulation"] = int(Q - np.unique(verts).size)
            return Lq, valid, n, info
        idx = tri.find_simplex(q)
        inside = idx >= 0
        Lq = np.full((Q, d, d), np.nan)
        Lq[inside] = L[idx[inside]]
        valid = inside & ok[np.maximum(idx, 0)]
        return Lq, valid, valid.astype(np.int64), info
