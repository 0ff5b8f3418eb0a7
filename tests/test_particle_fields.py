"""Per-particle and gridded fields (reftri.core.particle_fields): exactness on linear fields, a band, rattlers
without contact data, the VTI writer read back by pyvista and pvpython, and the option end to end through
`reftri dumps` (VTU point data and the VTI series)."""
from __future__ import annotations

import math
import os
import subprocess
import sys

import numpy as np
import pytest

from conftest import PVPYTHON, ROOT, pvpython_read_last
from reftri.analysis import cases
from reftri.core import particle_fields as PF
from reftri.core.sampling import rattler_mask
from reftri.io.vtu import read_pvd

NUMBA_PATHS = [True, False] if PF.HAVE_NUMBA else [False]


def two_frames_with_rattlers(n=4000, fraction=0.05, move=0.1, seed=0):
    """Homogeneous L0 between two frames, except `fraction` of particles moved by `move` spacings (no contacts)."""
    x, r, _ = cases.disk_packing(n, seed=seed)
    L0 = cases.L0_2D
    dt = 1e-3 / np.linalg.norm(L0)
    c = x.mean(axis=0)
    rng = np.random.default_rng(seed + 3)
    rat = np.zeros(n, bool)
    rat[rng.choice(n, int(fraction * n), replace=False)] = True
    x1 = c + (x - c) @ (np.eye(2) + L0 * dt).T
    ang = rng.uniform(0, 2 * np.pi, rat.sum())
    x1[rat] += move * np.stack([np.cos(ang), np.sin(ang)], 1)  # spacing ~ 1 (mean diameter 1)
    xm, vm = 0.5 * (x + x1), (x1 - x) / dt
    L_cd = 2 * (L0 * dt) @ np.linalg.inv(2 * np.eye(2) + L0 * dt) / dt  # central difference of the map I + L0 dt
    return xm, vm, dt, L_cd, rat


@pytest.mark.parametrize("use_numba", NUMBA_PATHS)
@pytest.mark.parametrize("combine", ["mean", "robust"])
def test_homogeneous_exact_at_every_non_rattler(use_numba, combine):
    c = cases.homogeneous(3000)
    f = c.frame
    excl = rattler_mask(f.extra["coordination"], 2)
    pf = PF.particle_field(f.x, f.v, 4.0, exclude=excl, combine=combine, use_numba=use_numba, seed=3)
    assert pf.valid.all()
    err = np.abs(pf.L - c.L_exact).max(axis=(1, 2))
    assert err.max() < 1e-9  # the excluded particles take a neighbour's value: exact too
    assert pf.count[~excl].min() >= 1 and pf.count[excl].max() == 0
    assert (pf.fallback == excl).all()
    assert 6 <= pf.count[~excl].mean() <= 11  # about per_point = 8 simplices per particle
    assert not pf.outlier.any()


@pytest.mark.parametrize("use_numba", NUMBA_PATHS)
def test_homogeneous_3d_exact(use_numba):
    c = cases.homogeneous_3d(3000)
    f = c.frame
    pf = PF.particle_field(f.x, f.v, 2.5, use_numba=use_numba)
    inner = np.all((f.x > f.x.min(0) + 1.5) & (f.x < f.x.max(0) - 1.5), axis=1)
    assert pf.valid[inner].all()
    assert np.abs(pf.L[pf.valid] - c.L_exact[pf.valid]).max() < 1e-9
    assert pf.simplices.shape[1] == 4


@pytest.mark.parametrize("use_numba", NUMBA_PATHS)
def test_rattlers_without_contacts_robust_is_exact(use_numba):
    x, v, dt, L_cd, rat = two_frames_with_rattlers()
    mean = PF.particle_field(x, v, 4.0, dt=dt, combine="mean", use_numba=use_numba)
    rob = PF.particle_field(x, v, 4.0, dt=dt, combine="robust", use_numba=use_numba)
    e_mean = np.linalg.norm(mean.L[~rat] - L_cd, axis=(1, 2)) / np.linalg.norm(L_cd)
    e_rob = np.linalg.norm(rob.L[~rat] - L_cd, axis=(1, 2)) / np.linalg.norm(L_cd)
    assert np.sqrt(np.mean(e_mean ** 2)) > 1.0  # the plain mean is spoiled by the rattlers
    assert rob.valid.all() and e_rob.max() < 1e-6  # the robust combination leaves every rattler out
    assert rob.outlier[rat].mean() > 0.98  # (a rattler no simplex reached need not be flagged)
    assert rob.outlier[~rat].mean() < 0.01


def test_shear_band_inside_and_outside():
    c = cases.shear_band(6000, half_width=5.0)
    f = c.frame
    b = math.radians(c.meta["angle_deg"])
    s = (f.x - 0.5 * (f.x.min(0) + f.x.max(0))) @ np.array([math.cos(b), math.sin(b)])
    edge = 2.5
    for combine in ("mean", "robust"):
        pf = PF.particle_field(f.x, f.v, edge, combine=combine)
        reach = (1.0 + PF.SNAP_TOLERANCE) * edge  # vertices snap up to SNAP_TOLERANCE edge off
        inside = np.abs(s) < 5.0 - reach - 0.5
        outside = np.abs(s) > 5.0 + reach + 0.5
        assert inside.sum() > 100 and outside.sum() > 1000
        np.testing.assert_allclose(pf.L[inside], c.L_exact[inside], atol=1e-9)
        np.testing.assert_allclose(pf.L[outside], 0.0, atol=1e-9)
        g = pf.point_data()["field_gdot_max"]
        np.testing.assert_allclose(g[inside], 1.0, atol=1e-9)
        np.testing.assert_allclose(pf.point_data()["field_theta_deg"][inside], c.meta["angle_deg"], atol=1e-6)


@pytest.mark.parametrize("use_numba", NUMBA_PATHS)
def test_robust_keeps_band_edges(use_numba):
    """No rattler in a sharp band: the robust combination must not leave out the particles at the band's edges
    (their motion is that of the field on their own side), and so be no less accurate than the plain mean."""
    c = cases.shear_band(6000, half_width=5.0)
    f = c.frame

    def rms(pf):
        return float(np.sqrt(np.mean(np.linalg.norm(pf.L - c.L_exact, axis=(1, 2)) ** 2)))

    for edge in (1.4, 2.0, 3.0) if use_numba is not False else (2.0,):
        mean = PF.particle_field(f.x, f.v, edge, combine="mean", use_numba=use_numba)
        rob = PF.particle_field(f.x, f.v, edge, use_numba=use_numba)
        first = PF.particle_field(f.x, f.v, edge, rescue=False, use_numba=use_numba)
        assert first.outlier.mean() > 0.03  # the residual test alone flags the band's edges ...
        assert rob.outlier.mean() < 0.01  # ... the rescue gives them back
        assert rob.valid.all() and rms(rob) <= rms(mean)


def test_grid_field_homogeneous_and_band():
    c = cases.homogeneous(3000)
    f = c.frame
    pf = PF.particle_field(f.x, f.v, 4.0)
    g = PF.grid_field(f.x, pf, 1.0)
    assert g.shape[2] == 1 and g.L.shape[0] == np.prod(g.shape)
    ok = g.count > 0
    assert ok.mean() > 0.85  # nodes beyond the outermost simplices stay NaN
    np.testing.assert_allclose(g.L[ok], np.broadcast_to(cases.L0_2D, g.L[ok].shape), atol=1e-9)
    assert np.isnan(g.L[~ok]).all()
    if PF.HAVE_NUMBA:
        g2 = PF.grid_field(f.x, pf, 1.0, use_numba=False)
        np.testing.assert_array_equal(g.count, g2.count)
        np.testing.assert_allclose(g.L[ok], g2.L[ok], atol=1e-12)


def test_bad_input_is_named():
    x = np.random.default_rng(0).random((50, 2))
    with pytest.raises(ValueError, match="edge must be positive"):
        PF.particle_field(x, x, 0.0)
    with pytest.raises(ValueError, match="combine"):
        PF.particle_field(x, x, 1.0, combine="median")
    with pytest.raises(ValueError, match="shape"):
        PF.particle_field(x, x[:, :1], 1.0)


def write_grid(tmp_path):
    from reftri.io.vti import ImageSeriesWriter

    c = cases.shear_band(2000)
    pf = PF.particle_field(c.frame.x, c.frame.v, 3.0)
    g = PF.grid_field(c.frame.x, pf, 1.5)
    w = ImageSeriesWriter(tmp_path, "field")
    for k in range(2):
        w.write(float(k), k, g.shape, g.origin, g.spacing, g.point_data())
    return g


def test_vti_pyvista_round_trip(tmp_path):
    pv = pytest.importorskip("pyvista")
    g = write_grid(tmp_path)
    entries = read_pvd(tmp_path / "field.pvd")
    assert [t for t, _ in entries] == [0.0, 1.0]
    img = pv.read(entries[-1][1])
    assert tuple(img.dimensions) == g.shape
    np.testing.assert_allclose(img.spacing, (g.spacing,) * 3)
    np.testing.assert_allclose(img.origin, g.origin)
    pd = g.point_data()
    np.testing.assert_array_equal(img.point_data["count"], pd["count"])
    L9 = np.asarray(img.point_data["L"])
    np.testing.assert_array_equal(L9[:, [0, 1, 3, 4]], pd["L"].reshape(-1, 4))
    np.testing.assert_array_equal(img.point_data["gdot_max"], pd["gdot_max"])
    # node (i, j) sits at origin + (i, j) h, x fastest
    pts = np.asarray(img.points)
    np.testing.assert_allclose(pts[1] - pts[0], (g.spacing, 0, 0))


def test_vti_pvpython_reads_same_arrays(tmp_path):
    if PVPYTHON is None:
        pytest.skip("ParaView's pvpython is not installed (Debian package paraview)")
    g = write_grid(tmp_path)
    got = pvpython_read_last(tmp_path / "field.pvd", tmp_path)
    assert got["times"] == [0.0, 1.0]
    assert tuple(got["dims"]) == g.shape
    np.testing.assert_allclose(got["spacing"], (g.spacing,) * 3)
    pd = g.point_data()
    np.testing.assert_array_equal(np.asarray(got["point"]["count"]), pd["count"])
    gd = np.array([np.nan if v is None else v for v in got["point"]["gdot_max"]], dtype=float)
    np.testing.assert_array_equal(gd, pd["gdot_max"])


def test_dumps_point_fields_end_to_end(tmp_path):
    pv = pytest.importorskip("pyvista")
    out = tmp_path / "run"
    data = ROOT / "tests" / "data" / "biaxial_small"
    cmd = [sys.executable, "-m", "reftri", "dumps", str(data / "dump.*.liggghts"), "--out", str(out), "--dim", "2",
           "--count", "500", "--point-fields", "--field-grid", "0.5", "--seed", "1"]
    env = dict(os.environ, PYTHONPATH=str(ROOT / "plugin"))
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    vtus = read_pvd(out / "reftri.pvd")
    vtis = read_pvd(out / "field.pvd")
    assert len(vtus) == len(vtis) == 11
    assert [t for t, _ in vtus] == [t for t, _ in vtis]
    last = pv.read(vtus[-1][1])
    for name in ("field_L", "field_D", "field_W", "field_tr_L", "field_gdot_max", "field_theta_deg", "field_count",
                 "field_outlier", "field_valid"):
        assert name in last.point_data.keys(), name
    assert last.point_data["field_L"].shape == (last.n_points, 9)
    valid = last.point_data["field_valid"] == 1
    assert valid.mean() > 0.95
    gd = last.point_data["field_gdot_max"][valid]
    assert np.isfinite(gd).all() and (gd >= 0).all()
    # D is the symmetric part of L, tr L its trace
    L = last.point_data["field_L"][valid].reshape(-1, 3, 3)
    np.testing.assert_allclose(last.point_data["field_D"][valid].reshape(-1, 3, 3), 0.5 * (L + L.transpose(0, 2, 1)))
    np.testing.assert_allclose(last.point_data["field_tr_L"][valid], np.trace(L, axis1=1, axis2=2), atol=1e-12)
    img = pv.read(vtis[-1][1])
    assert img.n_points == int(np.prod(img.dimensions)) and img.dimensions[2] == 1
    assert np.isfinite(img.point_data["gdot_max"]).mean() > 0.5
    # the biaxial test compresses vertically: the field's mean D22 is negative, like the statistics' mean
    import csv

    rows = list(csv.DictReader(open(out / "stats.csv")))
    assert float(rows[-1]["all_D22_mean"]) < 0
    assert np.median(last.point_data["field_D"][valid][:, 4]) < 0


def test_reftri_incident_estimator_and_ovito():
    from reftri.analysis.methods import estimate, grid_points
    from reftri.analysis.methods.ovito import OvitoAtomicStrain

    c = cases.homogeneous(3000, form="positions")
    est = estimate("reftri", c.frame, c.frame1, dt=c.dt, edge=3, field="incident")
    assert est.valid.mean() > 0.99
    assert np.abs(est.L[est.valid] - c.L_exact[est.valid]).max() < 1e-5 * np.linalg.norm(cases.L0_2D)
    q = grid_points(c.frame.x, 2.0, margin=4.0)
    at = estimate("reftri", c.frame, c.frame1, dt=c.dt, edge=3, field="incident", points=q)
    assert at.valid.mean() > 0.95
    assert np.abs(at.L[at.valid] - cases.L0_2D).max() < 1e-5 * np.linalg.norm(cases.L0_2D)
    ok, why = OvitoAtomicStrain.available()
    if not ok:
        pytest.skip(why)
    ov = estimate("ovito", c.frame, c.frame1, dt=c.dt, cutoff=3)
    assert ov.valid.all()
    np.testing.assert_allclose(ov.L, c.L_exact, atol=1e-5 * np.linalg.norm(cases.L0_2D))


@pytest.mark.skipif(not PF.HAVE_NUMBA, reason="numba kernels")
def test_network_medians_are_the_sorted_medians():
    """The medians of the robust combination (sorting networks up to NET_MAX values, insertion beyond): the two
    middle values of the sorted values, with ties, signed zeros and already sorted input, for every size."""
    rng = np.random.default_rng(5)
    for k in range(1, PF.NET_MAX + 9):
        for trial in range(40):
            a = rng.integers(-2, 3, k).astype(float) * (1.0 if trial % 2 else 1e-3 * rng.random(k) + 1.0)
            if trial % 5 == 0:
                a.sort()
            if trial % 7 == 0:
                a[a == 0] = -0.0
            lo, hi = PF._nb_middle(a.copy(), k)
            s = np.sort(a)
            assert hi == s[k // 2] and lo == (s[k // 2 - 1] if k % 2 == 0 else s[k // 2])
            assert PF._nb_median_of(a.copy(), k) == np.median(a)
    L = rng.normal(size=(50, 4))
    start = np.array([0, 0, 7, 20, 50])
    rows = rng.permutation(50)
    use = rng.random(50) < 0.8
    out = np.zeros((4, 4))
    PF._nb_median(L, start, rows, use, np.ones(4, bool), out)
    for p in range(4):
        mine = rows[start[p]:start[p + 1]]
        mine = mine[use[mine]]
        assert np.array_equal(out[p], np.median(L[mine], axis=0) if mine.size else np.full(4, np.nan), equal_nan=True)
