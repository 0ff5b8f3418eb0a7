"""The worker's step against YADE's TesselationWrapper on the same states, side by side in one YADE process.

Issue 16 (item 3): "The worker's cost per step for 3000 tetrahedra at 1000 particles at most 10 ms, no more
than TesselationWrapper on the same state". The states are the frames the YADE engine hands its worker in the
3D triaxial (`benchmarks/worker_step.py --capture DIR` saves them: DIR/3d/frame_*.pkl). This script runs
inside YADE; for every pair of consecutive frames (k-1, k) it times, in the order A B B A A B ... so that a
drift of the shared machine cancels:

- A, TesselationWrapper: the spheres placed at frame k-1, `setState(0)`, placed at frame k, `setState(1)`,
  `computeDeformations()` (the placing of the spheres, which a simulation does anyway, is not counted);
- B, the worker's step: `Tracker.step(frame k)` with the run folder's sinks (VTU series, stats.csv), as the
  worker runs it (numba's kernels are loaded by an uncounted first pass).

CPU time (time.process_time; YADE at -j1 runs no other thread here), median over the steps of each pass and
over the passes, and the ratio B / A of the medians.

    .venv/bin/python /usr/bin/yade -n -j1 -x benchmarks/tw_vs_worker.py DIR/3d [--passes 4]
"""
from __future__ import annotations

import argparse
import glob
import os
import pickle
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "plugin"))


def main(argv) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("frames", help="folder with frame_*.pkl (benchmarks/worker_step.py --capture DIR: DIR/3d)")
    ap.add_argument("--passes", type=int, default=4, help="passes of each (A B B A ...), after one uncounted")
    args = ap.parse_args(argv)

    from reftri.core.tracker import Tracker
    from reftri.io.sinks import prepare_run_folder, run_folder_sinks
    from yade import utils  # noqa: F401  (inside YADE)
    import yade

    frames = [pickle.load(open(f, "rb")) for f in sorted(glob.glob(os.path.join(args.frames, "frame_*.pkl")))]
    if len(frames) < 2:
        raise SystemExit(f"{args.frames}: fewer than two frames")
    f0 = frames[0][0]
    if f0.dim != 3:
        raise SystemExit(f"{args.frames}: 2D frames; TesselationWrapper is 3D")
    O = yade.Omega()
    O.bodies.append([yade.utils.sphere(tuple(map(float, p)), float(r)) for p, r in zip(f0.x, f0.radii)])
    order = {int(i): k for k, i in enumerate(f0.ids)}
    positions = []
    for f, _, _ in frames:
        if len(f.ids) != len(order):
            raise SystemExit("the frames do not hold the same particles")
        idx = [order[int(i)] for i in f.ids]
        positions.append([(k, yade.Vector3(*map(float, p))) for k, p in zip(idx, f.x)])

    def place(k: int) -> None:
        for b, p in positions[k]:
            O.bodies[b].state.pos = p

    def tesselation_pass() -> list:
        times = []
        for k in range(1, len(frames)):
            tw = yade.TesselationWrapper()
            place(k - 1)
            c0 = time.process_time()
            tw.setState(0)
            c1 = time.process_time()
            place(k)
            c2 = time.process_time()
            tw.setState(1)
            tw.computeDeformations()
            times.append(time.process_time() - c2 + c1 - c0)
        return times

    def worker_pass() -> list:
        times = []
        with tempfile.TemporaryDirectory() as out:
            cfg = frames[0][2].replace(out=out, overwrite=True)
            prepare_run_folder(Path(out), overwrite=True)
            tr = Tracker(cfg, sinks=run_folder_sinks(cfg, prepared=True))
            tr.step(frames[0][0], frames[0][1])
            for f, sc, _ in frames[1:]:
                c0 = time.process_time()
                tr.step(f, sc)
                times.append(time.process_time() - c0)
            tr.close()
        return times

    tesselation_pass()
    worker_pass()
    med = {"A": [], "B": []}
    for p in range(args.passes):
        for who in ("AB" if p % 2 == 0 else "BA"):
            med[who].append(statistics.median(tesselation_pass() if who == "A" else worker_pass()))
    a, b = statistics.median(med["A"]), statistics.median(med["B"])
    cfg = frames[0][2]
    print(f"{f0.n} particles, {cfg.count} simplices per step, {len(frames) - 1} steps per pass, {args.passes} passes "
          f"of each (A B B A), CPU per step, median over steps, per pass:")
    print("  A TesselationWrapper (2 setState + computeDeformations): "
          + " ".join(f"{1e3 * v:.2f}" for v in med["A"]) + " ms")
    print("  B worker step (Tracker.step with VTU and stats.csv):     "
          + " ".join(f"{1e3 * v:.2f}" for v in med["B"]) + " ms")
    print(f"  median: TesselationWrapper {1e3 * a:.2f} ms, worker {1e3 * b:.2f} ms, worker / TesselationWrapper "
          f"{b / a:.2f}; load {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    code = main(sys.argv[1:])
    sys.stdout.flush()
    os._exit(code)
