"""The figures of `reftri inspect` (matplotlib Agg, no pyplot; pyvista offscreen for fig. 9).

Every function writes its PNG(s) and returns a dict of the arrays it plotted
(under "_paths" the files), so tests and users can check the numbers against
stats.csv. Functions raise `reftri.analysis.rundata.Missing` when the run lacks what they need.
Columns are looked up through `RunData` (`reftri.io.schema` names); `reftri.analysis.figure_registry`
says which function draws which figure and what it needs.
Units: SI as the simulators write them (positions m, time s, rates 1/s).
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from reftri.analysis.rundata import Entry, Missing, RunData, Snapshot
from reftri.io.schema import direction_column, stat_column

_STATE_MARKS = "①②③④⑤⑥⑦⑧⑨⑩⑪⑫⑬⑭⑮⑯⑰⑱⑲⑳"


# ----------------------------------------------------------------------------- helpers
def _figure(w: float, h: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h))
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: Path, dpi: int) -> Path:
    path = Path(path)
    fig.savefig(path, dpi=dpi)
    return path


def _grid(n: int, ncols_max: int = 3) -> Tuple[int, int]:
    ncols = min(ncols_max, max(n, 1))
    return int(math.ceil(n / ncols)), ncols


def strain_axis(run: RunData, rows: Optional[np.ndarray] = None) -> Tuple[np.ndarray, str, str]:
    """x values for rows of stats.csv: compressive axial strain in % if present, else time.

    Returns (values for `rows` (all rows if None), axis label, kind 'strain' or 'time').
    """
    eps = run.column("axial_strain")
    if eps is not None:
        sign = -1.0 if np.nanmax(eps) <= 0 else 1.0
        x = sign * 100.0 * eps
        label = "axial compressive strain −ε_a (%)" if sign < 0 else "axial strain ε_a (%)"
        kind = "strain"
    else:
        x = run.column("time")
        if x is None:
            raise Missing("stats.csv has neither axial_strain nor time")
        label, kind = "time (s)", "time"
    return (x if rows is None else x[rows]), label, kind


def entry_x(run: RunData, entry: Entry) -> Tuple[float, str]:
    """The x value of one entry on the strain axis (time if there is no strain)."""
    try:
        x, label, kind = strain_axis(run)
    except Missing:
        return entry.time, "time (s)"
    if entry.row is None:
        return (entry.time, "time (s)") if kind == "time" else (float("nan"), label)
    return float(x[entry.row]), label


def _pct(eps: float) -> str:
    v = 100.0 * eps
    return f"{0.0 if abs(v) < 5e-3 else v:.2f} %"


def state_label(run: RunData, entry: Entry, k: int) -> str:
    """'③ step 4000, t = 0.4 s, ε_a = -4.00 %' (the state number, its step, time and axial strain)."""
    mark = _STATE_MARKS[k - 1] if 0 < k <= len(_STATE_MARKS) else f"({k})"
    eps = run.value("axial_strain", entry)
    s = f"{mark} step {entry.step}, t = {entry.time:.3g} s"
    if np.isfinite(eps):
        s += f", ε_a = {_pct(eps)}"
    return s


def short_label(label: str) -> str:
    """The state mark and strain (or time) of a state label, for legends."""
    parts = label.split(", ")
    mark = parts[0].split(" ")[0]
    return f"{mark} {parts[-1]}" if len(parts) > 1 else label


def ascii_label(label: str) -> str:
    """A state label without the characters VTK's fonts lack (for pyvista text)."""
    out = label.replace("ε_a", "eps_a").replace("γ̇", "gdot").replace("θ", "theta")
    for k, m in enumerate(_STATE_MARKS):
        out = out.replace(m, f"state {k + 1}:")
    return out


def _region(run: RunData):
    """The statistics region of the paper's figures: 'middle' when known, else None (whole specimen)."""
    if run.stat_region == "middle" and "middle" in run.regions:
        return run.regions["middle"], "middle"
    if "middle" in run.stats_regions:
        run.note("the middle region's bounds are unknown (no summary.json): figures 10, 13 and 14 use the "
                 "whole specimen; give --region x0,y0,x1,y1")
    return None, "all"


def _slab(snap: Snapshot, pts: np.ndarray, width: float) -> np.ndarray:
    """3D: points within a slab about the middle of the axis not shown; 2D: all."""
    if snap.dim == 2:
        return np.ones(pts.shape[0], dtype=bool)
    a, b = snap.plane_axes()
    c = ({0, 1, 2} - {a, b}).pop()
    mid = 0.5 * (snap.x[:, c].min() + snap.x[:, c].max())
    ext = np.ptp(snap.x[:, c])
    return np.abs(pts[:, c] - mid) <= max(0.5 * width, 0.1 * ext)


def _particles(ax, snap: Snapshot, keep: Optional[np.ndarray] = None, color: str = "0.85", rattlers: bool = False):
    from matplotlib.collections import EllipseCollection

    a, b = snap.plane_axes()
    k = np.ones(snap.x.shape[0], dtype=bool) if keep is None else keep
    r = np.where(np.isfinite(snap.radii), snap.radii, np.nanmedian(snap.radii) if np.isfinite(snap.radii).any()
                 else 0.0)
    ec = EllipseCollection(2 * r[k], 2 * r[k], np.zeros(int(k.sum())), units="xy",
                           offsets=snap.x[k][:, [a, b]], transOffset=ax.transData, facecolors=color,
                           edgecolors="none", zorder=1)
    ax.add_collection(ec)
    if rattlers and snap.excluded.any():
        ex = k & snap.excluded
        ax.plot(snap.x[ex, a], snap.x[ex, b], ".", color="red", ms=2.5, zorder=4, label="rattlers (excluded)")
    pad = float(np.nanmax(r)) if r.size else 0.0
    xa, xb = snap.x[k, a], snap.x[k, b]
    ax.set_xlim(xa.min() - pad, xa.max() + pad)
    ax.set_ylim(xb.min() - pad, xb.max() + pad)
    ax.set_aspect("equal")
    names = "xyz"
    ax.set_xlabel(f"{names[a]} (m)")
    ax.set_ylabel(f"{names[b]} (m)")


def _draw_band(ax, band, color: str = "C3"):
    """The located band's centre line and half-maximum edges (2D; orange if not dominant)."""
    if band is None or band.dim != 2 or not band.detected or not np.isfinite(band.thickness):
        return
    if not getattr(band, "dominant", True):
        color = "C1"
    xl, yl = ax.get_xlim(), ax.get_ylim()
    L = math.hypot(xl[1] - xl[0], yl[1] - yl[0])
    t = band.direction
    for off, ls, lw in ((0.0, "--", 1.0), (-0.5, ":", 0.9), (0.5, ":", 0.9)):
        p = band.point + off * band.thickness * band.normal
        q = np.array([p - L * t, p + L * t])
        ax.plot(q[:, 0], q[:, 1], ls, color=color, lw=lw, zorder=5)
    ax.set_xlim(xl)
    ax.set_ylim(yl)


def _draw_mask(ax, snap: Snapshot, mask_ids):
    if not mask_ids:
        return None
    from matplotlib.patches import Polygon as MplPolygon

    from reftri.core.regions import ParticlePolygon

    try:
        poly = ParticlePolygon(mask_ids).resolve(snap.frame())
    except Exception:
        return None
    ax.add_patch(MplPolygon(poly.vertices, closed=True, facecolor=(0.2, 0.4, 1.0, 0.18), edgecolor="blue",
                            lw=1.2, zorder=6))
    return poly


# ----------------------------------------------------------------------------- fig. 6
def fig6_response(run: RunData, states: Sequence[int], path: Path, dpi: int = 110) -> Dict[str, Any]:
    """Stress ratio and volumetric strain against axial strain, chosen states numbered (paper fig. 6)."""
    if not run.stats:
        raise Missing("no stats.csv")
    q = run.column("stress_ratio")
    ev = run.column("volumetric_strain")
    missing = [n for n, c in (("stress_ratio", q), ("volumetric_strain", ev)) if c is None]
    if q is None and ev is None:
        raise Missing("stats.csv has no stress_ratio or volumetric_strain column")
    x, xlabel, kind = strain_axis(run)
    for name in missing:
        run.note(f"fig. 6: no {name} column in stats.csv (drawn without it)")
    if kind == "time":
        run.note("no axial_strain column in stats.csv: figures against time instead")
    panels = [(q, "stress ratio σ22/σ11 (–)", "stress_ratio")] if q is not None else []
    if ev is not None:
        panels.append((100.0 * ev, "volumetric strain ε_v (%)", "volumetric_strain"))
    fig = _figure(6.4, 2.6 + 2.2 * len(panels))
    axes = fig.subplots(len(panels), 1, sharex=True, squeeze=False)[:, 0]
    rows = []
    for k, i in enumerate(states):
        e = run.entries[i]
        if e.row is not None:
            rows.append((k + 1, e.row))
    for ax, (y, ylabel, name) in zip(axes, panels):
        ax.plot(x, y, "-", color="C0", lw=1.6)
        for k, r in rows:
            if np.isfinite(x[r]) and np.isfinite(y[r]):
                ax.plot(x[r], y[r], "o", ms=13, mfc="white", mec="C3", zorder=3)
                ax.annotate(str(k), (x[r], y[r]), ha="center", va="center", fontsize=8, color="C3", zorder=4)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel(xlabel)
    title = "Stress ratio and volumetric strain (paper fig. 6); circles: chosen states"
    if missing:
        title += f"\n(not in stats.csv: {', '.join(missing)})"
    if kind == "time":
        title += "\n(no axial_strain column: against time)"
    axes[0].set_title(title, fontsize=10)
    fig.tight_layout()
    return {"x": x, "x_label": xlabel, "stress_ratio": q, "volumetric_strain": ev, "state_rows": rows,
            "missing": missing, "_paths": [_save(fig, path, dpi)]}


# ----------------------------------------------------------------------------- fig. 8b
def boundary_d22(run: RunData) -> Tuple[Optional[np.ndarray], str]:
    """The boundary estimate -2 v_bc/H (eq. 17): column D22_bc, else from v_bc and H."""
    bc = run.column("D22_bc")
    if bc is not None:
        return bc, "D22_bc"
    v, H = run.column("v_bc"), run.column("H")
    if v is not None and H is not None:  # a run written before the Tracker derived D22_bc
        from reftri.core.boundary import platen_rate

        return np.vectorize(platen_rate, otypes=[float])(v, H), "-2 v_bc/H"
    return None, ""


def fig8b_d22(run: RunData, path: Path, dpi: int = 110, component: str = "D22") -> Dict[str, Any]:
    """Mean (with CI) and standard deviation of D22 against time, per region, with the boundary estimate."""
    if not run.stats:
        raise Missing("no stats.csv")
    t = run.column("time")
    if t is None:
        raise Missing("stats.csv has no time column")
    regions = [r for r in run.stats_regions if run.stat(r, component, "mean") is not None]
    if not regions:
        raise Missing(f"stats.csv has no <region>_{component}_mean columns")
    bc, bc_name = boundary_d22(run)
    if bc is None:
        run.note("fig. 8b: no boundary estimate (stats.csv has no D22_bc, nor v_bc and H)")
    if "middle" not in regions:
        run.note("fig. 8b: no middle region in stats.csv (whole specimen only)")
    fig = _figure(7.0, 6.4)
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    out: Dict[str, Any] = {"time": t, "regions": regions, "boundary": bc}
    names = {"all": "whole specimen", "middle": "middle portion"}
    for k, r in enumerate(regions):
        m = run.stat(r, component, "mean")
        sd = run.stat(r, component, "std")
        lo = run.stat(r, component, "ci_lo")
        hi = run.stat(r, component, "ci_hi")
        col = f"C{k}"
        lab = names.get(r, r)
        ax1.plot(t, m, "o-", color=col, ms=3, lw=1.4, label=f"mean, {lab}")
        am = run.stat(r, component, "mean", "area")
        if am is not None:  # stats.area_summary: the region's area average
            ax1.plot(t, am, ":", color=col, lw=1.6, label=f"area mean (post-stratified), {lab}")
        if lo is not None and hi is not None:
            ax1.fill_between(t, lo, hi, color=col, alpha=0.3, lw=0, label=f"95 % CI of the mean, {lab}")
        if sd is not None:
            ax2.plot(t, sd, "o-", color=col, ms=3, lw=1.4, label=f"standard deviation, {lab}")
        out[r] = {"mean": m, "std": sd, "ci_lo": lo, "ci_hi": hi, "area_mean": am}
    if bc is not None:
        ax1.plot(t, bc, "k--", lw=1.4, label="boundary estimate −2 v_bc/H(t) (eq. 17)")
        ax2.plot(t, np.abs(bc), "k--", lw=1.0, label="|boundary estimate|")
    ax1.axhline(0.0, color="0.6", lw=0.6)
    ax1.set_ylabel(f"mean {component} (1/s)")
    ax2.set_ylabel(f"standard deviation of {component} (1/s)")
    ax2.set_xlabel("time (s)")
    ttl = f"{component} over the simplices against time (paper fig. 8b)"
    if bc is None:
        ttl += "\n(no D22_bc, or v_bc and H, columns: no boundary estimate)"
    ax1.set_title(ttl, fontsize=10)
    ax1.legend(fontsize=7, loc="best")
    ax2.legend(fontsize=7, loc="best")
    ax1.grid(alpha=0.3)
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    out["_paths"] = [_save(fig, path, dpi)]
    return out


# ----------------------------------------------------------------------------- fig. 9
def _segments(snap: Snapshot, edge_length: float):
    """Centroids, shear directions, gdot, the reference rate and segment lengths of valid simplices."""
    ok = snap.valid
    cen = snap.centroids[ok]
    g = snap.gdot[ok]
    tdir = snap.shear_direction()[ok]
    g_ref = float(np.nanpercentile(g, 99)) if g.size else float("nan")
    if not (np.isfinite(g_ref) and g_ref > 0):
        g_ref = float(np.nanmax(g)) if g.size and np.nanmax(g) > 0 else 1.0
    if not (np.isfinite(edge_length) and edge_length > 0):
        edge_length = 4.0 * snap.mean_diameter
    length = 0.9 * edge_length * np.clip(g / g_ref, 0.0, 1.5)
    return ok, cen, tdir, g, g_ref, length, edge_length


def fig9_segments(run: RunData, snaps: Sequence[Snapshot], labels: Sequence[str], path: Path, *,
                  bands: Optional[Sequence[Any]] = None, mask_ids=None, dpi: int = 110) -> Dict[str, Any]:
    """A segment per simplex along the shear flow direction, length proportional to gdot_max (paper fig. 9)."""
    from matplotlib.collections import LineCollection
    from matplotlib.colors import Normalize

    nrows, ncols = _grid(len(snaps))
    s0 = snaps[0]
    a, b = s0.plane_axes()
    ext = np.ptp(s0.x[:, [a, b]], axis=0)
    aspect = float(ext[1] / ext[0]) if ext[0] > 0 else 1.0
    pw = 3.6
    ph = min(max((pw - 1.2) * aspect, 2.0), 8.0) + 1.0  # axes width is about pw - 1.2 (colour bar, labels)
    fig = _figure(pw * ncols + 0.3, ph * nrows)
    axes = np.atleast_1d(fig.subplots(nrows, ncols, squeeze=False).ravel())
    per: List[Dict[str, Any]] = []
    edge = run.edge_length()
    for k, (snap, lab) in enumerate(zip(snaps, labels)):
        ax = axes[k]
        ok, cen, tdir, g, g_ref, length, e_used = _segments(snap, edge)
        a, b = snap.plane_axes()
        keep_p = _slab(snap, snap.x, e_used)
        keep_c = _slab(snap, cen, e_used)
        _particles(ax, snap, keep_p)
        p0 = cen[keep_c][:, [a, b]] - 0.5 * length[keep_c, None] * tdir[keep_c][:, [a, b]]
        p1 = cen[keep_c][:, [a, b]] + 0.5 * length[keep_c, None] * tdir[keep_c][:, [a, b]]
        lc = LineCollection(np.stack([p0, p1], axis=1), array=g[keep_c], cmap="viridis",
                            norm=Normalize(0.0, g_ref), linewidths=1.0, zorder=3)
        ax.add_collection(lc)
        if bands is not None and k < len(bands):
            _draw_band(ax, bands[k], color="C3")
        _draw_mask(ax, snap, mask_ids)
        cb = fig.colorbar(lc, ax=ax, shrink=0.7, fraction=0.05, pad=0.03, aspect=30)
        cb.set_label("γ̇_max (1/s)", fontsize=8)
        cb.ax.tick_params(labelsize=7)
        extra = " (slab)" if snap.dim == 3 else ""
        ax.set_title(f"{lab}{extra}\nsegment 0.9 ℓ = {g_ref:.3g} 1/s (99th pct)", fontsize=8)
        ax.tick_params(labelsize=7)
        per.append({"step": snap.step, "gdot": g, "g_ref": g_ref, "length": length, "centroids": cen,
                    "direction": tdir, "n_segments": int(keep_c.sum())})
    for ax in axes[len(snaps):]:
        ax.set_visible(False)
    fig.suptitle("Maximum shear flow rate γ̇_max and its direction (paper fig. 9); dashed: located band "
                 "(red: dominant, orange: competing bands), blue: mask", fontsize=9)
    fig.tight_layout()
    return {"states": per, "_paths": [_save(fig, path, dpi)]}


def fig9_pyvista(snap: Snapshot, label: str, path: Path, *, edge_length: float = float("nan"),
                 mask_ids=None, window: Optional[Tuple[int, int]] = None) -> Path:
    """Fig. 9 rendered offscreen with pyvista: particles (discs/points) and gdot_max segments."""
    import pyvista as pv

    pv.OFF_SCREEN = True
    ok, cen, tdir, g, g_ref, length, e_used = _segments(snap, edge_length)
    from reftri.io.vtu import pad3

    pts = pad3(snap.x)
    c3 = pad3(cen)
    t3 = pad3(tdir)
    a, b = snap.plane_axes()
    ext = np.ptp(snap.x[:, [a, b]], axis=0)
    if window is None:
        asp = float(ext[1] / ext[0]) if ext[0] > 0 else 1.0
        w = 760
        window = (w, int(min(max(w * asp * 0.9, 500), 1500)))
    pl = pv.Plotter(off_screen=True, window_size=list(window))
    pl.set_background("white")
    cloud = pv.PolyData(pts)
    r = np.where(np.isfinite(snap.radii), snap.radii, 0.0)
    cloud["radius"] = r
    if snap.dim == 2:
        disc = pv.Disc(inner=0.0, outer=1.0, c_res=14)
        glyphs = cloud.glyph(geom=disc, scale="radius", orient=False)
        pl.add_mesh(glyphs, color="#e3e3e3", lighting=False)
    else:
        pl.add_mesh(cloud, color="#cccccc", render_points_as_spheres=True, point_size=4)
    z = np.zeros(3)
    if snap.dim == 2:
        z[2] = 1e-3 * float(ext.max())  # just above the discs
    p0 = c3 - 0.5 * length[:, None] * t3 + z
    p1 = c3 + 0.5 * length[:, None] * t3 + z
    m = p0.shape[0]
    segs = pv.PolyData(np.concatenate([p0, p1]),
                       lines=np.column_stack([np.full(m, 2), np.arange(m), np.arange(m) + m]).ravel())
    segs.cell_data["gdot_max (1/s)"] = g
    pl.add_mesh(segs, scalars="gdot_max (1/s)", cmap="viridis", clim=[0.0, g_ref], line_width=2.0,
                scalar_bar_args={"title": "gdot_max (1/s)", "vertical": True, "color": "black",
                                 "position_x": 0.86, "position_y": 0.2, "height": 0.6, "width": 0.06,
                                 "fmt": "%.3g"})
    if mask_ids:
        from reftri.core.regions import ParticlePolygon

        try:
            poly = ParticlePolygon(mask_ids).resolve(snap.frame())
            v = np.column_stack([poly.vertices, np.full(len(poly.vertices), 2 * z[2])])
            ring = pv.PolyData(v, lines=np.r_[len(v) + 1, np.arange(len(v)), 0])
            pl.add_mesh(ring, color="blue", line_width=3)
        except Exception:
            pass
    pl.add_text(f"{ascii_label(label)}\nsegment length 0.9 x edge at gdot_max = {g_ref:.3g} 1/s (99th pct)",
                font_size=11, color="black", position="upper_left")
    if snap.dim == 2 or (a, b) == (0, 1):
        pl.view_xy()
    elif (a, b) == (0, 2):
        pl.view_xz()
    else:
        pl.view_yz()
    pl.enable_parallel_projection()
    pl.reset_camera()
    # fill the window: parallel scale is half the visible height; leave room for the text and the bar
    wx, wy = window
    half_h = 0.5 * float(ext[1]) * 1.12
    half_w = 0.5 * float(ext[0]) * 1.12 / 0.8  # the scalar bar takes the right fifth
    pl.camera.parallel_scale = max(half_h, half_w * wy / wx)
    fp = list(pl.camera.focal_point)
    pos = list(pl.camera.position)
    shift = 0.08 * float(ext[0]) / 0.8
    fp[a] += shift
    pos[a] += shift
    pl.camera.focal_point = fp
    pl.camera.position = pos
    path = Path(path)
    pl.screenshot(str(path))
    pl.close()
    return path


# ----------------------------------------------------------------------------- fig. 10
def fig10_directions(run: RunData, snaps: Sequence[Snapshot], labels: Sequence[str], path: Path, *,
                     bins: int = 36, dpi: int = 110) -> Dict[str, Any]:
    """Histograms of theta_max, unweighted and weighted by gdot_max, weighted means marked (paper fig. 10)."""
    from reftri.core.stats import conjugate_direction_means, direction_histogram

    reg, rname = _region(run)
    nrows, ncols = _grid(len(snaps))
    fig = _figure(4.0 * ncols, 3.1 * nrows + 0.5)
    axes = np.atleast_1d(fig.subplots(nrows, ncols, squeeze=False).ravel())
    per = []
    for k, (snap, lab) in enumerate(zip(snaps, labels)):
        ax = axes[k]
        th = snap.theta_deg(snap.plane_axes())
        g = snap.gdot
        ok = snap.valid & np.isfinite(th) & np.isfinite(g)
        if reg is not None:
            ok &= reg.contains(snap.centroids)
        thr = np.radians(th[ok])
        hu, edges = direction_histogram(thr, bins=bins)
        hw, _ = direction_histogram(thr, g[ok], bins=bins)
        dm = conjugate_direction_means(thr, g[ok])
        ax.stairs(hw, edges, fill=True, color="C1", alpha=0.45, label="weighted by γ̇_max")
        ax.stairs(hu, edges, color="C0", lw=1.4, label="unweighted")
        top = max(float(np.max(hu)) if hu.size else 0.0, float(np.max(hw)) if hw.size else 0.0)
        for key, col in (("lo", "C3"), ("hi", "C2")):
            mval, share = dm[f"mean_{key}"], dm[f"share_{key}"]
            if np.isfinite(mval):
                ax.axvline(mval, color=col, ls="--", lw=1.3)
                ax.text(mval, top * 1.02, f"{mval:.1f}°\n({100 * share:.0f} %)", color=col, ha="center",
                        va="bottom", fontsize=7, bbox=dict(facecolor="white", edgecolor="none", alpha=0.85, pad=1))
        ax.set_xlim(0, 180)
        ax.set_ylim(0, top * 1.3 if top > 0 else 1)
        ax.set_xticks(range(0, 181, 30))
        ax.set_xlabel("θ_max, shear plane normal angle (deg)", fontsize=8)
        ax.set_ylabel(f"fraction per {180 / bins:g}° bin", fontsize=8)
        ax.set_title(lab, fontsize=8)
        ax.tick_params(labelsize=7)
        e = run.entry_for(snap.step)
        per.append({"step": snap.step, "unweighted": hu, "weighted": hw, "edges": edges, "means": dm,
                    "n": int(ok.sum()),
                    "csv_mean_lo": run.value(direction_column(rname, "mean_lo"), e),
                    "csv_mean_hi": run.value(direction_column(rname, "mean_hi"), e)})
    for ax in axes[len(snaps):]:
        ax.set_visible(False)
    where = "middle portion" if reg is not None else "whole specimen"
    note = " (3D: normals projected on the view plane)" if snaps and snaps[0].dim == 3 else ""
    fig.suptitle(f"Shear direction histograms, {where} (paper fig. 10); dashed: γ̇_max-weighted means "
                 f"on [0, 90) and [90, 180)° (share of the weight){note}", fontsize=9)
    h, lab = axes[0].get_legend_handles_labels()
    fig.legend(h, lab, loc="lower center", ncol=2, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.05, 1, 0.97))
    return {"region": rname, "states": per, "_paths": [_save(fig, path, dpi)]}


# ----------------------------------------------------------------------------- fig. 11
def mask_statistics(snap: Snapshot, mask_ids: Sequence[int]) -> Dict[str, float]:
    """gdot_max statistics inside the particle-attached mask polygon at one step."""
    from reftri.core.regions import ParticlePolygon
    from reftri.core.stats import summarize

    try:
        poly = ParticlePolygon(list(mask_ids)).resolve(snap.frame())
    except ValueError as exc:
        raise Missing(str(exc))
    g = snap.gdot
    ok = snap.valid
    inside = ok & poly.contains(snap.centroids)
    s = summarize(g[inside])
    w = summarize(g[ok])
    return {"step": snap.step, "time": snap.time, "mean": s.mean, "std": s.std, "sem": s.sem, "ci_lo": s.ci_low,
            "ci_hi": s.ci_high, "n": s.n, "all_mean": w.mean, "all_std": w.std, "area": poly.area}


def fig11_mask(run: RunData, rows: Sequence[Dict[str, float]], mask_ids, source: Optional[str], path: Path,
               dpi: int = 110) -> Dict[str, Any]:
    """Mean and standard deviation of gdot_max inside the mask against time (paper fig. 11)."""
    rows = sorted(rows, key=lambda r: r["time"])
    t = np.array([r["time"] for r in rows])
    m = np.array([r["mean"] for r in rows])
    sd = np.array([r["std"] for r in rows])
    lo = np.array([r["ci_lo"] for r in rows])
    hi = np.array([r["ci_hi"] for r in rows])
    wm = np.array([r["all_mean"] for r in rows])
    n = np.array([r["n"] for r in rows])
    fig = _figure(7.0, 6.0)
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    ax1.fill_between(t, m - sd, m + sd, color="C0", alpha=0.2, lw=0, label="mean ± standard deviation")
    ax1.fill_between(t, lo, hi, color="C0", alpha=0.45, lw=0, label="95 % CI of the mean")
    ax1.plot(t, m, "o-", color="C0", ms=3, label="mean γ̇_max inside the mask")
    ax1.plot(t, wm, "s--", color="0.4", ms=3, lw=1.0, label="mean γ̇_max, whole specimen")
    ax1.set_ylabel("γ̇_max (1/s)")
    ax1.legend(fontsize=7)
    ax1.grid(alpha=0.3)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = sd / m
    ax2.plot(t, ratio, "o-", color="C1", ms=3, label="standard deviation / mean inside the mask")
    ax2b = ax2.twinx()
    ax2b.plot(t, n, ":", color="0.5", lw=1.0)
    ax2b.set_ylabel("simplices in the mask", color="0.4", fontsize=8)
    ax2.set_ylabel("std / mean (–)")
    ax2.set_xlabel("time (s)")
    ax2.legend(fontsize=7, loc="upper left")
    ax2.grid(alpha=0.3)
    ax1.set_title(f"γ̇_max in the particle-attached mask (paper fig. 11)\nmask ids {list(mask_ids)}"
                  + (f", {source}" if source else ""), fontsize=9)
    fig.tight_layout()
    return {"time": t, "mean": m, "std": sd, "ci_lo": lo, "ci_hi": hi, "all_mean": wm, "n": n,
            "steps": np.array([r["step"] for r in rows]), "_paths": [_save(fig, path, dpi)]}


# ----------------------------------------------------------------------------- fig. 13
def _component(name: str) -> Tuple[int, int]:
    return int(name[1]) - 1, int(name[2]) - 1


def _tracker_statistics(frame, edge: Optional[float], count: int, rng: np.random.Generator, region, rname: str,
                        component: str, sampling: str = "random") -> Dict[str, float]:
    """One step of a file-less `Tracker` at edge length `edge`: the statistics of `component` in the region.

    The Tracker samples `count` simplices (the frame's ``extra['exclude']`` particles, the run's own
    exclusions as its VTU recorded them, are no vertices; no contact counts are looked for), or with
    sampling='delaunay' takes the Delaunay tiling of the vertex particles, computes their fields and
    summarizes them (method.md secs. 4-5), as it does for the run itself; the generator `rng` is shared, so
    successive calls draw fresh simplices. Also the mean edge length of the simplices taken.
    """
    import warnings

    from reftri.core.tracker import Tracker, TrackerConfig

    regions = {rname: region} if region is not None else {}
    tracker = Tracker(TrackerConfig(edge_length=edge, count=int(count), regions=regions, quantities=(component,),
                                    area_cell=0.0, seed=rng, exclude_rattlers=False, sampling=sampling), sinks=[])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # fewer simplices than asked: n_simplices says so
        r = tracker.step(frame)
    s = r.statistics[rname].plain[component]
    xs = r.points[r.simplices]
    mean_edge = float(np.linalg.norm(xs[:, 1:, :] - xs[:, :1, :], axis=2).mean()) if len(xs) else float("nan")
    return {"n_simplices": int(r.simplices.shape[0]), "n": int(s.n), "mean": s.mean, "std": s.std,
            "ci_lo": s.ci_low, "ci_hi": s.ci_high, "mean_edge": mean_edge}


def fig13_size_effect(run: RunData, snaps: Sequence[Snapshot], labels: Sequence[str], path: Path, *,
                      edge_diameters: Sequence[float] = (2.0, 4.0, 8.0, 16.0), count: int = 2000, seed: int = 0,
                      component: str = "D22", dpi: int = 110) -> Dict[str, Any]:
    """Mean and standard deviation of D22 against simplex edge length, and Delaunay (paper fig. 13).

    Recomputed from the particle positions and velocities stored in the VTU points: random simplices of
    each edge length (rattlers excluded), and the Delaunay tiling of all centres (sampling='delaunay'), each
    by one step of a file-less `reftri.Tracker` (the run's own pipeline, `_tracker_statistics`).
    """
    from reftri.core.frame import Frame
    from reftri.core.stats import summarize

    ci, cj = _component(component)
    reg, rname = _region(run)
    rng = np.random.default_rng(seed)
    results = []
    notes = []
    for snap in snaps:
        if snap.velocity is None or not np.all(np.isfinite(snap.velocity)):
            raise Missing(f"{snap.path.name} has no usable particle velocities")
        x, v = snap.x, snap.velocity
        radii = np.where(np.isfinite(snap.radii), snap.radii, np.nanmedian(snap.radii))
        frame = Frame(snap.ids, x, v, radii, time=snap.time, step=snap.step, source=snap.path.name,
                      extra={"exclude": snap.excluded})
        d = snap.mean_diameter
        a, b = snap.plane_axes()
        min_ext = float(np.min(np.ptp(x[:, [a, b]], axis=0)))
        rows = []
        for k in edge_diameters:
            edge = k * d
            if edge > 0.5 * min_ext:
                notes.append(f"{k:g} d is more than half the specimen: skipped")
                continue
            st = _tracker_statistics(frame, edge, count, rng, reg, rname, component)
            if st["n_simplices"] < 10:
                notes.append(f"{k:g} d: only {st['n_simplices']} simplices")
                continue
            rows.append({"kind": "random", "edge_d": float(k), "edge": edge, "mean": st["mean"], "std": st["std"],
                         "ci_lo": st["ci_lo"], "ci_hi": st["ci_hi"], "n": st["n"]})
        # Delaunay of all centres (rattlers included: that is the point, paper sec. 5), by the same Tracker
        every = Frame(snap.ids, x, v, radii, time=snap.time, step=snap.step, source=snap.path.name)
        st = _tracker_statistics(every, None, 1, np.random.default_rng(0), reg, rname, component,
                                 sampling="delaunay")  # count and the generator do not apply
        dl = {"kind": "delaunay", "edge_d": float(st["mean_edge"] / d), "edge": st["mean_edge"], "mean": st["mean"],
              "std": st["std"], "ci_lo": st["ci_lo"], "ci_hi": st["ci_hi"], "n": st["n"]}
        # the run's own simplices, from the VTU cell data (their statistics are in stats.csv)
        own = None
        if "D" in snap.cell_data and snap.cells.size:
            vals = np.where(snap.valid, snap.tensor("D", ci, cj), np.nan)
            inside = reg.contains(snap.centroids) if reg is not None else np.ones(snap.cells.shape[0], dtype=bool)
            sm = summarize(vals[inside])
            el = run.edge_length()
            own = {"kind": "run", "edge_d": float(el / d) if np.isfinite(el) else float("nan"), "edge": el,
                   "mean": sm.mean, "std": sm.std, "ci_lo": sm.ci_low, "ci_hi": sm.ci_high, "n": sm.n,
                   "csv_mean": run.value(stat_column(rname, component, "mean"), run.entry_for(snap.step)),
                   "csv_std": run.value(stat_column(rname, component, "std"), run.entry_for(snap.step))}
        results.append({"step": snap.step, "random": rows, "delaunay": dl, "run": own, "mean_diameter": d})
    fig = _figure(7.0, 7.4)
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    for k, (res, lab) in enumerate(zip(results, labels)):
        col = f"C{k}"
        rows = res["random"]
        if rows:
            e = np.array([r["edge_d"] for r in rows])
            m = np.array([r["mean"] for r in rows])
            lo = np.array([r["ci_lo"] for r in rows])
            hi = np.array([r["ci_hi"] for r in rows])
            sd = np.array([r["std"] for r in rows])
            ax1.errorbar(e, m, yerr=[m - lo, hi - m], fmt="o-", color=col, capsize=3,
                         label=f"random simplices, {short_label(lab)}")
            ax2.plot(e, sd, "o-", color=col, label=f"random simplices, {short_label(lab)}")
        dl = res["delaunay"]
        ax1.errorbar([dl["edge_d"]], [dl["mean"]], yerr=[[dl["mean"] - dl["ci_lo"]], [dl["ci_hi"] - dl["mean"]]],
                     fmt="D", color=col, mfc="white", capsize=3, label=f"Delaunay, {short_label(lab)}")
        ax2.plot([dl["edge_d"]], [dl["std"]], "D", color=col, mfc="white", label=f"Delaunay, {short_label(lab)}")
        own = res["run"]
        if own is not None and np.isfinite(own["edge_d"]):
            ax1.plot([own["edge_d"]], [own["mean"]], "*", color=col, ms=11,
                     label=f"the run's own simplices, {short_label(lab)}")
            ax2.plot([own["edge_d"]], [own["std"]], "*", color=col, ms=11,
                     label=f"the run's own simplices, {short_label(lab)}")
    ax1.set_xscale("log")
    from matplotlib.ticker import FixedLocator, NullLocator, ScalarFormatter

    ticks = sorted({round(r["edge_d"], 1) for res in results for r in res["random"]}
                   | {round(res["delaunay"]["edge_d"], 1) for res in results})
    ax2.xaxis.set_major_locator(FixedLocator(ticks))
    ax2.xaxis.set_minor_locator(NullLocator())
    ax2.xaxis.set_major_formatter(ScalarFormatter())
    ax2.set_yscale("log")
    ax1.axhline(0.0, color="0.6", lw=0.6)
    ax1.set_ylabel(f"mean {component} (1/s)")
    ax2.set_ylabel(f"standard deviation of {component} (1/s)")
    ax2.set_xlabel("edge length (mean particle diameters)")
    where = "middle portion" if reg is not None else "whole specimen"
    ax1.set_title(f"Effect of the simplex size on {component}, {where} (paper fig. 13)"
                  + (f"\n{'; '.join(dict.fromkeys(notes))}" if notes else ""), fontsize=9)
    h, lab = ax1.get_legend_handles_labels()
    fig.legend(h, lab, loc="lower center", ncol=2, fontsize=7, frameon=False)
    ax1.grid(alpha=0.3, which="both")
    ax2.grid(alpha=0.3, which="both")
    fig.tight_layout(rect=(0, 0.04 + 0.025 * math.ceil(len(lab) / 2), 1, 1))
    return {"states": results, "region": rname, "notes": notes, "_paths": [_save(fig, path, dpi)]}


# ----------------------------------------------------------------------------- fig. 14
def fig14_symbols(run: RunData, snap: Snapshot, label: str, path: Path, *, component: str = "D22",
                  dpi: int = 110) -> Dict[str, Any]:
    """D22 symbol maps: circles positive, squares negative, area proportional to |D22| (paper fig. 14).

    (b) is the Delaunay tiling of all centres, by one step of a file-less `reftri.Tracker` (sampling='delaunay').
    """
    import warnings

    from reftri.core.frame import Frame
    from reftri.core.tracker import Tracker, TrackerConfig

    ci, cj = _component(component)
    if "D" not in snap.cell_data:
        raise Missing(f"{snap.path.name} has no cell array D")
    if snap.velocity is None:
        raise Missing(f"{snap.path.name} has no particle velocities (needed for the Delaunay panel)")
    sets = []
    ok = snap.valid
    sets.append(("(a) the run's simplices" + (f", edge {run.edge_length() / snap.mean_diameter:.1f} d"
                                              if np.isfinite(run.edge_length()) else ""),
                 snap.centroids[ok], snap.tensor("D", ci, cj)[ok]))
    radii = np.where(np.isfinite(snap.radii), snap.radii, np.nanmedian(snap.radii))
    every = Frame(snap.ids, snap.x, snap.velocity, radii, time=snap.time, step=snap.step, source=snap.path.name)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        r = Tracker(TrackerConfig(sampling="delaunay", exclude_rattlers=False, quantities=(component,), area_cell=0.0),
                    sinks=[]).step(every)
    f = r.fields
    sets.append(("(b) Delaunay triangles of all centres" if snap.dim == 2 else "(b) Delaunay tetrahedra",
                 r.centroids[f.valid], f.D[f.valid, ci, cj]))
    a, b = snap.plane_axes()
    ext = np.ptp(snap.x[:, [a, b]], axis=0)
    aspect = float(ext[1] / ext[0]) if ext[0] > 0 else 1.0
    pw = 5.0
    fig = _figure(2 * pw + 0.4, min(max(pw * aspect, 3.5), 10.0) + 1.0)
    axes = fig.subplots(1, 2)
    out: Dict[str, Any] = {"step": snap.step, "panels": []}
    area = 30.0  # points^2 at the reference magnitude
    scales = []
    for ax, (title, cen, val) in zip(axes, sets):
        keep = _slab(snap, cen, 4 * snap.mean_diameter) & np.isfinite(val)
        cen, val = cen[keep], val[keep]
        ref = float(np.percentile(np.abs(val), 95)) if val.size else 1.0
        ref = ref if ref > 0 else 1.0
        scales.append(ref)
        _particles(ax, snap, _slab(snap, snap.x, 4 * snap.mean_diameter), color="0.9", rattlers=True)
        size = area * np.clip(np.abs(val) / ref, 0.0, 4.0)
        pos = val > 0
        ax.scatter(cen[pos, a], cen[pos, b], s=size[pos], marker="o", facecolors="none", edgecolors="C3",
                   linewidths=0.6, zorder=3, label=f"{component} > 0")
        ax.scatter(cen[~pos, a], cen[~pos, b], s=size[~pos], marker="s", facecolors="none", edgecolors="C0",
                   linewidths=0.6, zorder=3, label=f"{component} < 0 (compression)")
        ax.set_title(f"{title}\nsymbol area {area:g} pt² at |{component}| = {ref:.3g} 1/s (95th pct)", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=6.5, loc="upper right", markerscale=1.0)
        out["panels"].append({"title": title, "centroids": cen, "values": val, "reference": ref})
    ratio = scales[1] / scales[0] if scales[0] > 0 else float("nan")
    out["scale_ratio"] = ratio
    fig.suptitle(f"{component} symbol maps at state {label} (paper fig. 14)\nthe same symbol in (b) stands "
                 f"for {ratio:.1f}x larger |{component}| than in (a); red dots: rattlers", fontsize=9)
    fig.tight_layout()
    out["_paths"] = [_save(fig, path, dpi)]
    return out


# ----------------------------------------------------------------------------- the band
def fig_band(run: RunData, bands: Dict[int, Any], labels: Dict[int, str], out: Path, *,
             dpi: int = 110) -> Dict[str, Any]:
    """band_evolution.png (orientation, thickness, parallel bands against strain) and band_profiles.png."""
    idx = sorted(bands)
    E = [run.entries[i] for i in idx]
    xs = []
    xlabel = "time (s)"
    for e in E:
        x, xlabel = entry_x(run, e)
        xs.append(x)
    x = np.array(xs, dtype=float)
    if not np.isfinite(x).any():
        x = np.array([e.time for e in E])
        xlabel = "time (s)"
    B = [bands[i] for i in idx]
    det = np.array([b.detected for b in B])
    dom = np.array([b.dominant for b in B])
    weak = det & ~dom
    ang = np.array([b.angle_deg for b in B])
    ang_sd = np.array([b.angle_std for b in B])
    th = np.array([b.thickness_d if np.isfinite(b.thickness_d) else b.thickness for b in B])
    th_sd = np.array([b.thickness_d_std if np.isfinite(b.thickness_d) else b.thickness_std for b in B])
    th_unit = "mean diameters" if np.isfinite([b.thickness_d for b in B]).any() else "m"
    nb = np.array([b.n_bands if b.detected else 0 for b in B])
    strength = np.array([b.strength for b in B])
    null = np.array([b.null_strength for b in B])
    conj = np.array([b.conjugate_angle_deg if b.detected and b.conjugate_strength > max(3 * b.null_strength, 0.05)
                     else np.nan for b in B])
    reg_name = run.stat_region
    lo = np.array([run.value(direction_column(reg_name, "mean_lo"), e) for e in E])
    hi = np.array([run.value(direction_column(reg_name, "mean_hi"), e) for e in E])
    if not (np.isfinite(lo).any() or np.isfinite(hi).any()) and reg_name != "all":
        reg_name = "all"
        lo = np.array([run.value(direction_column("all", "mean_lo"), e) for e in E])
        hi = np.array([run.value(direction_column("all", "mean_hi"), e) for e in E])

    if not (np.isfinite(lo).any() or np.isfinite(hi).any()) and B and B[0].dim == 2:
        run.note("band figure: no theta_w_mean columns in stats.csv (no histogram means to compare with)")
    fig = _figure(7.2, 8.4)
    ax1, ax2, ax3 = fig.subplots(3, 1, sharex=True)
    ax1.errorbar(x[dom], ang[dom], yerr=ang_sd[dom], fmt="o", color="C3", capsize=3,
                 label="band normal (one dominant band)")
    if weak.any():
        ax1.errorbar(x[weak], ang[weak], yerr=ang_sd[weak], fmt="o", mfc="white", color="C1", capsize=3,
                     label="strongest of competing bands (not dominant)")
    if (~det).any():
        ax1.plot(x[~det], ang[~det], "o", mfc="none", color="0.6", label="strongest direction, no band")
    ax1.plot(x, conj, "x", color="0.5", ms=4, label="conjugate direction (2nd best)")
    if np.isfinite(lo).any():
        ax1.plot(x, lo, "--", color="C0", lw=1, label=f"γ̇-weighted mean θ on [0, 90), {reg_name} (stats.csv)")
    if np.isfinite(hi).any():
        ax1.plot(x, hi, "--", color="C2", lw=1, label=f"γ̇-weighted mean θ on [90, 180), {reg_name}")
    ax1.set_ylim(0, 180)
    ax1.set_yticks(range(0, 181, 30))
    ax1.set_ylabel("band normal angle (deg)")
    ax1.legend(fontsize=6.5, loc="best")
    ax1.grid(alpha=0.3)
    ax2.plot(x[det], th[det], "-", color="0.7", lw=1, zorder=1)
    ax2.errorbar(x[dom], th[dom], yerr=th_sd[dom], fmt="s", color="C3", capsize=3,
                 label="FWHM of the γ̇_max profile (dominant band)")
    if weak.any():
        ax2.errorbar(x[weak], th[weak], yerr=th_sd[weak], fmt="s", mfc="white", color="C1", capsize=3,
                     label="FWHM, strongest of competing bands")
    ax2.set_ylabel(f"band thickness ({th_unit})")
    if np.isfinite(th[det]).any():
        ax2.set_ylim(0, 1.25 * float(np.nanmax(th[det] + np.nan_to_num(th_sd[det]))))
    ax2.legend(fontsize=7)
    ax2.grid(alpha=0.3)
    ax3.step(x, nb, where="mid", color="C4", label="peaks above half maximum (parallel bands; 0: none)")
    ax3.set_ylabel("number of bands")
    ax3.set_ylim(0, max(4, int(np.nanmax(nb)) + 1) if nb.size else 4)
    ax3b = ax3.twinx()
    ax3b.plot(x, strength, "o-", color="0.3", ms=3, lw=1, label="strength (adjusted η²)")
    ax3b.plot(x, null, ":", color="0.6", lw=1, label="strength of shuffled values")
    ax3b.set_ylabel("strength η² (–)", fontsize=8)
    ax3b.set_ylim(0, 1)
    h1, l1 = ax3.get_legend_handles_labels()
    h2, l2 = ax3b.get_legend_handles_labels()
    ax3.legend(h1 + h2, l1 + l2, fontsize=6.5, loc="upper left")
    ax3.grid(alpha=0.3)
    ax3.set_xlabel(xlabel)
    ax1.set_title("The dominant shear band located in the γ̇_max field at every step\n"
                  "(orientation = normal angle, θ convention; bars: bootstrap standard deviations)", fontsize=9)
    fig.tight_layout()
    paths = [_save(fig, Path(out) / "band_evolution.png", dpi)]

    shown = [i for i in idx if i in labels]
    if shown:
        nrows, ncols = _grid(len(shown))
        fig = _figure(4.0 * ncols, 2.9 * nrows + 0.4)
        axes = np.atleast_1d(fig.subplots(nrows, ncols, squeeze=False).ravel())
        for ax, i in zip(axes, shown):
            b = bands[i]
            if b.profile_s.size:
                s = b.profile_s - (b.offset if np.isfinite(b.offset) else 0.0)
                ax.plot(s, b.profile, "-", color="C0", lw=1.3)
                if np.isfinite(b.peak) and np.isfinite(b.background):
                    half = b.background + 0.5 * (b.peak - b.background)
                    ax.axhline(b.background, color="0.5", ls=":", lw=1)
                    ax.axhline(half, color="C3", ls="--", lw=1)
                if np.isfinite(b.thickness):
                    lo_i, hi_i = b.half_interval
                    ax.axvspan(lo_i - b.offset, hi_i - b.offset, color="C3", alpha=0.15)
            ttl = (f"{labels[i]}\nnormal {b.angle_deg:.1f} ± {b.angle_std:.1f}°, thickness "
                   f"{b.thickness_d:.1f} ± {b.thickness_d_std:.1f} d" + ("" if b.dominant else " (competing)")
                   if b.detected
                   else f"{labels[i]}\nno band (strongest direction {b.angle_deg:.0f}°)")
            ax.set_title(ttl, fontsize=7.5)
            ax.set_xlabel("distance from the band centre along its normal (m)", fontsize=7.5)
            ax.set_ylabel("mean γ̇_max (1/s)", fontsize=7.5)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
        for ax in axes[len(shown):]:
            ax.set_visible(False)
        fig.suptitle("γ̇_max profiles across the band (dashed: half maximum above the background, dotted: "
                     "background; shaded: FWHM)", fontsize=9)
        fig.tight_layout()
        paths.append(_save(fig, Path(out) / "band_profiles.png", dpi))
    return {"x": x, "x_label": xlabel, "detected": det, "angle_deg": ang, "angle_std": ang_sd, "thickness": th,
            "thickness_std": th_sd, "n_bands": nb, "strength": strength, "csv_theta_w_mean_lo": lo,
            "csv_theta_w_mean_hi": hi, "steps": np.array([e.step for e in E]), "_paths": paths}
