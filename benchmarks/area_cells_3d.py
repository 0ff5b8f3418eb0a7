"""Area cells of a 3D run, paired: the run's own tetrahedra at every EVERY-th VTU step after 1 % axial strain,
the area mean with cells of 1, 1/2 and 1/3 edge (`validation3d.estimator_weights`: the Tracker's weights, here
recomputed at every step) over the exact tiling of the region (`validation3d.exact_region_means`): D11 and D33
of the whole specimen, D22 of `middle`, as `reftri validate` judges a `triaxial3d.py` run; and the share of the
material weight in cells that hold no tetrahedron (the area mean drops them and renormalizes over the occupied
cells, `stats.summarize_columns`). Prints medians over the steps.

    .venv/bin/python benchmarks/area_cells_3d.py RUN [EVERY]
"""
import json
import sys
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "plugin"))
from reftri.analysis.validation3d import _read_vtu, exact_tiling, exact_region_means, estimator_weights  # noqa: E402
from reftri.core.tiling import MaterialCells  # noqa: E402
from reftri.io import schema  # noqa: E402
from reftri.io.vtu import read_csv, read_pvd  # noqa: E402
warnings.simplefilter("ignore")
run = Path(sys.argv[1]); every = int(sys.argv[2]) if len(sys.argv) > 2 else 1
c = read_csv(run / schema.STATS_NAME); summary = json.loads((run / schema.SUMMARY_NAME).read_text())
edge = float(summary["edge_length"]); regions = schema.summary_regions(summary)
ea, _ = schema.boundary_column(c, "axial_strain"); t = c["time"]
entries = read_pvd(run / schema.PVD_NAME)
fr = (1.0, 0.5, 1 / 3)
checks = [("all", None, 0), ("middle", regions["middle"], 1), ("all", None, 2)]
rat = {(n, a, f): [] for n, _, a in checks for f in fr}; emp = {(n, f): [] for n in ("all", "middle") for f in fr}
for k in range(0, len(entries), every):
    tt, path = entries[k]; i = int(np.argmin(np.abs(t - tt)))
    if not ea[i] > 0.01:
        continue
    s = _read_vtu(path); x = s["points"]; v = s["point_data"]["velocity"][:, :3]; r = s["point_data"]["radius"]
    tet = s["tetra"]; L = s["cell_data"]["L"].reshape(len(tet), 3, 3); D = 0.5 * (L + L.transpose(0, 2, 1))
    valid = np.isfinite(D).all(axis=(1, 2))
    til = exact_tiling(x, v, r)
    ex = exact_region_means(x, v, r, {"all": None, "middle": regions["middle"]}, tiling=til)
    for name, reg, a in checks:
        for f in fr:
            rows, w = estimator_weights(x, tet, valid, reg, estimator="area", cell=f * edge, rmax=float(r.max()))
            rat[(name, a, f)].append(float(w @ D[rows, a, a]) / ex[name][a, a])
    cen = x[tet].mean(axis=1)
    for name in ("all", "middle"):
        reg = regions.get(name)
        for f in fr:
            gp = x if reg is None else x[reg.contains(x)]
            cc = cen[valid] if reg is None else cen[valid & reg.contains(cen)]
            g = MaterialCells(1).grid(name, gp, f * edge, float(r.max()))
            occ = np.zeros(len(g.weight), bool); occ[np.unique(g.index(cc))] = True
            emp[(name, f)].append(g.weight[~occ].sum() / g.weight.sum())
print(run, f"{len(rat[('all', 0, 1.0)])} steps")
for name, _, a in checks:
    print(f"  {name} D{a+1}{a+1} area mean / exact tiling, median: " +
          ", ".join(f"cell {f:.2f}: {np.median(rat[(name, a, f)]):.4f}" for f in fr))
for name in ("all", "middle"):
    print(f"  {name}: empty cells' share of the material weight, median (max): " +
          ", ".join(f"cell {f:.2f}: {np.median(emp[(name, f)]):.4f} ({np.max(emp[(name, f)]):.4f})" for f in fr))
