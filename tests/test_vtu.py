"""VTU/PVD output: atomic writes, round trip with pyvista and with ParaView's own pvpython."""

import numpy as np
import pytest

import reftri
from reftri.io.schema import stats_row
from reftri.io.sinks import run_folder_tracker
from reftri.io.vtu import read_pvd
from conftest import PVPYTHON, packing, pvpython_read_last

ARRAYS_2D = ["L", "D", "W", "tr_L", "gdot_max", "theta", "quality", "flag", "int_tr_L", "int_D", "gamma_max"]


def make_run(tmp_path, d=2, steps=3):
    x, r = packing(1500 if d == 2 else 2000, d)
    rng = np.random.default_rng(0)
    L0 = rng.normal(size=(d, d)) * 0.01
    ids = np.arange(len(x)) + 1
    tr = run_folder_tracker(edge_length=4.0, count=300, mode="persistent", out=tmp_path, seed=1)
    for k in range(steps):
        xk = x + (x @ L0.T) * k
        v = x @ L0.T + rng.normal(0, 1e-3, x.shape)
        res = tr.step(reftri.Frame(ids, xk, v, r, time=float(k), step=k))
    tr.close()
    return res


@pytest.mark.parametrize("d", [2, 3])
def test_pyvista_round_trip(tmp_path, d):
    import pyvista as pv

    res = make_run(tmp_path, d)
    reader = pv.get_reader(tmp_path / "reftri.pvd")
    assert list(reader.time_values) == [0.0, 1.0, 2.0]
    reader.set_active_time_point(2)
    last = reader.read()[0]
    assert isinstance(pv.read(tmp_path / "reftri.pvd"), pv.MultiBlock)
    assert last.n_cells == len(res.simplex_ids) and last.n_points == len(res.point_ids)
    ct = pv.CellType.TRIANGLE if d == 2 else pv.CellType.TETRA
    assert set(np.unique(last.celltypes)) == {ct}
    np.testing.assert_array_equal(last.point_data["id"], res.point_ids)
    assert last.point_data["velocity"].shape == (last.n_points, 3)
    L = last.cell_data["L"].reshape(-1, 3, 3)
    np.testing.assert_array_equal(L[:, :d, :d], res.fields.L)
    np.testing.assert_array_equal(last.cell_data["gdot_max"], res.fields.gdot_max)
    np.testing.assert_array_equal(last.cell_data["int_tr_L"], res.integrals["int_tr_L"])
    names = set(last.cell_data.keys())
    for a in ["L", "D", "W", "tr_L", "gdot_max", "quality", "flag", "plane_normal", "int_tr_L", "gamma_max"]:
        assert a in names
    if d == 2:
        np.testing.assert_array_equal(last.cell_data["theta"], res.fields.theta)
    # the cell connectivity points at the right particles
    cells = last.cells_dict[ct]
    np.testing.assert_array_equal(last.point_data["id"][cells], res.simplex_ids)


@pytest.mark.parametrize("d", [2, 3])
def test_raw_and_meshio_vtu_hold_the_same_arrays(tmp_path, d):
    """The raw appended writer (default) and meshio's zlib writer give the same arrays to pyvista and meshio."""
    import meshio
    import pyvista as pv

    from reftri.io.vtu import write_vtu

    rng = np.random.default_rng(3)
    n, m = 50, 40
    pts, cells = rng.random((n, d)), rng.integers(0, n, (m, d + 1))
    point_data = {"id": np.arange(n, dtype=np.int64) + 7, "radius": rng.random(n), "velocity": rng.random((n, d)),
                  "excluded": rng.random(n) > 0.5}
    cell_data = {"L": rng.random((m, d, d)), "flag": rng.integers(0, 8, m).astype(np.uint8),
                 "f32": rng.random(m).astype(np.float32), "i32": rng.integers(-5, 5, m).astype(np.int32)}
    for comp in (None, "zlib"):
        path = tmp_path / f"t_{comp}.vtu"
        write_vtu(path, pts, cells, point_data, cell_data, compression=comp)
        g = pv.read(path)
        assert g.n_points == n and g.n_cells == m
        np.testing.assert_array_equal(g.points[:, :d], pts)
        np.testing.assert_array_equal(g.cells_dict[pv.CellType.TRIANGLE if d == 2 else pv.CellType.TETRA], cells)
        np.testing.assert_array_equal(g.point_data["id"], point_data["id"])
        np.testing.assert_array_equal(g.point_data["velocity"][:, :d], point_data["velocity"])
        np.testing.assert_array_equal(g.point_data["excluded"], point_data["excluded"].astype(np.int8))
        np.testing.assert_array_equal(g.cell_data["L"].reshape(m, 3, 3)[:, :d, :d], cell_data["L"])
        for k in ("flag", "f32", "i32"):
            assert g.cell_data[k].dtype == cell_data[k].dtype
            np.testing.assert_array_equal(g.cell_data[k], cell_data[k])
        mm = meshio.read(path)
        assert np.asarray(mm.point_data["radius"]).shape == (n,)  # scalars come back as (N,), not (N, 1)
        np.testing.assert_array_equal(mm.cell_data["f32"][0], cell_data["f32"])


def test_interrupted_write_leaves_valid_files(tmp_path, monkeypatch):
    """A crash in the middle of a VTU write leaves the earlier steps and a PVD listing only complete files."""
    import pyvista as pv

    import reftri.io.vtu as vtu

    x, r = packing(1500, 2)
    tr = run_folder_tracker(edge_length=4.0, count=100, out=tmp_path, seed=2)
    for k in range(2):  # two complete steps
        tr.step(reftri.Frame(np.arange(len(x)) + 1, x, np.zeros_like(x), r, time=float(k), step=k))
    real = vtu._raw_vtu_chunks

    def broken(*a, **k):
        chunks = real(*a, **k)
        yield chunks[0]  # the XML header and the first array reach the file, then the run is interrupted
        yield chunks[1]
        raise KeyboardInterrupt

    monkeypatch.setattr(vtu, "_raw_vtu_chunks", broken)
    with pytest.raises(KeyboardInterrupt):
        tr.step(reftri.Frame(np.arange(len(x)) + 1, x, np.zeros_like(x), r, time=9.0, step=99))
    monkeypatch.setattr(vtu, "_raw_vtu_chunks", real)
    entries = read_pvd(tmp_path / "reftri.pvd")
    assert len(entries) == 2
    for _, p in entries:
        assert pv.read(p).n_cells > 0
    assert not (tmp_path / "reftri_000000099.vtu").exists()
    assert not list(tmp_path.glob(".reftri_000000099.vtu.tmp*"))  # and the half-written temporary file is removed


@pytest.mark.paraview
def test_pvpython_reads_same_arrays(tmp_path):
    if PVPYTHON is None:
        pytest.skip("ParaView's pvpython is not installed (Debian package paraview)")
    import pyvista as pv

    make_run(tmp_path, 2)
    got = pvpython_read_last(tmp_path / "reftri.pvd", tmp_path)
    assert got["times"] == [0.0, 1.0, 2.0]
    last = pv.read(read_pvd(tmp_path / "reftri.pvd")[-1][1])
    assert got["n_cells"] == last.n_cells
    for name in ARRAYS_2D:
        np.testing.assert_array_equal(np.asarray(got["cell"][name], dtype=float).reshape(last.cell_data[name].shape),
                                      last.cell_data[name], err_msg=name)
    np.testing.assert_array_equal(np.asarray(got["point"]["id"]), last.point_data["id"])
