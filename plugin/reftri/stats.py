"""Statistics over independent simplex "queries" (method.md sec. 5).

Every statistic comes with its uncertainty: standard deviation, standard error
and a confidence interval (Student t, or a percentile bootstrap). Invalid values
(NaN: degenerate or missing simplices) are counted, never averaged in.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import lru_cache
from typing import Callable, Dict, Optional, Tuple

import numpy as np
from scipy import stats as _sps

from .sampling import SeedLike


@lru_cache(maxsize=4096)
def _t_quantile(p: float, dof: int) -> float:
    """Student t quantile, cached (scipy's ppf costs ~0.25 ms a call; the tracker asks it every step)."""
    return float(_sps.t.ppf(p, dof))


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
