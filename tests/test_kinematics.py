"""Kernel tests on synthetic fields with known answers (method.md secs. 1-3)."""
import numpy as np
import pytest

import reftri
from reftri.core import kinematics as K
from conftest import packing


def well_shaped(d, rng, m=400):
    x, r = packing(900 if d == 2 else 1000, d, seed=int(rng.integers(1 << 30)))
    s = reftri.sample_simplices(x, r, 3.0, m, seed=rng, min_quality=0.5)
    assert len(s) == m
    return x, s


@pytest.mark.parametrize("d", [2, 3])
def test_homogeneous_field_from_velocities(d, rng):
    x, s = well_shaped(d, rng)
    for _ in range(5):
        L0 = rng.normal(size=(d, d))
        v = x @ L0.T + rng.normal(size=d)
        L = reftri.velocity_gradient(x, v, s)
        assert L.shape == (len(s), d, d)
        assert np.abs(L - L0).max() <= 1e-10 * np.abs(L0).max()
        f = reftri.simplex_fields(x, v, s)
        assert np.abs(f.L - L0).max() <= 1e-10 * np.abs(L0).max()
        np.testing.assert_allclose(f.D, np.broadcast_to(0.5 * (L0 + L0.T), f.D.shape), atol=1e-10 * np.abs(L0).max())
        np.testing.assert_allclose(f.W, np.broadcast_to(0.5 * (L0 - L0.T), f.W.shape), atol=1e-10 * np.abs(L0).max())
        np.testing.assert_allclose(f.tr_L, np.trace(L0), atol=1e-10 * np.abs(L0).max())


@pytest.mark.parametrize("d", [2, 3])
def test_homogeneous_field_from_positions_matches_midpoint_formula(d, rng):
    x0, s = well_shaped(d, rng)
    for dt in (1e-4, 1e-2, 0.3):
        L0 = rng.normal(size=(d, d))
        x1 = x0 + (x0 @ L0.T) * dt + rng.normal(size=d) * dt  # exact linear motion plus a translation
        exact = L0 @ np.linalg.inv(np.eye(d) + 0.5 * dt * L0)  # dU X_mid^-1 / dt for this motion
        L = reftri.velocity_gradient_from_positions(x0, x1, dt, s)
        assert np.abs(L - exact).max() <= 1e-10 * np.abs(exact).max()
        f = reftri.simplex_fields_from_positions(x0, x1, dt, s)
        assert np.abs(f.L - exact).max() <= 1e-10 * np.abs(exact).max()


def test_idealized_shear_band_all_angles():
    """method.md eqs. 12-13: v = lam (x.n) t gives theta = b and gdot_max = lam."""
    rng = np.random.default_rng(1)
    x, r = packing(400, 2)
    s = reftri.sample_simplices(x, r, 3.0, 50, seed=2)
    for b in np.linspace(0.0, np.pi, 97, endpoint=False):
        lam = rng.uniform(0.01, 10.0)
        n = np.array([np.cos(b), np.sin(b)])
        t = np.array([np.sin(b), -np.cos(b)])
        v = lam * (x @ n)[:, None] * t[None, :]
        L = reftri.velocity_gradient(x, v, s)
        g, th = reftri.shear_flow(L)
        np.testing.assert_allclose(g, lam, rtol=1e-10)
        assert np.all((th >= 0) & (th < np.pi))
        dth = np.abs(np.angle(np.exp(2j * (th - b)))) / 2  # distance modulo pi
        assert dth.max() < 1e-9
        f = reftri.simplex_fields(x, v, s)
        np.testing.assert_allclose(f.gdot_max, lam, rtol=1e-10)
        assert (np.abs(np.angle(np.exp(2j * (f.theta - b)))) / 2).max() < 1e-9


def test_shear_flow_2d_against_eq8_brute_force(rng):
    L = rng.normal(size=(200, 2, 2))
    g, th = reftri.shear_flow(L)
    ang = np.linspace(0, np.pi, 200001)
    for m in range(0, 200, 20):
        v11, v12, v21, v22 = L[m].ravel()
        gd = (v12 - v21) / 2 + (v11 - v22) / 2 * np.sin(2 * ang) - (v12 + v21) / 2 * np.cos(2 * ang)  # eq. 8
        k = np.argmax(np.abs(gd))
        assert abs(abs(gd[k]) - g[m]) < 1e-8
        assert abs(np.angle(np.exp(2j * (ang[k] - th[m])))) / 2 < 1e-4


def brute_force_3d(L):
    """max of t.L n over a grid of orthonormal pairs (n on a sphere grid, t on a circle), then polished."""
    from scipy.optimize import minimize

    rng = np.random.default_rng(0)
    G = rng.normal(size=(4000, 3))
    G /= np.linalg.norm(G, axis=1, keepdims=True)
    phi = np.linspace(0, 2 * np.pi, 360, endpoint=False)
    best = (-np.inf, None)
    for n in G:
        a = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
        a /= np.linalg.norm(a)
        b = np.cross(n, a)
        T = np.cos(phi)[:, None] * a + np.sin(phi)[:, None] * b
        vals = T @ (L @ n)
        k = np.argmax(vals)
        if vals[k] > best[0]:
            best = (vals[k], (n, T[k]))

    def neg(p):
        th, ph, ps = p
        n = np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])
        a = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
        a /= np.linalg.norm(a)
        t = np.cos(ps) * a + np.sin(ps) * np.cross(n, a)
        return -(t @ L @ n)

    n0, t0 = best[1]
    th0, ph0 = np.arccos(np.clip(n0[2], -1, 1)), np.arctan2(n0[1], n0[0])
    n = np.array([np.sin(th0) * np.cos(ph0), np.sin(th0) * np.sin(ph0), np.cos(th0)])
    a = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
    a /= np.linalg.norm(a)
    ps0 = np.arctan2(t0 @ np.cross(n, a), t0 @ a)
    res = minimize(neg, [th0, ph0, ps0], method="Nelder-Mead", options=dict(xatol=1e-12, fatol=1e-14, maxiter=20000))
    return max(-res.fun, best[0])


def test_shear_flow_3d_against_brute_force(rng):
    L = rng.normal(size=(12, 3, 3))
    g, normal = reftri.shear_flow(L)
    gg, nn, tt = K.shear_flow_3d(L)
    for m in range(len(L)):
        bf = brute_force_3d(L[m])
        assert abs(g[m] - bf) <= 1e-6 * max(1.0, abs(bf)), (m, g[m], bf)
        # the reported plane attains the value
        np.testing.assert_allclose(tt[m] @ L[m] @ nn[m], g[m], rtol=1e-10)
        assert abs(np.dot(nn[m], tt[m])) < 1e-12
    np.testing.assert_allclose(np.linalg.norm(normal, axis=1), 1.0)


def test_shear_flow_3d_reduces_to_2d_for_planar_isochoric_motion(rng):
    P = np.zeros((300, 3, 3))
    P[:, :2, :2] = rng.normal(size=(300, 2, 2))
    tr = np.trace(P, axis1=1, axis2=2)
    P[:, 0, 0] -= tr / 2
    P[:, 1, 1] -= tr / 2
    g3, n3 = reftri.shear_flow(P)
    g2, th = reftri.shear_flow(P[:, :2, :2])
    np.testing.assert_allclose(g3, g2, rtol=1e-9, atol=1e-12)


def test_shear_flow_3d_planar_with_dilation_takes_out_of_plane_planes():
    """Planar motion whose in-plane principal rates share a sign: the out-of-plane rate 0 is then an extreme,
    so the 3D maximum shear is (lambda_max - 0)/2, larger than the in-plane 2D value (noted in the issue)."""
    L = np.zeros((1, 3, 3))
    L[0, 0, 0], L[0, 1, 1] = 2.0, 1.0
    g3, _ = reftri.shear_flow(L)
    g2, _ = reftri.shear_flow(L[:, :2, :2])
    np.testing.assert_allclose(g2, 0.5)
    np.testing.assert_allclose(g3, 1.0, rtol=1e-9)


def test_degenerate_simplices_flagged_not_averaged():
    x = np.array([[0, 0], [1, 0], [2, 0], [0, 1], [1, 1]], float)
    v = np.array([[0, 0], [1, 0], [2, 0], [0, 1], [1, 1]], float) * 0.1
    s = np.array([[0, 1, 2], [0, 0, 3], [0, 1, 3], [1, 4, 3]])  # collinear, duplicate, good, good
    f = reftri.simplex_fields(x, v, s)
    assert f.flags[0] & reftri.FLAG_DEGENERATE and f.flags[1] & reftri.FLAG_DEGENERATE
    assert np.isnan(f.L[:2]).all() and np.isnan(f.gdot_max[:2]).all() and np.isnan(f.theta[:2]).all()
    assert f.valid.tolist() == [False, False, True, True]
    s_ = reftri.summarize(f.tr_L)
    assert s_.n == 2 and s_.n_invalid == 2 and abs(s_.mean - 0.2) < 1e-12
    # 3D coplanar and duplicate
    x3 = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0, 0, 1]], float)
    f3 = reftri.simplex_fields(x3, x3 * 0.1, np.array([[0, 1, 2, 3], [0, 1, 1, 4], [0, 1, 2, 4]]))
    assert (f3.flags[:2] & reftri.FLAG_DEGENERATE).all() and f3.valid.tolist() == [False, False, True]
    assert np.isnan(f3.gdot_max[:2]).all() and np.isfinite(f3.gdot_max[2])


@pytest.mark.parametrize("d", [2, 3])
def test_flipped_simplices_give_right_L(d, rng):
    x, s = well_shaped(d, rng, m=50)
    flipped = s.copy()
    flipped[:, [1, 2]] = flipped[:, [2, 1]]
    L0 = rng.normal(size=(d, d))
    v = x @ L0.T
    f = reftri.simplex_fields(x, v, flipped)
    assert (f.flags & reftri.FLAG_FLIPPED).all() and f.valid.all()
    assert (f.quality < 0).all()
    assert np.abs(f.L - L0).max() < 1e-10 * np.abs(L0).max()


def test_quality_is_one_for_equilateral_and_scale_free():
    tri = np.array([[0, 0], [1, 0], [0.5, np.sqrt(3) / 2]])
    assert abs(reftri.simplex_quality(tri * 7.3, np.array([[0, 1, 2]]))[0] - 1) < 1e-12
    tet = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float)
    q = reftri.simplex_quality(tet * 0.01, np.array([[0, 1, 2, 3]]))[0]
    assert abs(abs(q) - 1) < 1e-12


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_nonfinite_input_names_particles(bad):
    x, r = packing(100, 2)
    s = reftri.sample_simplices(x, r, 3.0, 20, seed=0)
    v = np.zeros_like(x)
    i = int(s[3, 1])
    v[i, 0] = bad
    with pytest.raises(ValueError, match=rf"non-finite velocity for particle indices \[{i}\]"):
        reftri.velocity_gradient(x, v, s)
    x2 = x.copy()
    x2[i, 1] = bad
    with pytest.raises(ValueError, match=rf"non-finite position x1 for particle indices \[{i}\]"):
        reftri.velocity_gradient_from_positions(x, x2, 0.1, s)
    with pytest.raises(ValueError, match=r"out of range"):
        reftri.velocity_gradient(x, v * 0, np.array([[0, 1, 1000]]))


def test_principal_rates(rng):
    L = rng.normal(size=(20, 3, 3))
    D = reftri.rate_of_deformation(L)
    w, vec = reftri.principal_rates(D)
    assert np.all(np.diff(w, axis=1) <= 1e-12)
    for m in range(20):
        np.testing.assert_allclose(D[m] @ vec[m], vec[m] * w[m], atol=1e-10)


def special_gradients(d, rng):
    """Gradients with no distinguished shear plane (zero deviatoric D), with the expected gdot_max."""
    W = rng.normal(size=(d, d))
    W = W - W.T
    a = rng.normal()
    omega = np.abs(W[0, 1]) if d == 2 else np.linalg.norm([W[2, 1], W[0, 2], W[1, 0]])
    gd = omega  # 2D eq. 11: |v12 - v21|/2 = |W12|; 3D: |omega| on any plane containing the axis
    return [("zero", np.zeros((d, d)), 0.0), ("rigid rotation", W, gd), ("isotropic", a * np.eye(d), 0.0),
            ("isotropic + rotation", a * np.eye(d) + W, gd)]


@pytest.mark.parametrize("d", [2, 3])
def test_every_path_gives_the_same_numbers(d, rng):
    """simplex_fields, velocity_gradient + shear_flow, the position forms: same L, same gdot_max and direction,
    and the direction NaN exactly where FLAG_NO_SHEAR_PLANE is set (issue 16, item 7)."""
    x, s = well_shaped(d, rng, m=200)
    flipped = s.copy()
    flipped[::2, [1, 2]] = flipped[::2, [2, 1]]  # signed zeros from both orientations
    gradients = [("random", rng.normal(size=(d, d)), None) for _ in range(4)] + special_gradients(d, rng)
    dt = 1e-3
    for name, L0, expected in gradients:
        v = x @ L0.T + rng.normal(size=d)
        # no translation in the position form: differences of rounded positions would make L noise of
        # order 1e-16 |x| / (dt |edge|), whose direction no relative threshold can tell from a real one
        x1 = x + (x @ L0.T) * dt
        # x1 = (I + L0 dt) x is a rigid motion only without the rotation (the midpoint L is then isotropic)
        exact_position_form = "rotation" not in name
        for f, L, exact in ((reftri.simplex_fields(x, v, flipped), reftri.velocity_gradient(x, v, flipped), True),
                            (reftri.simplex_fields_from_positions(x, x1, dt, flipped),
                             reftri.velocity_gradient_from_positions(x, x1, dt, flipped), exact_position_form)):
            np.testing.assert_array_equal(L, f.L)
            no_plane = (f.flags & reftri.FLAG_NO_SHEAR_PLANE) != 0
            assert f.valid.all()
            if d == 2:
                g, th = reftri.shear_flow(L)
                g2, th2 = reftri.shear_flow_2d(np.ascontiguousarray(f.L))
                for a, b in ((g, f.gdot_max), (th, f.theta), (g2, g), (th2, th)):
                    np.testing.assert_array_equal(a, b)
                np.testing.assert_array_equal(np.isnan(f.theta), no_plane)
                direction = K.shear_direction_2d(f.theta)
                np.testing.assert_array_equal(np.isnan(direction).any(axis=1), no_plane)
            else:
                g, n, t = reftri.shear_flow_3d(L)
                g2, n2 = reftri.shear_flow(np.ascontiguousarray(f.L))
                for a, b in ((g, f.gdot_max), (n, f.normal), (t, f.tangent), (g2, g), (n2, n)):
                    np.testing.assert_array_equal(a, b)
                np.testing.assert_array_equal(np.isnan(f.normal).any(axis=1), no_plane)
                np.testing.assert_array_equal(np.isnan(f.tangent).any(axis=1), no_plane)
                ok = ~no_plane
                assert np.abs(np.einsum("mi,mi->m", n[ok], t[ok])).max(initial=0) <= 1e-15
            if expected is None:
                assert not no_plane.any(), name
            elif exact:
                assert no_plane.all(), name
                np.testing.assert_allclose(f.gdot_max, expected, rtol=1e-9, atol=1e-9 * np.abs(L0).max())


def test_no_shear_plane_for_special_matrices_directly(rng):
    """shear_flow on exact special matrices: 45 deg or 135 deg is no answer for L = 0 (any signed zeros)."""
    for d in (2, 3):
        for name, L0, expected in special_gradients(d, rng):
            Ls = np.stack([L0, np.where(L0 == 0, -0.0, L0), L0 * 1e-150, L0 * 1e150])
            g, direction = reftri.shear_flow(Ls)
            assert np.isnan(direction).all(), (d, name)
            np.testing.assert_allclose(g[:2], expected, rtol=1e-14, atol=0)
    # just above the threshold the direction is reported
    L = np.array([[1e-8, 1.0], [-1.0, 0.0]])
    g, th = reftri.shear_flow(L[None])
    assert np.isfinite(th).all()


@pytest.mark.parametrize("d", [2, 3])
def test_many_particles_few_vertices_same_fields_and_errors_by_own_index(d):
    """With far more particles than vertex entries the vertices' rows are gathered first (_velocity_inputs): the
    fields equal those of the same vertices in an array no larger than the vertex entries, bit for bit, and a
    non-finite vertex is still named by its own particle index."""
    rng = np.random.default_rng(3)
    n = 50000
    x = rng.random((n, d)) * 100.0
    v = rng.normal(size=(n, d))
    s = rng.integers(0, n, size=(2000, d + 1))
    s[7, 1] = s[7, 0]  # a degenerate one
    a = reftri.simplex_fields(x, v, s)
    keep = np.unique(s)
    b = reftri.simplex_fields(x[keep], v[keep], np.searchsorted(keep, s))  # keep.size <= s.size: whole arrays
    assert keep.size <= s.size
    for name in ("L", "D", "W", "tr_L", "gdot_max", "quality", "flags"):
        assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True), name
    assert a.flags[7] != 0 and np.isnan(a.L[7]).all()
    x[s[11, 2], 0] = np.inf
    with pytest.raises(ValueError, match=rf"non-finite position for particle indices \[{s[11, 2]}\]"):
        reftri.simplex_fields(x, v, s)
