"""Tilings of the material: what the area (volume) means weigh their cells by (method.md sec. 6).

A boundary estimate such as D22 = -2 v_bc / H is an average over the specimen's area, voids included, so the
post-stratified means (`stats.area_summary`) weigh each cell by its area of material.

- `material_tiling`: the Delaunay simplices of the centres whose edges are all shorter than two largest
  diameters, with their centroids and signed areas (volumes): exact, and what `analysis.volumetric` uses.
"""
from __future__ import annotations

from typing import Optional

import numpy as np
from scipy.spatial import Delaunay, QhullError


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
