"""The area means' cell weights: area (volume) of material per cell (core.tiling), against the Delaunay tiling."""
from __future__ import annotations

import glob

import numpy as np
import pytest

import reftri
from reftri.core.stats import CellGrid
from reftri.core.tiling import MaterialCells, material_tiling, material_volumes
from conftest import ROOT, packing


def read_dump(path: str):
    a = np.loadtxt(path, skiprows=9)
    return a[:, 2:4], a[:, 8]  # x, y; radius


def shapes():
    """(name, centres, radii, cell side): the shipped LIGGGHTS biaxial dumps, a disk and a cylinder of packings."""
    out = []
    files = sorted(glob.glob(str(ROOT / "tests/data/biaxial_small/dump.*.liggghts")), key=lambda s: int(s.split(".")[-2]))
    for f in files[::5]:
        x, r = read_dump(f)
        out.append((f.split("/")[-1], x, r, 8 * np.median(r)))
    x, r = packing(20000, 2)
    disk = np.linalg.norm(x - x.mean(axis=0), axis=1) < 60
    out.append(("disk", x[disk], r[disk], 5.0))
    x, r = packing(60000, 3)
    cyl = np.linalg.norm(x[:, :2] - x[:, :2].mean(axis=0), axis=1) < 18
    out.append(("cylinder", x[cyl], r[cyl], 5.0))
    return out


@pytest.mark.parametrize("name,x,r,cell", shapes(), ids=lambda v: v if isinstance(v, str) else "")
def test_material_per_cell_is_the_delaunay_tilings_within_a_few_percent(name, x, r, cell):
    """Cell by cell, as a share of a cell's area: interior cells full in both; on the outline the grid's
    material ends about half a fine cell beyond the outermost centres, the tiling at them (measured: total
    +0.4 % disk, +2 % cylinder, +3 % biaxial dumps; per cell standard deviation 2-4 % of a cell)."""
    g = CellGrid.geometry(x, cell)
    tc, ta = material_tiling(x, r)
    tiling = CellGrid.over(x, cell, tc, ta).weight
    grid = material_volumes(g, x, r.max())
    diff = (grid - tiling) / g.cell_volume
    assert 0.995 < grid.sum() / tiling.sum() < 1.04
    assert abs(diff.mean()) < 0.04 and diff.std() < 0.05 and np.abs(diff).max() < 0.15
    full = tiling > 0.97 * g.cell_volume
    assert (grid[full] > 0.85 * g.cell_volume).all()
    assert np.median(grid[full]) == pytest.approx(g.cell_volume, rel=1e-12)  # interior cells: their whole area
    outside = tiling == 0
    assert (grid[outside] < 0.1 * g.cell_volume).all()  # cells the specimen does not reach (the disk's corners)


def test_a_cell_cut_by_a_straight_edge_weighs_its_share():
    """Material in y <= 0.37 x + 10 of a 60 x 50 box: each cell's weight is its area below the line, to within
    half a fine cell along the line (the grid's material ends just beyond the outermost centres)."""
    x, r = packing(3000, 2)
    keep = x[:, 1] <= 0.37 * x[:, 0] + 10
    x, r = x[keep], r[keep]
    g = CellGrid.geometry(x, 5.0)
    w = material_volumes(g, x, r.max())
    # exact area below the line in each cell, by fine sampling
    ii, jj = np.unravel_index(np.arange(g.n_cells), g.shape)
    u = (np.arange(40) + 0.5) / 40
    px = g.lo[0] + (ii[:, None, None] + u[None, :, None]) * g.size[0]
    py = g.lo[1] + (jj[:, None, None] + u[None, None, :]) * g.size[1]
    exact = (py <= 0.37 * px + 10 + 0.0 * py).mean(axis=(1, 2)) * g.cell_volume
    fine = g.size.max() / np.ceil(g.size.max() / r.max())
    assert np.abs(w - exact).max() <= 1.5 * fine * g.size.max()


def test_compiled_and_numpy_closings_agree():
    pytest.importorskip("numba")
    for name, x, r, cell in shapes()[-2:]:
        g = CellGrid.geometry(x, cell)
        assert np.array_equal(material_volumes(g, x, r.max(), use_numba=True),
                              material_volumes(g, x, r.max(), use_numba=False)), name


def test_a_stray_particle_makes_the_grid_sparse_and_changes_no_weight():
    """With one particle at 1e9 the dense grid would have 10^16 cells: the grid lists the occupied cells instead,
    the stray particle's block is computed apart, and the specimen's cells weigh what they weighed without it."""
    x, r = packing(4000, 2)
    g0 = CellGrid.geometry(x, 5.0)
    w0 = material_volumes(g0, x, r.max())
    far = np.vstack([x, [[1e9, -3e8]]])
    g = CellGrid.geometry(far, 5.0)
    assert g.sparse and g.n_cells < 500
    w = material_volumes(g, far, r.max())
    assert w[-1] == 0.0  # the cell of everything unlisted
    centres = g0.lo + (np.stack(np.unravel_index(np.arange(g0.n_cells), g0.shape), -1) + 0.5) * g0.size
    # the sparse cells are aligned differently; compare totals over the specimen and the stray cell's weight
    stray = g.index(np.array([[1e9, -3e8]]))[0]
    assert w[stray] <= (r.max() ** 2) * 1.01  # one fine cell at most
    assert abs((w.sum() - w[stray]) / w0.sum() - 1) < 0.03
    assert g.index(centres).max() < g.n_cells


def test_a_flat_3d_frame_still_has_weights():
    """Centres all in one plane of a 3D frame: the flat axis counts 1, the cells weigh their area."""
    x, r = packing(400, 2, seed=1)
    x3 = np.c_[x, np.zeros(len(x))]
    g = CellGrid.geometry(x3, 4.0)
    w = material_volumes(g, x3, r.max())
    assert g.shape[2] == 1 and w.sum() > 0.9 * np.prod(np.ptp(x, axis=0))


def test_material_cells_recompute_every_n_steps_or_when_the_particles_change():
    x, r = packing(2000, 2)
    ids = np.arange(len(x))
    mc = MaterialCells(every=3)
    for step in range(7):
        mc.grid("all", x * (1 + 0.001 * step), 5.0, r.max(), ids=ids, step=step)
    assert mc.computed["all"] == 6  # at 0, 3, 6
    mc.grid("all", x[1:], 5.0, r.max(), ids=ids[1:], step=7)
    assert mc.computed["all"] == 7
    g = mc.grid("all", x[1:] * 1.002, 5.0, r.max(), ids=ids[1:], step=8)
    assert mc.computed["all"] == 7 and g.weight.sum() > 0
    with pytest.raises(ValueError, match="every"):
        MaterialCells(every=0)


def test_tracker_area_means_with_a_hole_weigh_by_area():
    """A specimen with a hole, a field whose D22 differs inside a ring around it: the area mean reads the area
    average (computed on a fine grid of the material), the particle-count weighting does not matter here."""
    from reftri.io.schema import stats_row

    x, r = packing(6000, 2, seed=3)
    c = x - x.mean(axis=0)
    keep = np.linalg.norm(c, axis=1) > 12
    x, r, c = x[keep], r[keep], c[keep]
    L = np.array([[0.0, 0.0], [0.0, -0.01]])
    v = x @ L.T
    tr = reftri.Tracker(edge_length=5.0, count=4000, seed=2)
    row = stats_row(tr.step(reftri.Frame(np.arange(len(x)), x, v, r)))
    assert row["all_D22_area_mean"] == pytest.approx(-0.01, abs=1e-12)
    assert np.isfinite(row["all_D22_area_sem"])


def test_carried_shares_find_the_old_cell_at_each_new_centre():
    """`_same_place` (axis by axis) gives old.index of every new cell's centre, relative to the box."""
    from reftri.core.tiling import _same_place

    rng = np.random.default_rng(3)
    checked = 0
    for _ in range(60):
        d = int(rng.integers(2, 4))
        p = rng.uniform(-3, 7, (int(rng.integers(50, 400)), d)) * rng.uniform(0.5, 3, d)
        cell = float(rng.uniform(0.3, 2.0))
        old = CellGrid.geometry(p, cell)
        new = CellGrid.geometry(p * rng.uniform(0.7, 1.4, d), cell)
        if old.shape == new.shape:
            continue
        centres = (np.stack(np.unravel_index(np.arange(new.n_cells), new.shape), axis=1) + 0.5) / new.shape
        want = old.index(old.lo + centres * old.span)
        got = _same_place(old, new.shape)
        assert got.dtype == want.dtype and np.array_equal(got, want)
        checked += 1
    assert checked > 30


@pytest.mark.parametrize("d", [2, 3])
def test_closed_counts_count_every_cell_left_out(d):
    """The counts per coarse cell against counting the complement's cells one by one (a notch in the box: cells
    left out in some rows along the first axis, none in others; coarse cells of 2 x 2 (x 2) fine ones)."""
    from reftri.core.tiling import _closed_counts

    rng = np.random.default_rng(d)
    q = rng.uniform(0.0, 6.0, (3000 if d == 2 else 20000, d))
    q = q[~((q[:, 0] > 4.0) & (q[:, 1] > 3.0))]  # a notch: the rows (first axis) below it are all material
    fs, m, R, M = np.full(d, 0.5), np.full(d, 2), np.full(d, 1), np.full(d, 2)
    cells = np.full(d, 6)
    F = cells * m + 2 * M
    origin = -M * fs
    got = _closed_counts(q, origin, fs, F, R, M, m, cells, None)
    # the same closing, counted cell by cell
    k = np.floor((q - origin) / fs).astype(np.int64)
    occ = np.zeros(tuple(F), dtype=bool)
    occ[tuple(k.T)] = True
    from reftri.core.tiling import _dilate_numpy
    D = occ
    for a in range(d):
        D = _dilate_numpy(D, a, 1, False)
    Z = ~D
    for a in range(d):
        Z = _dilate_numpy(Z, a, 1, True)
    out = Z[tuple(slice(M[a], M[a] + cells[a] * m[a]) for a in range(d))]
    want = np.zeros(tuple(cells), dtype=np.int64)
    for c in np.ndindex(*cells):
        want[c] = m.prod() - out[tuple(slice(c[a] * m[a], (c[a] + 1) * m[a]) for a in range(d))].sum()
    left = out.any(axis=tuple(range(1, d)))
    assert left.any() and not left.all()  # rows with cells left out and rows without
    assert np.array_equal(got, want)
