"""The 3D shear search before issue 16 (commit 1bca98a, `kinematics.shear_flow_3d`), kept as the baseline
of benchmarks/kernel3d.py: the best of 400 hemisphere directions and of one more basin, each refined by a
Riemannian Newton ascent (a compass search where Newton does not converge). Not used by reftri.
"""
from __future__ import annotations

from typing import Tuple

import numpy as np


def rate_of_deformation(L: np.ndarray) -> np.ndarray:
    return 0.5 * (L + np.swapaxes(L, -1, -2))


def _fibonacci_hemisphere(k: int) -> np.ndarray:
    i = np.arange(k) + 0.5
    z = i / k  # z in (0, 1): n and -n give the same shear magnitude
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


_GRID_3D = _fibonacci_hemisphere(400)
_IU = np.triu_indices(3)
#: monomials n_i n_j (i <= j) of the grid, doubled off the diagonal: a symmetric A gives n.A n = A6 . mono
_GRID_MONO = (_GRID_3D[:, _IU[0]] * _GRID_3D[:, _IU[1]] * np.where(_IU[0] == _IU[1], 1.0, 2.0)).T.copy()


def _tangent_basis(n: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Two unit vectors orthogonal to each unit n (M, 3) and to each other."""
    helper = np.zeros_like(n)
    use_x = np.abs(n[:, 0]) < 0.9
    helper[use_x, 0] = 1.0
    helper[~use_x, 1] = 1.0
    e1 = np.cross(n, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(n, e1)
    return e1, e2


def _shear_sq(L: np.ndarray, n: np.ndarray) -> np.ndarray:
    """f(n) = |P_n L n|^2 = |L n|^2 - (n . L n)^2: the squared max of t.L n over t orthogonal to n."""
    Ln = np.einsum("mij,mj->mi", L, n)
    return np.einsum("mi,mi->m", Ln, Ln) - np.einsum("mi,mi->m", n, Ln) ** 2


def _pattern_refine(L: np.ndarray, n: np.ndarray, step: float = 0.2, tol: float = 1e-7) -> np.ndarray:
    """Compass search of f(n) on the unit sphere in local tangent coordinates (robust, derivative-free).

    Tries 8 moves of size h per iteration, keeps the best improving one, halves h
    when none improves; stops when h < tol (value error ~ h^2 |L|^2).
    """
    M = n.shape[0]
    h = np.full(M, step)
    fn = _shear_sq(L, n)
    dirs = np.array([[1, 0], [-1, 0], [0, 1], [0, -1], [1, 1], [1, -1], [-1, 1], [-1, -1]], float)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    active = np.arange(M)
    for _ in range(200):
        if active.size == 0:
            break
        na = n[active]
        e1, e2 = _tangent_basis(na)
        best_f = fn[active].copy()
        best_n = na.copy()
        ha = h[active]
        La = L[active]
        for a, b in dirs:
            cand = na + (ha * a)[:, None] * e1 + (ha * b)[:, None] * e2
            cand /= np.linalg.norm(cand, axis=1, keepdims=True)
            fc = _shear_sq(La, cand)
            better = fc > best_f
            best_f = np.where(better, fc, best_f)
            best_n = np.where(better[:, None], cand, best_n)
        moved = best_f > fn[active]
        n[active] = best_n
        fn[active] = best_f
        h[active] = np.where(moved, ha, 0.5 * ha)
        active = active[h[active] >= tol]
    return n


def _newton_refine(L: np.ndarray, n: np.ndarray, iterations: int = 10) -> Tuple[np.ndarray, np.ndarray]:
    """Riemannian Newton ascent of f(n) = n.Bn - (n.Dn)^2 on the unit sphere, B = L^T L.

    Steps are limited to 0.3 rad and kept only if they improve f; rows leave the
    iteration once converged. Returns the directions and a mask of those that
    converged (Riemannian gradient below 1e-10 |B|).
    """
    B_all = np.einsum("mki,mkj->mij", L, L)
    D_all = rate_of_deformation(L)
    converged = np.zeros(n.shape[0], dtype=bool)
    active = np.arange(n.shape[0])
    for _ in range(iterations):
        B, D, La, na = B_all[active], D_all[active], L[active], n[active]
        scale = np.einsum("mii->m", B) + 1e-300
        Dn = np.einsum("mij,mj->mi", D, na)
        nDn = np.einsum("mi,mi->m", na, Dn)
        grad = 2.0 * np.einsum("mij,mj->mi", B, na) - 4.0 * nDn[:, None] * Dn
        hess = 2.0 * B - 8.0 * Dn[:, :, None] * Dn[:, None, :] - 4.0 * nDn[:, None, None] * D
        ng = np.einsum("mi,mi->m", na, grad)
        e1, e2 = _tangent_basis(na)
        g1 = np.einsum("mi,mi->m", e1, grad)
        g2 = np.einsum("mi,mi->m", e2, grad)
        he1 = np.einsum("mij,mj->mi", hess, e1)
        h11 = np.einsum("mi,mi->m", e1, he1) - ng
        h12 = np.einsum("mi,mi->m", e2, he1)
        h22 = np.einsum("mi,mij,mj->m", e2, hess, e2) - ng
        det = h11 * h22 - h12 * h12
        concave = (h11 < -1e-8 * scale) & (det > 1e-16 * scale * scale)
        # a stationary point reached by improving steps from the best grid direction: a maximum, or a
        # point of a flat ridge of maxima (planar motion), where the Hessian is singular
        done = np.hypot(g1, g2) < 1e-10 * scale
        converged[active[done]] = True
        with np.errstate(divide="ignore", invalid="ignore"):
            # Newton step where the Hessian is negative definite, a gradient step elsewhere
            d1 = np.where(concave, -(h22 * g1 - h12 * g2) / det, g1 / (2.0 * scale))
            d2 = np.where(concave, -(h11 * g2 - h12 * g1) / det, g2 / (2.0 * scale))
        step = np.hypot(d1, d2)
        limit = np.minimum(1.0, 0.3 / np.maximum(step, 1e-300))
        cand = na + (limit * d1)[:, None] * e1 + (limit * d2)[:, None] * e2
        cand /= np.linalg.norm(cand, axis=1, keepdims=True)
        better = ~done & (_shear_sq(La, cand) >= _shear_sq(La, na))
        n[active[better]] = cand[better]
        active = active[~done]
        if active.size == 0:
            break
    return n, converged


def _refine(L: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Newton from each start; a compass search for the starts where Newton did not converge."""
    n, ok = _newton_refine(L, n, iterations=15)
    if not ok.all():
        bad = np.flatnonzero(~ok)
        n[bad] = _pattern_refine(L[bad], n[bad].copy(), step=0.1)
    return n


def previous_shear_flow_3d(L: np.ndarray, *, chunk: int = 20000) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """3D maximum shear flow rate: max of t.L n over orthonormal (n, t) (method.md sec. 3, 3D).

    For a fixed normal n the best tangent is t = P_n L n / |P_n L n| with
    P_n = I - n n^T, so gdot_max = max_n |P_n L n|. The maximum over the sphere is
    found from the best of 400 hemisphere directions and the best one at least
    0.4 rad away from it (another basin), each refined by a
    Riemannian Newton ascent (a compass search where Newton does not converge, e.g. on
    the flat ridges of planar motion). Returns (gdot_max (M,), normal (M, 3), tangent (M, 3));
    the normal is signed so that its largest component is positive (t flips with it).
    NaN rows of L give NaN results.
    """
    L = np.asarray(L, dtype=np.float64)
    M = L.shape[0]
    gdot = np.full(M, np.nan)
    normal = np.full((M, 3), np.nan)
    tangent = np.full((M, 3), np.nan)
    good = np.flatnonzero(np.isfinite(L).all(axis=(1, 2)))
    for start in range(0, good.size, chunk):
        idx = good[start:start + chunk]
        Lc = L[idx]
        # f(n) = n.B n - (n.D n)^2 on the grid as two (m, 6) x (6, K) products
        B6 = np.einsum("mki,mkj->mij", Lc, Lc)[:, _IU[0], _IU[1]]
        D6 = rate_of_deformation(Lc)[:, _IU[0], _IU[1]]
        f = B6 @ _GRID_MONO
        f -= np.square(D6 @ _GRID_MONO)
        first = np.argmax(f, axis=1)
        # second start: the best grid direction away from the first (another basin, e.g. the conjugate plane)
        cosang = np.abs(_GRID_3D @ _GRID_3D.T)[first]  # (m, K)
        f[cosang > np.cos(0.4)] = -np.inf
        second = np.argmax(f, axis=1)
        best_n = None
        best_f = None
        for start in (first, second):
            n = _refine(Lc, _GRID_3D[start].copy())
            fn = _shear_sq(Lc, n)
            if best_n is None:
                best_n, best_f = n, fn
            else:
                better = fn > best_f
                best_n = np.where(better[:, None], n, best_n)
                best_f = np.where(better, fn, best_f)
        Ln = np.einsum("mij,mj->mi", Lc, best_n)
        t = Ln - np.einsum("mi,mi->m", best_n, Ln)[:, None] * best_n
        tn = np.linalg.norm(t, axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(tn[:, None] > 0, t / tn[:, None], _tangent_basis(best_n)[0])
        sign = np.sign(best_n[np.arange(len(idx)), np.argmax(np.abs(best_n), axis=1)])
        gdot[idx] = tn
        normal[idx] = best_n * sign[:, None]
        tangent[idx] = t * sign[:, None]
    return gdot, normal, tangent


