"""`reftri inspect RUN_DIR`: the paper's figures, and the band, from any run folder.

Reads the VTU/PVD series, ``stats.csv`` and ``summary.json`` that `reftri.Tracker`
writes (YADE or LIGGGHTS, 2D or 3D, finished, still running, or damaged) and
writes PNG figures, ``index.html``, ``inspect.json`` and ``band.csv`` to
``RUN_DIR/inspect/`` (or ``--out``), offscreen:

- fig. 6  ``fig06_response.png``: stress ratio and volumetric strain against axial strain, states marked;
- fig. 8b ``fig08b_D22.png``: mean, standard deviation and confidence interval of D22 against
  time, whole specimen and middle portion, with the boundary estimate -2 v_bc / H(t) (eq. 17);
- fig. 9  ``fig09_segments.png`` (matplotlib) and ``fig09_pyvista_<step>.png``: a segment per
  simplex along the shear flow direction, length proportional to gdot_max, over the particles;
- fig. 10 ``fig10_directions.png``: direction histograms, unweighted and gdot_max-weighted,
  weighted means on [0, 90) and [90, 180) deg marked;
- fig. 11 ``fig11_mask.png``: mean and standard deviation of gdot_max inside a mask polygon
  attached to particles (``--mask-ids``, or drawn around the middle of the final band);
- fig. 13 ``fig13_size_effect.png``: mean and standard deviation of D22 against simplex edge
  length (and Delaunay), recomputed from the particles stored in the VTU, at two states;
- fig. 14 ``fig14_D22_symbols.png``: D22 symbol maps for the run's simplices and Delaunay;
- the band: ``band_evolution.png`` (orientation, thickness, number of parallel bands against
  axial strain) and ``band_profiles.png`` (the gdot_max profiles across it); see `reftri.analysis.band`;
  3D runs also get the band as a plane (dip and azimuth about the loading axis, position, thickness,
  bootstrap intervals) and ``band3d_slices.png``, ``band3d_stereonet.png``, ``band3d_D.png``
  (`reftri.analysis.figures3d`); ``--paraview`` slices a 3D run along the located plane.

Python: ``reftri.analysis.inspect_run.inspect_run(run_dir)`` does the same and returns an
`InspectResult` whose ``data`` holds the arrays every figure plotted.
``make_demo_run(out)`` writes a small synthetic biaxial-like run (a band at 55 deg
nucleating from parallel bands) to try it on. `run_paraview` runs the ParaView
script shipped with the package (``paraview_state.py``, see `paraview_script`).

How it is built: `reftri.analysis.rundata` reads the folder (through `reftri.io.schema`);
`reftri.analysis.figure_registry` lists the figures (name -> what it needs -> the function
that draws it, `reftri.analysis.figures`); `reftri.analysis.series_pass` reads the series
once for what the chosen figures need; `reftri.analysis.inspect_report` writes the index,
``inspect.json`` and ``band.csv``.

The series in pyvista, three lines (load the PVD, last step, plot gdot_max)::

    import pyvista as pv
    reader = pv.get_reader("RUN_DIR/reftri.pvd"); reader.set_active_time_point(len(reader.time_values) - 1)
    reader.read()[0].plot(scalars="gdot_max", cpos="xy", cmap="viridis", show_edges=False)

This module imports neither pyvista, vtk nor matplotlib at import time.
"""

from __future__ import annotations

import argparse
import re
import sys
import time as _time
import traceback
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence

import numpy as np

from reftri.analysis.demo import make_demo_run
from reftri.analysis.figure_registry import FIGURES, REGISTRY, Context, FigureSpec, InspectOptions, chosen, series_needs
from reftri.analysis.inspect_report import (InspectResult, band_rows, write_band_csv, write_index,
                                            write_inspect_json)
from reftri.analysis.rundata import Entry, Missing, RunData, Snapshot, read_snapshot, read_stats
from reftri.analysis.series_pass import scan_series
from reftri.viz.offscreen import paraview_command, paraview_script, pyvista_available, run_paraview

__all__ = [
    "make_demo_run", "RunData", "Snapshot", "Entry", "Missing", "InspectResult", "InspectOptions", "inspect_run",
    "choose_states", "read_snapshot", "read_stats", "paraview_script", "paraview_command", "run_paraview",
    "pyvista_available", "configure_parser", "run", "FIGURES", "REGISTRY",
]


# =============================================================================== choosing the states
def choose_states(run: RunData, *, n: int = 6, steps: Optional[Sequence[int]] = None,
                  strains: Optional[Sequence[float]] = None) -> List[int]:
    """Indices into run.entries of the states to show: given steps (nearest), given axial strains
    (nearest), or `n` evenly spaced steps from the first to the last."""
    E = run.entries
    if not E:
        return []
    if steps:
        st = np.array([e.step for e in E])
        idx = [int(np.argmin(np.abs(st - s))) for s in steps]
    elif strains:
        eps = np.array([run.value("axial_strain", e) for e in E])
        if not np.isfinite(eps).any():
            run.problems.append("--strains given but there is no axial_strain column: states evenly spaced instead")
            return choose_states(run, n=n)
        ok = np.isfinite(eps)
        idx = []
        for s in strains:
            dist = np.where(ok, np.abs(eps - s), np.inf)
            idx.append(int(np.argmin(dist)))
    else:
        idx = np.round(np.linspace(0, len(E) - 1, min(n, len(E)))).astype(int).tolist()
    out: List[int] = []
    for i in idx:
        if i not in out:
            out.append(i)
    return sorted(out)



# =============================================================================== the inspection
class _Attempts:
    """Run one figure (or one step of one) and report instead of raising: a `Missing` is a skipped figure,
    any other exception a failed one, its traceback kept for inspect.log."""

    def __init__(self, run: RunData):
        self.run = run
        self.log: List[str] = []

    def __call__(self, name: str, fn: Callable[[], Any]):
        try:
            return fn()
        except Missing as exc:
            self.run.problems.append(f"{name} skipped: {exc}")
        except Exception as exc:  # report and go on; details in inspect.log
            self.run.problems.append(f"{name} failed ({type(exc).__name__}: {str(exc)[:200]}); see inspect.log")
            self.log.append(f"--- {name}\n{traceback.format_exc()}")
        return None


def _state_labels(run: RunData, sel: Sequence[int]) -> Dict[int, str]:
    from reftri.analysis.figures import state_label

    return {i: state_label(run, run.entries[i], k + 1) for k, i in enumerate(sel)}


def _draw(specs: Sequence[FigureSpec], ctx: Context, res: InspectResult) -> None:
    """Draw the figures in registry order; each adds its files and the arrays it plotted."""
    for spec in specs:
        r = ctx.attempt(spec.label, lambda: spec.draw(ctx))
        if r is None:
            continue
        paths = r.pop("_paths", [])
        res.figures.setdefault(spec.key, []).extend(paths)
        if r:
            res.data[spec.key] = r


def inspect_run(
    run_dir,
    out=None,
    *,
    states: Optional[Sequence[int]] = None,
    strains: Optional[Sequence[float]] = None,
    n_states: int = 6,
    mask_ids: Optional[Sequence[int]] = None,
    region=None,
    edge_diameters: Sequence[float] = (2.0, 4.0, 8.0, 16.0),
    count: int = 2000,
    n_boot: int = 20,
    only: Optional[Sequence[str]] = None,
    use_pyvista: bool = True,
    paraview: bool = False,
    progress: bool = True,
    seed: int = 0,
    dpi: int = 110,
    log: Optional[Callable[[str], None]] = None,
) -> InspectResult:
    """Make the figures of a run folder (see the module docstring). Never raises for bad data.

    states: step numbers to show (nearest available); strains: axial strains instead;
    n_states: how many evenly spaced states otherwise. mask_ids: particle ids of the
    fig. 11 mask polygon (default: drawn around the middle of the last step's band).
    region: a Box/Polygon overriding the 'middle' region. edge_diameters: fig. 13 edge
    lengths in mean diameters; count: simplices per size. n_boot: bootstrap resamples
    of the band locator. only: subset of FIGURES. log: unused (kept for callers that pass it;
    the messages are in the result's `problems` and `info`).
    """
    options = InspectOptions(states=states, strains=strains, n_states=n_states, mask_ids=mask_ids, region=region,
                             edge_diameters=edge_diameters, count=count, n_boot=n_boot, only=only,
                             use_pyvista=use_pyvista, paraview=paraview, progress=progress, seed=seed, dpi=dpi)
    t_start = _time.time()
    run = RunData(run_dir, region=region)
    out = Path(out) if out is not None else run.root / "inspect"
    res = InspectResult(out=out, problems=run.problems, info=run.info)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        run.problems.append(f"cannot create {out}: {exc}")
        return res
    unknown = set(only or ()) - set(FIGURES)
    if unknown:
        run.problems.append(f"unknown figure name(s) {sorted(unknown)}; known: {', '.join(FIGURES)}")
    specs = chosen(options)
    attempt = _Attempts(run)
    sel = choose_states(run, n=n_states, steps=states, strains=strains)
    ctx = Context(run=run, out=out, options=options, sel=sel, labels=_state_labels(run, sel), attempt=attempt)
    ctx.series = scan_series(run, series_needs(specs), sel, mask_ids=mask_ids, n_boot=n_boot, seed=seed,
                             progress=progress, attempt=attempt)
    _draw(specs, ctx, res)
    _finish(res, ctx, specs, attempt, t_start)
    return res


def _finish(res: InspectResult, ctx: Context, specs: Sequence[FigureSpec], attempt: _Attempts,
            t_start: float) -> None:
    """The band table, inspect.json, inspect.log and index.html."""
    run, out = ctx.run, res.out
    if any(s.key == "band" for s in specs) and ctx.series.bands:
        res.bands = band_rows(run, ctx.series.bands)
        write_band_csv(out / "band.csv", res.bands)
    res.data["states"] = [{"index": i, "step": run.entries[i].step, "time": run.entries[i].time,
                           "axial_strain": run.value("axial_strain", run.entries[i]), "label": ctx.labels[i]}
                          for i in ctx.sel]
    res.data["mask_ids"] = ctx.series.mask
    if attempt.log:
        (out / "inspect.log").write_text("\n".join(attempt.log))
    write_inspect_json(out / "inspect.json", res, run, ctx.series.mask_source, _time.time() - t_start)
    res.index = write_index(res, run, ctx.series.mask_source)


def _parse_floats(text: Optional[str]) -> Optional[List[float]]:
    if text is None or str(text).strip() == "":
        return None
    return [float(v) for v in re.split(r"[,\s]+", str(text).strip()) if v]


def _parse_ints(text: Optional[str]) -> Optional[List[int]]:
    if text is None or str(text).strip() == "":
        return None
    return [int(float(v)) for v in re.split(r"[,\s]+", str(text).strip()) if v]



# =============================================================================== command line
def configure_parser(p: argparse.ArgumentParser) -> None:
    p.description = ("Make the paper's figures (6, 8b, 9, 10, 11, 13, 14) and the band tracking from a run "
                     "folder (VTU/PVD series, stats.csv, summary.json), offscreen, as PNG files and index.html.")
    p.add_argument("run_dir", metavar="RUN_DIR", help="run folder (or its .pvd file)")
    p.add_argument("--out", help="output folder (default RUN_DIR/inspect)")
    p.add_argument("--demo", action="store_true", help="first write a small synthetic run into RUN_DIR")
    p.add_argument("--states", help="step numbers of the states to show, comma separated (nearest available)")
    p.add_argument("--strains", help="axial strains of the states to show instead, e.g. -0.01,-0.05,-0.1")
    p.add_argument("--n-states", type=int, default=6, help="number of evenly spaced states (default 6)")
    p.add_argument("--mask-ids", help="particle ids of the fig. 11 mask polygon vertices, in order "
                                      "(default: drawn around the middle of the final band)")
    p.add_argument("--region", help="middle region x0,y0,x1,y1 (default: the run's 'middle' region)")
    p.add_argument("--edge-diameters", default="2,4,8,16",
                   help="fig. 13 edge lengths in mean diameters (default 2,4,8,16)")
    p.add_argument("--count", type=int, default=2000, help="fig. 13 simplices per size (default 2000)")
    p.add_argument("--boot", type=int, default=20, help="bootstrap resamples for the band (default 20)")
    p.add_argument("--only", help=f"comma separated subset of: {', '.join(FIGURES)}")
    p.add_argument("--no-pyvista", action="store_true", help="skip the pyvista renders (matplotlib only)")
    p.add_argument("--paraview", action="store_true", help="also take a ParaView screenshot (needs pvpython)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--dpi", type=int, default=110)
    p.add_argument("--seed", type=int, default=0)


def run(args: argparse.Namespace) -> int:
    try:
        states = _parse_ints(args.states)
        strains = _parse_floats(args.strains)
        mask_ids = _parse_ints(args.mask_ids)
        edges = _parse_floats(args.edge_diameters) or [2.0, 4.0, 8.0, 16.0]
        region = None
        if args.region:
            from reftri.core.regions import Box

            v = _parse_floats(args.region)
            if v is None or len(v) not in (4, 6):
                raise ValueError("--region needs x0,y0,x1,y1 (or x0,y0,z0,x1,y1,z1)")
            h = len(v) // 2
            region = Box(tuple(v[:h]), tuple(v[h:]))
        only = [s.strip() for s in args.only.split(",")] if args.only else None
    except ValueError as exc:
        print(f"reftri inspect: {exc}", file=sys.stderr)
        return 2
    run_dir = Path(args.run_dir)
    if args.demo:
        print(f"writing a demo run to {run_dir} ...")
        make_demo_run(run_dir, progress=not args.no_progress)
    if not run_dir.exists():
        print(f"reftri inspect: {run_dir} does not exist", file=sys.stderr)
        return 1
    res = inspect_run(run_dir, args.out, states=states, strains=strains, n_states=args.n_states,
                      mask_ids=mask_ids, region=region, edge_diameters=edges, count=args.count, n_boot=args.boot,
                      only=only, use_pyvista=not args.no_pyvista, paraview=args.paraview,
                      progress=not args.no_progress, seed=args.seed, dpi=args.dpi)
    for p in res.info:
        print(f"  info: {p}")
    for p in res.problems:
        print(f"  note: {p}")
    files = res.all_files()
    for p in files:
        print(f"  {p}")
    if res.bands:
        r = res.bands[-1]
        if r["detected"]:
            kind = "dominant band" if r["dominant"] else "strongest of competing bands"
            print(f"{kind} at step {r['step']}: normal {r['angle_deg']:.1f} ± {r['angle_std']:.1f} deg "
                  f"(trace {r['trace_deg']:.1f} deg), thickness {r['thickness_d']:.1f} ± "
                  f"{r['thickness_d_std']:.1f} mean diameters")
            if r.get("dim") == 3:
                print(f"  the plane: normal ({', '.join(f'{v:.3f}' for v in r['normal'])}), dip {r['dip_deg']:.1f} deg "
                      f"[{r['dip_ci_lo']:.1f}, {r['dip_ci_hi']:.1f}] towards azimuth {r['azimuth_deg']:.0f} deg "
                      f"[{r['azimuth_ci_lo']:.0f}, {r['azimuth_ci_hi']:.0f}] ({'xyz'[r['vertical_axis']]} up), "
                      f"through ({', '.join(f'{v:.4g}' for v in r['point'])}), 95 % bootstrap intervals")
        else:
            print(f"no band at the last step ({r['step']})")
    if res.index is not None:
        print(f"reftri inspect: {len(files)} figures; open {res.index}")
    return 0 if files else 1
