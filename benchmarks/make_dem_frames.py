"""Make the DEM frames that `reftri bench` runs by default (plugin/reftri/analysis/data/dem_*.npz).

Two frames of each shipped scene, late in the loading (the 2D biaxial test in its shear band, the 3D triaxial
past its peak), saved as `reftri.analysis.cases.dem_frames` reads them: ids, x0, x1, radii, dt, D22_bc (the
boundary estimate at the midpoint of the two frames), nothing else. How they were made
(YADE 2023.02a here, a few minutes each):

    yade -n -j1 -x yade_scripts/biaxial.py --strain 0.12 --outputs 24 --save-positions --no-reftri \
         --out RUN2D --quiet
    yade -n -j1 -x yade_scripts/triaxial3d.py --n 2000 --strain 0.06 --period 400 --count 300 \
         --out RUN3D --quiet
    python benchmarks/make_dem_frames.py RUN2D RUN3D

2D: the disks of the default 1200 clumps (3600 disks; each clump's disks move rigidly) at output steps 23 and
24 (axial strain 11.5 and 12 %), from positions/step_XXXX.npz. 3D: the sphere centres of the last two VTUs of the
reftri series (ids, points; 2000 spheres at 5.7 and 6 % axial strain).
"""
from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[1] / "plugin" / "reftri" / "analysis" / "data"


def biaxial2d(run: Path, step0: int = 23, step1: int = 24) -> Path:
    a = np.load(run / "positions" / f"step_{step0:04d}.npz")
    b = np.load(run / "positions" / f"step_{step1:04d}.npz")
    assert np.array_equal(a["ids"], b["ids"])
    rows = list(csv.DictReader(open(run / "boundary.csv")))
    D22 = 0.5 * (float(rows[step0]["D22_bc"]) + float(rows[step1]["D22_bc"]))
    dt = float(b["time"] - a["time"])
    out = DATA / "dem_biaxial2d.npz"
    np.savez_compressed(out, ids=a["ids"].astype(np.int32), x0=a["x"], x1=b["x"], radii=a["radii"], dt=dt,
                        D22_bc=D22)
    return out


def rows_of(all_ids: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """Row of each of `ids` in `all_ids`."""
    order = np.argsort(all_ids)
    return order[np.searchsorted(all_ids[order], ids)]


def triaxial3d(run: Path) -> Path:
    import meshio

    from reftri.io.vtu import read_pvd

    entries = read_pvd(run / "reftri.pvd")
    (t0, f0), (t1, f1) = entries[-2], entries[-1]
    m0, m1 = meshio.read(f0), meshio.read(f1)
    i0 = np.asarray(m0.point_data["id"]).astype(np.int64)
    i1 = np.asarray(m1.point_data["id"]).astype(np.int64)
    ids = np.intersect1d(i0, i1)
    k0, k1 = rows_of(i0, ids), rows_of(i1, ids)
    x0, x1, r = m0.points[k0], m1.points[k1], np.asarray(m0.point_data["radius"])[k0]
    rows = list(csv.DictReader(open(run / "boundary.csv")))
    near = lambda t: min(rows, key=lambda rw: abs(float(rw["time"]) - t))  # noqa: E731
    D22 = 0.5 * (float(near(t0)["D22_bc"]) + float(near(t1)["D22_bc"]))
    dt = float(t1 - t0)
    out = DATA / "dem_triaxial3d.npz"
    np.savez_compressed(out, ids=ids.astype(np.int32), x0=x0, x1=x1, radii=r, dt=dt, D22_bc=D22)
    return out


if __name__ == "__main__":
    for p in (biaxial2d(Path(sys.argv[1])), triaxial3d(Path(sys.argv[2]))):
        d = np.load(p)
        print(p, f"{p.stat().st_size / 1024:.0f} kB", {k: d[k].shape for k in d.files})
