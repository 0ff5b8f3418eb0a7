"""Kernel throughput benchmark (not a test): simplices per second for L, D, W, gdot_max and theta together.

Prints, for 10^3..10^6 random simplices in 2D and 3D, the kernel time beside the time of the unavoidable
memory gather `x[s], v[s]` measured in the same run, and a plain `np.linalg.inv` version for reference.
Target (issue 2): 2D, 10^6 triangles, kernel <= 2x gather time, on one core.

    python benchmarks/kernel_throughput.py [--max 1000000] [--repeat 7] [--3d-max 100000]
"""
from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

import reftri
from reftri.core import kinematics as K


def best_of(fn, repeat):
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts)), float(min(ts))


def naive(x, v, s):
    X = (x[s[:, 1:]] - x[s[:, :1]]).transpose(0, 2, 1)
    V = (v[s[:, 1:]] - v[s[:, :1]]).transpose(0, 2, 1)
    L = V @ np.linalg.inv(X)
    D = 0.5 * (L + L.transpose(0, 2, 1))
    W = 0.5 * (L - L.transpose(0, 2, 1))
    g, th = K.shear_flow_2d(L) if x.shape[1] == 2 else K.shear_flow(L)
    return L, D, W, g, th


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--max", type=int, default=10**6, help="largest 2D simplex count")
    ap.add_argument("--3d-max", dest="max3d", type=int, default=10**5, help="largest 3D simplex count")
    ap.add_argument("--repeat", type=int, default=7)
    args = ap.parse_args()
    try:
        from threadpoolctl import threadpool_info

        blas = ", ".join(f"{i['internal_api']} {i.get('num_threads')} threads" for i in threadpool_info())
    except ImportError:
        blas = "threadpoolctl not installed"
    print(f"reftri {reftri.__version__}, numpy {np.__version__}, {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores; BLAS: {blas}")
    print("times: median of", args.repeat, "runs (single-threaded numpy ufuncs)")
    print(f"{'dim':>3} {'simplices':>10} {'gather ms':>10} {'kernel ms':>10} {'ratio':>6} {'Msimplex/s':>11} "
          f"{'inv() ms':>9} {'inv ratio':>9}")
    rng = np.random.default_rng(0)
    for d, top in ((2, args.max), (3, args.max3d)):
        m = 1000
        while m <= top:
            n = max(m // 5, 1000)
            x = rng.random((n, d))
            v = rng.random((n, d))
            # distinct vertices per simplex (random otherwise): offsets 1..n/(d+1) apart, modulo n
            steps = rng.integers(1, n // (d + 1), (m, d))
            s = np.concatenate([rng.integers(0, n, (m, 1)), steps], axis=1).cumsum(axis=1) % n
            tg, _ = best_of(lambda: (x[s], v[s]), args.repeat)
            rep = args.repeat if d == 2 or m <= 10**4 else 3
            tk, _ = best_of(lambda: K.simplex_fields(x, v, s), rep)
            tn, _ = best_of(lambda: naive(x, v, s), rep) if m <= 10**6 else (np.nan, np.nan)
            print(f"{d:>3} {m:>10} {tg * 1e3:>10.2f} {tk * 1e3:>10.2f} {tk / tg:>6.2f} {m / tk / 1e6:>11.2f} "
                  f"{tn * 1e3:>9.2f} {tn / tg:>9.2f}")
            m *= 10
    print("3D includes the shear-flow maximization over planes (grid + Newton), the dominant cost there.")


if __name__ == "__main__":
    main()
