"""Dump reading benchmark (not a test): how long a 10^6-particle frame takes to become a `Frame`.

Prints, for a LIGGGHTS-style text dump of N particles (``id type x y z vx vy vz radius c_contacts``, %g,
ids in shuffled order as LIGGGHTS writes them after atom sorting; about 83 MB at 10^6):

- `read_dump` (read + parse + checks + sort by id + Frame), CPU time, median and min of repeats, with the
  numba kernel and with the numpy fallback (np.loadtxt, what the reader did before) in the same process,
  alternating A B B A;
- the parse kernel alone;
- peak memory (tracemalloc) while iterating over a 3-frame file: one frame's worth at a time;
- a gzip-compressed frame and the same frame split into 2 per-processor files;
- VTK: legacy ASCII and binary .vtk and a binary .vtu (written by VTK through pyvista, if installed), and
  meshio's reader on the .vtu beside ours;
- read-ahead: the wall time of reading 4 frames and processing each (sampling 12,000 simplices and their L)
  serially and with `reftri.io.prefetch` (the next frame parsed in a thread while this one is processed).

Target (issue 12): 10^6 particles parsed in at most 0.5 s. The machine is shared and noisy: CPU times are
the figure to read; wall times of the read-ahead need an idle machine.

    python benchmarks/dump_parse.py [--n 1000000] [--repeat 5] [--skip-vtk] [--skip-prefetch]
"""
from __future__ import annotations

import argparse
import gzip
import os
import tempfile
import time
import tracemalloc
import warnings
from pathlib import Path

import numpy as np

from reftri.io import fastparse
from reftri.io.dumps import iter_dump_frames, read_dump

warnings.simplefilter("ignore")


def header(step: int, n: int, columns: str) -> str:
    return (f"ITEM: TIMESTEP\n{step}\nITEM: NUMBER OF ATOMS\n{n}\nITEM: BOX BOUNDS ff ff ff\n0 0.5\n0 0.5\n0 0.5\n"
            f"ITEM: ATOMS {columns} \n")


def make_frame(n: int, seed: int, ids=None):
    rng = np.random.default_rng(seed)
    ids = rng.permutation(n) + 1 if ids is None else ids
    x = rng.random((n, 3)) * 0.5
    v = rng.normal(size=(n, 3)) * 0.01
    r = rng.uniform(0.001, 0.002, n)
    c = rng.integers(0, 8, n)
    return np.column_stack([ids, np.ones(n), x, v, r, c])


COLUMNS = "id type x y z vx vy vz radius c_contacts"
FMT = "%d %d %g %g %g %g %g %g %g %d "


def write_text(path: Path, frames, steps) -> None:
    with open(path, "w") as fh:
        for data, step in zip(frames, steps):
            fh.write(header(step, len(data), COLUMNS))
            np.savetxt(fh, data, fmt=FMT)


def cpu(fn, repeat: int):
    ts = []
    for _ in range(repeat):
        t = time.process_time()
        fn()
        ts.append(time.process_time() - t)
    return float(np.median(ts)), float(min(ts))


def with_fallback(fn):
    def run():
        saved = fastparse._KERNELS
        fastparse._KERNELS = None
        try:
            return fn()
        finally:
            fastparse._KERNELS = saved
    return run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--skip-vtk", action="store_true")
    ap.add_argument("--skip-prefetch", action="store_true")
    args = ap.parse_args()
    n = args.n
    tmp = Path(tempfile.mkdtemp(prefix="reftri_dump_bench_"))
    print(f"dump_parse: N = {n:,}, numba kernel {'available' if fastparse.HAVE_NUMBA else 'NOT available'}, "
          f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}; files in {tmp}")
    one = tmp / "dump.1000.liggghts"
    write_text(one, [make_frame(n, 0)], [1000])
    size = one.stat().st_size
    read_dump(one)  # compile / load the kernel
    print(f"\ntext dump, one frame, {size / 1e6:.0f} MB, ids shuffled (CPU s, median / min of {args.repeat} each, "
          "alternating)")
    new, old = [], []
    for k in range(args.repeat):
        pair = [("numba", lambda: read_dump(one)), ("numpy", with_fallback(lambda: read_dump(one)))]
        for name, fn in (pair if k % 2 == 0 else pair[::-1]):
            t = time.process_time()
            fn()
            (new if name == "numba" else old).append(time.process_time() - t)
    print(f"  read_dump, numba kernel      {np.median(new):6.3f} / {min(new):6.3f}   (target <= 0.5 s)")
    print(f"  read_dump, numpy np.loadtxt  {np.median(old):6.3f} / {min(old):6.3f}   (the reader before: "
          "loadtxt on the block)")
    buf = one.read_bytes()
    start = buf.index(b"\n", buf.index(b"ITEM: ATOMS")) + 1
    med, mn = cpu(lambda: fastparse.parse_rows(buf, start, n, 10), args.repeat)
    print(f"  parse kernel alone           {med:6.3f} / {mn:6.3f}   ({size / 1e6 / med:.0f} MB/s)")

    sorted_file = tmp / "sorted.liggghts"
    write_text(sorted_file, [make_frame(n, 1, ids=np.arange(1, n + 1))], [0])
    med, mn = cpu(lambda: read_dump(sorted_file), args.repeat)
    print(f"  read_dump, ids in order      {med:6.3f} / {mn:6.3f}")

    gz = tmp / "dump.1000.liggghts.gz"
    gz.write_bytes(gzip.compress(buf, compresslevel=1))
    med, mn = cpu(lambda: read_dump(gz), max(2, args.repeat // 2))
    print(f"  gzip ({gz.stat().st_size / 1e6:.0f} MB)                {med:6.3f} / {mn:6.3f}")
    data = make_frame(n, 0)
    half = n // 2
    for p, part in enumerate((data[:half], data[half:])):
        write_text(tmp / f"pp.1000.{p}.liggghts", [part], [1000])
    med, mn = cpu(lambda: list(iter_dump_frames(tmp / "pp.1000.*.liggghts")), max(2, args.repeat // 2))
    print(f"  2 per-processor files        {med:6.3f} / {mn:6.3f}")

    multi = tmp / "multi.liggghts"
    write_text(multi, [make_frame(n, s) for s in range(3)], [0, 100, 200])
    tracemalloc.start()
    count = 0
    for fr in iter_dump_frames(multi):
        count += 1
        del fr
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    print(f"\nmemory: 3 frames of one {multi.stat().st_size / 1e6:.0f} MB file read in turn: peak {peak / 1e6:.0f} MB "
          f"traced ({count} frames; a frame's text is {size / 1e6:.0f} MB, its table {n * 10 * 8 / 1e6:.0f} MB)")
    multi.unlink()

    gil_bench(buf, start, n)
    if not args.skip_vtk:
        vtk_bench(tmp, n, args.repeat)
    if not args.skip_prefetch:
        prefetch_bench(tmp, n)


def gil_bench(buf: bytes, start: int, n: int) -> None:
    """Does the parse let the caller's thread run? Python loop iterations per second in the main thread
    while another thread parses the frame, against the same loop alone (1.0: the GIL is free)."""
    import threading

    def spin(seconds: float, stop=None) -> float:
        k, t0 = 0, time.perf_counter()
        while (stop is None and time.perf_counter() - t0 < seconds) or (stop is not None and not stop.is_set()):
            k += 1
        return k / (time.perf_counter() - t0)

    alone = spin(0.5)
    rates = {}
    for label, fn in (("numba kernel", lambda: fastparse.parse_rows(buf, start, n, 10)),
                      ("numpy fallback", with_fallback(lambda: fastparse.parse_rows(buf, start, n, 10)))):
        done = threading.Event()
        th = threading.Thread(target=lambda: (fn(), done.set()))
        th.start()
        rates[label] = spin(0, stop=done)
        th.join()
    print("\nGIL: a Python loop in the main thread while another thread parses the frame, iterations per second "
          "relative to the loop alone (1.0 = not held up; on a machine without a spare core about 0.5):")
    for label, r in rates.items():
        print(f"  {label:15s} {r / alone:5.2f}")


def vtk_bench(tmp: Path, n: int, repeat: int) -> None:
    try:
        import pyvista as pv
    except ImportError:
        print("\nVTK: pyvista not installed, skipped")
        return
    data = make_frame(n, 2)
    cloud = pv.PolyData(data[:, 2:5].astype(np.float32))
    cloud.point_data["id"] = data[:, 0].astype(np.int32)
    cloud.point_data["type"] = data[:, 1].astype(np.int32)
    cloud.point_data["v"] = data[:, 5:8]
    cloud.point_data["radius"] = data[:, 8]
    cloud.point_data["c_contacts"] = data[:, 9]
    files = {"legacy ASCII .vtk": (tmp / "a_1000.vtk", dict(binary=False)),
             "legacy binary .vtk": (tmp / "b_1000.vtk", dict(binary=True)),
             "XML .vtu, binary (base64)": (tmp / "c_1000.vtu", dict(binary=True, compression=None))}
    print(f"\nVTK, one frame of {n:,} particles (CPU s, median / min)")
    for label, (path, kw) in files.items():
        mesh = cloud.cast_to_unstructured_grid() if path.suffix == ".vtu" else cloud
        mesh.save(path, **kw)
        read_dump(path)
        med, mn = cpu(lambda: read_dump(path), repeat)
        print(f"  {label:28s} {med:6.3f} / {mn:6.3f}   ({path.stat().st_size / 1e6:.0f} MB)")
    try:
        import meshio
    except ImportError:
        return
    vtu = files["XML .vtu, binary (base64)"][0]
    med, mn = cpu(lambda: meshio.read(vtu), repeat)
    print(f"  meshio.read of the .vtu      {med:6.3f} / {mn:6.3f}   (arrays only: no checks, no sorting, no Frame)")
    print("  meshio on the legacy POLYDATA files: refused ('Only VTK UNSTRUCTURED_GRID ... supported'), no .vtp")


def prefetch_bench(tmp: Path, n: int) -> None:
    import reftri
    from reftri.io.prefetch import prefetch

    d = tmp / "series"
    d.mkdir()
    steps = [0, 100, 200, 300]
    for s in steps:
        write_text(d / f"dump.{s}.liggghts", [make_frame(n, 10 + s)], [s])

    def work(frame) -> None:  # what the tracker does per step, in part: sample and compute L
        x = frame.x[:, :2]
        s = reftri.sample_simplices(x, frame.radii, edge_length=0.02, count=12000, seed=1)
        reftri.velocity_gradient(x, frame.v[:, :2], s)

    def run(depth: int):
        t = time.perf_counter()
        c = time.process_time()
        for fr in prefetch(iter_dump_frames(d), depth=depth):
            work(fr)
        return time.perf_counter() - t, time.process_time() - c

    run(1)
    serial, ahead = [], []
    for k in range(4):
        for depth in ((0, 1) if k % 2 == 0 else (1, 0)):
            (serial if depth == 0 else ahead).append(run(depth))
    fr = read_dump(d / "dump.0.liggghts")[0]
    c = time.process_time()
    work(fr)
    w = time.process_time() - c
    print(f"\nread-ahead: {len(steps)} frames of {n:,}, each processed (12,000 simplices sampled, L): "
          f"processing alone {w:.2f} s CPU a frame")
    for label, runs in (("serial", serial), ("with prefetch", ahead)):
        wall = [r[0] for r in runs]
        cpus = [r[1] for r in runs]
        print(f"  {label:14s} wall {np.median(wall):6.2f} s (min {min(wall):.2f}), process CPU {np.median(cpus):6.2f} s")
    print(f"  wall saved: {np.median([r[0] for r in serial]) - np.median([r[0] for r in ahead]):.2f} s over "
          f"{len(steps)} frames (ideal: the parse time of {len(steps) - 1} frames)")


if __name__ == "__main__":
    main()
