"""The wall layers' bias of a 3D run's area means, paired on the run's own tetrahedra at every EVERY-th VTU step after
1 % axial strain (as `reftri validate` judges a `triaxial3d.py` run: D11 and D33 of the whole specimen, D22 of
`middle`), against the exact tiling of the region (`validation3d.exact_region_means`):

- cells: the area mean, each cell's plain mean (`area_mean='cells'`, the Tracker's default before);
- regression: each cell's simplices fitted linearly in their centroids and read at the cell's material centroid
  (`regression_mean`, centroids from `tiling.material_moments`; `area_mean='auto'` in 3D);
- regression_tiling: the same with the exact tiling's own cell volumes and centroids (what better centroids give).

For each: the median of estimate / tiling over the steps with a bootstrap standard error (steps resampled), the
mean and SD of z = (estimate - tiling) / SE of the difference (particle blocks of one edge, the estimate's trend
part added: `validation3d.tiling_difference_variances`' construction), the share of steps whose 95 % interval of
the difference holds 0, the median SE. Then, for the cell means, where the difference comes from: estimate -
tiling = sum_p (beta_p - beta'_p) . v'_p exactly (beta: each particle's weight vector in the linear estimate,
beta': the tiling's; v' = v minus the least-squares affine fit, which both reproduce), split into the particles
touching the two walls of the axis, those within one more mean diameter, and the rest; and the ratio of the
estimate's weight on the touching particles to the tiling's (the divergence theorem's: their share of the
region's surface). Prints; the CPU time per step at the end.

    .venv/bin/python benchmarks/boundary_bias_3d.py RUN [EVERY]
"""
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "plugin"))
from reftri.analysis.validation3d import (_read_vtu, estimator_weights, exact_tiling, exact_region_means,  # noqa: E402
                                          wall_touching)
from reftri.core.regression_mean import regression_weights  # noqa: E402
from reftri.core.stats import ParticleBlocks  # noqa: E402
from reftri.core.tiling import MaterialCells, material_tiling_simplices  # noqa: E402
from reftri.io import schema  # noqa: E402
from reftri.io.vtu import read_csv, read_pvd  # noqa: E402

warnings.simplefilter("ignore")
run = Path(sys.argv[1])
every = int(sys.argv[2]) if len(sys.argv) > 2 else 1
c = read_csv(run / schema.STATS_NAME)
summary = json.loads((run / schema.SUMMARY_NAME).read_text())
edge = float(summary["edge_length"])
regions = schema.summary_regions(summary)
ea, _ = schema.boundary_column(c, "axial_strain")
t = c["time"]
entries = read_pvd(run / schema.PVD_NAME)
checks = [("all", None, 0), ("middle", regions["middle"], 1), ("all", None, 2)]
names = ("cells", "regression", "regression_tiling")


def particle_weights(x: np.ndarray, s: np.ndarray, w: np.ndarray) -> np.ndarray:
    """beta_p (n, 3) of sum_k w_k L_k: L_k = sum_p v_p (outer) b_k^p, b the barycentric coordinates' gradients."""
    G = np.linalg.inv((x[s[:, 1:]] - x[s[:, :1]]).transpose(0, 2, 1))
    b = np.concatenate([-G.sum(axis=1, keepdims=True), G], axis=1)
    return np.stack([np.bincount(s.ravel(), weights=(b[:, :, q] * w[:, None]).ravel(), minlength=len(x))
                     for q in range(3)], axis=1)


fig = {(key, nm): [] for key in range(3) for nm in names}
attr = {key: [] for key in range(3)}
cpu = []
for k in range(0, len(entries), every):
    tt, path = entries[k]
    i = int(np.argmin(np.abs(t - tt)))
    if not ea[i] > 0.01:
        continue
    t0 = time.process_time()
    s = _read_vtu(path)
    x, v, r = s["points"], s["point_data"]["velocity"][:, :3], s["point_data"]["radius"]
    tet = s["tetra"]
    L = s["cell_data"]["L"].reshape(len(tet), 3, 3)
    D = 0.5 * (L + L.transpose(0, 2, 1))
    valid = np.isfinite(D).all(axis=(1, 2))
    ts = material_tiling_simplices(x, r)
    til = exact_tiling(x, v, r, ts)
    tc, tv, _ = til
    ex = exact_region_means(x, v, r, {"all": None, "middle": regions["middle"]}, tiling=til)
    cen = x[tet].mean(axis=1)
    pb = ParticleBlocks(x, v, np.concatenate([tet, ts]), cell=edge)
    X1 = np.c_[x, np.ones(len(x))]
    vp = v - X1 @ np.linalg.lstsq(X1, v, rcond=None)[0]
    for key, (name, reg, a) in enumerate(checks):
        ref = ex[name][a, a]
        A = np.zeros((1, 3, 3))
        A[0, a, a] = 1.0
        tin = np.ones(len(tc), bool) if reg is None else reg.contains(tc)
        rt = len(tet) + np.flatnonzero(tin)
        wt = tv[tin] / tv[tin].sum()
        rows, w0 = estimator_weights(x, tet, valid, reg, estimator="area", cell=edge, rmax=float(r.max()))
        _, w1 = estimator_weights(x, tet, valid, reg, estimator="area", cell=edge, rmax=float(r.max()),
                                  regression=True)
        gp = x if reg is None else x[reg.contains(x)]
        grid = MaterialCells(1).grid(name, gp, edge, float(r.max()))
        cells = grid.index(cen[rows])
        ct = grid.index(tc[tin])
        vol_t = np.bincount(ct, weights=tv[tin], minlength=grid.n_cells)
        mt = np.stack([np.bincount(ct, weights=tv[tin] * tc[tin, q], minlength=grid.n_cells) for q in range(3)], 1)
        mt /= np.where(vol_t > 0, vol_t, np.nan)[:, None]
        w2 = regression_weights(cells, cen[rows], vol_t, mt)
        for nm, w in zip(names, (w0, w1, w2)):
            est = float(w @ D[rows, a, a])
            be = pb.sem_columns(rows, w, A, strata=cells)[0]
            bd = pb.sem_columns(np.r_[rows, rt], np.r_[w, -wt], A)[0]
            sd = float(np.sqrt(be.trend_sem ** 2 + bd.noise_sem ** 2))
            fig[(key, nm)].append((est / ref, (est - ref) / sd, sd / abs(ref)))
        be = particle_weights(x, tet[rows], w0)
        bt = particle_weights(x, ts[tin], wt)
        top, bot, lo, hi = wall_touching(x, r, a)
        dm = 2.0 * float(r.mean())
        nxt = ~(top | bot) & ((x[:, a] - r - lo < dm) | (hi - x[:, a] - r < dm))
        dif = (be - bt)[:, a] * vp[:, a]
        tw = (bt[top, a].sum() - bt[bot, a].sum())
        b1 = particle_weights(x, tet[rows], w1)
        attr[key].append((dif[top | bot].sum() / ref, dif[nxt].sum() / ref, dif[~(top | bot | nxt)].sum() / ref,
                          (be[top, a].sum() - be[bot, a].sum()) / tw, (b1[top, a].sum() - b1[bot, a].sum()) / tw))
    cpu.append(time.process_time() - t0)

rng = np.random.default_rng(0)
print(f"{run}: {len(cpu)} steps (every {every} VTU step after 1 % strain), against the exact tiling of the region")
for key, (name, reg, a) in enumerate(checks):
    print(f"  {name} D{a + 1}{a + 1}:")
    for nm in names:
        f = np.asarray(fig[(key, nm)])
        boot = np.median(f[rng.integers(0, len(f), (2000, len(f))), 0], axis=1).std()
        print(f"    {nm:18s} median {np.median(f[:, 0]):.4f} (bootstrap SE {boot:.4f}); z mean {f[:, 1].mean():+.2f}, "
              f"sd {f[:, 1].std(ddof=1):.2f}; 95 % interval holds the tiling at {np.mean(np.abs(f[:, 1]) < 1.96):.3f}; "
              f"median SE {np.median(f[:, 2]):.3f} of the tiling")
    q = np.asarray(attr[key])
    print(f"    cells: (estimate - tiling) / tiling from the wall-touching particles {np.mean(q[:, 0]):+.4f}, the next "
          f"diameter {np.mean(q[:, 1]):+.4f}, the rest {np.mean(q[:, 2]):+.4f} (means over the steps); weight on the "
          f"touching particles / the tiling's: median {np.median(q[:, 3]):.3f} (regression: {np.median(q[:, 4]):.3f})")
print(f"CPU per step {np.median(cpu):.2f} s (median; process time)")
