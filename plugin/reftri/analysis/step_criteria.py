"""The step criteria of `reftri validate`: a region mean against its boundary value at every output step.

A run passes a check when (a) the median over the judged steps of mean / reference is within a tolerance of 1
(5 % in 2D, 3 % in 3D) and (b) every judged step is within 10 % of its reference or its confidence interval
holds the reference.

Which interval in (b). Each step's stored 95 % CI misses the right answer in 5 % of the steps by
construction, so "every step inside its 95 % CI" fails most runs of an unbiased estimator with exact errors
once there are tens of steps (the 10 % rescue does not help where a step's half-width is near 10 %): on the
default YADE biaxial scene's own 93 steps and standard errors, 56 % of simulated runs of an exact estimator
fail it. (b) is a statement about all the steps at once, so it is judged with simultaneous 95 % bounds:
each step's interval widened, about its mean, to the per-step level 0.95^(1/n) (Sidak, for n independent
steps: the chance that any of n right intervals misses is 5 %), n the number of judged steps. With 93 steps
that is a per-step level of 99.945 %, 1.76 times the 95 % half-width. The per-step 95 % coverage is
reported beside it (`frac_bc_inside_ci95`), as a check of the intervals themselves (README, Confidence
intervals): near 95 % when they mean what they say.
"""
from __future__ import annotations

from typing import Any, Dict, Tuple

import numpy as np
from scipy.stats import norm

STEP_TOLERANCE = 0.10
LEVEL = 0.95


def sidak_widening(n: int, level: float = LEVEL) -> float:
    """Factor that turns a two-sided `level` interval into one of the simultaneous level over n steps:
    z(1 - (1 - level^(1/n)) / 2) / z(1 - (1 - level) / 2) for normal errors (1 for n <= 1)."""
    if n <= 1:
        return 1.0
    per_step = level ** (1.0 / n)
    return float(norm.ppf(0.5 + 0.5 * per_step) / norm.ppf(0.5 + 0.5 * level))


def simultaneous_bounds(m: np.ndarray, lo: np.ndarray, hi: np.ndarray, n: int,
                        level: float = LEVEL) -> Tuple[np.ndarray, np.ndarray]:
    """Each step's `level` interval [lo, hi] widened about its mean m to simultaneous `level` over n steps
    (`sidak_widening`); each side is scaled on its own, so an asymmetric (bootstrap) interval stays so."""
    k = sidak_widening(n, level)
    return m - k * (m - lo), m + k * (hi - m)


def step_criteria(ref: np.ndarray, m: np.ndarray, lo: np.ndarray, hi: np.ndarray, sel: np.ndarray, *,
                  median_tolerance: float) -> Dict[str, Any]:
    """The figures of one check (module docstring) over the steps `sel` where ref and m are finite, ref != 0.

    Returns steps, median/min/max ratio, frac_within_10pct, frac_bc_inside_ci95 (per-step 95 % CIs),
    frac_bc_inside_simultaneous, frac_pass_each_step (within 10 % or inside the simultaneous bounds),
    simultaneous_widening, median_rel_halfwidth_ci95, median_ok, each_step_ok.
    """
    sel = np.asarray(sel, dtype=bool) & np.isfinite(ref) & np.isfinite(m) & (ref != 0)
    ref, m, lo, hi = (np.asarray(a, dtype=float)[sel] for a in (ref, m, lo, hi))
    n = int(sel.sum())
    r = m / ref
    within = np.abs(r - 1) <= STEP_TOLERANCE
    inside = (ref >= lo) & (ref <= hi)
    slo, shi = simultaneous_bounds(m, lo, hi, n)
    inside_sim = (ref >= slo) & (ref <= shi)
    nan = float("nan")

    def frac(mask: np.ndarray) -> float:
        return float(mask.mean()) if n else nan

    out: Dict[str, Any] = {
        "steps": n,
        "median_ratio": float(np.median(r)) if n else nan,
        "min_ratio": float(r.min()) if n else nan,
        "max_ratio": float(r.max()) if n else nan,
        "frac_within_10pct": frac(within),
        "frac_bc_inside_ci95": frac(inside),
        "frac_bc_inside_simultaneous": frac(inside_sim),
        "frac_pass_each_step": frac(within | inside_sim),
        "simultaneous_widening": sidak_widening(n),
        "median_rel_halfwidth_ci95": float(np.median(0.5 * (hi - lo) / np.abs(ref))) if n else nan,
    }
    out["median_ok"] = bool(n and abs(out["median_ratio"] - 1) <= median_tolerance)
    out["each_step_ok"] = bool(n and out["frac_pass_each_step"] == 1.0)
    return out
