"""Compiled 3D kernels: L of tetrahedra and the maximum shear flow rate with its plane (method.md secs. 1, 3).

The shear problem (method.md sec. 3, 3D): gdot_max = max over unit n of |P_n L n|, P_n = I - n n^T.
Two facts make it a small convex problem with an optimality certificate:

* For unit n, |P_n L n| = min over real s of |(L - s I) n| (the distance from L n to the line through n),
  attained at s = n.L n = n.D n. So with A(s) = (L - sI)^T (L - sI) and f(n) = |P_n L n|^2,
  f(n) <= n.A(s) n <= lambda_max(A(s)) for EVERY s: any s gives an upper bound (weak duality).
* The bound is tight: {(n.B n, n.D n) : |n| = 1} (B = L^T L) is convex in R^3 (Brickman 1961), so
  max_n min_s = min_s max_n, i.e. gdot_max = min_s ||L - sI||_2, a convex function of one variable, and
  at the maximizer n* the value f(n*) = lambda_max(A(n*.D n*)).

The kernel works on the deviatoric part P = L - (tr L / 3) I scaled to |P|_F = 1 (f is unchanged by the
isotropic part; this avoids cancellation for a large tr L and over/underflow at any scale). It starts at
s0 = (d_max + d_min)/2 (exact for symmetric L), takes the top eigenvector of A(s0) (or, where its top
eigenvalue is nearly double, the best direction with n.(D - s)n = 0 in the top eigenspace, exact at a kink
of the dual), refines it by a Riemannian Newton ascent on the sphere, and stops when the certificate
min over tried s of lambda_max(A(s)) - f(n) is at most 1e-13 (in units of |P|_F^2). Otherwise it moves s
by minimizing a 2x2 model of lambda_max(A(s)) on the top eigenspace (the third eigenvector's coupling as a
Schur complement) inside a bracket kept by the sign of d lambda_max / ds, and repeats. The returned bound
`gap` is in units of L: true maximum - gdot_max <= gap.

3x3 symmetric eigen-decompositions are closed-form (trigonometric eigenvalues; the eigenvector of the most
isolated eigenvalue from a cross product of rows of A - l I, the other two by a 2x2 Jacobi rotation in its
orthogonal complement), accurate also for (near-)repeated eigenvalues.

Without numba (python3-numba on Debian) the same functions run as plain Python: correct, about 100x slower.
"""
from __future__ import annotations

import numpy as np

try:  # compiled where numba is installed (scripts/setup.sh installs python3-numba)
    import numba

    HAVE_NUMBA = True

    def _jit(func):
        return numba.njit(cache=True, nogil=True, error_model="numpy")(func)
except ImportError:  # pragma: no cover - exercised only on machines without numba
    HAVE_NUMBA = False

    def _jit(func):
        return func

#: certificate tolerance of the shear maximization, in units of |P|_F^2 (P the deviatoric part of L)
CERTIFICATE_TOL = 1e-13
_TWO_PI_3 = 2.0 * np.pi / 3.0
_SQRT2 = float(np.sqrt(2.0))
_FLIPPED = 1  # = kinematics.FLAG_FLIPPED
_DEGENERATE = 2  # = kinematics.FLAG_DEGENERATE


# ----------------------------------------------------------------------------- 3x3 helpers
@_jit
def _sym_mv(a00, a01, a02, a11, a12, a22, x0, x1, x2):
    """A x for a symmetric A given by its upper triangle."""
    return (a00 * x0 + a01 * x1 + a02 * x2, a01 * x0 + a11 * x1 + a12 * x2, a02 * x0 + a12 * x1 + a22 * x2)


@_jit
def _eigvals3(a00, a01, a02, a11, a12, a22):
    """Eigenvalues l1 >= l2 >= l3 of a symmetric 3x3 matrix (trigonometric form).

    Accurate to rounding for an eigenvalue that is well separated from the others; not for the two of a
    nearly double pair (use `_eig3` there).
    """
    q = (a00 + a11 + a22) / 3.0
    b00 = a00 - q
    b11 = a11 - q
    b22 = a22 - q
    p2 = (b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * (a01 * a01 + a02 * a02 + a12 * a12)) / 6.0
    if p2 <= 0.0:
        return q, q, q
    p = np.sqrt(p2)
    det = b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02)
    r = det / (2.0 * p2 * p)
    r = min(1.0, max(-1.0, r))
    phi = np.arccos(r) / 3.0
    l1 = q + 2.0 * p * np.cos(phi)
    l3 = q + 2.0 * p * np.cos(phi + _TWO_PI_3)
    return l1, 3.0 * q - l1 - l3, l3


@_jit
def _unit_orthogonal(x0, x1, x2):
    """A unit vector orthogonal to the unit vector x."""
    if abs(x0) > abs(x2):
        inv = 1.0 / np.sqrt(x0 * x0 + x1 * x1)
        return -x1 * inv, x0 * inv, 0.0
    inv = 1.0 / np.sqrt(x1 * x1 + x2 * x2)
    return 0.0, -x2 * inv, x1 * inv


@_jit
def _null_vector(r00, r01, r02, r11, r12, r22):
    """Unit vector of the null space of a rank-2 symmetric matrix: the longest cross product of two rows."""
    c0 = r01 * r12 - r02 * r11
    c1 = r02 * r01 - r00 * r12
    c2 = r00 * r11 - r01 * r01
    d0 = r01 * r22 - r02 * r12
    d1 = r02 * r02 - r00 * r22
    d2 = r00 * r12 - r01 * r02
    e0 = r11 * r22 - r12 * r12
    e1 = r12 * r02 - r01 * r22
    e2 = r01 * r12 - r11 * r02
    nc = c0 * c0 + c1 * c1 + c2 * c2
    nd = d0 * d0 + d1 * d1 + d2 * d2
    ne = e0 * e0 + e1 * e1 + e2 * e2
    if nc >= nd and nc >= ne:
        if nc == 0.0:
            return 1.0, 0.0, 0.0
        inv = 1.0 / np.sqrt(nc)
        return c0 * inv, c1 * inv, c2 * inv
    if nd >= ne:
        inv = 1.0 / np.sqrt(nd)
        return d0 * inv, d1 * inv, d2 * inv
    inv = 1.0 / np.sqrt(ne)
    return e0 * inv, e1 * inv, e2 * inv


@_jit
def _eig3(a00, a01, a02, a11, a12, a22):
    """Eigen-decomposition of a symmetric 3x3 matrix: l1 >= l2 >= l3, then unit vectors u1, u2, u3 (9 numbers).

    The vector of the most isolated eigenvalue is a cross product of rows of A - l I; the other two come
    from a 2x2 Jacobi rotation in its orthogonal complement, so a (nearly) double pair is resolved as well
    as rounding allows and its eigenvalues are accurate.
    """
    l1, l2, l3 = _eigvals3(a00, a01, a02, a11, a12, a22)
    if l1 == l3:
        return l1, l2, l3, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0
    top_isolated = (l1 - l2) >= (l2 - l3)
    li = l1 if top_isolated else l3
    v0, v1, v2 = _null_vector(a00 - li, a01, a02, a11 - li, a12, a22 - li)
    w0, w1, w2 = _unit_orthogonal(v0, v1, v2)
    x0 = v1 * w2 - v2 * w1
    x1 = v2 * w0 - v0 * w2
    x2 = v0 * w1 - v1 * w0
    aw0, aw1, aw2 = _sym_mv(a00, a01, a02, a11, a12, a22, w0, w1, w2)
    ax0, ax1, ax2 = _sym_mv(a00, a01, a02, a11, a12, a22, x0, x1, x2)
    m11 = w0 * aw0 + w1 * aw1 + w2 * aw2
    m12 = x0 * aw0 + x1 * aw1 + x2 * aw2
    m22 = x0 * ax0 + x1 * ax1 + x2 * ax2
    c = 1.0
    s = 0.0
    t = 0.0
    if m12 != 0.0:
        theta = (m22 - m11) / (2.0 * m12)
        t = 1.0 / (abs(theta) + np.sqrt(theta * theta + 1.0))
        if theta < 0.0:
            t = -t
        c = 1.0 / np.sqrt(t * t + 1.0)
        s = t * c
    ea = m11 - t * m12  # eigenvalue of c w - s x
    eb = m22 + t * m12  # eigenvalue of s w + c x
    pa0 = c * w0 - s * x0
    pa1 = c * w1 - s * x1
    pa2 = c * w2 - s * x2
    pb0 = s * w0 + c * x0
    pb1 = s * w1 + c * x1
    pb2 = s * w2 + c * x2
    if eb > ea:
        ea, eb = eb, ea
        pa0, pa1, pa2, pb0, pb1, pb2 = pb0, pb1, pb2, pa0, pa1, pa2
    if top_isolated:
        return li, ea, eb, v0, v1, v2, pa0, pa1, pa2, pb0, pb1, pb2
    return ea, eb, li, pa0, pa1, pa2, pb0, pb1, pb2, v0, v1, v2


@_jit
def _lambda_max(a00, a01, a02, a11, a12, a22):
    """Largest eigenvalue to rounding: trigonometric where well separated, else from `_eig3`."""
    l1, l2, l3 = _eigvals3(a00, a01, a02, a11, a12, a22)
    if l1 - l2 >= 0.05 * (l1 - l3):
        return l1
    return _eig3(a00, a01, a02, a11, a12, a22)[0]


# ----------------------------------------------------------------------------- the maximization
@_jit
def _shear_sq(b00, b01, b02, b11, b12, b22, d00, d01, d02, d11, d12, d22, n0, n1, n2):
    """f(n) = n.B n - (n.D n)^2 = |P_n L n|^2 for unit n (B = L^T L, D = sym L)."""
    y0, y1, y2 = _sym_mv(b00, b01, b02, b11, b12, b22, n0, n1, n2)
    z0, z1, z2 = _sym_mv(d00, d01, d02, d11, d12, d22, n0, n1, n2)
    q = n0 * z0 + n1 * z1 + n2 * z2
    return n0 * y0 + n1 * y1 + n2 * y2 - q * q


@_jit
def _polish(b00, b01, b02, b11, b12, b22, d00, d01, d02, d11, d12, d22, n0, n1, n2, f, max_iter):
    """Riemannian Newton ascent of f on the unit sphere from n (f = f(n)); a step is kept only if f grows.

    Where the Hessian is not negative definite it is shifted until it is (Levenberg); steps are at most
    0.5 rad. Returns (n, f).
    """
    for _ in range(max_iter):
        bn0, bn1, bn2 = _sym_mv(b00, b01, b02, b11, b12, b22, n0, n1, n2)
        dn0, dn1, dn2 = _sym_mv(d00, d01, d02, d11, d12, d22, n0, n1, n2)
        q = n0 * dn0 + n1 * dn1 + n2 * dn2
        G0 = 2.0 * bn0 - 4.0 * q * dn0  # Euclidean gradient of n.B n - (n.D n)^2
        G1 = 2.0 * bn1 - 4.0 * q * dn1
        G2 = 2.0 * bn2 - 4.0 * q * dn2
        nG = n0 * G0 + n1 * G1 + n2 * G2
        e0, e1, e2 = _unit_orthogonal(n0, n1, n2)
        h0 = n1 * e2 - n2 * e1
        h1 = n2 * e0 - n0 * e2
        h2 = n0 * e1 - n1 * e0
        g1 = e0 * G0 + e1 * G1 + e2 * G2
        g2 = h0 * G0 + h1 * G1 + h2 * G2
        if g1 * g1 + g2 * g2 <= 1e-32:
            break
        be0, be1, be2 = _sym_mv(b00, b01, b02, b11, b12, b22, e0, e1, e2)
        bh0, bh1, bh2 = _sym_mv(b00, b01, b02, b11, b12, b22, h0, h1, h2)
        de0, de1, de2 = _sym_mv(d00, d01, d02, d11, d12, d22, e0, e1, e2)
        dh0, dh1, dh2 = _sym_mv(d00, d01, d02, d11, d12, d22, h0, h1, h2)
        ue = e0 * dn0 + e1 * dn1 + e2 * dn2
        uh = h0 * dn0 + h1 * dn1 + h2 * dn2
        # Riemannian Hessian in the basis (e, h): e.H e - n.G with H = 2B - 8 Dn Dn^T - 4 (n.Dn) D
        H11 = 2.0 * (e0 * be0 + e1 * be1 + e2 * be2) - 8.0 * ue * ue - 4.0 * q * (e0 * de0 + e1 * de1 + e2 * de2) - nG
        H22 = 2.0 * (h0 * bh0 + h1 * bh1 + h2 * bh2) - 8.0 * uh * uh - 4.0 * q * (h0 * dh0 + h1 * dh1 + h2 * dh2) - nG
        H12 = 2.0 * (e0 * bh0 + e1 * bh1 + e2 * bh2) - 8.0 * ue * uh - 4.0 * q * (e0 * dh0 + e1 * dh1 + e2 * dh2)
        top = 0.5 * (H11 + H22) + np.sqrt(0.25 * (H11 - H22) * (H11 - H22) + H12 * H12)
        shift = 0.0
        if top > -1e-3:
            shift = top + 1e-3 + 0.1 * np.sqrt(g1 * g1 + g2 * g2)
        a11 = H11 - shift
        a22 = H22 - shift
        det = a11 * a22 - H12 * H12
        s1 = -(a22 * g1 - H12 * g2) / det
        s2 = -(a11 * g2 - H12 * g1) / det
        st = np.sqrt(s1 * s1 + s2 * s2)
        if st > 0.5:
            s1 *= 0.5 / st
            s2 *= 0.5 / st
        c0 = n0 + s1 * e0 + s2 * h0
        c1 = n1 + s1 * e1 + s2 * h1
        c2 = n2 + s1 * e2 + s2 * h2
        inv = 1.0 / np.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
        c0 *= inv
        c1 *= inv
        c2 *= inv
        fc = _shear_sq(b00, b01, b02, b11, b12, b22, d00, d01, d02, d11, d12, d22, c0, c1, c2)
        if fc < f:
            break
        n0, n1, n2, f = c0, c1, c2, fc
        if st < 1e-5 and shift == 0.0:  # a Newton step this short leaves an error of order st^2 in n
            break
    return n0, n1, n2, f


@_jit
def _span_candidate(mu1, mu2, c11, c12, c22):
    """Best start n = a u1 + b u2 in the top eigenspace of A(s): u1, or a direction with n.(D - s I) n = 0.

    For such n, f(n) = n.A(s) n - (n.(D - sI) n)^2 = mu1 a^2 + mu2 b^2 (c_ij = u_i.(D - sI) u_j); at a kink
    of the dual (mu1 = mu2) this is the maximum exactly. Returns (a, b).
    """
    best_a = 1.0
    best_b = 0.0
    best_h = mu1 - c11 * c11
    B0 = 0.5 * (c11 + c22)
    B1 = 0.5 * (c11 - c22)
    R = np.hypot(B1, c12)
    if R > 0.0 and abs(B0) <= R:
        # n.(D - sI) n = B0 + B1 cos(psi) + c12 sin(psi) = 0 with n = cos(psi/2) u1 + sin(psi/2) u2
        cph = B1 / R
        sph = c12 / R
        cd = -B0 / R
        sd = np.sqrt(max(0.0, 1.0 - cd * cd))
        for sg in (1.0, -1.0):
            cpsi = cph * cd - sg * sph * sd
            spsi = sph * cd + sg * cph * sd
            if cpsi >= 0.0:
                a = np.sqrt(0.5 * (1.0 + cpsi))
                b = spsi / (2.0 * a)
            else:
                b = np.sqrt(0.5 * (1.0 - cpsi))
                if spsi < 0.0:
                    b = -b
                a = spsi / (2.0 * b)
            h = mu1 * a * a + mu2 * b * b
            if h > best_h:
                best_h = h
                best_a = a
                best_b = b
    return best_a, best_b


@_jit
def _model_step(mu1, mu2, mu3, c11, c12, c22, c13, c23, dlo, dhi):
    """argmin over delta in [dlo, dhi] of lambda_max of the 2x2 model of A(s + delta) on span(u1, u2).

    A(s + delta) = A(s) - 2 delta (D - sI) + delta^2 I exactly; on span(u1, u2) with the coupling to u3
    folded in as a Schur complement: diag(mu1, mu2) - 2 delta C + delta^2 (I + 4 c c^T / (mu1 - mu3)),
    C = [[c11, c12], [c12, c22]], c = (c13, c23). Safeguarded Newton on the derivative inside the bracket.
    """
    d3 = mu1 - mu3
    e11 = 1.0
    e22 = 1.0
    e12 = 0.0
    if d3 > 1e-300:
        e11 += 4.0 * c13 * c13 / d3
        e22 += 4.0 * c23 * c23 / d3
        e12 = 4.0 * c13 * c23 / d3
    lo = dlo
    hi = dhi
    d = 0.0
    if d <= lo or d >= hi:
        d = 0.5 * (lo + hi)
    for _ in range(40):
        k11 = mu1 + d * (-2.0 * c11 + d * e11)
        k22 = mu2 + d * (-2.0 * c22 + d * e22)
        k12 = d * (-2.0 * c12 + d * e12)
        p11 = -2.0 * c11 + 2.0 * d * e11
        p22 = -2.0 * c22 + 2.0 * d * e22
        p12 = -2.0 * c12 + 2.0 * d * e12
        hd = 0.5 * (k11 - k22)
        r = np.hypot(hd, k12)
        if r > 0.0:
            cs2 = hd / r
            sn2 = k12 / r
            cc = 0.5 * (1.0 + cs2)
            ss = 0.5 * (1.0 - cs2)
            cs = 0.5 * sn2
            g1 = p11 * cc + 2.0 * p12 * cs + p22 * ss  # d lambda_max / d delta = u.K' u
            vku = (p22 - p11) * cs + p12 * cs2
            g2 = 2.0 * (e11 * cc + 2.0 * e12 * cs + e22 * ss) + vku * vku / r
        else:  # double eigenvalue: the subdifferential is the eigenvalue range of K'
            pm = 0.5 * (p11 + p22)
            pr = np.hypot(0.5 * (p11 - p22), p12)
            if pm - pr <= 0.0 <= pm + pr:
                return d
            g1 = pm - pr if pm - pr > 0.0 else pm + pr
            g2 = 2.0 * max(e11, e22)
        if g1 < 0.0:
            lo = d
        elif g1 > 0.0:
            hi = d
        else:
            return d
        nd = d - g1 / g2
        if not (lo < nd < hi):
            nd = 0.5 * (lo + hi)
        if abs(nd - d) <= 1e-16 * (abs(dlo) + abs(dhi)):
            return nd
        d = nd
    return d


@_jit
def _maximize(b00, b01, b02, b11, b12, b22, d00, d01, d02, d11, d12, d22, tol, max_outer):
    """Unit n maximizing f(n) = n.B n - (n.D n)^2 for B = P^T P, D = sym P, |P|_F = 1, P traceless.

    Returns (n0, n1, n2, f, gap, iterations) with gap >= max f - f (the certificate).
    """
    l1, _, l3 = _eigvals3(d00, d01, d02, d11, d12, d22)
    lo = l3
    hi = l1
    s = 0.5 * (l1 + l3)
    bn0 = 1.0
    bn1 = 0.0
    bn2 = 0.0
    best_f = -1.0
    upper = np.inf
    gap = np.inf
    it = 0
    full = False  # the first try takes only the top eigenvector where it is well separated
    model = False  # whether the eigen-decomposition at s (for the model step) is at hand
    while it < max_outer:
        it += 1
        ss = s * s
        a00 = b00 - 2.0 * s * d00 + ss
        a11 = b11 - 2.0 * s * d11 + ss
        a22 = b22 - 2.0 * s * d22 + ss
        a01 = b01 - 2.0 * s * d01
        a02 = b02 - 2.0 * s * d02
        a12 = b12 - 2.0 * s * d12
        if not full:
            full = True
            m1, m2, m3 = _eigvals3(a00, a01, a02, a11, a12, a22)
            if m1 - m2 < 0.05 * (m1 - m3):
                it -= 1
                continue
            n0, n1, n2 = _null_vector(a00 - m1, a01, a02, a11 - m1, a12, a22 - m1)
            upper = min(upper, m1)
            model = False
            c11 = c12 = c22 = c13 = c23 = mu1 = mu2 = mu3 = 0.0
        else:
            model = True
            mu1, mu2, mu3, u0, u1, u2, v0, v1, v2, w0, w1, w2 = _eig3(a00, a01, a02, a11, a12, a22)
            upper = min(upper, mu1)
            du0, du1, du2 = _sym_mv(d00, d01, d02, d11, d12, d22, u0, u1, u2)
            dv0, dv1, dv2 = _sym_mv(d00, d01, d02, d11, d12, d22, v0, v1, v2)
            c11 = u0 * du0 + u1 * du1 + u2 * du2 - s
            c22 = v0 * dv0 + v1 * dv1 + v2 * dv2 - s
            c12 = v0 * du0 + v1 * du1 + v2 * du2
            c13 = w0 * du0 + w1 * du1 + w2 * du2
            c23 = w0 * dv0 + w1 * dv1 + w2 * dv2
            ca, cb = _span_candidate(mu1, mu2, c11, c12, c22)
            n0 = ca * u0 + cb * v0
            n1 = ca * u1 + cb * v1
            n2 = ca * u2 + cb * v2
        f = _shear_sq(b00, b01, b02, b11, b12, b22, d00, d01, d02, d11, d12, d22, n0, n1, n2)
        if upper - f > tol:
            n0, n1, n2, f = _polish(b00, b01, b02, b11, b12, b22, d00, d01, d02, d11, d12, d22,
                                    n0, n1, n2, f, 8)
        if f > best_f:
            best_f = f
            bn0 = n0
            bn1 = n1
            bn2 = n2
        gap = upper - best_f
        if gap <= tol:
            break
        # the dual point of the best direction, q = n.D n, is s* at the maximum: its bound is tight there
        z0, z1, z2 = _sym_mv(d00, d01, d02, d11, d12, d22, bn0, bn1, bn2)
        q = bn0 * z0 + bn1 * z1 + bn2 * z2
        qq = q * q
        upper = min(upper, _lambda_max(b00 - 2.0 * q * d00 + qq, b01 - 2.0 * q * d01, b02 - 2.0 * q * d02,
                                       b11 - 2.0 * q * d11 + qq, b12 - 2.0 * q * d12, b22 - 2.0 * q * d22 + qq))
        gap = upper - best_f
        if gap <= tol:
            break
        if not model:  # after the first try: decompose A(s) fully at the same s
            continue
        if c11 > 0.0:  # d lambda_max/ds = 2 (s - u1.D u1) < 0: s is left of the minimum
            lo = max(lo, s)
        elif c11 < 0.0:
            hi = min(hi, s)
        sn = s + _model_step(mu1, mu2, mu3, c11, c12, c22, c13, c23, lo - s, hi - s)
        if not (lo <= sn <= hi) or sn == s:
            sn = 0.5 * (lo + hi)
        if sn == s:
            break
        s = sn
    return bn0, bn1, bn2, best_f, gap, it


@_jit
def shear_flow_kernel(L, rtol, tol, max_outer, gdot, normal, tangent, undefined, gap, iterations):
    """Maximum shear flow rate of each L (M, 3, 3) and its plane, into the output arrays.

    gdot (M,), normal and tangent (M, 3) (normal signed so that its largest component is positive),
    undefined (M,) True where |dev D|_F <= rtol |L|_F (no distinguished plane: normal and tangent NaN),
    gap (M,) the certified bound on (true maximum - gdot) in units of L, iterations (M,) of the dual.
    Rows with a non-finite entry give NaN (undefined False).
    """
    for m in range(L.shape[0]):
        l00 = L[m, 0, 0]
        l01 = L[m, 0, 1]
        l02 = L[m, 0, 2]
        l10 = L[m, 1, 0]
        l11 = L[m, 1, 1]
        l12 = L[m, 1, 2]
        l20 = L[m, 2, 0]
        l21 = L[m, 2, 1]
        l22 = L[m, 2, 2]
        lf2 = (l00 * l00 + l01 * l01 + l02 * l02 + l10 * l10 + l11 * l11 + l12 * l12
               + l20 * l20 + l21 * l21 + l22 * l22)
        undefined[m] = False
        iterations[m] = 0
        if not np.isfinite(lf2):
            gdot[m] = np.nan
            gap[m] = np.nan
            for i in range(3):
                normal[m, i] = np.nan
                tangent[m, i] = np.nan
            continue
        a = (l00 + l11 + l22) / 3.0
        p00 = l00 - a
        p11 = l11 - a
        p22 = l22 - a
        s01 = 0.5 * (l01 + l10)
        s02 = 0.5 * (l02 + l20)
        s12 = 0.5 * (l12 + l21)
        dev2 = p00 * p00 + p11 * p11 + p22 * p22 + 2.0 * (s01 * s01 + s02 * s02 + s12 * s12)
        undefined[m] = dev2 <= rtol * rtol * lf2
        sig2 = (p00 * p00 + l01 * l01 + l02 * l02 + l10 * l10 + p11 * p11 + l12 * l12
                + l20 * l20 + l21 * l21 + p22 * p22)
        if sig2 == 0.0:  # L = aI
            gdot[m] = 0.0
            gap[m] = 0.0
            for i in range(3):
                normal[m, i] = np.nan
                tangent[m, i] = np.nan
            continue
        sig = np.sqrt(sig2)
        inv = 1.0 / sig
        q00 = p00 * inv
        q01 = l01 * inv
        q02 = l02 * inv
        q10 = l10 * inv
        q11 = p11 * inv
        q12 = l12 * inv
        q20 = l20 * inv
        q21 = l21 * inv
        q22 = p22 * inv
        b00 = q00 * q00 + q10 * q10 + q20 * q20
        b01 = q00 * q01 + q10 * q11 + q20 * q21
        b02 = q00 * q02 + q10 * q12 + q20 * q22
        b11 = q01 * q01 + q11 * q11 + q21 * q21
        b12 = q01 * q02 + q11 * q12 + q21 * q22
        b22 = q02 * q02 + q12 * q12 + q22 * q22
        n0, n1, n2, f, g, it = _maximize(b00, b01, b02, b11, b12, b22, q00, 0.5 * (q01 + q10), 0.5 * (q02 + q20),
                                         q11, 0.5 * (q12 + q21), q22, tol, max_outer)
        iterations[m] = it
        # value and tangent: P_n L n = P_n P n, in the units of L
        y0 = q00 * n0 + q01 * n1 + q02 * n2
        y1 = q10 * n0 + q11 * n1 + q12 * n2
        y2 = q20 * n0 + q21 * n1 + q22 * n2
        qn = y0 * n0 + y1 * n1 + y2 * n2
        t0 = y0 - qn * n0
        t1 = y1 - qn * n1
        t2 = y2 - qn * n2
        tn = np.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
        gdot[m] = sig * tn
        # bound on the value: sqrt(upper) - sqrt(f) with upper = f + g
        gap[m] = sig * max(0.0, g) / (np.sqrt(max(f, 0.0) + max(g, 0.0)) + np.sqrt(max(f, 0.0)))
        if undefined[m] or tn == 0.0:
            for i in range(3):
                normal[m, i] = np.nan
                tangent[m, i] = np.nan
            continue
        t0 /= tn
        t1 /= tn
        t2 /= tn
        dd = t0 * n0 + t1 * n1 + t2 * n2  # exactly orthogonal to n up to rounding
        t0 -= dd * n0
        t1 -= dd * n1
        t2 -= dd * n2
        big = n0
        if abs(n1) > abs(big):
            big = n1
        if abs(n2) > abs(big):
            big = n2
        sgn = 1.0 if big >= 0.0 else -1.0
        normal[m, 0] = sgn * n0
        normal[m, 1] = sgn * n1
        normal[m, 2] = sgn * n2
        sgn /= np.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
        tangent[m, 0] = sgn * t0
        tangent[m, 1] = sgn * t1
        tangent[m, 2] = sgn * t2


# ----------------------------------------------------------------------------- L of tetrahedra
@_jit
def gradient_kernel(x, v, simplices, degenerate_quality, L, quality, flags):
    """L = V X^-1 (method.md eqs. 1, 5) of each tetrahedron, with signed quality and FLIPPED/DEGENERATE flags.

    X^-1 has the cofactor rows c1 = e2 x e3, c2 = e3 x e1, c3 = e1 x e2 over det X = e1 . c1 (edges e_k
    from vertex 0), so L = sum_k f_k c_k^T / det. Quality = 6 sqrt(2) V / l_rms^3 (1 for a regular
    tetrahedron); degenerate ones (|quality| below the threshold, or not finite) get L = NaN.
    """
    for m in range(simplices.shape[0]):
        i0 = simplices[m, 0]
        i1 = simplices[m, 1]
        i2 = simplices[m, 2]
        i3 = simplices[m, 3]
        x0 = x[i0, 0]
        y0 = x[i0, 1]
        z0 = x[i0, 2]
        e1x = x[i1, 0] - x0
        e1y = x[i1, 1] - y0
        e1z = x[i1, 2] - z0
        e2x = x[i2, 0] - x0
        e2y = x[i2, 1] - y0
        e2z = x[i2, 2] - z0
        e3x = x[i3, 0] - x0
        e3y = x[i3, 1] - y0
        e3z = x[i3, 2] - z0
        c1x = e2y * e3z - e2z * e3y
        c1y = e2z * e3x - e2x * e3z
        c1z = e2x * e3y - e2y * e3x
        c2x = e3y * e1z - e3z * e1y
        c2y = e3z * e1x - e3x * e1z
        c2z = e3x * e1y - e3y * e1x
        c3x = e1y * e2z - e1z * e2y
        c3y = e1z * e2x - e1x * e2z
        c3z = e1x * e2y - e1y * e2x
        det = e1x * c1x + e1y * c1y + e1z * c1z
        sq = (e1x * e1x + e1y * e1y + e1z * e1z + e2x * e2x + e2y * e2y + e2z * e2z
              + e3x * e3x + e3y * e3y + e3z * e3z)
        ax = e2x - e1x
        ay = e2y - e1y
        az = e2z - e1z
        bx = e3x - e1x
        by = e3y - e1y
        bz = e3z - e1z
        cx = e3x - e2x
        cy = e3y - e2y
        cz = e3z - e2z
        sq += ax * ax + ay * ay + az * az + bx * bx + by * by + bz * bz + cx * cx + cy * cy + cz * cz
        ms = sq / 6.0
        q = _SQRT2 * det / (ms * np.sqrt(ms))
        quality[m] = q
        fl = 0
        if q < 0.0:
            fl += _FLIPPED
        if not (abs(q) >= degenerate_quality):
            fl += _DEGENERATE
        flags[m] = fl
        if fl & _DEGENERATE:
            for i in range(3):
                for j in range(3):
                    L[m, i, j] = np.nan
            continue
        inv = 1.0 / det
        u0 = v[i0, 0]
        u1 = v[i0, 1]
        u2 = v[i0, 2]
        f1x = v[i1, 0] - u0
        f1y = v[i1, 1] - u1
        f1z = v[i1, 2] - u2
        f2x = v[i2, 0] - u0
        f2y = v[i2, 1] - u1
        f2z = v[i2, 2] - u2
        f3x = v[i3, 0] - u0
        f3y = v[i3, 1] - u1
        f3z = v[i3, 2] - u2
        L[m, 0, 0] = (f1x * c1x + f2x * c2x + f3x * c3x) * inv
        L[m, 0, 1] = (f1x * c1y + f2x * c2y + f3x * c3y) * inv
        L[m, 0, 2] = (f1x * c1z + f2x * c2z + f3x * c3z) * inv
        L[m, 1, 0] = (f1y * c1x + f2y * c2x + f3y * c3x) * inv
        L[m, 1, 1] = (f1y * c1y + f2y * c2y + f3y * c3y) * inv
        L[m, 1, 2] = (f1y * c1z + f2y * c2z + f3y * c3z) * inv
        L[m, 2, 0] = (f1z * c1x + f2z * c2x + f3z * c3x) * inv
        L[m, 2, 1] = (f1z * c1y + f2z * c2y + f3z * c3y) * inv
        L[m, 2, 2] = (f1z * c1z + f2z * c2z + f3z * c3z) * inv


# ----------------------------------------------------------------------------- wrappers
def shear_flow(L: np.ndarray, rtol: float, *, tol: float = CERTIFICATE_TOL, max_outer: int = 30):
    """(gdot, normal, tangent, undefined, gap, iterations) of each L (M, 3, 3); see `shear_flow_kernel`."""
    L = np.ascontiguousarray(L, dtype=np.float64)
    M = L.shape[0]
    gdot = np.empty(M)
    normal = np.empty((M, 3))
    tangent = np.empty((M, 3))
    undefined = np.empty(M, dtype=np.bool_)
    gap = np.empty(M)
    iterations = np.empty(M, dtype=np.int32)
    shear_flow_kernel(L, float(rtol), float(tol), int(max_outer), gdot, normal, tangent, undefined, gap, iterations)
    return gdot, normal, tangent, undefined, gap, iterations


def gradient_and_quality(x: np.ndarray, v: np.ndarray, simplices: np.ndarray, degenerate_quality: float):
    """(L (M, 3, 3), quality (M,), flags (M,) int8) of checked inputs; see `gradient_kernel`."""
    M = simplices.shape[0]
    L = np.empty((M, 3, 3))
    quality = np.empty(M)
    flags = np.empty(M, dtype=np.int8)
    gradient_kernel(np.ascontiguousarray(x, dtype=np.float64), np.ascontiguousarray(v, dtype=np.float64),
                    np.ascontiguousarray(simplices, dtype=np.intp), float(degenerate_quality), L, quality, flags)
    return L, quality, flags
