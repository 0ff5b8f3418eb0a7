"""LIGGGHTS under mpirun and periodic cells, on real LIGGGHTS 3.8.0 (Open MPI 4.1, mpi4py).

- The frame gathered from 1 and from 2 ranks (and from the serial child process) on the same state is the
  same after sorting by id: ids, unwrapped positions (image flags through the box), velocities, radii,
  contact counts; and the unwrapped positions are LIGGGHTS' own ``xu yu`` to the last bit.
- biaxial_small.in under ``mpirun -np 2`` writes a valid run folder that ``reftri validate`` reads.
- An input error under mpirun is reported with the line and LIGGGHTS' message; summary.json records it.
- Periodic cells: particles crossing a periodic box in rate='increment' (wrapped positions would give huge
  spurious rates), and a tilted cell: the cell is in ``frame.extra["cell"]`` as data.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from reftri.io.vtu import read_csv, read_pvd
from conftest import ROOT

INPUTS = ROOT / "liggghts_inputs"
LIGGGHTS = shutil.which("liggghts") or "/usr/bin/liggghts"
MPIRUN = shutil.which("mpirun")
pytestmark = pytest.mark.liggghts
if not Path(LIGGGHTS).exists():
    pytest.skip("LIGGGHTS is not installed (Debian package liggghts)", allow_module_level=True)
needs_mpi = pytest.mark.skipif(MPIRUN is None, reason="mpirun (openmpi-bin) is not installed")
# CI runs as root; yield_when_idle: the ranks share 2 cores with the worker and other jobs
MPI_ARGS = ["--allow-run-as-root", "--mca", "mpi_yield_when_idle", "1"]

MATERIALS = """\
pair_style gran model hertz tangential history
pair_coeff * *
fix m1 all property/global youngsModulus peratomtype 1e7
fix m2 all property/global poissonsRatio peratomtype 0.3
fix m3 all property/global coefficientRestitution peratomtypepair 1 0.5
fix m4 all property/global coefficientFriction peratomtypepair 1 0.5
"""


def reftri_cli(*args, np_=None, cwd=None, timeout=900):
    cmd = [sys.executable, "-m", "reftri", *map(str, args)]
    if np_ is not None:
        cmd = [MPIRUN, *MPI_ARGS, "-np", str(np_), *cmd]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=cwd)


def write_state(d: Path, tilt: float = 0.0) -> Path:
    """A fixed state as a data file (ids, positions, diameters, image flags, velocities given, so that it
    does not depend on the domain decomposition as create_atoms' ids and random() do): 600 spheres on a
    lattice, periodic in x and y (tilted by `tilt` in xy), some overlapping; and an input that reads it,
    dumps its own unwrapped positions and contact counts, and ends with `run 0`."""
    nx, ny, a = 30, 20, 0.001
    lx, ly = nx * a, ny * a
    ids = np.arange(1, nx * ny + 1)
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    y = (j.ravel() + 0.5) * a
    x = (i.ravel() + 0.5) * a + tilt * y / ly
    dia = 0.0008 + 0.0004 * (0.5 + 0.5 * np.sin(ids * 12.9898))
    img = np.zeros((ids.size, 3), int)
    img[:200] = (1, -1, 0)
    img[200:300] = (-2, 3, 0)
    v = np.c_[0.01 * np.sin(ids * 78.233), 0.01 * np.cos(ids * 37.719)]
    rows = [f"{k} 1 {dia[n]:.17g} 2500 {x[n]:.17g} {y[n]:.17g} 0 {img[n, 0]} {img[n, 1]} {img[n, 2]}"
            for n, k in enumerate(ids)]
    vel = [f"{k} {v[n, 0]:.17g} {v[n, 1]:.17g} 0 0 0 0" for n, k in enumerate(ids)]
    np.savez(d / "state.npz", x=x, y=y, img=img, lx=lx, ly=ly)
    (d / "state.data").write_text(
        f"reftri test state\n\n{ids.size} atoms\n1 atom types\n\n0 {lx:.17g} xlo xhi\n0 {ly:.17g} ylo yhi\n"
        f"-0.001 0.001 zlo zhi\n" + (f"{tilt:.17g} 0 0 xy xz yz\n" if tilt else "")
        + "\nAtoms\n\n" + "\n".join(rows) + "\n\nVelocities\n\n" + "\n".join(vel) + "\n")
    inp = d / "in.state"
    inp.write_text(f"""atom_style granular
atom_modify map array
boundary p p f
newton off
communicate single vel yes
units si
read_data state.data
neighbor 0.0003 bin
neigh_modify delay 0
{MATERIALS}timestep 1e-7
fix integr all nve/sphere
compute cc all contact/atom
dump d all custom 1 dump.*.txt id xu yu zu vx vy vz radius c_cc
dump_modify d format "%d %.17g %.17g %.17g %.17g %.17g %.17g %.17g %g" sort id
run 0
""")
    return inp


def point_arrays(run_dir: Path):
    import pyvista as pv

    entries = read_pvd(run_dir / "reftri.pvd")
    assert len(entries) == 1
    m = pv.read(entries[0][1])
    # the box is periodic in x and y: the particles come first, then the image copies the simplices use
    # (which depend on the random sample)
    k = len(np.unique(m.point_data["id"]))
    return {"id": m.point_data["id"][:k], "x": m.points[:k], "v": m.point_data["velocity"][:k],
            "radius": m.point_data["radius"][:k], "coordination": m.point_data["coordination"][:k]}


@needs_mpi
def test_frame_gathered_from_1_and_2_ranks_is_the_same(tmp_path):
    inp = write_state(tmp_path)
    frames = {}
    for label, np_, more in (("child", None, ()), ("np1", 1, ()), ("np2", 2, ()),
                             ("input's compute", None, ("--coordination-compute", "cc"))):
        out = tmp_path / label.replace(" ", "_").replace("'", "")
        p = reftri_cli("liggghts", inp, "--out", out, "--count", 50, *more, np_=np_)
        assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
        frames[label] = point_arrays(out)
        assert json.loads((out / "summary.json").read_text())["mpi_ranks"] == (np_ or 1)
    for label in ("np1", "np2", "input's compute"):
        for name, a in frames["child"].items():
            assert np.array_equal(a, frames[label][name]), (label, name)
    dump = np.loadtxt(tmp_path / "dump.0.txt", skiprows=9)  # written by the last run (np2)
    f = frames["np2"]
    assert np.array_equal(f["id"], dump[:, 0].astype(int))
    assert np.array_equal(f["x"][:, :2], dump[:, 1:3])  # unwrapped through the image flags, bit for bit
    assert np.array_equal(f["v"][:, :2], dump[:, 4:6])
    assert np.array_equal(f["coordination"], dump[:, 8].astype(int))
    assert len(np.unique(f["coordination"])) >= 3
    assert f["x"][:200, 0].min() > 0.03 and f["x"][200:300, 1].min() > 0.06  # images +1 in x, +3 in y


def test_tilted_cell_unwrapped_and_given_as_data(tmp_path):
    """A triclinic cell: the library's state (image flags, box, tilt) unwrapped through the tilt equals
    LIGGGHTS' own dump xu yu, and `cell()` (frame.extra['cell']) holds the box, the tilts and the
    periodicity. The run's set-up on this cell reads uninitialised heap memory (LIGGGHTS 3.8.0,
    AtomVecSphere::pack_border_vel): through the library it dies in most runs unless the child's allocations
    are zeroed (liggghts_lib)."""
    import pyvista as pv
    import textwrap

    inp = write_state(tmp_path, tilt=0.004)
    p = reftri_cli("liggghts", inp, "--out", tmp_path / "run", "--count", 50)
    assert p.returncode == 0, p.stderr[-3000:]
    mesh = pv.read(read_pvd(tmp_path / "run" / "reftri.pvd")[0][1])
    dump = np.loadtxt(tmp_path / "dump.0.txt", skiprows=9)  # written by that run: the same state
    k = len(dump)  # the particles, then the image copies the simplices across the periodic faces use
    assert np.array_equal(mesh.point_data["id"][:k], dump[:, 0].astype(int))
    assert np.array_equal(mesh.points[:k, :2], dump[:, 1:3])  # unwrapped through the tilt as LIGGGHTS does
    assert np.array_equal(mesh.point_data["coordination"][:k], dump[:, 8].astype(int))
    copies = mesh.point_data["id"][k:]
    assert copies.size and np.isin(copies, dump[:, 0]).all()
    st = np.load(tmp_path / "state.npz")
    H = np.array([[float(st["lx"]), 0.004], [0.0, float(st["ly"])]])  # the cell vectors a, b as columns
    n = (mesh.points[k:, :2] - mesh.points[copies - 1, :2]) @ np.linalg.inv(H).T  # (ids are 1..N in order)
    assert np.abs(n - np.round(n)).max() < 1e-9 and np.abs(n).max() >= 1  # copies are off by cell vectors
    setup = inp.read_text().split("neighbor")[0]  # up to read_data: no run
    script = textwrap.dedent(f"""
        import json, os, numpy as np
        from reftri.sim.liggghts_lib import LiggghtsProcess, unpack_state, unwrap

        def main():
            os.chdir({str(tmp_path)!r})
            with LiggghtsProcess(screen="screen.txt", log="log.txt") as s:
                for line in {setup.splitlines()!r}:
                    s.command(line)
                cell = s.cell()
                st = unpack_state(s.gather_state())
            np.save("xu.npy", unwrap(st["x"], st["image"], cell)); np.save("ids.npy", st["id"])
            print("CELL" + json.dumps(cell))

        if __name__ == "__main__":
            main()
        """)
    (tmp_path / "source.py").write_text(script)
    p = subprocess.run([sys.executable, str(tmp_path / "source.py")], capture_output=True, text=True, timeout=300,
                       env=dict(os.environ, PYTHONPATH=str(ROOT / "plugin")))
    assert p.returncode == 0, p.stderr[-3000:]
    cell = json.loads(p.stdout.split("CELL", 1)[1])
    assert cell["xy"] == 0.004 and cell["xz"] == 0.0 and cell["yz"] == 0.0
    assert (cell["xlo"], cell["xhi"], cell["ylo"], cell["yhi"]) == (0.0, 0.03, 0.0, 0.02)
    assert (cell["periodic_x"], cell["periodic_y"], cell["periodic_z"]) == (True, True, False)
    xu, ids = np.load(tmp_path / "xu.npy"), np.load(tmp_path / "ids.npy")
    st = np.load(tmp_path / "state.npz")
    img = st["img"]
    expect_x = st["x"] + img[:, 0] * st["lx"]
    expect_x += img[:, 1] * 0.004
    expect_y = st["y"] + img[:, 1] * st["ly"]
    assert np.array_equal(ids, np.arange(1, 601))
    # read_data (and a run's set-up) map triclinic positions to box coordinates and back (x -> lamda -> x),
    # which moves some by one unit in the last place
    np.testing.assert_allclose(xu[:, 0], expect_x, rtol=0, atol=3e-17)
    np.testing.assert_allclose(xu[:, 1], expect_y, rtol=0, atol=3e-17)
    assert np.abs(xu[:300, 0] - st["x"][:300]).min() > 0.02  # the images did count
    assert np.array_equal(ids, dump[:, 0].astype(int))  # LIGGGHTS' own xu yu zu after its run's set-up
    np.testing.assert_allclose(xu, dump[:, 1:4], rtol=0, atol=3e-17)


def test_unwrap_through_the_cell_vectors():
    """x + ix a + iy b + iz c with a = (lx, 0, 0), b = (xy, ly, 0), c = (xz, yz, lz); images decoded."""
    from reftri.sim.liggghts_lib import decode_image, unwrap

    cell = {"xlo": -1.0, "xhi": 3.0, "ylo": 0.0, "yhi": 2.0, "zlo": 0.0, "zhi": 1.0, "xy": 0.5, "xz": -0.25,
            "yz": 0.125}
    x = np.array([[0.5, 0.5, 0.5], [1.0, 1.5, 0.25]])
    img = np.array([[1, -2, 3], [0, 0, 0]])
    xu = unwrap(x, img, cell)
    assert np.array_equal(xu[0], [0.5 + 4 - 1.0 - 0.75, 0.5 - 4 + 0.375, 0.5 + 3]) and np.array_equal(xu[1], x[1])
    packed = (img[:, 0] + 512) | ((img[:, 1] + 512) << 10) | ((img[:, 2] + 512) << 20)
    assert np.array_equal(decode_image(packed.astype(float)), img)


PERIODIC = """atom_style granular
atom_modify map array
boundary p p p
newton off
communicate single vel yes
units si
region domain block 0 0.1 0 0.1 0 0.1 units box
create_box 1 domain
neighbor 0.002 bin
neigh_modify delay 0 every 1 check yes
""" + MATERIALS + """timestep 0.00001
region fill block 0.01 0.09 0.01 0.09 0.01 0.09 units box
lattice sc 0.02
create_atoms 1 region fill
set group all diameter 0.004 density 2500
velocity all set 5.0 -6.0 8.0 units box
fix integr all nve/sphere
dump d1 all custom 100 dump.*.txt id xu yu zu ix iy iz
dump_modify d1 format "%d %.17g %.17g %.17g %d %d %d" sort id
run 1500
"""


def test_periodic_increment_mode_uses_unwrapped_positions(tmp_path):
    """64 spheres moving together through a periodic box (tests/data/dumps/in.periodic): in rate='increment'
    the central difference of unwrapped positions is the rigid translation, L = 0 to rounding; the wrapped
    positions would jump by a box length at every crossing; simplices across the periodic faces (joining image
    copies, written after the particles) read the same. The VTU points are LIGGGHTS' xu yu zu."""
    import pyvista as pv

    (tmp_path / "in.periodic").write_text(PERIODIC)
    out = tmp_path / "run"
    p = reftri_cli("liggghts", tmp_path / "in.periodic", "--out", out, "--rate", "increment", "--every", 100,
                   "--count", 300, "--edge-length", 0.045, "--keep-rattlers", "--seed", 1)
    assert p.returncode == 0, p.stderr[-3000:]
    c = read_csv(out / "stats.csv")
    assert len(c["step"]) == 15 and np.all(c["n_simplices"] > 100)
    for q in ("D11", "D22", "D12", "W12", "tr_L", "gdot_max"):
        assert np.nanmax(np.abs(c[f"all_{q}_mean"])) < 1e-9, q
    crossed = 0
    for _, path in read_pvd(out / "reftri.pvd"):
        step = int(path.stem.split("_")[-1])
        d = np.loadtxt(tmp_path / f"dump.{step}.txt", skiprows=9)
        d2 = np.loadtxt(tmp_path / f"dump.{step - 100}.txt", skiprows=9)
        mesh = pv.read(path)
        k = len(d)  # the particles first, then the image copies that simplices across the faces use
        np.testing.assert_array_equal(mesh.point_data["id"][:k], d[:, 0].astype(int))
        assert np.isin(mesh.point_data["id"][k:], d[:, 0]).all()
        # increment mode: the VTU holds the midpoint positions of the two frames
        np.testing.assert_allclose(mesh.points[:k], 0.5 * (d[:, 1:4] + d2[:, 1:4]), rtol=0, atol=1e-15)
        crossed = max(crossed, int(np.abs(d[:, 4:7]).max()))
    assert crossed >= 1  # particles did cross the periodic boundaries


@needs_mpi
@pytest.mark.slow
def test_biaxial_small_on_two_ranks_valid_output_and_validation(tmp_path):
    import pyvista as pv

    out = tmp_path / "np2"
    p = reftri_cli("liggghts", INPUTS / "biaxial_small.in", "--out", out, "--var", "dumpdir", out / "dumps",
                   "--count", 600, "--middle", "0.5", "1.0", "--seed", 3, np_=2)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
    assert "2 ranks" in p.stderr
    entries = read_pvd(out / "reftri.pvd")
    assert len(entries) == 11
    for _, path in entries:
        mesh = pv.read(path)
        assert mesh.n_points == 288 and set(np.unique(mesh.celltypes)) == {pv.CellType.TRIANGLE}
        assert np.isfinite(mesh.cell_data["gdot_max"]).all()
    c = read_csv(out / "stats.csv")
    assert len(c["step"]) == 11 and np.all(c["n_simplices"] == 600)
    sel = c["axial_strain"] > 0.01
    r = c["middle_D22_mean"][sel] / c["D22_bc"][sel]
    assert abs(np.median(r) - 1) < 0.10, r
    v = subprocess.run([sys.executable, "-m", "reftri", "validate", str(out)], capture_output=True, text=True,
                       timeout=300)
    assert "median middle-D22 / D22_bc" in v.stdout, v.stdout + v.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["mpi_ranks"] == 2 and s["n_steps"] == 11
    # every rank's CPU over the hooked run: LIGGGHTS' runs, the snapshots within the total
    (acc,) = s["hooked_run_cpu"]
    assert acc["ordinal"] == s["hooked_runs"][0] and len(acc["ranks"]) == 2
    for r in acc["ranks"]:
        assert 0 < r["snapshot"] < r["total"] and 0 < r["run"] < r["total"]
        assert r["run"] + r["snapshot"] <= r["total"] + 1e-6
    assert 0 < s["hook_cpu_seconds"] and s["read_cpu_seconds"] <= s["hook_cpu_seconds"]


@needs_mpi
def test_input_error_under_mpirun_is_reported(tmp_path):
    inp = write_state(tmp_path)
    text = inp.read_text().replace("compute cc all contact/atom", "compute cc all no_such_compute_style")
    inp.write_text(text)
    p = reftri_cli("liggghts", inp, "--out", tmp_path / "o", np_=2)
    assert p.returncode != 0
    assert f"{inp}:" in p.stderr and "ERROR" in p.stderr and "no_such_compute_style" in p.stderr
    assert "Traceback" not in p.stderr and "Segmentation" not in p.stderr
    assert "LIGGGHTS failed" in json.loads((tmp_path / "o" / "summary.json").read_text())["error"]
