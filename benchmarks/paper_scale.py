"""The paper-scale run (issue #12, item 6): about 45,000 spheres in the quasi-2D LIGGGHTS biaxial, hooked, 2 ranks.

    .venv/bin/python benchmarks/paper_scale.py [--out /tmp/reftri_paper_scale] [--ab] [--analyse-only]

Runs, under ``nice``, the unmodified ``liggghts_inputs/biaxial.in`` with 150 x 300 = 45,000 spheres
(``--var nx 150 --var ny 300``) as

    mpirun --allow-run-as-root -np 2 --mca mpi_yield_when_idle 1 .venv/bin/python -m reftri liggghts \
        liggghts_inputs/biaxial.in --out OUT/hooked --var nx 150 --var ny 300 --var strain 0.008 ... \
        --rate increment --middle 0.5 1.0 --count 12000 --vtu-count 3000 --edge-diameters 6

(the loading shortened to fit a shared 2-core machine: `--strain`, `--nout`; the compaction faster and bounded:
``vcompact`` 2 m/s, at most ``maxcheck`` checks of 2,000 steps), then ``reftri validate`` on the run folder.

The hook's cost is measured as CPU time over the hooked (shear) run, from summary.json (`hooked_run_cpu`:
each rank's main thread, `time.thread_time`): LIGGGHTS' own CPU is the time spent in its ``run`` commands on
both ranks; the hook's is everything else on the ranks during the hooked run (the snapshots: packing, the
Gatherv, unpacking on rank 0; the hand-over to the worker; on rank 1 the waiting for rank 0 meanwhile, which
is counted in full: an upper bound) plus the CPU of rank 0's two hand-over threads (pickling and sending the
frames, `engine_threads_cpu_seconds`); the worker's CPU (`worker_cpu_seconds`) is given beside it and summed
in. LIGGGHTS' own per-chunk ``Loop time`` (wall) from its log is summed for the shear run as a check.

`--ab` also runs the same input without the hook (``--runs none``: the same commands through the same
driver, the shear run as one ``run``) and compares the wall time of the shear run: one A/B pair, compaction
included in both (the same trajectory), so the compaction's wall time shows how much the machine's load moved
between the two. Results go to OUT/paper_scale.json and are printed.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
INPUT = ROOT / "liggghts_inputs" / "biaxial.in"


def command(out: Path, args: argparse.Namespace, hooked: bool) -> list:
    variables = {"nx": args.nx, "ny": args.ny, "strain": args.strain, "nout": args.nout,
                 "vcompact": args.vcompact, "maxcheck": args.maxcheck, "dumpdir": out / "dumps"}
    cmd = ["nice", "-n", str(args.nice), "mpirun", "--allow-run-as-root", "-np", str(args.np),
           "--mca", "mpi_yield_when_idle", "1", sys.executable, "-m", "reftri", "liggghts", str(INPUT),
           "--out", str(out)]
    for k, v in variables.items():
        cmd += ["--var", k, str(v)]
    cmd += ["--rate", "increment", "--middle", "0.5", "1.0", "--count", str(args.count),
            "--vtu-count", str(args.vtu_count), "--edge-diameters", "6"]
    if not hooked:
        cmd += ["--runs", "none"]
    return cmd


def run(out: Path, args: argparse.Namespace, hooked: bool) -> dict:
    (out / "dumps").mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, PYTHONPATH=str(ROOT / "plugin"))
    cmd = command(out, args, hooked)
    print("$", " ".join(map(str, cmd)), flush=True)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=ROOT)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    (out / "stderr.txt").write_text(p.stderr)
    info = {"returncode": p.returncode, "wall_seconds": wall, "load_average_after": os.getloadavg()[0],
            "children_cpu_seconds": (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)}
    (out / "bench_run.json").write_text(json.dumps(info, indent=1))
    if hooked and p.returncode != 0:
        sys.exit(f"the hooked run failed ({p.returncode}):\n{p.stderr[-3000:]}")
    return info


def loop_times(log: Path) -> dict:
    """LIGGGHTS' `Loop time of X on K procs for N steps` lines, split at the start of the shear stage."""
    text = log.read_text(errors="replace")
    cut = text.find("REFTRI shear:")
    out = {}
    for name, part in (("compaction", text[:cut]), ("shear", text[cut:])):
        rows = [(float(a), int(b)) for a, b in re.findall(r"Loop time of ([0-9.eE+-]+) on \d+ procs for (\d+) steps",
                                                             part)]
        out[name] = {"seconds": sum(r[0] for r in rows), "steps": sum(r[1] for r in rows), "runs": len(rows)}
    return out


def analyse(out: Path) -> dict:
    s = json.loads((out / "summary.json").read_text())
    bench = json.loads((out / "bench_run.json").read_text())
    shear = [r for r in s["runs"] if r["hooked"]]
    res = {"n_particles": None, "bench": bench, "runs": s["runs"], "loop_times": loop_times(out / "log.liggghts")}
    if not shear:
        return res
    acc = s["hooked_run_cpu"][-1]["ranks"]
    lig_cpu = sum(r["run"] for r in acc)
    snap_cpu = sum(r["snapshot"] for r in acc)
    other_cpu = sum(r["total"] - r["run"] - r["snapshot"] for r in acc)
    threads = sum((s.get("engine_threads_cpu_seconds") or {}).values())
    hook_cpu = snap_cpu + other_cpu + threads
    worker = float(s.get("worker_cpu_seconds") or 0.0)
    res.update({
        "shear_run": shear[-1], "n_steps": s["n_steps"], "ranks_cpu": acc,
        "liggghts_cpu_seconds": lig_cpu, "snapshot_cpu_seconds": snap_cpu, "other_rank_cpu_seconds": other_cpu,
        "handover_threads_cpu_seconds": threads, "hook_cpu_seconds": hook_cpu, "worker_cpu_seconds": worker,
        "hook_fraction_cpu": hook_cpu / lig_cpu, "worker_fraction_cpu": worker / lig_cpu,
        "total_fraction_cpu": (hook_cpu + worker) / lig_cpu,
        "engine_wait_seconds": s.get("engine_wait_seconds"), "engine_waits": s.get("engine_waits"),
        "worker_step_cpu_median_seconds": s.get("worker_step_cpu_median_seconds"),
        "hook_wall_seconds": s.get("hook_seconds"), "summary_wall_seconds": s.get("wall_seconds"),
    })
    m = re.search(r"([0-9.]+) s to finish after the run", (out / "stderr.txt").read_text())
    res["worker_drain_seconds"] = float(m.group(1)) if m else None
    return res


def validate(out: Path, after: float) -> str:
    env = dict(os.environ, PYTHONPATH=str(ROOT / "plugin"))
    p = subprocess.run([sys.executable, "-m", "reftri", "validate", str(out), "--report-only", "--after",
                        str(after)], env=env,
                       capture_output=True, text=True)
    return p.stdout + p.stderr


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/reftri_paper_scale"))
    ap.add_argument("--nx", type=int, default=150)
    ap.add_argument("--ny", type=int, default=300)
    ap.add_argument("--strain", type=float, default=0.008)
    ap.add_argument("--nout", type=int, default=8)
    ap.add_argument("--after", type=float, default=0.002, help="reftri validate --after (axial strain)")
    ap.add_argument("--vcompact", type=float, default=2.0)
    ap.add_argument("--maxcheck", type=int, default=18)
    ap.add_argument("--count", type=int, default=12000)
    ap.add_argument("--vtu-count", type=int, default=3000)
    ap.add_argument("--np", type=int, default=2)
    ap.add_argument("--nice", type=int, default=10)
    ap.add_argument("--ab", action="store_true", help="also run without the hook (one A/B pair of wall times)")
    ap.add_argument("--analyse-only", action="store_true", help="only read the run folders of an earlier call")
    args = ap.parse_args()
    hooked_dir, plain_dir = args.out / "hooked", args.out / "plain"
    if not args.analyse_only:
        args.out.mkdir(parents=True, exist_ok=True)
        run(hooked_dir, args, hooked=True)
        if args.ab:
            run(plain_dir, args, hooked=False)
    r = analyse(hooked_dir)
    n = args.nx * args.ny
    sh = r["shear_run"]
    lt = r["loop_times"]
    print(f"\npaper-scale biaxial: {n} spheres, {args.np} ranks, shear run {sh['steps']} steps in "
          f"{r['n_steps']} output steps of {sh['every']} (strain {args.strain}), load average "
          f"{r['bench']['load_average_after']:.1f} at the end")
    print(f"wall: whole command {r['bench']['wall_seconds']:.0f} s; compaction {lt['compaction']['seconds']:.0f} s "
          f"of LIGGGHTS loop time ({lt['compaction']['steps']} steps); shear run {sh['seconds']:.1f} s, of which "
          f"LIGGGHTS' loop time {lt['shear']['seconds']:.1f} s ({lt['shear']['runs']} chunks); worker "
          f"{r['worker_drain_seconds']} s to finish after the run")
    print("CPU over the shear run (main threads of the ranks, s):")
    for k, a in enumerate(r["ranks_cpu"]):
        print(f"  rank {k}: LIGGGHTS run {a['run']:.1f}, snapshots {a['snapshot']:.3f}, "
              f"rest {a['total'] - a['run'] - a['snapshot']:.3f}")
    print(f"  hand-over threads on rank 0 {r['handover_threads_cpu_seconds']:.3f}; worker process "
          f"{r['worker_cpu_seconds']:.2f} (median {1e3 * (r['worker_step_cpu_median_seconds'] or 0):.0f} ms "
          f"per output step)")
    print(f"hook CPU {r['hook_cpu_seconds']:.3f} s = {100 * r['hook_fraction_cpu']:.3f} % of LIGGGHTS' "
          f"{r['liggghts_cpu_seconds']:.1f} s; worker {100 * r['worker_fraction_cpu']:.3f} %; together "
          f"{100 * r['total_fraction_cpu']:.3f} % (target: at most 1 %)")
    per_step = r["liggghts_cpu_seconds"] / sh["steps"]
    per_output = (r["hook_cpu_seconds"] + r["worker_cpu_seconds"]) / r["n_steps"]
    r["min_interval_for_1pct"] = per_output / (0.01 * per_step)
    print(f"per output step: hook + worker {1e3 * per_output:.0f} ms of CPU; LIGGGHTS {1e3 * per_step:.1f} ms of CPU "
          f"per timestep (both ranks): at most 1 % with an output step every {r['min_interval_for_1pct']:.0f} "
          f"timesteps or more (this run: {sh['every']})")
    print(f"wall: the shear run's {sh['seconds']:.1f} s less LIGGGHTS' loop time {lt['shear']['seconds']:.1f} s: "
          f"{sh['seconds'] - lt['shear']['seconds']:.2f} s ({100 * (sh['seconds'] / lt['shear']['seconds'] - 1):.2f} %) "
          "outside LIGGGHTS' runs (snapshots, hand-over, the driver)")
    print(f"worker keeping up: LIGGGHTS waited {r['engine_wait_seconds']:.2f} s for it ({r['engine_waits']} waits)")
    if (plain_dir / "summary.json").exists():
        p = analyse(plain_dir)
        shear_plain = [x for x in p["runs"] if x["where"] == sh["where"]][-1]
        comp_h, comp_p = lt["compaction"]["seconds"], p["loop_times"]["compaction"]["seconds"]
        r["ab"] = {"shear_hooked_seconds": sh["seconds"], "shear_plain_seconds": shear_plain["seconds"],
                   "compaction_hooked_seconds": comp_h, "compaction_plain_seconds": comp_p,
                   "children_cpu_hooked": r["bench"]["children_cpu_seconds"],
                   "children_cpu_plain": p["bench"]["children_cpu_seconds"]}
        print(f"A/B (one pair, hooked first): shear run wall {sh['seconds']:.1f} s hooked, "
              f"{shear_plain['seconds']:.1f} s without the hook ({100 * (sh['seconds'] / shear_plain['seconds'] - 1):+.1f} %); "
              f"the compaction, identical in both, {comp_h:.0f} s and {comp_p:.0f} s "
              f"({100 * (comp_h / comp_p - 1):+.1f} %: the machine's drift)")
    v = validate(hooked_dir, args.after)
    r["validate"] = v
    print(f"\n$ reftri validate {hooked_dir} --report-only --after {args.after}\n" + v)
    (args.out / "paper_scale.json").write_text(json.dumps(r, indent=1, default=str))


if __name__ == "__main__":
    main()
