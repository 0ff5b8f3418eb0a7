"""The worker's CPU per output step, part by part, on real frames of the shipped scenes. A benchmark: it prints.

Issue 16 (item 3): "the worker's cost per step for 3000 tetrahedra at 1000 particles at most 10 ms, no more than
TesselationWrapper on the same state (7.5 ms)". The frames are those the YADE engine hands its worker: this
script runs the scene in YADE for a few output steps with the hand-over recorded (pickled Frames, `--capture`),
then runs the worker's Tracker (with the run folder's sinks: VTU, stats.csv) on them in this process and prints
the CPU (time.process_time) of each part, median (and mean) over the steps of `--repeat` passes (the first pass,
which loads numba's kernels, is not counted):

- sampling (`sample_simplices`), kernel (`simplex_fields`: L, D, W, gdot_max, normals),
- statistics in all (`region_statistics`), of which the particle-block errors (`ParticleBlocks`: the smooth
  field, shape gradients; `sem_columns`: per region and estimator), the area means' cell weights, the
  simplices' cells (`CellGrid.index`) and the plain and area means (`summarize_columns`' work),
- the sinks (VTU series, stats.csv).

    .venv/bin/python benchmarks/worker_step.py --capture DIR       # run the scenes in YADE (about 1-2 min)
    .venv/bin/python benchmarks/worker_step.py DIR [--repeat 3] [--set block_sem=off]

DIR/3d (yade_scripts/triaxial3d.py --n 1000 --period 200 --count 3000) and DIR/2d (yade_scripts/biaxial.py with
its defaults: 12,000 triangles, and its 20,000 persistent ones) hold the frames.

Measured (session 7, helper statsink; main before and the branch alternating A B B A, CPU, per frame the least of
4 passes, sampling left out; load 1.6-4.6): 3D 8.3-8.9 -> 7.0-7.2 ms (statistics 3.9-4.3 -> 2.8-2.9), 2D
14.6-15.0 -> 11.3-12.1 ms (statistics 10.8-11.1 -> 7.6-8.1); the same stats.csv and VTU bytes (README).

Measured (session 8, helper statsvtu: statistics and sinks; main at 9b7caa0 and the branch alternating A B B A,
`PYTHONPATH=<tree>/plugin .venv/bin/python benchmarks/worker_step.py /tmp/w2_cap --repeat 3`, CPU medians, load
1.2-3.2 on 2 shared cores): 3D statistics 3.08-3.29 -> 2.68-2.71 ms (plain and area means 0.63-0.68 -> 0.57,
regions x estimators 0.64 -> 0.51), VTU sink 1.32-1.36 -> 0.99-1.00, stats.csv 0.31-0.34 -> 0.26, so statistics
and sinks 4.7-5.0 -> 3.9-4.0 ms, the step 11.9-12.6 -> 11.2-11.3 ms; 2D (12,000 triangles) statistics 6.98-7.00
-> 6.37 ms (a second pass under more load 8.24), VTU 1.56-1.66 -> 1.41 ms. The VTU's gain is the write: the
chunks by os.writev (a few system calls instead of about two per chunk). The same stats.csv, VTU and PVD bytes
(/tmp/rows.py's hashes) and tests/test_same_numbers.py.
"""
from __future__ import annotations

import argparse
import collections
import glob
import os
import pickle
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable, Dict, List

ROOT = Path(__file__).resolve().parents[1]

#: run inside YADE: the scene script with every frame handed to a worker pickled (and the persistent set's config)
CAPTURE = '''
import os, pickle, sys
import reftri.sim.worker as W
OUT = os.environ["REFTRI_CAPTURE_DIR"]
os.makedirs(OUT, exist_ok=True)
_submit, _n = W.TrackerWorker.submit, [0]
def submit(self, frame, scalars=None):
    if "persistent" in str(self.config.out):
        p = os.path.join(OUT, "persistent_config.pkl")
        if not os.path.exists(p):
            with open(p, "wb") as fh:
                pickle.dump(self.config, fh)
    else:
        with open(os.path.join(OUT, "frame_%04d.pkl" % _n[0]), "wb") as fh:
            pickle.dump((frame, dict(scalars) if scalars else None, self.config), fh)
        _n[0] += 1
    return _submit(self, frame, scalars)
W.TrackerWorker.submit = submit
script = sys.argv[1]
sys.argv = sys.argv[1:]
g = globals()
g["__file__"], g["__name__"] = os.path.abspath(script), "__main__"
exec(compile(open(script).read(), script, "exec"), g)
'''

SCENES = {
    "3d": ["triaxial3d.py", "--n", "1000", "--period", "200", "--count", "3000", "--strain", "0.012"],
    "2d": ["biaxial.py", "--strain", "0.006", "--outputs", "4"],  # the default scene's output interval
}
PACKING = {"3d": "triax1000.yade.gz", "2d": "packing.npz"}  # the compacted packings (benchmarks/yade_overhead.py's)


def capture(folder: Path) -> None:
    with tempfile.TemporaryDirectory() as t:
        hook = Path(t) / "capture.py"
        hook.write_text(CAPTURE)
        for name, (script, *options) in SCENES.items():
            out = folder / name
            env = dict(os.environ, REFTRI_CAPTURE_DIR=str(out))
            cmd = [sys.executable, "/usr/bin/yade", "-n", "-j1", "-x", str(hook), str(ROOT / "yade_scripts" / script),
                   *options, "--out", str(Path(t) / name), "--prep-cache", str(folder / PACKING[name]), "--quiet"]
            print(f"[{name}] {' '.join(cmd[3:])}", flush=True)
            subprocess.run(cmd, env=env, check=True, capture_output=True, timeout=3600)


def profile(folder: Path, persistent: bool, repeat: int, changes: Dict[str, object]) -> Dict[str, List[float]]:
    import reftri.core.region_stats as RS
    import reftri.core.stats as S
    import reftri.core.tracker as T
    from reftri.io.sinks import prepare_run_folder, run_folder_sinks

    acc: Dict[str, float] = collections.defaultdict(float)

    def timed(name: str, fn: Callable) -> Callable:
        def wrapper(*a, **k):
            c0 = time.process_time()
            try:
                return fn(*a, **k)
            finally:
                acc[name] += time.process_time() - c0
        return wrapper

    means = "_summarize_rows" if hasattr(RS, "_summarize_rows") else "summarize_columns"  # (main before: the latter)
    saved = (T.sample_simplices, T.simplex_fields, T.region_statistics, RS.ParticleBlocks,
             S.ParticleBlocks.sem_columns, T.Tracker._material_cells, getattr(RS, means), S.CellGrid.index)
    T.sample_simplices = timed("sampling", T.sample_simplices)
    T.simplex_fields = timed("kernel", T.simplex_fields)
    T.region_statistics = timed("statistics in all", T.region_statistics)
    RS.ParticleBlocks = timed("  block SE: field, gradients", RS.ParticleBlocks)
    S.ParticleBlocks.sem_columns = timed("  block SE: regions x estimators", S.ParticleBlocks.sem_columns)
    T.Tracker._material_cells = timed("  area means' cell weights", T.Tracker._material_cells)
    setattr(RS, means, timed("  plain and area means", getattr(RS, means)))
    S.CellGrid.index = timed("  cells of the simplices", S.CellGrid.index)
    try:
        frames = [pickle.load(open(f, "rb")) for f in sorted(glob.glob(str(folder / "frame_*.pkl")))]
        config = frames[0][2]
        if persistent:
            config = pickle.load(open(folder / "persistent_config.pkl", "rb"))
        rows: Dict[str, List[float]] = collections.defaultdict(list)
        for rep in range(repeat + 1):
            with tempfile.TemporaryDirectory() as out:
                cfg = config.replace(out=out, overwrite=True, **changes)
                prepare_run_folder(Path(out), overwrite=True)
                sinks = run_folder_sinks(cfg, prepared=True)
                for s in sinks:
                    s.write = timed("sink " + type(s).__name__, s.write)
                tr = T.Tracker(cfg, sinks=sinks)
                tr.step(frames[0][0], frames[0][1])
                for f, sc, _ in frames[1:]:
                    acc.clear()
                    c0 = time.process_time()
                    tr.step(f, sc)
                    total = time.process_time() - c0
                    if rep:  # the first pass loads numba's kernels
                        rows["total"].append(total)
                        for k, v in acc.items():
                            rows[k].append(v)
                tr.close()
        n = len(rows["total"])
        return {k: v + [0.0] * (n - len(v)) for k, v in rows.items()}
    finally:
        (T.sample_simplices, T.simplex_fields, T.region_statistics, RS.ParticleBlocks,
         S.ParticleBlocks.sem_columns, T.Tracker._material_cells, _, S.CellGrid.index) = saved
        setattr(RS, means, saved[6])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("frames", nargs="?", help="folder with the captured frames (3d/, 2d/)")
    ap.add_argument("--capture", metavar="DIR", help="run the scenes in YADE and save their frames in DIR")
    ap.add_argument("--repeat", type=int, default=3, help="passes over the frames (after one uncounted)")
    ap.add_argument("--set", action="append", default=[], metavar="OPTION=VALUE",
                    help="a TrackerConfig option changed for the run (e.g. block_sem=off); repeatable")
    args = ap.parse_args(argv)
    if args.capture:
        capture(Path(args.capture))
        if not args.frames:
            args.frames = args.capture
    if not args.frames:
        ap.error("give the frames folder (or --capture DIR)")
    changes = {}
    for item in args.set:
        k, v = item.split("=", 1)
        changes[k] = v if not v.replace(".", "", 1).isdigit() else (float(v) if "." in v else int(v))
    root = Path(args.frames)
    for name, persistent in (("3d", False), ("2d", False), ("2d", True)):
        if not (root / name).is_dir() or (persistent and not (root / name / "persistent_config.pkl").exists()):
            continue
        rows = profile(root / name, persistent, args.repeat, changes)
        frame = pickle.load(open(sorted(glob.glob(str(root / name / "frame_*.pkl")))[0], "rb"))
        cfg = pickle.load(open(root / name / "persistent_config.pkl", "rb")) if persistent else frame[2]
        print(f"{name}{' persistent' if persistent else ''}: {frame[0].n} particles, {cfg.count} simplices per step, "
              f"{len(rows['total'])} steps{' ' + str(changes) if changes else ''}; CPU per step, median (mean: "
              "what a run pays, with the parts done every few steps):")
        for k, v in rows.items():
            print(f"  {k:34s} {1e3 * statistics.median(v):7.2f} ms ({1e3 * statistics.fmean(v):6.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
