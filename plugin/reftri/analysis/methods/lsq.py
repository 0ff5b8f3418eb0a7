"""Least-squares neighbourhood fit (Falk & Langer 1998; Shimizu et al. 2007).

The form used by OVITO's atomic strain modifier and LAMMPS ``fix
nonaffine/displacement``: for the neighbours j of particle i within a cutoff,
with dx_j = x_j - x_i and dv_j = v_j - v_i (here velocities, or displacements
over dt at the midpoint configuration),

    V = sum_j dx_j dx_j^T,   W = sum_j dv_j dx_j^T,   L = W V^-1     (F - I = L dt for increments)

which minimizes sum_j |dv_j - L dx_j|^2 and is exact for a linear field. At a
query point that is not a particle (a grid), and for rattler query points when
rattlers are excluded, the affine fit has a free offset: dx and dv are taken
about the neighbours' mean ("mean" centring). ``centre='mean'`` forces that form
everywhere.

Knobs: ``cutoff`` in mean spacings (hull volume / N)^(1/d); ``radius_scaled``:
the pair cutoff becomes cutoff * spacing * (r_i + r_j) / (2 r_mean), so large
particles reach further (same mean reach); ``exclude_rattlers``: particles with
fewer than d contacts (frame.extra['coordination'], `reftri.rattler_mask`) are
not used as neighbours (the same information the reference simplices get).
A point with a flat or too small neighbourhood (det V < rcond (tr V/d)^d, or
fewer than d neighbours; d+1 for the mean form) is invalid.

Vectorized: all pairs from one cKDTree query (query_pairs at particles, a
sparse distance matrix at other points), the d x d sums accumulated per query
point with np.bincount, and a batched adjugate solve. No loop over particles.
"""
from __future__ import annotations

from typing import Any, Dict

import numpy as np

from ._common import Estimator, MotionData, accumulate, points_near, rattlers_to_exclude, solve_right


class LeastSquares(Estimator):
    """Falk-Langer least-squares fit of L over a cutoff neighbourhood (see the module docstring)."""

    name = "lsq"

    @classmethod
    def defaults(cls) -> Dict[str, Any]:
        return dict(cutoff=4.0, radius_scaled=False, exclude_rattlers=False, centre="particle", rcond=1e-6)

    def _compute(self, data: MotionData, q: np.ndarray, at_particles: bool):
        p = self.params
        d = data.dim
        info: Dict[str, Any] = {}
        rc = float(p["cutoff"]) * data.spacing
        rmean = float(data.radii.mean())
        reach = rc * (data.radii.max() / rmean if p["radius_scaled"] else 1.0)
        rattler = rattlers_to_exclude(data, p["exclude_rattlers"], info)
        Q = q.shape[0]
        if at_particles:
            L, n, ok_n = self._particle_form(data, rc, reach, rmean, rattler)
        else:
            L, n, ok_n = self._points_form(data, q, rc, reach, rmean)
        L, ok = L
        ok &= ok_n
        info["mean_neighbours"] = float(n.mean()) if Q else 0.0
        info["cutoff_length"] = rc
        return L, ok, n, info

    def _particle_form(self, data: MotionData, rc: float, reach: float, rmean: float, rattler):
        """At every particle, from unordered pairs (i, j): the pair terms dx dx^T and dv dx^T
        (dx = x_j - x_i, dv = v_j - v_i) are the same seen from either end (both vectors flip
        sign), so each is computed once and added to both ends; sum dx and sum dv, needed by
        the mean form, flip sign. With rattler exclusion a pair counts for i only if j is not a
        rattler, and the rattlers' own fits use the mean form."""
        d = data.dim
        N = data.n
        pr = data.tree.query_pairs(reach, output_type="ndarray")
        i, j = pr[:, 0], pr[:, 1]
        dx = data.x[j] - data.x[i]
        if self.params["radius_scaled"]:
            lim = rc * (data.radii[i] + data.radii[j]) / (2.0 * rmean)
            keep = np.einsum("pk,pk->p", dx, dx) <= lim * lim
            i, j, dx = i[keep], j[keep], dx[keep]
        dv = data.v[j] - data.v[i]
        if rattler is not None:
            wi = (~rattler[j]).astype(float)  # pair counts for i
            wj = (~rattler[i]).astype(float)  # pair counts for j
            mean_form = rattler.copy()
        else:
            wi = wj = None
            mean_form = np.zeros(N, dtype=bool)
        if self.params["centre"] == "mean":
            mean_form[:] = True

        def add(w, sign=1.0):
            if wi is None:
                return np.bincount(i, w, N) + sign * np.bincount(j, w, N)
            return np.bincount(i, w * wi, N) + sign * np.bincount(j, w * wj, N)

        V = np.empty((N, d, d))
        W = np.empty((N, d, d))
        for a in range(d):
            for b in range(a, d):
                V[:, a, b] = add(dx[:, a] * dx[:, b])
                V[:, b, a] = V[:, a, b]
            for b in range(d):
                W[:, a, b] = add(dv[:, a] * dx[:, b])
        n = np.rint(add(np.ones(i.shape[0]))).astype(np.int64)
        if mean_form.any():
            Sx = np.stack([add(dx[:, a], -1.0) for a in range(d)], axis=1)[mean_form]
            Sv = np.stack([add(dv[:, a], -1.0) for a in range(d)], axis=1)[mean_form]
            with np.errstate(invalid="ignore", divide="ignore"):
                nm = n[mean_form][:, None, None].astype(float)
                V[mean_form] -= Sx[:, :, None] * Sx[:, None, :] / nm
                W[mean_form] -= Sv[:, :, None] * Sx[:, None, :] / nm
        ok_n = n >= np.where(mean_form, d + 1, d)
        return solve_right(W, V, rcond=float(self.params["rcond"])), n, ok_n

    def _points_form(self, data, q, rc, reach, rmean):
        """At arbitrary points (a grid): ordered pairs (point, particle), mean centring (free offset)."""
        p = self.params
        d = data.dim
        rattler = rattlers_to_exclude(data, p["exclude_rattlers"], {})
        i, j = points_near(q, data.tree, reach)
        dx = data.x[j] - q[i]
        keep = None
        if p["radius_scaled"]:
            lim = rc * (data.radii[j] + rmean) / (2.0 * rmean)
            keep = np.einsum("pk,pk->p", dx, dx) <= lim * lim
        if rattler is not None:
            keep = ~rattler[j] if keep is None else keep & ~rattler[j]
        if keep is not None:
            i, j, dx = i[keep], j[keep], dx[keep]
        Q = q.shape[0]
        dv = data.v[j]
        n = np.bincount(i, minlength=Q)
        V = accumulate(i, dx[:, :, None] * dx[:, None, :], Q)
        W = accumulate(i, dv[:, :, None] * dx[:, None, :], Q)
        Sx = accumulate(i, dx, Q)
        Sv = accumulate(i, dv, Q)
        with np.errstate(invalid="ignore", divide="ignore"):
            nm = n[:, None, None].astype(float)
            V -= Sx[:, :, None] * Sx[:, None, :] / nm
            W -= Sv[:, :, None] * Sx[:, None, :] / nm
        return solve_right(W, V, rcond=float(p["rcond"])), n, n >= d + 1
