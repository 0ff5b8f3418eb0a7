"""Tracker tests: persistent simplices, integrals (method.md sec. 4), statistics rows and outputs."""
import json

import numpy as np
import pytest

import reftri
from reftri.io.schema import stats_row
from reftri.io.sinks import run_folder_tracker
from reftri.io.vtu import read_csv, read_pvd
from conftest import packing


def deforming_frames(L0, steps, dt=1.0, n=3000, d=2, seed=0, drop=None):
    """Exact homogeneous motion x(t) = expm(L0 t) x0 (L0 diagonalizable); velocities L0 x."""
    from scipy.linalg import expm

    x0, r = packing(n, d, seed=seed)
    ids = np.arange(n) * 3 + 7
    for k in range(steps):
        t = k * dt
        x = x0 @ expm(L0 * t).T
        keep = np.ones(n, bool)
        if drop is not None and k >= drop[0]:
            keep[drop[1]] = False
        yield reftri.Frame(ids[keep], x[keep], (x @ L0.T)[keep], r[keep], time=t, step=k * 10)


@pytest.mark.parametrize("rate", ["velocity", "increment"])
def test_persistent_integrals_match_exact_volume_change(rate, tmp_path):
    L0 = np.array([[0.004, 0.003], [0.001, -0.01]])
    tr = run_folder_tracker(edge_length=4.0, count=500, rate=rate, mode="persistent", seed=1, out=tmp_path)
    for f in deforming_frames(L0, 21, dt=1.0):
        res = tr.step(f)
    tr.close()
    T = 20.0
    exact = np.trace(L0) * T  # ln(V/V0) = tr(L0) t for x = expm(L0 t) x0 (eq. 14)
    got = res.integrals["int_tr_L"]
    # both are second-order accurate in the step: eq. 16 midpoint increments, or the trapezoid of rates
    assert np.abs(got - exact).max() < 1e-4 * abs(exact)
    np.testing.assert_allclose(res.integrals["int_D"][:, 1, 1], L0[1, 1] * T, rtol=1e-3)
    # gamma_max accumulates gdot_max
    g, _ = reftri.shear_flow(L0[None])
    np.testing.assert_allclose(res.integrals["gamma_max"], g[0] * T, rtol=1e-3)
    rows = read_csv(tmp_path / "stats.csv")
    assert len(rows["step"]) == (21 if rate == "velocity" else 20)
    assert "all_int_tr_L_mean" in rows


def test_persistent_replaces_lost_simplices_keeping_others(tmp_path):
    L0 = np.array([[0.0, 0.01], [0.0, 0.0]])
    tr = reftri.Tracker(edge_length=4.0, count=400, mode="persistent", seed=2)
    frames = list(deforming_frames(L0, 6))
    for f in frames[:3]:
        r = tr.step(f)
    before = dict(zip(r.simplex_index.tolist(), r.integrals["gamma_max"].tolist()))
    lost_id = int(r.simplex_ids[0, 0])
    f3 = frames[3]
    keep = f3.ids != lost_id
    r = tr.step(f3.subset(keep))
    assert stats_row(r)["n_replaced"] >= 1 and len(r.simplex_ids) == 400
    assert lost_id not in r.simplex_ids
    after = dict(zip(r.simplex_index.tolist(), r.integrals["gamma_max"].tolist()))
    survivors = set(before) & set(after)
    assert len(survivors) >= 390
    for k in survivors:
        assert after[k] > before[k]  # kept accumulating
    new = set(after) - set(before)
    assert all(after[k] == 0.0 for k in new)


def test_resample_velocity_statistics_and_regions(tmp_path):
    L0 = np.array([[0.01, 0.0], [0.0, -0.02]])
    box = reftri.Box([10, 10], [40, 40])
    tr = run_folder_tracker(edge_length=4.0, count=1000, out=tmp_path, regions={"middle": box}, seed=3)
    frames = list(deforming_frames(L0, 3))
    for f in frames:
        r = tr.step(f, scalars={"D22_bc": -0.02, "H": 55.0})
    summ = tr.close({"note": "test"})
    assert abs(stats_row(r)["all_D22_mean"] + 0.02) < 1e-12 and stats_row(r)["all_D22_std"] < 1e-12
    assert stats_row(r)["middle_n"] < stats_row(r)["all_n"] and stats_row(r)["middle_n"] > 50
    assert stats_row(r)["D22_bc"] == -0.02
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["n_steps"] == 3 and s["note"] == "test"
    entries = read_pvd(tmp_path / "reftri.pvd")
    assert len(entries) == 3 and all(p.exists() for _, p in entries)


def test_velocity_rate_needs_velocities():
    x, r = packing(100, 2)
    tr = reftri.Tracker(edge_length=3.0, count=10)
    with pytest.raises(ValueError, match="no velocities"):
        tr.step(reftri.Frame(np.arange(100), x, None, r))


def test_increment_rate_rejects_time_going_back():
    x, r = packing(100, 2)
    tr = reftri.Tracker(edge_length=3.0, count=10, rate="increment")
    tr.step(reftri.Frame(np.arange(100), x, None, r, time=1.0))
    with pytest.raises(ValueError, match="advance in time"):
        tr.step(reftri.Frame(np.arange(100), x, None, r, time=1.0))


def test_frame_checks_name_particles():
    x, r = packing(10, 2)
    with pytest.raises(reftri.FrameError, match="duplicate particle ids.*: 3"):
        reftri.Frame([0, 1, 2, 3, 3, 5, 6, 7, 8, 9], x, None, r)
    x[4, 0] = np.nan
    with pytest.raises(reftri.FrameError, match=r"non-finite position in dump.txt for particle id 4 \(index 4\)"):
        reftri.Frame(np.arange(10), x, None, r, source="dump.txt")


def test_adaptive_tracker_uses_fewer_simplices_on_uniform_field():
    L0 = np.array([[0.01, 0.0], [0.0, -0.02]])
    tr = reftri.Tracker(edge_length=4.0, count=3000, adaptive_tolerance=1e-6, adaptive_batch=200, seed=4)
    r = tr.step(next(deforming_frames(L0, 1)))
    assert stats_row(r)["n_simplices"] == 200  # exact field: CI collapses after one batch


def test_area_mean_reads_the_boundary_rate_when_the_ends_are_rigid(tmp_path):
    """Compression concentrated in the middle height, rigid end zones (the dead zones under rough platens).

    v2(y) = -c * G(y), G a smooth step from 0 to 1 between y = 18 and 36 in a 55-high column, so D22 = -c G'(y)
    and the area average over the column is -c / H exactly, which is what -2 v_bc / H measures. Simplices
    cannot sit within about half an edge of the ends: the plain mean over-reads by about H / (H - strip);
    the post-stratified area mean does not.
    """
    from scipy.special import erf

    x, r = packing(3025, 2, seed=5)
    H = x[:, 1].max() - x[:, 1].min()
    y = x[:, 1] - x[:, 1].min()
    c = 2.0
    G = 0.5 * (1 + erf((y - 27.0) / 4.0))
    v = np.stack([np.zeros_like(y), -c * G], axis=1)
    exact = -c * (G.max() - G.min()) / H
    tr = run_folder_tracker(edge_length=5.0, count=3000, seed=0, out=tmp_path, rate="velocity")
    for k in range(3):
        row = stats_row(tr.step(reftri.Frame(np.arange(len(x)), x, v, r, time=float(k), step=k),
                                scalars={"axial_strain": 0.02 * (k + 1), "D22_bc": exact}))
    tr.close()
    plain, area = row["all_D22_mean"] / exact, row["all_D22_area_mean"] / exact
    # over seeds 0-11: plain 1.044 +- 0.020, area 0.995 +- 0.008 (this seed: 1.058, 1.010); the sampler before
    # issue 13, seeds 0-5: plain 1.051 +- 0.013, area 0.990 +- 0.008 (30 seeds of both samplers: plain 1.044)
    assert plain > 1.025  # the strips near the ends are missed
    assert abs(area - 1) < 0.035 and abs(area - 1) < abs(plain - 1)
    assert row["all_D22_area_ci_lo"] < exact < row["all_D22_area_ci_hi"]

    from reftri.analysis.validation import boundary_validation, format_table

    val = boundary_validation(tmp_path / "stats.csv", region="all")
    assert val["estimator"] == "area" and val["steps"] == 3 and val["each_step_ok"] and val["median_ok"]
    assert val["plain"]["median_ratio"] > 1.025
    assert "post-stratified" in format_table(val)
    assert boundary_validation(tmp_path / "stats.csv", region="all", estimator="plain")["median_ratio"] > 1.025


def test_vtu_every_still_ends_the_series_with_the_last_step(tmp_path):
    L0 = np.array([[0.0, 0.01], [0.0, 0.0]])
    tr = run_folder_tracker(edge_length=4.0, count=200, mode="persistent", seed=2, out=tmp_path, vtu_every=3)
    frames = list(deforming_frames(L0, 5, n=800))
    for f in frames:
        tr.step(f)
    tr.close()
    entries = read_pvd(tmp_path / "reftri.pvd")
    assert [t for t, _ in entries] == [0.0, 3.0, 4.0]
    assert len(read_csv(tmp_path / "stats.csv")["step"]) == 5


def test_vtu_count_writes_a_random_subset_and_keeps_all_for_statistics(tmp_path):
    import meshio

    L0 = np.array([[0.0, 0.01], [0.0, 0.0]])
    tr = run_folder_tracker(edge_length=4.0, count=600, seed=2, out=tmp_path, vtu_count=150)
    for f in deforming_frames(L0, 2, n=2000):
        res = tr.step(f)
    tr.close()
    m = meshio.read(read_pvd(tmp_path / "reftri.pvd")[-1][1])
    assert m.cells_dict["triangle"].shape[0] == 150 and m.cell_data["D"][0].shape[0] == 150
    assert read_csv(tmp_path / "stats.csv")["all_n"][-1] == 600
    # a random subset: spread over the whole specimen, not one corner
    c = res.centroids[:150]
    assert np.ptp(c[:, 0]) > 0.8 * np.ptp(res.centroids[:, 0]) and np.ptp(c[:, 1]) > 0.8 * np.ptp(res.centroids[:, 1])
    with pytest.raises(ValueError, match="vtu_count"):
        reftri.TrackerConfig(vtu_count=0)


def test_area_means_survive_a_flat_3d_frame(tmp_path):
    """Centres of a 3D frame all in one plane cannot be tetrahedralized: cells then weigh by particle count."""
    from reftri.core.sampling import material_tiling

    x, r = packing(400, 2, seed=1)
    x3 = np.c_[x, np.zeros(len(x))]
    assert material_tiling(x3, r) is None
    assert material_tiling(x3[:3], r[:3]) is None
    tr = run_folder_tracker(edge_length=4.0, count=50, seed=1, out=tmp_path)
    v = np.zeros_like(x3)
    with pytest.warns(RuntimeWarning):  # flat: no tetrahedron passes the quality test
        row = stats_row(tr.step(reftri.Frame(np.arange(len(x)), x3, v, r, time=0.0, step=0)))
    tr.close()
    assert "all_D22_area_mean" in row


def test_direction_share_tells_one_band_from_an_x():
    """validate's band indicator (fig. 10): about 0.5 for two conjugate bands, near 0.8 for one band family."""
    from reftri.analysis.validation import direction_share

    rng = np.random.default_rng(5)
    ea = np.linspace(0.0, 0.15, 76)
    x_lo = np.clip(0.5 + rng.normal(0, 0.05, ea.size), 0, 1)
    one = np.where(ea > 0.06, 0.8, 0.5) + rng.normal(0, 0.04, ea.size)
    x = direction_share({"axial_strain": ea, "middle_theta_w_share_lo": x_lo, "middle_theta_w_share_hi": 1 - x_lo})
    b = direction_share({"axial_strain": ea, "middle_theta_w_share_lo": 1 - one, "middle_theta_w_share_hi": one})
    assert x["steps"] == b["steps"] == int(((ea >= 0.10) & (ea <= 0.15)).sum())
    assert abs(x["mean_share"] - 0.5) < 0.05 and not x["one_band"]
    assert abs(b["mean_share"] - 0.8) < 0.03 and b["one_band"] and b["half"] == "90-180 deg"
    assert b["frac_steps_leading"] == 1.0
    assert direction_share({"axial_strain": ea}) is None  # a run without the columns
    assert direction_share({"axial_strain": ea * 0.5, "middle_theta_w_share_lo": x_lo,
                            "middle_theta_w_share_hi": 1 - x_lo}) is None  # never reached 10 %


def test_area_weights_are_recomputed_every_tiling_every_steps():
    """The area means' cell weights (tiling.MaterialCells) are computed every tiling_every steps, or at once when
    the particles change; in between each cell keeps its share of material, which on an affine flow gives the
    means of weights computed at every step."""
    x, r = packing(1500, 2)
    ids = np.arange(len(x)) + 1
    L = np.array([[0.0, 0.02], [0.0, -0.01]])

    def frames(lose_at=None):
        for k in range(12):
            xk = x + (x @ L.T) * k * 0.1
            keep = slice(None) if lose_at is None or k < lose_at else slice(1, None)  # particle 1 leaves
            yield reftri.Frame(ids[keep], xk[keep], None, r[keep], time=float(k), step=k)

    rows = {}
    for every in (1, 10):
        tr = reftri.Tracker(edge_length=5.0, count=600, rate="increment", seed=3, tiling_every=every)
        computed = []
        rows[every] = []
        for f in frames():
            res = tr.step(f)
            if res is not None:
                computed.append(tr._tiling.computed["all"])
                rows[every].append(stats_row(res)["all_D22_area_mean"])
        if every == 10:
            assert computed == [0] * 10 + [10]  # computed at step 10 only
        else:
            assert computed == list(range(11))
    np.testing.assert_allclose(rows[10], rows[1], rtol=1e-3)
    tr = reftri.Tracker(edge_length=5.0, count=600, rate="increment", seed=3, tiling_every=10)
    computed = []
    for f in frames(lose_at=5):
        if tr.step(f) is not None:
            computed.append(tr._tiling.computed["all"])
    assert computed[:4] == [0, 0, 0, 0] and computed[4] == 4 and computed[5] == 4  # particle 1 gone at step 4


@pytest.mark.parametrize("d", [2, 3])
def test_delaunay_sampling_is_the_tiling_of_the_vertex_particles(d):
    """sampling='delaunay' (fig. 13's baseline through the Tracker): the Delaunay simplices of the particles that
    may be vertices, with the kernel's fields and the same statistics as the kernel gives directly."""
    from reftri.core.kinematics import simplex_fields
    from reftri.core.sampling import delaunay_simplices
    from reftri.core.stats import summarize

    rng = np.random.default_rng(3)
    x, r = packing(400 if d == 2 else 343, d, seed=5)
    v = np.sin(x) @ rng.normal(size=(d, d))  # a non-linear field: simplices differ
    exclude = np.zeros(len(x), bool)
    exclude[::17] = True  # not vertices (as rattlers are)
    box = reftri.Box([2.0] * d, [5.0] * d)
    frame = reftri.Frame(np.arange(len(x)), x, v, r, extra={"exclude": exclude})
    tr = reftri.Tracker(sampling="delaunay", regions={"mid": box}, quantities=("D11", "tr_L"), area_cell=0.0,
                        exclude_rattlers=False)
    res = tr.step(frame)
    keep = np.flatnonzero(~exclude)
    want = keep[delaunay_simplices(x[keep])]
    assert sorted(map(tuple, np.sort(res.simplices, axis=1))) == sorted(map(tuple, np.sort(want, axis=1)))
    assert not np.isin(res.simplices, np.flatnonzero(exclude)).any()
    f = simplex_fields(x, v, want)
    inside = box.contains(x[want].mean(axis=1))
    direct = summarize(np.where(f.valid, f.D[:, 0, 0], np.nan)[inside])
    got = res.statistics["mid"].plain["D11"]
    assert got.n == direct.n and got.mean == pytest.approx(direct.mean, rel=1e-12)
    assert got.std == pytest.approx(direct.std, rel=1e-12)


def test_delaunay_sampling_is_exact_for_a_linear_field_and_refuses_persistence():
    x, r = packing(300, 2, seed=2)
    L0 = np.array([[0.01, 0.03], [-0.02, -0.015]])
    res = reftri.Tracker(sampling="delaunay", exclude_rattlers=False).step(reftri.Frame(np.arange(300), x, x @ L0.T, r))
    ok = res.fields.valid
    assert ok.sum() > 400
    np.testing.assert_allclose(res.fields.L[ok], np.broadcast_to(L0, (ok.sum(), 2, 2)), atol=1e-12)
    with pytest.raises(ValueError, match="resample"):
        reftri.TrackerConfig(sampling="delaunay", mode="persistent")
    with pytest.raises(ValueError, match="adaptive"):
        reftri.TrackerConfig(sampling="delaunay", adaptive_tolerance=1e-3)
    with pytest.raises(ValueError, match="sampling"):
        reftri.TrackerConfig(sampling="voronoi")


def test_frame_index_of_by_table_and_by_search_agree():
    """Frame.index_of: dense ids by a lookup table, sparse ones by the sorted search; the same rows, -1 where absent."""
    import numpy as np

    from reftri.core.frame import Frame

    rng = np.random.default_rng(4)

    def search(fids, q):
        order = np.argsort(fids, kind="stable")
        s = fids[order]
        pc = np.minimum(np.searchsorted(s, q), len(s) - 1)
        return np.where(s[pc] == q, order[pc], -1)

    for ids in (rng.permutation(1200) + 7, np.array([3, 10 ** 12, 0]), rng.permutation(np.arange(0, 90000, 7))):
        n = ids.size
        f = Frame(ids, rng.normal(size=(n, 2)), rng.normal(size=(n, 2)), np.ones(n), time=0.0, step=0)
        q = np.concatenate([rng.choice(ids, size=(500, 3)), rng.integers(-3, int(ids.max()) + 5, size=(500, 3))])
        got = f.index_of(q)
        assert got.dtype == np.int64 and got.shape == q.shape and np.array_equal(got, search(ids, q))


def test_block_cell_sets_the_particle_blocks_apart_from_the_area_cells():
    """block_cell (edge lengths) is the side of the particle blocks of the *_block_* errors; by default it is the
    area cell. The plain mean's block error depends on the blocks only: finer area cells with block_cell=1 give
    the default's, finer cells alone change it (smaller blocks)."""
    x, r = packing(1500, 2, seed=4)
    ids = np.arange(len(x)) + 1
    rng = np.random.default_rng(5)
    v = x @ np.array([[0.0, 0.02], [0.0, -0.01]]).T + 0.01 * rng.standard_normal(x.shape)  # non-affine part
    frame = reftri.Frame(ids, x, v, r, time=0.0, step=0)

    def row(**kw):
        return stats_row(reftri.Tracker(edge_length=5.0, count=600, seed=3, **kw).step(frame))

    base, fine, kept = row(), row(area_cell=1 / 3), row(area_cell=1 / 3, block_cell=1.0)
    assert kept["all_D22_block_sem"] == base["all_D22_block_sem"]
    assert fine["all_D22_block_sem"] != base["all_D22_block_sem"]
    assert kept["all_D22_area_mean"] == fine["all_D22_area_mean"]  # the area mean's cells are area_cell's
    assert kept["all_D22_area_block_sem"] != fine["all_D22_area_block_sem"]
    assert row(block_cell=1.0) == base  # the default is the area cell
    with pytest.raises(ValueError, match="block_cell"):
        reftri.Tracker(edge_length=5.0, block_cell=0.0)
