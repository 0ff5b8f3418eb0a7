"""What the reftri engine costs a YADE run, with a spare core and without one. A benchmark: it prints figures.

Targets (issue 16, item 4), on the 2D default scene (yade_scripts/biaxial.py with its defaults: 1,200 clumps,
12,000 triangles per step for the statistics, 3,000 of them in each VTU, 20,000 persistent, 100 output
steps) and on the 3D triaxial (yade_scripts/triaxial3d.py, 1,000 spheres, 3,000 tetrahedra every 200
iterations):
- with a spare core ("idle"): the wall time within 1 % of the run without the engine;
- with no spare core ("busy": another process keeps the second core busy): within 5 %, which needs the
  engine's total CPU (its time in YADE's thread, the hand-over threads and the worker processes) within
  5 % of YADE's own CPU time.

Each scene runs from one compacted packing (--prep-cache), alternately without the engine (A) and with it
(B), in the order A B B A A B ..., so that a slow drift of the machine cancels in the pairs. Printed per
run: the phase's wall time (with the engine: plus the wait for the worker at close), YADE's process CPU
time over the phase, the engine's CPU (YADE's thread + hand-over threads + workers), the waiting the
engine recorded, and the machine's load (load average, and the CPU the rest of the machine used during
the run). At the end, per scene and machine state: the paired wall-time changes and the ratio of the
engine's total CPU to YADE's own (YADE's process CPU in the run without the engine); as a check on the figures
the runs report themselves, the kernel's count of every process of a run (getrusage of the children: YADE and
the workers it waited for, start-up included), with minus without, over YADE's own; the workers' CPU per output
step and the waiting.

    .venv/bin/python benchmarks/yade_overhead.py [--scenes 2d,3d] [--machine idle,busy] [--repeat 2]

Relative figures only: the machine this was written on is shared (2 cores), and its load is printed.
YADE runs at -j1 (reproducible: the trajectories with and without the engine are the same).
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Dict, List, Optional

ROOT = Path(__file__).resolve().parents[1]
QUICK_MODE = False
YADE = "/usr/bin/yade"

SCENES = {
    # name: (script, phase name in the scene's summary, options of every run, cache file name)
    "2d": ("biaxial.py", "shear", [], "packing.npz"),
    "3d": ("triaxial3d.py", "loading", ["--n", "1000", "--period", "200", "--count", "3000"], "triax1000.yade.gz"),
}


def cpu_jiffies() -> tuple:
    """(busy, total) jiffies of the whole machine, from /proc/stat."""
    with open("/proc/stat") as fh:
        parts = [int(v) for v in fh.readline().split()[1:]]
    idle = parts[3] + parts[4]
    return sum(parts) - idle, sum(parts)


QUICK = {"2d": ["--n", "300", "--strain", "0.01", "--outputs", "10"], "3d": ["--n", "300", "--strain", "0.01"]}


#: more options of every run of a scene (--options SCENE="..."), e.g. the engine's count or the output period
EXTRA: Dict[str, List[str]] = {}


def run_scene(scene: str, out: Path, cache: Path, engine: bool, extra: Optional[List[str]] = None) -> Dict:
    script, phase, options, _ = SCENES[scene]
    options = options + EXTRA.get(scene, [])
    if QUICK_MODE:
        options = options + QUICK[scene]
    cmd = [sys.executable, YADE, "-n", "-j1", "-x", str(ROOT / "yade_scripts" / script), "--out", str(out),
           "--prep-cache", str(cache), "--quiet", *options, *(extra or [])]
    if not engine:
        cmd.append("--no-reftri")
    busy0, total0 = cpu_jiffies()
    load0 = os.getloadavg()[0]
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=3600)
    wall = time.perf_counter() - t0
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    # every process of the run (YADE and the workers it waited for), counted by the kernel: the check on the
    # figures the run reports itself
    rusage_cpu = (ru1.ru_utime + ru1.ru_stime) - (ru0.ru_utime + ru0.ru_stime)
    busy1, total1 = cpu_jiffies()
    if p.returncode != 0:
        raise SystemExit(f"scene failed ({' '.join(cmd)}):\n{p.stdout[-2000:]}\n{p.stderr[-2000:]}")
    s = json.loads((out / "summary.json").read_text())
    sc = s.get("scene", s)
    row = {"wall": sc["wall_time_s"][phase], "yade_cpu": (sc.get("cpu_time_s") or {})[phase],
           "process_wall": wall, "load": 0.5 * (load0 + os.getloadavg()[0]), "rusage_cpu": rusage_cpu}
    # CPU of the whole machine during the run, in cores (2 = both busy), less this run's own
    machine_cores = (busy1 - busy0) / max(total1 - total0, 1) * os.cpu_count()
    if engine:
        workers = [s.get("worker_cpu_seconds") or 0.0] + [o.get("worker_cpu_seconds") or 0.0 for o in s.get("also", [])]
        threads = sum((s.get("engine_threads_cpu_seconds") or {}).values())
        row.update(engine_thread=s["engine_cpu_seconds"], handover_threads=threads, workers=sum(workers),
                   wait=s.get("engine_wait_seconds", 0.0) + sum(o.get("engine_wait_seconds") or 0.0
                                                              for o in s.get("also", [])),
                   close_wait=s.get("engine_close_wait_seconds", 0.0), behind=bool(s.get("worker_behind")),
                   n_steps=s["n_steps"])
        row["engine_cpu"] = row["engine_thread"] + row["handover_threads"] + row["workers"]
        row["wall"] += row["close_wait"]  # the run is over when the worker has finished
        own = row["yade_cpu"] + row["workers"]
    else:
        own = row["yade_cpu"]
    row["others_cores"] = max(0.0, machine_cores - own / max(wall, 1e-9))
    return row


def describe(n: str, r: Dict) -> str:
    text = (f"{n:>6}: {r['wall']:6.1f} s wall, YADE CPU {r['yade_cpu']:6.1f} s; load avg {r['load']:.1f}, "
            f"rest of the machine {r['others_cores']:.2f} cores")
    if "engine_cpu" in r:
        text += (f"; engine CPU {r['engine_cpu']:.2f} s (YADE's thread {r['engine_thread']:.2f}, hand-over threads "
                 f"{r['handover_threads']:.2f}, workers {r['workers']:.2f}), waited {r['wait']:.1f} s + "
                 f"{r['close_wait']:.1f} s at close{', worker behind (reported)' if r['behind'] else ''}")
    return text


def spinner() -> subprocess.Popen:
    """Another process that keeps one core busy (at the same priority as YADE)."""
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def bench(scene: str, machine: str, repeat: int, tmp: Path) -> Dict:
    cache = tmp / SCENES[scene][3]
    if not cache.exists():
        print(f"[{scene}] preparing the packing (cached for every run) ...", flush=True)
        warm = ["--strain", "0.001", "--outputs", "2"] if scene == "2d" else ["--strain", "0.001"]
        run_scene(scene, tmp / f"{scene}_warmup", cache, False, warm)
    rows: Dict[str, List[Dict]] = {"none": [], "engine": []}
    busy = spinner() if machine == "busy" else None
    try:
        for k in range(repeat):
            for n in (("none", "engine") if k % 2 == 0 else ("engine", "none")):
                r = run_scene(scene, tmp / f"{scene}_{machine}_{n}_{k}", cache, n == "engine")
                rows[n].append(r)
                print(f"[{scene} {machine}] run {k + 1} " + describe(n, r), flush=True)
    finally:
        if busy is not None:
            busy.kill()
            busy.wait()
    A, B = rows["none"], rows["engine"]
    walls = [100 * (b["wall"] - a["wall"]) / a["wall"] for a, b in zip(A, B)]
    cpus = [100 * b["engine_cpu"] / a["yade_cpu"] for a, b in zip(A, B)]
    yade_cpu = [100 * (b["yade_cpu"] - a["yade_cpu"]) / a["yade_cpu"] for a, b in zip(A, B)]
    # the whole runs' CPU (kernel's count over YADE and its workers, start-up included) with minus without
    rusage = [100 * (b["rusage_cpu"] - a["rusage_cpu"]) / a["yade_cpu"] for a, b in zip(A, B)]
    steps = [b["n_steps"] for b in B]
    per_step = [1e3 * b["workers"] / max(b["n_steps"], 1) for b in B]
    res = {"scene": scene, "machine": machine, "wall_change_pct": walls, "engine_cpu_pct_of_yade": cpus,
           "yade_cpu_change_pct": yade_cpu, "rusage_extra_pct_of_yade": rusage, "worker_ms_per_step": per_step,
           "waited_s": [b["wait"] for b in B], "load": [r["load"] for r in A + B],
           "others_cores": [r["others_cores"] for r in A + B]}
    target = 1.0 if machine == "idle" else 5.0
    print(f"[{scene} {machine}] wall time with/without the engine, pairs: {', '.join(f'{w:+.1f}' for w in walls)} %, "
          f"median {statistics.median(walls):+.1f} % (target {target:.0f} %); engine's total CPU / YADE's own: "
          f"{', '.join(f'{c:.1f}' for c in cpus)} %, median {statistics.median(cpus):.1f} %; YADE's process CPU "
          f"change {', '.join(f'{c:+.1f}' for c in yade_cpu)} %; all processes' CPU (getrusage), with minus without, "
          f"/ YADE's own: {', '.join(f'{c:.1f}' for c in rusage)} %; worker CPU per output step "
          f"{', '.join(f'{c:.0f}' for c in per_step)} ms ({steps[0]} steps); waited "
          f"{', '.join(f'{w:.1f}' for w in res['waited_s'])} s; load average {min(res['load']):.1f}-"
          f"{max(res['load']):.1f}, rest of the machine {min(res['others_cores']):.2f}-"
          f"{max(res['others_cores']):.2f} cores", flush=True)
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", default="2d,3d")
    ap.add_argument("--machine", default="idle,busy", help="idle (a spare core), busy (a spinner on the other core)")
    ap.add_argument("--repeat", type=int, default=2, help="pairs per scene and machine state (A B, B A, ...)")
    ap.add_argument("--keep", default="", help="folder for the runs and the packings (kept; default: a temporary one)")
    ap.add_argument("--json", default="", help="write the results here")
    ap.add_argument("--quick", action="store_true", help="tiny scenes (checks that the benchmark runs; no figures)")
    ap.add_argument("--options", action="append", default=[], metavar='SCENE="OPTIONS"',
                    help='more options of every run of a scene, after its own: 3d="--count 1000" (repeatable)')
    args = ap.parse_args(argv)
    for item in args.options:
        scene, _, text = item.partition("=")
        if scene not in SCENES:
            ap.error(f"--options {item!r}: the scene is one of {', '.join(SCENES)}")
        EXTRA.setdefault(scene, []).extend(text.split())
    global QUICK_MODE
    QUICK_MODE = args.quick
    results = []
    with tempfile.TemporaryDirectory(prefix="reftri_overhead_") as t:
        tmp = Path(args.keep) if args.keep else Path(t)
        tmp.mkdir(parents=True, exist_ok=True)
        for scene in args.scenes.split(","):
            for machine in args.machine.split(","):
                results.append(bench(scene, machine, args.repeat, tmp))
    print("\nsummary (median of the pairs):")
    for r in results:
        print(f"  {r['scene']} {r['machine']:>4}: wall {statistics.median(r['wall_change_pct']):+.1f} %, engine CPU "
              f"{statistics.median(r['engine_cpu_pct_of_yade']):.1f} % of YADE's (all processes, getrusage: "
              f"{statistics.median(r['rusage_extra_pct_of_yade']):.1f} %), worker "
              f"{statistics.median(r['worker_ms_per_step']):.0f} ms CPU per step, load average "
              f"{statistics.median(r['load']):.1f}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
