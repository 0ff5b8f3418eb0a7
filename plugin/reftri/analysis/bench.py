"""`reftri bench`: the strain estimators side by side, on the same data: what each costs, what it buys, where it fails.

For every (case, method series, knob value, N) it runs the estimator at every
particle centre (a full field), scores it against the exact L, and times it
(median of ``--repeats`` runs after one warm-up run under tracemalloc, which
also gives the memory peak of Python-side allocations; numpy buffers are
traced). Outputs in ``--out``:

* ``results.csv``: one row per run: case, series, method, knob, params, N, the
  error of the mean L, the RMS error of the field over the scored particles
  (and inside / outside the band), median and max error, fraction of invalid
  (flagged) points, NaN leaks caught, wall time (median, min, runs), memory
  peak, status (ok / exception / unavailable) and the machine load.
* ``chart_<case>.png``: accuracy (RMS field error / |L|) against wall time,
  log-log, one series per method with its knob labelled at each point, the
  Pareto front drawn; one panel per N.
* ``stability.md``: which method fails where and how (flagged, NaN, blow-up,
  bias, exception), and the error of large increments between frames.
* ``summary.md``: the machine, the targets (met or not, with numbers) and notes.

DEM frames (by default the shipped ones of the 2D biaxial and 3D triaxial scenes, `DEM_DEFAULT`; or
``--dem-frames``) have no exact L: every estimator is scored against the Delaunay tiling's field averaged over
its own window (`reftri.analysis.dem_reference`, `score_dem`) and charted like the synthetic cases.

Errors are relative: |L_est - L_exact|_F / scale with scale = |L0|_F (or the
band's lam). Invalid points are counted, never scored (so NaN cannot leak into
a mean). Timings are wall-clock on a shared machine: noisy; medians are used.

This module imports neither pyvista nor vtk; matplotlib is imported lazily (Agg) and only for the charts:
on the base install (without the ``view`` extra) the bench runs, writes every table and says that the
charts need ``pip install 'reftri[view]'``.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import platform
import sys
import time
import tracemalloc
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from reftri.analysis import cases as C
from reftri.analysis.methods import Estimate, MethodUnavailable, get_estimator


# ----------------------------------------------------------------------------- what is run
@dataclass(frozen=True)
class Series:
    """A method with fixed settings and one knob swept over values (one line on a chart)."""

    label: str
    method: str
    fixed: Dict[str, Any]
    knob: Optional[str]
    values: Tuple[Any, ...]
    #: knob value used in the stability table (one column per representative series)
    representative: Any = None

    def configs(self):
        for v in self.values:
            params = dict(self.fixed)
            if self.knob is not None:
                params[self.knob] = v
            yield v, params


RT = dict(per_point=4.0)
DEFAULT_SERIES: Tuple[Series, ...] = (
    Series("reftri", "reftri", dict(RT), "edge", (3, 4, 6, 8), 4),
    Series("reftri+large", "reftri", dict(RT, prefer_large=1.0), "edge", (3, 4, 6, 8)),
    Series("reftri+rattler", "reftri", dict(RT, exclude_rattlers=True), "edge", (3, 4, 6, 8)),
    Series("reftri+large+rattler", "reftri", dict(RT, prefer_large=1.0, exclude_rattlers=True), "edge", (3, 4, 6, 8), 4),
    Series("reftri+rattler e3", "reftri", dict(edge=3.0, exclude_rattlers=True), "per_point", (1, 2, 8)),
    Series("reftri+rattler e8", "reftri", dict(edge=8.0, exclude_rattlers=True), "per_point", (1, 2, 8, 16)),
    Series("delaunay", "delaunay", {}, "min_quality", (0.0, 0.3), 0.0),
    Series("lsq", "lsq", {}, "cutoff", (2, 3, 4, 6, 8), 4),
    Series("lsq radius-scaled", "lsq", dict(radius_scaled=True), "cutoff", (2, 4)),
    Series("lsq+rattler", "lsq", dict(exclude_rattlers=True), "cutoff", (2, 4, 8), 4),
    Series("cg lucy", "cg", {}, "width", (2, 4, 6), 4),
    Series("cg lucy corrected", "cg", dict(correct=True), "width", (2, 4, 6), 4),
    Series("cg gauss corrected", "cg", dict(correct=True, kernel="gaussian"), "width", (4,)),
    Series("yade_tw", "yade_tw", {}, None, (None,), "-"),
    Series("reftri field", "reftri", dict(field="incident"), "edge", (1.4, 2.8, 4.2, 5.6), 2.8),
    Series("ovito", "ovito", {}, "cutoff", (2, 4, 6, 8), 4),
)

QUICK_SERIES: Tuple[Series, ...] = (
    Series("reftri", "reftri", dict(RT), "edge", (4,), 4),
    Series("reftri+large+rattler", "reftri", dict(RT, prefer_large=1.0, exclude_rattlers=True), "edge", (4, 6), 4),
    Series("delaunay", "delaunay", {}, "min_quality", (0.0,), 0.0),
    Series("lsq", "lsq", {}, "cutoff", (2, 4), 4),
    Series("lsq+rattler", "lsq", dict(exclude_rattlers=True), "cutoff", (4,), 4),
    Series("cg lucy", "cg", {}, "width", (4,), 4),
    Series("cg lucy corrected", "cg", dict(correct=True), "width", (4,), 4),
    Series("yade_tw", "yade_tw", {}, None, (None,), "-"),
    Series("reftri field", "reftri", dict(field="incident"), "edge", (2.8,), 2.8),
    Series("ovito", "ovito", {}, "cutoff", (4,), 4),
)

#: DEM frames `reftri bench` runs by default (in reftri/analysis/data; how they were made: its README.md)
DEM_DIR = Path(__file__).resolve().parent / "data"
DEM_DEFAULT = ("dem_biaxial2d.npz", "dem_triaxial3d.npz")

ACCURACY_CASES: Dict[str, Callable[..., C.Case]] = {
    "homogeneous": C.homogeneous,
    "shear_band": C.shear_band,
    "rattlers": C.rattlers,
    "noisy": C.noisy,
}

STABILITY_CASES: Dict[str, Callable[[int], C.Case]] = {
    "collinear": lambda n: C.collinear(min(n, 600)),
    "coplanar": lambda n: C.coplanar(min(n, 800)),
    "duplicates": C.duplicates,
    "flipped": C.flipped,
    "missing": C.missing,
    "sparse_region": C.sparse_region,
}

#: |L0 dt| of the large-increment sweep (steady L0 flow), and rotation angles (deg) of the rigid-rotation sweep
INCREMENTS = (1e-3, 1e-2, 0.1, 0.3, 1.0, 2.0)
ROTATIONS = (10.0, 45.0, 90.0, 135.0, 170.0)
QUICK_INCREMENTS = (1e-3, 1.0)
QUICK_ROTATIONS = (90.0,)


def rotation_case(n: int, angle_deg: float) -> C.Case:
    """Two frames of a rigid rotation by `angle_deg` (constant spin): exact L = spin rate; no deformation."""
    th = math.radians(angle_deg)
    dt = 1.0
    Wr = np.array([[0.0, -th], [th, 0.0]]) / dt
    case = C.homogeneous(n, L0=Wr, form="positions", increment=th * math.sqrt(2.0))  # |Wr dt|_F = sqrt(2) th
    case.name = f"rotation_{angle_deg:g}deg"
    case.kind = "stability"
    case.description = f"rigid rotation by {angle_deg:g} deg between frames"
    case.expect = "central difference: 2 tan(th/2)/th - 1 relative error, unflagged"
    case.meta["rotation_deg"] = angle_deg
    return case


# ----------------------------------------------------------------------------- scoring
#: windows (in spacings) tried for the best-matching window of an estimator on DEM frames
BEST_WINDOWS = (0.0,) + tuple(np.round(np.arange(1.0, 10.01, 0.5), 2))


def dem_reference(case: C.Case):
    """The case's `DelaunayReference` (built once per case, on the estimators' own evaluation configuration and
    velocities: the central difference of the two frames), the spacing and mean particle diameter of that
    configuration and the particles present in both frames."""
    ref = case.meta.get("_reference")
    if ref is None:
        from reftri.analysis.dem_reference import DelaunayReference
        from reftri.analysis.methods._common import motion_data

        data, present = motion_data(case.frame, case.frame1, case.dt)
        ref = (DelaunayReference(data.x, data.v), data.spacing, data.mean_diameter, present)
        case.meta["_reference"] = ref
    return ref


def score_dem(case: C.Case, est: Estimate, method: str, params: Dict[str, Any]) -> Dict[str, float]:
    """DEM frames: the RMS over the middle portion of |L - L_ref|_F / |L_macro|_F, L_ref the Delaunay tiling's
    field averaged over the estimator's window (`reftri.analysis.dem_reference`); and the mean D22 of the middle
    portion against the boundary estimate D22_bc where the file has one."""
    from reftri.analysis.dem_reference import window_radius

    nan = float("nan")
    ref, spacing, diameter, present = dem_reference(case)
    ev = case.masks["evaluate"] & present
    w = window_radius(method, params, spacing, diameter)
    Lref = ref.window_mean(w)
    scale = float(np.linalg.norm(ref.macroscopic(ev)))
    use = ev & np.isfinite(Lref).all(axis=(1, 2))
    ok = use & est.valid
    out: Dict[str, float] = {"n_scored": int(use.sum()), "window": w / spacing, "scale": scale,
                             "frac_invalid": float(1.0 - ok.sum() / use.sum()) if use.any() else nan,
                             "frac_invalid_all": est.fraction_invalid, "nan_leaks": int(est.info.get("nan_leaks", 0)),
                             "rms_band_in": nan, "rms_band_out": nan}
    if ok.any() and scale > 0:
        e = np.linalg.norm(est.L[ok] - Lref[ok], axis=(1, 2)) / scale
        out.update(rms=float(np.sqrt(np.mean(e * e))), err_median=float(np.median(e)), err_max=float(e.max()))
        # and the window this estimator agrees with best (its effective resolution, measured)
        best = (nan, nan)
        for wk in BEST_WINDOWS:
            Lk = ref.window_mean(wk * spacing)
            okk = ok & np.isfinite(Lk).all(axis=(1, 2))
            if okk.sum() < 0.9 * ok.sum():
                continue
            ek = float(np.sqrt(np.mean(np.sum((est.L[okk] - Lk[okk]) ** 2, axis=(1, 2))))) / scale
            if not ek >= best[0]:
                best = (ek, wk)
        out.update(rms_best=best[0], window_best=best[1])
    else:
        out.update(rms=nan, err_median=nan, err_max=nan, rms_best=nan, window_best=nan)
    D22 = est.L[:, 1, 1]
    m = ev & est.valid
    bc = case.meta.get("D22_bc", nan)
    mean_mid = float(D22[m].mean()) if m.any() else nan
    whole = float(D22[est.valid].mean()) if est.valid.any() else nan
    out.update(err_mean=abs(mean_mid - bc) / abs(bc) if _finite(bc) and bc != 0 else nan, mean_D22_middle=mean_mid,
               mean_D22_all=whole, D22_bc=bc)
    return out


def score(case: C.Case, est: Estimate, method: Optional[str] = None,
          params: Optional[Dict[str, Any]] = None) -> Dict[str, float]:
    """Errors of an estimate against the case's exact L (relative to case.scale), counting invalid points apart;
    DEM frames (no exact L): `score_dem` with the estimator's `method` and `params`."""
    ev = case.masks["evaluate"]
    exact = case.L_exact
    defined = np.isfinite(exact).all(axis=(1, 2))
    use = ev & defined
    ok = use & est.valid
    out: Dict[str, float] = {
        "n_scored": int(use.sum()),
        "frac_invalid": float(1.0 - ok.sum() / use.sum()) if use.any() else float("nan"),
        "frac_invalid_all": est.fraction_invalid,
        "nan_leaks": int(est.info.get("nan_leaks", 0)),
    }
    nan = float("nan")
    if case.kind == "dem":
        return score_dem(case, est, method or "", params or {})
    if not ok.any():
        out.update(err_mean=nan, rms=nan, rms_band_in=nan, rms_band_out=nan, err_median=nan, err_max=nan)
    else:
        e = np.linalg.norm(est.L[ok] - exact[ok], axis=(1, 2)) / case.scale
        out["err_mean"] = float(np.linalg.norm(est.L[ok].mean(axis=0) - exact[ok].mean(axis=0)) / case.scale)
        out["rms"] = float(np.sqrt(np.mean(e * e)))
        out["err_median"] = float(np.median(e))
        out["err_max"] = float(e.max())
        if "band" in case.masks:
            band = case.masks["band"][ok]
            out["rms_band_in"] = float(np.sqrt(np.mean(e[band] ** 2))) if band.any() else nan
            out["rms_band_out"] = float(np.sqrt(np.mean(e[~band] ** 2))) if (~band).any() else nan
        else:
            out["rms_band_in"] = out["rms_band_out"] = nan
    if "region" in case.masks:
        reg = case.masks["region"]
        out["frac_invalid_region"] = float(1.0 - est.valid[reg].mean()) if reg.any() else nan
    if "missing" in case.masks:
        out["frac_invalid_region"] = float(1.0 - est.valid[case.masks["missing"]].mean())
    if "duplicate" in case.masks:
        out["frac_invalid_region"] = float(1.0 - est.valid[case.masks["duplicate"]].mean())
    return out


# ----------------------------------------------------------------------------- timing
def timed(fn: Callable[[], Estimate], repeats: int, memory: bool = True) -> Tuple[Estimate, List[float], float]:
    """One warm-up run under tracemalloc (memory peak, MB) then `repeats` timed runs; returns the last estimate."""
    peak = float("nan")
    if memory:
        tracemalloc.start()
        try:
            est = fn()
            peak = tracemalloc.get_traced_memory()[1] / 2 ** 20
        finally:
            tracemalloc.stop()
    times = []
    for _ in range(max(repeats, 0 if memory else 1)):
        t = time.perf_counter()
        est = fn()
        times.append(time.perf_counter() - t)
    if not times:
        t = time.perf_counter()
        est = fn()
        times.append(time.perf_counter() - t)
    return est, times, peak


# ----------------------------------------------------------------------------- running
@dataclass
class Plan:
    sizes: List[int]
    series: Tuple[Series, ...]
    accuracy: List[str]
    stability: List[str]
    increments: Tuple[float, ...]
    rotations: Tuple[float, ...]
    repeats: int
    yade: bool
    yade_n: int
    dem: List[str]
    stability_n: int
    quick: bool = False
    jobs: List[Tuple[str, int, Callable[[], C.Case]]] = field(default_factory=list)


def _load() -> float:
    try:
        return float(os.getloadavg()[0])
    except OSError:
        return float("nan")


def machine_info() -> Dict[str, Any]:
    import scipy

    info = {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "load_1min_start": _load(),
    }
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    info["processor"] = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return info


def run_one(case: C.Case, series: Series, knob: Any, params: Dict[str, Any], repeats: int) -> Dict[str, Any]:
    row: Dict[str, Any] = {
        "case": case.name, "kind": case.kind, "dim": case.frame.dim, "series": series.label, "method": series.method,
        "knob": series.knob or "", "knob_value": "" if knob is None else knob,
        "params": json.dumps(params, sort_keys=True), "N": case.n,
    }
    est_obj = get_estimator(series.method, **params)
    slow = series.method == "yade_tw"
    if params.get("field") == "incident":  # compiled kernels: compile (or load) them before timing and tracing
        from reftri.core.particle_fields import warm_up

        warm_up(case.frame.dim)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            est, times, peak = timed(lambda: case.estimate(est_obj), 1 if slow else repeats, memory=not slow)
    except MethodUnavailable as exc:
        row.update(status="unavailable", note=str(exc))
        return row
    except Exception as exc:  # a crash is a result: reported, never fatal
        row.update(status="exception", note=f"{type(exc).__name__}: {str(exc).splitlines()[0][:200] if str(exc) else ''}")
        return row
    row.update(score(case, est, series.method, params))
    row.update(time_median_s=float(np.median(times)), time_min_s=float(np.min(times)), runs=len(times),
               mem_peak_mb=peak, status="ok", load_1min=_load())
    notes = [f"{k}={v}" for k, v in est.info.items() if k in ("reason", "rattlers", "n_fallback", "n_zero_tensors",
                                                                 "yade_compute_s", "n_not_in_triangulation")]
    if slow and "subprocess_s" in est.info:
        notes.append("time includes YADE start-up; memory of the subprocess not traced")
    row["note"] = "; ".join(notes)
    return row


COLUMNS = [
    "case", "kind", "series", "method", "knob", "knob_value", "N", "err_mean", "rms", "rms_band_in", "rms_band_out",
    "err_median", "err_max", "frac_invalid", "frac_invalid_region", "frac_invalid_all", "nan_leaks", "time_median_s",
    "time_min_s", "runs", "mem_peak_mb", "status", "note", "params", "n_scored", "mean_D22_middle", "mean_D22_all",
    "D22_bc", "dim", "window", "scale", "window_best", "rms_best", "load_1min",
]


def write_csv(rows: List[Dict[str, Any]], path: Path) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: _fmt(r.get(k, "")) for k in COLUMNS})


def _fmt(v: Any) -> Any:
    if isinstance(v, float):
        return "" if math.isnan(v) else f"{v:.6g}"
    return v


# ----------------------------------------------------------------------------- charts
def _finite(v) -> bool:
    return isinstance(v, (int, float)) and math.isfinite(v)


def pareto(points: Sequence[Tuple[float, float]]) -> List[Tuple[float, float]]:
    """Non-dominated points (lower time and lower error are better), sorted by time."""
    front = []
    best = math.inf
    for t, e in sorted(points):
        if e < best:
            front.append((t, e))
            best = e
    return front


CHARTS_NEED = "the charts need matplotlib: pip install 'reftri[view]' (the view extra)"


def matplotlib_available() -> bool:
    """Whether matplotlib can be imported (the ``view`` extra); the bench draws its charts only then."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


def chart(rows: List[Dict[str, Any]], case: str, path: Path, *, metric: str = "rms") -> Optional[Path]:
    """accuracy against time for one case (`matplotlib_available` must be true)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sel = [r for r in rows if r["case"] == case and r.get("status") == "ok" and _finite(r.get(metric))
           and _finite(r.get("time_median_s"))]
    if not sel:
        return None
    sizes = sorted({r["N"] for r in sel})
    fig, axes = plt.subplots(1, len(sizes), figsize=(6.2 * len(sizes) + 2.8, 5.4), squeeze=False)
    labels = list(dict.fromkeys(r["series"] for r in rows if r["case"] == case))
    tab = plt.get_cmap("tab10")
    cmap = lambda k: tab(k % 10) if k < 10 else ("k", "olive", "navy", "teal")[k % 4]  # noqa: E731
    markers = "os^vD<>pPX*hd"
    dem = any(r.get("kind") == "dem" for r in sel)
    # errors below are exact to rounding (DEM frames: the Delaunay star IS the window-0 reference); drawn on the
    # floor line
    floor = 1e-3 if dem else 1e-13
    floor_text = ("the reference itself (Delaunay star, window 0)" if dem else "exact to rounding (<= 1e-13)")
    handles = {}
    for ax, n in zip(axes[0], sizes):
        pts = []
        for k, lab in enumerate(labels):
            rs = [r for r in sel if r["N"] == n and r["series"] == lab]
            if not rs:
                continue
            t = [r["time_median_s"] for r in rs]
            e = [max(r[metric], floor) for r in rs]
            pts += list(zip(t, e))
            (h,) = ax.plot(t, e, marker=markers[k % len(markers)], color=cmap(k), lw=1, ms=6, label=lab)
            handles.setdefault(lab, h)
            for r, ti, ei in zip(rs, t, e):
                kv = r["knob_value"]
                if kv != "":
                    ax.annotate(f"{kv:g}" if isinstance(kv, (int, float)) else str(kv), (ti, ei),
                                textcoords="offset points", xytext=(4, 3), fontsize=7, color=cmap(k))
        front = pareto(pts)
        if front:
            ft, fe = zip(*front)
            (h,) = ax.step(list(ft) + [ax.get_xlim()[1] if len(ft) else ft[-1]], list(fe) + [fe[-1]], where="post",
                           color="gold", lw=7, alpha=0.45, zorder=0, label="Pareto front")
            ax.plot(ft, fe, ls="none", marker="o", ms=11, mfc="none", mec="k", mew=1.2, zorder=5)
            handles.setdefault("Pareto front", h)
        if any(e <= floor for _, e in pts):
            ax.axhline(floor, color="0.5", ls=":", lw=1)
            ax.set_ylim(bottom=floor / 30)
            ax.text(0.99, floor / 1.5, floor_text, transform=ax.get_yaxis_transform(), fontsize=7,
                    va="top", ha="right", color="0.4")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("wall time per full field [s] (median)")
        ax.set_ylabel("|mean D22 - D22_bc| / |D22_bc| (middle portion)" if metric == "err_mean"
                      else "RMS |L - L_ref| / |L_macro| (middle portion)\nL_ref: Delaunay field over each "
                           "estimator's window" if dem else "RMS field error / |L| (scored particles)")
        ax.set_title(f"{case}, N = {n}")
        ax.grid(True, which="both", alpha=0.3)
    fig.legend(list(handles.values()), list(handles.keys()), loc="center right", fontsize=8)
    fig.suptitle("accuracy against time, one series per method; knob at each point\n(edge in mean particle diameters, per_point "
                 "simplices, cutoff / width in spacings); circled: Pareto front", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1 - 2.6 / (6.2 * len(sizes) + 2.8), 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------- stability table
def verdict(r: Optional[Dict[str, Any]], case_kind: str, expect_flag: bool = False) -> str:
    """One table cell: how the method fared (flagged / exact / ok / bias / blow-up / NaN / exception)."""
    if r is None:
        return "-"
    st = r.get("status")
    if st == "unavailable":
        return "unavailable"
    if st == "exception":
        return f"exception ({r.get('note', '')[:60]})"
    leaks = int(r.get("nan_leaks") or 0)
    fi = r.get("frac_invalid")
    rms = r.get("rms")
    emax = r.get("err_max")
    parts = []
    if expect_flag:
        if _finite(fi) and fi >= 0.999:
            word = "flagged all"
        elif _finite(rms) and rms < 1e-6:
            word = f"exact where valid, {fi:.0%} flagged"
        else:
            word = f"UNFLAGGED garbage on {1 - fi:.0%}" if _finite(fi) else "?"
            if _finite(rms):
                word += f" (rms {rms:.2g})"
        parts.append(word)
    else:
        if not _finite(rms):
            parts.append("all flagged" if _finite(fi) and fi >= 0.999 else "no result")
        elif rms < 1e-6:
            parts.append(f"exact ({rms:.0e})")
        elif rms < 0.05:
            parts.append(f"ok (rms {rms:.2g})")
        elif _finite(emax) and emax > 10:
            parts.append(f"blow-up (rms {rms:.2g}, max {emax:.2g})")
        else:
            parts.append(f"bias/error (rms {rms:.2g})")
        if _finite(fi) and fi > 0:
            parts.append(_pct(fi) + " flagged")
    fr = r.get("frac_invalid_region")
    if _finite(fr) and not expect_flag:
        parts.append(f"{fr:.0%} of region flagged")
    if leaks:
        parts.append(f"NaN on {leaks} 'valid' points (caught)")
    return ", ".join(parts)


def _pct(f: float) -> str:
    return "<0.1%" if 0 < f < 1e-3 else f"{f:.1%}" if f < 0.1 else f"{f:.0%}"


def stability_markdown(rows: List[Dict[str, Any]], series: Sequence[Series], plan: Plan) -> str:
    reps = [s for s in series if s.representative is not None]
    cols = [(s, s.representative) for s in reps]

    def head(s: Series, v) -> str:
        return s.label + (f" {s.knob}={v}" if s.knob else "")

    def find(case: str, s: Series, v, n: Optional[int] = None):
        for r in rows:
            if r["case"] == case and r["series"] == s.label and (s.knob is None or r["knob_value"] == v) \
                    and (n is None or r["N"] == n):
                return r
        return None

    lines = ["# Stability: which method fails where, and how", ""]
    lines.append("Cells: *exact* (RMS error < 1e-6 |L|), *ok* (< 5 %), *bias/error*, *blow-up* (max error > 10 |L|), "
                 "the fraction of scored points flagged invalid, *exception*. Flagged points hold NaN and are never "
                 "averaged in; a NaN on a point an estimator called valid is caught by the common base class, "
                 "reported here as a slip. Errors are relative to |L0|_F (the band: lam).")
    lines.append("")
    n_acc = min(plan.sizes) if plan.sizes else None
    body = []
    names = [(c, True) for c in plan.accuracy] + [(c, False) for c in plan.stability]
    expect = {}
    descr = {}
    for r in rows:
        expect.setdefault(r["case"], r.get("_expect", ""))
        descr.setdefault(r["case"], r.get("_descr", ""))
    lines.append("| case | what a correct method does | " + " | ".join(head(s, v) for s, v in cols) + " |")
    lines.append("|---|---|" + "---|" * len(cols))
    for cname, is_acc in names:
        n = n_acc if is_acc else None
        cells = []
        flag = cname in ("collinear", "coplanar")
        for s, v in cols:
            cells.append(verdict(find(cname, s, v, n), "accuracy" if is_acc else "stability", expect_flag=flag))
        exp = expect.get(cname) or ("exact for linear methods" if cname == "homogeneous" else "")
        lines.append(f"| {cname}{f' (N={n})' if n else ''} | {exp} | " + " | ".join(cells) + " |")
    lines.append("")
    # increment sweeps
    for title, prefix, vals, fmt, theory in (
        ("Large increments between frames (steady L0 flow, x1 = expm(L0 dt) x0)", "increment_", plan.increments,
         lambda v: f"{v:g}", lambda v: _cd_error_steady(v)),
        ("Rigid rotation between frames (no deformation; exact L = spin rate)", "rotation_", plan.rotations,
         lambda v: f"{v:g} deg", lambda v: abs(2 * math.tan(math.radians(v) / 2) / math.radians(v) - 1)),
    ):
        if not vals:
            continue
        lines.append(f"## {title}")
        lines.append("")
        lines.append("RMS error / |L|. The central difference (all but YADE) evaluates X at the midpoint: its error "
                     "is second order in the increment and has no flag; YADE's TesselationWrapper uses the final "
                     "configuration (first order).")
        lines.append("")
        lines.append("| increment | central difference, theory | " + " | ".join(head(s, v) for s, v in cols) + " |")
        lines.append("|---|---|" + "---|" * len(cols))
        for val in vals:
            cname = f"{prefix}{val:g}" + ("deg" if prefix == "rotation_" else "")
            cells = []
            for s, v in cols:
                r = find(cname, s, v)
                if r is None:
                    cells.append("-")
                elif r.get("status") != "ok":
                    cells.append(r.get("status", "?"))
                else:
                    fi = r.get("frac_invalid")
                    cells.append(f"{r['rms']:.2g}" + (f" ({_pct(fi)} flagged)" if _finite(fi) and fi > 0 else "")
                                 if _finite(r.get("rms")) else ("all flagged" if _finite(fi) and fi >= 0.999 else "-"))
            lines.append(f"| {fmt(val)} | {theory(val):.2g} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def _cd_error_steady(inc: float) -> float:
    """Relative error of the central difference for the default L0 at |L0 dt| = inc (exact formula)."""
    from scipy.linalg import expm

    L0 = C.L0_2D
    dt = inc / np.linalg.norm(L0)
    E = expm(L0 * dt)
    I = np.eye(2)
    Lcd = (E - I) @ np.linalg.inv(0.5 * (E + I)) / dt
    return float(np.linalg.norm(Lcd - L0) / np.linalg.norm(L0))


# ----------------------------------------------------------------------------- targets
def _ok_rows(rows, **kw):
    return [r for r in rows if r.get("status") == "ok" and all(r.get(k) == v for k, v in kw.items())
            and _finite(r.get("rms")) and _finite(r.get("time_median_s"))]


def targets(rows: List[Dict[str, Any]], sizes: Sequence[int]) -> List[str]:
    out = []
    # target 1: rattler case, reftri with rattler-aware vertices vs the least-squares fit of the same cost
    acc_sizes = sorted({r["N"] for r in rows if r["case"] == "rattlers"})
    if acc_sizes:
        n = max(s for s in acc_sizes if s <= 45000) if any(s <= 45000 for s in acc_sizes) else acc_sizes[0]
        ref = [r for r in _ok_rows(rows, case="rattlers", N=n, method="reftri")
               if '"exclude_rattlers": true' in r["params"]]
        ls = [r for r in _ok_rows(rows, case="rattlers", N=n, series="lsq")]
        lsx = [r for r in _ok_rows(rows, case="rattlers", N=n, series="lsq+rattler")]
        if ref and ls:
            out.append(f"### Target 1: rattler case, N = {n}: reftri with rattler-aware vertices vs least squares of the same cost")
            out.append("")
            out.append("| reftri config | time [s] | RMS (non-rattlers) | LSQ of nearest cost | time [s] | RMS | ratio LSQ/reftri |")
            out.append("|---|---|---|---|---|---|---|")
            worst = math.inf
            for r in sorted(ref, key=lambda r: r["time_median_s"]):
                m = min(ls, key=lambda s: abs(math.log(s["time_median_s"] / r["time_median_s"])))
                ratio = m["rms"] / max(r["rms"], 1e-300)
                worst = min(worst, ratio)
                out.append(f"| {r['series']} {r['knob']}={r['knob_value']} | {r['time_median_s']:.3g} | {r['rms']:.2g} | "
                           f"cutoff={m['knob_value']} | {m['time_median_s']:.3g} | {m['rms']:.2g} | {ratio:.3g} |")
            out.append("")
            out.append(f"**{'MET' if worst >= 10 else 'NOT MET'}**: smallest ratio {worst:.3g} (target >= 10). "
                       "Honest reading: the synthetic coordination catches every designated rattler, so excluding "
                       "them makes any linear method exact here; the least-squares fit given the same coordination "
                       "(lsq+rattler) is exact too: "
                       + ", ".join(f"cutoff {r['knob_value']}: RMS {r['rms']:.2g} in {r['time_median_s']:.3g} s" for r in lsx)
                       + ". What the simplices alone buy, without coordination, is the large-particle preference: "
                       + ", ".join(f"reftri+large edge {r['knob_value']}: RMS {r['rms']:.2g}"
                                   for r in _ok_rows(rows, case="rattlers", N=n, series="reftri+large"))
                       + " against plain reftri "
                       + ", ".join(f"edge {r['knob_value']}: {r['rms']:.2g}"
                                   for r in _ok_rows(rows, case="rattlers", N=n, series="reftri")) + ".")
            out.append("")
    # target 2: 45,000 particles, full field faster than lsq cutoff 4 at equal or better accuracy
    n2 = 45000 if any(r["N"] == 45000 for r in rows) else None
    if n2 is None:
        out.append("### Target 2: not evaluated (N = 45000 was not run; it is in the default sizes)")
        return out
    out.append(f"### Target 2: N = {n2}, a full field faster than the least-squares fit at cutoff 4 spacings, "
               "at equal or better accuracy")
    out.append("")
    out.append("| case | lsq cutoff=4: time [s], RMS | fastest reftri with RMS <= that | time [s], RMS | speed-up | met |")
    out.append("|---|---|---|---|---|---|")
    for case in ACCURACY_CASES:
        l4 = [r for r in _ok_rows(rows, case=case, N=n2, series="lsq") if r["knob_value"] == 4]
        if not l4:
            continue
        l4 = l4[0]
        tol = max(l4["rms"] * (1 + 1e-9), 1e-12)
        cand = [r for r in _ok_rows(rows, case=case, N=n2, method="reftri") if r["rms"] <= tol]
        if cand:
            b = min(cand, key=lambda r: r["time_median_s"])
            sp = l4["time_median_s"] / b["time_median_s"]
            out.append(f"| {case} | {l4['time_median_s']:.3g}, {l4['rms']:.2g} | {b['series']} {b['knob']}={b['knob_value']} "
                       f"| {b['time_median_s']:.3g}, {b['rms']:.2g} | {sp:.2f}x | {'yes' if sp > 1 else 'no'} |")
        else:
            best = min(_ok_rows(rows, case=case, N=n2, method="reftri"), key=lambda r: r["rms"], default=None)
            txt = f"none (best reftri RMS {best['rms']:.2g} in {best['time_median_s']:.3g} s)" if best else "none"
            out.append(f"| {case} | {l4['time_median_s']:.3g}, {l4['rms']:.2g} | {txt} | | | no |")
    out.append("")
    return out


def dem_summary(rows: List[Dict[str, Any]], names: Sequence[str], series: Sequence[Series]) -> List[str]:
    """Per DEM case: every configuration's error against the windowed Delaunay reference and its time, and the
    mean D22 of the middle portion against the boundary estimate where the file has one."""
    out = []
    for name in names:
        rs = [r for r in rows if r["case"] == name]
        if not rs:
            continue
        bc = next((r["D22_bc"] for r in rs if _finite(r.get("D22_bc"))), float("nan"))
        dim = next((r.get("dim") for r in rs if r.get("dim")), "")
        out.append(f"### {name}: {dim}D, N = {rs[0]['N']}" + (f", D22_bc = {bc:.4g} (method.md eq. 17)" if _finite(bc)
                                                                 else ", no boundary estimate in the file"))
        out.append("")
        out.append("| series | knob | window [spacings] | RMS vs reference | best window, its RMS | mean D22 middle / "
                   "D22_bc | flagged (middle) | time [s] |")
        out.append("|---|---|---|---|---|---|---|---|")
        for s in series:
            for r in rs:
                if r["series"] != s.label:
                    continue
                kn = f"{r['knob']}={r['knob_value']}" if r["knob"] else "-"
                if r.get("status") != "ok":
                    out.append(f"| {s.label} | {kn} | | {r.get('status')}: {r.get('note', '')[:80]} | | | | |")
                    continue
                ratio = r["mean_D22_middle"] / bc if _finite(bc) else float("nan")
                out.append(f"| {s.label} | {kn} | {r.get('window', float('nan')):.2f} | {r['rms']:.3g} | "
                           f"{r.get('window_best', float('nan')):g}, {r.get('rms_best', float('nan')):.3g} | {ratio:.4f} | "
                           f"{r['frac_invalid']:.1%} | {r['time_median_s']:.3g} |")
        out.append("")
    return out


# ----------------------------------------------------------------------------- CLI
def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="bench_out", help="output directory (default bench_out/)")
    p.add_argument("--quick", action="store_true", help="tiny version (N = 2000, few knobs, 1 run, no YADE): < 60 s")
    p.add_argument("--sizes", default=None, help="comma-separated particle counts (default 3000,45000)")
    p.add_argument("--large", action="store_true",
                   help="also run N = 200000 (about 4 min per accuracy case here; peak ~1.2 GB for cg width 6)")
    p.add_argument("--repeats", type=int, default=None, help="timed runs per configuration (default 3; quick 1)")
    p.add_argument("--cases", default=None, help="comma-separated cases (default: all accuracy and stability cases)")
    p.add_argument("--series", default=None, help="comma-separated series labels or method names (default: all)")
    p.add_argument("--dem-frames", action="append", default=None, metavar="PATH",
                   help=".npz with ids, x0, x1 (or v), radii, dt [, D22_bc]: DEM frames scored against the Delaunay "
                        "field over each estimator's window, in the middle portion (repeatable; default: the "
                        "shipped frames of the 2D biaxial and 3D triaxial scenes, " + ", ".join(DEM_DEFAULT) +
                        "; see reftri.analysis.cases.dem_npz_from_run)")
    p.add_argument("--no-dem-frames", action="store_true", help="skip the DEM frames (the shipped ones included)")
    p.add_argument("--no-yade", action="store_true", help="skip YADE's TesselationWrapper")
    p.add_argument("--yade", action="store_true", help="run YADE even with --quick")
    p.add_argument("--yade-n", type=int, default=3500,
                   help="largest N given to YADE (default 3500: the 3,000-particle cases and DEM frames)")
    p.add_argument("--seed", type=int, default=0, help="packing seed")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def make_plan(args: argparse.Namespace) -> Plan:
    quick = bool(args.quick)
    if args.sizes:
        sizes = [int(s) for s in str(args.sizes).split(",") if s.strip()]
    else:
        sizes = [2000] if quick else [3000, 45000]
    if args.large:
        sizes = sorted(set(sizes) | {200000})
    series = QUICK_SERIES if quick else DEFAULT_SERIES
    if args.series:
        want = {s.strip() for s in args.series.split(",")}
        series = tuple(s for s in series if s.label in want or s.method in want)
    yade = (not args.no_yade) and (not quick or args.yade)
    if not yade:
        series = tuple(s for s in series if s.method != "yade_tw")
    from reftri.analysis.methods.ovito import OvitoAtomicStrain

    if not OvitoAtomicStrain.available()[0]:  # the optional extra: in the chart only where it is installed
        series = tuple(s for s in series if s.method != "ovito")
    acc = list(ACCURACY_CASES)
    stab = list(STABILITY_CASES)
    incs = QUICK_INCREMENTS if quick else INCREMENTS
    rots = QUICK_ROTATIONS if quick else ROTATIONS
    if args.cases:
        want = {c.strip() for c in args.cases.split(",")}
        acc = [c for c in acc if c in want]
        stab = [c for c in stab if c in want]
        incs = incs if "increment" in want else ()
        rots = rots if "rotation" in want else ()
    repeats = args.repeats if args.repeats is not None else (1 if quick else 3)
    dem = list(args.dem_frames) if args.dem_frames else [str(DEM_DIR / f) for f in DEM_DEFAULT]
    if getattr(args, "no_dem_frames", False):
        dem = []
    elif args.cases and not args.dem_frames:  # the shipped frames: by name, or all with 'dem'
        want = {c.strip() for c in args.cases.split(",")}
        dem = [p for p in dem if "dem" in want or Path(p).stem in want]
    plan = Plan(sizes=sizes, series=series, accuracy=acc, stability=stab, increments=incs, rotations=rots,
                repeats=repeats, yade=yade, yade_n=args.yade_n, dem=dem,
                stability_n=min(sizes), quick=quick)
    return plan


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    plan = make_plan(args)
    t_start = time.perf_counter()
    machine = machine_info()
    # the work list: (case factory, series subset, repeats)
    reps = tuple(s for s in plan.series if s.representative is not None)
    work: List[Tuple[Callable[[], C.Case], str, int, Tuple[Series, ...], int, bool]] = []
    for n in plan.sizes:
        for name in plan.accuracy:
            work.append((lambda n=n, name=name: ACCURACY_CASES[name](n, seed=args.seed), name, n, plan.series,
                         plan.repeats, False))
    ns = plan.stability_n
    for name in plan.stability:
        work.append((lambda name=name: STABILITY_CASES[name](ns), name, ns, reps, 1, True))
    for inc in plan.increments:
        work.append((lambda inc=inc: C.large_increment(ns, increment=inc, seed=args.seed), f"increment {inc:g}", ns,
                     reps, 1, True))
    for rot in plan.rotations:
        work.append((lambda rot=rot: rotation_case(ns, rot), f"rotation {rot:g}", ns, reps, 1, True))
    dem_note = None
    dem_names: List[str] = []
    missing_dem = [p for p in plan.dem if not os.path.exists(p)]
    for k, path in enumerate(p for p in plan.dem if os.path.exists(p)):
        stem = Path(path).stem
        cname = "dem" if args.dem_frames and len(plan.dem) == 1 else (stem if stem.startswith("dem") else f"dem_{stem}")
        dem_names.append(cname)

        def make(path=path, cname=cname):
            c = C.dem_frames(path)
            c.name = cname
            return c

        work.append((make, cname, -1, plan.series, plan.repeats, False))
    if missing_dem:
        dem_note = "DEM frames skipped: " + ", ".join(missing_dem) + " not found"
    elif not plan.dem and (args.dem_frames or getattr(args, "no_dem_frames", False)):
        dem_note = "DEM frames skipped (--no-dem-frames)"
    if dem_note:
        print(f"reftri bench: {dem_note}", file=sys.stderr)

    def n_configs(ser, n):
        return sum(len(s.values) for s in ser if s.method != "yade_tw" or (0 < n <= plan.yade_n) or n == -1)

    total = sum(n_configs(ser, n) if not stab else len(ser) for _, _, n, ser, _, stab in work)
    try:
        from tqdm import tqdm

        bar = tqdm(total=total, desc="reftri bench", unit="run", disable=args.no_progress, file=sys.stderr)
    except ImportError:  # pragma: no cover
        bar = None
    rows: List[Dict[str, Any]] = []
    for factory, label, n, ser, repeats, is_stab in work:
        if bar is not None:
            bar.set_postfix_str(f"{label} N={n if n > 0 else '?'}")
        case = factory()
        for s in ser:
            if s.method == "yade_tw" and case.n > plan.yade_n:
                continue
            configs = [(s.representative, {**s.fixed, **({s.knob: s.representative} if s.knob else {})})] \
                if is_stab else list(s.configs())
            for knob, params in configs:
                row = run_one(case, s, knob, params, repeats)
                row["_expect"] = case.expect
                row["_descr"] = case.description
                rows.append(row)
                if bar is not None:
                    bar.update(1)
        write_csv(rows, out / "results.csv")  # partial results survive an interruption
    if bar is not None:
        bar.close()
    write_csv(rows, out / "results.csv")
    charts = []
    can_chart = matplotlib_available()
    for name in plan.accuracy + dem_names if can_chart else ():
        p = chart(rows, name, out / f"chart_{name}.png")
        if p:
            charts.append(p)
    stab_md = stability_markdown(rows, plan.series, plan)
    (out / "stability.md").write_text(stab_md + "\n")
    machine["load_1min_end"] = _load()
    wall = time.perf_counter() - t_start
    tg = targets(rows, plan.sizes)
    summary = [
        "# reftri bench summary", "",
        f"Wall time {wall:.0f} s. Machine: {machine['processor']}, {machine['cpus']} CPUs, {machine['platform']}; "
        f"Python {machine['python']}, numpy {machine['numpy']}, scipy {machine['scipy']}; load average "
        f"{machine['load_1min_start']:.2f} at start, {machine['load_1min_end']:.2f} at end (shared machine: "
        f"timings are noisy; each is the median of {plan.repeats} runs after a warm-up run under tracemalloc; "
        "YADE: 1 run, including its start-up).", "",
        f"Sizes: {plan.sizes}; stability cases at N = {plan.stability_n}. "
        + (dem_note + "." if dem_note else ""), "",
    ]
    rt = [r for r in rows if r["case"] == "rattlers" and r.get("status") == "ok"]
    if rt:
        cs = C.rattlers(min(plan.sizes), seed=args.seed)
        summary.append(f"Rattler case: {cs.meta['fraction']:.0%} rattlers, amplitude {cs.meta['amplitude']:g}; the "
                       f"geometric coordination (< 2 contacts) catches {cs.meta['detected']:.0%} of them and also "
                       f"flags {cs.meta['other_low_coordination']:.1%} of the other particles.")
        summary.append("")
    summary += ["## Targets", ""] + tg
    if dem_names:
        summary += ["## DEM frames: error against the Delaunay reference at matched resolution", "",
                    "Reference (reftri.analysis.dem_reference): the exact piecewise-linear field of a Delaunay tiling "
                    "of all centres, averaged over each estimator's own window (a disk or ball of radius its cutoff, "
                    "kernel width or simplex edge; 0 for the Delaunay star and YADE's tessellation); errors "
                    "|L - L_ref|_F / |L_macro|_F, RMS over the middle portion (the central half of every axis; "
                    "method.md sec. 6). That window is a rule, not a measurement: 'best window' is the window (0, "
                    "1-10 spacings) the estimator agrees with best, its effective resolution, and the RMS there. Coordination counted from overlaps when the file has none. The boundary "
                    "estimate is not the truth in the middle portion once deformation localizes.", ""]
        summary += dem_summary(rows, dem_names, plan.series)
    summary += ["## Files", ""] + [f"- {p.name}" for p in charts] + ["- results.csv", "- stability.md", ""]
    if not can_chart:
        summary += [f"No charts: {CHARTS_NEED}.", ""]
    (out / "summary.md").write_text("\n".join(summary) + "\n")
    (out / "machine.json").write_text(json.dumps(machine, indent=1) + "\n")
    print("\n".join(tg))
    print(f"reftri bench: {len(rows)} runs in {wall:.0f} s; wrote {out / 'results.csv'}, {len(charts)} charts, "
          f"{out / 'stability.md'}, {out / 'summary.md'}")
    if not can_chart:  # the tables on the console instead
        print(stab_md)
        print(f"reftri bench: no charts: {CHARTS_NEED}")
    return 0
