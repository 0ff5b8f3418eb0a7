"""Test cases with known answers for strain estimators (`reftri bench`, and for users).

Every case returns a `Case`: a frame with velocities (or a frame pair and dt),
the exact L at every particle of the first frame, masks (where the error is
measured, in-band, rattlers...) and the scale errors are relative to.

Synthetic particles come from `disk_packing`: a dense polydisperse disk
packing, radii uniform over a 1:3 range, area fraction about 0.84, made
quickly from a jittered hexagonal lattice relaxed by a few dozen vectorized
overlap-removal sweeps. It is not mechanically stable (some overlap remains),
which does not matter for kinematics. Lengths are in mean diameters (d_mean = 1).
All synthetic cases are polydisperse (1:3): that is the "non-uniform sizes" condition.

Contacts (hence coordination numbers, ``frame.extra['coordination']``) are
derived from the geometry as in DEM from the contact network: two particles are
in contact when their gap is below ``contact_tol`` (0.05 d_mean). In the rattler
case the designated rattlers are small particles that are shrunk to fit loosely
inside their cage, so they lose their contacts the way rattlers do. Estimators
that exclude rattlers compute ``rattler_mask(coordination)`` themselves (fewer
than d contacts); they are never handed the true mask (``masks['rattler']``),
which is only used to score. About 3 % of other particles also have fewer than
2 contacts and are excluded as well (harmless: they move affinely).

Accuracy cases: `homogeneous` (pure shear plus spin, exact for every linear
method), `shear_band` (method.md eqs. 12-13 inside a band, continuous velocity),
`rattlers`, `noisy`. Stability cases: `collinear`, `coplanar`, `duplicates`,
`flipped`, `large_increment`, `missing`, `sparse_region`. DEM frames: `dem_frames` (converter: `dem_npz_from_run` for a YADE
``yade_scripts/biaxial.py`` run folder with ``--save-positions``).
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Any, Dict, Optional, Tuple

import numpy as np
from scipy.linalg import expm
from scipy.spatial import cKDTree

from reftri.core.frame import Frame

#: default velocity gradient: pure shear (principal axes at 20 deg) plus a spin W12 = 0.3
L0_2D = np.array([[0.6, 0.8], [0.2, -0.6]])
L0_3D = np.array([[0.6, 0.5, -0.2], [0.1, -0.4, 0.3], [0.2, -0.1, -0.2]])

#: gap below which two particles count as touching, in mean diameters
CONTACT_TOL = 0.05


@dataclass
class Case:
    """One test case.

    frame : the (first) frame; frame1, dt : the second frame and interval (None for velocity cases).
    L_exact : (N, d, d) exact L at the particles of `frame` (at the evaluation
        configuration); NaN where undefined.
    masks : bool (N,) arrays. ``evaluate``: where errors are scored (always present);
        ``band``: inside the shear band; ``rattler``: the designated rattlers; others per case.
    scale : |L|_F used to make errors relative.
    kind : 'accuracy', 'stability' or 'dem'.
    expect : what a correct estimator should do here (for the stability table).
    meta : case parameters (and e.g. D22_bc for DEM frames).
    """

    name: str
    frame: Frame
    L_exact: np.ndarray
    masks: Dict[str, np.ndarray]
    scale: float
    description: str = ""
    frame1: Optional[Frame] = None
    dt: Optional[float] = None
    kind: str = "accuracy"
    expect: str = ""
    meta: Dict[str, Any] = field(default_factory=dict)

    @property
    def n(self) -> int:
        return self.frame.n

    def estimate(self, estimator):
        """Run an estimator (`reftri.methods.Estimator`) on this case at the particle centres."""
        return estimator.estimate(self.frame, self.frame1, dt=self.dt)


# ----------------------------------------------------------------------------- packing
@functools.lru_cache(maxsize=8)
def _packing_cached(n: int, radius_ratio: float, phi: float, seed: int, sweeps: int, aspect: float):
    rng = np.random.default_rng(seed)
    r0 = 0.5 / ((1.0 + radius_ratio) / 2.0)  # mean diameter 1
    r = rng.uniform(r0, radius_ratio * r0, n)
    area = float(np.sum(np.pi * r * r) / phi)
    width = math.sqrt(area / aspect)
    height = area / width
    a = math.sqrt(area / n / (math.sqrt(3.0) / 2.0))  # hexagonal lattice spacing
    nx = int(math.ceil(width / a)) + 2
    ny = int(math.ceil(height / (a * math.sqrt(3.0) / 2.0))) + 2
    I, J = np.meshgrid(np.arange(nx), np.arange(ny))
    sites = np.stack([(I + 0.5 * (J % 2) + 0.25) * a, (J + 0.5) * a * math.sqrt(3.0) / 2.0], -1).reshape(-1, 2)
    sites = sites[(sites[:, 0] < width) & (sites[:, 1] < height)]
    if sites.shape[0] < n:  # rounding at the box edge: a few random extra sites
        extra = rng.uniform((0, 0), (width, height), (n - sites.shape[0], 2))
        sites = np.concatenate([sites, extra])
    x = sites[rng.choice(sites.shape[0], n, replace=False)] + rng.uniform(-0.25, 0.25, (n, 2)) * a
    hi = np.array([width, height])
    skin = 0.5
    reach = 2.0 * r.max() + skin
    x_ref = None
    for _ in range(sweeps):
        if x_ref is None or np.abs(x - x_ref).max() > 0.5 * skin:
            pairs = cKDTree(x).query_pairs(reach, output_type="ndarray")
            i, j = pairs[:, 0], pairs[:, 1]
            x_ref = x.copy()
        dx = x[j] - x[i]
        dist = np.sqrt(np.einsum("pk,pk->p", dx, dx))
        ov = r[i] + r[j] - dist
        m = ov > 0
        im, jm = i[m], j[m]
        share = 1.0 / (r[im] ** 2 + r[jm] ** 2)  # lighter particles move more
        push = (ov[m] / np.maximum(dist[m], 1e-12))[:, None] * dx[m]
        move = np.zeros_like(x)
        for k in range(2):
            move[:, k] -= np.bincount(im, push[:, k] * r[jm] ** 2 * share, n)
            move[:, k] += np.bincount(jm, push[:, k] * r[im] ** 2 * share, n)
        x = np.clip(x + move, r[:, None], hi - r[:, None])
    x.setflags(write=False)
    r.setflags(write=False)
    return x, r, (width, height)


def disk_packing(
    n: int, *, radius_ratio: float = 3.0, phi: float = 0.84, seed: int = 0, sweeps: int = 40, aspect: float = 1.0
) -> Tuple[np.ndarray, np.ndarray, Tuple[float, float]]:
    """A dense polydisperse 2D disk packing: (positions (n, 2), radii (n,), (width, height)).

    Radii uniform in [r0, radius_ratio * r0] with mean diameter 1; the box of aspect
    height/width = `aspect` holds area fraction `phi`. A jittered hexagonal lattice
    relaxed by `sweeps` vectorized overlap-removal sweeps (about 3 s for 45,000
    particles): dense and disordered, not mechanically stable. Cached per arguments.
    """
    x, r, box = _packing_cached(int(n), float(radius_ratio), float(phi), int(seed), int(sweeps), float(aspect))
    return x.copy(), r.copy(), box


def contact_coordination(x: np.ndarray, radii: np.ndarray, tol: float = CONTACT_TOL) -> np.ndarray:
    """Number of contacts per particle: neighbours with gap |x_i - x_j| - r_i - r_j < tol."""
    pairs = cKDTree(x).query_pairs(2.0 * radii.max() + tol, output_type="ndarray")
    if pairs.size == 0:
        return np.zeros(x.shape[0], dtype=np.int64)
    i, j = pairs[:, 0], pairs[:, 1]
    gap = np.sqrt(((x[j] - x[i]) ** 2).sum(axis=1)) - radii[i] - radii[j]
    c = gap < tol
    return np.bincount(i[c], minlength=x.shape[0]) + np.bincount(j[c], minlength=x.shape[0])


def _frame(x, v, r, *, coordination=None, source="", time=0.0, ids=None) -> Frame:
    extra = {} if coordination is None else {"coordination": np.asarray(coordination)}
    ids = np.arange(x.shape[0]) if ids is None else ids
    return Frame(ids=ids, x=x, v=v, radii=r, time=time, source=source, extra=extra)


def _centre(x: np.ndarray) -> np.ndarray:
    return 0.5 * (x.min(axis=0) + x.max(axis=0))


def _base(n: int, seed: int):
    x, r, box = disk_packing(n, seed=seed)
    return x, r, contact_coordination(x, r)


def _all(n: int) -> Dict[str, np.ndarray]:
    return {"evaluate": np.ones(n, dtype=bool)}


# ----------------------------------------------------------------------------- accuracy cases
def homogeneous(n: int = 3000, *, L0: Optional[np.ndarray] = None, seed: int = 0, form: str = "velocity",
                increment: float = 1e-3) -> Case:
    """Linear field v = L0 (x - c) + v0: exact for every linear method.

    form='velocity': one frame with velocities. form='positions': two frames of
    the steady flow, x1 = expm(L0 dt) x0 with |L0 dt| = `increment`; the exact L at
    the midpoint is L0 (the central difference is exact to O(increment^2)).
    """
    L0 = L0_2D if L0 is None else np.asarray(L0, float)
    x, r, coord = _base(n, seed)
    c = _centre(x)
    v0 = np.array([0.3, -0.2])
    L_exact = np.broadcast_to(L0, (n, 2, 2)).copy()
    scale = float(np.linalg.norm(L0))
    if form == "velocity":
        v = (x - c) @ L0.T + v0
        f = _frame(x, v, r, coordination=coord, source="homogeneous")
        return Case("homogeneous", f, L_exact, _all(n), scale, "pure shear plus spin, v = L0 x + v0")
    dt = increment / scale
    x1 = c + (x - c) @ expm(L0 * dt).T
    f0 = _frame(x, None, r, coordination=coord, source="homogeneous t0")
    f1 = _frame(x1, None, r, source="homogeneous t1", time=dt)
    return Case("homogeneous_pair", f0, L_exact, _all(n), scale, f"steady L0 flow, two frames, |L0 dt| = {increment:g}",
                frame1=f1, dt=dt)


def shear_band(n: int = 3000, *, angle_deg: float = 55.0, half_width: float = 5.0, lam: float = 1.0,
               seed: int = 0) -> Case:
    """Idealized shear band (method.md eqs. 12-13) of half-width `half_width` (d_mean) through the centre.

    v = lam * clip((x - c) . n, -w, w) * t with n = (cos b, sin b), t = (sin b, -cos b):
    continuous velocity, L = lam t n^T inside the band (th_max = b, gdot_max = lam), zero outside.
    """
    x, r, coord = _base(n, seed)
    b = math.radians(angle_deg)
    nn = np.array([math.cos(b), math.sin(b)])
    t = np.array([math.sin(b), -math.cos(b)])
    s = (x - _centre(x)) @ nn
    v = lam * np.clip(s, -half_width, half_width)[:, None] * t[None, :]
    band = np.abs(s) < half_width
    L_exact = np.zeros((n, 2, 2))
    L_exact[band] = lam * np.outer(t, nn)
    masks = {"evaluate": np.ones(n, dtype=bool), "band": band}
    f = _frame(x, v, r, coordination=coord, source="shear_band")
    return Case("shear_band", f, L_exact, masks, float(lam),
                f"band at {angle_deg:g} deg, half-width {half_width:g} d, v = lam clip(x.n, -w, w) t",
                meta={"angle_deg": angle_deg, "half_width": half_width, "lam": lam})


def _pick_rattlers(x: np.ndarray, r: np.ndarray, fraction: float, rng: np.random.Generator):
    """Designate rattlers among the smallest quarter: those with the most room, shrunk to rattle in their cage."""
    n = x.shape[0]
    k = int(round(fraction * n))
    tree = cKDTree(x)
    dist, nbr = tree.query(x, k=9)
    free = (dist[:, 1:] - r[nbr[:, 1:]]).min(axis=1)  # radius of the largest disk at x_i touching nobody
    small = np.flatnonzero(r <= np.quantile(r, 0.25))
    order = small[np.argsort(-(free[small] / r[small]))]
    chosen = np.sort(order[:k])
    r = r.copy()
    r[chosen] = np.clip(free[chosen] - 1.5 * CONTACT_TOL, 0.5 * r[chosen], r[chosen])
    mask = np.zeros(n, dtype=bool)
    mask[chosen] = True
    return mask, r


def rattlers(n: int = 3000, *, fraction: float = 0.05, amplitude: float = 80.0, L0: Optional[np.ndarray] = None,
             seed: int = 0) -> Case:
    """Affine L0 motion, except `fraction` of the particles (small ones) that rattle.

    Rattlers get random velocities, isotropic Gaussian with standard deviation
    `amplitude` * |L0| * spacing per component: `amplitude` times the relative affine
    motion of neighbours (default 80: the least-squares fit then errs by about
    2.6 |L0| at a 4-spacing cutoff and 0.66 |L0| at 8 spacings over the other 95 %).
    The exact L is L0 everywhere (the continuum field); errors are scored over
    the non-rattlers (``masks['evaluate']``). ``meta['detected']`` is the fraction of
    rattlers that the geometric coordination (< 2 contacts) catches.
    """
    L0 = L0_2D if L0 is None else np.asarray(L0, float)
    x, r0, _ = disk_packing(n, seed=seed)
    rng = np.random.default_rng(seed + 101)
    is_r, r = _pick_rattlers(x, r0, fraction, rng)
    coord = contact_coordination(x, r)
    scale = float(np.linalg.norm(L0))
    spacing = math.sqrt(float(np.sum(np.pi * r0 * r0)) / 0.84 / n)
    v = (x - _centre(x)) @ L0.T
    v[is_r] += rng.normal(size=(int(is_r.sum()), 2)) * amplitude * scale * spacing
    masks = {"evaluate": ~is_r, "rattler": is_r}
    detected = float((coord[is_r] < 2).mean()) if is_r.any() else float("nan")
    f = _frame(x, v, r, coordination=coord, source="rattlers")
    return Case("rattlers", f, np.broadcast_to(L0, (n, 2, 2)).copy(), masks, scale,
                f"{fraction:.0%} small rattlers with random velocities {amplitude:g}x the affine neighbour motion",
                meta={"fraction": fraction, "amplitude": amplitude, "detected": detected,
                      "other_low_coordination": float((coord[~is_r] < 2).mean())})


def noisy(n: int = 3000, *, noise: float = 0.3, L0: Optional[np.ndarray] = None, seed: int = 0) -> Case:
    """Affine L0 motion plus Gaussian velocity noise on every particle.

    Standard deviation per component: `noise` * |L0| * spacing (`noise` times the
    relative affine motion of neighbours). Averaging over more particles beats it down.
    """
    L0 = L0_2D if L0 is None else np.asarray(L0, float)
    x, r, coord = _base(n, seed)
    rng = np.random.default_rng(seed + 202)
    scale = float(np.linalg.norm(L0))
    spacing = math.sqrt(float(np.sum(np.pi * r * r)) / 0.84 / n)
    v = (x - _centre(x)) @ L0.T + rng.normal(size=x.shape) * noise * scale * spacing
    f = _frame(x, v, r, coordination=coord, source="noisy")
    return Case("noisy", f, np.broadcast_to(L0, (n, 2, 2)).copy(), _all(n), scale,
                f"velocity noise {noise:g} x the affine neighbour motion on all particles", meta={"noise": noise})


def homogeneous_3d(n: int = 2000, *, seed: int = 0) -> Case:
    """3D linear field on a jittered cubic arrangement (for exactness tests of the 3D paths)."""
    rng = np.random.default_rng(seed)
    k = int(round(n ** (1 / 3)))
    g = np.stack(np.meshgrid(*[np.arange(k)] * 3, indexing="ij"), -1).reshape(-1, 3).astype(float)
    x = g + rng.uniform(-0.3, 0.3, g.shape)
    r = rng.uniform(0.25, 0.5, x.shape[0])
    v = (x - _centre(x)) @ L0_3D.T + np.array([0.1, 0.2, -0.3])
    m = x.shape[0]
    f = _frame(x, v, r, coordination=contact_coordination(x, r, 0.3), source="homogeneous_3d")
    return Case("homogeneous_3d", f, np.broadcast_to(L0_3D, (m, 3, 3)).copy(), _all(m), float(np.linalg.norm(L0_3D)),
                "3D linear field")


# ----------------------------------------------------------------------------- stability cases
def collinear(n: int = 600, *, seed: int = 0) -> Case:
    """All centres on one line (y = 0.3 x): no area anywhere. L is not recoverable: everything must be flagged."""
    rng = np.random.default_rng(seed)
    s = np.sort(rng.uniform(0, n * 0.5, n))
    x = np.stack([s, 0.3 * s], 1)
    r = rng.uniform(0.25, 0.75, n)
    v = x @ L0_2D.T
    f = _frame(x, v, r, coordination=np.full(n, 2), source="collinear")
    return Case("collinear", f, np.broadcast_to(L0_2D, (n, 2, 2)).copy(), _all(n), float(np.linalg.norm(L0_2D)),
                "all centres collinear", kind="stability", expect="flag every point (no area: L undetermined)")


def coplanar(n: int = 800, *, seed: int = 0) -> Case:
    """3D frame with every centre in the plane z = 0: no volume. Everything must be flagged."""
    x2, r, _ = disk_packing(n, seed=seed)
    x = np.column_stack([x2, np.zeros(n)])
    v = x @ L0_3D.T
    f = _frame(x, v, r, coordination=np.full(n, 3), source="coplanar")
    return Case("coplanar", f, np.broadcast_to(L0_3D, (n, 3, 3)).copy(), _all(n), float(np.linalg.norm(L0_3D)),
                "3D frame, all centres coplanar", kind="stability", expect="flag every point (no volume)")


def duplicates(n: int = 3000, *, fraction: float = 0.02, seed: int = 0) -> Case:
    """Linear field where `fraction` of the n particles sit exactly on another particle's position (same velocity)."""
    k = int(round(fraction * n))
    n = n - k
    x, r, coord = _base(n, seed)
    rng = np.random.default_rng(seed + 303)
    src = rng.choice(n, k, replace=False)
    x = np.concatenate([x, x[src]])
    r = np.concatenate([r, r[src]])
    coord = np.concatenate([coord, coord[src]])
    v = (x - _centre(x)) @ L0_2D.T
    m = x.shape[0]
    masks = _all(m)
    dup = np.zeros(m, dtype=bool)
    dup[src] = True
    dup[n:] = True
    masks["duplicate"] = dup
    f = _frame(x, v, r, coordination=coord, source="duplicates")
    return Case("duplicates", f, np.broadcast_to(L0_2D, (m, 2, 2)).copy(), masks, float(np.linalg.norm(L0_2D)),
                f"{fraction:.0%} duplicated positions", kind="stability",
                expect="exact everywhere, or the duplicates flagged; no exception")


def flipped(n: int = 3000, *, radius: float = 4.0, increment: float = 1e-3, seed: int = 0) -> Case:
    """Two frames: small steady L0 flow, except a disk of `radius` (d_mean) whose particles are mirrored
    (x -> 2 c_x - x within the disk): its simplices turn inside out between the frames, and the disk collapses
    onto its diameter at the midpoint. L is undefined in the disk (``masks['region']``); errors are scored
    farther than `radius` + 8 d from it (``masks['evaluate']``), beyond the reach of every default knob;
    near the rim every method is contaminated by the mirrored particles' huge displacements.
    """
    x, r, coord = _base(n, seed)
    L0 = L0_2D
    scale = float(np.linalg.norm(L0))
    dt = increment / scale
    c = _centre(x)
    x1 = c + (x - c) @ expm(L0 * dt).T
    disk = np.linalg.norm(x - c, axis=1) < radius
    x1[disk, 0] = 2.0 * c[0] - x1[disk, 0]
    L_exact = np.broadcast_to(L0, (n, 2, 2)).copy()
    L_exact[disk] = np.nan
    far = np.linalg.norm(x - c, axis=1) > radius + 8.0
    masks = {"evaluate": far, "region": disk}
    f0 = _frame(x, None, r, coordination=coord, source="flipped t0")
    f1 = _frame(x1, None, r, source="flipped t1", time=dt)
    return Case("flipped", f0, L_exact, masks, scale, f"a disk of radius {radius:g} d mirrored between frames",
                frame1=f1, dt=dt, kind="stability",
                expect="flag the mirrored disk; exact beyond the method's reach (scored > radius + 8 d away)")


def large_increment(n: int = 3000, *, increment: float = 1.0, seed: int = 0) -> Case:
    """Two frames of the steady L0 flow, x1 = expm(L0 dt) x0, with |L0 dt| = `increment`.

    The exact L at the midpoint is L0; the central difference (every method here but
    YADE's) gives (E - I)((E + I)/2)^-1 / dt, E = expm(L0 dt): relative error
    about |L0 dt|^2 / 12, growing without bound as an eigenvalue of L0 dt nears +-2 pi i
    (large rotations). YADE's final-configuration gradient is first order.
    """
    c0 = homogeneous(n, seed=seed, form="positions", increment=increment)
    c0.name = f"increment_{increment:g}"
    c0.kind = "stability"
    c0.description = f"steady flow, two frames, |L0 dt| = {increment:g}"
    c0.expect = "central difference error ~ |L0 dt|^2/12"
    c0.meta["increment"] = increment
    return c0


def missing(n: int = 3000, *, fraction: float = 0.05, increment: float = 1e-3, seed: int = 0) -> Case:
    """Two frames of the steady L0 flow where `fraction` of the particles are absent from the second frame."""
    c0 = homogeneous(n, seed=seed, form="positions", increment=increment)
    rng = np.random.default_rng(seed + 404)
    gone = np.zeros(n, dtype=bool)
    gone[rng.choice(n, int(round(fraction * n)), replace=False)] = True
    f1 = c0.frame1.subset(~gone)
    c0.frame1 = f1
    c0.name = "missing"
    c0.kind = "stability"
    c0.masks = {"evaluate": ~gone, "missing": gone}
    c0.description = f"{fraction:.0%} of the particles missing from the second frame"
    c0.expect = "flag the missing particles; exact elsewhere"
    return c0


def sparse_region(n: int = 3000, *, radius: float = 8.0, keep: int = 5, seed: int = 0) -> Case:
    """Linear field with a hole of `radius` (d_mean) in the middle holding only `keep` particles.

    Those few particles and the hole's rim have too few neighbours for small
    neighbourhoods. The field is linear, so an estimate that extrapolates is still
    exact: what is scored is crashes, NaN leaks and what gets flagged (``masks['region']``).
    """
    x, r, coord = _base(n, seed)
    c = _centre(x)
    rng = np.random.default_rng(seed + 505)
    inside = np.flatnonzero(np.linalg.norm(x - c, axis=1) < radius)
    stay = rng.choice(inside, min(keep, inside.size), replace=False) if inside.size else inside
    drop = np.setdiff1d(inside, stay)
    keep_mask = np.ones(n, dtype=bool)
    keep_mask[drop] = False
    x, r, coord = x[keep_mask], r[keep_mask], coord[keep_mask]
    v = (x - c) @ L0_2D.T
    m = x.shape[0]
    region = np.linalg.norm(x - c, axis=1) < radius
    masks = {"evaluate": np.ones(m, dtype=bool), "region": region}
    f = _frame(x, v, r, coordination=coord, source="sparse_region")
    return Case("sparse_region", f, np.broadcast_to(L0_2D, (m, 2, 2)).copy(), masks, float(np.linalg.norm(L0_2D)),
                f"hole of radius {radius:g} d holding {keep} particles", kind="stability",
                expect="no exception or NaN leak; isolated points flagged or (linear field) exact")


# ----------------------------------------------------------------------------- DEM frames
def dem_frames(path: str, *, window: float = 0.5) -> Case:
    """DEM frames from an .npz with ids, x0 and x1 (or v), radii, dt [, D22_bc, coordination, x].

    No exact L per particle: the bench scores the middle portion (the central
    `window` fraction of every axis, away from the bulging sides; method.md
    sec. 6) against the Delaunay tiling's field averaged over each estimator's
    window (`reftri.analysis.dem_reference`), and its mean D22 against the
    boundary estimate D22_bc = -2 v_bc / H where the file has one (NaN if not).
    Coordination, if not in the file, is counted from overlaps (gap < 1e-3 d50),
    as DEM contacts are.
    """
    d = np.load(path)
    ids = d["ids"]
    r = d["radii"]
    D22_bc = float(d["D22_bc"]) if "D22_bc" in d.files else float("nan")
    dt = float(d["dt"]) if "dt" in d.files else None
    if "x0" in d.files and "x1" in d.files:
        x0, x1 = d["x0"], d["x1"]
        x_eval = 0.5 * (x0 + x1)
        coord = d["coordination"] if "coordination" in d.files else contact_coordination(x_eval, r, 1e-3 * 2 * np.median(r))
        f0 = Frame(ids=ids, x=x0, v=None, radii=r, time=0.0, source=f"{path} x0", extra={"coordination": coord})
        f1 = Frame(ids=ids, x=x1, v=None, radii=r, time=dt, source=f"{path} x1")
        frame, frame1 = f0, f1
    else:
        x_eval = d["x"] if "x" in d.files else d["x0"]
        coord = d["coordination"] if "coordination" in d.files else contact_coordination(x_eval, r, 1e-3 * 2 * np.median(r))
        frame = Frame(ids=ids, x=x_eval, v=d["v"], radii=r, source=str(path), extra={"coordination": coord})
        frame1, dt = None, None
    lo, hi = x_eval.min(axis=0), x_eval.max(axis=0)  # the central `window` of every axis
    mid, half = 0.5 * (lo + hi), 0.5 * window * (hi - lo)
    middle = np.all(np.abs(x_eval - mid) <= half, axis=1)
    n = ids.shape[0]
    d_ = frame.dim
    return Case("dem", frame, np.full((n, d_, d_), np.nan), {"evaluate": middle, "middle": middle}, abs(D22_bc),
                f"DEM frames {path}: the middle portion's field vs the Delaunay field over each estimator's window",
                frame1=frame1, dt=dt, kind="dem", meta={"D22_bc": D22_bc, "path": str(path)})


def dem_npz_from_run(run_dir: str, step0: int, step1: int, out: str) -> str:
    """Write a `dem_frames` .npz from two ``positions/step_XXXX.npz`` of a YADE biaxial run folder.

    D22_bc is taken from ``boundary.csv`` as -2 v_bc / H at the midpoint of the two steps.
    """
    import os
    from pathlib import Path

    from reftri.core.boundary import platen_rate
    from reftri.io.boundary import BoundaryTable

    a = np.load(os.path.join(run_dir, "positions", f"step_{step0:04d}.npz"))
    b = np.load(os.path.join(run_dir, "positions", f"step_{step1:04d}.npz"))
    if not np.array_equal(a["ids"], b["ids"]):
        raise ValueError("the two steps hold different particles")
    table = BoundaryTable.read(Path(run_dir) / "boundary.csv")  # columns by name; rows are the output steps
    for name in ("H", "v_bc"):
        if name not in table.columns:
            raise ValueError(f"{run_dir}/boundary.csv has no column {name}")
    H = 0.5 * (float(table.columns["H"][step0]) + float(table.columns["H"][step1]))
    v_bc = float(table.columns["v_bc"][step0])
    np.savez(out, ids=a["ids"], x0=a["x"], x1=b["x"], radii=a["radii"], dt=float(b["time"] - a["time"]),
             D22_bc=platen_rate(v_bc, H), v=0.5 * (a["v"] + b["v"]))
    return out
