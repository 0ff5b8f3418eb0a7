"""The 3D shear-flow kernel against brute force on random and adversarial matrices (issue 16, item 3).

gdot_max = max over orthonormal (n, t) of t.L n. The references here do not use the kernel's method:

- a brute force over (n, t): normals on a sphere grid, tangents on a circle in each tangent plane;
- a brute force over n with the exact inner maximum over t, max_t t.L n = |P_n L n| (Cauchy-Schwarz);
- an upper bound: for every unit n and real s, |P_n L n| <= |(L - sI) n| <= ||L - sI||_2, so
  U = min over s of ||L - sI||_2 (found by golden section with LAPACK eigvalsh) is >= the true maximum.

The kernel must never be more than 1e-9 |L| below U (so never more than that below the truth), its value
must be attained (|P_n L n| at the returned normal, t.L n with the returned tangent), and the grids must
never beat it.
"""
import subprocess
import sys

import numpy as np
import pytest

from reftri.core import kinematics as K


def spectral_norm(L):
    return np.linalg.norm(L, 2, axis=(1, 2))


def upper_bound(L, iterations=90):
    """min over s of ||L - sI||_2 by golden section on [d_min, d_max] (weak duality: >= the true maximum)."""
    D = 0.5 * (L + L.transpose(0, 2, 1))
    w = np.linalg.eigvalsh(D)
    lo, hi = w[:, 0].copy(), w[:, -1].copy()
    eye = np.eye(3)

    def phi(s):
        A = L - s[:, None, None] * eye
        return np.sqrt(np.maximum(np.linalg.eigvalsh(np.einsum("mki,mkj->mij", A, A))[:, -1], 0.0))

    r = (np.sqrt(5.0) - 1.0) / 2.0
    c, d = hi - r * (hi - lo), lo + r * (hi - lo)
    fc, fd = phi(c), phi(d)
    best = np.minimum(phi(lo), phi(hi))
    for _ in range(iterations):
        left = fc < fd
        hi = np.where(left, d, hi)
        lo = np.where(left, lo, c)
        best = np.minimum(best, np.minimum(fc, fd))
        c, d = hi - r * (hi - lo), lo + r * (hi - lo)
        fc, fd = phi(c), phi(d)
    return np.minimum(best, np.minimum(fc, fd))


def sphere_grid(k):
    i = np.arange(k) + 0.5
    z = 1.0 - 2.0 * i / k
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def grid_max_over_n(L, k=3000, chunk=2000):
    """max over a grid of normals of |P_n L n| (exact inner maximum over t)."""
    GT = sphere_grid(k).T.copy()  # (3, k)
    out = np.empty(len(L))
    for a in range(0, len(L), chunk):
        LG = L[a:a + chunk] @ GT  # (m, 3, k): L n for every grid normal
        LG -= (LG * GT).sum(axis=1, keepdims=True) * GT  # P_n L n
        out[a:a + chunk] = np.sqrt((LG * LG).sum(axis=1)).max(axis=1)
    return out


def grid_max_over_n_and_t(Lm, k=1500, kt=120):
    """max of t.L n over normals on a sphere grid and tangents on a circle in each tangent plane."""
    G = sphere_grid(k)
    helper = np.where(np.abs(G[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    a = np.cross(G, helper)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = np.cross(G, a)
    ang = np.linspace(0.0, 2.0 * np.pi, kt, endpoint=False)
    T = np.cos(ang)[None, :, None] * a[:, None, :] + np.sin(ang)[None, :, None] * b[:, None, :]  # (k, kt, 3)
    Ln = G @ Lm.T  # (k, 3)
    return float(np.einsum("kti,ki->kt", T, Ln).max())


def families(rng, m):
    """Random and adversarial velocity gradients, m of each kind, at scales 1e-6 to 1e6."""
    out = {}
    out["random"] = rng.normal(size=(m, 3, 3))
    P = np.zeros((m, 3, 3))
    P[:, :2, :2] = rng.normal(size=(m, 2, 2))
    tr = np.trace(P, axis1=1, axis2=2)
    P[:, 0, 0] -= tr / 2
    P[:, 1, 1] -= tr / 2
    out["planar isochoric"] = P
    P = np.zeros((m, 3, 3))
    A = rng.normal(size=(m, 2, 2))
    P[:, :2, :2] = A @ A.transpose(0, 2, 1) + rng.normal(size=(m, 1, 1)) * np.array([[0.0, 1.0], [-1.0, 0.0]])
    out["planar with dilation"] = P
    P = np.zeros((m, 3, 3))
    P[:, :2, :2] = -(A @ A.transpose(0, 2, 1))
    out["planar compaction, no spin"] = P
    S = rng.normal(size=(m, 3, 3))
    out["symmetric"] = S + S.transpose(0, 2, 1)
    out["isotropic + perturbation"] = (np.eye(3) * rng.normal(size=(m, 1, 1))
                                       + 10.0 ** rng.uniform(-8, -2, (m, 1, 1)) * rng.normal(size=(m, 3, 3)))
    W = rng.normal(size=(m, 3, 3))
    W = W - W.transpose(0, 2, 1)
    out["rotation + shear"] = W * 10.0 ** rng.uniform(0, 3, (m, 1, 1)) + rng.normal(size=(m, 3, 3))
    Q = np.linalg.qr(rng.normal(size=(m, 3, 3)))[0]
    lam = np.stack([np.ones(m), 1 + 10.0 ** rng.uniform(-12, -2, m), -2 - 10.0 ** rng.uniform(-12, -2, m)], 1)
    out["near-equal eigenvalues + small spin"] = (np.einsum("mij,mj,mkj->mik", Q, lam, Q)
                                                   + 10.0 ** rng.uniform(-12, 0, (m, 1, 1)) * W)
    lam = np.stack([2 * np.ones(m), 1 + 10.0 ** rng.uniform(-12, -2, m), np.ones(m)], 1)
    out["near-equal eigenvalues, dilation"] = (np.einsum("mij,mj,mkj->mik", Q, lam, Q)
                                               + 10.0 ** rng.uniform(-12, 0, (m, 1, 1)) * W)
    n = rng.normal(size=(m, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    t = np.cross(n, rng.normal(size=(m, 3)))
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    out["simple shear t n^T"] = t[:, :, None] * n[:, None, :] * rng.uniform(0.1, 10, (m, 1, 1))
    out["large tr L"] = np.eye(3) * 1e6 * rng.choice([-1.0, 1.0], (m, 1, 1)) + rng.normal(size=(m, 3, 3))
    out["entries of mixed magnitude"] = rng.normal(size=(m, 3, 3)) * 10.0 ** rng.uniform(-6, 6, (m, 3, 3))
    out["near-rigid (dev D 1e-9 |L|)"] = W + 1e-9 * S
    scale = 10.0 ** rng.uniform(-6, 6, (len(out) * m, 1, 1))
    return {k: v * scale[i * m:(i + 1) * m] for i, (k, v) in enumerate(out.items())}


@pytest.fixture(scope="module")
def cases():
    rng = np.random.default_rng(20240611)
    fam = families(rng, 800)  # 13 kinds: 10,400 matrices
    L = np.concatenate(list(fam.values()))
    g, n, t = K.shear_flow_3d(L)
    return fam, L, g, n, t


def test_never_below_the_upper_bound(cases):
    fam, L, g, n, t = cases
    assert len(L) >= 10**4
    U = upper_bound(L)
    scale = spectral_norm(L)
    below = (U - g) / scale
    worst = {k: float(below[i * 800:(i + 1) * 800].max()) for i, k in enumerate(fam)}
    assert max(worst.values()) <= 1e-9, worst
    # the bound is tight: the kernel is not above it either (beyond rounding), so U is the maximum
    assert (-below).max() <= 1e-12


def test_value_is_attained_at_the_returned_plane(cases):
    _, L, g, n, t = cases
    scale = spectral_norm(L)
    ok = np.isfinite(n).all(axis=1)
    assert ok.mean() > 0.99
    Ln = np.einsum("mij,mj->mi", L, n)
    Pn = Ln - np.einsum("mi,mi->m", n, Ln)[:, None] * n
    np.testing.assert_allclose(np.linalg.norm(Pn, axis=1)[ok] / scale[ok], g[ok] / scale[ok], rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.einsum("mi,mi->m", t, Ln)[ok] / scale[ok], g[ok] / scale[ok], rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(n[ok], axis=1), 1.0, atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(t[ok], axis=1), 1.0, atol=1e-15)
    assert np.abs(np.einsum("mi,mi->m", n, t)[ok]).max() <= 1e-15
    # the normal's largest component is positive (sign convention)
    assert (n[ok][np.arange(ok.sum()), np.abs(n[ok]).argmax(axis=1)] > 0).all()


def test_grid_over_normals_never_beats_the_kernel(cases):
    _, L, g, _, _ = cases
    grid = grid_max_over_n(L)
    scale = spectral_norm(L)
    assert ((grid - g) / scale).max() <= 1e-12
    # and the grid comes close from below (a check that the brute force is fine enough to mean something)
    assert ((g - grid) / scale).max() < 5e-3


def test_brute_force_over_normals_and_tangents(cases):
    fam, _, _, _, _ = cases
    for k, Ls in fam.items():
        sub = Ls[:8]
        g, _, _ = K.shear_flow_3d(sub)
        for m in range(len(sub)):
            bf = grid_max_over_n_and_t(sub[m])
            s = np.linalg.norm(sub[m], 2)
            assert bf <= g[m] + 1e-12 * s, (k, m)
            assert g[m] - bf <= 2e-2 * s, (k, m)


def test_planar_cases_have_their_closed_forms():
    """Planar isochoric motion: the 2D value (eq. 11); planar with dilation (lam1 >= lam2 >= 0): lam1 / 2."""
    rng = np.random.default_rng(3)
    P = np.zeros((500, 3, 3))
    P[:, :2, :2] = rng.normal(size=(500, 2, 2))
    tr = np.trace(P, axis1=1, axis2=2)
    P[:, 0, 0] -= tr / 2
    P[:, 1, 1] -= tr / 2
    g3, _, _ = K.shear_flow_3d(P)
    g2, _ = K.shear_flow_2d(P[:, :2, :2])
    np.testing.assert_allclose(g3, g2, rtol=1e-13)
    lam = np.sort(rng.uniform(0, 5, (500, 2)), axis=1)[:, ::-1]
    Ld = np.zeros((500, 3, 3))
    Ld[:, 0, 0], Ld[:, 1, 1] = lam[:, 0], lam[:, 1]
    g, n, t = K.shear_flow_3d(Ld)
    np.testing.assert_allclose(g, lam[:, 0] / 2, rtol=1e-13)
    assert np.abs(n[:, 1]).max() < 1e-7  # the plane contains the middle axis: normal (1, 0, +-1)/sqrt 2


def test_no_plane_where_dev_D_vanishes():
    rng = np.random.default_rng(5)
    W = rng.normal(size=(200, 3, 3))
    W = W - W.transpose(0, 2, 1)
    a = rng.normal(size=(200, 1, 1)) * 10.0 ** rng.uniform(-6, 6, (200, 1, 1))
    for L, gdot in ((a * np.eye(3), np.zeros(200)), (W, None), (W + a * np.eye(3), None),
                    (np.zeros((200, 3, 3)), np.zeros(200))):
        g, n, t, no_plane, gap, _ = K._shear_flow_3d(L)
        assert no_plane.all() and np.isnan(n).all() and np.isnan(t).all()
        if gdot is None:  # rigid rotation W x: the shear rate on a plane containing the axis is |omega|
            omega = np.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], axis=1)
            gdot = np.linalg.norm(omega, axis=1)
        np.testing.assert_allclose(g, gdot, rtol=1e-13, atol=0)
    # just above the threshold a plane is reported
    S = rng.normal(size=(200, 3, 3))
    S = S + S.transpose(0, 2, 1)
    L = W + 1e-8 * S
    g, n, t, no_plane, _, _ = K._shear_flow_3d(L)
    assert not no_plane.any() and np.isfinite(n).all()


def test_nan_rows_stay_nan():
    L = np.random.default_rng(1).normal(size=(5, 3, 3))
    L[2, 1, 1] = np.nan
    g, n, t = K.shear_flow_3d(L)
    assert np.isnan(g[2]) and np.isnan(n[2]).all() and np.isnan(t[2]).all()
    assert np.isfinite(g[[0, 1, 3, 4]]).all() and np.isfinite(n[[0, 1, 3, 4]]).all()


def test_without_numba_the_same_results(tmp_path):
    """numba absent (its import blocked): L from numpy, the shear kernel as plain Python, the same numbers."""
    code = "\n".join([
        "import sys",
        "sys.modules['numba'] = None",
        "import numpy as np",
        "from reftri.core import kernel3d, kinematics as K",
        "assert not kernel3d.HAVE_NUMBA",
        "rng = np.random.default_rng(7)",
        "x = rng.random((60, 3)); v = rng.normal(size=(60, 3))",
        "s = np.array([rng.choice(60, 4, replace=False) for _ in range(40)])",
        "f = K.simplex_fields(x, v, s)",
        "np.savez(sys.argv[1], L=f.L, g=f.gdot_max, n=f.normal, t=f.tangent, flags=f.flags)",
    ])
    out = tmp_path / "plain.npz"
    subprocess.run([sys.executable, "-c", code, str(out)], check=True, timeout=300)
    plain = np.load(out)
    rng = np.random.default_rng(7)
    x = rng.random((60, 3))
    v = rng.normal(size=(60, 3))
    s = np.array([rng.choice(60, 4, replace=False) for _ in range(40)])
    f = K.simplex_fields(x, v, s)
    np.testing.assert_array_equal(plain["flags"], f.flags)
    np.testing.assert_allclose(plain["L"], f.L, rtol=1e-12, atol=1e-12 * np.nanmax(np.abs(f.L)))
    np.testing.assert_allclose(plain["g"], f.gdot_max, rtol=1e-11)
    np.testing.assert_allclose(plain["n"], f.normal, atol=1e-7)
    np.testing.assert_allclose(plain["t"], f.tangent, atol=1e-7)
