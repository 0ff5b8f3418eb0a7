"""`reftri validate RUN_DIR`: a biaxial run against its boundary conditions (method.md sec. 6, eq. 14, 17).

Reads the run's stats.csv (statistics and boundary columns) and reports:
- mean D22 of the 'middle' region against the boundary estimate D22_bc = -2 v_bc / H(t), over the output
  steps after `--after` axial strain: median ratio, the fraction of steps within 10 %, inside their 95 %
  confidence interval, and either (the issue's criteria: median within 5 % of 1; each step within 10 % or
  the boundary value inside the interval);
- the whole-specimen mean, which should be smaller in magnitude after localization (paper fig. 8b);
- with persistent simplices, the mean of int tr(L) dt against ln(A/A0) of the specimen (eq. 14), when the
  run recorded `ln_area_ratio` (YADE scene) or `volumetric_strain` (compaction positive: ln(1 - eps_v)).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Dict

import numpy as np

from .io.vtu import read_csv


def find_stats(run_dir: Path) -> Path:
    run_dir = Path(run_dir)
    for cand in (run_dir / "stats.csv", run_dir / "reftri" / "stats.csv"):
        if cand.exists():
            return cand
    raise FileNotFoundError(f"no stats.csv in {run_dir}")


def boundary_validation(stats_csv: Path, *, after: float = 0.01, region: str = "middle") -> Dict[str, Any]:
    """The numbers of the validation table (see the module docstring)."""
    c = read_csv(stats_csv)
    for col in ("axial_strain", "D22_bc", f"{region}_D22_mean"):
        if col not in c:
            raise ValueError(f"{stats_csv}: no column {col!r} (a run without boundary records?)")
    ea = c["axial_strain"]
    bc = c["D22_bc"]
    m = c[f"{region}_D22_mean"]
    lo, hi = c[f"{region}_D22_ci_lo"], c[f"{region}_D22_ci_hi"]
    sel = (ea > after) & np.isfinite(bc) & np.isfinite(m)
    r = m[sel] / bc[sel]
    within = np.abs(r - 1) <= 0.10
    inside = (bc[sel] >= lo[sel]) & (bc[sel] <= hi[sel])
    whole = c["all_D22_mean"][sel] / bc[sel]
    out: Dict[str, Any] = {
        "stats": str(stats_csv),
        "steps": int(sel.sum()),
        "median_ratio": float(np.median(r)) if r.size else float("nan"),
        "frac_within_10pct": float(within.mean()) if r.size else float("nan"),
        "frac_bc_inside_ci95": float(inside.mean()) if r.size else float("nan"),
        "frac_pass_each_step": float((within | inside).mean()) if r.size else float("nan"),
        "whole_median_ratio": float(np.median(whole)) if r.size else float("nan"),
        "median_rel_halfwidth_ci95": float(np.median(0.5 * (hi[sel] - lo[sel]) / np.abs(bc[sel]))) if r.size
        else float("nan"),
    }
    out["median_ok"] = bool(abs(out["median_ratio"] - 1) <= 0.05)
    out["each_step_ok"] = bool(out["frac_pass_each_step"] == 1.0)
    rows = []
    for k in np.linspace(0, max(sel.sum() - 1, 0), min(10, int(sel.sum()))).astype(int):
        i = np.flatnonzero(sel)[k]
        rows.append({"axial_strain": float(ea[i]), "D22_bc": float(bc[i]), "middle_mean": float(m[i]),
                     "ci_lo": float(lo[i]), "ci_hi": float(hi[i]), "ratio": float(m[i] / bc[i]),
                     "whole_mean": float(c["all_D22_mean"][i])})
    out["table"] = rows
    pers = Path(stats_csv).parent / "persistent" / "stats.csv"
    if "all_int_tr_L_mean" not in c and pers.exists():
        c = read_csv(pers)  # the integrals live with the persistent simplices
        ea = c["axial_strain"]
        out["eq14_source"] = str(pers)
    if "all_int_tr_L_mean" in c:
        if "ln_area_ratio" in c:
            ref = c["ln_area_ratio"]
        elif "volumetric_strain" in c:
            ref = np.log(1.0 - c["volumetric_strain"])  # compaction positive: A/A0 = 1 - eps_v
        else:
            ref = None
        if ref is not None:
            i = int(np.flatnonzero(np.isfinite(c["all_int_tr_L_mean"]) & np.isfinite(ref))[-1])
            out["eq14"] = {"axial_strain": float(ea[i]), "mean_int_tr_L": float(c["all_int_tr_L_mean"][i]),
                           "int_tr_L_ci": [float(c["all_int_tr_L_ci_lo"][i]), float(c["all_int_tr_L_ci_hi"][i])],
                           "ln_area_ratio": float(ref[i])}
    return out


def format_table(v: Dict[str, Any]) -> str:
    lines = [
        f"{v['steps']} output steps after 1% axial strain ({v['stats']}):",
        f"  median middle-D22 / D22_bc = {v['median_ratio']:.4f} ({'within' if v['median_ok'] else 'NOT within'} 5%)",
        f"  steps within 10%: {100 * v['frac_within_10pct']:.1f}%; D22_bc inside the 95% CI: "
        f"{100 * v['frac_bc_inside_ci95']:.1f}%; either: {100 * v['frac_pass_each_step']:.1f}%",
        f"  median CI half-width / |D22_bc|: {100 * v['median_rel_halfwidth_ci95']:.1f}%",
        f"  whole-specimen median ratio: {v['whole_median_ratio']:.4f}",
        "  axial strain | D22_bc | middle mean [95% CI] | ratio | whole mean",
    ]
    for r in v["table"]:
        lines.append(f"  {r['axial_strain']:.4f} | {r['D22_bc']:.4g} | {r['middle_mean']:.4g} "
                     f"[{r['ci_lo']:.4g}, {r['ci_hi']:.4g}] | {r['ratio']:.3f} | {r['whole_mean']:.4g}")
    if "eq14" in v:
        e = v["eq14"]
        lines.append(f"  eq. 14 at axial strain {e['axial_strain']:.4f}: mean int tr(L) dt = {e['mean_int_tr_L']:.5f} "
                     f"[{e['int_tr_L_ci'][0]:.5f}, {e['int_tr_L_ci'][1]:.5f}] vs ln(A/A0) = {e['ln_area_ratio']:.5f}")
    return "\n".join(lines)


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", help="a run folder with stats.csv holding boundary columns (D22_bc, axial_strain)")
    p.add_argument("--after", type=float, default=0.01, help="only steps after this axial strain (default 0.01)")
    p.add_argument("--region", default="middle")
    p.add_argument("--json", default=None, help="also write the numbers to this file")


def run(args: argparse.Namespace) -> int:
    try:
        v = boundary_validation(find_stats(Path(args.run_dir)), after=args.after, region=args.region)
    except (OSError, ValueError) as exc:
        print(f"reftri validate: {exc}", file=sys.stderr)
        return 2
    print(format_table(v))
    if args.json:
        Path(args.json).write_text(json.dumps(v, indent=2) + "\n")
    return 0
