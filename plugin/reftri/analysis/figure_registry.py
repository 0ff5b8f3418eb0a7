"""The figures of `reftri inspect` as a registry: name -> what it needs -> the function that draws it.

Each `FigureSpec` names its output (`key`, the `--only` name that selects it), what it needs (``stats``:
stats.csv; from the series, see `reftri.analysis.series_pass`: ``states``, ``bands``, ``mask``), a caption
for index.html, and `draw(ctx)`, which returns the plotted arrays with the files under ``"_paths"`` (or
None when there is nothing to draw, e.g. no state could be read). `inspect_run` reads the series once for the
union of the chosen figures' needs and then draws them in registry order.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, FrozenSet, List, Optional, Sequence, Tuple

from reftri.analysis.rundata import Missing, RunData
from reftri.analysis.series_pass import SeriesProducts


@dataclass
class InspectOptions:
    """The options of `inspect_run` (see its docstring)."""

    states: Optional[Sequence[int]] = None
    strains: Optional[Sequence[float]] = None
    n_states: int = 6
    mask_ids: Optional[Sequence[int]] = None
    region: Any = None
    edge_diameters: Sequence[float] = (2.0, 4.0, 8.0, 16.0)
    count: int = 2000
    n_boot: int = 20
    only: Optional[Sequence[str]] = None
    use_pyvista: bool = True
    paraview: bool = False
    progress: bool = True
    seed: int = 0
    dpi: int = 110


@dataclass
class Context:
    """What a figure's `draw` gets: the run, the options, the chosen states and what the pass collected."""

    run: RunData
    out: Path
    options: InspectOptions
    sel: List[int]  #: indices into run.entries of the chosen states
    labels: Dict[int, str]  #: state labels by index
    series: SeriesProducts = field(default_factory=SeriesProducts)
    attempt: Callable[[str, Callable[[], Any]], Any] = lambda label, fn: fn()

    @property
    def dpi(self) -> int:
        return self.options.dpi

    @property
    def shown(self) -> List[int]:
        return self.series.shown(self.sel)

    @property
    def two(self) -> List[int]:
        """The two states of figs. 13 and 14: the second of the shown states (the first if fewer than 3), the last."""
        shown = self.shown
        two = [shown[1] if len(shown) >= 3 else shown[0], shown[-1]] if shown else []
        return list(dict.fromkeys(two))


@dataclass(frozen=True)
class FigureSpec:
    """One figure of the registry."""

    key: str  #: output name (res.figures key)
    selector: str  #: the --only name that selects it
    label: str  #: how messages name it ("fig. 9")
    needs: FrozenSet[str]
    draw: Callable[[Context], Optional[Dict[str, Any]]]
    caption: str
    enabled: Callable[[InspectOptions], bool] = lambda options: True


# ----------------------------------------------------------------------------- the draw functions
def _fig6(ctx: Context):
    from reftri.analysis import figures as F

    return F.fig6_response(ctx.run, ctx.sel, ctx.out / "fig06_response.png", dpi=ctx.dpi)


def _fig8b(ctx: Context):
    from reftri.analysis import figures as F

    return F.fig8b_d22(ctx.run, ctx.out / "fig08b_D22.png", dpi=ctx.dpi)


def _fig9(ctx: Context):
    from reftri.analysis import figures as F

    shown = ctx.shown
    if not shown:
        return None
    s = ctx.series
    return F.fig9_segments(ctx.run, [s.snaps[i] for i in shown], [ctx.labels[i] for i in shown],
                           ctx.out / "fig09_segments.png", bands=[s.bands.get(i) for i in shown], mask_ids=s.mask,
                           dpi=ctx.dpi)


def _fig9_pyvista(ctx: Context):
    from reftri.analysis import figures as F
    from reftri.viz.offscreen import pyvista_available

    shown = ctx.shown
    if not shown:
        return None
    ok, why = pyvista_available()
    if not ok:
        raise Missing(why)
    paths = []
    for i in shown:
        snap = ctx.series.snaps[i]
        p = ctx.attempt(f"fig. 9 (pyvista) at step {snap.step}", lambda: F.fig9_pyvista(
            snap, ctx.labels[i], ctx.out / f"fig09_pyvista_{snap.step:09d}.png", edge_length=ctx.run.edge_length(),
            mask_ids=ctx.series.mask))
        if p is not None:
            paths.append(p)
    return {"_paths": paths} if paths else None


def _fig10(ctx: Context):
    from reftri.analysis import figures as F

    shown = ctx.shown
    if not shown:
        return None
    return F.fig10_directions(ctx.run, [ctx.series.snaps[i] for i in shown], [ctx.labels[i] for i in shown],
                              ctx.out / "fig10_directions.png", dpi=ctx.dpi)


def _fig11(ctx: Context):
    from reftri.analysis import figures as F

    s = ctx.series
    if s.mask is None:
        ctx.run.note("fig. 11 skipped: no mask (give --mask-ids)")
        return None
    if not s.mask_rows:
        return None
    return F.fig11_mask(ctx.run, s.mask_rows, s.mask, s.mask_source, ctx.out / "fig11_mask.png", dpi=ctx.dpi)


def _fig13(ctx: Context):
    from reftri.analysis import figures as F

    two = ctx.two
    if not two:
        return None
    o = ctx.options
    return F.fig13_size_effect(ctx.run, [ctx.series.snaps[i] for i in two], [ctx.labels[i] for i in two],
                               ctx.out / "fig13_size_effect.png", edge_diameters=o.edge_diameters, count=o.count,
                               seed=o.seed, dpi=ctx.dpi)


def _fig14(ctx: Context):
    from reftri.analysis import figures as F

    two = ctx.two
    if not two:
        return None
    return F.fig14_symbols(ctx.run, ctx.series.snaps[two[0]], ctx.labels[two[0]], ctx.out / "fig14_D22_symbols.png",
                           dpi=ctx.dpi)


def _band(ctx: Context):
    from reftri.analysis import figures as F

    bands = ctx.series.bands
    if not bands:
        return None
    return F.fig_band(ctx.run, bands, {i: ctx.labels[i] for i in ctx.shown}, ctx.out, dpi=ctx.dpi)


def _band3d(ctx: Context):
    """3D: the band plane (slices along and across), the stereonet of normals, mean D (`figures3d`)."""
    import numpy as np

    from reftri.analysis import figures3d as F3

    s, shown = ctx.series, ctx.shown
    if not shown or s.snaps[shown[0]].dim != 3:
        return None  # a 2D run: the band figures say it all
    vertical = s.vertical if s.vertical is not None else int(np.argmax(np.ptp(s.snaps[shown[-1]].x, axis=0)))
    with_band = [i for i in shown if s.bands.get(i) is not None and s.bands[i].detected]
    out: Dict[str, Any] = {"vertical": vertical, "_paths": []}
    parts = []
    if with_band:
        j = with_band[-1]
        parts.append(("slices", lambda: F3.fig_band3d_slices(
            ctx.run, s.snaps[j], s.bands[j], ctx.labels[j], vertical, ctx.out / "band3d_slices.png", dpi=ctx.dpi)))
        last3 = with_band[-3:]
        region = ctx.run.regions.get("middle") if ctx.run.stat_region == "middle" else None
        parts.append(("stereonet", lambda: F3.fig_band3d_stereonet(
            ctx.run, [(s.snaps[i], s.bands[i]) for i in last3], [ctx.labels[i] for i in last3], vertical,
            ctx.out / "band3d_stereonet.png", region=region if hasattr(region, "contains") else None,
            dpi=ctx.dpi)))
    else:
        ctx.run.note("3D band figures: no chosen state has a located band (slices and stereonet skipped)")
    parts.append(("mean_D", lambda: F3.fig_mean_D(ctx.run, s.mean_D, ctx.out / "band3d_D.png", dpi=ctx.dpi)))
    for name, fn in parts:
        r = ctx.attempt(f"3D band figures ({name})", fn)
        if r is not None:
            out["_paths"].extend(r.pop("_paths", []))
            out[name] = r
    return out if out["_paths"] else None


def _paraview(ctx: Context):
    """pvpython on the run folder: a screenshot of the last step (`reftri.viz.paraview_state`); a 3D run is
    sliced along the band located at its last step."""
    from reftri.viz.offscreen import run_paraview

    shot = ctx.out / "paraview.png"
    extra: List[str] = []
    bands = ctx.series.bands
    if bands:  # 3D: slice along the band located at the last step (paraview_state --plane)
        b = bands[max(bands)]
        if b.dim == 3 and b.detected:
            extra = ["--plane", ",".join(f"{v:.9g}" for v in list(b.point) + list(b.normal))]
    try:
        cp = run_paraview(ctx.run.root, screenshot=shot, extra=extra)
        if cp.returncode != 0:  # once more: xvfb-run -a can race with another X server starting
            cp = run_paraview(ctx.run.root, screenshot=shot, extra=extra)
    except Exception as exc:
        ctx.run.problems.append(f"ParaView screenshot failed: {exc}")
        return None
    if cp.returncode == 0 and shot.exists():
        return {"_paths": [shot]}
    ctx.run.problems.append(f"ParaView screenshot failed (exit {cp.returncode}): "
                            + (cp.stderr or cp.stdout or "")[-300:].strip())
    return None


_BAND_CAPTION = (
    "The band (beyond the paper): orientation (normal angle, theta convention) and thickness against axial strain, "
    "with bootstrap standard deviations; the number of parallel bands shows nucleation. Red: one "
    "dominant band; orange: the strongest of competing bands (e.g. a crossed X); grey: no band. "
    "Profiles: mean gdot_max across the band at the chosen states (FWHM shaded).")

#: the figures in the order they are drawn and shown
REGISTRY: Tuple[FigureSpec, ...] = (
    FigureSpec("fig6", "fig6", "fig. 6", frozenset({"stats"}), _fig6,
               "Fig. 6: stress ratio and volumetric strain against axial strain; the chosen states are numbered."),
    FigureSpec("fig8b", "fig8b", "fig. 8b", frozenset({"stats"}), _fig8b,
               "Fig. 8b: mean (with its confidence interval) and standard deviation of D22 over the simplices, "
               "whole specimen and middle portion, with the boundary estimate -2 v_bc/H(t) (eq. 17)."),
    FigureSpec("fig9", "fig9", "fig. 9", frozenset({"states", "bands"}), _fig9,
               "Fig. 9: a segment at each simplex centre along the shear flow direction, length proportional "
               "to gdot_max (scale per state), over the particles; dashed: the located band, blue: the mask."),
    FigureSpec("fig9_pyvista", "fig9", "fig. 9 (pyvista)", frozenset({"states"}), _fig9_pyvista,
               "Fig. 9 (pyvista): rendered offscreen, one image per state.",
               enabled=lambda o: o.use_pyvista),
    FigureSpec("fig10", "fig10", "fig. 10", frozenset({"states"}), _fig10,
               "Fig. 10: histograms of the shear direction theta_max, unweighted and weighted by gdot_max; "
               "the weighted means on [0, 90) and [90, 180) deg are marked."),
    FigureSpec("fig11", "fig11", "fig. 11", frozenset({"mask"}), _fig11,
               "Fig. 11: mean and standard deviation of gdot_max inside the mask polygon whose vertices are "
               "attached to particles (it deforms with the specimen)."),
    FigureSpec("fig13", "fig13", "fig. 13", frozenset({"states"}), _fig13,
               "Fig. 13: mean and standard deviation of D22 against the simplex edge length (random simplices "
               "recomputed from the stored particles by the Tracker; Delaunay of all centres as the smallest)."),
    FigureSpec("fig14", "fig14", "fig. 14", frozenset({"states"}), _fig14,
               "Fig. 14: D22 symbol maps (circle: positive, square: negative, area proportional to |D22|, scale "
               "per panel) for the run's simplices and for Delaunay triangles; red dots: rattlers."),
    FigureSpec("band", "band", "band figures", frozenset({"bands"}), _band, _BAND_CAPTION),
    FigureSpec("band3d", "band", "3D band figures", frozenset({"states", "bands", "mean_D"}), _band3d,
               "The band in 3D: gdot_max in a slab along the located plane and in a vertical section across it "
               "(dip and azimuth about the loading axis, with 95 % bootstrap intervals); an equal-area "
               "(lower hemisphere) net of the shear-plane normals weighted by gdot_max, the band's pole and its "
               "bootstrap poles marked (the 3D fig. 10); the mean D of the regions against time."),
    FigureSpec("paraview", "paraview", "ParaView", frozenset(), _paraview,
               "ParaView: pvpython, offscreen, screenshot of the last step from paraview_state.py.",
               enabled=lambda o: o.paraview),
)

#: the names `--only` knows (the paraview screenshot is chosen with --paraview)
FIGURES: Tuple[str, ...] = tuple(dict.fromkeys(s.selector for s in REGISTRY if s.selector != "paraview"))


def spec(key: str) -> FigureSpec:
    for s in REGISTRY:
        if s.key == key:
            return s
    raise KeyError(f"no figure {key!r}; known: {[s.key for s in REGISTRY]}")


def chosen(options: InspectOptions) -> List[FigureSpec]:
    """The figures `options` asks for (`only`, `use_pyvista`, `paraview`), in registry order."""
    want = set(options.only) if options.only else set(FIGURES)
    return [s for s in REGISTRY if (s.selector in want or s.selector == "paraview") and s.enabled(options)]


def series_needs(specs: Sequence[FigureSpec]) -> FrozenSet[str]:
    """What the pass over the series must collect for these figures."""
    out = set()
    for s in specs:
        out |= s.needs
    return frozenset(out - {"stats"})
