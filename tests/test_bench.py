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
