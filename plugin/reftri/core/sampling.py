"""Choosing reference simplices (method.md sec. 5).

`sample_simplices` places random, randomly oriented regular simplices of the
requested edge length and snaps their vertices to nearby eligible particles
(large ones preferred, rattlers excluded), rejecting poor, duplicate and
out-of-region results. `delaunay_simplices` is the smallest-possible baseline.
"""
from __future__ import annotations

import warnings
from typing import Optional, Union

import numpy as np
from scipy.spatial import Delaunay, cKDTree

from reftri.core.kinematics import simplex_quality

SeedLike = Union[None, int, np.random.Generator]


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


def _random_rotations(rng: np.random.Generator, count: int, d: int) -> np.ndarray:
    """Uniform random rotation matrices (count, d, d)."""
    if d == 2:
        a = rng.uniform(0.0, 2.0 * np.pi, count)
        c, s = np.cos(a), np.sin(a)
        return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    q = rng.normal(size=(count, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def _jittered_grid(rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray, count: int):
    """About `count` points, one uniform random point in each cell of a grid over [lo, hi].

    Returns (points in grid order, a random permutation of them): the caller queries the KD-tree in
    grid order (neighbouring queries walk the same branches: about a fifth faster) and then puts the
    results in the permuted order, so that any first k of them are a random subset.
    """
    span = np.maximum(hi - lo, 1e-300)
    d = span.size
    cell = (np.prod(span) / count) ** (1.0 / d)
    shape = np.maximum(1, np.round(span / cell)).astype(int)
    idx = np.stack(np.meshgrid(*[np.arange(k) for k in shape], indexing="ij"), -1).reshape(-1, d)
    pts = lo + (idx + rng.random(idx.shape)) * (span / shape)
    return pts, rng.permutation(len(pts))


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
    x : (N, d) particle centres; radii : (N,) radii.
    edge_length : requested edge length (the resolution knob: 4-6 mean diameters resolve a band).
    count : number of simplices wanted.
    seed : int or Generator, for reproducible samples.
    region : Box or Polygon (or anything with `contains`): all vertices must lie inside it.
    exclude : (N,) bool, particles that may not be vertices (e.g. rattlers, `rattler_mask`).
    radius_quantile : only particles with radius at or above this quantile may be vertices.
    prefer_large : weight in [0, inf): each vertex snaps to the candidate among its 4
        nearest minimizing distance/edge - prefer_large * radius/max_radius.
    min_quality : reject simplices below this quality (1 = equilateral).
    snap_tolerance : reject if a vertex had to move more than this fraction of the edge.
    avoid : (K, d+1) simplices to treat as already taken (no duplicates of them are returned).
    stratified : the first round's centres are jittered-grid (one uniform point per cell of a grid
        over the sampling box) rather than independent uniform points: still random and
        overlapping, but every part of the region gets its share, which lowers the variance of
        region means when the field is localized (a band); later rounds (refills) are uniform.

    Returns
    -------
    (M, d+1) int64 particle indices, M <= count, positively oriented, no two
    simplices sharing the same vertex set. Warns if fewer than `count` were found.
    """
    x = np.asarray(x, dtype=float)
    if x.ndim != 2 or x.shape[1] not in (2, 3):
        raise ValueError(f"positions must have shape (N, 2) or (N, 3), got {x.shape}")
    n, d = x.shape
    radii = np.asarray(radii, dtype=float)
    if radii.shape != (n,):
        raise ValueError(f"radii must have shape ({n},), got {radii.shape}")
    if not (np.isfinite(edge_length) and edge_length > 0):
        raise ValueError(f"edge_length must be positive, got {edge_length}")
    count = int(count)
    if count < 0:
        raise ValueError(f"count must be >= 0, got {count}")
    bad = np.flatnonzero(~np.isfinite(x).all(axis=1))
    if bad.size:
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
    tree = cKDTree(x[cand])
    if region is not None and hasattr(region, "bounds"):
        lo, hi = (np.asarray(b, dtype=float)[:d] for b in region.bounds)
        lo = np.maximum(lo, x[cand].min(axis=0)[: lo.size])
        hi = np.minimum(hi, x[cand].max(axis=0)[: hi.size])
        if lo.size < d:  # a 2D box over 3D points
            lo = np.r_[lo, x[cand, lo.size:].min(axis=0)]
            hi = np.r_[hi, x[cand, hi.size:].max(axis=0)]
    else:
        lo, hi = x[cand].min(axis=0), x[cand].max(axis=0)
    template = _regular_simplex(d, edge_length)
    k = 1 if prefer_large <= 0 else min(4, cand.size)
    rmax = radii[cand].max()

    def canonical(s: np.ndarray) -> np.ndarray:
        """Sorted vertex indices, packed into one int64 key per simplex when N^(d+1) fits (fast 1D unique)."""
        srt = np.sort(s, axis=1)
        if float(n) ** (d + 1) < 2.0 ** 62:
            key = srt[:, 0].astype(np.int64)
            for k in range(1, d + 1):
                key = key * n + srt[:, k]
            return key
        return srt

    taken = canonical(np.empty((0, d + 1), dtype=np.int64) if avoid is None else np.asarray(avoid, dtype=np.int64))
    n_avoid = taken.shape[0]
    chosen = []
    have = 0
    for _ in range(max_rounds):
        need = count - have
        if need <= 0:
            break
        # first round: in a dense packing about 85 % of the candidates pass (the rest reach past the
        # boundary); refills: whatever is missing, twice over
        batch = int(need * (2.0 if chosen else 1.25)) + 32
        order = None
        if stratified and not chosen:
            centres, order = _jittered_grid(rng, lo, hi, batch)
            batch = centres.shape[0]
        else:
            centres = rng.uniform(lo, hi, size=(batch, d))
        R = _random_rotations(rng, batch, d)
        ideal = centres[:, None, :] + np.matmul(R, template.T).transpose(0, 2, 1)  # (B, d+1, d)
        dist, nbr = tree.query(ideal.reshape(-1, d), k=k, distance_upper_bound=snap_tolerance * edge_length * 1.0001)
        if order is not None:  # back to random order (queried in grid order)
            rows = (order[:, None] * (d + 1) + np.arange(d + 1)).ravel()
            dist, nbr = dist[rows], nbr[rows]
        nbr = np.minimum(nbr, cand.size - 1)  # misses come back as index cand.size with dist inf
        if k > 1:
            score = dist / edge_length - prefer_large * radii[cand[nbr]] / rmax
            score[dist > snap_tolerance * edge_length] = np.inf
            pick = np.argmin(score, axis=1)
            rows = np.arange(dist.shape[0])
            dist, nbr = dist[rows, pick], nbr[rows, pick]
        dist = dist.reshape(batch, d + 1)
        s = cand[nbr.reshape(batch, d + 1)]
        keep = np.all(dist <= snap_tolerance * edge_length, axis=1)
        srt = np.sort(s, axis=1)
        keep &= np.all(srt[:, 1:] != srt[:, :-1], axis=1)
        s = s[keep]
        if s.shape[0] == 0:
            continue
        q = simplex_quality(x, s)
        flip = q < 0
        s[flip, 1], s[flip, 2] = s[flip, 2].copy(), s[flip, 1].copy()
        s = s[np.abs(q) >= min_quality]
        if s.shape[0] == 0:
            continue
        # drop duplicates, within the batch and against what is taken (first occurrence wins)
        allc = np.concatenate([taken, canonical(s)])
        _, first = np.unique(allc, axis=0 if allc.ndim == 2 else None, return_index=True)
        fresh = np.zeros(allc.shape[0], dtype=bool)
        fresh[first] = True
        fresh = fresh[taken.shape[0]:]
        s = s[fresh][:need]
        chosen.append(s)
        taken = np.concatenate([taken, canonical(s)])
        have += s.shape[0]
    out = np.concatenate(chosen) if chosen else empty
    if warn and out.shape[0] < count:
        warnings.warn(
            f"sample_simplices: found {out.shape[0]} of {count} simplices of edge {edge_length:g} "
            f"({cand.size} eligible particles, {n_avoid} avoided); the region may be too small or the edge "
            "too short for the particle spacing",
            RuntimeWarning,
        )
    return out.astype(np.int64)


def delaunay_simplices(x: np.ndarray, *, positive: bool = True) -> np.ndarray:
    """Delaunay simplices of all centres (scipy.spatial.Delaunay): the extreme small baseline (sec. 5).

    Returned positively oriented; slivers are kept (the kinematics flags them degenerate).
    """
    x = np.asarray(x, dtype=float)
    if x.ndim != 2 or x.shape[1] not in (2, 3):
        raise ValueError(f"positions must have shape (N, 2) or (N, 3), got {x.shape}")
    if x.shape[0] < x.shape[1] + 1:
        raise ValueError(f"Delaunay needs at least {x.shape[1] + 1} points, got {x.shape[0]}")
    s = Delaunay(x).simplices.astype(np.int64)
    if positive:
        q = simplex_quality(x, s)
        flip = q < 0
        s[flip, 1], s[flip, 2] = s[flip, 2].copy(), s[flip, 1].copy()
    return s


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
    try:
        s = Delaunay(x).simplices.astype(np.int64)
    except Exception:  # scipy's QhullError: flat or degenerate point sets (e.g. a 3D frame of coplanar centres)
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
