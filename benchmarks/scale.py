"""Per-step cost of the Tracker against the number of particles (a benchmark: it prints figures and draws them).

Target (issue 12, item 3): at 10^6 particles and 12,000 simplices per step, at most 0.3 s per step in 3D and
0.15 s in 2D, averaged over 12 steps (so that the work done every `tiling_every` steps is included), the
first step at most 2 s, peak memory at most 2 GB for 10^6 in 3D.

The scene is the issue's: a jittered lattice (spacing 1, radii 0.35-0.5) moving with a homogeneous velocity
gradient plus noise; a Tracker with statistics only, no files (`Tracker(TrackerConfig(count=12000,
out=None))`, rate 'velocity', the 'all' region, area means on). Each (N, d) runs in a fresh process: 1 + 12
steps, timed one by one (wall and CPU), frames built beforehand. Beside them, in the same process:

- gather: collecting the same particles' ids, positions, velocities and radii in another order (a fancy-index
  copy by a random permutation, as gathering atoms by id from a simulator does): the cost of reading the
  particles once;
- frame: building the `reftri.Frame` from those arrays (its checks of every particle);
- peak: the process's peak resident memory (ru_maxrss), and how much of it came after the frames were built.

    python benchmarks/scale.py [--sizes 1e4 1e5 1e6] [--dims 2 3] [--count 12000] [--png scale.png]
    python benchmarks/scale.py --sizes 1e6 --order random   # the particles in no spatial order (a pour's ids)
    python benchmarks/scale.py --code /path/to/other/plugin   # the same on another copy of reftri
    python benchmarks/scale.py --small   # the worker's scenes: 2D 1,200 / 12,000 triangles, 3D 1,000 / 3,000
    python benchmarks/scale.py --small --compare /path/to/other/plugin --repeat 4   # A B B A against another

The first step includes what a fresh process pays once (numba's compiled kernels loaded from their cache;
the first ever run compiles them, about 10 s, which scripts/setup.sh does at install time).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def child(n: int, d: int, count: int, steps: int, seed: int, edge_diameters: float = 5.0,
          block_sem: str = "particles", order: str = "lattice") -> dict:
    """One configuration, in this process: returns the figures as a dict."""

    import reftri
    from reftri.core.config import TrackerConfig
    from reftri.core.tracker import Tracker

    rng = np.random.default_rng(seed)
    side = int(np.ceil(n ** (1.0 / d)))
    axes = [np.arange(side, dtype=np.float64)] * d
    x = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, d)[:n]
    x += rng.uniform(-0.2, 0.2, x.shape)
    radii = rng.uniform(0.35, 0.5, n)
    ids = np.arange(n, dtype=np.int64)
    if order == "random":  # the particles in no spatial order (ids given at random, e.g. by a pour), gathered by id
        x = x[rng.permutation(n)]
    L = np.zeros((d, d))
    L[0, 1], L[1, 1], L[0, 0] = 0.02, -0.01, 0.005
    frames = []
    for k in range(steps):
        v = x @ L.T + rng.normal(0.0, 1e-3, x.shape)
        frames.append(reftri.Frame(ids, x, v, radii, time=float(k), step=k))
        x = x + v
    rss_frames = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    # the gather and the frame, twice each, the best
    perm = rng.permutation(n)
    f0 = frames[0]
    gather, frame = [], []
    for _ in range(3):
        t = time.perf_counter()
        g = (f0.ids[perm], f0.x[perm], f0.v[perm], f0.radii[perm])
        gather.append(time.perf_counter() - t)
        t = time.perf_counter()
        reftri.Frame(*g, time=0.0, step=0)
        frame.append(time.perf_counter() - t)
    del g
    parts = _time_parts()
    tracker = Tracker(TrackerConfig(count=count, out=None, seed=seed, edge_diameters=edge_diameters,
                                    block_sem=block_sem))
    wall, cpu, simplices, split = [], [], [], []
    for f in frames:
        for k in parts:
            parts[k] = 0.0
        t, c = time.perf_counter(), time.process_time()
        res = tracker.step(f)
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
        split.append(dict(parts))
        simplices.append(int(res.simplices.shape[0]))
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return {"n": n, "d": d, "count": count, "wall": wall, "cpu": cpu, "split": split, "simplices": simplices,
            "gather": min(gather), "frame": min(frame), "peak_mb": peak, "peak_after_frames_mb": peak - rss_frames,
            "reftri": reftri.__file__}


def _time_parts() -> dict:
    """Wrap the Tracker's three stages to time them (CPU): sampling, kinematics (L, D, W, shear), statistics."""
    from reftri.core import tracker as T

    parts = {"sampling": 0.0, "kinematics": 0.0, "statistics": 0.0}
    names = {"sampling": "sample_simplices", "kinematics": "simplex_fields", "statistics": "region_statistics"}
    for part, name in names.items():
        fn = getattr(T, name, None)
        if fn is None:
            continue

        def timed(*a, _fn=fn, _part=part, **k):
            c = time.process_time()
            try:
                return _fn(*a, **k)
            finally:
                parts[_part] += time.process_time() - c

        setattr(T, name, timed)
    return parts


def run_config(n: int, d: int, args) -> dict:
    env = dict(os.environ)
    code = str(Path(args.code).resolve()) if args.code else str(ROOT / "plugin")
    env["PYTHONPATH"] = code + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    count = args.count if n > 10 ** 4 or args.small_count is None else args.small_count
    cmd = [sys.executable, __file__, "--child", str(n), str(d), "--count", str(count), "--steps",
           str(args.steps), "--seed", str(args.seed), "--edge-diameters", str(args.edge_diameters),
           "--block-sem", args.block_sem, "--order", args.order]
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=3600)
    if p.returncode != 0:
        raise SystemExit(f"child {n} {d}D failed:\n{p.stderr[-3000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def summary_line(r: dict) -> str:
    later = r["wall"][1:]
    later_cpu = r["cpu"][1:]
    mean = sum(later) / len(later)
    mean_cpu = sum(later_cpu) / len(later_cpu)
    part = {k: sum(s[k] for s in r["split"][1:]) / len(later) for k in r["split"][0]}
    parts = " ".join(f"{k} {v:.3f}" for k, v in part.items())
    return (f"{r['d']}D {r['n']:>9,d}  first {r['wall'][0]:6.3f} s (CPU {r['cpu'][0]:6.3f})  later: mean {mean:6.3f} s "
            f"(CPU {mean_cpu:6.3f}: {parts}), max {max(later):6.3f}  gather {r['gather']:6.3f} s  frame "
            f"{r['frame']:6.3f} s  peak {r['peak_mb']:5.0f} MB (+{r['peak_after_frames_mb']:.0f} after the frames)"
            f"  simplices {min(r['simplices'])}-{max(r['simplices'])}")


def chart(results: list, path: Path, title: str, before: list = ()) -> None:
    """Per-step cost against N, 2D and 3D: CPU (what the process itself spent) and wall time, the first step, the
    gather and the Frame of the same particles; with `before`, the same figures of another run, grey."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def mean_later(r, key):
        return sum(r[key][1:]) / len(r[key][1:])

    fig, axes = plt.subplots(1, 2, figsize=(11.5, 4.4), sharey=True)
    for ax, d in zip(axes, (2, 3)):
        rs = sorted([r for r in results if r["d"] == d], key=lambda r: r["n"])
        bs = sorted([r for r in before if r["d"] == d], key=lambda r: r["n"])
        if not rs:
            ax.set_visible(False)
            continue
        n = [r["n"] for r in rs]
        if bs:
            nb = [r["n"] for r in bs]
            ax.loglog(nb, [mean_later(r, "cpu") for r in bs], "o-", color="0.6", label="before: per step, CPU")
            ax.loglog(nb, [r["cpu"][0] for r in bs], "s--", color="0.6", label="before: first step, CPU")
        ax.loglog(n, [mean_later(r, "cpu") for r in rs], "o-", color="C0", label="per step (mean of 12), CPU")
        ax.loglog(n, [mean_later(r, "wall") for r in rs], "o:", color="C0", alpha=0.5, label="per step, wall")
        ax.loglog(n, [r["cpu"][0] for r in rs], "s--", color="C1", label="first step, CPU")
        ax.loglog(n, [r["gather"] for r in rs], "^:", color="C2", label="gather of the particles (wall)")
        ax.loglog(n, [r["frame"] for r in rs], "v:", color="C3", label="Frame from them (wall)")
        target = 0.15 if d == 2 else 0.3
        ax.axhline(target, color="grey", lw=0.8)
        ax.text(n[0], target * 1.08, f"target {target} s per step at 10^6", fontsize=8, color="grey")
        ax.set_title(f"{d}D, {rs[0]['count']} simplices per step")
        ax.set_xlabel("particles N")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("seconds")
    axes[0].legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=float, nargs="+", default=[1e4, 3e4, 1e5, 3e5, 1e6])
    ap.add_argument("--dims", type=int, nargs="+", default=[2, 3])
    ap.add_argument("--count", type=int, default=12000)
    ap.add_argument("--steps", type=int, default=13, help="steps per run: the first, then the ones averaged")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--edge-diameters", type=float, default=5.0, help="simplex edge in mean diameters")
    ap.add_argument("--block-sem", default="particles", choices=("particles", "off"),
                    help="the Tracker's block_sem option ('off': no particle-block errors, whose fits are per particle)")
    ap.add_argument("--order", default="lattice", choices=("lattice", "random"),
                    help="the frames' particle order: the lattice's rows (default), or random (ids with no spatial "
                         "order, as after a pour: every pass over the particles then misses the cache)")
    ap.add_argument("--small", action="store_true",
                    help="the worker's scenes instead: 2D 1,200 particles with 12,000 triangles of 5.6 diameters "
                         "(the default YADE scene: 8 d50 of its disks), 3D 1,000 with 3,000 tetrahedra of 5 "
                         "(the triaxial), 41 steps")
    ap.add_argument("--small-count", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--compare", default="", help="with --small: the plugin folder of another reftri, run A B B A")
    ap.add_argument("--repeat", type=int, default=4, help="with --compare: runs of each")
    ap.add_argument("--png", default="scale.png", help="chart file ('' for none)")
    ap.add_argument("--json", default="", help="also write the raw figures here")
    ap.add_argument("--before", default="", help="a --json file of another run, drawn beside (grey)")
    ap.add_argument("--code", default="", help="the plugin folder of the reftri to measure (default: this one)")
    ap.add_argument("--child", nargs=2, type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(child(args.child[0], args.child[1], args.count, args.steps, args.seed, args.edge_diameters,
                               args.block_sem, args.order)))
        return 0
    print(f"# {platform.node()} {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
          f"load {os.getloadavg()[0]:.1f}; python {platform.python_version()}; code "
          f"{args.code or ROOT / 'plugin'}")
    results = []
    if args.small:
        for n, d, count, ed in ((1200, 2, 12000, 5.6), (1000, 3, 3000, 5.0)):
            sub = argparse.Namespace(**{**vars(args), "count": count, "edge_diameters": ed, "small_count": None,
                                        "steps": max(args.steps, 41)})
            if not args.compare:
                r = run_config(n, d, sub)
                results.append(r)
                print(summary_line(r), flush=True)
                continue
            # A B, B A, ...: this code against another, the per-step CPU of each stage, medians over the runs
            runs = {"this": [], "other": []}
            for k in range(args.repeat):
                for who in (("this", "other") if k % 2 == 0 else ("other", "this")):
                    alt = argparse.Namespace(**{**vars(sub), "code": args.compare if who == "other" else args.code})
                    runs[who].append(run_config(n, d, alt))
            med = {}
            for who, rs in runs.items():
                per = [sum(r["cpu"][1:]) / len(r["cpu"][1:]) for r in rs]
                parts = {k: float(np.median([sum(s[k] for s in r["split"][1:]) / len(r["split"][1:]) for r in rs]))
                         for k in rs[0]["split"][0]}
                med[who] = float(np.median(per))
                print(f"{d}D {n:,d} / {count}: {who:5s} per step CPU median {1e3 * med[who]:6.1f} ms "
                      f"(" + ", ".join(f"{k} {1e3 * v:.1f}" for k, v in parts.items()) + f") over {len(rs)} runs "
                      f"{[round(1e3 * p, 1) for p in per]}", flush=True)
            print(f"{d}D {n:,d}: this / other = {med['this'] / med['other']:.2f}", flush=True)
        return 0
    for d in args.dims:
        for n in args.sizes:
            r = run_config(int(n), d, args)
            results.append(r)
            print(summary_line(r), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    if args.png:
        before = json.loads(Path(args.before).read_text()) if args.before else []
        chart(results, Path(args.png), f"reftri Tracker per step, {args.code or ROOT / 'plugin'} "
              f"(load {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs)", before)
        print(f"chart: {args.png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
