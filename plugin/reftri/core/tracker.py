"""The per-step pipeline: Frame -> simplices -> fields -> statistics and files (design.md).

One simulator-agnostic `Tracker` takes a `Frame` per output step. The YADE
engine, the LIGGGHTS library hook and the dump post-hook only turn their
simulator's state into Frames and call `Tracker.step`.

Modes (method.md secs. 2, 4, 5):
- rate='velocity': L from positions and velocities of the frame (eq. 1);
  rate='increment': L at the midpoint between the previous and this frame from
  the position increments (central difference, eq. 7). The first frame then only
  primes the tracker.
- mode='resample': fresh random simplices every step (independent queries);
  mode='persistent': simplices stay attached to the same particle ids, carrying
  the time integrals int tr(L) dt, int D dt and gamma_max = int gdot_max dt (eqs. 14-16);
  simplices that lose a vertex particle or become poorly shaped are replaced
  without touching the totals of the others.
"""
from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Dict, Mapping, Optional, Sequence, Tuple

import numpy as np

from reftri import __version__
from reftri.core.frame import Frame, central_difference
from reftri.core.kinematics import (
    DEGENERATE_QUALITY,
    FLAG_DEGENERATE,
    FLAG_MISSING,
    SimplexFields,
    simplex_fields,
    simplex_quality,
)
from reftri.core.regions import RegionLike, resolve_region
from reftri.core.sampling import eligible_particles, material_tiling_simplices, rattler_mask, sample_simplices, tiling_measure
from reftri.core.stats import CellGrid, area_summary, conjugate_direction_means, summarize, summarize_columns

log = logging.getLogger("reftri")

#: quantity name -> function of (fields) giving one value per simplex
_QUANTITIES: Dict[str, Callable[[SimplexFields], np.ndarray]] = {
    "tr_L": lambda f: f.tr_L,
    "gdot_max": lambda f: f.gdot_max,
}
for _i in range(3):
    for _j in range(3):
        _QUANTITIES[f"L{_i + 1}{_j + 1}"] = (lambda i, j: lambda f: f.L[:, i, j])(_i, _j)
        _QUANTITIES[f"D{_i + 1}{_j + 1}"] = (lambda i, j: lambda f: f.D[:, i, j])(_i, _j)
        _QUANTITIES[f"W{_i + 1}{_j + 1}"] = (lambda i, j: lambda f: f.W[:, i, j])(_i, _j)


def quantity(fields: SimplexFields, name: str) -> np.ndarray:
    """Per-simplex values of a named quantity (L11.., D11.., W12.., tr_L, gdot_max), NaN where invalid."""
    if name not in _QUANTITIES:
        raise KeyError(f"unknown quantity {name!r}; known: {sorted(_QUANTITIES)}")
    vals = np.array(_QUANTITIES[name](fields), dtype=float)
    vals[~fields.valid] = np.nan
    return vals


@dataclass
class TrackerConfig:
    """Options of a `Tracker`; every adapter passes its options through to this."""

    edge_length: Optional[float] = None  #: absolute edge length; None: edge_diameters x mean diameter
    count: int = 3000  #: simplices per step (the cap when adaptive_tolerance is set)
    edge_diameters: float = 5.0
    rate: str = "velocity"  #: 'velocity' or 'increment'
    mode: str = "resample"  #: 'resample' or 'persistent'
    regions: Mapping[str, RegionLike] = field(default_factory=dict)  #: statistics regions besides 'all'
    sample_region: RegionLike = None  #: restrict sampling to this region
    radius_quantile: float = 0.0
    prefer_large: float = 0.0
    exclude_rattlers: bool = True  #: uses frame.extra['coordination'] when present
    min_contacts: Optional[int] = None  #: rattler if fewer contacts (default: d)
    min_quality: float = 0.6
    degenerate_quality: float = DEGENERATE_QUALITY
    replace_quality: float = 0.2  #: persistent: replace simplices whose |quality| fell below this
    quantities: Sequence[str] = ("D11", "D22", "D12", "W12", "tr_L", "gdot_max")
    ci: float = 0.95
    ci_method: str = "t"
    area_cell: float = 1.0  #: cell side (edge lengths) of the post-stratified area means ({region}_{Q}_area_*); 0: none
    #: re-triangulate the area means' material tiling every this many steps; in between the same triangles,
    #: carried by the particles, are measured again (at once anew if they fold or the particles change)
    tiling_every: int = 10
    adaptive_tolerance: Optional[float] = None  #: resample until the CI half-width of adaptive_quantity is below
    adaptive_quantity: str = "D22"
    adaptive_batch: int = 500
    seed: Optional[int] = None
    out: Optional[str] = None
    name: str = "reftri"
    vtu_every: int = 1  #: write a VTU every this many output steps, and the last one (0: never)
    vtu_count: Optional[int] = None  #: write only the first vtu_count simplices of a step (a random subset); stats use all
    compression: Optional[str] = None  #: meshio VTU compression (None is ~7x faster than 'zlib')
    #: per-particle fields (`core.particle_fields`): L, D, W, tr L, gdot_max at every particle, the robust
    #: combination of ~field_per_point simplices incident to it, as VTU point data field_* (and StepResult.point_data)
    point_fields: bool = False
    field_edge: Optional[float] = None  #: edge length of the field's simplices (length units); None: edge_length
    field_per_point: float = 8.0  #: mean number of simplices per particle of the field
    field_combine: str = "robust"  #: 'robust' (rattler-like outliers left out) or 'mean'
    #: also the field on a regular grid of this spacing (in field edge lengths; e.g. 0.5), written as a VTI
    #: series field_<step>.vti / field.pvd beside the VTU series (StepResult.grid); None: no grid
    field_grid: Optional[float] = None

    def __post_init__(self) -> None:
        if self.rate not in ("velocity", "increment"):
            raise ValueError(f"rate must be 'velocity' or 'increment', got {self.rate!r}")
        if self.mode not in ("resample", "persistent"):
            raise ValueError(f"mode must be 'resample' or 'persistent', got {self.mode!r}")
        if self.edge_length is not None and not (self.edge_length > 0):
            raise ValueError(f"edge_length must be positive, got {self.edge_length}")
        if int(self.count) <= 0:
            raise ValueError(f"count must be positive, got {self.count}")
        if int(self.tiling_every) < 1:
            raise ValueError(f"tiling_every must be >= 1, got {self.tiling_every}")
        if self.vtu_count is not None and int(self.vtu_count) <= 0:
            raise ValueError(f"vtu_count must be positive or None, got {self.vtu_count}")
        for q in self.quantities:
            if q not in _QUANTITIES:
                raise ValueError(f"unknown quantity {q!r}; known: {sorted(_QUANTITIES)}")
        if "all" in self.regions:
            raise ValueError("region name 'all' is reserved for the whole specimen")
        if self.field_combine not in ("robust", "mean"):
            raise ValueError(f"field_combine must be 'robust' or 'mean', got {self.field_combine!r}")
        if self.field_edge is not None and not (self.field_edge > 0):
            raise ValueError(f"field_edge must be positive, got {self.field_edge}")
        if not (self.field_per_point > 0):
            raise ValueError(f"field_per_point must be positive, got {self.field_per_point}")
        if self.field_grid is not None and not (self.field_grid > 0):
            raise ValueError(f"field_grid must be positive (grid spacing in field edge lengths), got {self.field_grid}")


@dataclass
class StepResult:
    """What one output step produced."""

    time: float
    step: int
    dt: Optional[float]
    simplex_ids: np.ndarray  #: (M, d+1) particle ids of the vertices
    simplex_index: np.ndarray  #: (M,) persistent simplex serial numbers
    simplices: np.ndarray  #: (M, d+1) vertex row indices into `points`
    points: np.ndarray  #: (N, d) positions the simplices refer to (midpoint in increment mode)
    point_ids: np.ndarray
    fields: SimplexFields
    centroids: np.ndarray
    row: Dict[str, Any]  #: the statistics row written to the CSV
    integrals: Dict[str, np.ndarray]
    vtu: Optional[Path] = None
    #: per-particle fields (config.point_fields): name -> (N, ...) arrays in the order of `points`
    point_data: Dict[str, np.ndarray] = field(default_factory=dict)
    grid: Any = None  #: the field on a regular grid (config.field_grid): a particle_fields.GridField
    vti: Optional[Path] = None


class Tracker:
    """Reference simplices through a run (MDAnalysis habit: prepare / per-frame / conclude).

    >>> tr = Tracker(TrackerConfig(edge_length=5e-3, count=3000, out="run/"))
    >>> for frame in frames: tr.step(frame, scalars={"H": ..., "D22_bc": ...})
    >>> tr.close()
    """

    def __init__(self, config: Optional[TrackerConfig] = None, **options: Any):
        if config is None:
            config = TrackerConfig(**options)
        elif options:
            config = replace(config, **options)  # (asdict would turn Box regions into dicts)
        self.config = config
        self.rng = np.random.default_rng(config.seed)
        self.previous: Optional[Frame] = None
        self.dim: Optional[int] = None
        self.edge_length: Optional[float] = config.edge_length
        # persistent state, all indexed like the simplices
        self.ids: Optional[np.ndarray] = None
        self.serial: Optional[np.ndarray] = None
        self.next_serial = 0
        self.integrals: Dict[str, np.ndarray] = {}
        self.previous_rates: Optional[Dict[str, np.ndarray]] = None
        self.previous_rate_time = 0.0
        self.n_steps = 0
        self._unwritten = None  # (result, frame, radii, velocities) of a step vtu_every skipped
        self._tiling = None  # (particle ids, tiling simplices, step computed) of the area means
        self.n_replaced_total = 0
        self.last: Optional[StepResult] = None
        self.writer = None
        self.table = None
        self.grid_writer = None
        if config.out is not None:
            from reftri.io.vtu import CsvTable, SeriesWriter

            self.out = Path(config.out)
            self.writer = SeriesWriter(self.out, config.name, compression=config.compression)
            self.table = CsvTable(self.out / "stats.csv")
            if config.field_grid is not None:
                from reftri.io.vti import ImageSeriesWriter

                self.grid_writer = ImageSeriesWriter(self.out, "field")
        else:
            self.out = None

    # ------------------------------------------------------------------ helpers
    def _exclude_mask(self, frame: Frame) -> np.ndarray:
        excl = np.zeros(frame.n, dtype=bool)
        if "exclude" in frame.extra:
            excl |= np.asarray(frame.extra["exclude"], dtype=bool)
        if self.config.exclude_rattlers and "coordination" in frame.extra:
            excl |= rattler_mask(frame.extra["coordination"], frame.dim, self.config.min_contacts)
        return excl

    def _sample(self, x: np.ndarray, frame: Frame, count: int, avoid_idx: Optional[np.ndarray]) -> np.ndarray:
        c = self.config
        region = resolve_region(c.sample_region, frame)
        return sample_simplices(
            x, frame.radii, self.edge_length, count, seed=self.rng, region=region,
            exclude=self._exclude_mask(frame), radius_quantile=c.radius_quantile,
            prefer_large=c.prefer_large, min_quality=c.min_quality, avoid=avoid_idx,
        )

    def _new_serials(self, k: int) -> np.ndarray:
        s = np.arange(self.next_serial, self.next_serial + k)
        self.next_serial += k
        return s

    def _zero_integrals(self, k: int, d: int, born: float) -> Dict[str, np.ndarray]:
        return {
            "int_tr_L": np.zeros(k),
            "int_D": np.zeros((k, d, d)),
            "gamma_max": np.zeros(k),
            "born": np.full(k, float(born)),
        }

    # ------------------------------------------------------------------ one step
    def step(self, frame: Frame, scalars: Optional[Mapping[str, Any]] = None) -> Optional[StepResult]:
        """Process one output step. Returns None for the priming frame of rate='increment'."""
        c = self.config
        if self.dim is None:
            self.dim = frame.dim
        elif frame.dim != self.dim:
            raise ValueError(f"frame{' ' + frame.source if frame.source else ''} has dimension {frame.dim}, "
                             f"earlier frames {self.dim}")
        if self.edge_length is None:
            self.edge_length = float(c.edge_diameters * 2.0 * frame.radii.mean())

        if c.rate == "velocity":
            if frame.v is None:
                raise ValueError(f"frame{' ' + frame.source if frame.source else ''} has no velocities; "
                                 "use rate='increment' (central difference of positions)")
            points, vel, ref, dt, t = frame.x, frame.v, frame, None, frame.time
            point_ids, radii = frame.ids, frame.radii
        else:
            prev = self.previous
            self.previous = frame
            if prev is None:
                return None
            inc = central_difference(prev, frame)  # particles present in both frames, in this frame's order
            ref, points, vel, dt, t = inc.ref, inc.points, inc.velocities, inc.dt, inc.time
            point_ids, radii = ref.ids, ref.radii

        d = self.dim
        n_replaced = 0
        if c.mode == "resample" or self.ids is None:
            idx = self._choose(points, ref, vel)
            self.ids = point_ids[idx]
            self.serial = self._new_serials(idx.shape[0])
            self.integrals = self._zero_integrals(idx.shape[0], d, t if c.rate == "velocity" else t - 0.5 * dt)
            self.previous_rates = None
        else:
            idx = ref.index_of(self.ids)
            missing = (idx < 0).any(axis=1)
            q = np.full(idx.shape[0], np.nan)
            if (~missing).any():
                q[~missing] = simplex_quality(points, idx[~missing])
            bad = missing | ~(np.abs(q) >= c.replace_quality)
            if bad.any():
                keep = ~bad
                n_replaced = int(bad.sum())
                new = self._sample(points, ref, n_replaced, idx[keep])
                born = t if c.rate == "velocity" else t - 0.5 * dt
                idx = np.concatenate([idx[keep], new])
                self.ids = point_ids[idx]
                self.serial = np.concatenate([self.serial[keep], self._new_serials(new.shape[0])])
                fresh = self._zero_integrals(new.shape[0], d, born)
                self.integrals = {k: np.concatenate([v[keep], fresh[k]]) for k, v in self.integrals.items()}
                if self.previous_rates is not None:
                    self.previous_rates = {
                        k: np.concatenate([v[keep], np.full((new.shape[0],) + v.shape[1:], np.nan)])
                        for k, v in self.previous_rates.items()
                    }
                self.n_replaced_total += n_replaced
        fields = simplex_fields(points, vel, idx, degenerate_quality=c.degenerate_quality)
        if c.mode == "persistent":
            self._integrate(fields, dt, t)
        centroids = points[idx].mean(axis=1)

        row = self._statistics(fields, centroids, points, ref, t, frame.step, dt, idx.shape[0], n_replaced)
        if scalars:
            for k, v in scalars.items():
                row.setdefault(k, v)
        result = StepResult(
            time=t, step=frame.step, dt=dt, simplex_ids=self.ids, simplex_index=self.serial, simplices=idx,
            points=points,
            point_ids=point_ids, fields=fields, centroids=centroids, row=row, integrals=dict(self.integrals),
        )
        if c.point_fields or c.field_grid is not None:
            self._particle_fields(result, ref, vel, dt)
        if self.writer is not None:
            if c.vtu_every and self.n_steps % c.vtu_every == 0:
                result.vtu = self._write_vtu(result, ref, radii, vel)
                self._unwritten = None
                if self.grid_writer is not None and result.grid is not None:
                    g = result.grid
                    result.vti = self.grid_writer.write(t, frame.step, g.shape, g.origin, g.spacing, g.point_data())
            elif c.vtu_every:
                self._unwritten = (result, ref, radii, vel)  # close() writes the last step if it was skipped
            self.table.append(row)
        self.n_steps += 1
        self.last = result
        return result

    def _particle_fields(self, r: StepResult, ref: Frame, vel: np.ndarray, dt: Optional[float]) -> None:
        """The per-particle field (and grid) of `core.particle_fields` into r.point_data / r.grid."""
        from reftri.core.particle_fields import grid_field, particle_field

        c = self.config
        edge = float(c.field_edge or self.edge_length)
        pf = particle_field(r.points, vel, edge, per_point=c.field_per_point, exclude=self._exclude_mask(ref),
                            combine=c.field_combine, dt=dt, seed=int(self.rng.integers(2 ** 31)))
        if c.point_fields:
            r.point_data = pf.point_data()
        if c.field_grid is not None:
            r.grid = grid_field(r.points, pf, c.field_grid * edge)

    def _choose(self, points: np.ndarray, ref: Frame, vel: np.ndarray) -> np.ndarray:
        c = self.config
        if c.adaptive_tolerance is None or c.mode == "persistent":
            return self._sample(points, ref, int(c.count), None)
        from reftri.core.stats import adaptive_sample

        def evaluate(s: np.ndarray) -> np.ndarray:
            return quantity(simplex_fields(points, vel, s, degenerate_quality=c.degenerate_quality),
                            c.adaptive_quantity)

        res = adaptive_sample(
            lambda k, taken: self._sample(points, ref, k, taken), evaluate,
            tolerance=c.adaptive_tolerance, batch=c.adaptive_batch, cap=int(c.count), ci=c.ci,
        )
        return res.simplices if res.simplices.size else np.empty((0, self.dim + 1), dtype=np.int64)

    def _integrate(self, fields: SimplexFields, dt: Optional[float], t: float) -> None:
        """Accumulate eqs. 14-16 per simplex.

        increment rate: L dt over the step is the exact increment dU X_mid^-1 (eq. 16);
        velocity rate: trapezoid between the previous and this output step, from the
        rates kept per simplex (a newly sampled simplex starts integrating at its first step).
        """
        I = self.integrals
        cur = {"int_tr_L": fields.tr_L, "int_D": fields.D, "gamma_max": fields.gdot_max}
        if self.config.rate == "increment":
            ok = fields.valid
            for k, v in cur.items():
                I[k][ok] += v[ok] * dt
        else:
            prev = self.previous_rates
            if prev is not None:
                h = t - self.previous_rate_time
                for k, v in cur.items():
                    both = np.isfinite(prev[k]) & np.isfinite(v)
                    if both.ndim > 1:
                        both = both.reshape(both.shape[0], -1).all(axis=1)
                    I[k][both] += 0.5 * (prev[k][both] + v[both]) * h
            self.previous_rates = {k: np.array(v, copy=True) for k, v in cur.items()}
            self.previous_rate_time = t

    def _statistics(self, fields, centroids, points, ref, t, step, dt, m, n_replaced) -> Dict[str, Any]:
        c = self.config
        row: Dict[str, Any] = {"step": int(step), "time": float(t)}
        if dt is not None:
            row["dt"] = float(dt)
        row["n_simplices"] = int(m)
        row["n_invalid"] = int((~fields.valid).sum())
        row["n_flipped"] = int(((fields.flags & 1) != 0).sum())
        row["n_replaced"] = int(n_replaced)
        row["edge_length"] = float(self.edge_length)
        regions = {"all": None}
        for name, reg in c.regions.items():
            regions[name] = resolve_region(reg, ref)
        values = {q: quantity(fields, q) for q in c.quantities}
        if c.mode == "persistent":
            for k in ("int_tr_L", "gamma_max"):
                v = self.integrals[k].copy()
                v[~fields.valid] = np.nan
                values[k] = v
        whole_tiling = None
        for rname, reg in regions.items():
            inside = np.ones(len(centroids), dtype=bool) if reg is None else reg.contains(centroids)
            row[f"{rname}_n"] = int(inside.sum())
            grid = cells = None
            if c.area_cell > 0:
                # cells weigh by their area of material: the tiling of all centres, the part inside the region
                if whole_tiling is None:
                    whole_tiling = self._material_tiling(points, ref)
                tc, ta = whole_tiling  # None: no tiling possible (flat point set), cells weigh by particle count
                if reg is not None and tc is not None:
                    keep = reg.contains(tc)
                    tc, ta = tc[keep], ta[keep]
                grid = CellGrid.over(points if reg is None else points[reg.contains(points)],
                                     c.area_cell * self.edge_length, tc, ta)
                cells = grid.index(centroids[inside])
            names = list(values)
            V = np.stack([values[q][inside] for q in names], axis=1)
            if c.ci_method == "t":  # all quantities at once
                plain, area = summarize_columns(V, ci=c.ci, cells=cells, cell_weight=None if grid is None else grid.weight)
            else:
                plain = [summarize(V[:, j], ci=c.ci, method=c.ci_method) for j in range(len(names))]
                area = None if cells is None else [area_summary(V[:, j], cells, grid.weight, ci=c.ci)
                                                   for j in range(len(names))]
            for j, q in enumerate(names):
                s = plain[j]
                for k, v in (("mean", s.mean), ("std", s.std), ("sem", s.sem), ("ci_lo", s.ci_low),
                             ("ci_hi", s.ci_high)):
                    row[f"{rname}_{q}_{k}"] = v
                if area is not None:
                    a = area[j]
                    for k, v in (("mean", a.mean), ("sem", a.sem), ("ci_lo", a.ci_low), ("ci_hi", a.ci_high)):
                        row[f"{rname}_{q}_area_{k}"] = v
            if fields.theta is not None:
                ok = inside & fields.valid
                dm = conjugate_direction_means(fields.theta[ok], fields.gdot_max[ok])
                for k in ("mean_lo", "sem_lo", "share_lo", "mean_hi", "sem_hi", "share_hi"):
                    row[f"{rname}_theta_w_{k}"] = dm[k]
        return row

    def _material_tiling(self, points: np.ndarray, ref: Frame):
        """(centroids, areas) of the tiling of all centres that weighs the area means' cells, or (None, None).

        Delaunay (`sampling.material_tiling_simplices`) every `tiling_every` steps; in between, the same
        triangles at the current positions: in a granular flow they stay a tiling of the same material
        (signed areas: the sum is the area of the moved outline) until they fold, and re-triangulating
        costs more than the rest of the statistics.
        """
        cached = self._tiling
        if (cached is not None and self.n_steps - cached[2] < self.config.tiling_every
                and cached[0].shape == ref.ids.shape and np.array_equal(cached[0], ref.ids)):
            centroids, size = tiling_measure(points, cached[1])
            # slivers at the edges invert within a step or two; their signed areas keep the sum exact
            # (the moved outline's area), so only a fold of more than 0.1 % of the area re-triangulates
            if -size[size < 0].sum() <= 1e-3 * size[size > 0].sum():
                return centroids, size
        s = material_tiling_simplices(points, ref.radii)
        if s is None:
            self._tiling = None
            return None, None
        self._tiling = (ref.ids.copy(), s, self.n_steps)
        return tiling_measure(points, s)

    def _write_vtu(self, r: StepResult, ref: Frame, radii: np.ndarray, vel: np.ndarray) -> Path:
        from reftri.io.vtu import pad3

        f = r.fields
        point_data = {"id": r.point_ids, "radius": radii, "velocity": vel}
        if "coordination" in ref.extra:
            point_data["coordination"] = np.asarray(ref.extra["coordination"])
        point_data["excluded"] = self._exclude_mask(ref).astype(np.int8)
        point_data.update(r.point_data)  # per-particle fields (config.point_fields)
        cell_data = {
            "L": f.L, "D": f.D, "W": f.W, "tr_L": f.tr_L, "gdot_max": f.gdot_max,
            "quality": f.quality, "flag": f.flags, "simplex_id": r.simplex_index,
        }
        if f.theta is not None:
            cell_data["theta"] = f.theta
            cell_data["theta_deg"] = np.degrees(f.theta)
            cell_data["plane_normal"] = pad3(np.stack([np.cos(f.theta), np.sin(f.theta)], axis=1))
            cell_data["shear_direction"] = pad3(np.stack([np.sin(f.theta), -np.cos(f.theta)], axis=1))
        else:
            cell_data["plane_normal"] = f.normal
            cell_data["shear_direction"] = f.tangent
        if self.config.mode == "persistent":
            for k, v in self.integrals.items():
                cell_data[k] = v
        cells = r.simplices
        k = self.config.vtu_count
        if k is not None and cells.shape[0] > k:  # the sample is in random order: the first k are a random subset
            cells = cells[:k]
            cell_data = {name: a[:k] for name, a in cell_data.items()}
        return self.writer.write(r.time, r.step, r.points, cells, point_data, cell_data)

    # ------------------------------------------------------------------ conclude
    def close(self, summary: Optional[Mapping[str, Any]] = None) -> Dict[str, Any]:
        """Write summary.json (config, counts, last statistics row plus `summary`) and return it."""
        from reftri.io.vtu import write_json

        if self._unwritten is not None:  # vtu_every skipped the last step: the series ends there
            r = self._unwritten[0]
            r.vtu = self._write_vtu(*self._unwritten)
            if self.grid_writer is not None and r.grid is not None:
                g = r.grid
                r.vti = self.grid_writer.write(r.time, r.step, g.shape, g.origin, g.spacing, g.point_data())
            self._unwritten = None
        c = asdict(self.config)
        c["regions"] = {k: repr(v) for k, v in self.config.regions.items()}
        c["sample_region"] = repr(self.config.sample_region)
        out = {
            "reftri_version": __version__,
            "config": c,
            "edge_length": self.edge_length,
            "n_steps": self.n_steps,
            "n_replaced_total": self.n_replaced_total,
            "last_row": self.last.row if self.last is not None else None,
        }
        if summary:
            out.update(summary)
        if self.out is not None:
            write_json(self.out / "summary.json", out)
        return out
