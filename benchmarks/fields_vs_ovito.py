"""Per-particle strain-rate fields: reftri's incident simplices against OVITO's AtomicStrainModifier.

The case of issue #15: 45,000 polydisperse disks (radii 1:3, area fraction 0.84) in a 50 x 100 box, two
frames a small step apart, no contact data given to either method:

* band: an idealized shear band (method.md eqs. 12-13) of half-width 5 spacings at 55 deg, lam = 1;
* rattlers: homogeneous motion (L0 of `reftri.analysis.cases`, |L0 dt| = 1e-3), except 5 % of the
  particles, moved by 0.1 spacing in random directions.

At each resolution R (in mean spacings a) OVITO runs with cutoff R a, reftri with incident simplices of
edge ``--edge-factor`` x R a (default 0.7: equal band accuracy, see the README), ``--per-point`` simplices
per particle and the robust combination. Both are timed in ONE process, interleaved (A B B A ...), on the
same arrays, in the given (random) particle order and in spatial order (sorted by cells of 2 spacings, as
DEM codes store particles); the figures are the median wall time and the median CPU time of the process (all
its threads: on a machine shared with other jobs the CPU time is the steadier measure). OVITO uses its own threads (all cores
unless OVITO_THREAD_COUNT is set before the run; ``--ovito-threads 1`` re-runs this script in a child
with it set), reftri numba's (both cores). Errors: RMS of |L - L_exact|_F / scale over the particles that
are not rattlers, band: over all.

    python benchmarks/fields_vs_ovito.py                 # the table (a few minutes)
    python benchmarks/fields_vs_ovito.py --quick          # N = 5000, 3 repeats
"""
from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import time

import numpy as np


def issue_case(name: str, n: int = 45000, seed: int = 0):
    """(x0, x1, dt, L_exact, scored mask, scale, spacing) of the issue's case `name` ('band' or 'rattlers')."""
    from scipy.linalg import expm

    from reftri.analysis import cases as C

    x, r, (w, h) = C.disk_packing(n, seed=seed, aspect=2.0)
    x = x * (50.0 / w)
    spacing = math.sqrt(50.0 * 100.0 / n)
    c = 0.5 * (x.min(axis=0) + x.max(axis=0))
    if name == "band":
        b = math.radians(55.0)
        nn = np.array([math.cos(b), math.sin(b)])
        t = np.array([math.sin(b), -math.cos(b)])
        s = (x - c) @ nn
        hw = 5.0 * spacing
        v = np.clip(s, -hw, hw)[:, None] * t
        dt = 1e-3
        L = np.zeros((n, 2, 2))
        L[np.abs(s) < hw] = np.outer(t, nn)
        return x - 0.5 * dt * v, x + 0.5 * dt * v, dt, L, np.ones(n, bool), 1.0, spacing
    L0 = C.L0_2D
    scale = float(np.linalg.norm(L0))
    dt = 1e-3 / scale
    rng = np.random.default_rng(seed + 7)
    rattler = np.zeros(n, bool)
    rattler[rng.choice(n, int(round(0.05 * n)), replace=False)] = True
    x1 = c + (x - c) @ expm(L0 * dt).T
    ang = rng.uniform(0, 2 * np.pi, int(rattler.sum()))
    x1[rattler] += 0.1 * spacing * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    return x, x1, dt, np.broadcast_to(L0, (n, 2, 2)).copy(), ~rattler, scale, spacing


def rms(L, L_exact, ok, scale) -> float:
    e = np.linalg.norm(L[ok] - L_exact[ok], axis=(1, 2)) / scale
    return float(np.sqrt(np.mean(e * e)))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=45000)
    p.add_argument("--resolutions", default="2,3,4,6,8", help="R in mean spacings (OVITO cutoff R a)")
    p.add_argument("--edge-factor", type=float, default=0.7, help="reftri simplex edge = factor x R a")
    p.add_argument("--per-point", type=float, default=None, help="simplices per particle (default: the library's)")
    p.add_argument("--combine", default="robust", choices=["robust", "mean"])
    p.add_argument("--repeats", type=int, default=7, help="interleaved pairs per configuration")
    p.add_argument("--quick", action="store_true", help="N = 5000, 3 repeats")
    p.add_argument("--ovito-threads", type=int, default=None,
                   help="set OVITO_THREAD_COUNT (re-runs this script in a child process with it set)")
    p.add_argument("--reftri-threads", type=int, default=None,
                   help="numba threads for reftri (default: all); with --ovito-threads 1 and --reftri-threads 1 the "
                        "CPU times compare the work of each on one core, the steadiest figure on a loaded machine")
    p.add_argument("--no-ovito", action="store_true")
    args = p.parse_args(argv)
    if args.ovito_threads is not None and os.environ.get("OVITO_THREAD_COUNT") != str(args.ovito_threads):
        env = dict(os.environ, OVITO_THREAD_COUNT=str(args.ovito_threads))
        return subprocess.call([sys.executable, __file__] + [a for a in (argv or sys.argv[1:])], env=env)
    if args.quick:
        args.n, args.repeats = 5000, 3

    from reftri.core import particle_fields as PF

    have_ovito = False
    if not args.no_ovito:
        try:
            from reftri.analysis.methods.ovito import central_L, ovito_deformation_gradient

            have_ovito = True
        except Exception:
            pass
        try:
            import ovito  # noqa: F401
        except Exception as exc:
            print(f"OVITO not importable ({exc}); reftri only", file=sys.stderr)
            have_ovito = False
    try:
        import numba

        if args.reftri_threads:
            numba.set_num_threads(min(args.reftri_threads, numba.config.NUMBA_NUM_THREADS))
        threads = numba.get_num_threads()
    except ImportError:
        threads = 1
    print(f"N = {args.n}; reftri: numba {'yes' if PF.HAVE_NUMBA else 'no'} ({threads} threads), per_point "
          f"{args.per_point or PF.PER_POINT:g}, combine {args.combine}, edge = {args.edge_factor:g} R; OVITO threads: "
          f"{os.environ.get('OVITO_THREAD_COUNT', 'all')} ({os.cpu_count()} cores); load {os.getloadavg()[0]:.2f}")
    resolutions = [float(r) for r in args.resolutions.split(",")]
    rows = []
    for name in ("band", "rattlers"):
        x0, x1, dt, Lx, scored, scale, a = issue_case(name, args.n)
        n = x0.shape[0]
        cell = np.floor((x0 - x0.min(axis=0)) / (2 * a)).astype(np.int64)
        spatial = np.lexsort((cell[:, 0], cell[:, 1]))
        for R in resolutions:
            for order, perm in (("given", np.arange(n)), ("spatial", spatial)):
                a0, a1 = np.ascontiguousarray(x0[perm]), np.ascontiguousarray(x1[perm])
                xm, vm = 0.5 * (a0 + a1), (a1 - a0) / dt
                kw = dict(dt=dt, combine=args.combine)
                if args.per_point:
                    kw["per_point"] = args.per_point

                def run_reftri():
                    return PF.particle_field(xm, vm, args.edge_factor * R * a, **kw).L

                def run_ovito():
                    F, ok = ovito_deformation_gradient(a0, a1, R * a)
                    L = np.full_like(F, np.nan)
                    L[ok] = central_L(F[ok], dt)
                    return L

                run_reftri()  # warm-up (and numba compilation, cached on disk)
                if have_ovito:
                    run_ovito()
                tr, to, cr, co = [], [], [], []
                for k in range(args.repeats):
                    pair = ((run_reftri, tr, cr), (run_ovito, to, co)) if have_ovito else ((run_reftri, tr, cr),)
                    for fn, acc, cpu in (pair if k % 2 == 0 else pair[::-1]):
                        c = time.process_time()
                        t = time.perf_counter()
                        out = fn()
                        acc.append(time.perf_counter() - t)
                        cpu.append(time.process_time() - c)  # all threads of this process
                        if fn is run_reftri:
                            Lr = out
                        else:
                            Lo = out
                inv = np.argsort(perm)
                okm = scored[perm]
                row = dict(case=name, R=R, order=order, reftri_ms=1e3 * np.median(tr), reftri_cpu=1e3 * np.median(cr),
                           reftri_rms=rms(Lr, Lx[perm], okm & np.isfinite(Lr).all(axis=(1, 2)), scale))
                if have_ovito:
                    row.update(ovito_ms=1e3 * np.median(to), ovito_cpu=1e3 * np.median(co),
                               ovito_rms=rms(Lo, Lx[perm], okm & np.isfinite(Lo).all(axis=(1, 2)), scale),
                               ovito_invalid=int((~np.isfinite(Lo).all(axis=(1, 2))).sum()))
                del inv
                rows.append(row)
                line = (f"{name:8s} R={R:g}a {order:7s}  reftri {row['reftri_ms']:7.1f} ms (CPU {row['reftri_cpu']:6.1f})"
                        f"  RMS {row['reftri_rms']:.4f}")
                if have_ovito:
                    line += (f"   OVITO {row['ovito_ms']:7.1f} ms (CPU {row['ovito_cpu']:6.1f})  RMS {row['ovito_rms']:.4f}"
                             f"   speed-up wall {row['ovito_ms'] / row['reftri_ms']:.2f}x CPU "
                             f"{row['ovito_cpu'] / row['reftri_cpu']:.2f}x")
                print(line, flush=True)
    if have_ovito:
        print("\n| case | R | order | OVITO wall / CPU ms | reftri wall / CPU ms | speed-up wall / CPU | RMS OVITO | RMS reftri |")
        print("|---|---|---|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['case']} | {r['R']:g}a | {r['order']} | {r['ovito_ms']:.1f} / {r['ovito_cpu']:.1f} | "
                  f"{r['reftri_ms']:.1f} / {r['reftri_cpu']:.1f} | {r['ovito_ms'] / r['reftri_ms']:.2f}x / "
                  f"{r['ovito_cpu'] / r['reftri_cpu']:.2f}x | {r['ovito_rms']:.4f} | {r['reftri_rms']:.4f} |")
    print(f"load at end {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
