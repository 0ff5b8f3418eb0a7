"""A periodic YADE cell (O.periodic, O.cell.velGrad) through the reftri engine in real YADE (issue 16 item 5)."""
import numpy as np
import pytest

from reftri.core.cell import PeriodicCell
from reftri.io.vtu import read_csv, read_pvd
from conftest import ROOT, run_yade

pytestmark = pytest.mark.yade

SCENE = ROOT / "tests" / "yade_scenes" / "periodic_shear3d.py"


def _printed(stdout, tag):
    line = [ln for ln in stdout.splitlines() if ln.startswith(tag + " ")][-1]
    return line.split()[1:]


@pytest.fixture(scope="module", params=[("velocity", "0.3"), ("increment", "0.0")],
                ids=["velocity-tilted", "increment"])
def sheared(request, tmp_path_factory):
    rate, tilt = request.param
    out = tmp_path_factory.mktemp(f"yade_periodic_{rate}")
    p = run_yade(SCENE, str(out), rate, tilt, timeout=600)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    assert "PERIODIC_SHEAR3D_DONE" in p.stdout
    return out, p


def test_periodic_tiling_mean_is_velgrad_to_rounding(sheared):
    _, p = sheared
    words = _printed(p.stdout, "TILING_MEAN")
    Lm = np.array([float(w) for w in words[:9]]).reshape(3, 3)
    expect = np.zeros((3, 3))
    expect[0, 1] = 6.0
    assert np.abs(Lm - expect).max() < 1e-12 * 6 * 100
    tiled, cell_volume = float(words[10]), float(words[11])
    assert abs(tiled / cell_volume - 1) < 1e-12


def test_whole_cell_mean_l12_matches_imposed(sheared):
    out, _ = sheared
    c = read_csv(out / "stats.csv")
    m = c["all_L12_mean"]
    assert len(m) >= 12 and np.all(c["n_simplices"] == 1500)
    assert abs(np.median(m) / 6.0 - 1) < 0.01
    assert np.all(np.abs(m / 6.0 - 1) < 0.05)
    inside = (c["all_L12_block_ci_lo"] <= 6.0) & (6.0 <= c["all_L12_block_ci_hi"])
    assert inside.mean() >= 0.6  # expected 0.95; a run of 16 steps below 0.6 would mean a broken interval
    for q in ("L21", "L11", "tr_L"):
        assert abs(np.median(c[f"all_{q}_mean"])) < 0.05 * 6


def test_simplices_span_the_faces_and_cover_the_cell(sheared):
    import pyvista as pv

    out, p = sheared
    H = np.array([float(w) for w in _printed(p.stdout, "CELL")]).reshape(3, 3)
    mesh = pv.read(read_pvd(out / "reftri.pvd")[-1][1])
    ids = mesh.point_data["id"]
    assert len(np.unique(ids)) <= 500 < len(ids)  # image copies of particles are vertices too
    conn = mesh.cells.reshape(-1, 5)[:, 1:]
    P = mesh.points[conn]
    centroids = P.mean(axis=1)
    cell = PeriodicCell(H, np.zeros(3), [True] * 3)
    f = cell.fractional(centroids)
    f -= np.floor(f)  # the last VTU is one output step before the printed cell: compare modulo the cell
    for a in range(3):
        h = np.histogram(f[:, a], bins=10, range=(0, 1))[0]
        assert h.min() > 0.5 * h.mean(), (a, h)
    edges = np.linalg.norm(P[:, :, None] - P[:, None], axis=-1).max(axis=(1, 2))
    assert edges.max() < 0.5 * np.linalg.norm(H, axis=0).min() * 1.5 + 0.5  # minimum image, not across the cell
    L = mesh.cell_data["L"].reshape(-1, 3, 3)
    ok = np.isfinite(L).all(axis=(1, 2))
    image_of = mesh.point_data["image_of"]  # -1: a particle; else the row of the particle copied
    image = image_of >= 0
    n = int((~image).sum())
    assert n == len(np.unique(ids)) and not image[:n].any() and image[n:].all()
    assert np.array_equal(ids[image], ids[image_of[image]])
    n_cell = (mesh.points[image] - mesh.points[image_of[image]]) @ np.linalg.inv(H).T
    assert np.abs(n_cell - np.round(n_cell)).max() < 0.1  # off by cell vectors (H: the cell a few iterations later)
    across = image[conn].any(axis=1)
    assert across.mean() > 0.2
    # the simplices across a face read the same shear as the others
    a, b = L[ok & across, 0, 1], L[ok & ~across, 0, 1]
    se = np.hypot(a.std() / np.sqrt(a.size), b.std() / np.sqrt(b.size))
    assert abs(a.mean() - b.mean()) < 4 * se + 0.01 * 6, (a.mean(), b.mean(), se)
