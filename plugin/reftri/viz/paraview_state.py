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
- gdot_max in viridis over a robust range: 0 to its 99th percentile (`robust_range`; a few extreme values,
  such as the fast patch at the imperfection of the default 2D run, would otherwise take the whole colour
  map); the range stays fixed over the time steps;
- with a per-particle field (a point array gdot_max: the mean over the simplices incident to each
  particle) the particles are coloured by it; without one the simplices are, translucent, so that
  overlapping simplices blend into the field instead of the last drawn hiding the others;
- 2D: the simplices as cells, the particles as discs (Point Gaussian, scaled by their radius) on top, and
  the fig. 9 segments (cell centres glyphed as lines along shear_direction, length proportional to
  gdot_max), hidden in the screenshot but ready in a saved state;
- 3D: a slice along the band plane `reftri inspect` located (``--plane auto``, from its inspect.json), else
  through the middle across the axis of smallest extent (the cut simplices, or with a point field the
  particles of a slab about it), inside the specimen's outline, seen along the slice normal.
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


def robust_range(values, lo_pct=1.0, hi_pct=99.0):
    """The colour range of a field: (0 or the lo_pct percentile, the hi_pct percentile) of its finite values.

    The full range would let a few extreme values take the whole colour map (on the default 2D run a
    1.9e3 1/s patch at the imperfection, against a band of a few hundred): values above the hi_pct
    percentile take the top colour, like the pyvista figures of `reftri inspect` (99th percentile). A field
    without negative values starts at 0. None when there is no finite value.
    """
    import numpy as np

    a = np.asarray(values, dtype=float).ravel()
    a = a[np.isfinite(a)]
    if a.size == 0:
        return None
    lo = 0.0 if a.min() >= 0 else float(np.percentile(a, lo_pct))
    hi = float(np.percentile(a, hi_pct))
    if not hi > lo:
        hi = float(a.max()) if a.max() > lo else lo + 1.0
    return lo, hi


def _values(source, assoc, name):
    """The values of one array of a pipeline object at the current time (numpy)."""
    from paraview import servermanager as sm
    from vtkmodules.util.numpy_support import vtk_to_numpy

    data = sm.Fetch(source)
    if data.IsA("vtkMultiBlockDataSet"):
        data = data.GetBlock(0)
    arrays = data.GetCellData() if assoc == "CELLS" else data.GetPointData()
    arr = arrays.GetArray(name)
    return None if arr is None else vtk_to_numpy(arr)


def _mean_radius(reader):
    import numpy as np

    r = _values(reader, "POINTS", "radius")
    r = np.asarray(r, dtype=float) if r is not None else np.empty(0)
    r = r[np.isfinite(r) & (r > 0)]
    return float(r.mean()) if r.size else 0.0


#: a ProgrammableFilter: the particles whose centres lie within `half` of the slice plane, with their point arrays
_SLAB_SCRIPT = """
import numpy as np
from vtkmodules.numpy_interface import dataset_adapter as dsa
from vtkmodules.vtkCommonDataModel import vtkCellArray
src = dsa.WrapDataObject(self.GetInputDataObject(0, 0))
x = np.asarray(src.Points)
keep = np.flatnonzero(np.abs((x - np.array({origin!r})) @ np.array({normal!r})) <= {half!r})
out = self.GetPolyDataOutput()
res = dsa.WrapDataObject(out)
res.Points = x[keep]
for name in src.PointData.keys():
    res.PointData.append(np.asarray(src.PointData[name])[keep], name)
verts = vtkCellArray()
for i in range(keep.size):
    verts.InsertNextCell(1)
    verts.InsertCellPoint(i)
out.SetVerts(verts)
"""


#: opacity of the simplices when they are coloured by their own (cell) values: overlapping simplices blend,
#: so a place reads as the mix of the simplices covering it rather than as the one drawn last
CELL_OPACITY = 0.35


def located_plane(run_dir, step=None):
    """The band plane `reftri inspect` located at a step (the last one by default) of a 3D run, as (point,
    normal), from ``inspect.json`` in the run folder's ``inspect/`` or ``figures/``; None without one."""
    for sub in ("inspect", "figures"):
        path = os.path.join(run_dir, sub, "inspect.json")
        if not os.path.exists(path):
            continue
        try:
            with open(path) as fh:
                rows = json.load(fh).get("band") or []
        except (OSError, ValueError):
            continue
        rows = [r for r in rows if r.get("dim") == 3 and r.get("detected") and r.get("normal") and r.get("point")]
        if step is not None:
            rows = [r for r in rows if r.get("step") == step]
        if rows:
            return rows[-1]["point"], rows[-1]["normal"]
    return None


def parse_plane(text, run_dir, step=None):
    """--plane: 'auto' (the located band plane if inspect.json has one, else the middle), 'middle', or
    'X,Y,Z,NX,NY,NZ' (a point and a normal)."""
    if text in (None, "auto"):
        return located_plane(run_dir, step)
    if text == "middle":
        return None
    v = [float(x) for x in str(text).split(",")]
    if len(v) != 6 or not any(v[3:]):
        raise SystemExit(f"paraview_state: --plane needs auto, middle or X,Y,Z,NX,NY,NZ, got {text!r}")
    return v[:3], v[3:]


def load_run(run_dir, step=None, view=None, show_segments=False, plane=None):
    """Build the pipeline and the view for a run folder; returns (view, reader, time).

    gdot_max is coloured over a robust range (`robust_range`, 0 to the 99th percentile). With a per-particle
    field (a point array gdot_max, the mean over the simplices incident to each particle) the particles are
    coloured by it; otherwise the simplices are, translucent (`CELL_OPACITY`) so that overlapping ones blend.
    3D: a slice through `plane` ((point, normal); None: the middle, across the axis of smallest extent),
    inside the specimen's outline, seen along its normal.
    """
    # local names: a ProgrammableFilter runs its script in this (__main__) module's globals and star-imports
    # numpy_interface.algorithms there, whose max/min/abs replace the builtins
    from builtins import abs, max, min  # noqa: A004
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
    ext = [bounds[1] - bounds[0], bounds[3] - bounds[2], bounds[5] - bounds[4]]
    flat = abs(ext[2]) <= 1e-12 * max(1.0, abs(ext[0]))
    cell_names = reader.CellData.keys()
    point_names = reader.PointData.keys()
    point_field = "gdot_max" in point_names  # per-particle means, when the run wrote them
    view.Background = [1.0, 1.0, 1.0]
    try:
        view.UseColorPaletteForBackground = 0
    except AttributeError:
        pass
    view.OrientationAxesVisibility = 0
    ranges = {}

    def colour(display, source, assoc, name, title):
        """Colour a display by an array over its robust range (fixed: time steps do not rescale it)."""
        pvs.ColorBy(display, (assoc, name))
        lut = pvs.GetColorTransferFunction(name)
        lut.ApplyPreset("Viridis (matplotlib)", True)
        lut.NanColor = [0.82, 0.82, 0.82]  # a particle no simplex uses (a rattler): light grey, not red
        rng = robust_range(_values(source, assoc, name))
        if rng is not None:
            lut.AutomaticRescaleRangeMode = "Never"
            lut.RescaleTransferFunction(*rng)
            pvs.GetOpacityTransferFunction(name).RescaleTransferFunction(*rng)
            ranges[name] = rng
        else:
            display.RescaleTransferFunctionToDataRange(True, False)
        display.SetScalarBarVisibility(view, True)
        bar = pvs.GetScalarBar(lut, view)
        bar.Title = title
        bar.ComponentTitle = ""
        bar.TitleColor = [0, 0, 0]
        bar.LabelColor = [0, 0, 0]
        bar.RangeLabelFormat = "%-#6.3g"
        return lut

    def translucent(display, source, assoc, name, away):
        """Overlapping simplices blend in drawing order (random): every layer counts, the top few most. Depth
        peeling would keep only a few layers of these coplanar polygons and let the background through. An
        opaque copy just behind (`away`: a shift away from the camera) gives places one simplex covers
        their full colour instead of a pale one."""
        display.Opacity = CELL_OPACITY
        view.DepthPeeling = 0
        base = pvs.Transform(registrationName="opaque base", Input=source)
        base.Transform = "Transform"
        base.Transform.Translate = list(away)
        bdisp = pvs.Show(base, view)
        bdisp.SetRepresentationType("Surface")
        pvs.ColorBy(bdisp, (assoc, name))  # the same colour map and bar

    def plain(display, rgb):
        display.ColorArrayName = ["POINTS", ""]
        display.AmbientColor = display.DiffuseColor = list(rgb)

    shown = "none"
    if flat:
        cells = pvs.Show(reader, view)
        cells.SetRepresentationType("Surface")
        # the particles, lifted a little towards the camera so that they stay on top of the cells
        particles = pvs.Transform(registrationName="particles", Input=reader)
        particles.Transform = "Transform"
        particles.Transform.Translate = [0.0, 0.0, 1e-3 * max(ext[0], ext[1])]
        pdisp = pvs.Show(particles, view)
        pdisp.SetRepresentationType("Point Gaussian")
        pdisp.ShaderPreset = "Sphere"
        if point_field:
            colour(pdisp, reader, "POINTS", "gdot_max", "gdot_max (1/s), per particle")
            pvs.Hide(reader, view)  # the simplices the particles' values average, kept in the state
            shown = "particles"
        else:
            plain(pdisp, (0.25, 0.25, 0.25))
            if "gdot_max" in cell_names:
                colour(cells, reader, "CELLS", "gdot_max", "gdot_max (1/s), simplices")
                translucent(cells, reader, "CELLS", "gdot_max", [0.0, 0.0, -1e-3 * max(ext[0], ext[1])])
                shown = "cells"
        if "radius" in point_names:
            pdisp.ScaleByArray = 1
            pdisp.SetScaleArray = ["POINTS", "radius"]
            # the whole disc when it carries the field; else 0.4 x radius, the cells visible between the particles
            pdisp.GaussianRadius = 1.0 if point_field else 0.4
            pdisp.ScaleTransferFunction.RescaleTransferFunction(0.0, 1.0)
            pdisp.ScaleTransferFunction.Points = [0.0, 0.0, 0.5, 0.0, 1.0, 1.0, 0.5, 0.0]
        else:
            pdisp.GaussianRadius = 0.002 * max(ext[0], ext[1])
        if "shear_direction" in cell_names and "gdot_max" in cell_names:
            centres = pvs.CellCenters(registrationName="simplex centres", Input=reader)
            seg = pvs.Glyph(registrationName="fig9 segments", Input=centres, GlyphType="Line")
            seg.OrientationArray = ["POINTS", "shear_direction"]
            seg.ScaleArray = ["POINTS", "gdot_max"]
            top = ranges.get("gdot_max", reader.CellData["gdot_max"].GetRange())[1]
            size = 0.05 * max(ext[0], ext[1])
            seg.ScaleFactor = size / top if top > 0 else 1.0
            seg.GlyphMode = "All Points"
            sdisp = pvs.Show(seg, view)
            pvs.ColorBy(sdisp, ("POINTS", "gdot_max"))
            if not show_segments:
                pvs.Hide(seg, view)
        view.InteractionMode = "2D"
        cx, cy = 0.5 * (bounds[0] + bounds[1]), 0.5 * (bounds[2] + bounds[3])
        view.CameraPosition = [cx, cy, 10.0 * max(ext[0], ext[1])]
        view.CameraFocalPoint = [cx, cy, 0.0]
        view.CameraViewUp = [0.0, 1.0, 0.0]
        view.CameraParallelProjection = 1
    else:
        import numpy as np

        if plane is None:  # the middle, across the axis of smallest extent
            across = min(range(3), key=lambda k: ext[k])
            centre = [0.5 * (bounds[2 * k] + bounds[2 * k + 1]) for k in range(3)]
            normal = [1.0 if k == across else 0.0 for k in range(3)]
            where = f"slice {'xyz'[across]} = {centre[across]:.4g}"
        else:
            centre = [float(v) for v in plane[0]]
            normal = list(np.asarray(plane[1], dtype=float) / np.linalg.norm(plane[1]))
            where = ("the located band plane through (" + ", ".join(f"{v:.4g}" for v in centre) + "), normal ("
                     + ", ".join(f"{v:.3f}" for v in normal) + ")")
        cut = pvs.Slice(registrationName="slice", Input=reader)
        cut.SliceType = "Plane"
        cut.SliceType.Origin = centre
        cut.SliceType.Normal = normal
        cdisp = pvs.Show(cut, view)
        cdisp.SetRepresentationType("Surface")
        if point_field:
            # the particles of a slab about the slice, coloured by their own values (as in 2D)
            half = 1.5 * _mean_radius(reader) if "radius" in point_names else 0.02 * max(ext)
            slab = pvs.ProgrammableFilter(registrationName="particles in the slab", Input=reader)
            slab.OutputDataSetType = "vtkPolyData"
            slab.Script = _SLAB_SCRIPT.format(origin=list(centre), normal=list(normal), half=half)
            sdisp = pvs.Show(slab, view)
            sdisp.SetRepresentationType("Point Gaussian")
            sdisp.ShaderPreset = "Sphere"
            colour(sdisp, slab, "POINTS", "gdot_max", "gdot_max (1/s), per particle")
            if "radius" in point_names:
                sdisp.ScaleByArray = 1
                sdisp.SetScaleArray = ["POINTS", "radius"]
                sdisp.GaussianRadius = 1.0
                sdisp.ScaleTransferFunction.RescaleTransferFunction(0.0, 1.0)
                sdisp.ScaleTransferFunction.Points = [0.0, 0.0, 0.5, 0.0, 1.0, 1.0, 0.5, 0.0]
            pvs.ColorBy(cdisp, ("POINTS", "gdot_max"))
            pvs.Hide(cut, view)  # the slice through the simplices, interpolated, kept in the state
            shown = "particles"
            where = "particles within 1.5 radii of " + where
        elif "gdot_max" in cell_names:
            colour(cdisp, cut, "CELLS", "gdot_max", "gdot_max (1/s), simplices")
            translucent(cdisp, cut, "CELLS", "gdot_max", [-1e-3 * max(ext) * n for n in normal])
            shown = "cells"
        outline = pvs.Outline(registrationName="outline", Input=reader)
        odisp = pvs.Show(outline, view)
        plain(odisp, (0.3, 0.3, 0.3))
        centres = pvs.CellCenters(registrationName="simplex centres", Input=reader)
        pvs.Hide(centres, view)  # every simplex centre, ready in a saved state
        n = np.asarray(normal)
        up = None
        for k in sorted(range(3), key=lambda k: -ext[k]):  # the longest axis, projected on the plane, up
            u = np.eye(3)[k] - n[k] * n
            if np.linalg.norm(u) > 0.2:
                up = u / np.linalg.norm(u)
                break
        right = np.cross(up, n)
        corners = np.array([[bounds[i], bounds[2 + j], bounds[4 + k]] for i in (0, 1) for j in (0, 1)
                            for k in (0, 1)]) - np.asarray(centre)
        in_plane = (float(np.ptp(corners @ right)), float(np.ptp(corners @ up)))
        dist = 4.0 * max(ext)
        view.CameraFocalPoint = centre
        view.CameraPosition = [centre[k] + dist * normal[k] for k in range(3)]
        view.CameraViewUp = list(up)
        view.CameraParallelProjection = 1
    for name, rng in ranges.items():  # other displays of the same array (the segments) must not rescale it
        pvs.GetColorTransferFunction(name).RescaleTransferFunction(*rng)
        pvs.GetOpacityTransferFunction(name).RescaleTransferFunction(*rng)
    view.ResetCamera()
    pvs.Render(view)
    # fill the view (the scalar bar sits on the right)
    w, h = (ext[0], ext[1]) if flat else in_plane
    vw, vh = view.ViewSize if view.ViewSize[0] > 0 else (900, 1200)
    view.CameraParallelScale = 0.55 * max(h, 1.25 * w * vh / vw)
    title = pvs.Text(registrationName="title")
    rng = ranges.get("gdot_max")
    what = {"particles": "colour: gdot_max per particle (mean over its simplices; grey: none)",
            "cells": f"colour: gdot_max of the simplices, translucent (opacity {CELL_OPACITY:g}) where they overlap",
            "none": "no gdot_max array"}[shown]
    if rng is not None:
        what += f"; range {rng[0]:.3g} - {rng[1]:.3g} 1/s (99th percentile; above: top colour)"
    title.Text = (f"reftri: {os.path.basename(os.path.abspath(run_dir))}, t = {t:.4g} s"
                  + (f", step {step}" if step is not None else "") + ("" if flat else "; " + where) + "\n" + what)
    tdisp = pvs.Show(title, view)
    tdisp.WindowLocation = "Upper Center"
    tdisp.Color = [0, 0, 0]
    tdisp.FontSize = 13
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
    p.add_argument("--plane", default="auto",
                   help="3D: the slice: auto (the band plane reftri inspect located, from RUN_DIR/inspect/inspect.json "
                        "or figures/inspect.json, else the middle), middle, or X,Y,Z,NX,NY,NZ")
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
        plane = parse_plane(args.plane, args.run_dir, args.step)
        view, reader, t = load_run(args.run_dir, args.step, view=view, show_segments=args.segments, plane=plane)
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
