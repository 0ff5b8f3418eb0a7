"""`reftri inspect`: every figure from a small run folder made here, the numbers against stats.csv,
and partial, damaged, still-running and 3D folders."""
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import reftri
from reftri.analysis.inspect_run import RunData, inspect_run, make_demo_run, read_snapshot
from reftri.io.vtu import read_csv, read_pvd


def assert_png(path):
    """The PNG exists, is not tiny and not blank (pixel variance)."""
    import matplotlib.image as mpimg

    path = Path(path)
    assert path.exists(), path
    assert path.stat().st_size > 2000, path
    img = mpimg.imread(str(path))
    assert img.ndim == 3 and min(img.shape[:2]) > 100
    assert float(img[..., :3].std()) > 0.02, f"{path} looks blank"


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    return make_demo_run(tmp_path_factory.mktemp("inspect") / "run", n_particles=1500, n_steps=8, count=800,
                         seed=1)


@pytest.fixture(scope="module")
def inspected(demo):
    res = inspect_run(demo, n_states=4, count=600, n_boot=5, progress=False, dpi=70)
    return demo, res


def test_import_does_not_load_plotting_libraries():
    code = ("import sys, reftri.analysis.inspect_run, reftri.analysis.band, reftri.cli; reftri.cli.build_parser(); "
            "bad = [m for m in ('matplotlib', 'pyvista', 'vtk', 'vtkmodules', 'paraview') if m in sys.modules]; "
            "print(bad); sys.exit(1 if bad else 0)")
    cp = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert cp.returncode == 0, cp.stdout + cp.stderr


def test_every_figure_is_drawn_and_indexed(inspected):
    run, res = inspected
    assert res.problems == [], res.problems
    for name in ("fig6", "fig8b", "fig9", "fig9_pyvista", "fig10", "fig11", "fig13", "fig14", "band"):
        assert res.figures.get(name), f"{name} missing"
        for p in res.figures[name]:
            assert_png(p)
    assert len(res.figures["fig9_pyvista"]) == 4
    html = res.index.read_text()
    for p in res.all_files():
        assert f"src='{p.name}'" in html
    meta = json.loads((res.out / "inspect.json").read_text())
    assert meta["n_steps"] == 8 and len(meta["states"]) == 4
    band_csv = read_csv(res.out / "band.csv")
    assert len(band_csv["step"]) == 8


def test_fig6_and_fig8b_plot_the_statistics(inspected):
    run, res = inspected
    st = read_csv(run / "stats.csv")
    d6 = res.data["fig6"]
    np.testing.assert_array_equal(d6["stress_ratio"], st["stress_ratio"])
    np.testing.assert_array_equal(d6["volumetric_strain"], st["volumetric_strain"])
    np.testing.assert_allclose(d6["x"], -100 * st["axial_strain"])
    assert [k for k, _ in d6["state_rows"]] == [1, 2, 3, 4]
    d8 = res.data["fig8b"]
    assert d8["regions"] == ["all", "middle"]
    for r in ("all", "middle"):
        for q in ("mean", "std", "ci_lo", "ci_hi"):
            np.testing.assert_array_equal(d8[r][q], st[f"{r}_D22_{q}"])
    np.testing.assert_allclose(d8["boundary"], st["D22_bc"])
    np.testing.assert_allclose(d8["boundary"], -2 * st["v_bc"] / st["H"])


def test_fig9_and_fig10_plot_the_vtu_and_match_the_csv(inspected):
    run, res = inspected
    st = read_csv(run / "stats.csv")
    states = res.data["states"]
    entries = read_pvd(run / "reftri.pvd")
    for s, seg in zip(states, res.data["fig9"]["states"]):
        snap = read_snapshot(entries[s["index"]][1])
        np.testing.assert_array_equal(seg["gdot"], snap.gdot[snap.valid])
        assert seg["length"].max() <= 1.5 * 0.9 * st["edge_length"][0] + 1e-12
    d10 = res.data["fig10"]
    assert d10["region"] == "middle"
    for s, h in zip(states, d10["states"]):
        row = list(st["step"]).index(s["step"])
        np.testing.assert_allclose(h["means"]["mean_lo"], st["middle_theta_w_mean_lo"][row], rtol=1e-12)
        np.testing.assert_allclose(h["means"]["mean_hi"], st["middle_theta_w_mean_hi"][row], rtol=1e-12)
        np.testing.assert_allclose(h["means"]["share_lo"], st["middle_theta_w_share_lo"][row], rtol=1e-12)
        assert h["unweighted"].sum() == pytest.approx(1.0) and h["weighted"].sum() == pytest.approx(1.0)
        assert h["n"] == st["middle_n"][row] - st["n_invalid"][row] or h["n"] <= st["middle_n"][row]


def test_fig11_mask_follows_the_particles(inspected):
    run, res = inspected
    d = res.data["fig11"]
    ids = res.data["mask_ids"]
    assert len(ids) == 4 and len(d["time"]) == 8
    snap = read_snapshot(read_pvd(run / "reftri.pvd")[2][1])
    poly = reftri.ParticlePolygon(ids).resolve(snap.frame())
    inside = snap.valid & poly.contains(snap.centroids)
    s = reftri.summarize(snap.gdot[inside])
    k = list(d["steps"]).index(snap.step)
    assert d["mean"][k] == pytest.approx(s.mean) and d["std"][k] == pytest.approx(s.std)
    assert d["n"][k] == s.n > 20
    # the band takes over: gdot in the mask grows well above the specimen mean, std/mean settles
    assert d["mean"][-1] > 3 * d["all_mean"][-1]
    assert d["mean"][-1] > 5 * d["mean"][0]


def test_fig13_fig14_recompute_from_the_particles(inspected):
    run, res = inspected
    d13 = res.data["fig13"]
    assert d13["region"] == "middle" and len(d13["states"]) == 2
    for st_ in d13["states"]:
        own = st_["run"]
        # the run's own simplices, re-read from the VTU, give the statistics of stats.csv
        assert own["mean"] == pytest.approx(own["csv_mean"], rel=1e-9)
        assert own["std"] == pytest.approx(own["csv_std"], rel=1e-9)
        edges = [r["edge_d"] for r in st_["random"]]
        assert edges == [2.0, 4.0, 8.0, 16.0]
        # Delaunay (rattlers included) is much noisier than the random simplices (paper sec. 5)
        assert st_["delaunay"]["std"] > 1.5 * st_["random"][0]["std"]
        assert st_["delaunay"]["edge_d"] < 2.0
        # larger simplices, smaller standard deviation
        assert st_["random"][-1]["std"] < st_["random"][0]["std"]
    d14 = res.data["fig14"]
    assert len(d14["panels"]) == 2 and d14["scale_ratio"] > 1.0


def test_band_tracking_on_the_demo(inspected):
    run, res = inspected
    summ = json.loads((run / "summary.json").read_text())["demo"]
    last = res.bands[-1]
    assert last["detected"]
    assert abs(last["angle_deg"] - summ["band_angle"]) < max(2.0, 3 * last["angle_std"])
    assert abs(last["thickness_d"] / summ["band_thickness_d"] - 1.0) < 0.2
    late = [b for b in res.bands if b["detected"] and b["n_bands"] == 1]
    assert len(late) >= 3
    assert abs(np.median([b["angle_deg"] for b in late]) - summ["band_angle"]) < 2.0
    assert abs(np.median([b["thickness_d"] for b in late]) / summ["band_thickness_d"] - 1.0) < 0.2
    assert not res.bands[0]["detected"]  # the elastic start has no band
    d = res.data["band"]
    assert d["n_bands"].max() >= 2 and d["n_bands"][-1] == 1  # nucleation: parallel bands, then one
    np.testing.assert_allclose(d["angle_deg"], [b["angle_deg"] for b in res.bands])


def test_cli_inspect(demo, tmp_path, capsys):
    from reftri.cli import main

    out = tmp_path / "out"
    rc = main(["inspect", str(demo), "--out", str(out), "--only", "fig6,fig10", "--states", "0,7000",
               "--no-progress", "--dpi", "60"])
    text = capsys.readouterr().out
    assert rc == 0
    assert str(out / "index.html") in text and str(out / "fig10_directions.png") in text
    assert_png(out / "fig10_directions.png")
    meta = json.loads((out / "inspect.json").read_text())
    assert [s["step"] for s in meta["states"]] == [0, 7000]
    assert main(["inspect", str(tmp_path / "nothing_here"), "--no-progress"]) == 1
    assert main(["inspect", str(demo), "--region", "1,2,3", "--no-progress"]) == 2


def test_states_by_strain_and_given_mask(demo, tmp_path):
    ids = [int(i) for i in read_snapshot(read_pvd(demo / "reftri.pvd")[0][1]).ids[[10, 400, 900]]]
    res = inspect_run(demo, tmp_path / "o", strains=[-0.02, -0.1], mask_ids=ids, only=["fig6", "fig11"],
                      progress=False, dpi=60)
    eps = [s["axial_strain"] for s in res.data["states"]]
    assert len(eps) == 2 and abs(eps[0] + 0.02) < 0.01 and abs(eps[1] + 0.1) < 0.01
    assert res.data["mask_ids"] == ids and len(res.data["fig11"]["time"]) == 8
    assert_png(res.figures["fig11"][0])


def damage(src, dst):
    shutil.copytree(src, dst)
    files = [p for _, p in read_pvd(dst / "reftri.pvd")]
    files[3].write_bytes(files[3].read_bytes()[:300])  # a corrupt VTU
    (dst / f".{files[5].name}.tmp123").write_bytes(b"partial")  # a stray temporary file
    (dst / "summary.json").unlink()  # still running: no summary yet
    # drop columns: no stress ratio, no boundary estimate, no theta means
    import csv

    with open(dst / "stats.csv") as fh:
        rows = list(csv.DictReader(fh))
    drop = {"stress_ratio", "D22_bc", "v_bc"} | {k for k in rows[0] if "theta_w" in k}
    cols = [k for k in rows[0] if k not in drop]
    with open(dst / "stats.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow(r)
        fh.write("12000,garbage,1,2\n")  # a damaged last row
    return files


def test_damaged_folder_reports_and_draws_what_it_can(demo, tmp_path):
    dst = tmp_path / "damaged"
    files = damage(demo, dst)
    res = inspect_run(dst, n_states=3, count=300, n_boot=2, use_pyvista=False, progress=False, dpi=60)
    text = "\n".join(res.problems)
    assert files[3].name in text and "unreadable" in text
    assert "summary.json is missing" in text
    assert "Traceback" not in text
    for name in ("fig6", "fig8b", "fig9", "fig10", "fig13", "fig14", "band"):
        assert res.figures.get(name), (name, res.problems)
    assert res.data["fig6"]["missing"] == ["stress_ratio"]
    assert res.data["fig8b"]["boundary"] is None
    # without summary.json the middle region is unknown: the whole specimen is used, and said so
    assert res.data["fig10"]["region"] == "all"
    assert "fig. 11" not in text or "mask" in text
    assert len(res.bands) == 7  # the corrupt step is skipped
    assert "Missing or damaged" in res.index.read_text()


def test_run_still_being_written(demo, tmp_path):
    dst = tmp_path / "running"
    shutil.copytree(demo, dst)
    (dst / "summary.json").unlink()
    entries = read_pvd(dst / "reftri.pvd")
    from reftri.io.vtu import pvd_text

    # the collection lists five complete steps; a sixth VTU is complete but not listed yet, plus a temp file
    (dst / "reftri.pvd").write_text(pvd_text([(t, p.name) for t, p in entries[:5]]))
    (dst / ".reftri_000009000.vtu.tmp999").write_bytes(b"<VTKFile")
    run = RunData(dst)
    assert [e.step for e in run.entries] == [0, 1000, 2000, 3000, 4000]
    res = inspect_run(dst, only=["band", "fig9"], use_pyvista=False, progress=False, n_boot=2, dpi=60)
    assert len(res.bands) == 5 and res.figures["fig9"]
    assert any("temporary" in i for i in res.info)


def test_no_statistics_and_empty_folders(demo, tmp_path):
    dst = tmp_path / "nostats"
    shutil.copytree(demo, dst)
    (dst / "stats.csv").unlink()
    res = inspect_run(dst, only=["fig6", "fig8b", "fig10", "band"], progress=False, n_boot=2, dpi=60)
    text = "\n".join(res.problems)
    assert "stats.csv is missing" in text and "fig. 6 skipped" in text and "fig. 8b skipped" in text
    assert res.figures["fig10"] and res.figures["band"]
    assert res.data["band"]["x_label"] == "time (s)"
    empty = tmp_path / "empty"
    empty.mkdir()
    res = inspect_run(empty, progress=False)
    assert res.all_files() == [] and any("no VTU files" in p for p in res.problems)
    assert res.index.exists()


def test_resample_mode_and_3d_run(tmp_path):
    run2 = make_demo_run(tmp_path / "resample", n_particles=900, n_steps=5, count=500, mode="resample", seed=3,
                         scalars=False)
    res = inspect_run(run2, only=["fig6", "fig8b", "fig10", "band"], progress=False, n_boot=2, dpi=60)
    assert any("fig. 6 skipped" in p for p in res.problems)  # no boundary columns in this run
    assert res.data["fig8b"]["boundary"] is None and res.figures["fig8b"]
    run3 = make_demo_run(tmp_path / "3d", dim=3, n_particles=2500, n_steps=4, count=1500, seed=4)
    res = inspect_run(run3, n_states=2, count=300, n_boot=2, progress=False, dpi=60,
                      edge_diameters=(2.0, 4.0))
    assert not [p for p in res.problems if "failed" in p], res.problems
    for name in ("fig6", "fig8b", "fig9", "fig9_pyvista", "fig10", "fig11", "fig13", "fig14", "band"):
        assert res.figures.get(name), (name, res.problems)
        for p in res.figures[name]:
            assert_png(p)
    assert res.bands[-1]["dim"] == 3 and res.bands[-1]["detected"]
    assert abs(res.bands[-1]["angle_deg"] - 55.0) < 4.0
    # the band as a plane: the demo loads along y (the most compressive axis: 'up'), its band normal is at
    # 55 deg in the x-y plane, so the plane dips 35 deg towards +x (azimuth 90 deg: from z towards x)
    b = res.bands[-1]
    assert b["vertical_axis"] == 1
    assert abs(b["dip_deg"] - 35.0) < 4.0 and abs(b["azimuth_deg"] - 90.0) < 8.0, (b["dip_deg"], b["azimuth_deg"])
    assert b["dip_ci_lo"] <= b["dip_deg"] <= b["dip_ci_hi"]
    for name in ("band3d_slices.png", "band3d_stereonet.png", "band3d_D.png"):
        assert name in [p.name for p in res.figures["band3d"]]
    d3 = res.data["band3d"]
    assert d3["slices"]["n_along"] > 50 and d3["slices"]["dip_deg"] == pytest.approx(b["dip_deg"])
    # the gdot_max-weighted normals gather about the located pole
    assert d3["stereonet"]["states"][-1]["angle_mean_to_pole_deg"] < 5.0
    # mean D of the regions from the VTU simplices is what stats.csv recorded (the VTU holds every simplex)
    st = read_csv(run3 / "stats.csv")
    md = d3["mean_D"]
    assert md["regions"] == ["all", "middle"]
    np.testing.assert_allclose(md["all"]["D22"], st["all_D22_mean"], rtol=1e-9)
    np.testing.assert_allclose(md["middle"]["D11"], st["middle_D11_mean"], rtol=1e-9)
    assert np.all(np.abs(md["all"]["D33"]) < 0.05 * np.abs(md["all"]["D22"]))  # the demo's z motion is nil


def test_pyvista_three_lines_from_the_docstring(demo, tmp_path):
    """The README lines: load the series with pyvista and plot gdot_max (offscreen here)."""
    import reftri.analysis.inspect_run as ri

    ok, why = ri.pyvista_available()
    if not ok:
        pytest.skip(why)
    block = ri.__doc__.split("three lines (load the PVD, last step, plot gdot_max)::")[1].strip().splitlines()[:3]
    code = "\n".join(line.strip() for line in block).replace("RUN_DIR", str(demo))
    code = code.replace('show_edges=False)', f'show_edges=False, off_screen=True, screenshot=r"{tmp_path / "pv.png"}")')
    exec(compile(code, "readme", "exec"), {})
    assert_png(tmp_path / "pv.png")


def test_simulator_folder_layout_and_column_aliases(demo, tmp_path):
    """A YADE run folder keeps the tracker's files in reftri/ and names its columns sigma_ratio, vol_strain.

    vol_strain is A/A0 - 1 (dilation positive), volumetric_strain compaction positive: read through the
    schema's one alias table, the column comes back with its sign flipped (the old table of inspect did not)."""
    import csv

    outer = tmp_path / "yade_run"
    shutil.copytree(demo, outer / "reftri")
    (outer / "boundary.csv").write_text("time,H\n0,1\n")
    with open(outer / "reftri" / "stats.csv") as fh:
        rows = list(csv.DictReader(fh))
    ren = {"stress_ratio": "sigma_ratio", "volumetric_strain": "vol_strain"}
    with open(outer / "reftri" / "stats.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=[ren.get(k, k) for k in rows[0]])
        w.writeheader()
        for r in rows:
            w.writerow({ren.get(k, k): v for k, v in r.items()})
    run = RunData(outer)
    assert run.root == outer / "reftri" and len(run.entries) == 8
    st = read_csv(outer / "reftri" / "stats.csv")
    np.testing.assert_array_equal(run.column("stress_ratio"), st["sigma_ratio"])
    np.testing.assert_array_equal(run.column("volumetric_strain"), -st["vol_strain"])
    assert any("sigma_ratio" in i for i in run.info)
    assert any("vol_strain" in i and "sign flipped" in i for i in run.info)
    res = inspect_run(outer, only=["fig6"], progress=False, dpi=60)
    assert res.out == outer / "reftri" / "inspect" and res.data["fig6"]["missing"] == []


def test_one_pass_over_the_series_and_the_mask_fallback(demo, tmp_path, monkeypatch):
    """Every VTU is read once, also when the last step has no dominant band and an earlier one draws the mask."""
    from reftri.analysis import figures as F
    from reftri.analysis.series_pass import mask_from_band

    dst = tmp_path / "fallback"
    shutil.copytree(demo, dst)
    files = [p for _, p in read_pvd(dst / "reftri.pvd")]
    shutil.copy(files[0], files[-1])  # the last step now holds the elastic start: no band there
    loads = []
    real_load = RunData.load
    monkeypatch.setattr(RunData, "load", lambda self, e: loads.append(e.step) or real_load(self, e))
    res = inspect_run(dst, n_states=3, count=300, n_boot=5, use_pyvista=False, progress=False, dpi=60)
    assert sorted(loads) == sorted(e for e in range(0, 8000, 1000)), loads  # one read per step
    assert not [p for p in res.problems if "failed" in p], res.problems
    assert any("the mask follows the band of step 6000" in p for p in res.problems), res.problems
    assert not res.bands[-1]["detected"] and res.bands[-2]["dominant"]
    d = res.data["fig11"]
    assert list(d["steps"]) == list(range(0, 8000, 1000))
    # the mask is the one drawn on step 6000's band, and its statistics are those of every step's VTU
    snap6 = read_snapshot(files[6])
    from reftri.analysis.band import locate_band

    monkeypatch.undo()
    run = RunData(dst)
    b6 = locate_band(snap6.centroids, snap6.gdot, mean_diameter=snap6.mean_diameter, valid=snap6.valid, n_boot=5,
                     seed=0, margin=0.5 * run.edge_length(), hull_points=snap6.x)
    assert res.data["mask_ids"] == mask_from_band(snap6, b6)
    for k, f in enumerate(files):
        row = F.mask_statistics(read_snapshot(f), res.data["mask_ids"])
        assert d["mean"][k] == row["mean"] and d["n"][k] == row["n"]


def test_registry_names_every_output():
    """The registry: a selector per --only name, the files it writes today, needs the pass knows."""
    from reftri.analysis import figure_registry as R
    from reftri.analysis.series_pass import NEEDS

    assert R.FIGURES == ("fig6", "fig8b", "fig9", "fig10", "fig11", "fig13", "fig14", "band")
    keys = [s.key for s in R.REGISTRY]
    assert keys == ["fig6", "fig8b", "fig9", "fig9_pyvista", "fig10", "fig11", "fig13", "fig14", "band", "band3d",
                    "paraview"]
    for s in R.REGISTRY:
        assert s.needs <= NEEDS | {"stats"} and s.caption
    opts = R.InspectOptions(only=["fig6", "fig10"], use_pyvista=True)
    assert [s.key for s in R.chosen(opts)] == ["fig6", "fig10"]
    assert R.series_needs(R.chosen(opts)) == {"states"}
    assert R.series_needs(R.chosen(R.InspectOptions(only=["fig11"]))) == {"mask"}
    every = R.chosen(R.InspectOptions(use_pyvista=False, paraview=True))
    assert "fig9_pyvista" not in [s.key for s in every] and every[-1].key == "paraview"
