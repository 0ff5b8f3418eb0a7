"""3D kernel benchmark (not a test): speed and accuracy of the shear-flow search, and what a step costs.

Prints
1. the options for the 3D shear search, by CPU time per tetrahedron on one core: the previous kernel (numpy,
   400-direction grid + Newton), the floor of any vectorized-numpy eigen approach (one LAPACK `eigh` of a
   (M, 3, 3) stack; the dual method needs at least two decompositions per matrix), the compiled certified
   kernel (numba), and the same code without numba (plain Python);
2. accuracy on the random and adversarial families of tests/test_kernel3d.py (>= 10^4 matrices, scales
   1e-6..1e6): how far below U = min_s ||L - sI||_2 each kernel stays (U >= the true maximum for every s,
   weak duality; found independently by golden section on LAPACK eigvalsh), whether the value is attained
   (|P_n L n| at the returned normal) and n.t;
3. simplex_fields 3D (L, D, W, tr L, gdot_max, normal, tangent, quality, flags) for 10^5 tetrahedra
   (target: at most 0.1 s on one core), with its parts, before and after;
4. the kinematics part of a worker step: 3000 tetrahedra at 1000 particles (issue 16: 10 ms per step in all,
   sampling included, which is not measured here).

Times are CPU times (time.process_time), median of repeats, single-threaded BLAS.

    python benchmarks/kernel3d.py [--m 100000] [--repeat 5] [--family-size 800]
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

import reftri  # noqa: E402
from reftri.core import kernel3d  # noqa: E402
from reftri.core import kinematics as K  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))
from previous_shear3d import previous_shear_flow_3d  # noqa: E402
from test_kernel3d import families, grid_max_over_n, spectral_norm, upper_bound  # noqa: E402


def cpu_time(fn, repeat):
    ts = []
    for _ in range(repeat):
        t = time.process_time()
        fn()
        ts.append(time.process_time() - t)
    return float(np.median(ts))


def previous_simplex_fields(x, v, s):
    """simplex_fields 3D as it was before: numpy cofactor inverse, then the grid + Newton search."""
    E = K._edges(x[s])
    L, det = K._gradient_from_edges(E, K._edges(v[s]))
    L, q, flags = K._flag_degenerate(L, E, det, K.DEGENERATE_QUALITY)
    g, n, t = previous_shear_flow_3d(L)
    return L, K.rate_of_deformation(L), K.spin(L), K.trace(L), g, n, t, q, flags


def random_tetrahedra(rng, m, n):
    x = rng.random((n, 3))
    v = rng.normal(size=(n, 3))
    steps = rng.integers(1, n // 4, (m, 3))
    s = np.concatenate([rng.integers(0, n, (m, 1)), steps], axis=1).cumsum(axis=1) % n
    return x, v, s


def no_numba_time(m):
    """CPU seconds per matrix of the same kernel run as plain Python (NUMBA_DISABLE_JIT=1), in a subprocess."""
    code = (
        "import time, numpy as np\n"
        "from reftri.core import kernel3d\n"
        f"L = np.random.default_rng(0).normal(size=({m}, 3, 3))\n"
        "t = time.process_time(); kernel3d.shear_flow(L, 1e-10); print((time.process_time() - t) / len(L))\n"
    )
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600)
    return float(out.stdout.strip().splitlines()[-1]) if out.returncode == 0 else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--m", type=int, default=10**5, help="tetrahedra for the throughput (section 3)")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--family-size", type=int, default=800, help="matrices per adversarial family (13 families)")
    args = ap.parse_args()
    import numba

    print(f"reftri {reftri.__version__}, numpy {np.__version__}, numba {numba.__version__} "
          f"(compiled: {kernel3d.HAVE_NUMBA}), {platform.processor() or platform.machine()}, {os.cpu_count()} cores")
    rng = np.random.default_rng(0)
    K.shear_flow_3d(rng.normal(size=(10, 3, 3)))  # compile / load the cache outside the timings
    K.simplex_fields(*random_tetrahedra(rng, 10, 1000))

    # ------------------------------------------------------------------ 1. options
    print("\n1. Options for the 3D shear search: CPU time per tetrahedron, 10^4 random Gaussian L, one core")
    L4 = rng.normal(size=(10**4, 3, 3))
    t_prev = cpu_time(lambda: previous_shear_flow_3d(L4), max(1, args.repeat // 2)) / len(L4)
    t_eigh = cpu_time(lambda: np.linalg.eigh(L4 + L4.transpose(0, 2, 1)), args.repeat) / len(L4)
    t_new = cpu_time(lambda: K.shear_flow_3d(L4), args.repeat) / len(L4)
    t_py = no_numba_time(500)
    print(f"   previous kernel (numpy: 400-direction grid + Newton, 1bca98a) {t_prev * 1e6:9.2f} us")
    print(f"   one numpy LAPACK eigh of the (M, 3, 3) stack                  {t_eigh * 1e6:9.2f} us"
          "   (floor of a vectorized numpy dual method: >= 2 per matrix)")
    print(f"   compiled certified kernel (numba)                             {t_new * 1e6:9.2f} us")
    print(f"   the same kernel without numba (plain Python)                  {t_py * 1e6:9.2f} us")

    # ------------------------------------------------------------------ 2. accuracy
    fam = families(np.random.default_rng(20240611), args.family_size)
    L = np.concatenate(list(fam.values()))
    print(f"\n2. Accuracy on {len(L)} matrices ({len(fam)} families of {args.family_size}, scales 1e-6..1e6): "
          "(U - gdot)/|L|_2 with U = min_s ||L - sI||_2 >= the maximum")
    U = upper_bound(L)
    grid = grid_max_over_n(L)
    scale = spectral_norm(L)
    g, n, t, no_plane, gap, its = K._shear_flow_3d(L)
    gp, _, _ = previous_shear_flow_3d(L)
    Ln = np.einsum("mij,mj->mi", L, n)
    attained = np.abs(np.linalg.norm(Ln - np.einsum("mi,mi->m", n, Ln)[:, None] * n, axis=1) - g) / scale
    nt = np.abs(np.einsum("mi,mi->m", n, t))
    print(f"   {'family':38s} {'previous':>9s} {'new':>9s} {'new cert.':>9s} {'attained':>9s} {'|n.t|':>8s} "
          f"{'iter':>5s} {'no plane':>8s}")
    m = args.family_size
    for i, k in enumerate(fam):
        sl = slice(i * m, (i + 1) * m)
        ok = ~no_plane[sl]
        print(f"   {k:38s} {((U - gp) / scale)[sl].max():9.1e} {((U - g) / scale)[sl].max():9.1e} "
              f"{(gap / scale)[sl].max():9.1e} {attained[sl][ok].max(initial=0):9.1e} "
              f"{nt[sl][ok].max(initial=0):8.1e} {its[sl].mean():5.2f} {int((~ok).sum()):8d}")
    worst_new, worst_prev = ((U - g) / scale).max(), ((U - gp) / scale).max()
    print(f"   all: new kernel at most {worst_new:.1e} |L| below U (target 1e-9), at most "
          f"{((g - U) / scale).max():.1e} above it (rounding); previous kernel up to {worst_prev:.1e} below; "
          f"max over a 3000-normal grid minus the new kernel: {((grid - g) / scale).max():.1e} |L| (never above)")
    print("   ('new cert.' is the kernel's own bound on the shortfall; 'no plane': FLAG_NO_SHEAR_PLANE, "
          "direction NaN)")

    # ------------------------------------------------------------------ 3. throughput
    M = args.m
    x, v, s = random_tetrahedra(rng, M, max(M // 5, 1000))
    Lf = K.velocity_gradient(x, v, s)
    print(f"\n3. simplex_fields 3D for {M} random tetrahedra ({x.shape[0]} particles), CPU ms, median of "
          f"{args.repeat}")
    parts = [
        ("gather x[s], v[s] (reference)", lambda: (x[s], v[s])),
        ("L, quality, flags (compiled)", lambda: kernel3d.gradient_and_quality(x, v, s, K.DEGENERATE_QUALITY)),
        ("D, W, tr L (numpy)", lambda: (K.rate_of_deformation(Lf), K.spin(Lf), K.trace(Lf))),
        ("gdot_max, normal, tangent (compiled)", lambda: K.shear_flow_3d(Lf)),
        ("simplex_fields, all of it", lambda: K.simplex_fields(x, v, s)),
    ]
    for name, fn in parts:
        print(f"   {name:40s} {cpu_time(fn, args.repeat) * 1e3:9.1f}")
    t_before = cpu_time(lambda: previous_simplex_fields(x, v, s), 1)
    print(f"   {'before (numpy L + previous kernel)':40s} {t_before * 1e3:9.1f}")
    print(f"   valid tetrahedra: {np.isfinite(Lf).all(axis=(1, 2)).mean():.0%} (degenerate ones skip the search); "
          f"target: all of it at most 100 ms")

    # ------------------------------------------------------------------ 4. worker step
    n_part, n_tet = 1000, 3000
    xp = rng.random((n_part, 3)) * 10.0
    r = np.full(n_part, 0.5)
    st = reftri.sample_simplices(xp, r, 3.0, n_tet, seed=1, warn=False)
    L0 = rng.normal(size=(3, 3)) * 0.01
    vp = xp @ L0.T + rng.normal(size=xp.shape) * 1e-3
    t_step = cpu_time(lambda: K.simplex_fields(xp, vp, st), 21)
    t_step_before = cpu_time(lambda: previous_simplex_fields(xp, vp, st), 5)
    print(f"\n4. Kinematics of one worker step: {len(st)} tetrahedra at {n_part} particles (sampled, "
          f"edge 3 radii): simplex_fields {t_step * 1e3:.2f} ms CPU (before: {t_step_before * 1e3:.1f} ms); "
          "sampling not included")

    print(f"\nChoice: the certified dual kernel, compiled with numba ({t_new * 1e6:.2f} us per tetrahedron, at most "
          f"{worst_new:.0e} |L| below the maximum).")
    print("The dual min_s ||L - sI||_2 makes the search a convex problem in one variable with a cheap optimality")
    print("certificate (its start s0 = (d_max + d_min)/2 is exact for symmetric L), so the accuracy is proven per")
    print("matrix. It needs 3x3 eigen-decompositions with branches (well separated or not, certified or not): one")
    print(f"numpy LAPACK eigh of the stack costs {t_eigh * 1e6:.2f} us per matrix, so a vectorized numpy version")
    print("needing two or more cannot meet 1 us; the previous vectorized grid search costs "
          f"{t_prev * 1e6:.0f} us and stops up to {worst_prev:.0e} |L| short.")
    print(f"Without numba the same code runs as plain Python ({t_py * 1e6:.0f} us per tetrahedron).")


if __name__ == "__main__":
    main()
