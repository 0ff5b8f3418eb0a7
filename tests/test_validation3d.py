"""`reftri validate` on 3D runs (analysis.validation3d): the pieces on fields with known answers, then a real YADE
cuboid triaxial and the LIGGGHTS plane-strain prism through the in-process hook, both small."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from reftri.analysis import validation3d as v3
from reftri.core.regions import Box
from reftri.core.tiling import material_tiling_simplices, tiling_measure
from reftri.io.boundary import BoundaryTable
from conftest import ROOT

PY = sys.executable


def packing(rng, n=8):
    g = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3).astype(float)
    return g + rng.uniform(-0.25, 0.25, g.shape)


def test_exact_tiling_mean_of_an_affine_field_is_its_gradient():
    rng = np.random.default_rng(0)
    x = packing(rng)
    L0 = rng.normal(size=(3, 3))
    v = x @ L0.T + 1.0
    s = material_tiling_simplices(x, np.full(len(x), 0.45))
    LV = v3.integrated_gradient(x, v, s)
    vol = tiling_measure(x, s)[1]
    np.testing.assert_allclose(LV.sum(axis=0) / vol.sum(), L0, atol=1e-10)
    means = v3.exact_region_means(x, v, np.full(len(x), 0.45), {"all": None, "half": Box((0, 0), (3.5, 7))})
    for D in means.values():
        np.testing.assert_allclose(D, 0.5 * (L0 + L0.T), atol=1e-10)
    # 2D and a sliver: int L dA stays finite (no inverse) and sums exactly
    x2 = np.array([[0, 0], [1, 0], [0, 1], [1, 1e-14]], dtype=float)
    s2 = np.array([[0, 1, 2], [1, 3, 2], [0, 1, 3]])
    L2 = rng.normal(size=(2, 2))
    np.testing.assert_allclose(v3.integrated_gradient(x2, x2 @ L2.T, s2)[:2].sum(axis=0) / 0.5, L2, atol=1e-12)
    assert np.isfinite(v3.integrated_gradient(x2, x2 @ L2.T, s2)).all()


@pytest.mark.parametrize("estimator", ["plain", "area"])
def test_the_difference_from_the_exact_tiling_has_the_error_of_both(estimator):
    """The exact tiling of a region spanning the gap is a surface integral over its outer particles, so their
    non-affine motion is in it at full weight: against it the estimate's own error is too small, the error of
    the difference (`tiling_difference_variances`) is the Monte Carlo spread of estimate - tiling."""
    from test_block_sem import jittered

    from reftri.core.sampling import sample_simplices
    from reftri.core.stats import shape_gradients

    rng = np.random.default_rng(4)
    x = jittered(rng, 3, 10)
    r = np.full(len(x), 0.4)
    edge = 4.0
    s = sample_simplices(x, r, edge, 2 * len(x), seed=5)
    G = shape_gradients(x, s)
    tiles = material_tiling_simplices(x, r)
    valid = np.ones(len(s), dtype=bool)
    rows, a = v3.estimator_weights(x, s, valid, None, estimator=estimator, cell=edge, rmax=0.4)
    diff, var_e, var_d = [], [], []
    for _ in range(40):
        v = x @ np.diag([1.0, -2.0, 1.0]).T + rng.normal(scale=0.3, size=x.shape)
        tiling = v3.exact_tiling(x, v, r, tiles)
        E = np.dot(a, np.einsum("mk,mk->m", v[s[rows]][:, :, 0], G[rows][:, :, 0]))
        diff.append(E - tiling[2][:, 0, 0].sum() / tiling[1].sum())
        ve, _, vd = v3.tiling_difference_variances(x, v, s, valid, tiles, tiling, [("k", None, 0)],
                                                   estimator=estimator, cell=edge, block=edge, rmax=0.4)["k"]
        var_e.append(ve)
        var_d.append(vd)
    rms = np.sqrt(np.mean(np.square(diff)))
    assert rms > 1.3 * np.sqrt(np.mean(var_e))  # the estimate's own error leaves out the tiling's
    assert 0.8 * rms < np.sqrt(np.mean(var_d)) < 1.3 * rms


def test_box_volume_change_of_an_affine_motion_is_ln_det():
    rng = np.random.default_rng(1)
    x0 = packing(rng, 9)
    F = np.eye(3) + 0.05 * rng.normal(size=(3, 3))
    x1 = x0 @ F.T + 0.3
    ids = np.arange(len(x0))
    perm = rng.permutation(len(x0))  # the second frame in another order
    got = v3.material_box_volume_change(x0, ids, x1[perm], ids[perm], np.full(3, 2.0), np.full(3, 6.0))
    assert got == pytest.approx(np.log(np.linalg.det(F)), abs=1e-10)
    P, T = v3._box_surface(np.zeros(3), np.array([1.0, 2.0, 3.0]), 4)
    assert v3.enclosed_volume(P, T) == pytest.approx(6.0, rel=1e-12)
    with pytest.raises(ValueError, match="convex hull"):
        v3.material_box_volume_change(x0, ids, x1, ids, np.full(3, -1.0), np.full(3, 6.0))


def test_wall_rates_are_those_of_the_increments(tmp_path):
    t = np.linspace(0, 1, 11)
    table = tmp_path / "boundary.csv"
    rx, ry = 0.3, -0.8
    spans = np.c_[2.0 * np.exp(rx * t), 4.0 * np.exp(ry * t ** 2), np.full(t.size, 1.5)]
    table.write_text("time,span_x,span_y,span_z\n" + "".join(f"{a!r},{b!r},{c!r},{d!r}\n"
                                                               for a, (b, c, d) in zip(t, spans)))
    mid = 0.5 * (t[1:] + t[:-1])
    rows = {"time": mid, "dt": np.diff(t)}
    r = v3.wall_rates(rows, BoundaryTable.read(table))
    np.testing.assert_allclose(r[0]["rate"], rx, rtol=1e-12)
    np.testing.assert_allclose(r[1]["rate"], ry * (t[1:] ** 2 - t[:-1] ** 2) / np.diff(t), rtol=1e-9)
    np.testing.assert_allclose(r[2]["rate"], 0.0, atol=1e-15)
    # without a table, from the rows' midpoint means: the increments' rates smoothed 1:2:1
    rows2 = dict(rows, span_x=0.5 * (spans[1:, 0] + spans[:-1, 0]))
    assert np.median(v3.wall_rates(rows2, None)[0]["rate"]) == pytest.approx(rx, rel=1e-3)


def test_wall_layer_profile_finds_a_fast_first_gap_and_the_wall_touching_layers_motion():
    """A cubic lattice (spacing 1, radii 0.45) whose first gap next to each x wall stretches 3 times as fast as the
    interior: the tiling's D11 within 1 d of the walls is 3, beyond 2 d it is 1, the whole tiling reads the
    centre layers' rate 15/11, and the wall-touching layers move apart at 15."""
    rng = np.random.default_rng(3)
    g = np.stack(np.meshgrid(np.arange(12), np.arange(6), np.arange(6), indexing="ij"), -1).reshape(-1, 3)
    x = g.astype(float) + rng.uniform(-1e-4, 1e-4, g.shape)
    xi = g[:, 0].astype(float)
    vx = np.where(xi <= 1, 3 * xi, np.where(xi <= 10, 3 + (xi - 1), 12 + 3 * (xi - 10)))
    v = np.zeros_like(x)
    v[:, 0] = vx
    r = np.full(len(x), 0.45)
    tiling = v3.exact_tiling(x, v, r)
    prof = v3.wall_layer_profile(x, v, r, 0, tiling)
    assert prof["near_wall"] == pytest.approx(3.0, rel=1e-3)
    assert prof["interior"] == pytest.approx(1.0, rel=1e-3)
    assert 0 < prof["near_fraction"] < 0.2 and 0.5 < prof["interior_fraction"] < 0.9
    assert prof["layer_dv"] == pytest.approx(15.0, rel=1e-9)
    assert v3.exact_region_means(x, v, r, {"all": None}, tiling=tiling)["all"][0, 0] == pytest.approx(15 / 11, rel=1e-3)
    assert v3.centre_layer_gap(x, r, 0) == pytest.approx(11.0, abs=1e-3)
    # an affine field reads its gradient everywhere across the gap
    L = np.diag([0.7, -1.0, 0.2])
    prof = v3.wall_layer_profile(x, x @ L.T, r, 0, v3.exact_tiling(x, x @ L.T, r))
    assert prof["near_wall"] == pytest.approx(0.7, rel=1e-9) and prof["interior"] == pytest.approx(0.7, rel=1e-9)


def test_auto_reference_takes_the_walls_only_where_the_exact_tiling_meets_them():
    ex = {"median_ratio": 1.02, "centre_layer_ratio_median": 1.09}
    assert v3.choose_reference("auto", ex)[0] == "walls"
    # the wall layers' offset (between the wall gap and the centre layers): the walls cannot validate, the tiling does
    ref, why = v3.choose_reference("auto", dict(ex, median_ratio=1.06))
    assert ref == "tiling" and "not checkable against the walls" in why
    # an offset the wall layers do not explain (a wrong dt, a sign): the walls stay, so the check fails
    for bad in (2.0, 0.9, -1.0, 1.10):
        assert v3.choose_reference("auto", dict(ex, median_ratio=bad))[0] == "walls"
    assert v3.choose_reference("walls", dict(ex, median_ratio=1.06))[0] == "walls"
    assert v3.choose_reference("tiling", ex)[0] == "tiling"
    assert v3.choose_reference("auto", None)[0] == "walls"
    # the bracket allows for the median's own sampling error (BRACKET_SE of them): seed 1's D22 of triaxial3d.py,
    # 1.0610 against s / s_c = 1.0582 with a median uncertain by 0.0074, is the wall layers' offset
    seed1 = {"median_ratio": 1.0610, "centre_layer_ratio_median": 1.0582}
    assert v3.choose_reference("auto", seed1)[0] == "walls"  # without a standard error: the bare bracket
    assert v3.choose_reference("auto", dict(seed1, median_ratio_se=0.0074))[0] == "tiling"
    assert v3.choose_reference("auto", dict(seed1, median_ratio=1.08, median_ratio_se=0.0074))[0] == "walls"


def test_criteria_count_steps_within_ten_percent_or_inside_the_ci():
    bc = np.full(6, -1.0)
    m = np.array([-1.0, -1.05, -1.2, -0.85, -1.02, -0.99])
    lo, hi = m - 0.01, m + 0.01
    lo[2], hi[2] = -1.3, -0.95  # step 2 is off by 20 % but its CI holds the answer; step 3 too
    lo[3], hi[3] = -1.05, -0.5
    c = v3.criteria(bc, m, lo, hi, np.ones(6, bool))
    assert c["frac_within_10pct"] == pytest.approx(4 / 6)
    assert c["frac_pass_each_step"] == 1.0 and c["each_step_ok"]
    assert c["median_ratio"] == pytest.approx(1.01)
    assert c["median_ok"] and c["frac_bc_inside_ci95"] == pytest.approx(4 / 6)  # steps 0, 2, 3 and 5 (its edge)
    lo[3] = -0.9  # step 3 (off by 15 %) no longer holds the answer
    assert not v3.criteria(bc, m, lo, hi, np.ones(6, bool))["each_step_ok"]


def test_eq14_box_reads_the_region_its_tetrahedra_stand_for_so_smaller_ones_read_nearer(tmp_path):
    """Eq. 14 on a material box of a motion that dilates most in the middle (u_i = a s sin((x_i - c)/s): tr L
    falls from the centre outwards, as on the LIGGGHTS prism). The persistent tetrahedra centred in the box
    reach beyond it and average in the less dilating material outside: the box's int tr(L) dt reads low, by
    about the edge (here -2.7 to -3.0 % at 6 spacings, -1.5 % at 3 over seeds 1-3, the 95 % CIs 0.5 % wide),
    and the tetrahedra's own volumes say the same, so it is where they sit, not the time integration."""
    import reftri
    from reftri.io.sinks import run_folder_tracker
    from conftest import packing as jittered

    x0, r = jittered(4096, 3, seed=0)
    c, s, a = 7.5, 5.0, 0.05

    def frames():
        for k in range(3):
            u = np.sin((x0 - c) / s) * s
            yield reftri.Frame(np.arange(len(x0)), x0 + a * k / 2 * u, a / 2 * u, r, time=float(k), step=k)

    err = {}
    for edge in (6.0, 3.0):
        out = tmp_path / f"e{edge:g}"
        tr = run_folder_tracker(edge_length=edge, count=3000, rate="increment", mode="persistent", seed=1, out=out,
                                block_sem="off")
        for f in frames():
            tr.step(f)
        tr.close()
        e = v3.eq14_material_box_3d(out, n_boot=200)
        # the box (half-width h = 6): 3 ln((1 + a q) / (1 + a q / 2)), q = sin(h/s) s/h, = 0.0565 (jittered ends)
        assert 0.052 < e["reference_ln_volume_ratio"] < 0.059
        assert e["tetrahedra_volumes_ln_ratio"] == pytest.approx(e["volume_weighted_int_tr_L"], rel=1e-3)
        assert e["edge_diameters"] == pytest.approx(edge / (2 * r.mean()), rel=0.15)
        err[edge] = e["relative_difference"]
    assert -0.04 < err[6.0] < -0.02 and -0.025 < err[3.0] < -0.005
    assert abs(err[3.0]) < 0.7 * abs(err[6.0])


@pytest.fixture(scope="module")
def yade_run(tmp_path_factory):
    if not Path("/usr/bin/yade").exists():
        pytest.skip("YADE is not installed")
    out = tmp_path_factory.mktemp("tri3d") / "run"
    env_py = str(ROOT / "plugin")
    p = subprocess.run([PY, "/usr/bin/yade", "-n", "-j1", "-x", str(ROOT / "tests" / "yade_scenes" / "triaxial_box3d.py"),
                        str(out), "--n", "300", "--strain", "0.03", "--outputs", "7", "--count", "600",
                        "--persistent", "600", "--persistent-edge-diameters", "3"], capture_output=True, text=True, timeout=600,
                       env={"PYTHONPATH": env_py, "PATH": "/usr/bin:/bin", "HOME": str(out.parent)})
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    assert "TRIAXIAL_BOX3D_DONE" in p.stdout
    return out


def test_yade_cuboid_every_axis_is_checked_against_its_walls(yade_run):
    v = v3.validate_3d(yade_run, after=0.005)
    checks = {c["axis"]: c for c in v["checks"]}
    assert set(checks) == {"x", "y", "z"}, v["skipped"]
    assert checks["x"]["region"] == "all" and checks["y"]["region"] == "middle" and checks["z"]["region"] == "middle"
    assert v["ci"] == "block"  # the run recorded the particle-block intervals
    for c in checks.values():
        assert "boundary.csv" in c["boundary_source"]
        assert c["walls"]["steps"] >= 5 and np.isfinite(c["walls"]["median_ratio"])
        assert c["exact_tiling"]["steps"] == c["walls"]["steps"]
        # against the tiling: the interval of the difference (the tiling's own error and its covariance counted)
        assert c["tiling"]["interval"] == "difference" and c["tiling"]["steps"] == c["walls"]["steps"]
        assert np.isfinite(c["tiling_errors"]["median_widening"]) and c["tiling_errors"]["median_rel_sem_tiling"] > 0
        # the particles touching the walls move with them (rigid walls, contact overlaps of ~0.1 % of a radius)
        assert 0.9 < c["exact_tiling"]["layer_motion"] < 1.1
        assert (c["reference"], c["reference_why"]) == v3.choose_reference("auto", c["exact_tiling"])
        assert c["median_ratio"] == c[c["reference"]]["median_ratio"]
        # the walls and the simplices tell the same story to within the size effect of a 7-particle-wide box
        assert 0.7 < c["walls"]["median_ratio"] < 1.4
    # the walls: top and bottom approach at the controller's strain rate, the stress-controlled sides dilate
    bnd = BoundaryTable.read(yade_run / "boundary.csv").columns
    rates = v3.wall_rates({"time": 0.5 * (bnd["time"][1:] + bnd["time"][:-1]), "dt": np.diff(bnd["time"])},
                          BoundaryTable.read(yade_run / "boundary.csv"))
    assert np.median(rates[1]["rate"]) == pytest.approx(-0.5, rel=0.1)
    assert np.median(rates[0]["rate"]) > 0 and np.median(rates[2]["rate"]) > 0
    e = v["eq14"]
    assert e["tetrahedra_in_box"] > 100
    # the persistent tetrahedra have their own edge (persistent_edge_diameters=3 against the statistics' 5)
    from reftri.io.vtu import read_pvd

    def median_edge(pvd):
        m = v3._read_vtu(read_pvd(pvd)[0][1])
        return np.median(np.linalg.norm(m["points"][m["tetra"][:, 1]] - m["points"][m["tetra"][:, 0]], axis=1))

    ratio = median_edge(yade_run / "persistent" / "reftri.pvd") / median_edge(yade_run / "reftri.pvd")
    assert ratio == pytest.approx(3.0 / 5.0, rel=0.1)
    # the eq. 14 series may be another run's (--eq14-series): here the same one, named
    w = v3.validate_3d(yade_run, after=0.005, exact_every=1000, eq14_series=yade_run / "persistent")
    assert w["eq14"]["volume_weighted_int_tr_L"] == e["volume_weighted_int_tr_L"]
    with pytest.raises(FileNotFoundError, match="eq14-series"):
        v3.validate_3d(yade_run, after=0.005, exact_every=1000, eq14_series=yade_run / "nowhere")
    assert e["reference_ln_volume_ratio"] < 0.01 and np.isfinite(e["volume_weighted_int_tr_L"])


def test_validate_cli_on_a_3d_run_prints_and_exits_by_the_verdict(yade_run, tmp_path):
    js = tmp_path / "v.json"
    p = subprocess.run([PY, "-m", "reftri", "validate", str(yade_run), "--after", "0.005", "--json", str(js)],
                       capture_output=True, text=True, timeout=300, env={"PYTHONPATH": str(ROOT / "plugin"),
                                                                          "PATH": "/usr/bin:/bin"})
    v = json.loads(js.read_text())
    assert p.returncode == (0 if v["passed"] else 1), p.stderr
    for axis in ("x", "y", "z"):
        assert f"d ln s_{axis}/dt" in p.stdout
    assert "exact tiling" in p.stdout and "eq. 14" in p.stdout
    assert "reference: the " in p.stdout and "across the gap" in p.stdout


@pytest.mark.liggghts
def test_liggghts_plane_strain_prism_checks_x_and_y_and_skips_the_fixed_z(tmp_path):
    if not (shutil.which("liggghts") or Path("/usr/bin/liggghts").exists()):
        pytest.skip("LIGGGHTS is not installed")
    out = tmp_path / "lig"
    dumps = out / "dumps"
    dumps.mkdir(parents=True)
    args = [PY, "-m", "reftri", "liggghts", str(ROOT / "liggghts_inputs" / "triaxial3d.in"), "--out", str(out),
            "--var", "dumpdir", str(dumps), "--rate", "increment", "--middle", "0.5", "1.0", "--count", "600",
            "--seed", "1", "--overwrite"]
    for k, val in (("nx", 5), ("ny", 10), ("nz", 5), ("strain", 0.03), ("nout", 6)):
        args += ["--var", k, str(val)]
    p = subprocess.run(args, capture_output=True, text=True, timeout=600,
                       env={"PYTHONPATH": str(ROOT / "plugin"), "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)})
    if p.returncode != 0 and "unrecognized arguments: --overwrite" in p.stderr:
        p = subprocess.run(args[:-1], capture_output=True, text=True, timeout=600,
                           env={"PYTHONPATH": str(ROOT / "plugin"), "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)})
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    v = v3.validate_3d(out, after=0.0)
    assert {c["axis"] for c in v["checks"]} == {"x", "y"}
    assert "walls fixed" in v["skipped"]["z"]
    y = next(c for c in v["checks"] if c["axis"] == "y")
    assert "boundary.txt" in y["boundary_source"]  # the raw record of the walls, not the rows
    assert 0.8 < y["walls"]["median_ratio"] < 1.2


@pytest.mark.parametrize("weights", ["tracker", "delaunay"])
def test_area_mean_in_3d_weighs_cells_by_their_volume_of_material(weights):
    """The area mean in 3D, with the Tracker's cell weights (tiling.MaterialCells) and with a Delaunay tiling's:
    with four times as many tetrahedra in the bottom half, the plain mean leans to the bottom half's rate; the
    area mean is the volume average."""
    from reftri.core.kinematics import velocity_gradient
    from reftri.core.sampling import sample_simplices
    from reftri.core.stats import CellGrid, area_summary
    from reftri.core.tiling import MaterialCells, material_tiling

    rng = np.random.default_rng(5)
    x = packing(rng, 12)
    h = 0.5 * (x[:, 1].min() + x[:, 1].max())
    v = np.zeros_like(x)
    v[:, 1] = np.where(x[:, 1] < h, -(x[:, 1] - h), -2.0 * (x[:, 1] - h))  # D22 = -1 below, -2 above
    radii = np.full(len(x), 0.45)
    lo_box, hi_box = Box((-1, -1, -1), (20, h, 20)), Box((-1, h, -1), (20, 20, 20))
    s = np.concatenate([sample_simplices(x, radii, 2.5, 2000, seed=1, region=lo_box),
                        sample_simplices(x, radii, 2.5, 500, seed=2, region=hi_box)])
    d22 = velocity_gradient(x, v, s)[:, 1, 1]
    cell = (x[:, 1].max() - x[:, 1].min()) / 4
    tc, tv = material_tiling(x, radii)
    if weights == "delaunay":
        grid = CellGrid.over(x, cell, tc, tv)
        assert grid.weight.sum() == pytest.approx(tv.sum())
    else:
        grid = MaterialCells(1).grid("all", x, cell, float(radii.max()))  # ends half a fine cell beyond the centres
        assert tv.sum() < grid.weight.sum() < 1.2 * tv.sum()
    a = area_summary(d22, grid.index(x[s].mean(axis=1)), grid.weight)
    assert d22.mean() == pytest.approx(-1.2, abs=0.02)
    assert a.mean == pytest.approx(-1.5, abs=0.02)
