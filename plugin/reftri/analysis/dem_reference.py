"""The reference field of real DEM frames (issue #16 item 8): what an estimator at resolution w should give.

DEM frames have no exact L per particle. The reference is the exact piecewise-linear velocity field of a
Delaunay tiling of ALL centres (method.md eq. 1 on every Delaunay simplex: the field that interpolates every
particle's velocity linearly), averaged over the estimator's own window: the disk (ball) of radius w about each
particle, w the estimator's length knob (`window_radius`). Averaging a piecewise-constant gradient over a disk is
computed on a raster: the tiling (without the long simplices that bridge the hull, `LONG_EDGE`) is sampled on a regular grid of spacing h (a few nodes per particle spacing;
each node takes the L of the simplex containing it, nodes outside the hull none), the grid is convolved with the
disk (FFT), divided by the convolved hull indicator (a window cut by the specimen's edge averages over its part
inside), and read at the particles by linear interpolation. w = 0 (estimators without a window: the Delaunay
star, YADE's tessellation) gives the volume-weighted mean over the Delaunay simplices incident to the particle.

The scale of the errors: |mean L|_F over the scored particles' region (the volume-weighted Delaunay mean over
the simplices whose centroids lie in it), the macroscopic rate of the frames.
"""
from __future__ import annotations

import math
from typing import Any, Dict, Optional, Tuple

import numpy as np

from reftri.core.kinematics import velocity_gradient


#: Delaunay simplices with an edge longer than this many median edges (hull bridges) are not material
LONG_EDGE = 4.0


def window_radius(method: str, params: Dict[str, Any], spacing: float, mean_diameter: float) -> float:
    """The window (disk or ball radius, length units) that matches an estimator's resolution: its own length
    knob. lsq / ovito: the neighbour cutoff (x spacing); cg: the kernel width (x spacing); reftri (simplices
    containing the point, or incident to the particle): the simplex edge (x the mean particle diameter, the
    estimator's unit); delaunay and yade_tw: 0."""
    if method in ("lsq", "ovito"):
        return float(params.get("cutoff", 4.0)) * spacing
    if method == "cg":
        return float(params.get("width", 4.0)) * spacing
    if method == "reftri":
        return float(params.get("edge", 4.0)) * mean_diameter
    return 0.0


class DelaunayReference:
    """Delaunay tiling of all centres x (N, d) with velocities v and its windowed means (module docstring)."""

    def __init__(self, x: np.ndarray, v: np.ndarray, *, nodes_per_spacing: Optional[float] = None):
        from scipy.spatial import Delaunay

        x = np.ascontiguousarray(x, dtype=np.float64)
        v = np.ascontiguousarray(v, dtype=np.float64)
        self.x, self.v = x, v
        self.n, self.d = x.shape
        self.tri = Delaunay(x)
        S = self.tri.simplices
        E = x[S[:, 1:]] - x[S[:, :1]]
        self.volume = np.abs(np.linalg.det(E)) / math.factorial(self.d)
        ok = self.volume > 1e-12 * float(np.median(self.volume))  # flat hull slivers carry no area
        # long simplices along the convex hull bridge concave parts of the specimen's outline: not material,
        # and the velocity is not linear along them. An interior Delaunay edge of a packing is shorter than
        # LONG_EDGE x the median edge; longer ones are left out (the window means then use the rest)
        k = self.d + 1
        edges = np.stack([np.linalg.norm(x[S[:, i]] - x[S[:, j]], axis=1) for i in range(k) for j in range(i + 1, k)], 1)
        ok &= edges.max(axis=1) <= LONG_EDGE * float(np.median(edges))
        L = np.zeros((S.shape[0], self.d, self.d))
        L[ok] = velocity_gradient(x, v, S[ok])
        ok &= np.isfinite(L).all(axis=(1, 2))  # velocity_gradient's degenerate flag (NaN): hull slivers
        L[~ok] = 0.0
        self.L = L
        self.ok = ok
        lo, hi = x.min(axis=0), x.max(axis=0)
        self.spacing = float((np.prod(hi - lo) / self.n) ** (1.0 / self.d))
        self.h = self.spacing / (nodes_per_spacing or (5.0 if self.d == 2 else 3.0))
        self._raster: Optional[Tuple[np.ndarray, np.ndarray, np.ndarray]] = None  # origin, node L, inside
        self._cache: Dict[float, np.ndarray] = {}

    # ------------------------------------------------------------------ pieces
    def star_mean(self) -> np.ndarray:
        """(N, d, d): the volume-weighted mean of L over the Delaunay simplices incident to each particle."""
        S = self.tri.simplices[self.ok]
        w = self.volume[self.ok]
        Lw = self.L[self.ok].reshape(-1, self.d * self.d) * w[:, None]
        tot = np.zeros((self.n, self.d * self.d))
        wt = np.zeros(self.n)
        for k in range(self.d + 1):
            for a in range(self.d * self.d):
                tot[:, a] += np.bincount(S[:, k], weights=Lw[:, a], minlength=self.n)
            wt += np.bincount(S[:, k], weights=w, minlength=self.n)
        with np.errstate(invalid="ignore", divide="ignore"):
            return (tot / wt[:, None]).reshape(self.n, self.d, self.d)

    def _raster_field(self) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Grid origin, the L of each node's simplex (grid shape + (d*d,), 0 outside) and the inside mask
        (grid shape), axes in the order of x (i, j[, k])."""
        from reftri.core.particle_fields import raster_simplices

        lo = self.x.min(axis=0)
        shape = np.floor((self.x.max(axis=0) - lo) / self.h).astype(np.int64) + 1
        tot, cnt = raster_simplices(self.x, self.tri.simplices, self.L, self.ok, lo, self.h, shape)
        G = np.zeros_like(tot)
        has = cnt > 0
        G[has] = tot[has] / cnt[has, None]
        ij = tuple(int(v) for v in shape[::-1])  # VTK order (x fastest) -> axes (i, j[, k])
        G = np.ascontiguousarray(G.reshape(ij + (self.d * self.d,)).transpose(tuple(range(self.d))[::-1] + (self.d,)))
        inside = np.ascontiguousarray(has.reshape(ij).T).astype(np.float64)
        return lo, G, inside

    def window_mean(self, radius: float) -> np.ndarray:
        """(N, d, d): the mean of the tiling's L over the disk (ball) of `radius` about each particle, within the
        hull; radius 0: `star_mean`. NaN where the window holds no node of the tiling."""
        key = round(float(radius) / self.h, 6)
        if key in self._cache:
            return self._cache[key]
        if radius <= 0.5 * self.h:
            out = self.star_mean()
            self._cache[key] = out
            return out
        from scipy.ndimage import map_coordinates
        from scipy.signal import fftconvolve

        r_nodes = int(math.ceil(radius / self.h))
        if self._raster is None:  # nodes outside the hull are zeros, as is the FFT's padding
            self._raster = self._raster_field()
        lo, G, inside = self._raster
        k = np.arange(-r_nodes, r_nodes + 1) * self.h
        grid = np.meshgrid(*([k] * self.d), indexing="ij")
        disk = (sum(g * g for g in grid) <= radius * radius).astype(np.float64)
        den = fftconvolve(inside, disk, mode="same")
        coords = ((self.x - lo) / self.h).T
        den_p = map_coordinates(den, coords, order=1, mode="nearest")
        out = np.empty((self.n, self.d * self.d))
        for a in range(self.d * self.d):
            num = fftconvolve(G[..., a], disk, mode="same")
            out[:, a] = map_coordinates(num, coords, order=1, mode="nearest")
        with np.errstate(invalid="ignore", divide="ignore"):
            out = np.where(den_p[:, None] > 0.5, out / den_p[:, None], np.nan)
        out = out.reshape(self.n, self.d, self.d)
        self._cache[key] = out
        return out

    def macroscopic(self, region: np.ndarray) -> np.ndarray:
        """(d, d): the volume-weighted mean L of the simplices whose centroid is nearest a particle of `region`
        (a mask over the particles); the whole tiling when no centroid qualifies."""
        from scipy.spatial import cKDTree

        cent = self.x[self.tri.simplices].mean(axis=1)
        near = cKDTree(self.x).query(cent, k=1)[1]
        use = self.ok & np.asarray(region, dtype=bool)[near]
        if not use.any():
            use = self.ok
        w = self.volume[use]
        return np.einsum("m,mab->ab", w, self.L[use]) / w.sum()
