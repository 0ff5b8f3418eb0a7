"""Strain estimators under one interface, for side-by-side comparison (`reftri bench`).

Every estimator takes the same input, a `reftri.Frame` with velocities or two
frames (matched by particle id; the midpoint configuration and (x1 - x0)/dt,
method.md sec. 2), and query points (the particle centres by default, or any
(Q, d) points such as `grid_points`), and returns an `Estimate`: L at the query
points, a boolean ``valid`` per point (invalid points hold NaN and are never
averaged in), a per-point ``count`` and diagnostics in ``info``.

========== ======================================================= =========================================
name       method                                                  knobs
========== ======================================================= =========================================
reftri     random reference simplices (the project's, sec. 5),     edge (mean particle diameters),
           by the Tracker; mean of those containing each point,    per_point, prefer_large, exclude_rattlers,
           or (field='incident') the per-particle field product    radius_quantile, field, combine
delaunay   Delaunay simplices of all centres, area-weighted        min_quality, weight
           mean of those sharing each particle
lsq        least-squares neighbourhood fit L = W V^-1              cutoff (spacings), radius_scaled,
           (Falk-Langer; OVITO atomic strain, LAMMPS)              exclude_rattlers, centre
cg         kernel coarse-graining, gradient of p / rho             width (spacings), kernel, correct,
           (Goldhirsch, MercuryCG)                                 exclude_rattlers
yade_tw    YADE TesselationWrapper.computeDeformations             z_offset (2D lift), increment
           (real YADE in a subprocess; particle centres only)
ovito      OVITO's AtomicStrainModifier (optional ``ovito``        cutoff (spacings)
           package; least squares of F in the reference frame)
========== ======================================================= =========================================

Two frames: every central-difference estimator also flags a point whose
estimate implies a local map x0 -> x1 that turns inside out (det F <= 0 with
F = (I - L dt/2)^-1 (I + L dt/2)); the simplex estimators also leave out
simplices whose orientation differs between the frames.

What each method is told: positions, velocities (or two frames), radii and
ids, and ``frame.extra['coordination']`` when present. The coordination is only
used by estimators given ``exclude_rattlers=True`` (reftri, lsq, cg alike); no
estimator is ever given the true rattler mask of a synthetic case.

Example::

    from reftri.methods import estimate
    est = estimate("lsq", frame, cutoff=4.0)       # or estimate("reftri", f0, f1, dt=dt, edge=4)
    est.L[est.valid].mean(axis=0)
"""
from __future__ import annotations

from typing import Any, Dict, Optional, Type

import numpy as np

from reftri.core.frame import Frame
from ._common import Estimate, Estimator, MethodUnavailable, MotionData, motion_data
from .cg import CoarseGraining
from .lsq import LeastSquares
from .ovito import OvitoAtomicStrain
from .simplices import DelaunaySimplices, ReferenceSimplices
from .yade_tw import YadeTesselation

#: name -> estimator class
ESTIMATORS: Dict[str, Type[Estimator]] = {
    cls.name: cls for cls in (ReferenceSimplices, DelaunaySimplices, LeastSquares, CoarseGraining, YadeTesselation,
                              OvitoAtomicStrain)
}


def get_estimator(name: str, **params: Any) -> Estimator:
    """An estimator by name with its knobs (unknown knobs raise TypeError)."""
    try:
        cls = ESTIMATORS[name]
    except KeyError:
        raise ValueError(f"unknown estimator {name!r}; known: {sorted(ESTIMATORS)}") from None
    return cls(**params)


def estimate(
    name: str,
    frame: Frame,
    frame1: Optional[Frame] = None,
    *,
    dt: Optional[float] = None,
    points: Optional[np.ndarray] = None,
    **params: Any,
) -> Estimate:
    """Run one estimator: `estimate('lsq', frame, cutoff=4)`; see the module docstring."""
    return get_estimator(name, **params).estimate(frame, frame1, dt=dt, points=points)


def grid_points(x: np.ndarray, spacing: float, *, margin: float = 0.0) -> np.ndarray:
    """A regular grid of query points over the bounding box of `x` (shrunk by `margin`)."""
    x = np.asarray(x, dtype=float)
    lo = x.min(axis=0) + margin
    hi = x.max(axis=0) - margin
    axes = [np.arange(a, b + 0.5 * spacing, spacing) for a, b in zip(lo, hi)]
    mesh = np.meshgrid(*axes, indexing="ij")
    return np.stack([m.ravel() for m in mesh], axis=1)


__all__ = [
    "ESTIMATORS", "Estimate", "Estimator", "MethodUnavailable", "MotionData", "motion_data", "get_estimator",
    "estimate", "grid_points", "ReferenceSimplices", "DelaunaySimplices", "LeastSquares", "CoarseGraining",
    "YadeTesselation", "OvitoAtomicStrain",
]
