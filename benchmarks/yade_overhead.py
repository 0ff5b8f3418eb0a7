"""Wall-time cost of the reftri engine on the default YADE biaxial scene. A benchmark: it prints figures.

Target (issue 3): the engine adds at most 1 % to the wall time of the default scene at 3,000 triangles per
output step and 100 output steps, VTU writing included.

The scene runs alternately without the engine (--no-reftri) and with it, --repeat times each, at -j1 (as
`scripts/run-biaxial` runs it; --threads 2 lets YADE's second thread share a core with the engine's worker
process), from the same compacted packing (--prep-cache). Printed for every run: the shear phase's wall time
and YADE's own CPU time; at the end the medians, their difference, and the differences within each pair of
neighbouring runs, taken in the order A B, B A, A B, ... so that a slow drift of the machine cancels.
Configurations with the engine: "issue" = --count 3000 --vtu-count 0 --persistent-count 0 (the issue's figure)
and, with --defaults, the scene's defaults (12,000 triangles for the statistics, 3,000 of them in each VTU,
20,000 persistent). Also printed: the engine's own time in YADE's thread and the worker processes' CPU time,
from summary.json.

    .venv/bin/python benchmarks/yade_overhead.py [--repeat 4] [--defaults] [--threads 1]

YADE runs at -j1 are reproducible (at -j2 the order of OpenMP reductions varies, so the trajectories differ
slightly too). Even so, on the 2-vCPU VM this was written on the same run took 57-72 s from one run to the
next, in CPU time as in wall time (the host's load), so a 1 % effect needs many pairs; the spread of the
pairs says how far to trust the median. Keep the machine otherwise idle.
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
YADE = "/usr/bin/yade"
CONFIGS = {
    "issue": ["--count", "3000", "--vtu-count", "0", "--persistent-count", "0"],
    "defaults": [],
}


def run_scene(out: Path, extra, threads: int, cache: Path) -> dict:
    cmd = [sys.executable, YADE, "-n", f"-j{threads}", "-x", str(ROOT / "yade_scripts" / "biaxial.py"),
           "--out", str(out), "--prep-cache", str(cache), "--quiet", *extra]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
    if p.returncode != 0:
        raise SystemExit(f"scene failed ({' '.join(cmd)}):\n{p.stdout[-2000:]}\n{p.stderr[-2000:]}")
    s = json.loads((out / "summary.json").read_text())
    scene = s.get("scene", s)
    row = {"shear": scene["wall_time_s"]["shear"], "engine": s.get("engine_seconds"),
           "worker_cpu": None, "cpu": (scene.get("cpu_time_s") or {}).get("shear")}
    cpu = [s.get("worker_cpu_seconds")] + [o.get("worker_cpu_seconds") for o in s.get("also", [])]
    if "engine_seconds" in s and all(c is not None for c in cpu):
        row["worker_cpu"] = sum(cpu)
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=4)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--defaults", action="store_true", help="also time the scene's default engine configuration")
    args = ap.parse_args(argv)
    names = ["none", "issue"] + (["defaults"] if args.defaults else [])
    times = {n: [] for n in names}
    extras = {n: [] for n in names}
    with tempfile.TemporaryDirectory(prefix="reftri_overhead_") as tmp:
        tmp = Path(tmp)
        cache = tmp / "packing.npz"
        run_scene(tmp / "warmup", ["--no-reftri", "--strain", "0.001", "--outputs", "2"], args.threads, cache)
        for k in range(args.repeat):
            # A B, then B A, ...: a machine that speeds up or slows down over the runs (this VM's CPU time per
            # run drifts by up to 20 %) biases the pairs one way in even rounds and the other way in odd ones
            for n in (names if k % 2 == 0 else names[::-1]):
                extra = ["--no-reftri"] if n == "none" else CONFIGS[n]
                r = run_scene(tmp / f"{n}_{k}", extra, args.threads, cache)
                times[n].append(r["shear"])
                extras[n].append(r)
                eng = "" if r["engine"] is None else (f"; engine {r['engine']:.2f} s in YADE's thread, workers "
                                                      f"{r['worker_cpu']:.1f} s CPU")
                cpu = "" if r["cpu"] is None else f" (YADE process CPU {r['cpu']:.1f} s)"
                print(f"run {k + 1} {n:>8}: shear {r['shear']:.1f} s{cpu}{eng}", flush=True)
    base = statistics.median(times["none"])
    print(f"\nshear-phase wall time, median of {args.repeat} at -j{args.threads}: without the engine {base:.1f} s "
          f"(runs {', '.join(f'{t:.1f}' for t in times['none'])})")
    for n in names[1:]:
        m = statistics.median(times[n])
        eng = statistics.median(r["engine"] for r in extras[n])
        cpu = statistics.median(r["worker_cpu"] for r in extras[n])
        pairs = [100 * (t - t0) / t0 for t, t0 in zip(times[n], times["none"])]
        cpus = [(r["cpu"], r0["cpu"]) for r, r0 in zip(extras[n], extras["none"])]
        if all(a is not None and b is not None for a, b in cpus):
            cp = [100 * (a - b) / b for a, b in cpus]
            print(f"  YADE process CPU time over the shear ({n} against none, pairs): "
                  f"{', '.join(f'{d:+.1f}' for d in cp)} %, median {statistics.median(cp):+.1f} %")
        print(f"  with the engine ({n}): {m:.1f} s, {100 * (m - base) / base:+.1f} % "
              f"(runs {', '.join(f'{t:.1f}' for t in times[n])}); paired differences "
              f"{', '.join(f'{d:+.1f}' for d in pairs)} %, median {statistics.median(pairs):+.1f} %; "
              f"engine in YADE's thread {eng:.2f} s = {100 * eng / base:.2f} %; worker processes {cpu:.1f} s CPU = "
              f"{100 * cpu / base:.1f} % of one core")
    return 0


if __name__ == "__main__":
    sys.exit(main())
