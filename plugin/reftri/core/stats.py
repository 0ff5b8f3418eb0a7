"""Statistics over independent simplex "queries" (method.md sec. 5).

Every statistic comes with its uncertainty: standard deviation, standard error
and a confidence interval (Student t, or a percentile bootstrap). Invalid values
(NaN: degenerate or missing simplices) are counted, never averaged in.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from functools import lru_cache
from typing import Callable, Dict, List, NamedTuple, Optional, Tuple, Union

import numpy as np

from reftri.core.neighbours import COMPILED_MIN_WORK, CellKeys, column_bounds, numba_kernels, typical_point

SeedLike = Union[None, int, np.random.Generator]  #: as reftri.core.sampling's


def _stdtrit():
    """scipy.special's stdtrit ufunc, imported at the first use: YADE's process imports reftri but computes no
    statistics (the worker does), and importing scipy.special loads about 150 modules (0.04-0.1 s of CPU)."""
    from scipy.special import stdtrit

    return stdtrit


@lru_cache(maxsize=4096)
def _t_quantile(p: float, dof: int) -> float:
    """Student t quantile, cached (the tracker asks it every step). scipy.special's stdtrit is the same
    function as scipy.stats.t.ppf without importing scipy.stats (0.15 s of a worker process's start)."""
    global _STDTRIT
    if _STDTRIT is None:
        _STDTRIT = _stdtrit()
    return float(_STDTRIT(dof, p))


_STDTRIT = None


@dataclass(frozen=True)
class Summary:
    """Mean of a per-simplex quantity with its uncertainty.

    n: values used (finite); n_invalid: NaN/inf values left out; ci_low/ci_high: the
    `ci` confidence interval of the mean by `method` ('t' or 'bootstrap').
    """

    n: int
    n_invalid: int
    mean: float
    std: float
    sem: float
    ci_low: float
    ci_high: float
    ci: float
    method: str

    def as_dict(self, prefix: str = "") -> Dict[str, float]:
        d = asdict(self)
        d.pop("method")
        d.pop("ci")
        return {f"{prefix}{k}": v for k, v in d.items()}

    @property
    def half_width(self) -> float:
        return 0.5 * (self.ci_high - self.ci_low)


_SUMMARY_FIELDS = ("n", "n_invalid", "mean", "std", "sem", "ci_low", "ci_high", "ci", "method")
_new_object = object.__new__


def _summary(values: tuple) -> Summary:
    """Summary(*values) without the frozen dataclass's __init__ (nine object.__setattr__ calls): the same object
    (its fields in its __dict__), made the ~50 times a step asks in a third of the time."""
    out = _new_object(Summary)
    out.__dict__.update(zip(_SUMMARY_FIELDS, values))
    return out


def bootstrap_ci(
    values: np.ndarray,
    statistic: Callable[[np.ndarray], np.ndarray] = None,
    *,
    ci: float = 0.95,
    n_boot: int = 2000,
    seed: SeedLike = None,
) -> Tuple[float, float]:
    """Percentile bootstrap confidence interval of `statistic` (default: the mean) of finite values."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size < 2:
        return (np.nan, np.nan)
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    if statistic is None:
        # the mean of a resample is counts . v / n; multinomial counts avoid an (n_boot, n) index array
        counts = rng.multinomial(v.size, np.full(v.size, 1.0 / v.size), size=n_boot)
        boots = counts @ v / v.size
    else:
        idx = rng.integers(0, v.size, size=(n_boot, v.size))
        boots = np.asarray(statistic(v[idx]))
    a = (1.0 - ci) / 2.0
    lo, hi = np.quantile(boots, [a, 1.0 - a])
    return float(lo), float(hi)


def summarize(
    values: np.ndarray,
    *,
    ci: float = 0.95,
    method: str = "t",
    n_boot: int = 2000,
    seed: SeedLike = None,
) -> Summary:
    """Mean, standard deviation, standard error and a confidence interval of the finite values.

    method 't': mean +- t_{(1+ci)/2, n-1} * sem; 'bootstrap': percentile bootstrap of the mean.
    """
    v = np.asarray(values, dtype=float).ravel()
    finite = np.isfinite(v)
    good = v[finite]
    n = int(good.size)
    n_bad = int(v.size - n)
    if n == 0:
        return Summary(0, n_bad, np.nan, np.nan, np.nan, np.nan, np.nan, ci, method)
    mean = float(good.mean())
    if n == 1:
        return Summary(1, n_bad, mean, np.nan, np.nan, np.nan, np.nan, ci, method)
    std = float(good.std(ddof=1))
    sem = std / np.sqrt(n)
    if method == "t":
        h = _t_quantile(0.5 + ci / 2.0, n - 1) * sem
        lo, hi = mean - h, mean + h
    elif method == "bootstrap":
        lo, hi = bootstrap_ci(good, ci=ci, n_boot=n_boot, seed=seed)
    else:
        raise ValueError(f"unknown confidence interval method {method!r} (use 't' or 'bootstrap')")
    return Summary(n, n_bad, mean, std, sem, lo, hi, ci, method)


@dataclass(frozen=True)
class CellGrid:
    """A grid of about `cell` side over the bounding box of a region's particle centres (the strata of `area_summary`).

    The box is divided into round(span / cell) cells per axis (at least one), so no cell is cut short by
    the grid itself. `weight` is how much of the region each cell holds: the sum of `weights` of the
    points in it (default one per point); `tiling.MaterialCells` gives each cell its area of material,
    voids included, so that cells cut by the specimen's edge weigh less and a dilated band weighs by its
    area, not by its particle count.

    When that grid would have far more cells than particles (a particle flung far from the rest), the grid is
    sparse: cells of side `cell` counted from a typical particle, only those holding particles listed
    (`keys`); `index` then gives every point outside them one extra cell of weight 0.
    """

    lo: np.ndarray  #: corner of cell 0 (sparse: the origin of the cell coordinates)
    size: np.ndarray  #: cell side per axis
    shape: Optional[Tuple[int, ...]]  #: cells per axis (None: sparse)
    weight: np.ndarray  #: (n_cells,) area (or point count) per cell
    keys: Optional[np.ndarray] = None  #: sparse: sorted packed coordinates of the listed cells

    @property
    def span(self) -> np.ndarray:
        """Extent of the dense grid (the particles' bounding box)."""
        return self.size * np.asarray(self.shape)

    @property
    def sparse(self) -> bool:
        return self.keys is not None

    @property
    def n_cells(self) -> int:
        return int(self.weight.size)

    @property
    def cell_volume(self) -> float:
        """Area (volume) of one cell; an axis of zero extent counts 1."""
        return float(np.prod(np.where(self.size > 1e-300, self.size, 1.0)))

    @classmethod
    def geometry(cls, particles: np.ndarray, cell: float) -> "CellGrid":
        """The grid over the particles (weights all zero): dense over their bounding box, or sparse."""
        p = np.asarray(particles, dtype=float)
        d = p.shape[1]
        if p.shape[0] == 0:
            return cls(np.zeros(d), np.ones(d), (1,) * d, np.zeros(1))
        lo, hi = column_bounds(p)
        with np.errstate(over="ignore", invalid="ignore"):
            n = np.maximum(1.0, np.round(np.maximum(hi - lo, 0.0) / cell))
            total = float(np.prod(n))
        if np.isfinite(total) and total <= max(4 * p.shape[0], 1 << 20):
            shape = tuple(int(k) for k in n)
            span = np.maximum(hi - lo, 1e-300)
            return cls(lo, span / n, shape, np.zeros(int(np.prod(n))))
        ck = CellKeys(typical_point(p), cell, d)
        keys = np.unique(ck.keys_of(p))
        return cls(ck.origin, ck.side, None, np.zeros(keys.size + 1), keys)

    @classmethod
    def over(cls, particles: np.ndarray, cell: float, points: Optional[np.ndarray] = None,
             weights: Optional[np.ndarray] = None) -> "CellGrid":
        """Grid over the particles' bounding box; weights summed from `points` (default: the particles)."""
        g = cls.geometry(particles, cell)
        q = np.asarray(particles, dtype=float) if points is None else np.asarray(points, dtype=float)
        w = np.bincount(g.index(q), weights=weights, minlength=g.n_cells).astype(float)
        if g.sparse:
            w[-1] = 0.0  # outside the listed cells
        return replace(g, weight=w)

    def coords_of_keys(self) -> np.ndarray:
        """Sparse grids: the integer coordinates (n_listed, d) of the listed cells."""
        return CellKeys(self.lo, self.size, self.lo.size).unpack(self.keys)

    def with_weight(self, weight: np.ndarray) -> "CellGrid":
        return replace(self, weight=np.asarray(weight, dtype=float))

    def coords(self, points: np.ndarray) -> np.ndarray:
        """Integer cell coordinates (n, d) of points (dense: clipped into the grid)."""
        p = np.asarray(points, dtype=float)
        if self.sparse:
            return CellKeys(self.lo, self.size, p.shape[1]).coords(p)
        return np.stack([self._axis(p[:, a], a) for a in range(p.shape[1])], axis=1) if p.shape[0] else \
            np.empty((0, p.shape[1]), dtype=np.int64)

    def _axis(self, c: np.ndarray, a: int) -> np.ndarray:
        """Dense grids: the clipped cell coordinates along axis a of the values c, column by column (an (n, d) array
        against a (d,) one loops over rows of d in numpy: several times slower); np.clip's values without its
        checks (maximum, then minimum; NaN stays NaN)."""
        with np.errstate(over="ignore", invalid="ignore"):
            k = self._floor(c, a)
        return self._clip(k, a)

    def _floor(self, c: np.ndarray, a: int) -> np.ndarray:
        """`_axis`'s cell coordinates before the clip, in floats (inside the caller's np.errstate)."""
        k = np.subtract(c, self.lo[a])
        k /= self.size[a]
        return np.floor(k, out=k)

    def _clip(self, k: np.ndarray, a: int) -> np.ndarray:
        """`_axis`'s clip into the grid and cast (outside np.errstate, as `_axis` does them)."""
        np.maximum(k, 0.0, out=k)
        np.minimum(k, float(self.shape[a] - 1), out=k)
        return k.astype(np.int64)

    def index(self, points: np.ndarray) -> np.ndarray:
        """Cell number of each point (dense: points outside the box go to the nearest cell; sparse: points
        outside the listed cells go to the last cell, of weight 0)."""
        p = np.asarray(points, dtype=float)
        if p.shape[0] == 0:
            return np.empty(0, dtype=np.int64)
        if self.sparse:
            key = CellKeys(self.lo, self.size, p.shape[1]).keys_of(p)
            pos = np.searchsorted(self.keys, key)
            hit = pos < self.keys.size
            hit[hit] = self.keys[pos[hit]] == key[hit]
            return np.where(hit, pos, self.keys.size).astype(np.int64)
        # inside the grid: np.ravel_multi_index's numbers, without its checks, axis by axis (`_axis`, with one
        # np.errstate for all axes)
        d = p.shape[1]
        with np.errstate(over="ignore", invalid="ignore"):
            ks = [self._floor(p[:, a], a) for a in range(d)]
        flat = self._clip(ks[0], 0)
        for a in range(1, d):
            flat *= self.shape[a]
            flat += self._clip(ks[a], a)
        return flat


def area_summary(values: np.ndarray, cells: np.ndarray, cell_weight: Optional[np.ndarray] = None, *,
                 ci: float = 0.95) -> Summary:
    """Post-stratified mean of simplex values: an estimate of the region's area average (method.md sec. 6).

    The plain mean weights every place by how many simplices cover it. Simplices cannot sit within
    about half an edge of the specimen's boundary (their vertices must be particles), so the plain mean
    under-weights the strips along platens and sides; when those strips deform less than the interior
    (dead zones under rough platens) it over-reads the region average by about strip width / height.
    Here the region is cut into cells (`CellGrid`, about one edge length, anchored on the particles,
    not on the simplices) and each cell counts by its material, `cell_weight[c]` (default: equally),
    whatever its number of simplices: simplex i in cell c weighs cell_weight[c] / n_c. A boundary
    estimate such as D22 = -2 v_bc / H is an area average, so this is the estimate to compare with it.
    Cells holding no simplex cannot be represented; with cells of one edge length every cell of the
    specimen but the outermost rows holds several.

    Uncertainty: the stratified standard error sem^2 = sum_c (W_c / sum W)^2 s_c^2 / n_c, with s_c^2 the
    variance of the values inside cell c (the pooled within-cell variance for cells holding one simplex),
    and mean +- t_{(1+ci)/2, n-1} sem. It leaves out what the cells explain (a band's large-scale
    pattern); the simplices' own scatter stays. `std` is the plain standard deviation of the values.
    NaN values are left out before the simplices are counted.
    """
    v = np.asarray(values, dtype=float).ravel()
    return summarize_columns(v[:, None], ci=ci, cells=cells, cell_weight=cell_weight)[1][0]


def _mean_std(G: np.ndarray, n: int) -> Tuple[np.ndarray, np.ndarray]:
    """G.mean(axis=1) and G.std(axis=1, ddof=1) (NaN for n = 1) of a (k, n) array, with the rows' sum taken once:
    numpy's own operations (numpy.core._methods' _mean and _var) in their order, so the same numbers."""
    s = np.add.reduce(G, axis=1, keepdims=True)
    np.true_divide(s, n, out=s)
    mean = s[:, 0]
    if n < 2:
        return mean, np.full(G.shape[0], np.nan)
    x = np.subtract(G, s)
    np.multiply(x, x, out=x)
    var = np.add.reduce(x, axis=1)
    np.true_divide(var, n - 1, out=var)
    return mean, np.sqrt(var, out=var)


def summarize_columns(values: np.ndarray, *, ci: float = 0.95, cells: Optional[np.ndarray] = None,
                      cell_weight: Optional[np.ndarray] = None) -> Tuple[list, Optional[list]]:
    """`summarize` (method 't') and, with `cells`, `area_summary` of every column of `values` (n, Q) at once.

    One pass of array operations over all columns (the tracker summarizes 6 quantities in each region at
    every step); `area_summary` is its one-column case. Columns whose NaNs are not in the same rows as the
    others' (rows of invalid simplices are NaN in every quantity) are summarized one by one. Returns
    (plain summaries, area summaries or None).
    """
    V = np.asarray(values, dtype=float)
    if V.ndim != 2:
        raise ValueError(f"values must be (n, Q), got shape {V.shape}")
    # (Q, n): reductions along contiguous rows (several times faster than axis 0)
    return _summarize_rows(np.ascontiguousarray(V.T), ci, cells, cell_weight)[:2]


class _Strata(NamedTuple):
    """The area mean's cells as `summarize_columns` numbered them, for the block errors of the same simplices."""

    rows: np.ndarray  #: (n_all,) bool: the simplices finite in every column (those the cells are of)
    cell: np.ndarray  #: cell of each of them among the occupied cells
    count: np.ndarray  #: simplices per occupied cell
    weight: np.ndarray  #: weight of each occupied cell
    total: float  #: weight.sum()


def _summarize_rows(VT: np.ndarray, ci: float, cells: Optional[np.ndarray], cell_weight: Optional[np.ndarray]
                    ) -> Tuple[list, Optional[list], bool, Optional[_Strata]]:
    """`summarize_columns` of the rows of a C-contiguous (Q, n) array: (plain, area, whether every column is finite
    on the same simplices, the area mean's strata or None)."""
    VT = np.ascontiguousarray(VT)  # (numpy's sums along a row depend on its layout: the same numbers need rows)
    Q, n_all = VT.shape
    fin = np.isfinite(VT)
    rows = fin.all(axis=0)
    n = int(np.count_nonzero(rows))
    plain: list = [None] * Q
    area: Optional[list] = None if cells is None else [None] * Q
    # every column finite exactly on `rows` (each is finite there at least, so: n Q finite values in all): the usual
    # case, then no copy of them all before the rows are taken
    every = int(np.count_nonzero(fin)) == n * Q
    if every:
        cols: List[int] = list(range(Q))
    else:
        same = np.count_nonzero(fin, axis=1) == n  # the columns finite exactly on `rows`
        for q in np.flatnonzero(~same).tolist():
            plain[q] = summarize(VT[q], ci=ci)
            if cells is not None:
                area[q] = area_summary(VT[q], cells, cell_weight, ci=ci)
        cols = np.flatnonzero(same).tolist()
        if not cols:
            return plain, area, every, None
    if n == n_all:
        G = VT if every else VT[cols]
    else:
        G = (VT if every else VT[cols]).compress(rows, axis=1)  # (k, n), rows contiguous (VT[:, rows]'s values)
    n_bad = n_all - n
    k = len(cols)
    if n == 0:
        mean = std = [np.nan] * k
        plain_rows = [(n, n_bad, np.nan, np.nan, np.nan, np.nan, np.nan, ci, "t")] * k
    else:
        mean_a, std_a = _mean_std(G, n)
        sem = std_a / np.sqrt(n)
        if n > 1:
            h = _t_quantile(0.5 + ci / 2.0, n - 1) * sem
            lo, hi = (mean_a - h).tolist(), (mean_a + h).tolist()
        else:
            lo = hi = [np.nan] * k
        mean, std = mean_a.tolist(), std_a.tolist()  # Python floats: float(mean[j]), without the numpy scalars
        plain_rows = [(n, n_bad, *v, ci, "t") for v in zip(mean, std, sem.tolist(), lo, hi)]
    for q, v in zip(cols, plain_rows):
        plain[q] = _summary(v)
    if cells is None:
        return plain, area, every, None
    cg = np.asarray(cells).ravel()
    if cg.shape[0] != n_all:
        raise ValueError(f"cells has {cg.size} entries for {n_all} values")
    cg = (cg if n == n_all else cg[rows]).astype(np.int64, copy=False)
    if n and cg.min() < 0:
        raise ValueError("cell numbers must be non-negative (CellGrid.index)")
    size = max(int(cg.max()) + 1 if n else 0, 0 if cell_weight is None else len(cell_weight))
    counts = np.bincount(cg, minlength=size)
    occ = np.flatnonzero(counts)
    W = np.ones(occ.size) if cell_weight is None else np.asarray(cell_weight, dtype=float)[occ]
    sw = float(W.sum()) if n else 0.0
    if n == 0 or not sw > 0:
        for q in cols:
            area[q] = Summary(n, n_bad, np.nan, np.nan, np.nan, np.nan, np.nan, ci, "area")
        return plain, area, every, None
    m = occ.size
    remap = np.zeros(size, dtype=np.int64)
    remap[occ] = np.arange(m)
    c = remap[cg]  # cell of each value among the occupied ones
    counts_o = counts[occ]
    strata = _Strata(rows, c, counts_o, W, sw)
    kern = _block_kernels(G.size)
    if kern is not None:  # the same sums in one compiled pass (no (k, n) temporaries)
        cell_mean, ss = kern.cell_moments(G, c, counts_o.astype(float))
    else:
        cell_mean = np.stack([np.bincount(c, weights=G[j], minlength=m) for j in range(k)]) / counts_o  # (k, m)
        ss = None
    # einsum, not @: a BLAS gemv of (k, cells) starts OpenBLAS's threads (at 10^6 particles ~12,000 cells),
    # which then spin ~0.1 s of the other core's CPU per step
    amean = np.einsum("km,m->k", cell_mean, W) / sw
    if n == 1:
        for q, am in zip(cols, amean.tolist()):
            area[q] = Summary(1, n_bad, am, np.nan, np.nan, np.nan, np.nan, ci, "area")
        return plain, area, every, strata
    if ss is None:
        dev = G - cell_mean[:, c]
        dev *= dev
        ss = np.stack([np.bincount(c, weights=dev[j], minlength=m) for j in range(k)])  # (k, m)
    several = counts_o > 1
    if several.any():
        pooled = ss[:, several].sum(axis=1) / (counts_o[several] - 1).sum()
    else:
        pooled = std_a * std_a
    var_c = np.where(several, ss / np.maximum(counts_o - 1, 1), pooled[:, None])
    asem = np.sqrt(np.einsum("km,m->k", var_c, (W / sw) ** 2 / counts_o))
    h = _t_quantile(0.5 + ci / 2.0, n - 1) * asem
    for q, v in zip(cols, zip(amean.tolist(), std, asem.tolist(), (amean - h).tolist(), (amean + h).tolist())):
        area[q] = _summary((n, n_bad, *v, ci, "area"))
    return plain, area, every, strata


def direction_histogram(
    theta: np.ndarray,
    weights: Optional[np.ndarray] = None,
    *,
    bins: int = 36,
    degrees: bool = True,
) -> Tuple[np.ndarray, np.ndarray]:
    """Histogram of shear plane directions on [0, 180) deg (paper fig. 10), normalized to sum 1.

    With `weights` = gdot_max, a sample of value A counts A/B times one of value B.
    Returns (fractions (bins,), edges (bins+1,)) in degrees (or radians).
    """
    th = np.asarray(theta, dtype=float)
    w = None if weights is None else np.asarray(weights, dtype=float)
    ok = np.isfinite(th) if w is None else np.isfinite(th) & np.isfinite(w)
    top = 180.0 if degrees else np.pi
    vals = np.degrees(th[ok]) if degrees else th[ok]
    h, edges = np.histogram(vals, bins=bins, range=(0.0, top), weights=None if w is None else w[ok])
    total = h.sum()
    return (h / total if total > 0 else h.astype(float)), edges


def conjugate_direction_means(theta: np.ndarray, weights: Optional[np.ndarray] = None) -> Dict[str, float]:
    """Weighted mean shear plane directions on [0, 90) and [90, 180) deg, with standard errors (paper fig. 10).

    The two means identify the two conjugate band directions; `share_*` is each
    half's fraction of the total weight. The standard error uses the Kish effective
    sample size n_eff = (sum w)^2 / sum w^2.
    """
    th = np.degrees(np.asarray(theta, dtype=float))
    w = np.ones_like(th) if weights is None else np.asarray(weights, dtype=float)
    ok = np.isfinite(th) & np.isfinite(w) & (w >= 0)
    th, w = th[ok], w[ok]
    out: Dict[str, float] = {}
    total = w.sum()
    for name, sel in (("lo", th < 90.0), ("hi", th >= 90.0)):
        ws, ts = w[sel], th[sel]
        sw = ws.sum()
        if sw > 0:
            m = float(np.sum(ws * ts) / sw)
            var = float(np.sum(ws * (ts - m) ** 2) / sw)
            n_eff = sw * sw / float(np.sum(ws * ws))
            sem = np.sqrt(var / n_eff) if n_eff > 1 else np.nan
        else:
            m, sem, n_eff = np.nan, np.nan, 0.0
        out[f"mean_{name}"] = m
        out[f"sem_{name}"] = float(sem)
        out[f"n_eff_{name}"] = float(n_eff)
        out[f"share_{name}"] = float(sw / total) if total > 0 else np.nan
    return out


@dataclass
class AdaptiveResult:
    simplices: np.ndarray
    values: np.ndarray
    summary: Summary
    converged: bool
    history: list


def adaptive_sample(
    sample: Callable[[int, np.ndarray], np.ndarray],
    evaluate: Callable[[np.ndarray], np.ndarray],
    *,
    tolerance: float,
    batch: int = 500,
    cap: int = 20000,
    ci: float = 0.95,
    relative: bool = False,
) -> AdaptiveResult:
    """Add simplices until the CI half-width of the mean is below `tolerance`, or `cap` is reached.

    "Sample no more than the scene needs." `sample(k, taken)` returns up to k new
    simplices not in `taken`; `evaluate(simplices)` returns one value per simplex
    (NaN for invalid ones). With `relative`, the tolerance is a fraction of |mean|.
    `history` lists (count, mean, half_width) after each batch.
    """
    if tolerance <= 0:
        raise ValueError("tolerance must be positive")
    simplices = None
    values = np.empty(0)
    history = []
    converged = False
    summ = summarize(values, ci=ci)
    while True:
        taken = simplices if simplices is not None else None
        k = min(batch, cap - (0 if simplices is None else simplices.shape[0]))
        if k <= 0:
            break
        new = sample(k, taken)
        if new.shape[0] == 0:
            break
        simplices = new if simplices is None else np.concatenate([simplices, new])
        values = np.concatenate([values, np.asarray(evaluate(new), dtype=float)])
        summ = summarize(values, ci=ci)
        hw = summ.half_width
        history.append((simplices.shape[0], summ.mean, hw))
        limit = tolerance * abs(summ.mean) if relative else tolerance
        if np.isfinite(hw) and hw <= limit:
            converged = True
            break
    if simplices is None:
        simplices = np.empty((0, 0), dtype=np.int64)
    return AdaptiveResult(simplices, values, summ, converged, history)


# ------------------------------------------------------------------------ particle-block standard error
def _block_kernels(work: Optional[float], use_numba: Optional[bool] = None):
    """The compiled kernels of `ParticleBlocks` (`_blocks_numba`), or None: without numba, with use_numba=False,
    or for little work (below `neighbours.COMPILED_MIN_WORK`)."""
    if use_numba is False or (use_numba is None and work is not None and work < COMPILED_MIN_WORK):
        # by the size alone, not by whether numba is loaded already: the same frame then gives the same digits in
        # the worker process and inline (the compiled sums differ from the array code's in the last bits)
        return None
    if numba_kernels(None if use_numba else work) is None:
        if use_numba:
            raise RuntimeError("use_numba=True but numba is not importable (Debian: apt-get install python3-numba)")
        return None
    global _BLOCKS_NUMBA
    if _BLOCKS_NUMBA is None:
        from reftri.core import _blocks_numba

        _BLOCKS_NUMBA = _blocks_numba
    return _BLOCKS_NUMBA


_BLOCKS_NUMBA = None


def shape_gradients(x: np.ndarray, simplices: np.ndarray) -> np.ndarray:
    """Gradients of the barycentric coordinates of each simplex: (M, d+1, d), NaN for a degenerate one.

    With them L = sum_k v^k (outer) b_k (method.md eq. 1: the rows of X^-1 are b_1..b_d, b_0 = -sum of them),
    so every linear quantity of L is a linear combination of the vertices' velocities. Closed form (the
    adjugate over the determinant), not a batched inverse (5x faster for thousands of 3 x 3 matrices).
    """
    x = np.asarray(x, dtype=float)
    s = np.asarray(simplices, dtype=np.int64)
    d = x.shape[1]
    e = [x[s[:, k]] - x[s[:, 0]] for k in range(1, d + 1)]
    if d == 3:
        rows = [np.cross(e[1], e[2]), np.cross(e[2], e[0]), np.cross(e[0], e[1])]
        det = np.einsum("ij,ij->i", e[0], rows[0])
    else:
        rows = [np.stack([e[1][:, 1], -e[1][:, 0]], 1), np.stack([-e[0][:, 1], e[0][:, 0]], 1)]
        det = e[0][:, 0] * e[1][:, 1] - e[0][:, 1] * e[1][:, 0]
    out = np.empty((s.shape[0], d + 1, d))
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_det = np.where(det != 0, 1.0 / det, np.nan)
    for k in range(d):
        out[:, k + 1] = rows[k] * inv_det[:, None]
    out[:, 0] = -out[:, 1:].sum(axis=1)
    return out


def _solve_spd(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Solve the symmetric positive definite systems A X = B, (K, p, p) and (K, p, q), by Gaussian elimination
    without pivoting (stable for SPD), in array operations: np.linalg.solve on small stacked systems goes
    through LAPACK, whose BLAS threads spin on a busy machine (measured: 0.2 to 30 ms of CPU for 16 systems of
    4 x 4, against 0.1 ms here)."""
    M = np.concatenate([A, B], axis=2).astype(float, copy=True)
    p = A.shape[1]
    for k in range(p):
        M[:, k] /= M[:, k, k][:, None]
        for i in range(k + 1, p):
            M[:, i] -= M[:, i, k][:, None] * M[:, k]
    for k in range(p - 1, -1, -1):
        for i in range(k):
            M[:, i] -= M[:, i, k][:, None] * M[:, k]
    return M[:, :, p:]


#: the fits of `local_affine_field` take the (2 r + 1)^d block of cells around each cell. 1, measured by
#: benchmarks/ci_coverage.py: with 0 (a cell's own particles) the fits follow non-affine swirls correlated over
#: less than a cell and the CI misses them (3D swirls: 87 % coverage instead of 98 %), though it halves the
#: over-wide CI of a band thinner than a cell (3D: 6.7 % half-width instead of 12 %, the stratified 3.6 %)
_FIT_REACH = 1


def local_affine_field(x: np.ndarray, v: np.ndarray, cell: float, at: Optional[np.ndarray] = None, *,
                       use_numba: Optional[bool] = None,
                       bounds: Optional[Tuple[np.ndarray, np.ndarray]] = None,
                       at_x: Optional[np.ndarray] = None) -> np.ndarray:
    """A smooth velocity field at the particles: affine least-squares fits, blended between cells.

    The particles' bounding box is cut into cells of about `cell` (round(span / cell) per axis); each cell gets
    the affine fit v = b + G x of the particles in the 3^d block of cells around it (regularized towards the
    fit of all particles by the weight of d + 1 of them, so that sparse blocks stay defined), and a particle's
    value is the multilinear blend of the fits of the 2^d cell centres around it: continuous, and exact for an
    affine field. What the fits leave, v - field, is the non-affine motion below the scale `cell`.

    `at`: indices of the particles where the field is wanted (default: all); the values there are the same to
    the last bit. The compiled kernel then fits only the cells the blend at those particles reads, from the
    particles of the cells around them (with every particle in the regularization): one read of the particles
    plus work that grows with `at` (the Tracker needs the field at the simplices' vertices only: 10^6
    particles, 12,000 triangles); the array code fits every cell. use_numba: None (compiled when numba is there
    and the work is worth it), True, False; the same numbers to rounding. `bounds`: (lo, hi) of x per axis, and
    `at_x`: x[at], if known (`neighbours.column_bounds`, `ParticleBlocks`).
    """
    x = np.asarray(x, dtype=float)
    v = np.asarray(v, dtype=float)
    n, d = x.shape
    lo, hi = column_bounds(x) if bounds is None else (np.asarray(bounds[0], float), np.asarray(bounds[1], float))
    # a particle far from the rest must not size the grid (issue #13: one at 1e9 asked for 1e16 cells): the grid
    # spans where the particles are, and the few outside it join its edge cells
    outside = bool(np.sum(np.log(np.maximum(1.0, (hi - lo) / cell))) > np.log(1000.0 * n + 1e6))
    if outside:
        # the grid spans the particles within 10 interquartile ranges of the middle half (any number of strays
        # up to a quarter of them; an interpolated 0.999 quantile of 288 particles, one at 1e10, still lay most
        # of the way to it: a 43 TiB grid)
        q1, q3 = np.quantile(x, 0.25, axis=0), np.quantile(x, 0.75, axis=0)
        reach = 10.0 * np.maximum(q3 - q1, cell)
        inside = np.all((x >= q1 - reach) & (x <= q3 + reach), axis=1)
        core = x[inside] if inside.any() else x
        lo, hi = core.min(axis=0), core.max(axis=0)
        pad = 0.01 * (hi - lo) + cell
        lo, hi = lo - pad, hi + pad
    span = np.maximum(hi - lo, 1e-300)
    shape = np.maximum(1, np.round(span / cell)).astype(np.int64)
    max_cells = 64.0 * n + 4096.0
    if outside and np.sum(np.log(shape.astype(float))) > np.log(max_cells):
        # still too many (clusters far apart): coarser cells, never a huge grid
        shrink = (max_cells / np.prod(shape.astype(float))) ** (1.0 / d)
        shape = np.maximum(1, np.floor(shape * shrink)).astype(np.int64)
    h = span / shape
    centre = lo + 0.5 * span
    kern = _block_kernels(4 * n if use_numba is None else None, use_numba) if n else None
    if kern is not None:  # (the clips below change nothing for particles inside the grid)
        x = np.ascontiguousarray(x)
        xw = x if at is None else np.ascontiguousarray(x[np.asarray(at, dtype=np.int64)] if at_x is None else at_x,
                                                      dtype=float)
        return kern.affine_field(x, np.ascontiguousarray(v), lo, span, shape, h, centre, float(cell), _FIT_REACH, xw)
    # scaled: well-conditioned equations; the clips only matter for particles outside the grid (issue #13)
    z1 = np.c_[np.ones(n), (np.clip(x - centre, -span, span) if outside else x - centre) / float(cell)]
    u = (x - lo) / h
    if outside:
        u = np.clip(u, -1.0, shape + 1.0)  # the few particles outside the grid stay near its edge
    k = np.clip(np.floor(u).astype(np.int64), 0, shape - 1)
    flat = np.ravel_multi_index(tuple(k.T), tuple(shape))
    C = int(np.prod(shape))
    p = d + 1
    # z1 z1^T is symmetric (a product of two doubles does not depend on their order): the upper triangle's sums
    # serve the lower; the first column of z1 is 1, so its products are the other columns themselves
    sums = {}
    for a in range(p):
        for b in range(a, p):
            w = z1[:, b] if a == 0 else z1[:, a] * z1[:, b]
            sums[a, b] = sums[b, a] = np.bincount(flat, weights=w, minlength=C)
    XX = np.stack([sums[a, b] for a in range(p) for b in range(p)], axis=1).reshape((*shape, p, p))
    del sums
    XV = np.stack([np.bincount(flat, weights=v[:, b] if a == 0 else z1[:, a] * v[:, b], minlength=C)
                   for a in range(p) for b in range(d)],
                  axis=1).reshape((*shape, p, d))

    def block_sum(a: np.ndarray) -> np.ndarray:
        r = _FIT_REACH
        pad = np.pad(a, [(r, r)] * d + [(0, 0), (0, 0)])
        out = np.zeros_like(a)
        for off in np.ndindex(*([2 * r + 1] * d)):
            out += pad[tuple(slice(o, o + m) for o, m in zip(off, shape))]
        return out

    XXb, XVb = block_sum(XX), block_sum(XV)
    prior = (d + 1) / float(n)
    # einsum, not @: a BLAS product starts its threads, which on a busy machine costs more than the product
    XXg, XVg = np.einsum("na,nb->ab", z1, z1), np.einsum("na,nd->ad", z1, v)
    coef = _solve_spd((XXb + prior * XXg).reshape(C, p, p), (XVb + prior * XVg).reshape(C, p, d))
    # multilinear blend between the cell centres (k + 1/2) h
    if at is not None:
        at = np.asarray(at, dtype=np.int64)
        u, z1, n = u[at], z1[at], at.size
    base = np.clip(np.floor(u - 0.5).astype(np.int64), 0, shape - 1)
    frac = np.clip(u - 0.5 - base, 0.0, 1.0)
    corners = np.array(list(np.ndindex(*([2] * d))))  # (2^d, d)
    node = np.minimum(base[:, None, :] + corners[None], shape - 1)  # (n, 2^d, d)
    w = np.prod(np.where(corners[None] == 1, frac[:, None, :], 1.0 - frac[:, None, :]), axis=2)  # (n, 2^d)
    idx = np.ravel_multi_index(tuple(np.moveaxis(node, 2, 0)), tuple(shape))  # (n, 2^d)
    values = coef.reshape(C, p * d)  # each cell's fit evaluated at every particle, then blended
    blended = np.einsum("nc,ncj->nj", w, values[idx]).reshape(n, p, d)
    return np.einsum("na,nad->nd", z1, blended)


def _sqrt(x: float) -> float:
    """float(np.sqrt(x)) of a Python float without the numpy scalar: the same correctly rounded root (NaN below
    zero, as numpy's)."""
    return math.sqrt(x) if x >= 0.0 else math.nan


@dataclass(frozen=True)
class BlockError:
    """The particle-block standard error of a linear estimate (`particle_block_sem`)."""

    sem: float
    n_blocks: int  #: particle blocks that carry weight (the t quantile takes n_blocks - 1 degrees of freedom)
    noise_sem: float  #: the part from the particles' non-affine motion
    trend_sem: float  #: the part from where the simplices sit in the smooth field (stratified)

    def interval(self, mean: float, ci: float = 0.95) -> Tuple[float, float]:
        if not (self.n_blocks > 1 and np.isfinite(self.sem)):
            return (np.nan, np.nan)
        h = _t_quantile(0.5 + ci / 2.0, self.n_blocks - 1) * self.sem
        return (mean - h, mean + h)


class ParticleBlocks:
    """One step's particles and simplices, prepared once for `particle_block_sem` of many regions and quantities.

    A linear quantity's mean is sum_p w_p . v_p with w_p nonzero only at the simplices' vertices, so everything
    is kept at the vertices only (`vertices`, sorted, and `simplices` numbered among them): `field` the smooth
    velocity field there (`local_affine_field` at the scale `cell`, whose fits still read every particle of the
    cells the vertices' blend reaches), `noise` = v - field the non-affine rest, `label` each vertex's block
    (cubes of side `block`, default `cell`, over all particles' bounding box; numbered among the blocks holding
    a vertex, in the blocks' order), and per simplex the gradient of the smooth field, sum_k field_k (outer) b_k.
    Beyond one read of the particles (their bounds and the fits' moments) the cost grows with the simplices.
    """

    def __init__(self, x: np.ndarray, v: np.ndarray, simplices: np.ndarray, *, cell: float,
                 block: Optional[float] = None, field: Optional[np.ndarray] = None,
                 gradients: Optional[np.ndarray] = None, same_block: Optional[np.ndarray] = None,
                 use_numba: Optional[bool] = None):
        """field: the smooth field at every particle, if already computed (else `local_affine_field` at the
        vertices); same_block: each point's particle, whose block it shares (periodic images); use_numba: None
        (the compiled kernels when numba is there and the step is worth it), True, False; the same numbers either
        way (to rounding)."""
        x = np.asarray(x, dtype=float)
        v = np.asarray(v, dtype=float)
        s = np.asarray(simplices, dtype=np.int64)
        n, d = x.shape
        if v.shape != x.shape:
            raise ValueError(f"velocities have shape {v.shape}, positions {x.shape}")
        self.d = d
        self._k = _block_kernels(s.size if use_numba is None else None, use_numba)
        # the vertices (sorted), the simplices numbered among them, and the vertices' positions and velocities
        if self._k is not None and s.size:
            x, v = np.ascontiguousarray(x), np.ascontiguousarray(v)
            at, local, xa, va, *bounds = self._k.vertex_rows(np.ascontiguousarray(s), x, v)
        else:
            if s.size:
                at, local = np.unique(s, return_inverse=True)
                local = local.reshape(s.shape).astype(np.int64)
            else:
                at, local = np.empty(0, dtype=np.int64), s.reshape(-1, d + 1)
            xa, va = x[at], v[at]
            bounds = column_bounds(x) if n else (np.zeros(d), np.zeros(d))
        self.vertices = at
        if field is not None:
            f = np.asarray(field, dtype=float)[at]
        elif at.size:
            f = local_affine_field(x, v, cell, at=at, use_numba=self._k is not None, bounds=bounds, at_x=xa)
        else:
            f = np.zeros((0, d))
        self.field = np.ascontiguousarray(f)  # (m, d) at the vertices
        self.noise = np.ascontiguousarray(va - f)
        if gradients is None and self._k is not None and s.shape[0]:
            G, self.valid = self._k.shape_gradients(xa, local)  # the same coordinates: the same numbers
        else:
            G = np.asarray(gradients, dtype=float) if gradients is not None else shape_gradients(x, s)
            self.valid = np.isfinite(G).all(axis=(1, 2))
        if not self.valid.all():
            G = np.where(self.valid[:, None, None], G, 0.0)
        own = xa if same_block is None else x[np.asarray(same_block, dtype=np.int64)[at]]
        self.label, self.n_labels = self._labels(own, x.shape[0], float(cell if block is None else block), bounds)
        self.simplices = np.ascontiguousarray(local, dtype=np.int64)  # (M, d+1) numbered among the vertices
        self.gradients = np.ascontiguousarray(G)  # (M, d+1, d), zero for invalid simplices
        # the smooth field's gradient per simplex, sum_k field_k (outer) b_k
        if self._k is not None and s.shape[0]:
            self.field_gradient = self._k.field_gradient(self.field, self.simplices, self.gradients)
        else:
            self.field_gradient = np.einsum("mki,mkj->mij", self.field[self.simplices], G).reshape(s.shape[0], d * d)

    @staticmethod
    def _labels(points: np.ndarray, n: int, side: float, bounds) -> Tuple[np.ndarray, int]:
        """The blocks (cubes of `side` from the corner of the bounding box `bounds` of all n particles) of
        `points`, numbered among those holding one of them in the order of the blocks' coordinates
        (lexicographic, the last axis fastest, as np.ravel_multi_index): (labels, number of blocks)."""
        if points.shape[0] == 0:
            return np.empty(0, dtype=np.int64), 1
        lo, hi = bounds
        with np.errstate(over="ignore", invalid="ignore"):  # coordinates far apart: blocks counted in floats
            cols = []
            for a in range(points.shape[1]):  # column by column (an (n, d) - (d,) loops over rows of d in numpy)
                c = np.subtract(points[:, a], lo[a])
                c /= side
                np.maximum(c, 0.0, out=c)  # np.clip(., 0, 2^52)'s values
                np.minimum(c, 2.0 ** 52, out=c)
                cols.append(np.floor(c, out=c).astype(np.int64))
            top = np.floor(np.clip((hi - lo) / side, 0.0, 2.0 ** 52))  # the largest block coordinate of all
        shape = top.astype(np.int64) + 1
        if np.sum(np.log(shape.astype(float))) <= np.log(8.0 * n + 64):
            flat = np.ravel_multi_index(tuple(cols), tuple(shape))
            used = np.zeros(int(np.prod(shape)), dtype=bool)
            used[flat] = True
            number = np.cumsum(used) - 1
            return np.ascontiguousarray(number[flat], dtype=np.int64), int(number[-1]) + 1
        # a particle far from the rest (issue #13): the occupied blocks only, not the empty space
        _, label = np.unique(np.stack(cols, axis=1), axis=0, return_inverse=True)
        label = label.reshape(-1).astype(np.int64)
        return np.ascontiguousarray(label), int(label.max()) + 1

    def sem(self, rows: np.ndarray, weights: np.ndarray, component: np.ndarray,
            strata: Optional[np.ndarray] = None) -> "BlockError":
        """The particle-block standard error of sum_i weights_i Q(simplex rows_i) (see `particle_block_sem`).

        `strata`: non-negative integer labels of the simplices' cells (None: one stratum).
        """
        return self.sem_columns(rows, weights, np.asarray(component, dtype=float)[None], strata)[0]

    def sem_columns(self, rows: np.ndarray, weights: np.ndarray, components: np.ndarray,
                    strata: Optional[np.ndarray] = None) -> List["BlockError"]:
        """`sem` of several quantities at once: components (Q, d, d), one BlockError per quantity."""
        rows = np.asarray(rows, dtype=np.int64).ravel()
        a = np.asarray(weights, dtype=float).ravel()
        A = np.asarray(components, dtype=float)
        d = self.d
        if rows.size != a.size:
            raise ValueError(f"{a.size} weights for {rows.size} simplices")
        if A.ndim != 3 or A.shape[1:] != (d, d):
            raise ValueError(f"components must be (Q, {d}, {d}), got {A.shape}")
        Q = A.shape[0]
        use = (a != 0) & np.isfinite(a) & self.valid[rows]
        n_use = int(np.count_nonzero(use))
        if n_use < 2:
            return [BlockError(np.nan, 0, np.nan, np.nan)] * Q
        every = n_use == rows.size  # (the usual case: no row to leave out, no copies)
        if not every:
            rows, a = rows[use], a[use]
        r = rows
        vec = self._vec(A)
        if self._k is not None:
            sums, B = self._k.noise_block_sums(r, a, self.simplices, self.gradients, self.noise, self.label,
                                               self.n_labels, vec)
            if strata is None:
                st, K = np.zeros(r.size, dtype=np.int64), 1
            else:
                st = np.asarray(strata, dtype=np.int64).ravel()
                st = np.ascontiguousarray(st if every else st[use])
                K = int(st.max()) + 1
            var_trend = self._k.trend_variance(r, a, st, K, self._field_values(vec))
        else:
            sums, B, t = self._noise_sums_and_trend(r, a, vec)
            var_trend = self._trend_variance(a, t, strata, use, Q)
        var_noise = B / (B - 1) * np.sum(sums ** 2, axis=0) if B > 1 else np.full(Q, np.nan)
        out = []
        sqrt = _sqrt
        for vn, vt in zip(var_noise.tolist(), var_trend.tolist()):
            if not math.isfinite(vn):
                out.append(BlockError(np.nan, B, np.nan, sqrt(vt)))
            else:
                out.append(BlockError(sqrt(vn + vt), B, sqrt(vn), sqrt(vt)))
        return out

    def _vec(self, A: np.ndarray) -> np.ndarray:
        """(d*d, Q) the components as the kernels take them, kept for the last components asked (the regions and
        estimators of a step ask with the same ones)."""
        last = getattr(self, "_vec_of", None)
        if last is not None and last[0] is A:
            return last[1]
        vec = np.ascontiguousarray(A.reshape(A.shape[0], self.d * self.d).T)  # (d*d, Q)
        if not A.flags.writeable:  # (read only: the same numbers next time)
            self._vec_of = (A, vec)
        return vec

    def _field_values(self, vec: np.ndarray) -> np.ndarray:
        """(M, Q) every simplex's value on the smooth field for the quantities `vec` (`_blocks_numba.field_values`),
        computed at the first call and kept: the regions and estimators of a step ask with the same quantities."""
        key = (vec.shape, vec.tobytes())
        if getattr(self, "_values_key", None) != key:
            self._values = self._k.field_values(self.field_gradient, vec)
            self._values_key = key
        return self._values

    def _noise_sums_and_trend(self, r: np.ndarray, a: np.ndarray, vec: np.ndarray):
        """The array code of `_blocks_numba.noise_block_sums` and the simplices' values on the smooth field
        (without numba)."""
        d, Q = self.d, vec.shape[1]
        # per block, sum_p w_p . dv_p with w_p = sum over the simplices having p as vertex k of a_s b_k (the
        # vector each particle's velocity is weighted by, before the component): d sums over the (simplex,
        # vertex) pairs into the particles, then d*d products per particle and Q sums into the blocks
        n_pts = self.noise.shape[0]
        verts = self.simplices[r].ravel()  # (m (d+1),)
        aG = self.gradients[r] * a[:, None, None]  # (m, d+1, d)
        w = np.bincount((verts[:, None] * d + np.arange(d)).ravel(), weights=aG.ravel(),
                        minlength=n_pts * d).reshape(n_pts, d)
        touched = np.zeros(n_pts, dtype=bool)
        touched[verts] = True
        p = np.flatnonzero(touched)
        lab = self.label[p]
        used = np.zeros(self.n_labels, dtype=bool)
        used[lab] = True
        B = int(np.count_nonzero(used))
        outer = (self.noise[p][:, :, None] * w[p][:, None, :]).reshape(p.size, d * d)
        y = np.einsum("pj,jq->pq", outer, vec)  # (particles, Q): w_p . dv_p per quantity
        sums = np.bincount((lab[:, None] * Q + np.arange(Q)).ravel(), weights=y.ravel(),
                           minlength=self.n_labels * Q).reshape(self.n_labels, Q)
        t = np.einsum("mj,jq->mq", self.field_gradient[r], vec)  # (m, Q): the smooth field's value of each simplex
        return sums, B, t

    @staticmethod
    def _trend_variance(a, t, strata, use, Q) -> np.ndarray:
        """The stratified variance of the simplices' values on the smooth field (`_blocks_numba.trend_variance`)."""
        st = np.zeros(a.size, dtype=np.int64) if strata is None else np.asarray(strata, dtype=np.int64).ravel()[use]
        cnt = np.bincount(st)
        occ = cnt > 0
        c = cnt[occ]
        W = np.bincount(st, weights=a, minlength=cnt.size)[occ]
        K = cnt.size
        sflat = (st[:, None] * Q + np.arange(Q)).ravel()
        mean_c = np.bincount(sflat, weights=t.ravel(), minlength=K * Q).reshape(K, Q) / np.maximum(cnt, 1)[:, None]
        ss = np.bincount(sflat, weights=((t - mean_c[st]) ** 2).ravel(), minlength=K * Q).reshape(K, Q)[occ]
        several = c > 1
        pooled = ss[several].sum(axis=0) / (c[several] - 1).sum() if several.any() else np.zeros(Q)
        var_c = np.where(several[:, None], ss / np.maximum(c - 1, 1)[:, None], pooled[None, :])
        return np.einsum("m,mq->q", W * W / c, var_c)  # not @: see summarize_columns


def particle_block_sem(x: np.ndarray, v: np.ndarray, simplices: np.ndarray, weights: np.ndarray,
                       component: np.ndarray, *, cell: float, block: Optional[float] = None,
                       strata: Optional[np.ndarray] = None, field: Optional[np.ndarray] = None,
                       gradients: Optional[np.ndarray] = None) -> BlockError:
    """Standard error of a weighted mean of a linear quantity of L over simplices, the particles as the units.

    The estimate is E = sum_s weights_s Q_s with Q_s = sum_ij component_ij L_ij of simplex s (weights 1/n: the
    plain mean; W_c / (n_c sum W) in cell c: the area mean, `area_summary`). Since L_s = sum_k v^k (outer) b_k
    (`shape_gradients`), E = sum_p w_p . v_p with w_p = sum over the simplices having p as vertex k of
    weights_s component b_k: a linear combination of the particles' velocities. Overlapping simplices share
    particles, and a particle's non-affine motion (rattling, the swirls of a granular flow, correlated over
    a few diameters) enters every simplex it is a vertex of; the plain and stratified standard errors treat the
    simplices as independent and leave that out. Here the particles' velocities are split into a smooth field
    (`local_affine_field` at the scale `cell`, the simplices' resolution) and the rest dv_p; the rest is taken
    as independent between blocks of particles (cubes of side `block`, default `cell`) and arbitrarily
    correlated inside one:

        var_noise = B/(B-1) sum_blocks (sum_{p in block} w_p . dv_p)^2          (cluster-robust, B blocks)

    plus where the simplices sit in the smooth field, the stratified variance of their values on that field
    (`strata`: the area mean's cell of each simplex; None: one stratum)

        var_trend = sum_c (sum_{s in c} weights_s)^2 s_c^2 / n_c.

    sem = sqrt(var_noise + var_trend); it estimates the error against the region's mean of the smooth field
    (for a region spanning two walls, the boundary estimate). On independent simplices (no shared particle)
    with independent noise it is the plain standard error; with overlap and correlated motion it is larger.
    Simplices whose weight or value is not finite must carry weight 0. `field` and `gradients` may be passed
    when already computed; `ParticleBlocks` prepares a step once for many regions and quantities.
    """
    s = np.asarray(simplices, dtype=np.int64)
    if s.shape[0] != np.asarray(weights).size:
        raise ValueError(f"{np.asarray(weights).size} weights for {s.shape[0]} simplices")
    pb = ParticleBlocks(x, v, s, cell=cell, block=block, field=field, gradients=gradients)
    return pb.sem(np.arange(s.shape[0]), weights, component, strata)
