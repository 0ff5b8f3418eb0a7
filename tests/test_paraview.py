"""The ParaView script shipped with the package (plugin/reftri/viz/paraview_state.py), run headless by pvpython.

Skipped only when pvpython is absent, or when this ParaView build cannot render
without a display and no xvfb-run is available (the reason is given).
"""
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

import reftri
from reftri.analysis.inspect_run import make_demo_run, paraview_command, paraview_script, run_paraview

PVPYTHON = shutil.which("pvpython")
pytestmark = [pytest.mark.paraview,
              pytest.mark.skipif(PVPYTHON is None, reason="pvpython not installed (ParaView absent)")]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return make_demo_run(tmp_path_factory.mktemp("pv") / "run", n_particles=900, n_steps=3, count=400, seed=5)


def test_script_is_shipped_with_the_package():
    p = paraview_script()
    assert p.exists() and p.parent == Path(reftri.__file__).resolve().parent / "viz"
    text = p.read_text()
    assert "--screenshot" in text and "--dump-arrays" in text
    # importing the package never imports ParaView: the script is only run by pvpython
    assert "paraview" not in {m.split(".")[0] for m in __import__("sys").modules if m.startswith("paraview")}


def test_screenshot_headless(run_dir, tmp_path):
    shot = tmp_path / "pv.png"
    state = tmp_path / "pv.pvsm"
    cp = run_paraview(run_dir, screenshot=shot, state=state, timeout=240)
    if cp.returncode != 0 and not os.environ.get("DISPLAY") and shutil.which("xvfb-run") is None:
        pytest.skip("this ParaView needs an X display to render and xvfb-run is not installed "
                    f"(exit {cp.returncode}): apt-get install xvfb")
    assert cp.returncode == 0, (paraview_command("..."), cp.stdout[-2000:], cp.stderr[-2000:])
    import matplotlib.image as mpimg

    assert shot.exists() and shot.stat().st_size > 5000
    img = mpimg.imread(str(shot))
    assert img.shape[0] == 1200 and img.shape[1] == 900
    assert float(img[..., :3].std()) > 0.05
    # not only background: a good part of the picture is coloured by gdot_max (viridis is never grey)
    rgb = img[..., :3]
    coloured = (rgb.max(axis=2) - rgb.min(axis=2)) > 0.15
    assert coloured.mean() > 0.1
    assert state.exists() and "gdot_max" in state.read_text()


def test_paraview_reads_the_same_arrays_as_pyvista(run_dir, tmp_path):
    pv = pytest.importorskip("pyvista")
    out = tmp_path / "arrays.json"
    cp = run_paraview(run_dir, dump_arrays=out, step=1000, timeout=240)
    assert cp.returncode == 0, cp.stderr[-2000:]
    d = json.loads(out.read_text())
    assert Path(d["file"]).name == "reftri_000001000.vtu"
    mesh = pv.read(d["file"])
    assert d["n_points"] == mesh.n_points and d["n_cells"] == mesh.n_cells
    assert d["cell_types"] == [5]  # VTK_TRIANGLE
    np.testing.assert_allclose(np.array(d["points_head"]), np.asarray(mesh.points)[:5], rtol=0, atol=0)
    for kind, data, n in (("point_arrays", mesh.point_data, mesh.n_points), ("cell_arrays", mesh.cell_data,
                                                                              mesh.n_cells)):
        assert set(d[kind]) == set(data.keys()), kind
        for name, info in d[kind].items():
            a = np.asarray(data[name], dtype=float).reshape(n, -1)
            assert info["tuples"] == n and info["components"] == a.shape[1], name
            np.testing.assert_array_equal(np.array(info["head"], dtype=float), a[:len(info["head"])], err_msg=name)
            finite = np.isfinite(a)
            assert info["finite"] == int(finite.sum()), name
            assert info["sum"] == pytest.approx(float(a[finite].sum()), rel=1e-9, abs=1e-9 * np.abs(a[finite]).sum()
                                                + 1e-12), name
    for name in ("gdot_max", "D", "L", "W", "theta_deg", "shear_direction", "flag", "quality"):
        assert name in d["cell_arrays"]
    assert d["cell_arrays"]["D"]["components"] == 9 and d["point_arrays"]["velocity"]["components"] == 3
