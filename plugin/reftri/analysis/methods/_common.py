"""Shared machinery of the strain estimators: the input (`MotionData`), the result
(`Estimate`) and the base class (`Estimator`) that enforces the validity rules.

Every estimator sees the same thing: particle positions at the evaluation
configuration, their velocities, radii, ids and (when known) coordination
numbers, and a set of query points. With two frames the evaluation
configuration is the midpoint (x0 + x1)/2 and the velocities are (x1 - x0)/dt:
the central difference of method.md sec. 2, for every method alike.

Validity rules (OVITO habit, method.md sec. 1): an estimator returns a boolean
`valid` per query point; an invalid point holds NaN in L and is never averaged
in. The base class enforces it: a point an estimator calls valid but whose L is
not finite is turned invalid and counted in `info['nan_leaks']`, so a NaN can
never reach a mean, and the bench can still report the estimator's slip.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, Dict, Optional, Tuple

import numpy as np
from scipy.spatial import ConvexHull, cKDTree

from reftri.core.frame import Frame, central_difference
from reftri.core.kinematics import rate_of_deformation, spin
from reftri.core.sampling import rattler_mask


class MethodUnavailable(RuntimeError):
    """The estimator cannot run here (e.g. YADE is not installed); the message says why."""


# ----------------------------------------------------------------------------- input
@dataclass
class MotionData:
    """What every estimator is given (one configuration, velocities, sizes).

    x : (N, d) positions at the evaluation configuration (midpoint for two frames).
    v : (N, d) velocities (or mean velocities (x1 - x0)/dt).
    radii, ids : (N,).
    coordination : (N,) contact counts or None (from ``frame.extra['coordination']``).
    mass : (N,) particle masses (``frame.extra['mass']`` or radius**d).
    x0, x1, dt : the two configurations and the interval when built from two frames
        (None for a frame with velocities); YADE's TesselationWrapper needs them.
    """

    x: np.ndarray
    v: np.ndarray
    radii: np.ndarray
    ids: np.ndarray
    coordination: Optional[np.ndarray] = None
    mass: Optional[np.ndarray] = None
    x0: Optional[np.ndarray] = None
    x1: Optional[np.ndarray] = None
    dt: Optional[float] = None
    _cache: Dict[str, Any] = field(default_factory=dict, repr=False)

    @property
    def n(self) -> int:
        return int(self.x.shape[0])

    @property
    def dim(self) -> int:
        return int(self.x.shape[1])

    def subset(self, keep: np.ndarray) -> "MotionData":
        opt = lambda a: None if a is None else a[keep]  # noqa: E731
        return MotionData(
            x=self.x[keep], v=self.v[keep], radii=self.radii[keep], ids=self.ids[keep],
            coordination=opt(self.coordination), mass=opt(self.mass), x0=opt(self.x0), x1=opt(self.x1), dt=self.dt,
        )

    @property
    def d50(self) -> float:
        """Median particle diameter (a length scale of the velocity-spread time steps of yade_tw and ovito)."""
        return float(2.0 * np.median(self.radii)) if self.n else float("nan")

    @property
    def mean_diameter(self) -> float:
        """Mean particle diameter, 2 x the mean radius: reftri's one unit of simplex edges (as the Tracker's
        `edge_diameters`, method.md sec. 5)."""
        return float(2.0 * np.mean(self.radii)) if self.n else float("nan")

    @property
    def volume(self) -> float:
        """Area (2D) or volume (3D) of the convex hull of the centres; 0 when flat."""
        if "volume" not in self._cache:
            vol = 0.0
            if self.n > self.dim:
                try:
                    vol = float(ConvexHull(self.x).volume)
                except Exception:  # flat, collinear or too few points (QhullError)
                    vol = 0.0
            self._cache["volume"] = vol
        return self._cache["volume"]

    @property
    def spacing(self) -> float:
        """Mean interparticle spacing (hull volume / N)^(1/d); the median nearest-neighbour
        distance when the hull is flat. The length unit of neighbourhood cutoffs and kernel widths."""
        if "spacing" not in self._cache:
            if self.n and self.volume > 0:
                s = (self.volume / self.n) ** (1.0 / self.dim)
            elif self.n > 1:
                dist = cKDTree(self.x).query(self.x, k=2)[0][:, 1]
                dist = dist[dist > 0]
                s = float(np.median(dist)) if dist.size else self.d50
            else:
                s = self.d50
            self._cache["spacing"] = float(s)
        return self._cache["spacing"]

    @property
    def tree(self) -> cKDTree:
        if "tree" not in self._cache:
            self._cache["tree"] = cKDTree(self.x)
        return self._cache["tree"]

    def particle_mass(self) -> np.ndarray:
        return self.mass if self.mass is not None else self.radii ** self.dim


def motion_data(frame: Frame, frame1: Optional[Frame] = None, dt: Optional[float] = None) -> Tuple[MotionData, np.ndarray]:
    """Build the estimators' input from one frame with velocities or from two frames.

    Returns (data over all particles of `frame`, present mask). Particles of
    `frame` absent from `frame1` (matched by id) are not present: they may not
    serve as neighbours or vertices and their query points are invalid. Two frames
    go through `reftri.core.frame.central_difference` (midpoint positions, mean
    velocities over `dt`, method.md sec. 2), kept in `frame`'s particle order.
    """
    coord = frame.extra.get("coordination")
    mass = frame.extra.get("mass")
    coord = None if coord is None else np.asarray(coord)
    mass = None if mass is None else np.asarray(mass, dtype=float)
    if coord is not None and coord.shape != (frame.n,):
        coord = None
    if mass is not None and mass.shape != (frame.n,):
        mass = None
    if frame1 is None:
        if frame.v is None:
            raise ValueError(
                f"frame{(' ' + frame.source) if frame.source else ''} has no velocities: give a second frame (and dt)"
            )
        data = MotionData(x=frame.x, v=frame.v, radii=frame.radii, ids=frame.ids, coordination=coord, mass=mass)
        return data, np.ones(frame.n, dtype=bool)
    if frame1.dim != frame.dim:
        raise ValueError(f"frames have dimensions {frame.dim} and {frame1.dim}")
    if dt is None:
        dt = float(frame1.time - frame.time)
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be finite and positive (give dt=, or frames with increasing time), got {dt}")
    if float(frame1.time - frame.time) != dt:  # an interval given apart from the frames' times
        frame, frame1 = replace(frame, time=0.0), replace(frame1, time=dt)
    inc = central_difference(frame, frame1)  # the one central difference (eq. 7), in frame1's order
    # every particle of `frame` keeps its row: absent from frame1 means NaN position and velocity
    j = inc.ref.index_of(frame.ids)
    present = j >= 0
    x0 = frame.x
    x1 = np.full_like(x0, np.nan)
    x1[present] = inc.x1[j[present]]
    x = x0.copy()
    x[present] = inc.points[j[present]]
    v = np.full_like(x0, np.nan)
    v[present] = inc.velocities[j[present]]
    data = MotionData(x=x, v=v, radii=frame.radii, ids=frame.ids, coordination=coord, mass=mass, x0=x0, x1=x1, dt=dt)
    return data, present


# ----------------------------------------------------------------------------- output
@dataclass
class Estimate:
    """L at the query points and whether each is meaningful.

    L : (Q, d, d) velocity gradient L_ij = dv_i/dx_j; NaN where not valid.
    valid : (Q,) bool.
    count : (Q,) int, how many simplices / neighbours / particles went into each point.
    points : (Q, d) the query points (the particle centres at the evaluation configuration by default).
    method, params : which estimator produced it.
    info : diagnostics (``nan_leaks``, ``n_missing``, reasons for flagged points, timings).
    """

    L: np.ndarray
    valid: np.ndarray
    count: np.ndarray
    points: np.ndarray
    method: str
    params: Dict[str, Any]
    info: Dict[str, Any] = field(default_factory=dict)

    @property
    def D(self) -> np.ndarray:
        return rate_of_deformation(self.L)

    @property
    def W(self) -> np.ndarray:
        return spin(self.L)

    @property
    def fraction_invalid(self) -> float:
        return float(1.0 - self.valid.mean()) if self.valid.size else float("nan")

    def mean(self, mask: Optional[np.ndarray] = None) -> np.ndarray:
        """Mean L over the valid points (within `mask`); NaN if none."""
        ok = self.valid if mask is None else self.valid & mask
        if not ok.any():
            return np.full(self.L.shape[1:], np.nan)
        return self.L[ok].mean(axis=0)


# ----------------------------------------------------------------------------- base class
class Estimator:
    """Base class: subclasses set `name` and implement `_compute`.

    `estimate(frame, frame1=None, dt=None, points=None)` returns an `Estimate` at
    the particle centres of `frame` (default) or at the given points (evaluation
    configuration coordinates).
    """

    name = "estimator"
    #: reproduces a linear velocity field exactly (to rounding) wherever it is valid
    exact_for_linear = True
    #: can evaluate at arbitrary points, not only at particle centres
    supports_points = True
    #: L comes from the central difference at the midpoint (method.md eq. 7) for two frames
    central_difference = True

    def __init__(self, **params: Any):
        unknown = set(params) - set(self.defaults())
        if unknown:
            raise TypeError(f"{self.name}: unknown parameters {sorted(unknown)}; known: {sorted(self.defaults())}")
        self.params = {**self.defaults(), **params}

    @classmethod
    def defaults(cls) -> Dict[str, Any]:
        return {}

    @classmethod
    def available(cls) -> Tuple[bool, str]:
        return True, ""

    def label(self) -> str:
        return f"{self.name}(" + ", ".join(f"{k}={v}" for k, v in self.params.items()) + ")"

    def estimate(
        self,
        frame: Frame,
        frame1: Optional[Frame] = None,
        *,
        dt: Optional[float] = None,
        points: Optional[np.ndarray] = None,
        flag_inverted: bool = True,
    ) -> Estimate:
        """L at the particle centres of `frame` (default) or at `points`.

        With two frames and `flag_inverted`, a point whose estimate implies a local
        map from x0 to x1 that turns inside out is invalid: with A = L dt at the
        midpoint, F = (I - A/2)^-1 (I + A/2), flagged where det F <= 0 (counted in
        ``info['n_inverted']``). Applied alike to every central-difference estimator.
        """
        ok, why = self.available()
        if not ok:
            raise MethodUnavailable(f"{self.name}: {why}")
        data, present = motion_data(frame, frame1, dt)
        d = data.dim
        sub = data.subset(present) if not present.all() else data
        at_particles = points is None
        if not at_particles and not self.supports_points:
            raise NotImplementedError(f"{self.name} evaluates at particle centres only")
        if at_particles:
            q = sub.x
        else:
            q = np.asarray(points, dtype=float)
            if q.ndim != 2 or q.shape[1] != d:
                raise ValueError(f"points must have shape (Q, {d}), got {q.shape}")
        info: Dict[str, Any] = {"n_missing": int((~present).sum())}
        if sub.n < d + 1:
            Lq = np.full((q.shape[0], d, d), np.nan)
            vq = np.zeros(q.shape[0], dtype=bool)
            cq = np.zeros(q.shape[0], dtype=np.int64)
            info["reason"] = f"only {sub.n} particles present"
        else:
            Lq, vq, cq, more = self._compute(sub, q, at_particles)
            info.update(more)
        Lq = np.asarray(Lq, dtype=float)
        vq = np.asarray(vq, dtype=bool).copy()
        finite = np.isfinite(Lq).all(axis=(1, 2))
        if flag_inverted and data.dt is not None and self.central_difference:
            inv = vq & finite & inverted_map(Lq, data.dt)
            info["n_inverted"] = int(inv.sum())
            vq &= ~inv
        leaks = int(np.count_nonzero(vq & ~finite))
        info["nan_leaks"] = leaks
        vq &= finite
        Lq = Lq.copy() if not Lq.flags.writeable else Lq
        Lq[~vq] = np.nan
        if at_particles and not present.all():
            L = np.full((data.n, d, d), np.nan)
            valid = np.zeros(data.n, dtype=bool)
            count = np.zeros(data.n, dtype=np.int64)
            L[present], valid[present], count[present] = Lq, vq, cq
            pts = data.x
        else:
            L, valid, count, pts = Lq, vq, np.asarray(cq, dtype=np.int64), q
        return Estimate(L=L, valid=valid, count=count, points=pts, method=self.name, params=dict(self.params), info=info)

    def _compute(self, data: MotionData, q: np.ndarray, at_particles: bool):
        """Return (L (Q,d,d), valid (Q,), count (Q,), info dict) for query points q."""
        raise NotImplementedError


# ----------------------------------------------------------------------------- helpers
def inverted_map(L: np.ndarray, dt: float) -> np.ndarray:
    """True where the central-difference L over dt implies det F <= 0, F = (I - A/2)^-1 (I + A/2), A = L dt."""
    A = np.where(np.isfinite(L), L, 0.0) * (0.5 * dt)
    d = L.shape[-1]
    if d == 2:
        tr = A[:, 0, 0] + A[:, 1, 1]
        det = A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0]
        return (1.0 + tr + det) * (1.0 - tr + det) <= 0.0
    eye = np.eye(d)
    return np.linalg.det(eye + A) * np.linalg.det(eye - A) <= 0.0


def accumulate(index: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """Sum rows of `values` (P, ...) into n bins by `index` (P,): np.bincount per component."""
    flat = values.reshape(values.shape[0], -1)
    out = np.empty((n, flat.shape[1]))
    for k in range(flat.shape[1]):
        out[:, k] = np.bincount(index, weights=flat[:, k], minlength=n)
    return out.reshape((n,) + values.shape[1:])


def solve_right(
    W: np.ndarray, V: np.ndarray, *, rcond: float = 1e-6, symmetric: bool = True
) -> Tuple[np.ndarray, np.ndarray]:
    """L = W V^-1 for stacks (Q, d, d).

    Returns (L, ok) where ok is False when V is singular or badly conditioned:
    for symmetric positive semi-definite V (a scatter matrix), det V below
    rcond * (tr V / d)^d (the neighbourhood is flat or too small); for a general
    V, |det V| below rcond * (|V|_F / sqrt d)^d. 2D and 3D use the adjugate (no
    LAPACK call per point).
    """
    d = V.shape[-1]
    if symmetric:
        tr = np.einsum("qii->q", V) / d
    else:
        tr = np.sqrt(np.einsum("qij,qij->q", V, V) / d)
    if d == 2:
        a, b, c, e = V[:, 0, 0], V[:, 0, 1], V[:, 1, 0], V[:, 1, 1]
        det = a * e - b * c
        inv = np.empty_like(V)
        inv[:, 0, 0], inv[:, 0, 1], inv[:, 1, 0], inv[:, 1, 1] = e, -b, -c, a
    else:
        inv = np.empty_like(V)
        inv[:, 0] = np.cross(V[:, 1], V[:, 2])
        inv[:, 1] = np.cross(V[:, 2], V[:, 0])
        inv[:, 2] = np.cross(V[:, 0], V[:, 1])
        det = np.einsum("qi,qi->q", V[:, 0], inv[:, 0])
        inv = np.swapaxes(inv, 1, 2)  # adjugate = transpose of the cofactor matrix
    with np.errstate(divide="ignore", invalid="ignore"):
        ok = np.isfinite(det) & (np.abs(det) > rcond * np.abs(tr) ** d) & (tr > 0)
        L = np.einsum("qij,qjk->qik", W, inv) / det[:, None, None]
    L[~ok] = np.nan
    return L, ok


def simplex_volume(d: int, edge: float) -> float:
    """Area (2D) or volume (3D) of the regular simplex of edge `edge`."""
    return math.sqrt(3.0) / 4.0 * edge ** 2 if d == 2 else edge ** 3 / (6.0 * math.sqrt(2.0))


def points_near(points: np.ndarray, tree: cKDTree, r: float) -> Tuple[np.ndarray, np.ndarray]:
    """Pairs (query index, tree index) with distance <= r (a sparse distance matrix, vectorized)."""
    m = cKDTree(points).sparse_distance_matrix(tree, r, output_type="ndarray")  # includes zero distances
    return m["i"].astype(np.intp), m["j"].astype(np.intp)


def rattlers_to_exclude(data: "MotionData", enabled: bool, info: Dict[str, Any]) -> Optional[np.ndarray]:
    """The rattler mask from the frame's contact counts when `enabled` (None otherwise), noted in `info`."""
    if not enabled:
        return None
    if data.coordination is None:
        info["rattlers"] = "no coordination in frame.extra: nothing excluded"
        return None
    mask = rattler_mask(data.coordination, data.dim)
    info["n_rattlers_excluded"] = int(mask.sum())
    return mask
