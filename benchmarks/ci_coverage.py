"""Coverage of the step confidence intervals: how often the 95 % CI of a region's mean holds the known answer.

    .venv/bin/python benchmarks/ci_coverage.py [--seeds 200] [--runs RUN_DIR ...] [--area-cell F] [--quick]

Prints one table: per case, estimator (plain mean over the simplices, post-stratified area mean) and standard
error (the plain one std/sqrt(n), the area mean's stratified one, and the particle-block one,
`reftri.core.stats.particle_block_sem`, written by the Tracker as the `*_block_*` columns; computed here
by the Tracker's own `region_stats.region_statistics`), the fraction of trials whose 95 % CI holds the known answer, and the
median CI half-width relative to the answer. Nominal: 95 %. Against the exact tiling also the interval
`reftri validate` judges a 3D step with there ("difference"): the particle-block one widened to the standard error
of estimate - tiling (`validation3d.tiling_difference_variances`; the tiling is a statistic of the same
particles' velocities, with an error of its own).

Synthetic cases (each trial a new packing, a new non-affine motion and new simplices; the region is the
`middle` window, the central half in x over the whole height and depth, as `reftri validate` uses):
- shear-iid: simple shear L12 = 1 plus independent non-affine velocities, sd 0.5 a |L| per component (a the
  particle spacing);
- shear-swirl: the same with non-affine motion correlated over 3 a (a Gaussian random field of random Fourier
  modes), as the swirls of a granular flow;
- band: a shear band (tanh profile 4 a wide across the middle of the height) plus independent noise.
Two answers: the smooth field's region mean (the imposed L12; for the band, the exact tiling of the noise-free
field), and the material's own mean, the exact tiling of the noisy field (`validation3d.exact_region_means`).
Packings: a jittered triangular (2D) or face-centred cubic (3D) lattice, 2,500 particles.

Real runs (`--runs`, run folders with every particle in each VTU, e.g. from `reftri liggghts ...
liggghts_inputs/triaxial3d.in --rate increment --middle 0.5 1.0`): at every VTU step after 1 % axial strain
and for `--run-seeds` fresh samples of the run's simplices, the middle region's D22 (and D11 of the whole
specimen in 3D) against the walls' d ln(span)/dt (`validation3d.wall_rates`; in 2D D22_bc), and against the
exact tiling of the region.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "plugin"))

from reftri.core.kinematics import simplex_fields  # noqa: E402
from reftri.core.quantities import quantity  # noqa: E402
from reftri.core import region_stats  # noqa: E402
from reftri.core.regions import Box  # noqa: E402
from reftri.core.sampling import sample_simplices  # noqa: E402
from reftri.core.regression_mean import CellCentroids  # noqa: E402
from reftri.core.tiling import MaterialCells, material_tiling_simplices, tiling_measure  # noqa: E402
from reftri.analysis.validation3d import exact_tiling, integrated_gradient, tiling_difference_variances  # noqa: E402

CI = 0.95


# ------------------------------------------------------------------------------------------- packings
def packing(rng: np.random.Generator, d: int, n: int = 2500, jitter: float = 0.15):
    """A jittered lattice of about n particles of spacing 1, taller than wide (2:1, and 1 deep in 3D)."""
    if d == 2:
        nx = int(round(np.sqrt(n / 2)))
        ny = 2 * nx
        i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
        x = np.stack([i + 0.5 * (j % 2), j * np.sqrt(3) / 2], -1).reshape(-1, 2).astype(float)
    else:
        m = int(round((n / 8) ** (1 / 3)))
        base = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]])
        g = np.stack(np.meshgrid(np.arange(m), np.arange(2 * m), np.arange(m), indexing="ij"), -1).reshape(-1, 3)
        x = (g[:, None, :] + base[None]).reshape(-1, 3) * np.sqrt(2)  # nearest neighbours at distance 1
    x = x + rng.uniform(-jitter, jitter, x.shape)
    radii = rng.uniform(0.4, 0.5, len(x)) * 0.95
    return x, radii


def swirl_field(rng: np.random.Generator, x: np.ndarray, xi: float, amp: float, k: int = 256) -> np.ndarray:
    """A Gaussian random velocity field of correlation length xi (squared exponential), sd amp per component."""
    d = x.shape[1]
    w = rng.normal(scale=1.0 / xi, size=(k, d))
    ph = rng.uniform(0, 2 * np.pi, k)
    a = rng.normal(size=(k, d))
    return amp * np.sqrt(2.0 / k) * np.cos(x @ w.T + ph) @ a


def synthetic(case: str, d: int, rng: np.random.Generator):
    """(x, radii, v, v_smooth, quantity, imposed answer or None); the quantity is L12 = dv_x/dy."""
    x, radii = packing(rng, d)
    A = "L12"
    if case in ("shear-iid", "shear-swirl"):
        L0 = np.zeros((d, d))
        L0[0, 1] = 1.0
        smooth = x @ L0.T
        noise = rng.normal(scale=0.5, size=x.shape) if case == "shear-iid" else swirl_field(rng, x, 3.0, 0.5)
        return x, radii, smooth + noise, smooth, A, 1.0
    if case == "band":
        y = x[:, 1]
        yc = 0.5 * (y.min() + y.max())
        smooth = np.zeros_like(x)
        smooth[:, 0] = 5.0 * np.tanh((y - yc) / 2.0)  # slip 10 across a band about 4 spacings wide
        return x, radii, smooth + rng.normal(scale=0.5, size=x.shape), smooth, A, None
    raise ValueError(case)


# ------------------------------------------------------------------------------------------- estimates
def middle_box(x: np.ndarray) -> Box:
    lo, hi = x[:, :2].min(axis=0), x[:, :2].max(axis=0)
    c, h = 0.5 * (lo + hi), 0.5 * (hi - lo) * np.array([0.5, 1.0])
    return Box(tuple(c - h), tuple(c + h))


def exact_mean(x, v, tiling, region, name) -> float:
    A = region_stats.linear_component(name, x.shape[1])
    s, cen, vol = tiling
    inside = np.ones(len(cen), bool) if region is None else region.contains(cen)
    LV = integrated_gradient(x, v, s[inside])
    return float(np.einsum("ij,mij->", A, LV) / vol[inside].sum())


#: the area means (`--area-mean`, as TrackerConfig.area_mean; auto: regression in 3D)
AREA_MEAN = "auto"


def estimates(x, v, radii, tiling, region, name, edge, count, rng, exclude=None, area_cell=1.0, area_mean=None):
    """The region's means and CI half-widths as the Tracker computes them (`region_statistics`, the same code).

    In 3D also the interval `reftri validate` judges a step against the exact tiling with: the particle-block
    one widened to the error of estimate - tiling (`validation3d.tiling_difference_variances`), returned under
    the key ("area", "difference") (and "plain"), to be tallied against the exact tiling only. `area_cell`: the
    area means' cells in edge lengths (the particle blocks stay at one edge, block_cell = 1). `area_mean`: as the
    Tracker's option (auto: the regression area mean in 3D, `regression_mean`)."""
    s = sample_simplices(x, radii, edge, count, seed=rng, exclude=exclude, warn=False)
    fields = simplex_fields(x, v, s)
    q = quantity(fields, name)
    cells = MaterialCells(1)  # the Tracker's cell weights (tiling.MaterialCells)
    rmax = float(np.max(radii))
    area_mean = AREA_MEAN if area_mean is None else area_mean
    regression = area_mean == "regression" or (area_mean == "auto" and x.shape[1] == 3)
    centroids = CellCentroids()
    stats = region_stats.region_statistics(
        {name: q}, x[s].mean(axis=1), fields, {"r": region}, ci=CI, ci_method="t", cell_size=area_cell * edge,
        points=x, cell_grid=lambda rname, pts: cells.grid(rname, pts, area_cell * edge, rmax), velocities=v, simplices=s,
        block_size=edge, cell_centroids=(lambda rname, grid, pts: centroids.centroids(rname, grid, pts, rmax, 0))
        if regression else None)["r"]
    hw = lambda summ: (summ.mean, 0.5 * (summ.ci_high - summ.ci_low))  # noqa: E731
    out = {("plain", "plain"): hw(stats.plain[name]), ("area", "stratified"): hw(stats.area[name])}
    if stats.plain_block:
        out[("plain", "particle-block")] = hw(stats.plain_block[name])
        out[("area", "particle-block")] = hw(stats.area_block[name])
        if tiling is not None:
            st = tiling[0]
            til = exact_tiling(x, v, radii, st)
            valid = np.isfinite(np.asarray(fields.L, dtype=float).reshape(len(s), -1)).all(axis=1)
            for est, summ in (("plain", stats.plain_block[name]), ("area", stats.area_block[name])):
                A = region_stats.linear_component(name, x.shape[1])
                ve, _, vd = tiling_difference_variances(x, v, s, valid, st, til, [("k", region, A)], estimator=est,
                                                        cell=area_cell * edge, block=edge, rmax=rmax,
                                                        regression=regression)["k"]
                k = np.sqrt(max(summ.sem ** 2 + vd - ve, 0.0)) / summ.sem
                out[(est, "difference")] = (summ.mean, k * 0.5 * (summ.ci_high - summ.ci_low))
    return out


def tally(table, key, est, answer):
    for (e, se), (m, h) in est.items():
        if se == "difference" and key[1] != "exact tiling":
            continue  # the interval of estimate - exact tiling: against the tiling only
        rec = table.setdefault((key, e, se), {"hit": [], "hw": []})
        rec["hit"].append(abs(m - answer) <= h)
        rec["hw"].append(h / abs(answer) if answer != 0 else np.nan)


def run_synthetic(seeds: int, cases, dims, table, area_cell: float = 1.0):
    for d in dims:
        for case in cases:
            t0 = time.process_time()
            for k in range(seeds):
                rng = np.random.default_rng(1000 * d + k)
                x, radii, v, smooth, A, imposed = synthetic(case, d, rng)
                s = material_tiling_simplices(x, radii)
                cen, vol = tiling_measure(x, s)
                tiling = (s, cen, vol)
                region = middle_box(x)
                edge, count = 5.0, 3000
                est = estimates(x, v, radii, tiling, region, A, edge, count, rng,  # A: the quantity's name
                                area_cell=area_cell)
                smooth_answer = imposed if imposed is not None else exact_mean(x, smooth, tiling, region, A)
                tally(table, (f"{case} {d}D", "smooth field"), est, smooth_answer)
                tally(table, (f"{case} {d}D", "exact tiling"), est, exact_mean(x, v, tiling, region, A))
            print(f"  {case} {d}D: {seeds} trials, {time.process_time() - t0:.0f} s CPU", file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------------------- real runs
def run_real(run: Path, seeds: int, table, after: float = 0.01, every: int = 1, area_cell: float = 1.0):
    import meshio

    from reftri.analysis.validation3d import find_boundary_table, wall_rates
    from reftri.io import schema
    from reftri.io.vtu import read_csv, read_pvd

    c = read_csv(run / schema.STATS_NAME)
    summary = json.loads((run / schema.SUMMARY_NAME).read_text())
    edge, count = float(summary["edge_length"]), int(summary["config"]["count"])
    regions = schema.summary_regions(summary)
    region = regions.get("middle")
    ea, _ = schema.boundary_column(c, "axial_strain")
    entries = read_pvd(run / schema.PVD_NAME)
    first = meshio.read(entries[0][1])
    d = 2 if np.allclose(first.points[:, 2], 0) else 3
    rates = wall_rates(c, find_boundary_table(run)) if d == 3 else {}
    checks = [("middle D22", region, 1)] + ([("all D11", None, 0)] if d == 3 else [])
    t = c["time"]
    t0 = time.process_time()
    for k in range(0, len(entries), every):
        tt, path = entries[k]
        i = int(np.argmin(np.abs(t - tt)))
        if ea is not None and not ea[i] > after:
            continue
        m = meshio.read(path)
        x, v = m.points[:, :d], np.asarray(m.point_data["velocity"])[:, :d]
        radii = np.asarray(m.point_data["radius"])
        exclude = np.asarray(m.point_data["excluded"]).astype(bool)
        s = material_tiling_simplices(x, radii)
        cen, vol = tiling_measure(x, s)
        for name, reg, axis in checks:
            A = f"D{axis + 1}{axis + 1}"
            wall = c["D22_bc"][i] if d == 2 else rates[axis]["rate"][i]
            ex = exact_mean(x, v, (s, cen, vol), reg, A)
            for j in range(seeds):
                est = estimates(x, v, radii, (s, cen, vol), reg, A, edge, count, np.random.default_rng(j + 100 * k),
                                exclude=exclude, area_cell=area_cell)
                tally(table, (f"{run.name} {name}", "walls"), est, wall)
                tally(table, (f"{run.name} {name}", "exact tiling"), est, ex)
    print(f"  {run}: {time.process_time() - t0:.0f} s CPU", file=sys.stderr, flush=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", type=int, default=200, help="trials per synthetic case (default 200)")
    p.add_argument("--dims", type=int, nargs="+", default=[2, 3])
    p.add_argument("--cases", nargs="+", default=["shear-iid", "shear-swirl", "band"])
    p.add_argument("--runs", nargs="*", default=[], help="run folders (every particle in each VTU)")
    p.add_argument("--run-seeds", type=int, default=3, help="fresh samples per VTU step of a run (default 3)")
    p.add_argument("--run-every", type=int, default=1, help="every N-th VTU step of a run")
    p.add_argument("--area-cell", type=float, default=1.0,
                   help="the area means' cells in edge lengths (default 1; the particle blocks stay at 1 edge)")
    p.add_argument("--area-mean", choices=("auto", "cells", "regression"), default="auto",
                   help="the area means, as TrackerConfig.area_mean (auto: the regression area mean in 3D)")
    p.add_argument("--quick", action="store_true", help="40 trials, 1 sample per step of every 3rd step")
    a = p.parse_args(argv)
    if a.quick:
        a.seeds, a.run_seeds, a.run_every = 40, 1, 3
    warnings.simplefilter("ignore", RuntimeWarning)
    global AREA_MEAN
    AREA_MEAN = a.area_mean
    table = {}
    run_synthetic(a.seeds, a.cases, a.dims, table, a.area_cell)
    for r in a.runs:
        run_real(Path(r), a.run_seeds, table, every=a.run_every, area_cell=a.area_cell)
    print(f"coverage of the {100 * CI:.0f} % CI (nominal {100 * CI:.0f} %); hw = median CI half-width / |answer|")
    print(f"{'case':34s} {'answer':13s} {'estimator':9s} {'standard error':15s} {'trials':>6s} {'coverage':>8s} "
          f"{'hw':>7s}")
    for (key, est, se), rec in table.items():
        case, answer = key
        hit, hw = np.asarray(rec["hit"]), np.asarray(rec["hw"])
        print(f"{case:34s} {answer:13s} {est:9s} {se:15s} {hit.size:6d} {100 * hit.mean():7.1f}% "
              f"{100 * np.nanmedian(hw):6.2f}%")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
