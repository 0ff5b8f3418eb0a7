"""Periodic cells: simplices that join periodic images (method.md sec. 5, applied to a periodic cell).

A periodic cell is the parallelepiped ``origin + H f`` for fractional coordinates ``f`` in [0, 1)^d along its
periodic axes; the columns of `H` are the cell vectors (YADE's ``O.cell.hSize``; LIGGGHTS' ``a = (lx, 0, 0)``,
``b = (xy, ly, 0)``, ``c = (xz, yz, lz)``). The image of a particle at ``x`` through the integer shift ``n`` is
at ``x + H n`` and moves with ``v + Hdot n``, where ``Hdot = L_cell H`` is the rate of the cell matrix: a
particle's velocity belongs to its own stored position (YADE's ``b.state.vel`` is the total velocity of its
unwrapped ``b.state.pos``; LIGGGHTS' velocity of the unwrapped position), and each image carries the cell's
motion along.

A simplex is given by particle rows and one shift per vertex (relative to the positions the frame holds).
`sample_periodic_simplices` pads the primary cell with images, samples on the padded set (`sample_simplices`)
with centres uniform over the cell grown by the snap distance, and keeps the simplices whose centroid lies in
the primary cell: every physical simplex has exactly one such representative (its translates' centroids
differ by cell vectors), so the whole cell is sampled evenly and nothing is counted twice. A simplex across
a face then has the relative vertex positions of the unwrapped particles, and the same L.
"""
from __future__ import annotations

import itertools
import math
import warnings
from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

from reftri.core.cell import PeriodicCell, cell_from_lammps, minimum_image_increment  # noqa: F401
from reftri.core.kinematics import velocity_gradient
from reftri.core.sampling import sample_simplices


# ---------------------------------------------------------------------------------------------- sampling
class _CentreBox:
    """A sampling region for the padded particles: every copy may be a vertex; centres within `bounds`."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray, inner=None):
        self.lo, self.hi, self.inner = lo, hi, inner

    def contains(self, p: np.ndarray) -> np.ndarray:
        if self.inner is not None:
            return self.inner.contains(p)
        return np.ones(np.asarray(p).shape[:-1], dtype=bool)

    @property
    def bounds(self):
        lo, hi = self.lo.copy(), self.hi.copy()
        if self.inner is not None and hasattr(self.inner, "bounds"):
            rlo, rhi = (np.asarray(b, dtype=float) for b in self.inner.bounds)
            k = min(rlo.size, lo.size)
            lo[:k], hi[:k] = np.maximum(lo[:k], rlo[:k]), np.minimum(hi[:k], rhi[:k])
        return lo, hi


def _circumradius(d: int, edge: float) -> float:
    return edge / math.sqrt(3.0) if d == 2 else edge * math.sqrt(3.0 / 8.0)


def sample_periodic_simplices(x: np.ndarray, radii: np.ndarray, cell: PeriodicCell, edge_length: float,
                              count: int, *, seed=None, region=None, exclude: Optional[np.ndarray] = None,
                              snap_tolerance: float = 0.3, avoid: Optional[Tuple[np.ndarray, np.ndarray]] = None,
                              warn: bool = True, **options) -> Tuple[np.ndarray, np.ndarray]:
    """Random reference simplices over a periodic cell, joining periodic images (module docstring).

    Parameters as `sampling.sample_simplices` (`options` passed on); `avoid` is (rows, shifts) of simplices
    already taken. Returns (rows (M, d+1) int64 into `x`, shifts (M, d+1, d) int64): vertex k of simplex j
    is at ``x[rows[j, k]] + H shifts[j, k]``. Centroids lie in the primary cell.
    """
    x = np.asarray(x, dtype=float)
    n, d = x.shape
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    empty = (np.empty((0, d + 1), dtype=np.int64), np.empty((0, d + 1, d), dtype=np.int64))
    if count <= 0 or n == 0:
        return empty
    cell, U = cell.reduced()  # shifts are found in the reduced basis and returned in the given one
    if avoid is not None:
        Uinv = np.round(np.linalg.inv(U)).astype(np.int64)
        avoid = (avoid[0], avoid[1] @ Uinv.T)
    xw, nw = cell.wrap(x)
    snap = snap_tolerance * edge_length
    reach = _circumradius(d, edge_length) + snap
    rows, shifts = cell.images(xw, 1.05 * (snap + reach))
    xp = xw[rows] + cell.shift_vectors(shifts)
    # centres: the cell grown by the snap distance (a centroid is within `snap` of its centre)
    corners = np.array(list(itertools.product((0.0, 1.0), repeat=d)))
    grow = np.where(cell.periodic, snap / cell.heights, 0.0)
    corners = np.where(cell.periodic, corners * (1 + 2 * grow) - grow, corners)
    pts = cell.origin + corners @ cell.matrix.T
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    openaxes = ~np.any(np.abs(cell.matrix[:, cell.periodic]) > 0, axis=1)  # no periodic vector reaches there
    lo[openaxes], hi[openaxes] = -np.inf, np.inf
    centre_volume = float(np.prod(np.where(openaxes, 1.0, hi - lo)))
    frac = np.abs(np.linalg.det(cell.matrix[np.ix_(~openaxes, ~openaxes)])) if (~openaxes).any() else 1.0
    share = min(1.0, frac / centre_volume) if centre_volume > 0 else 1.0
    region_p = _CentreBox(lo, hi, region)
    excl = None if exclude is None else np.asarray(exclude, dtype=bool)[rows]

    taken_keys = _keys(*empty, n)
    if avoid is not None and avoid[0].shape[0]:
        taken_keys = _keys(avoid[0], avoid[1] + nw[avoid[0]], n)
    out_r, out_s = [], []
    have = 0
    for attempt in range(4):
        need = count - have
        ask = int(math.ceil(need / share * 1.15)) + 8 * (d + 1)
        s = sample_simplices(xp, radii[rows], edge_length, ask, seed=rng, region=region_p, exclude=excl,
                             snap_tolerance=snap_tolerance, warn=False, **options)
        if s.shape[0] == 0:
            break
        cen = xp[s].mean(axis=1)
        f = cell.fractional(cen)
        inside = np.all(~cell.periodic | ((f >= 0.0) & (f < 1.0)), axis=1)
        s = s[inside]
        r, sh = rows[s], shifts[s]
        keys = _keys(r, sh, n)
        allk = np.concatenate([taken_keys, keys])
        _, first = np.unique(allk, return_index=True)
        fresh = np.zeros(allk.size, dtype=bool)
        fresh[first] = True
        fresh = fresh[taken_keys.size:]
        r, sh, keys = r[fresh][:need], sh[fresh][:need], keys[fresh][:need]
        out_r.append(r)
        out_s.append(sh)
        taken_keys = np.concatenate([taken_keys, keys])
        have += r.shape[0]
        if have >= count or s.shape[0] < 0.5 * ask * share:
            break
    if not out_r:
        r, sh = empty
    else:
        r, sh = np.concatenate(out_r), np.concatenate(out_s)
    if warn and r.shape[0] < count:
        warnings.warn(f"sample_periodic_simplices: found {r.shape[0]} of {count} simplices of edge "
                      f"{edge_length:g} in the periodic cell ({n} particles)", RuntimeWarning)
    # shifts relative to the frame's own positions (x_w = x - H n_w), in the given cell's basis
    return r.astype(np.int64), ((sh - nw[r]) @ U.T).astype(np.int64)


def _keys(rows: np.ndarray, shifts: np.ndarray, n: int) -> np.ndarray:
    """One key per physical simplex: vertices sorted by row, shifts taken relative to the first vertex's, so
    that a simplex and its translates by cell vectors get the same key."""
    d1 = rows.shape[1]
    order = np.argsort(rows, axis=1, kind="stable")
    r = np.take_along_axis(rows, order, axis=1)
    sh = np.take_along_axis(shifts, order[..., None], axis=1)
    sh = np.clip(sh - sh[:, :1] + 8, 0, 15)
    code = r * 4096 + sh[..., 0] * 256
    if sh.shape[-1] > 1:
        code = code + sh[..., 1] * 16
    if sh.shape[-1] > 2:
        code = code + sh[..., 2]
    return np.ascontiguousarray(code.astype(np.int64)).view(np.dtype((np.void, 8 * d1))).ravel()


# ---------------------------------------------------------------------------------------------- images as points
@dataclass
class ExtendedPoints:
    """The frame's points followed by the image copies its simplices use (`extend_points`)."""

    points: np.ndarray  #: (N + K, d)
    velocities: Optional[np.ndarray]  #: (N + K, d)
    simplices: np.ndarray  #: (M, d+1) rows into `points`
    image_of: np.ndarray  #: (K,) the primary row of each image copy
    shifts: np.ndarray  #: (K, d) its shift


def extend_points(points: np.ndarray, velocities: Optional[np.ndarray], rows: np.ndarray, shifts: np.ndarray,
                  matrix: np.ndarray, rate: Optional[np.ndarray]) -> ExtendedPoints:
    """Points and velocities with one copy per distinct (particle, shift != 0) the simplices use.

    An image is at ``x + H n`` moving at ``v + Hdot n`` (module docstring); simplices are renumbered to point
    at the copies, so every kernel downstream (kinematics, statistics) sees unwrapped vertices.
    """
    n, d = points.shape
    m, d1 = rows.shape
    img = np.any(shifts != 0, axis=-1)
    if not img.any():
        return ExtendedPoints(points, velocities, rows.copy(), np.empty(0, np.int64), np.empty((0, d), np.int64))
    r, s = rows[img], shifts[img]
    code = np.concatenate([r[:, None], s], axis=1)
    uniq, inv = np.unique(code, axis=0, return_inverse=True)
    src, sh = uniq[:, 0], uniq[:, 1:]
    out = rows.copy()
    out[img] = n + inv.reshape(-1)
    H = np.asarray(matrix, dtype=float)
    p = np.concatenate([points, points[src] + sh @ H.T])
    v = None
    if velocities is not None:
        Hd = np.zeros_like(H) if rate is None else np.asarray(rate, dtype=float)
        v = np.concatenate([velocities, velocities[src] + sh @ Hd.T])
    return ExtendedPoints(p, v, out, src.astype(np.int64), sh.astype(np.int64))


def periodic_tiling(x: np.ndarray, cell: PeriodicCell) -> Tuple[np.ndarray, np.ndarray]:
    """A Delaunay tiling of the periodic cell: (rows (K, d+1), shifts (K, d+1, d)), positively oriented.

    The centres padded with their images a few mean spacings deep are triangulated; the simplices whose
    centroid is in the primary cell tile it once (their volumes sum to the cell's, to rounding), each
    vertex given by its particle row and shift relative to `x` (as `sample_periodic_simplices`).
    """
    from scipy.spatial import Delaunay  # here: importing scipy.spatial costs every worker (and YADE) ~0.1 s

    x = np.asarray(x, dtype=float)
    n, d = x.shape
    cell, U = cell.reduced()
    xw, nw = cell.wrap(x)
    spacing = (cell.volume / max(n, 1)) ** (1.0 / d)
    margin = 4.0 * spacing
    for _ in range(6):
        rows, shifts = cell.images(xw, margin)
        xp = xw[rows] + cell.shift_vectors(shifts)
        s = Delaunay(xp).simplices.astype(np.int64)
        f = cell.fractional(xp[s].mean(axis=1))
        s = s[np.all(~cell.periodic | ((f >= 0.0) & (f < 1.0)), axis=1)]
        e = xp[s[:, 1:]] - xp[s[:, :1]]
        vol = np.linalg.det(e) / math.factorial(d)
        # every kept simplex must be far from the padding's edge (its circumsphere inside the padding)
        reach = np.max(np.linalg.norm(xp[s] - xp[s].mean(axis=1, keepdims=True), axis=-1))
        if 2.0 * reach < margin or not cell.periodic.all():
            break
        margin *= 1.6
    flip = vol < 0
    s[flip, 1], s[flip, 2] = s[flip, 2].copy(), s[flip, 1].copy()
    r, sh = rows[s], shifts[s]
    return r, (sh - nw[r]) @ U.T


def tiling_mean_gradient(x: np.ndarray, v: np.ndarray, cell: PeriodicCell) -> Tuple[np.ndarray, float]:
    """The volume-weighted mean L over the periodic tiling (`periodic_tiling`) and the tiled volume.

    Every simplex counts with its volume, slivers included (their L times their small volume is exact): for a
    homogeneous field v = L0 x + c (images moving at v + Hdot n, Hdot = L0 H) it returns L0 to rounding, and
    in general the cell's mean velocity gradient (1/V) sum of the simplices' volume integrals (eq. 5).
    """
    rows, shifts = periodic_tiling(x, cell)
    e = extend_points(np.asarray(x, float), np.asarray(v, float), rows, shifts, cell.matrix, cell.rate)
    P = e.points[e.simplices]
    vol = np.abs(np.linalg.det(P[:, 1:] - P[:, :1])) / math.factorial(cell.dim)
    L = velocity_gradient(e.points, e.velocities, e.simplices, degenerate_quality=0.0)
    ok = np.isfinite(L).all(axis=(1, 2))
    total = float(vol[ok].sum())
    return np.einsum("m,mij->ij", vol[ok], L[ok]) / total, total
