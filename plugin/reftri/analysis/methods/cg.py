"""Kernel coarse-graining of the velocity field (Goldhirsch 2010; the MercuryCG form).

With a kernel phi of width c and particle masses m_j (``frame.extra['mass']`` or
r^d), the density and momentum fields at a point q are

    rho(q) = sum_j m_j phi(q - x_j),      p(q) = sum_j m_j v_j phi(q - x_j),

the coarse-grained velocity is V = p / rho and its gradient (analytic kernel
gradients, no finite differences)

    dV_a/dq_b = (dp_a/dq_b - V_a drho/dq_b) / rho.                               (plain)

This is NOT exact for a linear field v = L0 x + c: then V = L0 xbar + c with xbar
the mass-weighted mean position, so grad V = L0 grad xbar, and grad xbar = I only
where the particles are uniformly spread on the kernel scale (not near a free
boundary, nor in a polydisperse packing at small width). ``correct=True``
divides that factor out, L = grad V (grad xbar)^-1 with grad xbar computed in
the same pass (positions in place of velocities), which makes it exact for
linear fields (a first-order kernel correction, as in corrected SPH gradients);
a point where grad xbar is near singular is then invalid.

Kernels (``width`` in mean spacings, c = width * spacing): ``'lucy'``
phi = A (1 + 3s)(1 - s)^3, s = r/c < 1 (A = 5/(pi c^2) in 2D, 105/(16 pi c^3) in 3D);
``'gaussian'`` with standard deviation c/3, cut at 3 sd = c (same support, so the
same cost). A point where rho is below ``min_density`` times the bulk density
(total mass / hull volume) is outside the material and invalid.
``exclude_rattlers`` leaves particles with fewer than d contacts out of all sums.
"""
from __future__ import annotations

import math
from typing import Any, Dict

import numpy as np

from ._common import Estimator, MotionData, accumulate, points_near, rattlers_to_exclude, solve_right


def _kernel(name: str, dist: np.ndarray, c: float, d: int):
    """Kernel value phi and the factor g with grad_q phi(q - x_j) = g * (x_j - q)."""
    if name == "lucy":
        A = 5.0 / (math.pi * c * c) if d == 2 else 105.0 / (16.0 * math.pi * c ** 3)
        s = np.minimum(dist / c, 1.0)
        one = 1.0 - s
        phi = A * (1.0 + 3.0 * s) * one ** 3
        g = 12.0 * A * one * one / (c * c)
        return phi, g
    if name == "gaussian":
        w = c / 3.0
        phi = np.exp(-0.5 * (dist / w) ** 2) / (2.0 * math.pi * w * w) ** (d / 2.0)
        phi[dist > c] = 0.0
        return phi, phi / (w * w)
    raise ValueError(f"unknown kernel {name!r} (use 'lucy' or 'gaussian')")


class CoarseGraining(Estimator):
    """Kernel coarse-grained velocity gradient (see the module docstring)."""

    name = "cg"

    @classmethod
    def defaults(cls) -> Dict[str, Any]:
        return dict(width=4.0, kernel="lucy", correct=False, min_density=0.5, exclude_rattlers=False, rcond=1e-3)

    @property
    def exact_for_linear(self) -> bool:  # type: ignore[override]
        return bool(self.params["correct"])

    def _compute(self, data: MotionData, q: np.ndarray, at_particles: bool):
        p = self.params
        d = data.dim
        info: Dict[str, Any] = {}
        c = float(p["width"]) * data.spacing
        Q = q.shape[0]
        m_all = data.particle_mass()
        r = rattlers_to_exclude(data, p["exclude_rattlers"], info)
        if r is not None:
            m_all = np.where(r, 0.0, m_all)  # a rattler contributes nothing to any sum
        sums = self._sums_particles(data, c, m_all) if at_particles else self._sums_points(data, q, c, m_all)
        rho, grho, P, G, Px, Gx, n = sums
        with np.errstate(invalid="ignore", divide="ignore"):
            Vq = P / rho[:, None]
            gradV = (G - Vq[:, :, None] * grho[:, None, :]) / rho[:, None, None]
        vol = data.volume
        bulk = m_all.sum() / vol if vol > 0 else float(np.median(rho[rho > 0])) if (rho > 0).any() else 0.0
        ok = rho >= float(p["min_density"]) * bulk
        info["bulk_density"] = float(bulk)
        info["kernel_length"] = c
        if p["correct"]:
            with np.errstate(invalid="ignore", divide="ignore"):
                Xq = Px / rho[:, None]
                gradX = (Gx - Xq[:, :, None] * grho[:, None, :]) / rho[:, None, None]
            gradX[~np.isfinite(gradX).all(axis=(1, 2))] = 0.0
            L, ok_x = solve_right(gradV, gradX, rcond=float(p["rcond"]), symmetric=False)
            ok &= ok_x
        else:
            L = gradV
        ok &= np.isfinite(L).all(axis=(1, 2))
        return L, ok, n, info

    def _sums_particles(self, data: MotionData, c: float, m: np.ndarray):
        """Kernel sums at every particle from unordered pairs (i, j), each pair term computed once.

        With rel = x_j - x_i, dv = v_j - v_i (velocities relative to the query particle's own, a
        per-query constant that cancels in the gradient): phi is symmetric, the kernel gradient
        g rel flips sign, so for query j the terms are the same with rel -> -rel, dv -> -dv and
        the weight m_i in place of m_j. The particle itself adds m_i phi(0) to rho only.
        """
        d = data.dim
        N = data.n
        pr = data.tree.query_pairs(c, output_type="ndarray")
        i, j = pr[:, 0], pr[:, 1]
        rel = data.x[j] - data.x[i]
        dist = np.sqrt(np.einsum("pk,pk->p", rel, rel))
        phi, g = _kernel(self.params["kernel"], dist, c, d)
        mi, mj = m[i], m[j]
        dv = data.v[j] - data.v[i]

        def add(t, sign):
            return np.bincount(i, mj * t, N) + sign * np.bincount(j, mi * t, N)

        phi0, _ = _kernel(self.params["kernel"], np.zeros(1), c, d)
        rho = add(phi, 1.0) + m * phi0[0]
        grel = g[:, None] * rel
        grho = np.stack([add(grel[:, b], -1.0) for b in range(d)], axis=1)
        P = np.stack([add(dv[:, a] * phi, -1.0) for a in range(d)], axis=1)
        G = np.stack([np.stack([add(dv[:, a] * grel[:, b], 1.0) for b in range(d)], axis=1) for a in range(d)], axis=1)
        Px = Gx = None
        if self.params["correct"]:
            Px = np.stack([add(rel[:, a] * phi, -1.0) for a in range(d)], axis=1)
            Gx = np.stack([np.stack([add(rel[:, a] * grel[:, b], 1.0) for b in range(d)], axis=1)
                           for a in range(d)], axis=1)
        n = np.bincount(i, minlength=N) + np.bincount(j, minlength=N) + 1
        return rho, grho, P, G, Px, Gx, n

    def _sums_points(self, data: MotionData, q: np.ndarray, c: float, m_all: np.ndarray):
        """Kernel sums at arbitrary points: ordered pairs (point, particle)."""
        d = data.dim
        Q = q.shape[0]
        i, j = points_near(q, data.tree, c)
        rel = data.x[j] - q[i]
        dist = np.sqrt(np.einsum("pk,pk->p", rel, rel))
        phi, g = _kernel(self.params["kernel"], dist, c, d)
        m = m_all[j]
        mphi = m * phi
        grad = (m * g)[:, None] * rel  # m_j grad_q phi
        w = data.v[j]
        rho = np.bincount(i, weights=mphi, minlength=Q)
        grho = accumulate(i, grad, Q)
        P = accumulate(i, w * mphi[:, None], Q)
        G = accumulate(i, w[:, :, None] * grad[:, None, :], Q)
        Px = Gx = None
        if self.params["correct"]:
            Px = accumulate(i, rel * mphi[:, None], Q)
            Gx = accumulate(i, rel[:, :, None] * grad[:, None, :], Q)
        n = np.bincount(i, minlength=Q)
        return rho, grho, P, G, Px, Gx, n
