"""The worker's step against YADE's TesselationWrapper on the same states, side by side (A B C C B A).

Issue 16 (item 3): "The worker's cost per step for 3000 tetrahedra at 1000 particles at most 10 ms, no more
than TesselationWrapper on the same state". The states are the frames the YADE engine hands its worker in the
3D triaxial (`benchmarks/worker_step.py --capture DIR` saves them: DIR/3d/frame_*.pkl). Passes over every
pair of consecutive frames (k-1, k) alternate in the order A B C C B A ..., so that a drift of the shared
machine cancels; each runs where it runs in a simulation, TesselationWrapper in a YADE process, the worker's
step in a process of its own (in one process, TesselationWrapper's allocations before each worker pass made
the worker's steps 25 % dearer):

- A, TesselationWrapper: the spheres placed at frame k-1, `setState(0)`, placed at frame k, `setState(1)`,
  `computeDeformations()` (the placing of the spheres, which a simulation does anyway, is not counted), in
  a YADE process started for the pass (`--tw-pass`), after one uncounted pass;
- B, the worker's step: `Tracker.step(frame k)` with the run folder's sinks (VTU series, stats.csv), as the
  worker runs it (numba's kernels are loaded by an uncounted first pass);
- C, the same step without the files (no sinks: sampling, kernel and statistics), what TesselationWrapper's
  computeDeformations compares with most closely (it writes nothing). B is the figure the issue's target is for.

CPU time (time.process_time; YADE at -j1 runs no other thread here), median over the steps of each pass and
over the passes, and the ratios B / A and C / A of the medians.

    .venv/bin/python benchmarks/tw_vs_worker.py DIR/3d [--passes 4]
"""
from __future__ import annotations

import argparse
import glob
import os
import pickle
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "plugin"))


def load_frames(folder: str) -> list:
    frames = [pickle.load(open(f, "rb")) for f in sorted(glob.glob(os.path.join(folder, "frame_*.pkl")))]
    if len(frames) < 2:
        raise SystemExit(f"{folder}: fewer than two frames")
    if frames[0][0].dim != 3:
        raise SystemExit(f"{folder}: 2D frames; TesselationWrapper is 3D")
    return frames


def tesselation_pass(folder: str) -> list:
    """Inside YADE: the spheres of the frames, then per pair of frames the CPU of TesselationWrapper's two
    setState and computeDeformations (one uncounted pass first)."""
    import yade
    from yade import utils  # noqa: F401

    frames = load_frames(folder)
    f0 = frames[0][0]
    O = yade.Omega()
    O.bodies.append([yade.utils.sphere(tuple(map(float, p)), float(r)) for p, r in zip(f0.x, f0.radii)])
    order = {int(i): k for k, i in enumerate(f0.ids)}
    positions = []
    for f, _, _ in frames:
        if len(f.ids) != len(order):
            raise SystemExit("the frames do not hold the same particles")
        positions.append([(order[int(i)], yade.Vector3(*map(float, p))) for i, p in zip(f.ids, f.x)])

    def place(k: int) -> None:
        for b, p in positions[k]:
            O.bodies[b].state.pos = p

    times = []
    for rep in range(2):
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
            if rep:
                times.append(time.process_time() - c2 + c1 - c0)
    return times


def worker_pass(frames: list, files: bool = True) -> list:
    """The worker's Tracker (run folder sinks, or none: `files` False) over the frames: CPU of each step after
    the first."""
    from reftri.core.tracker import Tracker
    from reftri.io.sinks import prepare_run_folder, run_folder_sinks

    times = []
    with tempfile.TemporaryDirectory() as out:
        cfg = frames[0][2].replace(out=out, overwrite=True)
        prepare_run_folder(Path(out), overwrite=True)
        tr = Tracker(cfg, sinks=run_folder_sinks(cfg, prepared=True) if files else [])
        tr.step(frames[0][0], frames[0][1])
        for f, sc, _ in frames[1:]:
            c0 = time.process_time()
            tr.step(f, sc)
            times.append(time.process_time() - c0)
        tr.close()
    return times


def run_tesselation(folder: str) -> float:
    """A YADE process for one TesselationWrapper pass: the median of its steps' CPU."""
    cmd = [sys.executable, "/usr/bin/yade", "-n", "-j1", "-x", str(Path(__file__).resolve()), folder, "--tw-pass"]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    found = [line for line in p.stdout.splitlines() if line.startswith("TW_MEDIAN ")]
    if p.returncode != 0 or not found:
        raise SystemExit(f"the TesselationWrapper pass failed:\n{p.stdout[-2000:]}\n{p.stderr[-2000:]}")
    return float(found[-1].split()[1])


def main(argv) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("frames", help="folder with frame_*.pkl (benchmarks/worker_step.py --capture DIR: DIR/3d)")
    ap.add_argument("--passes", type=int, default=4, help="passes of each (A B C C B A ...), after one uncounted")
    ap.add_argument("--tw-pass", action="store_true", help=argparse.SUPPRESS)  # inside YADE: one A pass
    args = ap.parse_args(argv)
    if args.tw_pass:
        print("TW_MEDIAN", statistics.median(tesselation_pass(args.frames)), flush=True)
        return 0
    frames = load_frames(args.frames)
    worker_pass(frames)  # numba's kernels loaded
    med = {"A": [], "B": [], "C": []}
    for p in range(args.passes):
        for who in ("ABC" if p % 2 == 0 else "CBA"):
            med[who].append(run_tesselation(args.frames) if who == "A"
                            else statistics.median(worker_pass(frames, files=who == "B")))
    a, b, c = (statistics.median(med[k]) for k in "ABC")
    f0, cfg = frames[0][0], frames[0][2]
    print(f"{f0.n} particles, {cfg.count} simplices per step, {len(frames) - 1} steps per pass, {args.passes} passes "
          f"of each (A B C C B A), CPU per step, median over steps, per pass:")
    print("  A TesselationWrapper (2 setState + computeDeformations, in YADE): "
          + " ".join(f"{1e3 * v:.2f}" for v in med["A"]) + " ms")
    print("  B worker step (Tracker.step with VTU and stats.csv, own process): "
          + " ".join(f"{1e3 * v:.2f}" for v in med["B"]) + " ms")
    print("  C worker step without files (sampling, kernel, statistics): "
          + " ".join(f"{1e3 * v:.2f}" for v in med["C"]) + " ms")
    print(f"  median: TesselationWrapper {1e3 * a:.2f} ms, worker {1e3 * b:.2f} ms, worker / TesselationWrapper "
          f"{b / a:.2f}; without files {1e3 * c:.2f} ms, {c / a:.2f}; load {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    code = main(sys.argv[1:])
    sys.stdout.flush()
    os._exit(code)
