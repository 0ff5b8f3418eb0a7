"""Coverage of the step's 95 % CI of the whole-cell mean L12 on a periodic homogeneous shear (issue 16 items 5-6).

    .venv/bin/python benchmarks/periodic_coverage.py [--seeds 200] [--yade-runs 6] [--quick]

In a periodic cell the whole-cell mean velocity gradient of the material is the imposed one exactly: the
particles' fluctuations are periodic, so their gradient integrates to zero over the cell (the periodic tiling's
volume-weighted mean, `core.periodic.tiling_mean_gradient`, checks this on every trial: it equals L12 = 6 to
rounding). So the imposed L12 is the answer every step's interval should hold 95 % of the time.

Synthetic trials (each a new packing, a new non-affine motion, new simplices; the Tracker as users run it,
count = 1500, edge 5 diameters, defaults otherwise): about 1000 particles on a jittered fcc lattice in an
orthogonal or a tilted periodic cell (tilt 0.3 of a side in xy, 0.1 in xz), unwrapped by random cell vectors as
YADE keeps them, velocities L x plus
- iid: independent non-affine velocities, sd 0.5 a |L| per component (a the spacing);
- swirl: non-affine motion correlated over about 3 a (random Fourier modes of the cell's reciprocal lattice,
  so periodic), as the swirls of a granular flow.
YADE (`--yade-runs`): tests/yade_scenes/periodic_shear3d.py (500 spheres, PeriTriaxController to a dense
packing, then O.cell.velGrad L12 = 6 to a shear strain of 0.5, 32 output steps; the issue's case), one run per
seed, every output step.

Printed per case and standard error (plain std/sqrt(n), the area mean's stratified one, and the particle-block
ones of both, `core.stats.particle_block_sem`, the Tracker's `*_block_*` columns): the share of trials whose
95 % CI holds the imposed 6, the median CI half-width relative to 6, and the share of the emptiest tenth of the
cell (the fewest centroids in a slab of a tenth of the cell along any axis, over the mean slab). 200 trials
measure a coverage to about +-1.5 points.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "plugin"))

from reftri.core.cell import PeriodicCell  # noqa: E402
from reftri.core.frame import Frame  # noqa: E402
from reftri.core.periodic import tiling_mean_gradient  # noqa: E402
from reftri.core.tracker import Tracker, TrackerConfig  # noqa: E402

L12 = 6.0
ESTIMATORS = ("plain", "area", "plain_block", "area_block")


def fcc_cell(rng: np.random.Generator, m: int, tilted: bool):
    """A jittered fcc packing of 4 m^3 particles in a periodic cell of m unit cells (spacing a = 1/sqrt 2)."""
    base = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]])
    g = np.stack(np.meshgrid(*[np.arange(m)] * 3, indexing="ij"), -1).reshape(-1, 1, 3)
    f = ((g + base[None]).reshape(-1, 3) + rng.normal(scale=0.06, size=(4 * m ** 3, 3))) / m
    H = np.diag([float(m)] * 3)
    if tilted:
        H[0, 1], H[0, 2] = 0.3 * m, 0.1 * m
    origin = rng.normal(size=3)
    x = origin + f @ H.T + rng.integers(-1, 2, f.shape) @ H.T
    return x, H, origin


def periodic_swirl(rng: np.random.Generator, x: np.ndarray, H: np.ndarray, xi: float, amp: float,
                   k: int = 64) -> np.ndarray:
    """A smooth random velocity field of correlation length ~xi, periodic in the cell H (wave vectors of the
    reciprocal lattice), scaled to an rms of `amp` per component."""
    B = 2 * np.pi * np.linalg.inv(H).T  # reciprocal lattice vectors as columns
    kmax = 1.0 / xi
    ns = []
    while len(ns) < k:
        n = rng.integers(-6, 7, 3)
        kv = B @ n
        if n.any() and np.linalg.norm(kv) < 2.5 * kmax:
            ns.append(kv)
    K = np.array(ns)
    ph = rng.uniform(0, 2 * np.pi, len(K))
    amp_k = rng.normal(size=(len(K), 3))
    v = np.cos(x @ K.T + ph) @ amp_k
    return v * amp / v.std(axis=0)


def trial(rng, case: str, tilted: bool, count: int):
    x, H, origin = fcc_cell(rng, 6, tilted)
    a = 1.0 / np.sqrt(2.0)
    L = np.zeros((3, 3))
    L[0, 1] = L12
    v = x @ L.T
    if case == "iid":
        v = v + rng.normal(scale=0.5 * a * L12, size=v.shape)
    else:
        v = v + periodic_swirl(rng, x, H, 3 * a, 0.5 * a * L12)
    cell = PeriodicCell(H, origin, [True] * 3, L @ H)
    Lm, _ = tiling_mean_gradient(x, v, cell)
    assert abs(Lm[0, 1] - L12) < 1e-9, Lm  # the answer, to rounding
    frame = Frame(np.arange(len(x)), x, v, np.full(len(x), 0.5 * a), cell=cell,
                  extra={"coordination": np.full(len(x), 12)})
    tr = Tracker(TrackerConfig(count=count, seed=int(rng.integers(2 ** 31)), quantities=("L12",)))
    r = tr.step(frame)
    f = cell.fractional(r.centroids)
    f -= np.floor(f)
    h = np.stack([np.histogram(f[:, ax], bins=10, range=(0, 1))[0] for ax in range(3)])
    return r.statistics["all"], float(h.min() / h.mean())


def tally(table, key, stats, empty_share):
    row = table.setdefault(key, {e: [] for e in ESTIMATORS} | {"empty": []})
    for e in ESTIMATORS:
        s = getattr(stats, e)
        s = None if s is None else s.get("L12")
        if s is None:
            continue
        lo, hi = s.ci_low, s.ci_high
        row[e].append((lo <= L12 <= hi, 0.5 * (hi - lo) / L12))
    row["empty"].append(empty_share)


def run_yade(runs: int, outputs: int, table) -> None:
    from reftri.io.vtu import read_csv, read_pvd

    scene = ROOT / "tests" / "yade_scenes" / "periodic_shear3d.py"
    for seed in range(runs):
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "run"
            p = subprocess.run([sys.executable, "/usr/bin/yade", "-n", "-j1", "-x", str(scene), str(out), "velocity",
                                "0.3", str(11 + seed), str(outputs)], capture_output=True, text=True, timeout=1800,
                               env={**os.environ, "PYTHONPATH": str(ROOT / "plugin")})
            if p.returncode != 0:
                raise SystemExit(f"YADE run {seed} failed:\n{p.stdout[-2000:]}\n{p.stderr[-2000:]}")
            c = read_csv(out / "stats.csv")
            H = np.array([float(w) for w in [ln for ln in p.stdout.splitlines() if ln.startswith("CELL ")][-1]
                          .split()[1:]]).reshape(3, 3)
            row = table.setdefault("YADE periodic cell, 500 spheres", {e: [] for e in ESTIMATORS} | {"empty": []})
            names = {"plain": "all_L12", "area": "all_L12_area", "plain_block": "all_L12_block",
                     "area_block": "all_L12_area_block"}
            for e, pre in names.items():
                lo, hi = c[pre + "_ci_lo"], c[pre + "_ci_hi"]
                row[e] += [(bool(l <= L12 <= h), 0.5 * (h - l) / L12) for l, h in zip(lo, hi)]
            try:
                import pyvista as pv

                for _, f in read_pvd(out / "reftri.pvd")[::4]:
                    mesh = pv.read(f)
                    cen = mesh.points[mesh.cells.reshape(-1, 5)[:, 1:]].mean(axis=1)
                    fr = cen @ np.linalg.inv(H).T
                    fr -= np.floor(fr)
                    h = np.stack([np.histogram(fr[:, ax], bins=10, range=(0, 1))[0] for ax in range(3)])
                    row["empty"].append(float(h.min() / h.mean()))
            except ImportError:
                pass
            print(f"  YADE seed {seed}: {len(c['all_L12_mean'])} steps, median mean L12 / 6 = "
                  f"{np.median(c['all_L12_mean']) / L12:.4f}", flush=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", type=int, default=200, help="trials per synthetic case (default 200)")
    p.add_argument("--count", type=int, default=1500)
    p.add_argument("--yade-runs", type=int, default=6, help="YADE runs (one per seed; 0: none)")
    p.add_argument("--yade-outputs", type=int, default=32)
    p.add_argument("--quick", action="store_true", help="30 trials, 2 YADE runs")
    a = p.parse_args(argv)
    if a.quick:
        a.seeds, a.yade_runs = 30, min(a.yade_runs, 2)
    warnings.simplefilter("ignore")
    table: dict = {}
    t0 = time.process_time()
    for case in ("iid", "swirl"):
        for tilted in (False, True):
            rng = np.random.default_rng(1000 + 10 * tilted + (case == "swirl"))
            key = f"synthetic {case}, {'tilted' if tilted else 'orthogonal'} cell"
            for _ in range(a.seeds):
                stats, empty = trial(rng, case, tilted, a.count)
                tally(table, key, stats, empty)
            print(f"  {key}: {a.seeds} trials, {time.process_time() - t0:.0f} s CPU so far", flush=True)
    if a.yade_runs:
        run_yade(a.yade_runs, a.yade_outputs, table)
    print()
    print("| case | trials | plain SE | stratified (area) SE | particle-block SE (plain mean) | particle-block SE "
          "(area mean) | half-width plain / block | emptiest tenth of the cell |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for key, row in table.items():
        cov = {e: 100 * np.mean([c for c, _ in row[e]]) for e in ESTIMATORS if row[e]}
        hw = {e: 100 * np.median([w for _, w in row[e]]) for e in ESTIMATORS if row[e]}
        n = len(row["plain"])
        print(f"| {key} | {n} | {cov['plain']:.1f} % | {cov['area']:.1f} % | {cov['plain_block']:.1f} % | "
              f"{cov['area_block']:.1f} % | {hw['plain']:.2f} / {hw['plain_block']:.2f} % | "
              f"{np.median(row['empty']):.2f} of the mean |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
