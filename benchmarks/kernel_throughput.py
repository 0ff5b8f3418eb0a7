"""Kernel throughput benchmark (not a test): the public kernel functions beside the gather `x[s], v[s]`.

For 10^3..10^6 random simplices (2D; 3D up to --3d-max), in one run and one process, each function is timed in
A B B A pairs with the unavoidable memory gather `x[s], v[s]` of the same simplices (A = gather, B = the
function; CPU time, medians over the pairs), and reported as the ratio to the gather:

- velocity_gradient(x, v, s), velocity_gradient_from_positions(x0, x1, dt, s), shear_flow(L) (on a given L),
- the pair shear_flow(velocity_gradient(x, v, s)), the README's ten-line example,
- simplex_fields(x, v, s): L, D, W, tr L, gdot_max and its direction, quality and flags in one call,
- a plain np.linalg.inv version of L, D, W and the shear flow, for reference.

Targets (issue 12, item 5; 2D, 10^6 triangles, one core): each public function within 1.5x the gather, the
pair within 2x.

    python benchmarks/kernel_throughput.py [--max 1000000] [--3d-max 100000] [--pairs 5]
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

import reftri  # noqa: E402
from reftri.core import kinematics as K  # noqa: E402


def naive(x, v, s):
    X = (x[s[:, 1:]] - x[s[:, :1]]).transpose(0, 2, 1)
    V = (v[s[:, 1:]] - v[s[:, :1]]).transpose(0, 2, 1)
    L = V @ np.linalg.inv(X)
    D = 0.5 * (L + L.transpose(0, 2, 1))
    W = 0.5 * (L - L.transpose(0, 2, 1))
    g, th = K.shear_flow(L)
    return L, D, W, g, th


def cpu(fn) -> float:
    t = time.process_time()
    fn()
    return time.process_time() - t


def ratio_to_gather(fn, gather, pairs: int):
    """(median ms of fn, median ms of the gather, ratio) from A B B A pairs (A = gather, B = fn)."""
    ta, tb = [], []
    for _ in range(pairs):
        ta.append(cpu(gather))
        tb.append(cpu(fn))
        tb.append(cpu(fn))
        ta.append(cpu(gather))
    a, b = float(np.median(ta)), float(np.median(tb))
    return b * 1e3, a * 1e3, b / a


def random_simplices(rng, m, d):
    n = max(m // 5, 1000)
    x = rng.random((n, d))
    v = rng.random((n, d))
    # distinct vertices per simplex (random otherwise): offsets 1..n/(d+1) apart, modulo n
    steps = rng.integers(1, n // (d + 1), (m, d))
    s = np.concatenate([rng.integers(0, n, (m, 1)), steps], axis=1).cumsum(axis=1) % n
    return x, v, s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--max", type=int, default=10**6, help="largest 2D simplex count")
    ap.add_argument("--3d-max", dest="max3d", type=int, default=10**5, help="largest 3D simplex count")
    ap.add_argument("--pairs", type=int, default=5, help="A B B A pairs per function and size")
    args = ap.parse_args()
    try:
        from threadpoolctl import threadpool_info

        blas = ", ".join(f"{i['internal_api']} {i.get('num_threads')} threads" for i in threadpool_info())
    except ImportError:
        blas = "threadpoolctl not installed"
    print(f"reftri {reftri.__version__}, numpy {np.__version__}, {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores; BLAS: {blas}")
    print(f"CPU time, medians over {args.pairs} A B B A pairs with the gather x[s], v[s]; "
          "columns after 'gather ms' are ratios to it")
    rng = np.random.default_rng(0)
    K.simplex_fields(*random_simplices(rng, 100, 3))  # load the compiled 3D kernels outside the timings
    names = ("velocity_gradient", "vg_from_positions", "shear_flow", "vg + shear_flow", "simplex_fields",
             "inv() reference")
    results = {}
    for d, top in ((2, args.max), (3, args.max3d)):
        print(f"\n{d}D {'simplices':>10} {'gather ms':>10} " + " ".join(f"{n:>17}" for n in names)
              + f" {'fields Msimplex/s':>18}")
        m = 1000
        while m <= top:
            x, v, s = random_simplices(rng, m, d)
            x1 = x + 0.01 * v
            L = K.velocity_gradient(x, v, s)
            gather = lambda: (x[s], v[s])  # noqa: E731
            fns = (
                lambda: reftri.velocity_gradient(x, v, s),
                lambda: reftri.velocity_gradient_from_positions(x, x1, 0.01, s),
                lambda: reftri.shear_flow(L),
                lambda: reftri.shear_flow(reftri.velocity_gradient(x, v, s)),
                lambda: reftri.simplex_fields(x, v, s),
                lambda: naive(x, v, s),
            )
            pairs = args.pairs if m <= 10**5 or d == 2 else max(2, args.pairs // 2)
            row, tg = [], []
            for name, fn in zip(names, fns):
                if name == "inv() reference" and d == 3 and m > 10**4:
                    row.append(np.nan)
                    continue
                tb, ta, r = ratio_to_gather(fn, gather, pairs)
                row.append(r)
                tg.append(ta)
                if name == "simplex_fields":
                    rate = m / tb / 1e3
            results[(d, m)] = row
            print(f"{'':>2} {m:>10} {np.median(tg):>10.2f} " + " ".join(f"{r:>17.2f}" for r in row)
                  + f" {rate:>18.2f}")
            m *= 10
    top2 = max(k[1] for k in results if k[0] == 2)
    r = dict(zip(names, results[(2, top2)]))
    print(f"\nTargets at 2D, {top2} triangles (issue 12, item 5):")
    for name in ("velocity_gradient", "vg_from_positions", "shear_flow"):
        print(f"   {name:20s} {r[name]:5.2f}x the gather (target <= 1.5x): {'met' if r[name] <= 1.5 else 'MISSED'}")
    print(f"   {'the pair':20s} {r['vg + shear_flow']:5.2f}x the gather (target <= 2x):   "
          f"{'met' if r['vg + shear_flow'] <= 2.0 else 'MISSED'}")
    print("3D includes the certified shear-plane search (compiled), the dominant cost there.")


if __name__ == "__main__":
    main()
