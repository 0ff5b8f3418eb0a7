"""`reftri bench`: the quick run writes the CSV, the charts and the stability table."""
from __future__ import annotations

import csv

import numpy as np

from reftri.analysis import cases
from reftri.analysis.bench import pareto, score, verdict
from reftri.cli import main
from reftri.analysis.methods import get_estimator


def test_bench_quick_writes_everything(tmp_path):
    out = tmp_path / "b"
    assert main(["bench", "--quick", "--out", str(out), "--no-progress"]) == 0
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert rows
    for col in ("case", "series", "method", "knob_value", "N", "err_mean", "rms", "rms_band_in", "rms_band_out",
                "frac_invalid", "time_median_s", "mem_peak_mb", "status"):
        assert col in rows[0]
    assert {r["case"] for r in rows} >= {"homogeneous", "shear_band", "rattlers", "noisy", "collinear", "missing"}
    assert {r["method"] for r in rows} >= {"reftri", "delaunay", "lsq", "cg"}
    assert all(r["status"] == "ok" for r in rows), [r["note"] for r in rows if r["status"] != "ok"]
    band = [r for r in rows if r["case"] == "shear_band"]
    assert all(r["rms_band_in"] != "" and r["rms_band_out"] != "" for r in band)
    for r in rows:
        if r["case"] == "homogeneous" and r["series"] in ("reftri", "lsq", "delaunay"):
            assert float(r["rms"]) < 1e-10
    for name in ("homogeneous", "shear_band", "rattlers", "noisy"):
        png = out / f"chart_{name}.png"
        assert png.exists() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10000
    md = (out / "stability.md").read_text()
    assert "| case |" in md and "collinear" in md and "flagged all" in md
    assert "Target 1" in (out / "summary.md").read_text()


def test_bench_dem_frames_and_missing_path(tmp_path, capsys):
    x, r, _ = cases.disk_packing(600)
    dt = 1e-3
    x1 = x + (x - x.mean(0)) @ np.diag([0.04, -0.1]).T * dt
    p = tmp_path / "dem.npz"
    np.savez(p, ids=np.arange(600), x0=x, x1=x1, radii=r, dt=dt, D22_bc=-0.1)
    out = tmp_path / "d"
    assert main(["bench", "--quick", "--cases", "dem", "--dem-frames", str(p), "--out", str(out), "--no-progress"]) == 0
    rows = list(csv.DictReader(open(out / "results.csv")))
    dem = [r for r in rows if r["case"] == "dem" and r["series"] == "lsq"]
    assert dem and all(float(r["err_mean"]) < 1e-4 for r in dem)  # central difference: |D22 dt|/2 = 5e-5
    assert (out / "chart_dem.png").exists()
    out2 = tmp_path / "e"
    assert main(["bench", "--quick", "--cases", "noisy", "--dem-frames", str(tmp_path / "absent.npz"),
                 "--out", str(out2), "--no-progress"]) == 0
    assert "skipped" in capsys.readouterr().err


def test_bench_default_runs_the_shipped_dem_frames(tmp_path):
    """Without --dem-frames the bench runs the shipped 2D and 3D DEM frames (small files in the package), scores
    every estimator against the windowed Delaunay reference and charts error against time for each."""
    from reftri.analysis.bench import DEM_DEFAULT, DEM_DIR

    for f in DEM_DEFAULT:
        assert (DEM_DIR / f).stat().st_size < 1_000_000
    out = tmp_path / "b"
    assert main(["bench", "--quick", "--cases", "dem", "--series", "lsq,delaunay,reftri field,ovito", "--out",
                 str(out), "--no-progress"]) == 0
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert {r["case"] for r in rows} == {"dem_biaxial2d", "dem_triaxial3d"}
    assert {r["dim"] for r in rows} == {"2", "3"}
    for r in rows:
        assert r["status"] == "ok", r["note"]
        assert float(r["rms"]) >= 0 and float(r["time_median_s"]) > 0 and int(r["n_scored"]) > 100
        if r["method"] == "delaunay":  # the window-0 reference is the Delaunay star itself
            assert float(r["rms"]) < 1e-12 and float(r["window"]) == 0
        else:
            assert float(r["window"]) > 1 and 0.01 < float(r["rms"]) < 10
    lsq = {(r["case"], float(r["knob_value"])): float(r["rms"]) for r in rows if r["series"] == "lsq"}
    for case in ("dem_biaxial2d", "dem_triaxial3d"):  # a wider window averages out more of the non-affine motion
        assert lsq[(case, 4.0)] < lsq[(case, 2.0)]
        png = out / f"chart_{case}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10000
    assert "DEM frames: error against the Delaunay reference" in (out / "summary.md").read_text()


def test_dem_reference_exact_for_linear_and_band():
    from reftri.analysis.dem_reference import DelaunayReference

    c = cases.homogeneous(2000)
    ref = DelaunayReference(c.frame.x, c.frame.v)
    for w in (0.0, 2.0, 5.0):
        Lw = ref.window_mean(w * ref.spacing)
        ok = np.isfinite(Lw).all(axis=(1, 2))
        assert ok.mean() > 0.99 and np.abs(Lw[ok] - c.L_exact[ok]).max() < 1e-12
    b = cases.shear_band(4000, half_width=5.0)
    f = b.frame
    ref = DelaunayReference(f.x, f.v)
    ang = np.radians(b.meta["angle_deg"])
    s = (f.x - 0.5 * (f.x.min(0) + f.x.max(0))) @ np.array([np.cos(ang), np.sin(ang)])
    inner = np.all((f.x > f.x.min(0) + 6) & (f.x < f.x.max(0) - 6), axis=1)
    for w in (1.0, 2.0):  # windows that stay on one side of the band's edges see one linear field
        Lw = ref.window_mean(w)
        ins, out = inner & (np.abs(s) < 5 - w - 1.5), inner & (np.abs(s) > 5 + w + 1.5)
        assert ins.sum() > 50 and out.sum() > 200
        np.testing.assert_allclose(Lw[ins], b.L_exact[ins], atol=1e-12)
        np.testing.assert_allclose(Lw[out], 0.0, atol=1e-12)
        edge = inner & (np.abs(np.abs(s) - 5) < 0.3)  # across an edge: a mixture, strictly between
        g = np.abs(Lw[edge][:, 0, 1]) / abs(b.L_exact[ins][0, 0, 1])
        assert 0.2 < np.median(g) < 0.8


def test_pareto_and_scoring():
    assert pareto([(1, 5), (2, 3), (3, 4), (0.5, 9), (4, 1)]) == [(0.5, 9), (1, 5), (2, 3), (4, 1)]
    c = cases.collinear(200)
    s = score(c, c.estimate(get_estimator("lsq")))
    assert s["frac_invalid"] == 1.0 and np.isnan(s["rms"])
    assert verdict(dict(status="ok", **s), "stability", expect_flag=True) == "flagged all"
    assert verdict(dict(status="exception", note="ValueError: x"), "stability").startswith("exception")


BLOCK_MATPLOTLIB = """
import sys

class HideMatplotlib:
    '''The base install: no matplotlib (the view extra is not installed).'''
    def find_spec(self, name, path=None, target=None):
        if name == "matplotlib" or name.startswith("matplotlib."):
            raise ModuleNotFoundError(f"No module named {name!r}")
        return None

sys.meta_path.insert(0, HideMatplotlib())
from reftri.cli import main
rc = main(sys.argv[1:])
assert not [m for m in sys.modules if m.split(".")[0] == "matplotlib"]
sys.exit(rc)
"""


def test_bench_runs_without_matplotlib(tmp_path):
    """`reftri bench` on the base install: the tables, and a word that the charts need the view extra."""
    import subprocess
    import sys

    out = tmp_path / "b"
    cp = subprocess.run([sys.executable, "-c", BLOCK_MATPLOTLIB, "bench", "--quick", "--cases",
                         "homogeneous,collinear", "--sizes", "400", "--series", "reftri,lsq", "--out", str(out),
                         "--no-progress"], capture_output=True, text=True, timeout=300)
    assert cp.returncode == 0, cp.stdout[-2000:] + cp.stderr[-3000:]
    assert "pip install 'reftri[view]'" in cp.stdout
    assert "| case |" in cp.stdout and "collinear" in cp.stdout  # the stability table on the console
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert {r["case"] for r in rows} == {"homogeneous", "collinear"} and all(r["status"] == "ok" for r in rows)
    assert not list(out.glob("chart_*.png"))
    assert "No charts" in (out / "summary.md").read_text()
    # the blocker does hide matplotlib (the test would pass vacuously otherwise)
    cp = subprocess.run([sys.executable, "-c", BLOCK_MATPLOTLIB.replace("from reftri.cli import main",
                                                                        "import matplotlib")],
                        capture_output=True, text=True, timeout=60)
    assert cp.returncode != 0 and "No module named 'matplotlib'" in cp.stderr
