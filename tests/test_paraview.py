"""The ParaView script shipped with the package (plugin/reftri/viz/paraview_state.py), run headless by pvpython.

Skipped only when pvpython is absent, or when this ParaView build cannot render
without a display and no xvfb-run is available (the reason is given).
"""
import json
import os
import shutil
import xml.etree.ElementTree as ET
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


# ----------------------------------------------------------------------------- what the user sees first
def test_robust_range():
    """The colour range: 0 (or the 1st percentile) to the 99th percentile of the finite values."""
    from reftri.viz.paraview_state import robust_range

    rng = np.random.default_rng(0)
    g = rng.uniform(0.0, 100.0, 10000)
    g[:20] = 1.9e3  # a fast patch (0.2 % of the simplices), as at the default run's imperfection
    g[20:40] = np.nan
    lo, hi = robust_range(g)
    assert lo == 0.0 and hi == pytest.approx(np.percentile(g[np.isfinite(g)], 99.0))
    assert 95.0 < hi < 101.0
    d = rng.normal(0.0, 1.0, 5000)  # a signed field: percentiles on both sides
    lo, hi = robust_range(d)
    assert lo == pytest.approx(np.percentile(d, 1.0)) and hi == pytest.approx(np.percentile(d, 99.0))
    assert robust_range([np.nan, np.inf]) is None
    lo, hi = robust_range(np.full(10, 3.0))
    assert hi > lo


def _state(pvsm):
    """From a saved state: the colour map range of gdot_max, and (source, association, array, opacity) of
    every visible representation."""
    root = ET.parse(pvsm).getroot()
    names = {}
    for pc in root.iter("ProxyCollection"):
        for it in pc.iter("Item"):
            names[(pc.get("name"), it.get("id"))] = it.get("name")
    lut = None
    shown = []
    for p in root.iter("Proxy"):
        props = {q.get("name"): [e.get("value") for e in q.iter("Element")] for q in p.findall("Property")}
        if p.get("group") == "lookup_tables" and names.get(("lookup_tables", p.get("id"))) == "gdot_max.PVLookupTable":
            x = [float(v) for v in props["RGBPoints"][0::4]]
            lut = (x[0], x[-1])
        if p.get("group") == "representations" and props.get("Visibility") == ["1"] and "Input" in props:
            inp = [q.find("Proxy").get("value") for q in p.findall("Property") if q.get("name") == "Input"][0]
            colour = props.get("ColorArrayName") or ["", "", "", "", ""]
            assoc = {"0": "POINTS", "1": "CELLS"}.get(colour[3], "")
            shown.append((names.get(("sources", inp)), assoc, colour[4], float(props.get("Opacity", ["1"])[0])))
    return lut, shown


def _render(run, tmp_path, name):
    shot, state = tmp_path / f"{name}.png", tmp_path / f"{name}.pvsm"
    cp = run_paraview(run, screenshot=shot, state=state, timeout=240)
    if cp.returncode != 0:  # xvfb-run -a can race with another X server starting
        cp = run_paraview(run, screenshot=shot, state=state, timeout=240)
    assert cp.returncode == 0, cp.stderr[-2000:]
    import matplotlib.image as mpimg

    img = mpimg.imread(str(shot))[..., :3]
    coloured = (img.max(axis=2) - img.min(axis=2)) > 0.15
    bottom = np.array([0.267, 0.005, 0.329])  # viridis at the bottom of the range
    spread = float((coloured & (np.linalg.norm(img - bottom, axis=2) > 0.25)).sum() / max(coloured.sum(), 1))
    lut, shown = _state(state)
    return lut, shown, float(coloured.mean()), spread


def _with_point_field(src, dst):
    """A copy of a run whose VTUs carry a point array gdot_max: the mean over the valid simplices incident to
    each particle (NaN where none), as per-particle fields are written."""
    import meshio

    shutil.copytree(src, dst)
    for _, p in __import__("reftri.io.vtu", fromlist=["read_pvd"]).read_pvd(dst / "reftri.pvd"):
        m = meshio.read(p)
        cells = m.cells[0].data
        g = np.asarray(m.cell_data["gdot_max"][0], dtype=float)
        ok = np.isfinite(g)
        total, count = np.zeros(len(m.points)), np.zeros(len(m.points))
        for k in range(cells.shape[1]):
            np.add.at(total, cells[ok, k], g[ok])
            np.add.at(count, cells[ok, k], 1.0)
        m.point_data["gdot_max"] = np.where(count > 0, total / np.maximum(count, 1.0), np.nan)
        m.write(p)
    return dst


def _last_values(run, kind):
    import meshio

    from reftri.io.vtu import read_pvd

    m = meshio.read(read_pvd(run / "reftri.pvd")[-1][1])
    return np.asarray(m.cell_data["gdot_max"][0] if kind == "CELLS" else m.point_data["gdot_max"], dtype=float)


def test_a_fast_patch_does_not_wash_out_the_band(run_dir, tmp_path):
    """2D: a few simplices 30x faster than the band (the imperfection of the default run) take the top colour;
    the colour range ends at the 99th percentile, the simplices are translucent and the band reads."""
    import meshio

    from reftri.io.vtu import read_pvd
    from reftri.viz.paraview_state import CELL_OPACITY, robust_range

    run = tmp_path / "patch"
    shutil.copytree(run_dir, run)
    last = read_pvd(run / "reftri.pvd")[-1][1]
    m = meshio.read(last)
    g = np.asarray(m.cell_data["gdot_max"][0], dtype=float).copy()
    g[np.argsort(np.nan_to_num(g))[-2:]] *= 30.0
    m.cell_data["gdot_max"][0] = g
    m.write(last)
    lut, shown, coloured, spread = _render(run, tmp_path, "patch")
    lo, hi = robust_range(g)
    assert lut == pytest.approx((lo, hi), rel=1e-6) and hi < 0.1 * np.nanmax(g)
    assert ("reftri", "CELLS", "gdot_max", CELL_OPACITY) in shown  # the simplices, translucent
    assert any(src == "particles" and arr == "" for src, _, arr, _ in shown)  # the particles, plain, on top
    # with the full range (the script before) 1.7 % of the coloured pixels were off the bottom colour; here 35 %
    assert coloured > 0.3 and spread > 0.2, (coloured, spread)


def test_per_particle_field_colours_the_particles(run_dir, tmp_path):
    from reftri.viz.paraview_state import robust_range

    run = _with_point_field(run_dir, tmp_path / "points")
    lut, shown, coloured, spread = _render(run, tmp_path, "points")
    assert lut == pytest.approx(robust_range(_last_values(run, "POINTS")), rel=1e-6)
    assert ("particles", "POINTS", "gdot_max", 1.0) in shown
    assert not [s for s in shown if s[0] == "reftri"]  # the simplices they average are hidden
    assert coloured > 0.1 and spread > 0.2, (coloured, spread)  # the demo's discs cover about 15 % of the view


@pytest.fixture(scope="module")
def run_3d(tmp_path_factory):
    return make_demo_run(tmp_path_factory.mktemp("pv3") / "run3d", dim=3, n_particles=1500, n_steps=2, count=500,
                         seed=6)


def test_3d_run_middle_slice_and_slab(run_3d, tmp_path):
    """3D: a slice through the middle (the simplices, translucent), or with a per-particle field the particles
    of a slab about it; both inside the specimen's outline."""
    from reftri.viz.paraview_state import CELL_OPACITY, robust_range

    lut, shown, coloured, spread = _render(run_3d, tmp_path, "cells3d")
    assert ("slice", "CELLS", "gdot_max", CELL_OPACITY) in shown
    assert any(s[0] == "outline" for s in shown)
    lo, hi = lut
    assert lo == 0.0 and 0 < hi < np.nanmax(_last_values(run_3d, "CELLS"))  # clipped (the slice's values)
    assert coloured > 0.2 and spread > 0.1, (coloured, spread)
    run = _with_point_field(run_3d, tmp_path / "points3d")
    lut, shown, coloured, spread = _render(run, tmp_path, "points3d")
    assert ("particles in the slab", "POINTS", "gdot_max", 1.0) in shown
    assert lut[0] == 0.0 and lut[1] <= np.nanmax(_last_values(run, "POINTS"))
    assert coloured > 0.15, coloured


def test_3d_slice_along_the_located_band(tmp_path):
    """`--plane auto` (the default) slices a 3D run along the band `reftri inspect` located (its inspect.json)."""
    from reftri.analysis.inspect_run import inspect_run

    run = make_demo_run(tmp_path / "located", dim=3, n_particles=2500, n_steps=2, count=700, seed=4)
    res = inspect_run(run, only=["band"], n_states=2, n_boot=5, use_pyvista=False, progress=False, dpi=50)
    band = res.bands[-1]
    assert band["dim"] == 3 and band["detected"]
    lut, shown, coloured, spread = _render(run, tmp_path, "located")
    assert any(s[0] == "slice" and s[1] == "CELLS" for s in shown), shown
    root = ET.parse(tmp_path / "located.pvsm").getroot()
    planes = []
    for p in root.iter("Proxy"):
        if p.get("type") == "Plane":
            props = {q.get("name"): [float(e.get("value")) for e in q.iter("Element")] for q in p.findall("Property")
                     if q.get("name") in ("Normal", "Origin")}
            planes.append(props)
    n = np.asarray(band["normal"]) / np.linalg.norm(band["normal"])
    match = [p for p in planes if abs(abs(np.dot(p["Normal"], n)) / np.linalg.norm(p["Normal"]) - 1.0) < 1e-6]
    assert match, planes
    np.testing.assert_allclose(match[0]["Origin"], band["point"], rtol=1e-6)
    assert coloured > 0.05
