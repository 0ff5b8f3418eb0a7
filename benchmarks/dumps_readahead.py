"""`reftri dumps` with and without read-ahead, side by side (issue #12, item 4): the spare core parses the next frame.

    .venv/bin/python benchmarks/dumps_readahead.py [--n 1000000] [--frames 4] [--repeat 2]

Writes `--frames` LIGGGHTS text dumps (``id type x y z vx vy vz radius c_contacts``, %g, ids shuffled as
LIGGGHTS writes them) of a 2D jittered lattice (spacing 1, radii 0.35-0.5) moving with a homogeneous velocity
gradient plus noise, then runs the command itself in this process,

    reftri dumps DIR --out OUT --dim 2 --count 12000 --vtu-count 3000 --overwrite

A: as shipped (`reftri.io.prefetch`: the next frame is read and parsed in a thread, the parse kernel releases
the GIL), B: the same with the read-ahead off (``prefetch`` with depth 0: read, then process, in turn), in the
order A B B A, `--repeat` times. Printed: wall and process CPU of each, their medians, and the wall saved per
frame against the parse time of one frame (`read_dump` alone, CPU). The wall time is the figure the read-ahead
changes (CPU stays the same: the same work on two cores); on a loaded machine it needs a free core to show.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import reftri.io.prefetch as prefetch_module
from reftri.cli import main as reftri_main
from reftri.io.dumps import read_dump

COLUMNS = "id type x y z vx vy vz radius c_contacts"


def write_frames(d: Path, n: int, frames: int, seed: int = 0) -> list:
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n)))
    g = np.stack(np.meshgrid(np.arange(side, dtype=float), np.arange(side, dtype=float), indexing="ij"),
                 -1).reshape(-1, 2)[:n]
    x = g + rng.uniform(-0.2, 0.2, g.shape)
    radii = rng.uniform(0.35, 0.5, n)
    L = np.array([[0.005, 0.02], [0.0, -0.01]])
    paths = []
    for k in range(frames):
        v = x @ L.T + rng.normal(0.0, 1e-3, x.shape)
        order = rng.permutation(n)
        table = np.column_stack([order + 1, np.ones(n), x[order], np.zeros(n), v[order], np.zeros(n),
                                 radii[order], rng.integers(2, 6, n)])
        p = d / f"dump.{k * 100}.liggghts"
        lo, hi = x.min(0) - 1, x.max(0) + 1
        with open(p, "w") as fh:
            fh.write(f"ITEM: TIMESTEP\n{k * 100}\nITEM: NUMBER OF ATOMS\n{n}\nITEM: BOX BOUNDS ff ff ff\n"
                     f"{lo[0]} {hi[0]}\n{lo[1]} {hi[1]}\n-1 1\nITEM: ATOMS {COLUMNS} \n")
            np.savetxt(fh, table, fmt="%d %d %g %g %g %g %g %g %g %d")
        # re-ordered back: the frames follow the same particles
        x = x + v * 1.0
        paths.append(p)
    return paths


@contextlib.contextmanager
def readahead(on: bool):
    saved = prefetch_module.prefetch
    if not on:
        prefetch_module.prefetch = lambda items, depth=1: saved(items, depth=0)
    try:
        yield
    finally:
        prefetch_module.prefetch = saved


def run_command(d: Path, out: Path, on: bool) -> tuple:
    argv = ["dumps", str(d), "--out", str(out), "--dim", "2", "--count", "12000", "--vtu-count", "3000",
            "--overwrite", "--timestep", "1e-3"]
    sink = io.StringIO()
    with readahead(on), contextlib.redirect_stderr(sink), contextlib.redirect_stdout(sink):
        t, c = time.perf_counter(), time.process_time()
        status = reftri_main(argv)
        wall, cpu = time.perf_counter() - t, time.process_time() - c
    if status != 0:
        sys.exit(f"reftri dumps failed ({status}):\n{sink.getvalue()[-2000:]}")
    return wall, cpu


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--repeat", type=int, default=2, help="A B B A groups")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="reftri_readahead_"))
    d = tmp / "dumps"
    d.mkdir()
    paths = write_frames(d, args.n, args.frames)
    read_dump(paths[0])  # numba kernels loaded
    parse = []
    for _ in range(3):
        c = time.process_time()
        read_dump(paths[0])
        parse.append(time.process_time() - c)
    run_command(d, tmp / "warm", True)  # the Tracker's kernels loaded
    res = {True: [], False: []}
    for r in range(args.repeat):
        for on in (True, False, False, True):
            res[on].append(run_command(d, tmp / f"out_{int(on)}", on))
    print(f"reftri dumps on {args.frames} text frames of {args.n:,} particles (2D, {paths[0].stat().st_size / 1e6:.0f} MB "
          f"each), 12,000 triangles per step; {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}; "
          f"A B B A x {args.repeat}")
    print(f"  parse of one frame (read_dump, CPU): median {np.median(parse):.3f} s")
    for on in (True, False):
        w = [x[0] for x in res[on]]
        c = [x[1] for x in res[on]]
        label = "A read-ahead (as shipped)" if on else "B without read-ahead    "
        print(f"  {label}: wall {' '.join(f'{x:.2f}' for x in w)} s (median {np.median(w):.2f}); "
              f"CPU median {np.median(c):.2f} s")
    wa, wb = np.median([x[0] for x in res[True]]), np.median([x[0] for x in res[False]])
    pairs = [b[0] - a[0] for a, b in zip(res[True], res[False])]
    print(f"  wall saved by the read-ahead: {wb - wa:.2f} s of {wb:.2f} s ({100 * (1 - wa / wb):.0f} %), "
          f"{(wb - wa) / (args.frames - 1):.2f} s per frame after the first (pairs: "
          f"{' '.join(f'{p:+.2f}' for p in pairs)} s); ideal: one parse per frame, {np.median(parse):.2f} s")


if __name__ == "__main__":
    main()
