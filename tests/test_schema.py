"""reftri.io.schema: the run folder's names, built and parsed in one place (issue #11, point 4)."""
import json

import numpy as np
import pytest

from reftri.core.regions import Box, ParticlePolygon, Polygon
from reftri.io import schema as S


@pytest.mark.parametrize("region", ["all", "middle", "left_band", "R", "n", "a_D22_mean"])
def test_stat_columns_round_trip(region):
    quantities = ["L11", "D22", "W12", "D33", "tr_L", "gdot_max", "int_tr_L", "gamma_max"]
    for q in quantities:
        for est, stats in (("plain", S.PLAIN_STATS), ("area", S.AREA_STATS)):
            for st in stats:
                name = S.stat_column(region, q, st, est)
                p = S.parse_stat_column(name)
                assert p == S.StatColumn(region, q, est, st), name
                assert p.name == name


def test_columns_that_are_not_statistics():
    for name in ("step", "time", "dt", "n_simplices", "edge_length", "D22_bc", "v_bc", "H", "axial_strain",
                 "middle_n", "all_theta_w_mean_lo", "all_D22_median", "all_X11_mean", "_D22_mean"):
        assert S.parse_stat_column(name) is None, name
    assert S.parse_stat_column("all_D22_area_std") is None  # the area mean has no standard deviation
    with pytest.raises(ValueError):
        S.stat_column("all", "D22", "std", "area")
    with pytest.raises(ValueError):
        S.stat_column("all", "D22", "mean", "median")
    with pytest.raises(ValueError):
        S.direction_column("all", "mean")


def test_regions_and_quantities_of_a_table():
    cols = ["step", "time", S.count_column("all"), S.count_column("R"), S.count_column("middle")]
    for r in ("middle", "R", "all"):
        cols += [S.stat_column(r, q, "mean") for q in ("D22", "gdot_max")]
        cols += [S.stat_column(r, "D22", "ci_lo", "area"), S.direction_column(r, "share_lo")]
    cols += ["D22_bc", "stress_ratio"]
    # 'all' first, then by name; a region called R counts (the old suffix rule skipped "R_n")
    assert S.stats_regions(cols) == ["all", "R", "middle"]
    assert S.stats_quantities(cols, "middle") == ["D22", "gdot_max"]
    assert S.stats_regions(["step", "time", "D22_bc"]) == []


def test_boundary_aliases_carry_their_sign():
    eps_v = np.array([0.0, 0.01, -0.02])
    cols = {"vol_strain": -eps_v, "sigma_ratio": np.array([1.0, 2.0, 3.0]), "eps_a": np.array([0.0, 0.1, 0.2])}
    v, used = S.boundary_column(cols, "volumetric_strain")
    assert used == "vol_strain"
    np.testing.assert_array_equal(v, eps_v)  # vol_strain is dilation positive: the common name flips it
    v, used = S.boundary_column(cols, "stress_ratio")
    assert used == "sigma_ratio" and v[2] == 3.0
    v, used = S.boundary_column(cols, "axial_strain")
    assert used == "eps_a"
    # the common name first; an all-NaN column counts as absent
    cols2 = dict(cols, volumetric_strain=np.full(3, np.nan), eps_v=np.array([1.0, 2.0, 3.0]))
    v, used = S.boundary_column(cols2, "volumetric_strain")
    assert used == "eps_v" and v[0] == 1.0
    cols3 = dict(cols, volumetric_strain=np.array([5.0, 6.0, 7.0]))
    assert S.boundary_column(cols3, "volumetric_strain")[1] == "volumetric_strain"
    # a name without aliases is looked up as it is
    assert S.boundary_column({"D22_bc": np.ones(2)}, "D22_bc")[1] == "D22_bc"
    assert S.boundary_column({}, "D22_bc") == (None, None)
    row = S.with_common_boundary_names({"vol_strain": 0.02, "ratio": 1.5})
    assert row["volumetric_strain"] == -0.02 and row["stress_ratio"] == 1.5


def test_regions_as_json_and_from_old_repr_strings():
    regions = {"middle": Box((0.15, 0.5), (0.85, 1.5)), "box3": Box((0, 0, 0), (1, 2, 3)),
               "poly": Polygon(np.array([[0.0, 0.0], [1.0, 0.0], [0.5, 2.0]])), "mask": ParticlePolygon((3, 9, 27))}
    for name, reg in regions.items():
        data = json.loads(json.dumps(S.region_to_json(reg)))
        back = S.region_from_json(data)
        assert type(back) is type(reg), name
        if isinstance(reg, Box):
            assert tuple(back.lo) == tuple(map(float, reg.lo)) and tuple(back.hi) == tuple(map(float, reg.hi))
        elif isinstance(reg, Polygon):
            np.testing.assert_array_equal(back.vertices, reg.vertices)
        else:
            assert tuple(back.ids) == reg.ids
    new = {"config": {"regions": {k: S.region_to_json(v) for k, v in regions.items()}}}
    old = {"config": {"regions": {k: repr(v) for k, v in regions.items()}}}  # what runs before the schema wrote
    for summary in (new, old):
        got = S.summary_regions(json.loads(json.dumps(summary)))
        assert set(got) == set(regions)
        np.testing.assert_allclose(got["middle"].lo, (0.15, 0.5))
        np.testing.assert_allclose(got["poly"].vertices, regions["poly"].vertices)
        assert tuple(got["mask"].ids) == (3, 9, 27)
    problems = []
    bad = {"config": {"regions": {"odd": "Circle(r=1)", "ok": repr(regions["middle"]), "broken": {"type": "Box"}}}}
    got = S.summary_regions(bad, problems)
    assert list(got) == ["ok"] and len(problems) == 2 and "'odd'" in problems[0] and "'broken'" in problems[1]
    assert S.summary_regions({}) == {} and S.summary_regions({"config": {"regions": None}}) == {}
    assert S.region_to_json(None) is None and S.region_from_json(None) is None


def test_file_names_and_summary_keys(tmp_path):
    for step in (0, 1200, 123456789):
        assert S.vtu_step(S.vtu_name("reftri", step)) == step
    assert S.vtu_step(tmp_path / "my_run_000000042.vtu") == 42
    assert S.vtu_step("reftri.pvd") is None and S.vtu_step("reftri.vtu") is None
    assert S.summary_edge_length({"edge_length": 0.002}) == 0.002
    for bad in ({}, {"edge_length": None}, {"edge_length": "x"}, {"edge_length": float("nan")}, None):
        assert S.summary_edge_length(bad) is None
    assert S.summary_series_name({"config": {"name": "persistent"}}) == "persistent"
    assert S.summary_series_name({}) == S.DEFAULT_SERIES_NAME == "reftri"


def test_run_folder_finds_the_tracker_files(tmp_path):
    assert S.run_folder(tmp_path / "absent") is None
    empty = tmp_path / "empty"
    empty.mkdir()
    assert S.run_folder(empty) is None
    direct = tmp_path / "direct"
    direct.mkdir()
    (direct / S.STATS_NAME).write_text("step\n")
    assert S.run_folder(direct) == direct
    yade = tmp_path / "yade_run"  # a simulator's folder, the tracker's files in reftri/
    (yade / S.TRACKER_SUBFOLDER).mkdir(parents=True)
    (yade / "other").mkdir()
    (yade / "other" / "x_000000001.vtu").write_text("")
    (yade / S.TRACKER_SUBFOLDER / S.PVD_NAME).write_text("")
    (yade / "boundary.csv").write_text("time,H\n")
    assert S.run_folder(yade) == yade / S.TRACKER_SUBFOLDER
    one = tmp_path / "one"
    (one / "series").mkdir(parents=True)
    (one / "series" / ".reftri_000000001.vtu.tmp1").write_text("")  # a temporary file is no series
    assert S.run_folder(one) is None
    (one / "series" / "reftri_000000001.vtu").write_text("")
    (one / "inspect").mkdir()
    (one / "inspect" / "a.pvd").write_text("")
    assert S.run_folder(one, skip=("inspect",)) == one / "series"
    assert S.run_folder(one) is None  # two candidates, neither named reftri: ambiguous


def test_boundary_columns_are_what_is_not_the_trackers_own():
    cols = ["step", "time", "dt", "n_simplices", "edge_length", "all_n", "middle_n", "all_D22_mean",
            "middle_D22_area_block_ci_hi", "all_theta_w_share_hi", "middle_theta_w_mean_lo", "H", "v_bc", "sigma_n",
            "D22_bc"]
    assert S.boundary_columns(cols) == ["H", "v_bc", "sigma_n", "D22_bc"]
    assert S.is_statistics_column("middle_n", ["middle"]) and not S.is_statistics_column("sigma_n", ["middle"])


def test_dem_npz_from_a_run_folder_reads_boundary_columns_by_name(tmp_path):
    """cases.dem_npz_from_run: boundary.csv columns by name (any order), D22_bc by eq. 17 at the midpoint H."""
    from reftri.analysis.cases import dem_frames, dem_npz_from_run

    rng = np.random.default_rng(0)
    (tmp_path / "positions").mkdir()
    ids = np.arange(200)
    x0 = rng.uniform(0, 10, (200, 2))
    for k, t in ((0, 0.0), (1, 0.5)):
        np.savez(tmp_path / "positions" / f"step_{k:04d}.npz", ids=ids, x=x0 * (1 - 0.01 * k), radii=np.full(200, 0.3),
                 v=-0.02 * x0, time=t)
    (tmp_path / "boundary.csv").write_text("time,v_bc,stress_ratio,H\n0,0.05,1.0,10.0\n0.5,0.05,1.1,9.9\n")
    out = dem_npz_from_run(str(tmp_path), 0, 1, str(tmp_path / "dem.npz"))
    d = np.load(out)
    assert float(d["D22_bc"]) == pytest.approx(-2 * 0.05 / 9.95, rel=1e-12)
    assert float(d["dt"]) == 0.5
    assert dem_frames(out).meta["D22_bc"] == pytest.approx(-2 * 0.05 / 9.95)
