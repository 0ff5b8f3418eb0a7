"""The per-step pipeline: Frame -> simplices -> fields -> statistics (design.md), computing only.

One simulator-agnostic `Tracker` takes a `Frame` per output step and returns a `StepResult`; files are
*sinks* the caller attaches (`reftri.io.sinks`: VTU/PVD series, stats.csv, summary.json), and every sink
receives every result. The YADE engine, the LIGGGHTS hook and the dump post-hook are frame sources: they
turn their simulator's state into `(Frame, scalars)` and hand them over (`Tracker.run` over any iterable).

Modes (method.md secs. 2, 4, 5):
- rate='velocity': L from positions and velocities of the frame (eq. 1);
  rate='increment': L at the midpoint between the previous and this frame from the position increments
  (central difference, eq. 7, `reftri.core.frame.central_difference`). The first frame then only primes.
- mode='resample': fresh random simplices every step (independent queries);
  mode='persistent': simplices stay attached to the same particle ids (`PersistentSimplices`), carrying the
  time integrals int tr(L) dt, int D dt and gamma_max = int gdot_max dt (eqs. 14-16); simplices that lose a
  vertex particle or become poorly shaped are replaced without touching the totals of the others.

Boundary scalars (platen positions, stresses) given with a frame are referred to the row's time by
`reftri.core.boundary.BoundaryAligner` (the increment's midpoint in rate='increment'), and D22_bc (eq. 17)
is derived there.
"""
from __future__ import annotations

import logging
import sys
from dataclasses import dataclass, field
from typing import Any, Dict, Iterable, List, Mapping, Optional, Protocol, Sequence, Tuple, Union

import numpy as np

from reftri import __version__
from reftri.core.boundary import BoundaryAligner
from reftri.core.config import TrackerConfig, config_to_data, quantities_for
from reftri.core.frame import Frame, central_difference
from reftri.core.kinematics import SimplexFields, simplex_fields, simplex_quality
from reftri.core.periodic import PeriodicCell, extend_points, periodic_tiling, sample_periodic_simplices
from reftri.core.persistent import PersistentSimplices
from reftri.core.quantities import QUANTITIES, quantity
from reftri.core.region_stats import MIN_SIMPLICES_FOR_CI, RegionStatistics, region_statistics
from reftri.core.regression_mean import CellCentroids
from reftri.core.regions import resolve_region
from reftri.core.sampling import delaunay_simplices, rattler_mask, sample_simplices
from reftri.core.stats import CellGrid
from reftri.core.tiling import MaterialCells

log = logging.getLogger("reftri")
log.addHandler(logging.NullHandler())  # `assume` prints its line itself: without logging configured, Python's
# last-resort handler printed every assumption a second time

__all__ = ["Tracker", "TrackerConfig", "StepResult", "Sink", "CollectingSink", "quantity", "QUANTITIES"]


@dataclass
class StepResult:
    """What one output step produced (the data every sink receives)."""

    time: float  #: the row's time (the increment's midpoint in rate='increment')
    step: int
    dt: Optional[float]  #: the increment's length (rate='increment'), else None
    simplex_ids: np.ndarray  #: (M, d+1) particle ids of the vertices
    simplex_index: np.ndarray  #: (M,) simplex serial numbers (persistent across steps in mode='persistent')
    simplices: np.ndarray  #: (M, d+1) vertex row indices into `points`
    points: np.ndarray  #: (N, d) positions the simplices refer to (midpoints in rate='increment')
    point_ids: np.ndarray  #: (N,) particle ids of `points`
    radii: np.ndarray  #: (N,)
    velocities: np.ndarray  #: (N, d) velocities (increments over dt in rate='increment')
    excluded: np.ndarray  #: (N,) bool: not a vertex (rattler, or excluded by the source)
    fields: SimplexFields
    centroids: np.ndarray  #: (M, d)
    statistics: Dict[str, RegionStatistics]  #: region ('all' first) -> its statistics
    counts: Dict[str, Any]  #: n_simplices, n_invalid, n_flipped, n_replaced, edge_length
    scalars: Dict[str, Any]  #: boundary scalars referred to this row's time (D22_bc derived)
    integrals: Dict[str, np.ndarray]  #: persistent: int_tr_L, int_D, gamma_max, born per simplex
    persistent: bool = False
    point_extra: Dict[str, np.ndarray] = field(default_factory=dict)  #: per-point arrays (coordination)
    files: Dict[str, str] = field(default_factory=dict)  #: what sinks wrote for this step (e.g. 'vtu')
    #: per-particle fields (config.point_fields): name -> (N, ...) arrays in the order of `points`
    point_data: Dict[str, np.ndarray] = field(default_factory=dict)
    grid: Any = None  #: the field on a regular grid (config.field_grid): a core.particle_fields.GridField
    #: periodic cell: `points` are the particles (the first n_primary rows) followed by the image copies the
    #: simplices use (`image_of`: the particle row of each copy); None for an open specimen
    n_primary: Optional[int] = None
    image_of: Optional[np.ndarray] = None
    #: the stats.csv row, once made (`reftri.io.schema.stats_row` keeps it here: the stats sink and the worker's
    #: reply both need it)
    row: Optional[Dict[str, Any]] = None


def _centroids(points: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """points[idx].mean(axis=1), the same numbers (vertex by vertex in order, then / (d+1)), without the (M, d+1, d)
    intermediate and the strided reduction (3x faster)."""
    if idx.shape[0] == 0:
        return points[idx].mean(axis=1)
    if points.shape[0] > idx.size:  # far more particles than vertices (10^6, 12,000 triangles): rows, one cache
        # line each (take(axis=0): the rows of points[i] without fancy indexing's row-by-row iterator: 2.5 against
        # 0.4 ms in the 10^6-particle step)
        c = points.take(idx[:, 0], axis=0)
        for k in range(1, idx.shape[1]):
            c += points.take(idx[:, k], axis=0)
        c /= idx.shape[1]
        return c
    # coordinate by coordinate (the columns stay in cache): gathering (M,) numbers from a column is 2-3x faster
    # than (M, d) rows
    out = np.empty((idx.shape[0], points.shape[1]), dtype=points.dtype)
    cols = np.ascontiguousarray(idx.T)
    for a in range(points.shape[1]):
        x = points[:, a]
        c = x.take(cols[0])
        for k in range(1, cols.shape[0]):
            c += x.take(cols[k])
        c /= idx.shape[1]
        out[:, a] = c
    return out


class Sink(Protocol):
    """Where results go: `write` gets every StepResult, `close` the run's summary (a dict it may add to)."""

    def write(self, result: StepResult) -> None: ...

    def close(self, summary: Dict[str, Any]) -> None: ...


class CollectingSink:
    """Keeps every StepResult in memory (`results`): the pipeline without files."""

    def __init__(self) -> None:
        self.results: List[StepResult] = []

    def write(self, result: StepResult) -> None:
        self.results.append(result)

    def close(self, summary: Dict[str, Any]) -> None:
        pass


FrameItem = Union[Frame, Tuple[Frame, Optional[Mapping[str, Any]]]]


class Tracker:
    """Reference simplices through a run (MDAnalysis habit: prepare / per-frame / conclude).

    >>> tr = Tracker(TrackerConfig(edge_length=5e-3, count=3000), sinks=run_folder_sinks("run/"))
    >>> for frame in frames: tr.step(frame, scalars={"H": ..., "v_bc": ...})
    >>> tr.close()

    or ``Tracker(config, sinks=...).run(frames)`` over frames or (frame, scalars) pairs. Without sinks it
    writes nothing (`CollectingSink` keeps the results in memory); `reftri.io.sinks.run_folder_sinks(config)`
    are the files of a run folder.
    """

    def __init__(self, config: Optional[TrackerConfig] = None, *, sinks: Optional[Sequence[Sink]] = None,
                 **options: Any):
        if config is None:
            config = TrackerConfig(**options)
        elif options:
            config = config.replace(**options)
        self.config = config
        if sinks is None:
            sinks = default_sinks(config)
        self.sinks: List[Sink] = list(sinks)
        self.rng = np.random.default_rng(config.seed)
        self.previous: Optional[Frame] = None
        self.dim: Optional[int] = None
        self.edge_length: Optional[float] = config.edge_length
        self.simplices = PersistentSimplices()
        self.aligner = BoundaryAligner(increment=config.rate == "increment")
        self.n_steps = 0
        self._tiling: Optional[MaterialCells] = None  # the area means' cell weights
        self._centroids: Optional[CellCentroids] = None  # their material centroids (the regression area means)
        self._cell: Optional[PeriodicCell] = None  # this step's periodic cell (None: open specimen)
        self.last: Optional[StepResult] = None
        self.assumptions: Dict[str, str] = {}  #: what the run assumed (key -> message), in summary.json
        self.closed = False

    # ------------------------------------------------------------------ helpers
    @property
    def n_replaced_total(self) -> int:
        return self.simplices.n_replaced_total

    def assume(self, key: str, message: str) -> None:
        """Record an assumption of the run once: a warning on stderr now, a line in summary.json at the end."""
        if key in self.assumptions:
            return
        self.assumptions[key] = message
        log.warning(message)
        print(f"reftri: warning: {message}", file=sys.stderr, flush=True)

    def _exclude_mask(self, frame: Frame) -> np.ndarray:
        excl = np.zeros(frame.n, dtype=bool)
        if "exclude" in frame.extra:
            excl |= np.asarray(frame.extra["exclude"], dtype=bool)
        if self.config.exclude_rattlers:
            if "coordination" in frame.extra:
                excl |= rattler_mask(frame.extra["coordination"], frame.dim, self.config.min_contacts)
            else:
                self.assume("rattlers_not_excluded",
                            f"no contact counts in {frame.source or 'the frames'}: rattlers cannot be excluded, "
                            "every particle may be a vertex")
        return excl

    def _sample(self, x: np.ndarray, frame: Frame, count: int, avoid_idx: Optional[np.ndarray],
                exclude: np.ndarray, avoid_shifts: Optional[np.ndarray] = None):
        """(rows, shifts) of `count` fresh simplices; shifts None for an open specimen."""
        c = self.config
        region = resolve_region(c.sample_region, frame)
        if self._cell is not None:
            return sample_periodic_simplices(
                x, frame.radii, self._cell, self.edge_length, count, seed=self.rng, region=region,
                exclude=exclude, radius_quantile=c.radius_quantile, prefer_large=c.prefer_large,
                min_quality=c.min_quality, avoid=None if avoid_idx is None else (avoid_idx, avoid_shifts))
        return sample_simplices(
            x, frame.radii, self.edge_length, count, seed=self.rng, region=region,
            exclude=exclude, radius_quantile=c.radius_quantile,
            prefer_large=c.prefer_large, min_quality=c.min_quality, avoid=avoid_idx,
        ), None

    def _check_dimension(self, frame: Frame) -> None:
        if self.dim is None:
            self.dim = frame.dim
        elif frame.dim != self.dim:
            raise ValueError(f"frame{' ' + frame.source if frame.source else ''} has dimension {frame.dim}, "
                             f"earlier frames {self.dim}")
        if self.edge_length is None:
            self.edge_length = float(self.config.edge_diameters * 2.0 * frame.radii.mean())

    def _for_assumptions(self, frame: Frame) -> None:
        for item in frame.extra.get("assumptions", ()) or ():
            key, message = item if isinstance(item, (tuple, list)) else (str(item), str(item))
            self.assume(str(key), str(message))

    # ------------------------------------------------------------------ one step
    def step(self, frame: Frame, scalars: Optional[Mapping[str, Any]] = None) -> Optional[StepResult]:
        """Process one output step; the sinks get the result. None for the priming frame of rate='increment'.

        `scalars`: boundary quantities sampled at this frame's time (the Tracker refers them to the row's
        time and derives D22_bc, `reftri.core.boundary`).
        """
        if self.closed:
            raise RuntimeError("the tracker is closed")
        c = self.config
        self._check_dimension(frame)
        self._for_assumptions(frame)
        row_scalars = self.aligner.row_scalars(scalars)
        if c.rate == "velocity":
            if frame.v is None:
                raise ValueError(f"frame{' ' + frame.source if frame.source else ''} has no velocities; "
                                 "use rate='increment' (central difference of positions)")
            ref, points, vel, dt, t = frame, frame.x, frame.v, None, frame.time
            cell = frame.cell
        else:
            prev, self.previous = self.previous, frame
            if prev is None:
                return None
            inc = central_difference(prev, frame)  # particles present in both frames, in this frame's order
            ref, points, vel, dt, t = inc.ref, inc.points, inc.velocities, inc.dt, inc.time
            cell = inc.cell
        self._cell = cell if cell is not None and cell.any_periodic else None
        if self._cell is not None and self._cell.rate is None:
            self.assume("periodic_cell_rate",
                        f"the periodic cell of {frame.source or 'the frames'} comes without its rate: images move "
                        "with their particle's velocity (right only for a cell that does not deform)")
        born = t if c.rate == "velocity" else t - 0.5 * dt
        exclude = self._exclude_mask(ref)
        idx, shifts, n_replaced = self._simplices_for(points, ref, vel, born, exclude)
        n_primary = image_of = grid_points = same_block = None
        ids, radii = ref.ids, ref.radii
        coordination = ref.extra.get("coordination")
        if self._cell is not None:  # the image copies the simplices use become points of their own
            cl = self._cell
            ext = extend_points(points, vel, idx, shifts, cl.matrix, cl.rate)
            n_primary, image_of = points.shape[0], ext.image_of
            rows = np.concatenate([np.arange(n_primary), image_of])
            grid_points = cl.wrap(points)[0]
            same_block = rows
            points, vel, idx = ext.points, ext.velocities, ext.simplices
            ids, radii, exclude = ids[rows], radii[rows], exclude[rows]
            if coordination is not None:
                coordination = np.asarray(coordination)[rows]
        fields = simplex_fields(points, vel, idx, degenerate_quality=c.degenerate_quality)
        P = self.simplices
        if c.mode == "persistent":
            P.integrate(fields, c.rate, dt, t)
        centroids = _centroids(points, idx)
        statistics = self._statistics(fields, centroids, points, ref, vel, idx, grid_points, same_block)
        counts = {
            "n_simplices": int(idx.shape[0]), "n_invalid": int((~fields.valid).sum()),
            "n_flipped": int(((fields.flags & 1) != 0).sum()), "n_replaced": int(n_replaced),
            "edge_length": float(self.edge_length),
        }
        point_extra = {}
        if coordination is not None:
            point_extra["coordination"] = np.asarray(coordination)
        result = StepResult(
            time=t, step=frame.step, dt=dt, simplex_ids=P.ids, simplex_index=P.serial, simplices=idx,
            points=points, point_ids=ids, radii=radii, velocities=vel, excluded=exclude,
            fields=fields, centroids=centroids, statistics=statistics, counts=counts,
            scalars=row_scalars or {}, integrals=dict(P.integrals), persistent=c.mode == "persistent",
            point_extra=point_extra, n_primary=n_primary, image_of=image_of,
        )
        if c.point_fields or c.field_grid is not None:
            self._particle_fields(result, dt)
        for sink in self.sinks:
            sink.write(result)
        self.n_steps += 1
        self.last = result
        return result

    def _particle_fields(self, r: StepResult, dt: Optional[float]) -> None:
        """The per-particle field (and grid) of `core.particle_fields` into r.point_data / r.grid."""
        from reftri.core.particle_fields import grid_field, particle_field

        c = self.config
        edge = float(c.field_edge or self.edge_length)
        pf = particle_field(r.points, r.velocities, edge, per_point=c.field_per_point, exclude=r.excluded,
                            combine=c.field_combine, dt=dt, seed=int(self.rng.integers(2 ** 31)))
        if c.point_fields:
            r.point_data = pf.point_data()
        if c.field_grid is not None:
            r.grid = grid_field(r.points, pf, c.field_grid * edge)

    def _quality(self, points: np.ndarray, idx: np.ndarray, shifts: Optional[np.ndarray]) -> np.ndarray:
        if shifts is None:
            return simplex_quality(points, idx)
        ext = extend_points(points, None, idx, shifts, self._cell.matrix, None)
        return simplex_quality(ext.points, ext.simplices)

    def _simplices_for(self, points: np.ndarray, ref: Frame, vel: np.ndarray, born: float,
                       exclude: np.ndarray) -> Tuple[np.ndarray, Optional[np.ndarray], int]:
        """Vertex rows (and periodic image shifts, None for an open specimen) of this step's simplices: fresh
        ones, or the persistent set with replacements."""
        c, P, d = self.config, self.simplices, self.dim
        periodic = self._cell is not None
        if c.mode == "resample" or P.empty or periodic != (P.shifts is not None):
            idx, shifts = self._choose(points, ref, vel, exclude)
            P.reset(ref.ids[idx], d, born, shifts)
            return idx, shifts, 0
        idx = ref.index_of(P.ids)
        shifts = P.shifts
        missing = (idx < 0).any(axis=1)
        q = np.full(idx.shape[0], np.nan)
        if (~missing).any():
            q[~missing] = self._quality(points, idx[~missing], None if shifts is None else shifts[~missing])
        bad = missing | ~(np.abs(q) >= c.replace_quality)
        if not bad.any():
            return idx, shifts, 0
        keep = ~bad
        new, new_shifts = self._sample(points, ref, int(bad.sum()), idx[keep], exclude,
                                       None if shifts is None else shifts[keep])
        idx = np.concatenate([idx[keep], new])
        P.replace(keep, ref.ids[new], d, born, new_shifts)
        return idx, P.shifts, int(bad.sum())

    def _choose(self, points: np.ndarray, ref: Frame, vel: np.ndarray, exclude: np.ndarray):
        c = self.config
        if c.sampling == "delaunay":  # the tiling of every vertex particle (sample_region, if any, by centroid)
            keep = np.flatnonzero(~exclude)
            region = resolve_region(c.sample_region, ref)
            if self._cell is not None:  # the periodic tiling: simplices across the faces join images
                r, sh = periodic_tiling(points[keep], self._cell)
                idx = keep[r]
                if region is not None:
                    inside = region.contains((points[idx] + self._cell.shift_vectors(sh)).mean(axis=1))
                    idx, sh = idx[inside], sh[inside]
                return idx, sh
            idx = keep[delaunay_simplices(points[keep])]
            return (idx if region is None else idx[region.contains(points[idx].mean(axis=1))]), None
        if c.adaptive_tolerance is None or c.mode == "persistent" or self._cell is not None:
            if c.adaptive_tolerance is not None and self._cell is not None:
                self.assume("periodic_not_adaptive", "adaptive sampling is not available in a periodic cell: "
                            f"{int(c.count)} simplices are drawn")
            return self._sample(points, ref, int(c.count), None, exclude)
        from reftri.core.stats import adaptive_sample

        def evaluate(s: np.ndarray) -> np.ndarray:
            return quantity(simplex_fields(points, vel, s, degenerate_quality=c.degenerate_quality),
                            c.adaptive_quantity)

        res = adaptive_sample(
            lambda k, taken: self._sample(points, ref, k, taken, exclude)[0], evaluate,
            tolerance=c.adaptive_tolerance, batch=c.adaptive_batch, cap=int(c.count), ci=c.ci,
        )
        return (res.simplices if res.simplices.size else np.empty((0, self.dim + 1), dtype=np.int64)), None

    def _statistics(self, fields: SimplexFields, centroids: np.ndarray, points: np.ndarray,
                    ref: Frame, vel: Optional[np.ndarray] = None, idx: Optional[np.ndarray] = None,
                    grid_points: Optional[np.ndarray] = None,
                    same_block: Optional[np.ndarray] = None) -> Dict[str, RegionStatistics]:
        c = self.config
        regions: Dict[str, Any] = {"all": None}
        for name, reg in c.regions.items():
            regions[name] = resolve_region(reg, ref)
        invalid = ~fields.valid  # computed once for every quantity
        values = {q: quantity(fields, q, invalid) for q in quantities_for(c.quantities, fields.dim)}
        if c.mode == "persistent":
            for k in ("int_tr_L", "gamma_max"):
                v = self.simplices.integrals[k].copy()
                v[invalid] = np.nan
                values[k] = v
        stats = region_statistics(
            values, centroids, fields, regions, ci=c.ci, ci_method=c.ci_method,
            cell_size=c.area_cell * self.edge_length if c.area_cell > 0 else None, points=points,
            cell_grid=lambda name, region_points: self._material_cells(name, region_points, ref),
            # the particle-block errors (cells of one area cell, else one edge), unless block_sem='off'
            velocities=vel if c.block_sem != "off" else None, simplices=idx,
            block_size=(c.block_cell or (c.area_cell if c.area_cell > 0 else 1.0)) * self.edge_length,
            grid_points=grid_points, same_block=same_block,
            cell_centroids=(lambda name, grid, region_points: self._cell_centroids(name, grid, region_points, ref))
            if self._regression_area_mean(ref) else None,
        )
        for rname, s in stats.items():
            if s.n_valid < MIN_SIMPLICES_FOR_CI:
                self.assume(f"few_simplices_{rname}",
                            f"region {rname!r} has {s.n_valid} valid simplices at step {ref.step} (fewer than "
                            f"{MIN_SIMPLICES_FOR_CI}): its confidence intervals are not to be trusted "
                            "(NaN below 2)")
        return stats

    def _material_cells(self, region: str, region_points: np.ndarray, ref: Frame) -> CellGrid:
        """The cells of a region's area means with their area (volume) of material (`tiling.MaterialCells`:
        recomputed every `tiling_every` steps, and at once when the particles change)."""
        if self._tiling is None:
            self._tiling = MaterialCells(self.config.tiling_every)
        return self._tiling.grid(region, region_points, self.config.area_cell * self.edge_length,
                                 float(ref.radii.max()), ids=ref.ids, step=self.n_steps)

    def _regression_area_mean(self, ref: Frame) -> bool:
        """Whether the area means are the regression ones (area_mean; 'auto': in 3D)."""
        m = self.config.area_mean
        return m == "regression" or (m == "auto" and ref.x.shape[1] == 3)

    def _cell_centroids(self, region: str, grid: CellGrid, region_points: np.ndarray, ref: Frame) -> np.ndarray:
        """The material centroids of a region's area-mean cells (`regression_mean.CellCentroids`), computed when
        `tiling.MaterialCells` recomputes the weights."""
        if self._centroids is None:
            self._centroids = CellCentroids()
        computed = None if self._tiling is None else self._tiling.computed.get(region)
        return self._centroids.centroids(region, grid, region_points, float(ref.radii.max()), computed)

    # ------------------------------------------------------------------ a whole run
    def run(self, frames: Iterable[FrameItem], *, close: bool = True,
            summary: Optional[Mapping[str, Any]] = None) -> Dict[str, Any]:
        """Step through `frames` (Frames, or (Frame, scalars) pairs: any frame source), then close.

        Returns the summary (`close`); with close=False the tracker stays open and the summary so far
        is returned without closing the sinks.
        """
        for item in frames:
            frame, scalars = item if isinstance(item, tuple) else (item, None)
            self.step(frame, scalars)
        return self.close(summary) if close else self.summary(summary)

    # ------------------------------------------------------------------ conclude
    def summary(self, extra: Optional[Mapping[str, Any]] = None) -> Dict[str, Any]:
        """The run's summary: version, options, edge length, counts, assumptions, plus `extra`."""
        out: Dict[str, Any] = {
            "reftri_version": __version__,
            "config": config_to_data(self.config),
            "edge_length": self.edge_length,
            "n_steps": self.n_steps,
            "n_replaced_total": self.n_replaced_total,
        }
        if self.assumptions:
            out["assumptions"] = dict(self.assumptions)
        if extra:
            out.update(extra)
        return out

    def close(self, summary: Optional[Mapping[str, Any]] = None) -> Dict[str, Any]:
        """Close every sink with the run's summary (summary.json is one of them) and return the summary."""
        out = self.summary(summary)
        if self.closed:
            return out
        self.closed = True
        errors = []
        for sink in self.sinks:
            try:
                sink.close(out)
            except Exception as exc:  # noqa: BLE001 - close the others, then report
                errors.append(exc)
        if errors:
            raise errors[0]
        return out


def default_sinks(config: TrackerConfig) -> List[Sink]:
    """No sinks: the Tracker computes only. A config that names a run folder needs its sinks attached."""
    if config.out is not None:
        raise ValueError(
            f"TrackerConfig(out={config.out!r}): the Tracker computes only; attach the run folder's sinks, "
            "Tracker(config, sinks=reftri.io.sinks.run_folder_sinks(config)), or run it through "
            "reftri.sim.worker.TrackerWorker(config), which does")
    return []
