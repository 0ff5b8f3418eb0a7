"""The strain estimators of `reftri.analysis.methods` and the cases of `reftri.analysis.cases`: exactness, flags, no NaN in means."""
from __future__ import annotations

import math
import os

import numpy as np
import pytest

from reftri import Frame, shear_flow
from reftri.analysis import cases
from reftri.analysis.methods import ESTIMATORS, Estimator, MethodUnavailable, estimate, get_estimator, grid_points
from reftri.analysis.methods._common import inverted_map, motion_data

#: every in-process estimator configuration that is exact for linear fields
LINEAR = [
    ("reftri", {}),
    ("reftri", dict(edge=6, per_point=2, prefer_large=1.0, exclude_rattlers=True)),
    ("delaunay", {}),
    ("delaunay", dict(min_quality=0.3, weight="equal")),
    ("lsq", {}),
    ("lsq", dict(cutoff=2.5, radius_scaled=True)),
    ("lsq", dict(exclude_rattlers=True)),
    ("lsq", dict(centre="mean")),
    ("cg", dict(correct=True)),
    ("cg", dict(correct=True, kernel="gaussian", width=3)),
]
IDS = [f"{m}-{'-'.join(f'{k}={v}' for k, v in p.items()) or 'default'}" for m, p in LINEAR]


@pytest.fixture(scope="module")
def homog():
    return cases.homogeneous(1500)


@pytest.fixture(scope="module")
def homog_pair():
    return cases.homogeneous(1500, form="positions", increment=1e-4)


def rel_err(est, case, mask=None):
    m = est.valid if mask is None else est.valid & mask
    return np.linalg.norm(est.L[m] - case.L_exact[m], axis=(1, 2)) / case.scale


@pytest.mark.parametrize("name,params", LINEAR, ids=IDS)
def test_exact_on_homogeneous_velocity(homog, name, params):
    est = homog.estimate(get_estimator(name, **params))
    assert est.L.shape == (homog.n, 2, 2) and est.valid.shape == (homog.n,)
    assert est.valid.mean() > 0.98
    assert rel_err(est, homog).max() < 1e-10
    assert est.info["nan_leaks"] == 0
    assert np.isnan(est.L[~est.valid]).all()


@pytest.mark.parametrize("name,params", LINEAR, ids=IDS)
def test_exact_on_homogeneous_two_frames(homog_pair, name, params):
    """Central difference of the steady flow x1 = expm(L0 dt) x0: exact to O(|L0 dt|^2) (here 1e-4)."""
    est = homog_pair.estimate(get_estimator(name, **params))
    assert est.valid.mean() > 0.98
    assert rel_err(est, homog_pair).max() < 1e-8


@pytest.mark.parametrize("name,params", [p for p in LINEAR if p[1].get("weight") != "equal"],
                         ids=[i for i, p in zip(IDS, LINEAR) if p[1].get("weight") != "equal"])
def test_exact_in_3d(name, params):
    c = cases.homogeneous_3d(729)
    est = c.estimate(get_estimator(name, **params))
    assert est.valid.mean() > 0.5
    assert rel_err(est, c).max() < 1e-10


@pytest.mark.parametrize("name,params", [p for p in LINEAR if p[0] != "delaunay"] + [("delaunay", {})])
def test_exact_at_grid_points(homog, name, params):
    g = grid_points(homog.frame.x, 3.0, margin=1.0)
    est = get_estimator(name, **params).estimate(homog.frame, points=g)
    assert est.L.shape == (g.shape[0], 2, 2)
    assert est.valid.mean() > 0.9
    err = np.linalg.norm(est.L[est.valid] - homog.L_exact[0], axis=(1, 2)) / homog.scale
    assert err.max() < 1e-10


def test_plain_cg_is_not_exact_but_close_in_the_interior(homog):
    """Goldhirsch CG: grad V = L0 grad(xbar), not L0; near I only away from the free boundary."""
    est = homog.estimate(get_estimator("cg", width=4.0))
    assert not get_estimator("cg").exact_for_linear and get_estimator("cg", correct=True).exact_for_linear
    x = homog.frame.x
    lo, hi = x.min(0) + 8, x.max(0) - 8
    inner = np.all((x > lo) & (x < hi), axis=1)
    err = rel_err(est, homog, inner)
    assert np.median(err) < 0.05
    assert rel_err(est, homog).max() > 0.1  # the boundary bias is real


def test_lsq_matches_a_direct_loop():
    c = cases.rattlers(400)
    f = c.frame
    data, _ = motion_data(f)
    for params in (dict(cutoff=3.0), dict(cutoff=3.0, radius_scaled=True), dict(cutoff=3.0, exclude_rattlers=True)):
        est = estimate("lsq", f, **params)
        rc = 3.0 * data.spacing
        rmean = f.radii.mean()
        rat = f.extra["coordination"] < 2
        for i in range(0, f.n, 37):
            dx = f.x - f.x[i]
            dist = np.linalg.norm(dx, axis=1)
            lim = rc * (f.radii + f.radii[i]) / (2 * rmean) if params.get("radius_scaled") else rc
            nb = (dist <= lim) & (np.arange(f.n) != i)
            if params.get("exclude_rattlers"):
                nb &= ~rat
            dv = f.v - f.v[i]
            if params.get("exclude_rattlers") and rat[i]:  # mean form for a rattler query
                dxn, dvn = dx[nb] - dx[nb].mean(0), dv[nb] - dv[nb].mean(0)
            else:
                dxn, dvn = dx[nb], dv[nb]
            L = (dvn.T @ dxn) @ np.linalg.inv(dxn.T @ dxn)
            np.testing.assert_allclose(est.L[i], L, rtol=1e-9, atol=1e-9 * np.abs(L).max())


def test_cg_matches_a_direct_computation():
    c = cases.noisy(300)
    f = c.frame
    data, _ = motion_data(f)
    est = estimate("cg", f, width=3.0)
    cl = 3.0 * data.spacing
    A = 5.0 / (math.pi * cl * cl)
    m = f.radii ** 2
    for i in range(0, f.n, 41):
        rel = f.x - f.x[i]
        s = np.linalg.norm(rel, axis=1) / cl
        w = s < 1
        phi = A * (1 + 3 * s) * (1 - s) ** 3 * w
        grad = (12 * A * (1 - s) ** 2 / cl ** 2 * w)[:, None] * rel  # d phi(q - x_j) / dq
        rho = (m * phi).sum()
        p = (m * phi) @ f.v
        V = p / rho
        gradV = ((m[:, None] * f.v).T @ grad - np.outer(V, (m[:, None] * grad).sum(0))) / rho
        np.testing.assert_allclose(est.L[i], gradV, rtol=1e-8, atol=1e-10)


# ----------------------------------------------------------------------------- flagged failures
@pytest.mark.parametrize("name,params", LINEAR, ids=IDS)
def test_collinear_is_flagged(name, params):
    c = cases.collinear(300)
    est = c.estimate(get_estimator(name, **params))
    assert not est.valid.any()
    assert np.isnan(est.L).all()
    assert np.isnan(est.mean()).all()  # nothing to average, and says so


def test_coplanar_3d_is_flagged():
    c = cases.coplanar(300)
    for name, params in LINEAR:
        est = c.estimate(get_estimator(name, **params))
        assert not est.valid.any(), name


def test_plain_cg_does_not_flag_collinear_points():
    """A documented weakness (the stability table shows it): density is fine along a line, so no flag."""
    est = cases.collinear(300).estimate(get_estimator("cg"))
    assert est.valid.mean() > 0.5 and np.isfinite(est.L[est.valid]).all()


@pytest.mark.parametrize("name,params", LINEAR, ids=IDS)
def test_missing_particles_are_flagged_and_the_rest_exact(name, params):
    c = cases.missing(1200, increment=1e-4)
    est = c.estimate(get_estimator(name, **params))
    gone = c.masks["missing"]
    assert not est.valid[gone].any() and np.isnan(est.L[gone]).all()
    assert est.valid[~gone].mean() > 0.97
    assert rel_err(est, c, ~gone).max() < 1e-7
    mean = est.mean()
    assert np.isfinite(mean).all()
    np.testing.assert_allclose(mean, c.L_exact[0], atol=1e-7 * c.scale)


def test_nan_from_an_estimator_is_caught_not_averaged(homog):
    class Leaky(Estimator):
        name = "leaky"

        def _compute(self, data, q, at_particles):
            L = np.broadcast_to(np.eye(2), (q.shape[0], 2, 2)).copy()
            L[::3] = np.nan
            return L, np.ones(q.shape[0], bool), np.ones(q.shape[0], np.int64), {}

    est = Leaky().estimate(homog.frame)
    assert est.info["nan_leaks"] == len(range(0, homog.n, 3))
    assert not est.valid[::3].any()
    assert np.isfinite(est.L[est.valid]).all()
    np.testing.assert_allclose(est.mean(), np.eye(2))


def test_duplicates_no_exception_and_exact(homog):
    c = cases.duplicates(1500)
    for name, params in LINEAR:
        est = c.estimate(get_estimator(name, **params))
        assert est.info["nan_leaks"] == 0
        assert rel_err(est, c).max() < 1e-9, name
    dl = c.estimate(get_estimator("delaunay"))
    assert not dl.valid.all()  # Qhull drops one of each duplicate pair: flagged, not NaN-leaked


def test_flipped_simplices_between_frames_are_left_out():
    """The mirrored disk collapses onto a line at the midpoint: reference simplices there are rejected when
    sampled (poor quality), Delaunay simplices that turned inside out are left out; far away all is exact."""
    c = cases.flipped(1500)
    far = c.masks["evaluate"]
    dl = c.estimate(get_estimator("delaunay"))
    assert dl.info["n_inverted_simplices"] > 0
    assert not dl.valid[c.masks["region"]].all()
    for name in ("reftri", "delaunay", "lsq"):
        est = c.estimate(get_estimator(name))
        assert rel_err(est, c, far).max() < 1e-6, name


def test_inverted_map_flag():
    dt = 1.0
    L = np.stack([np.zeros((2, 2)), np.diag([-2.0, 0.0]) / 0.5 * 2, np.diag([0.1, -0.1])])
    # A = L dt; reflection x -> -x in axis 0 gives (I + A/2) singular-ish: det F <= 0 for |A_00/2| >= 1
    assert inverted_map(L, dt).tolist() == [False, True, False]


def test_sparse_region_no_exception_no_leak():
    c = cases.sparse_region(1500)
    for name, params in LINEAR:
        est = c.estimate(get_estimator(name, **params))
        assert est.info["nan_leaks"] == 0
        assert np.isfinite(est.L[est.valid]).all()


# ----------------------------------------------------------------------------- cases
def test_shear_band_case_matches_eqs_12_13():
    c = cases.shear_band(1500, angle_deg=55.0, half_width=5.0, lam=2.0)
    band = c.masks["band"]
    g, th = shear_flow(c.L_exact[band])
    np.testing.assert_allclose(g, 2.0)
    np.testing.assert_allclose(np.degrees(th), 55.0)
    assert np.all(c.L_exact[~band] == 0)
    # continuous velocity: v = lam clip(x.n, -w, w) t, so |v| <= lam w
    assert np.abs(np.linalg.norm(c.frame.v, axis=1)).max() <= 2.0 * 5.0 + 1e-12
    assert 0.1 < band.mean() < 0.5


def test_rattler_case_and_calibration():
    c = cases.rattlers(3000)
    r = c.masks["rattler"]
    assert abs(r.mean() - 0.05) < 0.002
    assert np.median(c.frame.radii[r]) < np.median(c.frame.radii[~r])  # the small ones
    assert c.meta["detected"] > 0.9
    ls4 = c.estimate(get_estimator("lsq", cutoff=4))
    e4 = np.sqrt(np.mean(rel_err(ls4, c, ~r) ** 2))
    assert 1.5 < e4 < 4.0  # about 2.6 |L0| (see the case docstring)
    rt = c.estimate(get_estimator("reftri", edge=4, exclude_rattlers=True))
    assert np.sqrt(np.mean(rel_err(rt, c, ~r) ** 2)) < 1e-10


def test_packing_is_polydisperse_and_dense():
    x, r, (w, h) = cases.disk_packing(2000)
    assert r.max() / r.min() == pytest.approx(3.0, rel=0.01)
    assert np.sum(np.pi * r * r) / (w * h) == pytest.approx(0.84, rel=1e-6)
    coord = cases.contact_coordination(x, r)
    assert 3.0 < coord.mean() < 5.0


def test_large_increment_error_is_second_order():
    errs = []
    for inc in (0.01, 0.1):
        c = cases.large_increment(800, increment=inc)
        est = c.estimate(get_estimator("lsq"))
        errs.append(np.sqrt(np.mean(rel_err(est, c) ** 2)))
    assert 50 < errs[1] / errs[0] < 200  # x10 increment -> x100 error


def test_dem_frames_roundtrip(tmp_path):
    x, r, _ = cases.disk_packing(800)
    D = np.diag([0.05, -0.1])
    dt = 1e-3
    x1 = x + (x - x.mean(0)) @ D.T * dt
    p = tmp_path / "dem.npz"
    np.savez(p, ids=np.arange(800) + 7, x0=x, x1=x1, radii=r, dt=dt, D22_bc=-0.1)
    c = cases.dem_frames(str(p))
    est = c.estimate(get_estimator("reftri"))
    m = c.masks["middle"] & est.valid
    assert est.L[m, 1, 1].mean() == pytest.approx(-0.1, rel=1e-3)


def test_registry_and_errors(homog):
    assert set(ESTIMATORS) == {"reftri", "delaunay", "lsq", "cg", "yade_tw", "ovito"}
    with pytest.raises(TypeError):
        get_estimator("lsq", radius=3)
    with pytest.raises(ValueError):
        get_estimator("nope")
    f = Frame(ids=np.arange(5), x=np.random.default_rng(0).random((5, 2)), v=None, radii=np.ones(5))
    with pytest.raises(ValueError, match="no velocities"):
        estimate("lsq", f)
    with pytest.raises(NotImplementedError):
        get_estimator("yade_tw").estimate(homog.frame, points=np.zeros((3, 2)))


def test_yade_unavailable_is_reported(monkeypatch, homog):
    monkeypatch.setenv("REFTRI_YADE", "/nonexistent/yade")
    with pytest.raises(MethodUnavailable, match="not found"):
        get_estimator("yade_tw").estimate(homog.frame)


@pytest.mark.yade
@pytest.mark.skipif(not os.path.exists("/usr/bin/yade"), reason="YADE is not installed (/usr/bin/yade absent)")
def test_yade_tesselation_wrapper_on_homogeneous():
    c = cases.homogeneous(600)
    est = c.estimate(get_estimator("yade_tw"))
    assert est.valid.mean() > 0.5  # particles on the slab's hull come back as zero tensors: flagged
    assert rel_err(est, c).max() < 1e-4  # first order in the tiny increment
    assert est.info["n_zero_tensors"] == int((~est.valid).sum())
