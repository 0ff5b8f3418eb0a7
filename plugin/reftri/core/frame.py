"""The one data type every simulator adapter produces: a `Frame`.

A frame is the state of the particles at one instant: ids, positions, velocities
(optional: dump files may carry positions only), radii, time and step number.
Everything downstream (sampling, kinematics, statistics, output) reads frames
only, so whatever works for one simulator works for all.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, Optional

import numpy as np

from reftri.core.cell import PeriodicCell, continuous_matrix, minimum_image_increment


class FrameError(ValueError):
    """Bad particle data; the message names the source and the particle ids."""


def nonfinite_rows(a: np.ndarray) -> np.ndarray:
    """Indices of rows of `a` holding NaN or infinite entries."""
    a = np.asarray(a)
    bad = ~np.isfinite(a)
    if bad.ndim > 1:
        bad = bad.any(axis=tuple(range(1, bad.ndim)))
    return np.flatnonzero(bad)


def _describe(indices: np.ndarray, ids: Optional[np.ndarray], limit: int = 10) -> str:
    shown = indices[:limit]
    if ids is not None:
        text = ", ".join(f"id {int(ids[i])} (index {int(i)})" for i in shown)
    else:
        text = ", ".join(f"index {int(i)}" for i in shown)
    more = len(indices) - len(shown)
    return text + (f" and {more} more" if more > 0 else "")


@dataclass
class Frame:
    """Particle state at one instant (the design's `Frame`).

    Attributes
    ----------
    ids : (N,) int64, unique particle ids (the simulator's own: YADE body ids,
        LIGGGHTS atom ids); simplices that persist across frames store these.
    x : (N, d) float64 positions, d = 2 or 3, as the source gives them: a source that knows periodic
        images (dumps with image flags or unwrapped columns) unwraps them; the Frame itself does not.
    v : (N, d) float64 velocities, or None for position-only sources.
    radii : (N,) float64 radii.
    time : simulation time.
    step : simulator step (iteration) number.
    source : where the frame came from, used in error messages (file name...).
    extra : per-particle or scalar extras (e.g. ``coordination``) and boundary
        quantities (e.g. ``H``, ``v_bc``) that are passed through to statistics.
    cell : the periodic cell (`reftri.core.periodic.PeriodicCell`: cell matrix, origin, periodic axes, the
        rate of the cell matrix when known), or None for an open specimen. With a cell, simplices may join
        periodic images; `x` should then be continuous in time (unwrapped) and `v` the velocity of `x`.
    """

    ids: np.ndarray
    x: np.ndarray
    v: Optional[np.ndarray]
    radii: np.ndarray
    time: float = 0.0
    step: int = 0
    source: str = ""
    extra: Dict[str, Any] = field(default_factory=dict)
    cell: Optional[PeriodicCell] = None

    def __post_init__(self) -> None:
        self.ids = np.asarray(self.ids, dtype=np.int64).reshape(-1)
        self.x = np.asarray(self.x, dtype=np.float64)
        if self.v is not None:
            self.v = np.asarray(self.v, dtype=np.float64)
        self.radii = np.asarray(self.radii, dtype=np.float64).reshape(-1)
        self.check()

    # ------------------------------------------------------------------ checks
    def _where(self) -> str:
        return f" in {self.source}" if self.source else ""

    def check(self) -> None:
        """Raise `FrameError` naming the offending particles on bad data."""
        n = self.ids.shape[0]
        if self.x.ndim != 2 or self.x.shape[1] not in (2, 3):
            raise FrameError(f"positions must have shape (N, 2) or (N, 3), got {self.x.shape}{self._where()}")
        if self.x.shape[0] != n:
            raise FrameError(f"{n} ids but {self.x.shape[0]} positions{self._where()}")
        if self.v is not None and self.v.shape != self.x.shape:
            raise FrameError(f"velocities have shape {self.v.shape}, positions {self.x.shape}{self._where()}")
        if self.radii.shape[0] != n:
            raise FrameError(f"{n} ids but {self.radii.shape[0]} radii{self._where()}")
        order = np.argsort(self.ids, kind="stable")
        sorted_ids = self.ids[order]
        dup = np.flatnonzero(sorted_ids[1:] == sorted_ids[:-1])
        if dup.size:
            dup_ids = np.unique(sorted_ids[dup])
            raise FrameError(
                f"duplicate particle ids{self._where()}: " + ", ".join(str(int(i)) for i in dup_ids[:10])
            )
        for name, arr in (("position", self.x), ("velocity", self.v), ("radius", self.radii)):
            if arr is None:
                continue
            bad = nonfinite_rows(arr)
            if bad.size:
                raise FrameError(f"non-finite {name}{self._where()} for particle " + _describe(bad, self.ids))
        bad = np.flatnonzero(self.radii <= 0)
        if bad.size:
            raise FrameError(f"non-positive radius{self._where()} for particle " + _describe(bad, self.ids))

    # -------------------------------------------------------------- properties
    @property
    def dim(self) -> int:
        """Spatial dimension d (2 or 3)."""
        return int(self.x.shape[1])

    @property
    def n(self) -> int:
        """Number of particles."""
        return int(self.ids.shape[0])

    def index_of(self, ids: np.ndarray) -> np.ndarray:
        """Row indices of the given particle ids in this frame; -1 where absent.

        Works on any shape of `ids` (e.g. (M, d+1) simplices given by ids).
        """
        ids = np.asarray(ids, dtype=np.int64)
        table = self._id_table()
        if table is not None:  # ids 0..~n: a lookup table (a binary search per id cost 7 ms for 60,000 of them)
            inside = (ids >= 0) & (ids < table.size)
            return np.where(inside, table[np.where(inside, ids, 0)], -1).astype(np.int64)
        order = np.argsort(self.ids, kind="stable")
        sorted_ids = self.ids[order]
        pos = np.searchsorted(sorted_ids, ids)
        pos_clipped = np.minimum(pos, max(len(sorted_ids) - 1, 0))
        if len(sorted_ids) == 0:
            return np.full(ids.shape, -1, dtype=np.int64)
        found = sorted_ids[pos_clipped] == ids
        return np.where(found, order[pos_clipped], -1).astype(np.int64)

    def _id_table(self) -> Optional[np.ndarray]:
        """id -> row (-1: absent) for ids that are distinct integers in 0..4n+1024, else None (then `index_of` searches
        the sorted ids: the same answers). Made from the ids as they are at each call (a Frame's arrays may be
        replaced)."""
        own = np.asarray(self.ids)
        n = own.shape[0]
        if n == 0 or own.dtype.kind not in "iu":
            return None
        lo, hi = int(own.min()), int(own.max())
        if lo < 0 or hi >= 4 * n + 1024:
            return None
        table = np.full(hi + 1, -1, dtype=np.int64)
        rows = np.arange(n, dtype=np.int64)
        table[own] = rows
        if not np.array_equal(table[own], rows):  # a repeated id: the sorted search's answer (its first row)
            return None
        return table

    def subset(self, mask: np.ndarray) -> "Frame":
        """A frame with only the particles where `mask` is True."""
        mask = np.asarray(mask)
        extra = {
            k: (val[mask] if isinstance(val, np.ndarray) and val.shape[:1] == (self.n,) else val)
            for k, val in self.extra.items()
        }
        return Frame(
            ids=self.ids[mask],
            x=self.x[mask],
            v=None if self.v is None else self.v[mask],
            radii=self.radii[mask],
            time=self.time,
            step=self.step,
            source=self.source,
            extra=extra,
            cell=self.cell,
        )

    def as_2d(self) -> "Frame":
        """Drop z: for quasi-2D scenes (one layer of spheres, z and vz fixed)."""
        if self.dim == 2:
            return self
        return Frame(
            ids=self.ids,
            x=self.x[:, :2],
            v=None if self.v is None else self.v[:, :2],
            radii=self.radii,
            time=self.time,
            step=self.step,
            source=self.source,
            extra=dict(self.extra),
            cell=None if self.cell is None else self.cell.as_2d(),
        )


# ---------------------------------------------------------------------------------------------- shared rules
def is_planar(x: np.ndarray, v: Optional[np.ndarray] = None) -> bool:
    """Whether 3D particle data is one flat layer: every z equal and (when known) every vz zero.

    The one rule for deciding that a run is quasi-2D (spheres in one layer at constant z, as the shipped
    LIGGGHTS biaxial and YADE scenes with ``blockedDOFs`` z are); `choose_dim` applies it.
    """
    x = np.asarray(x)
    if x.ndim != 2 or x.shape[1] < 3 or x.shape[0] == 0:
        return x.ndim == 2 and x.shape[1] == 2
    z = x[:, 2]
    if not bool(z.min() == z.max()):
        return False
    return v is None or np.asarray(v).shape[1] < 3 or not np.asarray(v)[:, 2].any()


def decide_dim(requested: Optional[int], planar: bool) -> int:
    """The dimension of the analysis: `requested` (2 or 3), else 2 for a planar (quasi-2D) particle set.

    The one decision; `choose_dim` applies it to a Frame, the YADE adapter to its scene (planar: every sphere
    has 'z' in ``blockedDOFs``, known before any position is read).
    """
    if requested not in (None, 2, 3):
        raise ValueError(f"dim must be 2, 3 or None (automatic), got {requested!r}")
    return int(requested) if requested is not None else (2 if planar else 3)


def choose_dim(frame: "Frame", requested: Optional[int] = None, *, planar: Optional[bool] = None) -> "Frame":
    """The frame in the dimension of the analysis: `requested` (2 or 3), or 2 when the frame is planar.

    `planar` overrides the test on the data (`is_planar`). A 3D request on a 2D frame is an error. The file
    and LIGGGHTS sources decide the dimension through this function, the YADE engine through `decide_dim`.
    """
    if requested == 3 and frame.dim == 2:
        raise FrameError(f"dim=3 asked for, but {frame.source or 'the frame'} has 2D positions")
    if frame.dim == 2:
        decide_dim(requested, True)  # checks `requested`
        return frame
    if requested is None and planar is None:
        planar = is_planar(frame.x, frame.v)
    return frame.as_2d() if decide_dim(requested, bool(planar)) == 2 else frame


@dataclass
class Increment:
    """Two frames as one increment (method.md sec. 2, eq. 7): the central difference of positions.

    `ref` holds the particles present in both frames (in the later frame's order, its ids, radii and extras);
    `points` are the midpoint positions, `velocities` the increments over `dt`, `time` the midpoint time.
    """

    ref: "Frame"
    points: np.ndarray
    velocities: np.ndarray
    dt: float
    time: float
    x0: np.ndarray
    x1: np.ndarray
    cell: Optional[PeriodicCell] = None  #: the cell at the midpoint, its rate (H1 - H0)/dt


def central_difference(prev: "Frame", frame: "Frame") -> Increment:
    """The increment from `prev` to `frame` (eq. 7): x_mid = (x0 + x1)/2, v = (x1 - x0)/dt, t_mid.

    The one implementation of the central difference: the Tracker's rate='increment' and the strain
    estimators of `reftri.analysis.methods` both use it. Raises ValueError unless time advances.
    """
    dt = float(frame.time - prev.time)
    if not dt > 0:
        raise ValueError(f"frames must advance in time: {prev.time} then {frame.time}"
                         f"{' in ' + frame.source if frame.source else ''}")
    if prev.ids.shape == frame.ids.shape and np.array_equal(prev.ids, frame.ids):  # the same particles, in order
        j = np.arange(frame.n, dtype=np.int64)
    else:
        j = prev.index_of(frame.ids)
    both = j >= 0
    ref = frame if bool(both.all()) else frame.subset(both)
    x0 = prev.x[j[both]]
    x1 = ref.x
    cell = None
    if frame.cell is not None and frame.cell.any_periodic:
        c0 = prev.cell if prev.cell is not None else frame.cell
        x0 = minimum_image_increment(x0, x1, c0, frame.cell)
        H1 = continuous_matrix(c0.matrix, frame.cell.matrix)  # the same basis across a box flip
        cell = PeriodicCell(0.5 * (c0.matrix + H1), 0.5 * (c0.origin + frame.cell.origin),
                            frame.cell.periodic, (H1 - c0.matrix) / dt)
    return Increment(ref=ref, points=0.5 * (x0 + x1), velocities=(x1 - x0) / dt, dt=dt,
                     time=0.5 * (prev.time + frame.time), x0=x0, x1=x1, cell=cell)
