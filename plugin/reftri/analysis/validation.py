"""`reftri validate RUN_DIR`: a biaxial run against its boundary conditions (method.md sec. 6, eq. 14, 17).

Reads the run's stats.csv (statistics and boundary columns) and reports:
- mean D22 of the 'middle' region against the boundary estimate D22_bc = -2 v_bc / H(t), over the output
  steps after `--after` axial strain: median ratio, the fraction of steps within 10 %, inside their 95 %
  confidence interval, and the criteria (`step_criteria`): median within 5 % of 1, and every step within
  10 % or the boundary value inside its interval widened to simultaneous 95 % bounds over the judged steps
  (a statement about all steps at once: each step's own 95 % CI misses in 5 % of them by construction).
  The interval is the simplices' own (`--ci simplices`, the 2D default: stratified for the area mean) or the
  particle-block one (`--ci block`, `stats.particle_block_sem`); the coverage of the other is printed beside;
- the whole-specimen mean, which should be smaller in magnitude after localization (paper fig. 8b);
- with persistent simplices, the mean of int tr(L) dt against ln(A/A0) of the specimen (eq. 14), when the
  run recorded `ln_area_ratio` (YADE scene) or `volumetric_strain` (compaction positive: ln(1 - eps_v));
- and eq. 14 on a material region inside the specimen, from the persistent VTU series: the area-weighted
  int tr(L) dt against the region's area change from the particle positions (`volumetric`);
- the band pattern in numbers (paper fig. 10 and sec. 4.1): over the steps between 10 and 15 % axial strain,
  the share of the gdot_max-weighted shear directions that falls in the stronger half, [0, 90) or
  [90, 180) deg (`direction_share`). Two conjugate bands of equal activity (an X) give about 0.5; one band
  (with its parallel bands) that carries the shear while the conjugate direction dies out gives 0.75-0.9.

The exit status says whether the run passed (`verdict`): 0 when the judged mean D22 meets both criteria over
at least one step, 1 when a criterion fails (``--report-only``: 0 either way), 2 when the run folder cannot be
read. The other figures are reported, not judged. Every column is looked up through `reftri.io.schema`
(boundary columns under their common names and signs, statistics by `stat_column`).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np

from reftri.analysis import validation3d
from reftri.analysis.step_criteria import step_criteria
from reftri.analysis.volumetric import eq14_material_region, format_eq14
from reftri.io import schema
from reftri.io.vtu import read_csv


def find_stats(run_dir: Path) -> Path:
    """stats.csv of a run folder (or of the tracker's subfolder of a simulator's folder, `schema.run_folder`)."""
    folder = schema.run_folder(run_dir)
    if folder is None or not (folder / schema.STATS_NAME).exists():
        raise FileNotFoundError(f"no {schema.STATS_NAME} in {run_dir}")
    return folder / schema.STATS_NAME


def _column(c: Dict[str, np.ndarray], name: str) -> Optional[np.ndarray]:
    """A column under its common name and sign (`schema.boundary_column`; statistics columns as they are)."""
    return schema.boundary_column(c, name)[0]


def _criteria(bc, m, lo, hi, sel) -> Dict[str, Any]:
    """The step criteria (`step_criteria`: median within 5 %, every step within 10 % or inside the
    simultaneous 95 % bounds)."""
    return step_criteria(bc, m, lo, hi, sel, median_tolerance=0.05)


def direction_share(c: Dict[str, np.ndarray], *, region: str = "middle", strain_range=(0.10, 0.15),
                    one_band: float = 0.7) -> Optional[Dict[str, Any]]:
    """Share of the gdot_max-weighted shear directions in the stronger half of [0, 180) deg (fig. 10).

    From the stats columns `{region}_theta_w_share_lo/hi` (the weight fraction of directions below and
    above 90 deg) over the steps whose axial strain is in `strain_range`. Returns the mean share of the
    half that is stronger on average, its standard deviation over the steps, the fraction of steps in
    which that half is the stronger one, the trace direction of that half, and `one_band` when the mean
    share is at least `one_band` (0.7) and the same half leads in at least 90 % of the steps. None when
    the run has no such columns or no step in the range.
    """
    klo, khi = _column(c, schema.direction_column(region, "share_lo")), _column(c, schema.direction_column(region,
                                                                                                          "share_hi"))
    ea = _column(c, "axial_strain")
    if klo is None or khi is None or ea is None:
        return None
    sel = (ea >= strain_range[0]) & (ea <= strain_range[1]) & np.isfinite(klo) & np.isfinite(khi)
    if not sel.any():
        return None
    lo, hi = klo[sel], khi[sel]
    half = "lo" if lo.mean() >= hi.mean() else "hi"
    share = lo if half == "lo" else hi
    leads = float(np.mean(share >= 0.5))
    mean = float(share.mean())
    return {"region": region, "strain_range": [float(strain_range[0]), float(strain_range[1])],
            "steps": int(sel.sum()), "half": "0-90 deg" if half == "lo" else "90-180 deg",
            "mean_share": mean, "sd_share": float(share.std(ddof=1)) if share.size > 1 else float("nan"),
            "frac_steps_leading": leads, "one_band": bool(mean >= one_band and leads >= 0.9)}


def boundary_validation(stats_csv: Path, *, after: float = 0.01, region: str = "middle",
                        estimator: str = "auto", ci: str = "simplices",
                        eq14_region: Optional[tuple] = (0.7, 0.8)) -> Dict[str, Any]:
    """The numbers of the validation table (see the module docstring).

    estimator: 'area' (the post-stratified area mean, `{region}_D22_area_*`, tracker option area_cell),
    'plain' (the plain mean over simplices, the paper's statistic), or 'auto' (area when recorded).
    Both are reported when both were recorded; the criteria are judged on the chosen one.
    ci: the 95 % CI each step is judged with: 'simplices' (default: the simplices' own, stratified for the
    area mean; in 2D its coverage is near nominal: README, Confidence intervals) or 'block' (the particle-block
    CI, `{region}_D22_*block_ci_lo/hi`, `stats.particle_block_sem`, when the run recorded it, else the
    simplices' own; in 2D it is about twice as wide as the step-to-step scatter asks). The coverage of the
    other CI is reported beside it (`frac_bc_inside_other_ci95`). Every step is judged with the interval
    widened to simultaneous 95 % over the judged steps (`step_criteria`).
    eq14_region: (fx, fy) of the material region of the eq. 14 check on the persistent series
    (`volumetric.eq14_material_region`), None to skip it.
    """
    c = read_csv(stats_csv)
    ea, bc = _column(c, "axial_strain"), _column(c, "D22_bc")
    for col, val in (("axial_strain", ea), ("D22_bc", bc), (schema.stat_column(region, "D22", "mean"),
                                                             _column(c, schema.stat_column(region, "D22", "mean")))):
        if val is None:
            raise ValueError(f"{stats_csv}: no column {col!r} (a run without boundary records?)")
    has_area = _column(c, schema.stat_column(region, "D22", "mean", "area")) is not None
    if estimator == "auto":
        estimator = "area" if has_area else "plain"
    if estimator == "area" and not has_area:
        raise ValueError(f"{stats_csv}: no column {schema.stat_column(region, 'D22', 'mean', 'area')} "
                         "(a run with area_cell = 0?)")
    if estimator not in ("area", "plain"):
        raise ValueError(f"estimator must be 'area', 'plain' or 'auto', got {estimator!r}")

    if ci == "auto":  # the CI whose coverage is nearer nominal in 2D (README, Confidence intervals)
        ci = "simplices"
    if ci not in ("block", "simplices"):
        raise ValueError(f"ci must be 'block' or 'simplices', got {ci!r}")

    def d22(reg: str, stat: str, est: str = estimator) -> Optional[np.ndarray]:
        return _column(c, schema.stat_column(reg, "D22", stat, est))

    def interval(kind: str, est: str = estimator):
        """(lo, hi) of the 95 % CI of `kind` ('block' or 'simplices'), None when not recorded."""
        stat = "block_ci" if kind == "block" else "ci"
        lo_, hi_ = d22(region, f"{stat}_lo", est), d22(region, f"{stat}_hi", est)
        return None if lo_ is None or hi_ is None else (lo_, hi_)

    if ci == "block" and interval("block") is None:
        ci = "simplices"  # a run written before the particle-block errors, or with block_sem='off'
    m = d22(region, "mean")
    lo, hi = interval(ci)
    other = interval("simplices" if ci == "block" else "block")
    plain_m = d22(region, "mean", "plain")
    whole_plain = d22("all", "mean", "plain")
    whole_m = d22("all", "mean") if d22("all", "mean") is not None else whole_plain
    sel = (ea > after) & np.isfinite(bc) & np.isfinite(m)
    out: Dict[str, Any] = {"stats": str(stats_csv), "steps": int(sel.sum()), "estimator": estimator,
                           "after": float(after), "ci": ci}
    out.update(_criteria(bc, m, lo, hi, sel))
    if other is not None:
        inside_other = (bc[sel] >= other[0][sel]) & (bc[sel] <= other[1][sel])
        out["frac_bc_inside_other_ci95"] = float(inside_other.mean()) if sel.any() else float("nan")
    out["whole_median_ratio"] = float(np.median(whole_m[sel] / bc[sel])) if sel.any() else float("nan")
    if estimator == "area":
        plain_ci = interval(ci, "plain") or interval("simplices", "plain")
        out["plain"] = _criteria(bc, plain_m, plain_ci[0], plain_ci[1], sel)
        out["plain"]["whole_median_ratio"] = float(np.median(whole_plain[sel] / bc[sel])) if sel.any() \
            else float("nan")
    rows = []
    for k in np.linspace(0, max(sel.sum() - 1, 0), min(10, int(sel.sum()))).astype(int):
        i = np.flatnonzero(sel)[k]
        rows.append({"axial_strain": float(ea[i]), "D22_bc": float(bc[i]), "middle_mean": float(m[i]),
                     "ci_lo": float(lo[i]), "ci_hi": float(hi[i]), "ratio": float(m[i] / bc[i]),
                     "whole_mean": float(whole_m[i]), "middle_plain_mean": float(plain_m[i])})
    out["table"] = rows
    share = direction_share(c, region=region)
    if share is not None:
        out["direction_share"] = share
    folder = Path(stats_csv).parent
    pers = folder / schema.PERSISTENT_DIR / schema.STATS_NAME
    int_mean = schema.stat_column("all", "int_tr_L", "mean")
    if _column(c, int_mean) is None and pers.exists():
        c = read_csv(pers)  # the integrals live with the persistent simplices
        ea = _column(c, "axial_strain")
        out["eq14_source"] = str(pers)
    integral = _column(c, int_mean)
    if integral is not None:
        ref = _column(c, "ln_area_ratio")
        if ref is None:
            eps_v = _column(c, "volumetric_strain")  # compaction positive: A/A0 = 1 - eps_v
            ref = np.log(1.0 - eps_v) if eps_v is not None else None
        if ref is not None:
            i = int(np.flatnonzero(np.isfinite(integral) & np.isfinite(ref))[-1])
            ci_lo, ci_hi = (_column(c, schema.stat_column("all", "int_tr_L", k)) for k in ("ci_lo", "ci_hi"))
            out["eq14"] = {"axial_strain": float(ea[i]), "mean_int_tr_L": float(integral[i]),
                           "int_tr_L_ci": [float(ci_lo[i]), float(ci_hi[i])], "ln_area_ratio": float(ref[i])}
    pvd = folder / schema.PERSISTENT_DIR / schema.PVD_NAME
    if not pvd.exists():
        pvd = folder / schema.PVD_NAME
    if eq14_region is not None and integral is not None and pvd.exists():
        try:
            out["eq14_region"] = eq14_material_region(pvd, fx=eq14_region[0], fy=eq14_region[1])
        except ValueError as exc:  # a 3D or velocity-only series: say why, keep the rest
            out["eq14_region_error"] = str(exc)
    out["failures"] = verdict(out)
    out["passed"] = not out["failures"]
    return out


def verdict(v: Dict[str, Any]) -> List[str]:
    """The criteria the judged mean D22 fails (empty: the run passes): at least one step after `after`,
    median ratio within 5 % of 1, every step within 10 % or the boundary value inside the simultaneous 95 %
    bounds (`step_criteria`)."""
    if not v["steps"]:
        return ["no output step after the --after axial strain to judge"]
    fails = []
    if not v["median_ok"]:
        fails.append(f"median middle-D22 / D22_bc = {v['median_ratio']:.4f} is not within 5% of 1")
    if not v["each_step_ok"]:
        fails.append(f"{100 * (1 - v['frac_pass_each_step']):.1f}% of the steps are neither within 10% nor "
                     "inside the simultaneous 95% bounds")
    return fails


def format_table(v: Dict[str, Any]) -> str:
    est = "area mean (post-stratified)" if v.get("estimator") == "area" else "plain mean"
    block = v.get("ci") == "block"
    cis = "particle-block 95% CIs (stats.particle_block_sem)" if block else "the simplices' own 95% CIs"
    lines = [
        f"{v['steps']} output steps after {100 * v.get('after', 0.01):g}% axial strain ({v['stats']}), D22 {est}, "
        f"judged with {cis}:",
        f"  median middle-D22 / D22_bc = {v['median_ratio']:.4f} ({'within' if v['median_ok'] else 'NOT within'} 5%)",
        f"  D22_bc inside the step's 95% CI: {100 * v['frac_bc_inside_ci95']:.1f}% of the steps (about 95% when the "
        "CIs are right)",
        f"  steps within 10%: {100 * v['frac_within_10pct']:.1f}%; inside the simultaneous 95% bounds (each CI x "
        f"{v['simultaneous_widening']:.2f}, Sidak over {v['steps']} steps): "
        f"{100 * v['frac_bc_inside_simultaneous']:.1f}%; either: {100 * v['frac_pass_each_step']:.1f}%",
        f"  median CI half-width / |D22_bc|: {100 * v['median_rel_halfwidth_ci95']:.1f}%",
    ]
    if "frac_bc_inside_other_ci95" in v:
        lines.append(f"  D22_bc inside the {'simplices' if block else 'particle-block'} 95% CI instead: "
                     f"{100 * v['frac_bc_inside_other_ci95']:.1f}% of the steps")
    lines += [
        f"  whole-specimen median ratio: {v['whole_median_ratio']:.4f}",
    ]
    if "plain" in v:
        p = v["plain"]
        lines.append(f"  plain mean (the paper's statistic): median ratio {p['median_ratio']:.4f}, within 10%: "
                     f"{100 * p['frac_within_10pct']:.1f}%, inside the 95% CI: {100 * p['frac_bc_inside_ci95']:.1f}%, "
                 "either (simultaneous): "
                     f"{100 * p['frac_pass_each_step']:.1f}%, whole {p['whole_median_ratio']:.4f}")
    lines.append("  axial strain | D22_bc | middle mean [95% CI] | ratio | whole mean | middle plain mean")
    for r in v["table"]:
        lines.append(f"  {r['axial_strain']:.4f} | {r['D22_bc']:.4g} | {r['middle_mean']:.4g} "
                     f"[{r['ci_lo']:.4g}, {r['ci_hi']:.4g}] | {r['ratio']:.3f} | {r['whole_mean']:.4g} | "
                     f"{r['middle_plain_mean']:.4g}")
    if "direction_share" in v:
        b = v["direction_share"]
        lines.append(f"  band (fig. 10), {b['region']} region, {100 * b['strain_range'][0]:.0f}-"
                     f"{100 * b['strain_range'][1]:.0f}% axial strain ({b['steps']} steps): "
                     f"{b['mean_share']:.2f} (sd {b['sd_share']:.2f}) of the gdot_max-weighted shear directions in "
                     f"{b['half']}, the stronger half in {100 * b['frac_steps_leading']:.0f}% of the steps: "
                     + ("one band family dominates" if b["one_band"] else
                        "no single dominant band (an X of conjugate bands gives about 0.5)"))
    if "eq14" in v:
        e = v["eq14"]
        lines.append(f"  eq. 14 at axial strain {e['axial_strain']:.4f}: mean int tr(L) dt = {e['mean_int_tr_L']:.5f} "
                     f"[{e['int_tr_L_ci'][0]:.5f}, {e['int_tr_L_ci'][1]:.5f}] vs ln(A/A0) = {e['ln_area_ratio']:.5f} "
                     "(whole specimen, plain mean)")
    if "eq14_region" in v:
        lines.append(format_eq14(v["eq14_region"]))
    elif "eq14_region_error" in v:
        lines.append(f"  eq. 14 on a material region: not checked ({v['eq14_region_error']})")
    fails = v.get("failures", verdict(v))
    lines.append("validation PASSED (median within 5%, every step within 10% or inside the simultaneous 95% bounds)"
                 if not fails
                 else "validation FAILED: " + "; ".join(fails))
    return "\n".join(lines)


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", help="a run folder with stats.csv holding boundary columns (D22_bc, axial_strain)")
    p.add_argument("--after", type=float, default=0.01, help="only steps after this axial strain (default 0.01)")
    p.add_argument("--region", default="middle")
    p.add_argument("--estimator", choices=["auto", "area", "plain"], default="auto",
                   help="judge the post-stratified area mean or the plain mean (default: area when recorded)")
    p.add_argument("--eq14-region", nargs=2, type=float, default=(0.7, 0.8), metavar=("FX", "FY"),
                   help="material region of the eq. 14 check: the central FX x FY of the first persistent frame "
                        "(default 0.7 0.8: away from the platens' dead zones and the free sides)")
    p.add_argument("--json", default=None, help="also write the numbers to this file")
    p.add_argument("--report-only", action="store_true",
                   help="exit 0 even when a criterion fails (default: exit 1 then, 2 when the run cannot be read)")
    validation3d.add_options(p)


def run(args: argparse.Namespace) -> int:
    if validation3d.is_3d_run(Path(args.run_dir)):  # tetrahedra: every principal rate against the walls
        return validation3d.run(args)
    try:
        v = boundary_validation(find_stats(Path(args.run_dir)), after=args.after, region=args.region,
                                estimator=args.estimator, ci=getattr(args, "ci", "auto"),
                                eq14_region=tuple(args.eq14_region))
    except (OSError, ValueError) as exc:
        print(f"reftri validate: {exc}", file=sys.stderr)
        return 2
    print(format_table(v))
    if args.json:
        Path(args.json).write_text(json.dumps(v, indent=2) + "\n")
    return 0 if v["passed"] or args.report_only else 1
