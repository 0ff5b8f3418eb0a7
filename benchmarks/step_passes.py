"""CPU time of the Tracker's per-particle passes outside the sampling, in the 10^6-particle step (a benchmark: it
prints figures).

The scene of `benchmarks/scale.py` (a jittered lattice of 10^6 particles, 12,000 simplices, statistics only, no
files); 1 + 1 steps to warm up, then 11 steps, each pass timed call by call (CPU, time.process_time) by wrapping:
`stats.local_affine_field` (the smooth field's fits, `_blocks_numba.affine_field`), `kinematics._velocity_inputs`,
`tracker._centroids`, `tiling.MaterialCells.grid` (its weights recomputed every `tiling_every` = 10 steps: the
mean includes one recomputation) and the whole step. Each copy of reftri runs in a fresh process, A B B A.

    python benchmarks/step_passes.py [--dims 2 3] [--code /path/to/plugin] [--compare /path/to/other/plugin]
    python benchmarks/step_passes.py --compare /work/main/plugin --rounds 2   # this copy against another

Figures (2026-12-25, the 2-core machine shared with 4 other jobs, load 4-6; CPU ms per step, mean of 11 steps;
`--compare /work/main/plugin --dims 2 3`, A B B A: main at 938a54c, then branch affine twice, then main):

    2D                  main          affine        (how)
    local_affine_field  32.2, 32.8    26.6, 30.5    fits: the cells around listed, rows added in registers;
                                                    blend without row views (fits 7.1-7.3 -> 5.4-5.5 ms, blend
                                                    2.4-2.5 -> 2.0 ms, captured arguments, best of 7)
    _velocity_inputs     6.9, 7.0      1.2, 1.4     x.take(flat, axis=0) for x[flat]
    _centroids           3.4, 3.5      0.5, 0.6     likewise
    MaterialCells.grid   9.3, 8.6      3.3, 3.9     left-out fine cells: one any(), else sums per coarse cell
                                                    (not np.nonzero of a strided view); _same_place
    step               138.6, 139.6  106.9, 121.3

    3D
    local_affine_field  35.2, 27.1    24.0, 24.1
    _velocity_inputs     9.3, 8.0      3.3, 3.1
    _centroids           4.8, 3.8      1.5, 1.6
    MaterialCells.grid  28.3, 27.8     7.8, 7.7     (the step-10 recomputation: 250-330 -> 55-58 ms)
    step               173.3, 149.2  119.4, 123.2

The whole step, `benchmarks/scale.py --sizes 1e6 --dims 2 --png '' --code ...`, A B B A at load 1.9-2.3 (mean
of 12 later steps, wall, CPU in brackets): main 0.120 (0.112), affine 0.094 (0.092), affine 0.121 (0.091), main
0.147 (0.146) s; max of the 12: 0.154, 0.123, 0.183, 0.235 s.

The numbers are the same to the last bit: tests/test_same_numbers.py, the captured runs' stats.csv and VTUs
(/tmp/rows.py), and 13 steps of this scene (statistics, fields, centroids hashed), 2D and 3D.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PASSES = ("stats.local_affine_field", "kinematics._velocity_inputs", "tracker._centroids",
          "tiling.MaterialCells.grid")


def child(d: int, steps: int) -> dict:
    import time

    import numpy as np

    import reftri
    from reftri.core import kinematics, stats, tiling, tracker
    from reftri.core.config import TrackerConfig
    from reftri.core.tracker import Tracker

    n = 10 ** 6
    rng = np.random.default_rng(1)
    side = int(np.ceil(n ** (1.0 / d)))
    x = np.stack(np.meshgrid(*[np.arange(side, dtype=float)] * d, indexing="ij"), -1).reshape(-1, d)[:n]
    x += rng.uniform(-0.2, 0.2, x.shape)
    radii = rng.uniform(0.35, 0.5, n)
    ids = np.arange(n)
    L = np.zeros((d, d))
    L[0, 1], L[1, 1], L[0, 0] = 0.02, -0.01, 0.005
    frames = []
    for k in range(steps + 2):
        v = x @ L.T + rng.normal(0.0, 1e-3, x.shape)
        frames.append(reftri.Frame(ids, x, v, radii, time=float(k), step=k))
        x = x + v
    times: dict = {p: 0.0 for p in PASSES}
    mods = {"stats": stats, "kinematics": kinematics, "tracker": tracker, "tiling": tiling}
    for p in PASSES:
        mod, *path = p.split(".")
        owner = mods[mod]
        for part in path[:-1]:
            owner = getattr(owner, part)
        f = getattr(owner, path[-1])

        def timed(*a, _f=f, _p=p, **k):
            c = time.process_time()
            try:
                return _f(*a, **k)
            finally:
                times[_p] += time.process_time() - c

        setattr(owner, path[-1], timed)
    tr = Tracker(TrackerConfig(count=12000, out=None, seed=1, edge_diameters=5.0))
    tr.step(frames[0])
    tr.step(frames[1])
    for p in PASSES:
        times[p] = 0.0
    c = time.process_time()
    for f in frames[2:]:
        tr.step(f)
    out = {p: 1e3 * t / steps for p, t in times.items()}
    out["step"] = 1e3 * (time.process_time() - c) / steps
    return out


def run(code: Path, d: int, steps: int) -> dict:
    cmd = [sys.executable, __file__, "--child", str(d), "--steps", str(steps)]
    r = subprocess.run(cmd, env={**os.environ, "PYTHONPATH": str(code)}, capture_output=True, text=True, check=True)
    return json.loads(r.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dims", type=int, nargs="+", default=[2])
    ap.add_argument("--steps", type=int, default=11)
    ap.add_argument("--code", type=Path, default=ROOT / "plugin")
    ap.add_argument("--compare", type=Path, default=None, help="another copy's plugin/: A B B A against it")
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child is not None:
        print(json.dumps(child(a.child, a.steps)))
        return
    codes = [a.code] if a.compare is None else [a.compare, a.code, a.code, a.compare]
    for d in a.dims:
        for _ in range(a.rounds):
            for code in codes:
                r = run(code, d, a.steps)
                print(f"{d}D {code}: " + "  ".join(f"{k.split('.')[-1]} {v:.1f}" for k, v in r.items())
                      + "  (CPU ms per step)", flush=True)


if __name__ == "__main__":
    main()
