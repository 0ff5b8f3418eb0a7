"""Open a reftri run folder in ParaView with the useful arrays coloured (a pvpython script).

Usage (offscreen; a ParaView that renders through X only, like Debian's, is re-run
under `xvfb-run -a` automatically when there is no display)::

    pvpython --force-offscreen-rendering paraview_state.py RUN_DIR --screenshot out.png
    pvpython paraview_state.py RUN_DIR --dump-arrays arrays.json        # no rendering needed
    pvpython paraview_state.py RUN_DIR --state reftri.pvsm              # then: paraview --state=reftri.pvsm

From Python: ``reftri.analysis.inspect_run.paraview_script()`` is this file's path and
``reftri.analysis.inspect_run.run_paraview(run_dir, screenshot=...)`` runs it (with xvfb-run when needed).
In the ParaView GUI's Python shell: ``exec(open(PATH).read()); load_run("RUN_DIR")``.

What it sets up (the last step by default, `--step N` for another):
- `reftri.pvd` (the whole time series; a folder without one: its VTU files);
- 2D: the simplices as cells coloured by gdot_max (viridis, scalar bar), the
  particles as points (Point Gaussian, scaled by their radius) on top, and the
  fig. 9 segments (cell centres glyphed as lines along shear_direction, length
  proportional to gdot_max), hidden in the screenshot but ready in a saved state;
- 3D: the cell centres as points coloured by gdot_max and the particles as small points.
`--dump-arrays` writes the names, component counts, first values and sums of every
point and cell array of one step, as ParaView reads them (the test compares them
with pyvista's reading of the same file).

This file is shipped inside the reftri package but is not imported by it: it
needs ParaView's `paraview.simple`, which is imported only when it runs.
"""
import argparse
import glob
import json
import os
import re
import sys


def _series(run_dir):
    """(pvd path or None, list of VTU files) of a run folder (or a .pvd path)."""
    if os.path.isfile(run_dir) and run_dir.endswith(".pvd"):
        return run_dir, []
    pvds = sorted(p for p in glob.glob(os.path.join(run_dir, "*.pvd")) if not os.path.basename(p).startswith("."))
    pref = [p for p in pvds if os.path.basename(p) == "reftri.pvd"]
    vtus = sorted(p for p in glob.glob(os.path.join(run_dir, "*.vtu")) if not os.path.basename(p).startswith("."))
    return (pref or pvds or [None])[0], vtus


def _step_of(path):
    m = re.search(r"_(\d+)\.vtu$", path)
    return int(m.group(1)) if m else None


def _vtu_for_step(run_dir, step):
    """The VTU file of a step (None: the last one) from the PVD or the folder."""
    pvd, vtus = _series(run_dir)
    files = []
    if pvd is not None:
        import xml.etree.ElementTree as ET

        root = ET.parse(pvd).getroot()
        for ds in root.iter("DataSet"):
            f = os.path.join(os.path.dirname(pvd), ds.get("file"))
            if os.path.exists(f):
                files.append(f)
    files = files or vtus
    if not files:
        raise SystemExit(f"paraview_state: no VTU files in {run_dir}")
    if step is None:
        return files[-1]
    for f in files:
        if _step_of(f) == step:
            return f
    raise SystemExit(f"paraview_state: no VTU for step {step} in {run_dir}")


def _array_info(arr, n_head=5):
    import math

    nc = arr.GetNumberOfComponents()
    nt = arr.GetNumberOfTuples()
    head = [list(arr.GetTuple(i)) for i in range(min(n_head, nt))]
    total = 0.0
    finite = 0
    for i in range(nt):
        for v in arr.GetTuple(i):
            if math.isfinite(v):
                total += v
                finite += 1
    return {"components": nc, "tuples": nt, "head": head, "sum": total, "finite": finite,
            "type": arr.GetDataTypeAsString()}


def dump_arrays(vtu_path, out_json):
    """Write what ParaView reads from one VTU: array names, sizes, first tuples, sums."""
    from paraview import servermanager as sm
    from paraview import simple as pvs

    reader = pvs.XMLUnstructuredGridReader(FileName=[vtu_path])
    reader.UpdatePipeline()
    data = sm.Fetch(reader)
    if data.IsA("vtkMultiBlockDataSet"):
        data = data.GetBlock(0)
    pd, cd = data.GetPointData(), data.GetCellData()
    out = {
        "file": os.path.abspath(vtu_path),
        "n_points": data.GetNumberOfPoints(),
        "n_cells": data.GetNumberOfCells(),
        "points_head": [list(data.GetPoint(i)) for i in range(min(5, data.GetNumberOfPoints()))],
        "cell_types": sorted({data.GetCellType(i) for i in range(data.GetNumberOfCells())}),
        "point_arrays": {pd.GetArrayName(i): _array_info(pd.GetArray(i)) for i in range(pd.GetNumberOfArrays())},
        "cell_arrays": {cd.GetArrayName(i): _array_info(cd.GetArray(i)) for i in range(cd.GetNumberOfArrays())},
    }
    with open(out_json, "w") as fh:
        json.dump(out, fh, indent=1)
    return out


def load_run(run_dir, step=None, view=None, show_segments=False):
    """Build the pipeline and the view for a run folder; returns (view, reader, time)."""
    from paraview import simple as pvs

    pvd, vtus = _series(run_dir)
    if pvd is not None:
        reader = pvs.PVDReader(registrationName="reftri", FileName=pvd)
    elif vtus:
        reader = pvs.XMLUnstructuredGridReader(registrationName="reftri", FileName=vtus)
    else:
        raise SystemExit(f"paraview_state: no .pvd or .vtu files in {run_dir}")
    times = list(reader.TimestepValues) if reader.TimestepValues else [0.0]
    t = times[-1]
    if step is not None:
        f = _vtu_for_step(run_dir, step)
        files = []
        if pvd is not None:
            import xml.etree.ElementTree as ET

            root = ET.parse(pvd).getroot()
            entries = [(float(ds.get("timestep")), os.path.join(os.path.dirname(pvd), ds.get("file")))
                       for ds in root.iter("DataSet")]
            files = [tt for tt, ff in entries if os.path.abspath(ff) == os.path.abspath(f)]
        if files:
            t = files[0]
        else:
            t = times[min(vtus.index(f), len(times) - 1)] if f in vtus else t
    view = view or pvs.GetActiveViewOrCreate("RenderView")
    scene = pvs.GetAnimationScene()
    scene.UpdateAnimationUsingDataTimeSteps()
    scene.AnimationTime = t
    reader.UpdatePipeline(t)
    info = reader.GetDataInformation()
    bounds = info.GetBounds()
    flat = abs(bounds[5] - bounds[4]) <= 1e-12 * max(1.0, abs(bounds[1] - bounds[0]))
    cell_names = reader.CellData.keys()
    point_names = reader.PointData.keys()
    view.Background = [1.0, 1.0, 1.0]
    try:
        view.UseColorPaletteForBackground = 0
    except AttributeError:
        pass
    view.OrientationAxesVisibility = 0

    def colour(display, assoc, name, title):
        pvs.ColorBy(display, (assoc, name))
        lut = pvs.GetColorTransferFunction(name)
        lut.ApplyPreset("Viridis (matplotlib)", True)
        display.RescaleTransferFunctionToDataRange(True, False)
        display.SetScalarBarVisibility(view, True)
        bar = pvs.GetScalarBar(lut, view)
        bar.Title = title
        bar.ComponentTitle = ""
        bar.TitleColor = [0, 0, 0]
        bar.LabelColor = [0, 0, 0]
        return lut

    radius = "radius" in point_names
    if flat:
        cells = pvs.Show(reader, view)
        cells.SetRepresentationType("Surface")
        if "gdot_max" in cell_names:
            colour(cells, "CELLS", "gdot_max", "gdot_max (1/s)")
        # the particles, lifted a little towards the camera so that they stay on top of the cells
        particles = pvs.Transform(registrationName="particles", Input=reader)
        particles.Transform = "Transform"
        particles.Transform.Translate = [0.0, 0.0, 1e-3 * max(bounds[1] - bounds[0], bounds[3] - bounds[2])]
        pdisp = pvs.Show(particles, view)
        pdisp.SetRepresentationType("Point Gaussian")
        pvs.ColorBy(pdisp, None)
        pdisp.AmbientColor = pdisp.DiffuseColor = [0.25, 0.25, 0.25]
        pdisp.ShaderPreset = "Sphere"
        if radius:
            pdisp.ScaleByArray = 1
            pdisp.SetScaleArray = ["POINTS", "radius"]
            pdisp.GaussianRadius = 0.4  # 0.4 x radius: the cells stay visible between the particles
            pdisp.ScaleTransferFunction.RescaleTransferFunction(0.0, 1.0)
            pdisp.ScaleTransferFunction.Points = [0.0, 0.0, 0.5, 0.0, 1.0, 1.0, 0.5, 0.0]
        else:
            pdisp.GaussianRadius = 0.002 * max(bounds[1] - bounds[0], bounds[3] - bounds[2])
        if "shear_direction" in cell_names and "gdot_max" in cell_names:
            centres = pvs.CellCenters(registrationName="simplex centres", Input=reader)
            seg = pvs.Glyph(registrationName="fig9 segments", Input=centres, GlyphType="Line")
            seg.OrientationArray = ["POINTS", "shear_direction"]
            seg.ScaleArray = ["POINTS", "gdot_max"]
            rng = reader.CellData["gdot_max"].GetRange()
            size = 0.05 * max(bounds[1] - bounds[0], bounds[3] - bounds[2])
            seg.ScaleFactor = size / rng[1] if rng[1] > 0 else 1.0
            seg.GlyphMode = "All Points"
            sdisp = pvs.Show(seg, view)
            pvs.ColorBy(sdisp, ("POINTS", "gdot_max"))
            if not show_segments:
                pvs.Hide(seg, view)
        view.InteractionMode = "2D"
        cx, cy = 0.5 * (bounds[0] + bounds[1]), 0.5 * (bounds[2] + bounds[3])
        view.CameraPosition = [cx, cy, 10.0 * max(bounds[1] - bounds[0], bounds[3] - bounds[2])]
        view.CameraFocalPoint = [cx, cy, 0.0]
        view.CameraViewUp = [0.0, 1.0, 0.0]
        view.CameraParallelProjection = 1
    else:
        centres = pvs.CellCenters(registrationName="simplex centres", Input=reader)
        cdisp = pvs.Show(centres, view)
        cdisp.SetRepresentationType("Points")
        cdisp.PointSize = 4
        cdisp.RenderPointsAsSpheres = 1
        if "gdot_max" in cell_names:
            colour(cdisp, "POINTS", "gdot_max", "gdot_max (1/s)")
        particles = pvs.PassArrays(registrationName="particles", Input=reader)
        pdisp = pvs.Show(particles, view)
        pdisp.SetRepresentationType("Point Gaussian")
        pvs.ColorBy(pdisp, None)
        pdisp.AmbientColor = pdisp.DiffuseColor = [0.6, 0.6, 0.6]
        pdisp.GaussianRadius = 0.003 * max(bounds[1] - bounds[0], bounds[3] - bounds[2], bounds[5] - bounds[4])
        pdisp.Opacity = 0.5
        view.CameraPosition = [bounds[1] * 3, -bounds[3] * 3, bounds[5] * 2]
    view.ResetCamera()
    pvs.Render(view)
    if flat:  # fill the view (the scalar bar sits on the right)
        w, h = bounds[1] - bounds[0], bounds[3] - bounds[2]
        vw, vh = view.ViewSize if view.ViewSize[0] > 0 else (900, 1200)
        view.CameraParallelScale = 0.55 * max(h, 1.25 * w * vh / vw)
    title = pvs.Text(registrationName="title")
    title.Text = f"reftri: {os.path.basename(os.path.abspath(run_dir))}, t = {t:.4g} s" + (
        f", step {step}" if step is not None else "")
    tdisp = pvs.Show(title, view)
    tdisp.WindowLocation = "Upper Center"
    tdisp.Color = [0, 0, 0]
    tdisp.FontSize = 18
    pvs.SetActiveSource(reader)
    return view, reader, t


def _ensure_display(argv=None):
    """Rendering without an X display: fine where ParaView is built with EGL or OSMesa; Debian's ParaView
    is X only (it crashes even with --force-offscreen-rendering), so re-run this script under
    `xvfb-run -a` when that is installed, or stop with a clear message."""
    import shutil

    if not sys.platform.startswith("linux") or os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return
    from vtkmodules.vtkRenderingCore import vtkRenderWindow
    import vtkmodules.vtkRenderingOpenGL2  # noqa: F401  (registers the OpenGL render windows)

    if vtkRenderWindow().GetClassName() != "vtkXOpenGLRenderWindow":
        return  # EGL / OSMesa: renders headless
    xvfb = shutil.which("xvfb-run")
    pvpython = shutil.which("pvpython") or shutil.which("pvbatch")
    if xvfb and pvpython and not os.environ.get("REFTRI_PV_XVFB"):
        os.environ["REFTRI_PV_XVFB"] = "1"
        sys.stdout.flush()
        os.execv(xvfb, [xvfb, "-a", pvpython, "--force-offscreen-rendering", os.path.abspath(__file__),
                        *(sys.argv[1:] if argv is None else list(argv))])
    raise SystemExit("paraview_state: this ParaView renders through X only and there is no display; "
                     "install xvfb (apt-get install xvfb) or run under xvfb-run -a")


def main(argv=None):
    p = argparse.ArgumentParser(description="Open a reftri run folder in ParaView (pvpython).")
    p.add_argument("run_dir", help="run folder (or its .pvd)")
    p.add_argument("--screenshot", help="save a PNG of the view")
    p.add_argument("--size", type=int, nargs=2, default=(900, 1200), metavar=("W", "H"))
    p.add_argument("--state", help="save a ParaView state file (.pvsm) to open in the GUI")
    p.add_argument("--dump-arrays", help="write the arrays ParaView reads from one step as JSON")
    p.add_argument("--step", type=int, help="the step (default: the last)")
    p.add_argument("--segments", action="store_true", help="show the fig. 9 segments in the screenshot")
    args = p.parse_args(argv)
    if not (args.screenshot or args.state or args.dump_arrays):
        p.error("nothing to do: give --screenshot, --state and/or --dump-arrays")
    if args.dump_arrays:
        dump_arrays(_vtu_for_step(args.run_dir, args.step), args.dump_arrays)
        print(f"paraview_state: arrays written to {args.dump_arrays}")
    if args.screenshot or args.state:
        _ensure_display(argv)
        from paraview import simple as pvs

        view = pvs.GetActiveViewOrCreate("RenderView")
        view.ViewSize = list(args.size)
        view, reader, t = load_run(args.run_dir, args.step, view=view, show_segments=args.segments)
        if args.state:
            pvs.SaveState(args.state)
            print(f"paraview_state: state written to {args.state}")
        if args.screenshot:
            pvs.Render(view)
            pvs.SaveScreenshot(args.screenshot, view, ImageResolution=list(args.size))
            print(f"paraview_state: screenshot written to {args.screenshot}")
    return 0


if __name__ == "__main__":
    # sys.exit on success would make pvpython 5.11 crash while tearing down (exit status 139)
    _rc = main()
    if _rc:
        sys.exit(_rc)
