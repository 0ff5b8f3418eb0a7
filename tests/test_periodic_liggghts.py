"""A periodic, tilted LIGGGHTS cell (boundary p p p, fix deform xy erate remap v) through the in-process hook and
the dump post-hook on real LIGGGHTS 3.8.0 (issue 16 item 5): the whole-cell mean L is the imposed L12 = 6."""
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from reftri.io.vtu import read_csv, read_pvd
from conftest import ROOT

INPUT = ROOT / "liggghts_inputs" / "periodic_shear3d.in"
LIGGGHTS = shutil.which("liggghts") or "/usr/bin/liggghts"
pytestmark = pytest.mark.liggghts

if not Path(LIGGGHTS).exists():
    pytest.skip("LIGGGHTS is not installed (Debian package liggghts)", allow_module_level=True)

# the input's defaults: L12 = erate = 6 1/s; a loose packing (few contacts): every particle may be a vertex
COMMON = ("--count", "1200", "--keep-rattlers", "--seed", "5")


def reftri_cli(*args):
    return subprocess.run([sys.executable, "-m", "reftri", *map(str, args)], capture_output=True, text=True,
                          timeout=600)


@pytest.fixture(scope="module")
def hooked(tmp_path_factory):
    """The in-process hook, rate='velocity' and rate='increment' (the input run twice, its dumps kept)."""
    base = tmp_path_factory.mktemp("lig_periodic")
    out = {}
    for rate in ("velocity", "increment"):
        (base / f"dumps_{rate}").mkdir()
        p = reftri_cli("liggghts", INPUT, "--out", base / rate, "--var", "dumpdir", base / f"dumps_{rate}",
                       "--rate", rate, *COMMON)
        assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
        out[rate] = base / rate
    out["dumps"] = base / "dumps_velocity"
    return out


def _check_shear(stats, skip_first=False):
    c = read_csv(stats)
    rows = slice(1, None) if skip_first else slice(None)
    L12 = c["all_D12_mean"][rows] + c["all_W12_mean"][rows]
    L21 = c["all_D12_mean"][rows] - c["all_W12_mean"][rows]
    assert len(L12) >= 14 and np.all(c["n_simplices"][rows] == 1200)
    assert np.all(np.abs(L12 / 6.0 - 1) < 0.005), L12
    assert np.all(np.abs(L21) < 0.03) and np.all(np.abs(c["all_D11_mean"][rows]) < 0.03)
    assert np.all(np.abs(c["all_tr_L_mean"][rows]) < 0.05)
    return c


@pytest.mark.parametrize("rate", ["velocity", "increment"])
def test_inprocess_hook_whole_cell_mean_is_imposed(hooked, rate):
    _check_shear(hooked[rate] / "stats.csv")


def test_inprocess_hook_simplices_join_images(hooked):
    import pyvista as pv

    mesh = pv.read(read_pvd(hooked["velocity"] / "reftri.pvd")[-1][1])
    ids = mesh.point_data["id"]
    assert len(np.unique(ids)) <= 729 < len(ids)
    conn = mesh.cells.reshape(-1, 5)[:, 1:]
    P = mesh.points[conn]
    L = mesh.cell_data["L"].reshape(-1, 3, 3)
    edges = np.linalg.norm(P[:, :, None] - P[:, None], axis=-1).max(axis=(1, 2))
    spacing = 2 * 1.08 * 0.001
    assert edges.max() < 8 * spacing  # never across the cell (side 9 spacings)
    # the centroids cover the cell: the box at the last output (tilt +0.15 L at the end of the run)
    Lside = 9 * spacing
    H = np.array([[Lside, 0.15 * Lside, 0], [0, Lside, 0], [0, 0, Lside]])
    f = (P.mean(axis=1)) @ np.linalg.inv(H).T
    f -= np.floor(f)
    for a in range(3):
        h = np.histogram(f[:, a], bins=10, range=(0, 1))[0]
        assert h.min() > 0.5 * h.mean(), (a, h)


@pytest.mark.parametrize("rate", ["increment", "velocity"])
def test_dump_post_hook_periodic(hooked, tmp_path, rate):
    """`reftri dumps` on the input's dumps (ix iy iz, triclinic box bounds): positions unwrapped through the
    tilted box, its rate from consecutive boxes, remap v recognised from the data (velocity rate: the first
    frame has no box rate yet and is left out of the check)."""
    p = reftri_cli("dumps", hooked["dumps"], "--out", tmp_path / "o", "--rate", rate, "--timestep", "2e-6", *COMMON)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    _check_shear(tmp_path / "o" / "stats.csv", skip_first=rate == "velocity")
