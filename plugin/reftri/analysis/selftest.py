"""`reftri selftest`: the kernel on analytic cases with known answers, printing pass/fail."""
from __future__ import annotations

import argparse
from typing import Callable, List, Tuple

import numpy as np

from reftri.core import kinematics as K
from reftri.core.sampling import sample_simplices


def _well_shaped(rng: np.random.Generator, d: int, n: int = 400, m: int = 300):
    x = rng.random((n, d)) * 20.0
    s = sample_simplices(x, np.full(n, 0.5), 4.0, m, seed=rng, min_quality=0.5, warn=False)
    return x, s


def case_homogeneous(d: int) -> Callable[[], Tuple[bool, str]]:
    def run():
        rng = np.random.default_rng(10 + d)
        x, s = _well_shaped(rng, d)
        L0 = rng.normal(size=(d, d))
        v = x @ L0.T + rng.normal(size=d)
        L = K.velocity_gradient(x, v, s)
        err_v = np.abs(L - L0).max() / np.abs(L0).max()
        dt = 1e-3
        x1 = x + (x @ L0.T) * dt
        Lp = K.velocity_gradient_from_positions(x, x1, dt, s)
        exact = L0 @ np.linalg.inv(np.eye(d) + 0.5 * dt * L0)
        err_p = np.abs(Lp - exact).max() / np.abs(exact).max()
        return max(err_v, err_p) < 1e-10, f"rel. error velocity {err_v:.1e}, positions {err_p:.1e} ({len(s)} simplices)"
    return run


def case_shear_band() -> Tuple[bool, str]:
    b = np.linspace(0, np.pi, 181, endpoint=False)
    lam = np.linspace(0.1, 5.0, b.size)
    n = np.stack([np.cos(b), np.sin(b)], 1)
    t = np.stack([np.sin(b), -np.cos(b)], 1)
    L = lam[:, None, None] * t[:, :, None] * n[:, None, :]  # v = lam (x.n) t (eqs. 12-13)
    g, th = K.shear_flow(L)
    dth = np.abs(np.angle(np.exp(2j * (th - b)))) / 2
    ok = dth.max() < 1e-12 and np.abs(g - lam).max() < 1e-12
    return ok, f"{b.size} angles: max |theta - b| {dth.max():.1e} rad, max |gdot - lam| {np.abs(g - lam).max():.1e}"


def _upper_bound_3d(L: np.ndarray) -> float:
    """min over s of ||L - sI||_2 (golden section): >= |P_n L n| for every unit n (weak duality)."""
    w = np.linalg.eigvalsh(0.5 * (L + L.T))
    lo, hi = w[0], w[-1]
    phi = lambda s: np.linalg.norm(L - s * np.eye(3), 2)  # noqa: E731
    r = (np.sqrt(5.0) - 1.0) / 2.0
    best = min(phi(lo), phi(hi))
    for _ in range(80):
        c, d = hi - r * (hi - lo), lo + r * (hi - lo)
        fc, fd = phi(c), phi(d)
        best = min(best, fc, fd)
        if fc < fd:
            hi = d
        else:
            lo = c
    return best


def case_3d_brute_force() -> Tuple[bool, str]:
    rng = np.random.default_rng(3)
    L = rng.normal(size=(20, 3, 3))
    g, n, t = K.shear_flow_3d(L)
    G = rng.normal(size=(100000, 3))
    G /= np.linalg.norm(G, axis=1, keepdims=True)
    worst = 0.0
    below = 0.0
    for m in range(L.shape[0]):
        LG = G @ L[m].T
        f = np.sqrt(np.maximum(np.einsum("ki,ki->k", LG, LG) - np.einsum("ki,ki->k", G, LG) ** 2, 0))
        worst = max(worst, f.max() - g[m])  # the grid can only be below the true maximum
        below = max(below, _upper_bound_3d(L[m]) - g[m])  # nor can the kernel be below the upper bound
    planar = np.zeros((50, 3, 3))
    planar[:, :2, :2] = rng.normal(size=(50, 2, 2))
    tr = np.trace(planar, axis1=1, axis2=2)
    planar[:, 0, 0] -= tr / 2  # isochoric planar motion: the out-of-plane rate 0 lies between
    planar[:, 1, 1] -= tr / 2  # the in-plane principal rates, so the 3D max is the 2D one
    g3, _ = K.shear_flow(planar)
    g2, _ = K.shear_flow(planar[:, :2, :2])
    dp = np.abs(g3 - g2).max()
    nt = np.abs(np.einsum("mi,mi->m", n, t)).max()
    ok = worst <= 1e-9 and below <= 1e-9 and dp < 1e-9 and nt < 1e-12
    return ok, (f"grid exceeds kernel by {worst:.1e}, kernel below the bound min_s ||L - sI|| by {below:.1e}; "
                f"planar 3D vs 2D {dp:.1e}; |n.t| {nt:.0e}")


def case_no_shear_plane() -> Tuple[bool, str]:
    """Zero field, rigid rotation, isotropic L: NaN direction and FLAG_NO_SHEAR_PLANE from every path."""
    rng = np.random.default_rng(4)
    bad = []
    for d in (2, 3):
        x, s = _well_shaped(rng, d, m=50)
        W = rng.normal(size=(d, d))
        W = W - W.T
        for name, L0 in (("zero", np.zeros((d, d))), ("rotation", W), ("isotropic", 0.3 * np.eye(d))):
            f = K.simplex_fields(x, x @ L0.T + 1.0, s)
            direction = f.theta if d == 2 else f.normal
            _, direct = K.shear_flow(L0[None])
            flagged = (f.flags & K.FLAG_NO_SHEAR_PLANE) != 0
            if not (flagged.all() and np.isnan(direction).all() and np.isnan(direct).all() and f.valid.all()):
                bad.append(f"{d}D {name}")
    return not bad, "NaN direction and flag 8 for zero, rigid rotation, isotropic L in 2D and 3D" + (
        f"; failed: {', '.join(bad)}" if bad else "")


def case_degenerate() -> Tuple[bool, str]:
    x = np.array([[0, 0], [1, 0], [2, 0], [0, 1]], float)
    v = np.random.default_rng(0).normal(size=(4, 2))
    L, q, f = K.gradient_and_quality(x, v, np.array([[0, 1, 2], [0, 0, 3], [0, 3, 1]]))
    ok = (f[0] & K.FLAG_DEGENERATE) and (f[1] & K.FLAG_DEGENERATE) and np.isnan(L[:2]).all()
    ok = ok and (f[2] & K.FLAG_FLIPPED) and np.isfinite(L[2]).all()
    return bool(ok), f"flags {f.tolist()} (2 = degenerate, 1 = flipped)"


CASES: List[Tuple[str, Callable[[], Tuple[bool, str]]]] = [
    ("homogeneous field 2D (eq. 1, 7)", case_homogeneous(2)),
    ("homogeneous field 3D (eq. 1, 7)", case_homogeneous(3)),
    ("idealized shear band (eqs. 12-13)", case_shear_band),
    ("3D max shear vs brute force", case_3d_brute_force),
    ("no shear plane where dev D = 0", case_no_shear_plane),
    ("degenerate and flipped simplices", case_degenerate),
]


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("-q", "--quiet", action="store_true", help="print only the summary line")


def run(args: argparse.Namespace) -> int:
    failed = 0
    for name, fn in CASES:
        try:
            ok, detail = fn()
        except Exception as exc:  # a crash is a failure, reported
            ok, detail = False, f"raised {type(exc).__name__}: {exc}"
        failed += not ok
        if not args.quiet:
            print(f"{'PASS' if ok else 'FAIL'}  {name}: {detail}")
    print(f"selftest: {len(CASES) - failed} passed, {failed} failed")
    return 1 if failed else 0
