"""The band locator (reftri.analysis.band): known synthetic bands, parallel bands, no band, 3D, and a demo run."""
import warnings

import numpy as np
import pytest

import reftri
from reftri.analysis.band import band_polygon, locate_band


def lattice(n, dims, seed):
    """A jittered square lattice of about n points in the box [0, dims]."""
    rng = np.random.default_rng(seed)
    vol = float(np.prod(dims))
    a = (vol / n) ** (1.0 / len(dims))
    axes = [np.arange(0.5 * a, L, a) for L in dims]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(dims))
    return g + rng.uniform(-0.3 * a, 0.3 * a, g.shape), np.full(g.shape[0], 0.42 * a), rng


def band_field(x, normal, centre, thickness, lam, rng, noise=0.02):
    """Ideal band v = lam clip(s, -T/2, T/2) t (method.md eqs. 12-13), s = (x - c) . n, plus noise and a
    homogeneous compression outside."""
    d = x.shape[1]
    n = np.asarray(normal, float)
    t = np.zeros(d)
    t[0], t[1] = n[1], -n[0]
    t /= np.linalg.norm(t)
    s = (x - centre) @ n
    v = lam * np.clip(s, -thickness / 2, thickness / 2)[:, None] * t[None, :]
    L0 = np.zeros((d, d))
    L0[0, 0], L0[1, 1] = 0.05 * lam, -0.05 * lam
    v += x @ L0.T
    return v + rng.normal(0.0, noise * lam * thickness / 10, x.shape)


def measured(x, r, v, edge, count, seed=0):
    s = reftri.sample_simplices(x, r, edge, count, seed=seed, warn=False)
    f = reftri.simplex_fields(x, v, s)
    return x[s].mean(axis=1), f


@pytest.mark.parametrize("angle, thickness_d, edge_d", [(55.0, 10.0, 4.0), (125.0, 14.0, 4.0), (10.0, 8.0, 3.0),
                                                        (90.0, 10.0, 5.0), (172.0, 12.0, 4.0)])
def test_synthetic_band_angle_width_position(angle, thickness_d, edge_d):
    x, r, rng = lattice(3000, (1.0, 2.0), seed=int(angle))
    d = 2 * r.mean()
    b = np.radians(angle)
    n = np.array([np.cos(b), np.sin(b)])
    centre = np.array([0.45, 1.05])
    T = thickness_d * d
    v = band_field(x, n, centre, T, lam=2.0, rng=rng)
    cen, f = measured(x, r, v, edge_d * d, 1500, seed=1)
    band = locate_band(cen, f.gdot_max, mean_diameter=d, valid=f.valid, n_boot=20, seed=0)
    assert band.detected
    err = abs((band.angle_deg - angle + 90.0) % 180.0 - 90.0)
    assert err < 2.0, (band.angle_deg, angle)
    assert abs(band.thickness / T - 1.0) < 0.2, (band.thickness, T)
    assert abs(band.thickness_d - thickness_d) < 0.2 * thickness_d
    # the centre line passes through the band centre
    assert abs((centre - band.point) @ band.normal) < 0.1 * T
    assert band.n_bands == 1
    # the trace is perpendicular to the normal; the direction is the flow direction t = (sin, -cos)
    assert abs(band.direction @ band.normal) < 1e-12
    assert abs((band.trace_deg - band.angle_deg) % 180.0 - 90.0) < 1e-9
    # bootstrap uncertainties are finite, small, and the error is within a few of them (or 0.5 deg)
    assert 0 < band.angle_std < 2.0 and 0 < band.thickness_std < 0.2 * T
    assert err < max(4 * band.angle_std, 0.5)
    # the kinematics: inside the band th_max is the band normal (eqs. 12-13), tilted by the superposed
    # homogeneous compression (5 % of the band rate) by about a degree
    inside = f.valid & (np.abs((cen - centre) @ n) < 0.3 * T)
    th = np.degrees(f.theta[inside])
    dev = (th - angle + 90.0) % 180.0 - 90.0
    assert abs(np.average(dev, weights=f.gdot_max[inside])) < 3.0


def test_parallel_bands_are_counted():
    x, r, rng = lattice(5000, (1.0, 2.0), seed=3)
    d = 2 * r.mean()
    b = np.radians(55.0)
    n = np.array([np.cos(b), np.sin(b)])
    v = sum(band_field(x, n, np.array([0.5, 1.0]) + off * n, 5 * d, 2.0, rng, noise=0.005)
            for off in (-0.35, 0.0, 0.35))
    cen, f = measured(x, r, v, 3 * d, 2500)
    band = locate_band(cen, f.gdot_max, mean_diameter=d, valid=f.valid, n_boot=5)
    assert band.detected and abs(band.angle_deg - 55.0) < 2.0
    assert band.n_bands == 3
    offs = np.sort(np.array(band.band_offsets) - band.offset)
    np.testing.assert_allclose(np.diff(offs), [0.35, 0.35], atol=3 * d)


def test_homogeneous_field_has_no_band():
    x, r, rng = lattice(3000, (1.0, 2.0), seed=4)
    L0 = np.array([[0.1, 0.02], [0.0, -0.2]])
    v = x @ L0.T + rng.normal(0, 1e-3, x.shape)
    cen, f = measured(x, r, v, 4 * 2 * r.mean(), 1500)
    band = locate_band(cen, f.gdot_max, mean_diameter=2 * r.mean(), valid=f.valid, n_boot=5)
    assert not band.detected
    assert band.strength < 3 * band.null_strength + 0.05
    # constant values: no structure at all, and no crash
    flat = locate_band(cen, np.full(len(cen), 0.3), n_boot=0)
    assert not flat.detected and flat.strength == 0.0


def test_too_few_simplices_and_bad_input():
    b = locate_band(np.zeros((3, 2)), np.ones(3))
    assert not b.detected and np.isnan(b.angle_deg)
    with pytest.raises(ValueError):
        locate_band(np.zeros((5, 4)), np.ones(5))
    with pytest.raises(ValueError):
        locate_band(np.zeros((5, 2)), np.ones(4))


def test_band_3d():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        x, r, rng = lattice(6000, (1.0, 2.0, 0.4), seed=5)
        d = 2 * r.mean()
        b = np.radians(55.0)
        n = np.array([np.cos(b), np.sin(b), 0.0])
        T = 8 * d
        v = band_field(x, n, np.array([0.5, 1.0, 0.2]), T, 2.0, rng, noise=0.01)
        cen, f = measured(x, r, v, 3 * d, 2500)
    band = locate_band(cen, f.gdot_max, mean_diameter=d, valid=f.valid, n_boot=5)
    assert band.detected and band.dim == 3
    tilt = np.degrees(np.arccos(min(1.0, abs(band.normal @ n))))
    assert tilt < 4.0, band.normal
    assert band.plane_axes == (0, 1) and abs(band.angle_deg - 55.0) < 4.0
    assert abs(band.thickness / T - 1.0) < 0.2
    poly = band_polygon(band, x)  # a prism mask along z
    assert poly.shape == (4, 2)


def test_band_polygon_covers_the_middle_of_the_band():
    x, r, rng = lattice(3000, (1.0, 2.0), seed=6)
    d = 2 * r.mean()
    b = np.radians(55.0)
    n = np.array([np.cos(b), np.sin(b)])
    T = 10 * d
    v = band_field(x, n, np.array([0.5, 1.0]), T, 2.0, rng)
    cen, f = measured(x, r, v, 4 * d, 1500)
    band = locate_band(cen, f.gdot_max, mean_diameter=d, valid=f.valid, n_boot=0)
    poly = reftri.Polygon(band_polygon(band, x))
    inside = poly.contains(x)
    assert inside.sum() > 30
    s = (x[inside] - np.array([0.5, 1.0])) @ n
    assert np.all(np.abs(s) <= 0.6 * T)  # within the band (with the FWHM uncertainty)
    assert poly.area == pytest.approx(0.6 * band.thickness * np.ptp(((x - band.point) @ band.direction)[
        np.abs((x - band.point) @ band.normal) <= band.thickness / 2]), rel=0.02)


def test_band_in_a_demo_run_matches_truth_and_histogram_mean(tmp_path):
    from reftri.analysis.inspect_run import make_demo_run, read_snapshot
    from reftri.io.vtu import read_csv, read_pvd

    run = make_demo_run(tmp_path / "run", n_particles=2000, n_steps=6, count=1200, seed=2)
    last = read_pvd(run / "reftri.pvd")[-1][1]
    snap = read_snapshot(last)
    band = locate_band(snap.centroids, snap.gdot, mean_diameter=snap.mean_diameter, valid=snap.valid, n_boot=10)
    assert band.detected
    assert abs(band.angle_deg - 55.0) < 2.0
    assert abs(band.thickness_d / 10.0 - 1.0) < 0.2
    stats = read_csv(run / "stats.csv")
    # the gdot-weighted mean direction on [0, 90) (the paper's fig. 10 measure) agrees with the band
    assert abs(stats["middle_theta_w_mean_lo"][-1] - band.angle_deg) < 2.0
    assert stats["middle_theta_w_share_lo"][-1] > 0.8


def test_margin_ignores_a_sheared_edge_strip():
    """A flexible boundary shears its outermost particles: with a margin the strip is not the band."""
    x, r, rng = lattice(3000, (1.0, 2.0), seed=7)
    d = 2 * r.mean()
    b = np.radians(55.0)
    n = np.array([np.cos(b), np.sin(b)])
    v = band_field(x, n, np.array([0.5, 1.0]), 10 * d, 1.0, rng)
    edge = x[:, 0] > 1.0 - 1.5 * d  # the right edge strip slides fast
    v[edge, 1] += 6.0 * (x[edge, 0] - (1.0 - 1.5 * d))  # 6x the band rate
    cen, f = measured(x, r, v, 4 * d, 1500)
    plain = locate_band(cen, f.gdot_max, mean_diameter=d, valid=f.valid, n_boot=0)
    trimmed = locate_band(cen, f.gdot_max, mean_diameter=d, valid=f.valid, n_boot=10, margin=2 * d, hull_points=x)
    assert abs(plain.angle_deg % 180.0) < 5 or abs(plain.angle_deg - 180.0) < 5  # the strip (normal along x)
    assert abs(trimmed.angle_deg - 55.0) < 2.0 and trimmed.dominant
    assert trimmed.n_simplices < plain.n_simplices


def test_plane_attitude():
    from reftri.analysis.band import horizontal_axes, plane_attitude

    assert horizontal_axes(2) == (0, 1) and horizontal_axes(1) == (2, 0) and horizontal_axes(0) == (1, 2)
    dip, az = plane_attitude(np.array([0.0, 0.0, 1.0]))
    assert dip == pytest.approx(0.0)
    dip, az = plane_attitude(np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]))
    np.testing.assert_allclose(dip, [90.0, 90.0])
    a, b = np.radians(55.0), np.radians(30.0)
    n = np.array([np.sin(a) * np.cos(b), np.sin(a) * np.sin(b), np.cos(a)])
    for sign in (1.0, -1.0):  # n and -n are one plane
        dip, az = plane_attitude(sign * n)
        assert dip == pytest.approx(55.0) and az == pytest.approx(30.0)
    # the same plane with y up: the normal's y component is the vertical one
    dip, az = plane_attitude(n[[2, 0, 1]] * [1, 1, 1], vertical=0)
    assert dip == pytest.approx(55.0)


def test_band_3d_plane_with_confidence_intervals():
    """A band dipping 55 deg towards azimuth 30 deg (z up): the located plane's dip, azimuth, position and
    thickness, each with a bootstrap interval."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        x, r, rng = lattice(7000, (1.0, 1.0, 1.6), seed=8)
        d = 2 * r.mean()
        a, b = np.radians(55.0), np.radians(30.0)
        n = np.array([np.sin(a) * np.cos(b), np.sin(a) * np.sin(b), np.cos(a)])
        centre = np.array([0.5, 0.5, 0.8])
        T = 7 * d
        v = band_field(x, n, centre, T, 2.0, rng, noise=0.01)
        cen, f = measured(x, r, v, 3 * d, 3000)
    band = locate_band(cen, f.gdot_max, mean_diameter=d, valid=f.valid, n_boot=20, vertical=2)
    assert band.detected and band.vertical_axis == 2
    assert abs(band.dip_deg - 55.0) < 4.0 and abs((band.azimuth_deg - 30.0 + 180) % 360 - 180) < 6.0, \
        (band.dip_deg, band.azimuth_deg)
    for k in ("dip", "azimuth", "offset", "thickness"):
        lo, hi, est = getattr(band, f"{k}_ci_lo"), getattr(band, f"{k}_ci_hi"), getattr(band, f"{k}_deg" if k in
                                                                                          ("dip", "azimuth") else k)
        assert lo <= est <= hi and hi - lo > 0, (k, lo, est, hi)
    assert band.dip_ci_hi - band.dip_ci_lo < 15.0 and band.boot_normals.shape[1] == 3
    assert abs(band.thickness / T - 1.0) < 0.25
    # the plane passes through the band's centre: its distance to the located plane is small
    assert abs((centre - band.point) @ band.normal) < 0.5 * T
    assert np.all(np.abs(band.boot_normals @ band.normal) > np.cos(np.radians(12.0)))  # oriented alike
    row = band.as_dict()
    assert {"dip_deg", "dip_ci_lo", "azimuth_ci_hi", "thickness_ci_lo"} <= set(row)
