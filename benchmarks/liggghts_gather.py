"""Gathering a frame from LIGGGHTS ranks: lammps_gather_atoms against local arrays + one MPI_Gatherv.

    mpirun --allow-run-as-root -np 2 .venv/bin/python benchmarks/liggghts_gather.py [--n 3000 45000 300000]

For each N, a lattice of N granular spheres is run 20 steps (particles spread over the ranks, neighbour lists
built), then the two routes gather what a reftri frame needs onto rank 0, alternating A B B A, `--repeat`
times; the figures are medians of the wall time on rank 0 (every rank synchronised first):

- gather_atoms: ``lammps_gather_atoms`` for x, v (3 doubles), radius (1) and image (1 int): one collective
  each, in which every rank fills a zeroed N-row buffer with its own particles and ``MPI_Allreduce`` sums it,
  so every rank ends up with the whole system. It needs consecutive ids 1..N and reaches only atom fields
  (the contact counts of a compute are out of its reach);
- local+Gatherv (reftri's): each rank packs id, x, v, radius, image flags and the contact count into one
  (10, n_local) float64 array (``Liggghts.local_state``), rank 0 receives all with one ``MPI_Gatherv`` and
  orders them by id (`unpack_state`: any ids, so deleted and inserted particles are fine). Timed with the contact counts
  (``compute contact/atom``, evaluated on the spot) and without them (the same fields as gather_atoms).

Printed: ms per gather, and the bytes every rank receives. Run it with -np 1 too for the serial figures.
"""
from __future__ import annotations

import argparse
import ctypes
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "plugin"))

from mpi4py import MPI  # noqa: E402

from reftri.sim.liggghts_lib import Liggghts, unpack_state  # noqa: E402
from reftri.sim.liggghts_mpi import _gather_columns  # noqa: E402

INPUT = """atom_style granular
atom_modify map array
boundary f f f
newton off
communicate single vel yes
units si
region box block 0 {lx} 0 {ly} 0 {lz} units box
create_box 1 box
neighbor 0.0002 bin
neigh_modify delay 0
lattice sc 0.001
region lat block 0 {lx} 0 {ly} 0 {lz} units box
create_atoms 1 region lat
set group all diameter 0.00101 density 2500
velocity all set 0.001 0.002 0.0 units box
pair_style gran model hertz tangential history
pair_coeff * *
fix m1 all property/global youngsModulus peratomtype 1e7
fix m2 all property/global poissonsRatio peratomtype 0.3
fix m3 all property/global coefficientRestitution peratomtypepair 1 0.5
fix m4 all property/global coefficientFriction peratomtypepair 1 0.5
timestep 1e-7
fix integr all nve/sphere
compute contacts all contact/atom
thermo 1000
run 20
"""


def gather_atoms_route(lig: Liggghts, n: int) -> dict:
    lib, h = lig._lib, lig._h
    out = {}
    for name, count in (("x", 3), ("v", 3), ("radius", 1)):
        buf = np.empty(n * count, dtype=np.float64)
        lib.lammps_gather_atoms(h, name.encode(), 1, count, buf.ctypes.data_as(ctypes.c_void_p))
        out[name] = buf.reshape(n, count) if count > 1 else buf
    img = np.empty(n, dtype=np.intc)
    lib.lammps_gather_atoms(h, b"image", 0, 1, img.ctypes.data_as(ctypes.c_void_p))
    out["image"] = img
    return out


def gatherv_route(lig: Liggghts, comm, coordination: str | None) -> dict | None:
    columns = _gather_columns(lig.local_state(coordination), comm)
    if comm.Get_rank() != 0:
        return None
    return unpack_state(columns)


def timed(fn, comm) -> float:
    comm.Barrier()
    t0 = time.perf_counter()
    fn()
    comm.Barrier()
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, nargs="+", default=[3000, 45000, 300000])
    ap.add_argument("--repeat", type=int, default=15)
    args = ap.parse_args()
    comm = MPI.COMM_WORLD
    rank, size = comm.Get_rank(), comm.Get_size()
    tmp = Path(tempfile.mkdtemp(prefix="reftri_gather_")) if rank == 0 else None
    tmp = Path(comm.bcast(str(tmp) if tmp else None, root=0))
    rows = []
    for k, n_req in enumerate(args.n):
        side = int(round(n_req ** (1 / 3)))
        nx, ny, nz = side, side, max(1, int(round(n_req / side ** 2)))
        inp = tmp / f"in.gather{k}"
        if rank == 0:
            inp.write_text(INPUT.format(lx=nx * 0.001 - 1e-6, ly=ny * 0.001 - 1e-6, lz=nz * 0.001 - 1e-6))
        comm.Barrier()
        lig = Liggghts(screen=tmp / f"screen{k}.txt", log=tmp / f"log{k}.txt", comm=comm, allow_reopen=k > 0,
                       screen_to_stdout=False)
        lig.file(inp)
        n = lig.natoms()
        # the routes agree (positions, velocities, radii, images)
        a = gather_atoms_route(lig, n)
        b = gatherv_route(lig, comm, "contacts")
        if rank == 0:
            assert np.array_equal(a["x"], b["x"]) and np.array_equal(a["v"], b["v"])
            assert np.array_equal(a["radius"], b["radius"])
            mean_contacts = float(np.mean(b["coordination"]))
        t = {"gather_atoms": [], "gatherv": [], "gatherv+contacts": []}
        order = ["gather_atoms", "gatherv", "gatherv+contacts"]
        for r in range(args.repeat):
            for name in (order if r % 2 == 0 else order[::-1]):
                if name == "gather_atoms":
                    t[name].append(timed(lambda: gather_atoms_route(lig, n), comm))
                else:
                    coord = "contacts" if name.endswith("contacts") else None
                    t[name].append(timed(lambda: gatherv_route(lig, comm, coord), comm))
        lig.close()
        if rank == 0:
            rows.append((n, {k2: (1e3 * float(np.median(v)), 1e3 * float(np.min(v))) for k2, v in t.items()},
                         mean_contacts))
    if rank == 0:
        load = os.getloadavg()[0]
        print(f"gather of a reftri frame, {size} rank(s), {args.repeat} repeats (A B B A order), ms on rank 0: "
              f"median (min); load average {load:.1f} on {os.cpu_count()} cores")
        print(f"{'N':>8} | {'gather_atoms':>16} | {'local+Gatherv':>16} | {'+ contact/atom':>16} | bytes received "
              "(gather_atoms: every rank; Gatherv: rank 0)")

        def cell(v):
            return f"{v[0]:.2f} ({v[1]:.2f})"

        for n, ms, mc in rows:
            ga_bytes = n * (3 + 3 + 1) * 8 + n * 4
            gv_bytes = n * 10 * 8
            print(f"{n:>8} | {cell(ms['gather_atoms']):>16} | {cell(ms['gatherv']):>16} | "
                  f"{cell(ms['gatherv+contacts']):>16} | {ga_bytes / 1e6:.1f} MB on each of {size} / "
                  f"{gv_bytes / 1e6:.1f} MB on rank 0 only (mean contacts {mc:.2f})")
        print("gather_atoms: no contact counts (compute values are out of its reach), consecutive ids only.")


if __name__ == "__main__":
    main()
