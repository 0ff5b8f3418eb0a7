"""CPU of `sample_simplices` alone, on the calls the worker's Tracker makes for captured YADE frames. A benchmark:
it prints.

The frames are those of `benchmarks/worker_step.py --capture DIR` (DIR/3d: 1000 spheres, 3000 tetrahedra per
step; DIR/2d: 1200 disks, 12,000 triangles). The Tracker is run once over them with every `sample_simplices`
call recorded (its arguments, and the state of a Generator seed); the calls are then replayed `--passes` times
and the least CPU per call (time.process_time) printed, with a hash of the simplices returned and of the
Generators' states after each call: two checkouts that sample alike print the same hash (the same simplices
bit for bit, and the same random numbers drawn).

    PYTHONPATH=$PWD/plugin .venv/bin/python benchmarks/sampling_calls.py DIR [--scenes 3d 2d] [--passes 20]

Compare two checkouts by running it alternately from each (A B B A), or in one process with the old tree copied
under another package name (what the figures below did: main's plugin/reftri copied to reftri_old with its
imports renamed, both replayed in turn, 4 rounds of the best of 5 passes).

Measured (session 8, helper snap, CPU; main 880d974 against branch snap; load 0.7-1.5 on the 2-core host unless
said; the same simplices and rng states in every pair):
- This script, main then snap, least of 10 passes: 3D 4.04 -> 3.51 ms, 2D 7.10 -> 6.46 ms per call (both
  hashes f023e5bea9078a73 and 38ec117efbdfec30).
- 3D captured calls (A B B A in one process, best of 5 passes): 4.19-4.74 ms (main) -> 3.82-3.88 ms (snap) per
  call. Of a call, the compiled proposals (`_grid_numba.propose`, the 32 captured propose calls of 10 steps)
  2.30-2.36 -> 2.22-2.27 ms per step, the snaps alone 150-156 -> 137-141 ns each (about 14,900 snaps per step;
  3^3 block read as 9 runs of 3 cells, ~19 particles and ~3 runs read per snap); numpy's normal draws for the
  rotations about 0.25 ms; the rest Python and small numpy calls (rounds, support, key set, index set-up).
- 2D captured calls (1200 disks): 7.67-7.88 -> 7.31-7.49 ms per call (the 2D snap itself unchanged).
- 2D at 10^6 disks, 12,000 triangles (the Tracker step of /tmp/prof2d.py, CPU per step over 11 steps, main and
  snap alternating, 3 pairs): sample_simplices 46.1-53.7 -> 42.6-44.5 ms, the step 84.0-95.5 -> 80.6-83.3 ms.
  `count_cells` 6.3 -> 4.5 ms in isolation; in the step most of SnapIndex.__init__'s 11-16 ms is the first touch
  of its fresh arrays (page faults): lending the arrays of the index before to the next one saved nothing in
  sampling and cost the rest of the step more (other large arrays then got fresh pages), so it was dropped.
  `support_cells` 2.4 -> 1.3 ms (268 x 268 cells, 30 % occupied).
"""
from __future__ import annotations

import argparse
import copy
import glob
import hashlib
import pickle
import time
from pathlib import Path

import numpy as np


def record(folder: Path) -> list:
    """The Tracker's sample_simplices calls over the frames in folder (arguments; Generator seeds as their state)."""
    import reftri.core.tracker as T

    calls = []
    orig = T.sample_simplices

    def spy(*a, **k):
        k2 = dict(k)
        if isinstance(k2.get("seed"), np.random.Generator):
            k2["seed"] = ("state", copy.deepcopy(k2["seed"].bit_generator.state))
        calls.append((copy.deepcopy(a), copy.deepcopy(k2)))
        return orig(*a, **k)

    frames = [pickle.load(open(f, "rb")) for f in sorted(glob.glob(str(folder / "frame_*.pkl")))]
    if not frames:
        raise SystemExit(f"no frame_*.pkl in {folder}")
    T.sample_simplices = spy
    try:
        tr = T.Tracker(frames[0][2].replace(out=None), sinks=[])
        for f, sc, _ in frames:
            tr.step(f, sc)
    finally:
        T.sample_simplices = orig
    return calls


def replay(calls: list) -> str:
    from reftri.core.sampling import sample_simplices

    h = hashlib.sha256()
    for a, k in calls:
        k = dict(k)
        if isinstance(k.get("seed"), tuple):
            g = np.random.default_rng()
            g.bit_generator.state = k["seed"][1]
            k["seed"] = g
        out = sample_simplices(*a, **k)
        h.update(out.tobytes())
        h.update(str(out.shape).encode())
        if isinstance(k.get("seed"), np.random.Generator):
            h.update(str(k["seed"].bit_generator.state["state"]).encode())
    return h.hexdigest()[:16]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir", type=Path)
    ap.add_argument("--scenes", nargs="+", default=["3d", "2d"])
    ap.add_argument("--passes", type=int, default=20)
    args = ap.parse_args()
    for scene in args.scenes:
        calls = record(args.dir / scene)
        h = replay(calls)  # (loads the kernels)
        best = float("inf")
        for _ in range(args.passes):
            t = time.process_time()
            assert replay(calls) == h
            best = min(best, (time.process_time() - t) / len(calls))
        print(f"{scene}: {len(calls)} calls, hash {h}, CPU per call {best * 1e3:.3f} ms (least of {args.passes} passes)")


if __name__ == "__main__":
    main()
