"""Kinematics of reference simplices: L, D, W, shear flow, quality (method.md secs. 1-3).

Everything here is vectorized over M simplices: positions `x` (N, d), velocities
`v` (N, d) and vertex indices `simplices` (M, d+1); no Python loop over
simplices. 2D works on contiguous component arrays (one `take` per vertex and
coordinate, the inverse written out as adjugate over determinant); 3D runs the
compiled kernels of `reftri.core.kernel3d` (numba, loaded on first 3D use), which also find the 3D
shear plane (a certified maximization, see there).

Flag bits per simplex (`SimplexFields.flags`, int8, OR-ed together):

- FLAG_FLIPPED (1): negative orientation; L is still right.
- FLAG_DEGENERATE (2): |quality| below the threshold (or not finite); L and every rate are NaN and
  never averaged in.
- FLAG_MISSING (4): a vertex particle is absent from the frame (persistent simplices, set by the tracker).
- FLAG_NO_SHEAR_PLANE (8): no shear plane is distinguished: the deviatoric rate of deformation is zero,
  |dev D|_F <= SHEAR_PLANE_RTOL |L|_F (zero field, rigid rotation, isotropic L = aI, or any sum of these;
  2D: R = 0 in eqs. 9-11). gdot_max is still defined (|v12 - v21|/2 in 2D, |omega| in 3D) and the simplex
  stays valid, but theta (2D) and normal, tangent (3D) are NaN there, from every code path.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

from reftri.core.frame import nonfinite_rows

#: Flag bits per simplex (OVITO habit: invalid items are flagged, never given a made-up value).
FLAG_OK = 0
FLAG_FLIPPED = 1  #: negative orientation (still valid: L is right).
FLAG_DEGENERATE = 2  #: |quality| below threshold: L is NaN and never averaged in.
FLAG_MISSING = 4  #: a vertex particle is absent from the frame (persistent simplices).
FLAG_NO_SHEAR_PLANE = 8  #: zero deviatoric D: gdot_max defined, shear plane direction NaN (still valid).

#: Default |quality| below which a simplex is degenerate (1 = equilateral, 0 = flat).
DEGENERATE_QUALITY = 1e-2

#: |dev D|_F <= SHEAR_PLANE_RTOL |L|_F means no distinguished shear plane (FLAG_NO_SHEAR_PLANE): below
#: this the direction would be set by the rounding of L (relative error ~1e-15 times the condition of X).
SHEAR_PLANE_RTOL = 1e-10

_SQRT3 = np.sqrt(3.0)
_SQRT2 = np.sqrt(2.0)


def _kernel3d():
    """The compiled 3D kernels, imported on first use (loading numba takes a few tenths of a second)."""
    from reftri.core import kernel3d

    return kernel3d


# ----------------------------------------------------------------------------- checks
def _check_simplices(simplices: np.ndarray, n: int, d: int) -> np.ndarray:
    s = np.asarray(simplices)
    if s.ndim != 2 or s.shape[1] != d + 1:
        raise ValueError(f"simplices must have shape (M, {d + 1}) for d = {d}, got {s.shape}")
    if not np.issubdtype(s.dtype, np.integer):
        raise ValueError(f"simplices must be integer particle indices, got dtype {s.dtype}")
    if s.size and (s.min() < 0 or s.max() >= n):
        bad = np.unique(s[(s < 0) | (s >= n)])
        raise ValueError(f"simplex vertex indices out of range [0, {n}): {bad[:10].tolist()}")
    return s


def _check_points(a: np.ndarray, name: str, d: int | None = None) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] not in (2, 3) or (d is not None and a.shape[1] != d):
        raise ValueError(f"{name} must have shape (N, 2) or (N, 3) matching positions, got {a.shape}")
    return a


def _check_finite_used(arrays: dict, simplices: np.ndarray) -> None:
    """Raise a ValueError naming particle indices used by simplices that hold NaN/inf."""
    used = None
    flat = simplices.ravel()
    for name, a in arrays.items():
        # only the vertices' rows matter: with fewer vertex entries than rows (10^6 particles, 12,000 triangles)
        # checking those is the cheaper test, and it decides the same (a bad row used is among them)
        if np.isfinite(a.take(flat, axis=0) if flat.size < a.shape[0] else a).all():
            continue
        if used is None:
            used = np.zeros(a.shape[0], dtype=bool)
            used[flat] = True
        bad = nonfinite_rows(a)
        bad_used = bad[used[bad]]
        if bad_used.size:
            raise ValueError(
                f"non-finite {name} for particle indices {bad_used[:10].tolist()}"
                + (f" and {bad_used.size - 10} more" if bad_used.size > 10 else "")
                + " (vertices of reference simplices)"
            )


def _velocity_inputs(x, v, simplices):
    """Checked (x, v, simplices) of the velocity form: shapes, index range, finite vertices."""
    x = _check_points(x, "positions")
    v = _check_points(v, "velocities", x.shape[1])
    if v.shape[0] != x.shape[0]:
        raise ValueError(f"{x.shape[0]} positions but {v.shape[0]} velocities")
    s = _check_simplices(simplices, x.shape[0], x.shape[1])
    if x.shape[0] > s.size:
        # far more particles than vertex entries (10^6 particles, 12,000 triangles): each vertex's row gathered
        # once (one cache line for all its components; the kernels' per-component gathers from the whole arrays
        # were 12 random reads per triangle), then the simplices renumbered over those rows. The same numbers,
        # so the same results; a non-finite vertex is named below by its own index. take(axis=0), not x[flat]:
        # the same rows, but numpy's fancy indexing of an (N, d) array copies row by row through its general
        # iterator (4.9 against 0.8 ms for both arrays in the 10^6-particle step, its rows not in cache)
        flat = s.ravel()
        xs, vs = x.take(flat, axis=0), v.take(flat, axis=0)
        if np.isfinite(xs).all() and np.isfinite(vs).all():
            return xs, vs, np.arange(flat.size, dtype=np.int64).reshape(s.shape)
    _check_finite_used({"position": x, "velocity": v}, s)
    return x, v, s


def _position_inputs(x0, x1, dt, simplices):
    """Checked (x0, x1, simplices) of the position-increment form; dt must be finite and positive."""
    x0 = _check_points(x0, "positions x0")
    x1 = _check_points(x1, "positions x1", x0.shape[1])
    if x1.shape[0] != x0.shape[0]:
        raise ValueError(f"{x0.shape[0]} positions in x0 but {x1.shape[0]} in x1")
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be finite and positive, got {dt}")
    s = _check_simplices(simplices, x0.shape[0], x0.shape[1])
    _check_finite_used({"position x0": x0, "position x1": x1}, s)
    return x0, x1, s


# ----------------------------------------------------------------------------- core kernel
def _edges(xs: np.ndarray) -> np.ndarray:
    """Edge vectors from vertex 0, shape (M, d, d) with edges along axis 1: E[:, k] = x^{k+1} - x^0."""
    return xs[:, 1:, :] - xs[:, :1, :]


def _gradient_from_edges(E: np.ndarray, F: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """L = V X^-1 (eq. 1, 5) from edge vectors E of positions and F of velocities (3D without numba).

    E, F have shape (M, d, d) with E[:, k] the k-th edge (so X = E^T per simplex).
    Returns (L, det) where det = det X (signed: 2A in 2D, 6V in 3D).
    """
    d = E.shape[-1]
    if d == 2:
        e1x, e1y = E[:, 0, 0], E[:, 0, 1]
        e2x, e2y = E[:, 1, 0], E[:, 1, 1]
        f1x, f1y = F[:, 0, 0], F[:, 0, 1]
        f2x, f2y = F[:, 1, 0], F[:, 1, 1]
        det = e1x * e2y - e2x * e1y
        L = np.empty((E.shape[0], 2, 2))
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            # rows of X^-1 are (e2y, -e2x)/det and (-e1y, e1x)/det (paper eq. 16 form)
            L[:, 0, 0] = (f1x * e2y - f2x * e1y) * inv
            L[:, 0, 1] = (f2x * e1x - f1x * e2x) * inv
            L[:, 1, 0] = (f1y * e2y - f2y * e1y) * inv
            L[:, 1, 1] = (f2y * e1x - f1y * e2x) * inv
        return L, det
    # 3D: X^-1 rows are the cofactor vectors c_k / det, c1 = e2 x e3, c2 = e3 x e1, c3 = e1 x e2
    e1, e2, e3 = E[:, 0], E[:, 1], E[:, 2]
    c1 = np.cross(e2, e3)
    c2 = np.cross(e3, e1)
    c3 = np.cross(e1, e2)
    det = np.einsum("ij,ij->i", e1, c1)
    # L = sum_k f_k (outer) c_k / det
    L = (F[:, 0, :, None] * c1[:, None, :] + F[:, 1, :, None] * c2[:, None, :] + F[:, 2, :, None] * c3[:, None, :])
    with np.errstate(divide="ignore", invalid="ignore"):
        L *= (1.0 / det)[:, None, None]
    return L, det


def _quality_from_edges(E: np.ndarray, det: np.ndarray) -> np.ndarray:
    """Signed shape quality: 1 for an equilateral simplex, 0 when flat, < 0 when flipped.

    2D: q = 4 sqrt(3) A / (sum of squared edge lengths); 3D: q = 6 sqrt(2) V / l_rms^3
    with l_rms the root mean square of the six edge lengths.
    """
    d = E.shape[-1]
    sq = np.einsum("mkd,mkd->m", E, E)  # edges from vertex 0
    if d == 2:
        opp = E[:, 1] - E[:, 0]
        sq = sq + np.einsum("md,md->m", opp, opp)
        with np.errstate(divide="ignore", invalid="ignore"):
            return 2.0 * _SQRT3 * det / sq
    for a, b in ((0, 1), (0, 2), (1, 2)):
        opp = E[:, b] - E[:, a]
        sq = sq + np.einsum("md,md->m", opp, opp)
    with np.errstate(divide="ignore", invalid="ignore"):
        return _SQRT2 * det / (sq / 6.0) ** 1.5


def flags_from_quality(quality: np.ndarray, degenerate_quality: float = DEGENERATE_QUALITY) -> np.ndarray:
    """Flag bits per simplex: FLIPPED for negative orientation, DEGENERATE below the threshold."""
    q = np.asarray(quality)
    flipped = (q < 0).view(np.int8)
    degenerate = (~(np.abs(q) >= degenerate_quality)).view(np.int8)  # NaN counts as degenerate
    return flipped * np.int8(FLAG_FLIPPED) + degenerate * np.int8(FLAG_DEGENERATE)


def _flag_degenerate(L: np.ndarray, E: np.ndarray, det: np.ndarray, degenerate_quality: float):
    """(L with NaN on degenerate simplices, quality, flags) from edges E and det X."""
    q = _quality_from_edges(E, det)
    flags = flags_from_quality(q, degenerate_quality)
    L[(flags & FLAG_DEGENERATE) != 0] = np.nan
    return L, q, flags


def simplex_quality(x: np.ndarray, simplices: np.ndarray) -> np.ndarray:
    """Signed quality of each simplex (1 equilateral, 0 flat, negative flipped); see `_quality_from_edges`."""
    x = _check_points(x, "positions")
    s = _check_simplices(simplices, x.shape[0], x.shape[1])
    E = _edges(x[s])
    d = x.shape[1]
    if d == 2:
        det = E[:, 0, 0] * E[:, 1, 1] - E[:, 1, 0] * E[:, 0, 1]
    else:
        det = np.einsum("ij,ij->i", E[:, 0], np.cross(E[:, 1], E[:, 2]))
    return _quality_from_edges(E, det)


def _gradient_2d(x: np.ndarray, v: np.ndarray, s: np.ndarray, degenerate_quality: float):
    """L = V X^-1 (eqs. 1, 5) of triangles with quality and flags, on component arrays.

    Gathers each coordinate component with `take` on contiguous 1D arrays and works in place: no
    (M, 3, 2) intermediates and no strided copies. The rows of X^-1 are (e2y, -e2x)/det and
    (-e1y, e1x)/det (paper eq. 16 form). Returns (L component-major (2, 2, M), quality, flags, scratch):
    scratch holds nine free (M,) buffers for the caller.
    """
    X = np.ascontiguousarray(x.T)
    V = np.ascontiguousarray(v.T)
    i0, i1, i2 = np.ascontiguousarray(s.T)
    e1x = X[0].take(i1); e1x -= (ax := X[0].take(i0)); e2x = X[0].take(i2); e2x -= ax  # noqa: E702
    e1y = X[1].take(i1); e1y -= (ay := X[1].take(i0)); e2y = X[1].take(i2); e2y -= ay  # noqa: E702
    f1x = V[0].take(i1); f1x -= (ux := V[0].take(i0)); f2x = V[0].take(i2); f2x -= ux  # noqa: E702
    f1y = V[1].take(i1); f1y -= (uy := V[1].take(i0)); f2y = V[1].take(i2); f2y -= uy  # noqa: E702
    tmp = ax  # reuse a gathered buffer as scratch
    det = np.multiply(e1x, e2y, out=ay)
    det -= np.multiply(e2x, e1y, out=tmp)
    sq = np.multiply(e1x, e1x, out=ux)
    sq += np.multiply(e1y, e1y, out=tmp)
    sq += np.multiply(e2x, e2x, out=tmp)
    sq += np.multiply(e2y, e2y, out=tmp)
    sq -= np.multiply(e1x, e2x, out=tmp)
    sq -= np.multiply(e1y, e2y, out=tmp)  # |e1|^2 + |e2|^2 - e1.e2 = half the sum of squared edges
    M = s.shape[0]
    Lc = np.empty((2, 2, M))
    with np.errstate(divide="ignore", invalid="ignore"):
        quality = np.divide(det, sq, out=uy)
        quality *= _SQRT3  # = 4 sqrt(3) A / sum of squared edges
        inv = np.divide(1.0, det, out=sq)
        for (r, c), (p, q, m, n) in (
            ((0, 0), (f1x, e2y, f2x, e1y)),
            ((0, 1), (f2x, e1x, f1x, e2x)),
            ((1, 0), (f1y, e2y, f2y, e1y)),
            ((1, 1), (f2y, e1x, f1y, e2x)),
        ):
            out = np.multiply(p, q, out=Lc[r, c])
            out -= np.multiply(m, n, out=tmp)
            out *= inv
    flags = flags_from_quality(quality, degenerate_quality)
    degenerate = (flags & FLAG_DEGENERATE) != 0
    if degenerate.any():
        Lc[:, :, degenerate] = np.nan
    return Lc, quality, flags, [e1x, e1y, e2x, f1x, f1y, f2x, ax, ay, e2y]


def _gradient(x: np.ndarray, v: np.ndarray, s: np.ndarray, degenerate_quality: float):
    """(L (M, d, d), quality, flags) of checked inputs: 2D on component arrays, 3D by the compiled kernel."""
    if x.shape[1] == 2:
        Lc, q, flags, _ = _gradient_2d(x, v, s, degenerate_quality)
        return Lc.transpose(2, 0, 1), q, flags
    k3 = _kernel3d()
    if k3.HAVE_NUMBA:
        return k3.gradient_and_quality(x, v, s, degenerate_quality)
    E = _edges(x[s])
    L, det = _gradient_from_edges(E, _edges(v[s]))
    return _flag_degenerate(L, E, det, degenerate_quality)


def gradient_and_quality(
    x: np.ndarray,
    v: np.ndarray,
    simplices: np.ndarray,
    *,
    degenerate_quality: float = DEGENERATE_QUALITY,
) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Velocity gradient L = V X^-1 (method.md eq. 1, 5) with quality and flags.

    Returns (L, quality, flags). Degenerate simplices (|quality| below
    `degenerate_quality`) get L = NaN and the DEGENERATE flag; flipped ones keep
    their (correct) L and get the FLIPPED flag. Raises ValueError naming the
    particle indices if a vertex has a non-finite position or velocity.
    In 2D, L is a (M, 2, 2) view of component-major storage (not C-contiguous).
    """
    x, v, s = _velocity_inputs(x, v, simplices)
    return _gradient(x, v, s, degenerate_quality)


def velocity_gradient(
    x: np.ndarray,
    v: np.ndarray,
    simplices: np.ndarray,
    *,
    degenerate_quality: float = DEGENERATE_QUALITY,
) -> np.ndarray:
    """Velocity gradient L_ij = dv_i/dx_j of each simplex, L = V X^-1 (method.md eq. 1, 5).

    Parameters
    ----------
    x, v : (N, d) positions and velocities, d = 2 or 3.
    simplices : (M, d+1) integer vertex indices into x and v.
    degenerate_quality : simplices with |quality| below this get L = NaN.

    Returns
    -------
    L : (M, d, d). Exact (to rounding) for a linear field v = L0 x + c.
    """
    return gradient_and_quality(x, v, simplices, degenerate_quality=degenerate_quality)[0]


def increment_gradient_and_quality(
    x0: np.ndarray,
    x1: np.ndarray,
    dt: float,
    simplices: np.ndarray,
    *,
    degenerate_quality: float = DEGENERATE_QUALITY,
) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """L at t + dt/2 by the central difference (method.md eq. 7), with quality and flags.

    X is evaluated at the midpoint configuration (x0 + x1)/2 and the velocities are
    the mean ones (x1 - x0)/dt, so L = (dU / dt) X_mid^-1 = dU X_mid^-1 / dt: the
    velocity form of the midpoint positions (as `simplex_fields_from_positions`).
    Quality and flags refer to the midpoint configuration. `L * dt` is the increment of eq. 16.
    """
    x0, x1, s = _position_inputs(x0, x1, dt, simplices)
    return _gradient(0.5 * (x0 + x1), (x1 - x0) / dt, s, degenerate_quality)


def velocity_gradient_from_positions(
    x0: np.ndarray,
    x1: np.ndarray,
    dt: float,
    simplices: np.ndarray,
    *,
    degenerate_quality: float = DEGENERATE_QUALITY,
) -> np.ndarray:
    """L at t + dt/2 from positions at t and t + dt: L = dU X_mid^-1 / dt (method.md eq. 7).

    Positions must be unwrapped across periodic boundaries. For an exactly linear
    motion x1 = (I + L0 dt) x0 this gives L0 (I + L0 dt/2)^-1.
    """
    return increment_gradient_and_quality(x0, x1, dt, simplices, degenerate_quality=degenerate_quality)[0]


# ----------------------------------------------------------------------------- fused fields
def _shear_2d(l11: np.ndarray, l12: np.ndarray, l21: np.ndarray, l22: np.ndarray, buf: list):
    """2D shear flow from the components of L (eqs. 8-11), the one implementation of every 2D path.

    With a = v11 - v22, b = v12 + v21, w = v12 - v21: gdot_max = (sqrt(a^2 + b^2) + |w|)/2 (eq. 11,
    R = sqrt(a^2 + b^2)/2), theta = atan2(b, a)/2 + (pi/4 if w >= 0 else -pi/4) modulo pi, in [0, pi)
    (eqs. 9, 10). No shear plane (FLAG_NO_SHEAR_PLANE) where |dev D|_F^2 = (a^2 + b^2)/2 is at most
    SHEAR_PLANE_RTOL^2 |L|_F^2 = SHEAR_PLANE_RTOL^2 (tr^2 + a^2 + b^2 + w^2)/2: theta is NaN there.
    `buf` holds eight scratch arrays of the components' shape (overwritten). Returns
    (a, b, w, gdot_max, theta, tr L, no_plane) with the arrays living in `buf`.
    """
    a = np.subtract(l11, l22, out=buf[0])
    b = np.add(l12, l21, out=buf[1])  # 2 D12
    w = np.subtract(l12, l21, out=buf[2])  # 2 W12 (sign of the spin, eq. 9)
    w += 0.0  # turns -0.0 into +0.0 so that copysign below matches "v12 >= v21"
    tmp = buf[6]
    gdot = np.multiply(a, a, out=buf[3])
    gdot += np.multiply(b, b, out=tmp)  # (2R)^2
    tr = np.add(l11, l22, out=buf[5])
    limit = np.multiply(tr, tr, out=buf[7])
    limit += gdot
    limit += np.multiply(w, w, out=tmp)
    limit *= SHEAR_PLANE_RTOL * SHEAR_PLANE_RTOL
    no_plane = gdot <= limit  # NaN rows (degenerate) compare False
    np.sqrt(gdot, out=gdot)
    gdot += np.abs(w, out=tmp)
    gdot *= 0.5  # eq. 11: R + |v12 - v21|/2
    theta = np.arctan2(b, a, out=buf[4])
    theta *= 0.5
    theta += np.copysign(0.25 * np.pi, w, out=tmp)  # eqs. 9, 10
    theta += np.multiply(np.pi, theta < 0, out=tmp)
    theta[theta >= np.pi] = 0.0  # rounding of the wrap
    if no_plane.any():
        theta[no_plane] = np.nan
    return a, b, w, gdot, theta, tr, no_plane


def _fields_2d(x: np.ndarray, v: np.ndarray, s: np.ndarray, degenerate_quality: float) -> dict:
    """All per-triangle fields in one pass (eqs. 1-3, 8-11), on component arrays.

    `_gradient_2d` then `_shear_2d` on its free buffers; L, D and W are stored
    component-major, shape (2, 2, M), and returned as (M, 2, 2) transposed views.
    """
    Lc, quality, flags, buf = _gradient_2d(x, v, s, degenerate_quality)
    l11, l12, l21, l22 = Lc[0, 0], Lc[0, 1], Lc[1, 0], Lc[1, 1]
    _, b, w, gdot, theta, tr, no_plane = _shear_2d(l11, l12, l21, l22, buf)
    if no_plane.any():
        flags[no_plane] |= FLAG_NO_SHEAR_PLANE
    M = s.shape[0]
    Dc = np.empty((2, 2, M))
    Wc = np.zeros((2, 2, M))
    Dc[0, 0] = l11
    Dc[1, 1] = l22
    np.multiply(b, 0.5, out=Dc[0, 1])
    Dc[1, 0] = Dc[0, 1]
    np.multiply(w, 0.5, out=Wc[0, 1])
    np.negative(Wc[0, 1], out=Wc[1, 0])
    degenerate = (flags & FLAG_DEGENERATE) != 0
    if degenerate.any():
        Wc[:, :, degenerate] = np.nan
    return dict(
        L=Lc.transpose(2, 0, 1), D=Dc.transpose(2, 0, 1), W=Wc.transpose(2, 0, 1),
        tr_L=tr, gdot_max=gdot, theta=theta, quality=quality, flags=flags,
    )


# ----------------------------------------------------------------------------- D, W
def rate_of_deformation(L: np.ndarray) -> np.ndarray:
    """D = (L + L^T)/2 (method.md eq. 2)."""
    return 0.5 * (L + np.swapaxes(L, -1, -2))


def spin(L: np.ndarray) -> np.ndarray:
    """W = (L - L^T)/2 (method.md eq. 3)."""
    return 0.5 * (L - np.swapaxes(L, -1, -2))


def trace(L: np.ndarray) -> np.ndarray:
    """tr L = tr D, the volumetric rate (integrand of eq. 14)."""
    return np.trace(L, axis1=-2, axis2=-1)


def principal_rates(D: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Principal values (descending) and directions (columns) of D, shape (M, d) and (M, d, d).

    NaN rows (degenerate simplices) stay NaN.
    """
    D = np.asarray(D, dtype=np.float64)
    bad = ~np.isfinite(D).all(axis=(-2, -1))
    Dc = np.where(bad[..., None, None], 0.0, D)
    w, vec = np.linalg.eigh(Dc)
    w = w[..., ::-1].copy()
    vec = vec[..., ::-1].copy()
    w[bad] = np.nan
    vec[bad] = np.nan
    return w, vec


# ----------------------------------------------------------------------------- shear flow
def shear_flow_2d(L: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Maximum shear flow rate and its plane normal angle in 2D (method.md eqs. 8-11).

    With R = sqrt((v11 - v22)^2 + (v12 + v21)^2)/2 and alpha = atan2(v12 + v21, v11 - v22):
    theta = alpha/2 + pi/4 if v12 >= v21 else alpha/2 - pi/4, modulo pi (eq. 9, 10);
    gdot_max = R + |v12 - v21|/2 (eq. 11). Returns (gdot_max, theta), theta in [0, pi),
    NaN where no plane is distinguished (R = 0 to SHEAR_PLANE_RTOL |L|: zero field, rigid
    rotation, isotropic L; FLAG_NO_SHEAR_PLANE in `simplex_fields`). Same numbers as
    `simplex_fields` for the same L (one implementation, `_shear_2d`).
    """
    L = np.asarray(L, dtype=np.float64)
    if L.shape[-2:] != (2, 2):
        raise ValueError(f"L must have shape (..., 2, 2), got {L.shape}")
    shape = L.shape[:-2]
    buf = [np.empty(shape) for _ in range(8)]
    _, _, _, gdot, theta, _, _ = _shear_2d(L[..., 0, 0], L[..., 0, 1], L[..., 1, 0], L[..., 1, 1], buf)
    return gdot, theta


_warned_no_numba = False


def _shear_flow_3d(L: np.ndarray):
    """(gdot, normal, tangent, no_plane, gap, iterations) of L (M, 3, 3) by the compiled kernel."""
    global _warned_no_numba
    L = np.asarray(L, dtype=np.float64)
    k3 = _kernel3d()
    if not k3.HAVE_NUMBA and not _warned_no_numba and L.shape[0] > 1000:
        _warned_no_numba = True
        warnings.warn("numba is not installed: the 3D shear kernel runs as plain Python (about 100x slower); "
                      "install python3-numba (scripts/setup.sh does)", RuntimeWarning, stacklevel=3)
    return k3.shear_flow(L, SHEAR_PLANE_RTOL)


def shear_flow_3d(L: np.ndarray, *, chunk: Optional[int] = None) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """3D maximum shear flow rate: max of t.L n over orthonormal (n, t) (method.md sec. 3, 3D).

    For a fixed normal n the best tangent is t = P_n L n / |P_n L n| with P_n = I - n n^T, so
    gdot_max = max_n |P_n L n| = min_s ||L - sI||_2 (a convex problem in one variable; see
    `reftri.core.kernel3d`). Each result carries a certificate (weak duality): it is below the true
    maximum by at most about 1e-13 |L|, and gdot_max = |P_n L n| at the returned normal (to rounding). Returns
    (gdot_max (M,), normal (M, 3), tangent (M, 3)); the normal is signed so that its largest
    component is positive (t flips with it) and t is orthogonal to n. Where no plane is
    distinguished (|dev D|_F <= SHEAR_PLANE_RTOL |L|_F: L = aI, rigid rotation; FLAG_NO_SHEAR_PLANE)
    normal and tangent are NaN; gdot_max is still defined. NaN rows of L give NaN results.
    `chunk` is ignored (kept for callers of the earlier grid search).
    """
    L = np.asarray(L, dtype=np.float64)
    if L.shape[-2:] != (3, 3):
        raise ValueError(f"L must have shape (M, 3, 3), got {L.shape}")
    g, n, t, _, _, _ = _shear_flow_3d(L.reshape(-1, 3, 3))
    return g.reshape(L.shape[:-2]), n.reshape(L.shape[:-2] + (3,)), t.reshape(L.shape[:-2] + (3,))


def shear_flow(L: np.ndarray):
    """Maximum local shear flow rate and its direction (method.md sec. 3).

    2D, L of shape (M, 2, 2): returns (gdot_max, theta) with theta in [0, pi) the
    angle of the shear plane's normal (eqs. 8-11).
    3D, L of shape (M, 3, 3): returns (gdot_max, normal), the maximum of t.L n over
    orthonormal n, t and the plane's unit normal (see `shear_flow_3d` for the tangent).
    The direction is NaN where no plane is distinguished (FLAG_NO_SHEAR_PLANE).
    """
    L = np.asarray(L, dtype=np.float64)
    if L.shape[-2:] == (2, 2):
        return shear_flow_2d(L)
    if L.shape[-2:] == (3, 3):
        g, n, _ = shear_flow_3d(L)
        return g, n
    raise ValueError(f"L must have shape (M, 2, 2) or (M, 3, 3), got {L.shape}")


def shear_direction_2d(theta: np.ndarray) -> np.ndarray:
    """Unit vector along the shear plane, the flow direction t = (sin th, -cos th) (eq. 8); NaN where theta is."""
    theta = np.asarray(theta, dtype=np.float64)
    return np.stack([np.sin(theta), -np.cos(theta)], axis=-1)


def shear_plane_normal_2d(theta: np.ndarray) -> np.ndarray:
    """Unit normal of the shear plane, n = (cos th, sin th) (eq. 8); NaN where theta is."""
    theta = np.asarray(theta, dtype=np.float64)
    return np.stack([np.cos(theta), np.sin(theta)], axis=-1)


# ----------------------------------------------------------------------------- all fields
@dataclass
class SimplexFields:
    """Per-simplex results of one evaluation (freud habit: results as attributes).

    L, D, W : (M, d, d) velocity gradient, rate of deformation, spin (eqs. 1-3).
    tr_L : (M,) volumetric rate tr L.
    gdot_max : (M,) maximum shear flow rate (eq. 11; 3D: max of t.L n).
    theta : (M,) 2D shear plane normal angle in [0, pi) (eqs. 9, 10); None in 3D.
    normal, tangent : (M, 3) 3D shear plane normal and flow direction (orthogonal); None in 2D.
    quality : (M,) signed quality (1 equilateral); flags : (M,) int8 FLAG_* bits (module docstring).
    Degenerate simplices hold NaN in every rate field; where FLAG_NO_SHEAR_PLANE is set, theta,
    normal and tangent are NaN (no distinguished plane) while the rates are valid.
    """

    L: np.ndarray
    D: np.ndarray
    W: np.ndarray
    tr_L: np.ndarray
    gdot_max: np.ndarray
    quality: np.ndarray
    flags: np.ndarray
    theta: Optional[np.ndarray] = None
    normal: Optional[np.ndarray] = None
    tangent: Optional[np.ndarray] = None

    @property
    def valid(self) -> np.ndarray:
        """True where the simplex is neither degenerate nor missing a vertex."""
        return (self.flags & (FLAG_DEGENERATE | FLAG_MISSING)) == 0

    @property
    def dim(self) -> int:
        return int(self.L.shape[-1])

    def __len__(self) -> int:
        return int(self.L.shape[0])


def simplex_fields(
    x: np.ndarray,
    v: np.ndarray,
    simplices: np.ndarray,
    *,
    degenerate_quality: float = DEGENERATE_QUALITY,
) -> SimplexFields:
    """L, D, W, tr L, gdot_max and its direction, quality and flags for every simplex.

    Velocity form (method.md sec. 1, eqs. 1-3, 8-11). 2D runs a fused kernel (one
    pass, component arrays); 3D the compiled cofactor inverse and shear kernel
    (`reftri.core.kernel3d`). The same L gives the same gdot_max and direction
    as `shear_flow`.
    """
    x, v, s = _velocity_inputs(x, v, simplices)
    if x.shape[1] == 2:
        return SimplexFields(**_fields_2d(x, v, s, degenerate_quality))
    L, q, flags = _gradient(x, v, s, degenerate_quality)
    g, n, t, no_plane, _, _ = _shear_flow_3d(L)
    if no_plane.any():
        flags[no_plane] |= FLAG_NO_SHEAR_PLANE
    return SimplexFields(
        L=L, D=rate_of_deformation(L), W=spin(L), tr_L=trace(L), gdot_max=g,
        quality=q, flags=flags, normal=n, tangent=t,
    )


def simplex_fields_from_positions(
    x0: np.ndarray,
    x1: np.ndarray,
    dt: float,
    simplices: np.ndarray,
    *,
    degenerate_quality: float = DEGENERATE_QUALITY,
) -> SimplexFields:
    """All fields at t + dt/2 from two position sets (central difference, method.md eq. 7).

    Since L = dU X_mid^-1 / dt = (dU / dt) X_mid^-1, this is `simplex_fields` of the
    midpoint positions with the mean velocities (x1 - x0)/dt.
    """
    x0, x1, s = _position_inputs(x0, x1, dt, simplices)
    return simplex_fields(0.5 * (x0 + x1), (x1 - x0) / dt, s, degenerate_quality=degenerate_quality)
