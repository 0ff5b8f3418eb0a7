"""What a 3D user reads of a band (`reftri inspect` on a 3D run): the located plane, the normals, the rates.

- ``band3d_slices.png``: gdot_max of the simplices in a slab along the located band plane (in the plane's
  strike and down-dip coordinates) and in a vertical section across it (perpendicular to the strike, where
  the band shows as a line at its dip);
- ``band3d_stereonet.png``: an equal-area (Schmidt, lower hemisphere) net of the simplices' shear-plane
  normals weighted by gdot_max (the 3D fig. 10), with the located band's pole and its bootstrap poles;
- ``band3d_D.png``: the mean rate of deformation D of the regions against time (from the VTU simplices;
  the statistics columns of stats.csv where recorded).

"Up" is the run's loading axis (`series_pass.loading_axis`, the most compressive mean D_ii), the dip is
the plane's angle from the horizontal and the azimuth that of its dip direction (`band.plane_attitude`).
matplotlib Agg, as `reftri.analysis.figures`.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, List, Sequence, Tuple

import numpy as np

from reftri.analysis.band import horizontal_axes, plane_attitude
from reftri.analysis.figures import _figure, _save, short_label
from reftri.analysis.rundata import Missing, RunData, Snapshot
from reftri.io.schema import stat_column

AXES = "xyz"


def plane_frame(normal: np.ndarray, vertical: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit vectors of a plane: strike (horizontal, in the plane), down-dip (in the plane), and the upward
    normal. A horizontal plane takes the first horizontal axis as its strike."""
    e_v = np.eye(3)[vertical]
    n = np.asarray(normal, dtype=float)
    n = n / np.linalg.norm(n)
    if n @ e_v < 0:
        n = -n
    strike = np.cross(e_v, n)
    if np.linalg.norm(strike) < 1e-9:
        strike = np.eye(3)[horizontal_axes(vertical)[0]]
    strike /= np.linalg.norm(strike)
    down = np.cross(n, strike)  # in the plane, perpendicular to the strike
    if down @ e_v > 0:
        down = -down
    return strike, down, n


def equal_area(vectors: np.ndarray, vertical: int) -> np.ndarray:
    """Lower-hemisphere equal-area (Lambert azimuthal, Schmidt net) coordinates in the unit circle of unit
    vectors (n and -n alike): x along the first horizontal axis, y along the second."""
    v = np.asarray(vectors, dtype=float)
    v = np.where((v[:, vertical] > 0)[:, None], -v, v)  # the lower hemisphere
    h1, h2 = horizontal_axes(vertical)
    c = np.clip(-v[:, vertical], -1.0, 1.0)  # cosine of the angle from straight down
    r = np.sqrt(np.clip(1.0 - c, 0.0, 2.0))  # sqrt(2) sin(angle / 2), divided by sqrt(2): 1 on the primitive
    h = np.hypot(v[:, h1], v[:, h2])
    with np.errstate(invalid="ignore", divide="ignore"):
        x = np.where(h > 0, r * v[:, h1] / h, 0.0)
        y = np.where(h > 0, r * v[:, h2] / h, 0.0)
    return np.column_stack([x, y])


def _band_states(snaps: Sequence[Snapshot], bands: Sequence[Any]) -> List[Tuple[Snapshot, Any]]:
    out = [(s, b) for s, b in zip(snaps, bands) if b is not None and b.detected and b.dim == 3]
    if not out:
        raise Missing("no chosen state has a located 3D band")
    return out


def _clim(g: np.ndarray) -> float:
    g = g[np.isfinite(g)]
    top = float(np.percentile(g, 99)) if g.size else 1.0
    return top if top > 0 else 1.0


def fig_band3d_slices(run: RunData, snap: Snapshot, band, label: str, vertical: int, path: Path, *,
                      dpi: int = 110) -> Dict[str, Any]:
    """gdot_max along the located plane and across it (see the module docstring)."""
    strike, down, n = plane_frame(band.normal, vertical)
    ok = snap.valid
    c, g = snap.centroids[ok], snap.gdot[ok]
    rel = c - band.point
    edge = run.edge_length()
    half_slab = 0.5 * max(band.thickness if np.isfinite(band.thickness) else 0.0,
                          edge if np.isfinite(edge) else 4.0 * snap.mean_diameter)
    along = np.abs(rel @ n) <= half_slab
    across = np.abs(rel @ strike) <= half_slab
    top = _clim(g)
    dip, az = plane_attitude(n, vertical)
    e_v = np.eye(3)[vertical]
    h_dip = down - (down @ e_v) * e_v  # the horizontal direction of the dip
    h_dip = h_dip / np.linalg.norm(h_dip) if np.linalg.norm(h_dip) > 1e-9 else np.eye(3)[horizontal_axes(vertical)[0]]
    u1, w1 = rel[along] @ strike, rel[along] @ down
    x2, y2 = rel[across] @ h_dip, rel[across] @ e_v

    def ratio(a, b):
        return max(float(np.ptp(a)) / float(np.ptp(b)), 0.3) if a.size > 1 and np.ptp(b) > 0 else 1.0

    fig = _figure(11.0, 5.6)
    ax1, ax2 = fig.subplots(1, 2, gridspec_kw={"width_ratios": [ratio(u1, w1), ratio(x2, y2)]})
    sc = ax1.scatter(u1, w1, c=g[along], s=9, cmap="viridis", vmin=0.0, vmax=top, edgecolors="none")
    ax1.set_xlabel("along the strike (m)")
    ax1.set_ylabel("down the dip (m)")
    ax1.set_title(f"in the band plane\n(slab ±{half_slab:.3g} m, {int(along.sum())} simplices)", fontsize=8)
    ax1.set_aspect("equal")
    ax2.scatter(x2, y2, c=g[across], s=9, cmap="viridis", vmin=0.0, vmax=top, edgecolors="none")
    span = float(np.max(np.abs(np.r_[x2, y2, 1e-12])))
    t = np.array([-span, span])
    for off, ls in ((0.0, "--"), (-0.5, ":"), (0.5, ":")):  # the plane's trace and its half-maximum edges
        if np.isfinite(band.thickness) or off == 0.0:
            o = off * (band.thickness if np.isfinite(band.thickness) else 0.0) * n
            p0 = o + t[:, None] * down[None, :]
            ax2.plot(p0 @ h_dip, p0 @ e_v, ls, color="C3", lw=1.0)
    ax2.set_xlim(x2.min() if x2.size else -1, x2.max() if x2.size else 1)
    ax2.set_ylim(y2.min() if y2.size else -1, y2.max() if y2.size else 1)
    ax2.set_xlabel(f"horizontal, towards the dip azimuth {az:.0f}° (m)")
    ax2.set_ylabel(f"up ({AXES[vertical]}) (m)")
    ax2.set_title(f"vertical section across the band (slab ±{half_slab:.3g} m along the strike,\n"
                  f"{int(across.sum())} simplices); dashed: the located plane, dotted: its half-maximum width",
                  fontsize=8)
    ax2.set_aspect("equal")
    cb = fig.colorbar(sc, ax=ax2, shrink=0.8, fraction=0.05, pad=0.03)
    cb.set_label("γ̇_max (1/s), 0 to the 99th percentile", fontsize=8)
    fig.suptitle(f"{label}\nthe band plane: dip {dip:.1f}° [{band.dip_ci_lo:.1f}, {band.dip_ci_hi:.1f}] towards "
                 f"azimuth {az:.0f}° [{band.azimuth_ci_lo:.0f}, {band.azimuth_ci_hi:.0f}], thickness "
                 f"{band.thickness_d:.1f} d [{band.thickness_ci_lo / band.mean_diameter:.1f}, "
                 f"{band.thickness_ci_hi / band.mean_diameter:.1f}] (95 % bootstrap intervals; up: {AXES[vertical]})",
                 fontsize=9)
    fig.tight_layout()
    return {"step": snap.step, "n_along": int(along.sum()), "n_across": int(across.sum()), "half_slab": half_slab,
            "strike": strike, "down_dip": down, "normal": n, "dip_deg": float(dip), "azimuth_deg": float(az),
            "g_top": top, "_paths": [_save(fig, path, dpi)]}


def fig_band3d_stereonet(run: RunData, pairs: Sequence[Tuple[Snapshot, Any]], labels: Sequence[str], vertical: int,
                         path: Path, *, region=None, bins: int = 60, dpi: int = 110) -> Dict[str, Any]:
    """Equal-area nets of gdot_max-weighted shear-plane normals, the located pole marked (the 3D fig. 10)."""
    from matplotlib.colors import PowerNorm
    from matplotlib.patches import Circle

    ncols = len(pairs)
    fig = _figure(4.2 * ncols + 0.6, 4.9)
    axes = np.atleast_1d(fig.subplots(1, ncols, squeeze=False).ravel())
    h1, h2 = horizontal_axes(vertical)
    per = []
    edges = np.linspace(-1.0, 1.0, bins + 1)
    for ax, (snap, band), lab in zip(axes, pairs, labels):
        normals = snap.cell_data.get("plane_normal")
        if normals is None:
            raise Missing(f"{snap.path.name} has no cell array plane_normal")
        normals = np.asarray(normals, dtype=float)[:, :3]
        ok = snap.valid & np.all(np.isfinite(normals), axis=1) & (np.linalg.norm(normals, axis=1) > 0)
        if region is not None:
            ok &= region.contains(snap.centroids)
        xy = equal_area(normals[ok], vertical)
        w = snap.gdot[ok]
        H, _, _ = np.histogram2d(xy[:, 0], xy[:, 1], bins=[edges, edges], weights=w)
        H = H / H.sum() if H.sum() > 0 else H
        cx = 0.5 * (edges[1:] + edges[:-1])
        inside = (cx[:, None] ** 2 + cx[None, :] ** 2) <= 1.0
        img = np.where(inside, H, np.nan).T
        im = ax.imshow(img, origin="lower", extent=(-1, 1, -1, 1), cmap="magma_r", interpolation="nearest",
                       norm=PowerNorm(0.5, vmin=0.0, vmax=float(np.nanmax(img)) if np.isfinite(img).any() else 1.0))
        ax.add_patch(Circle((0, 0), 1.0, fill=False, color="k", lw=1.0))
        pole = equal_area(band.normal[None, :], vertical)[0]
        if band.boot_normals.size:
            bp = equal_area(band.boot_normals, vertical)
            ax.plot(bp[:, 0], bp[:, 1], ".", color="C0", ms=3, label="bootstrap poles")
        ax.plot(*pole, "o", mfc="none", mec="C0", ms=10, mew=1.8, label="the located band's pole")
        # the weighted mean pole (axial: the principal eigenvector of the weighted orientation tensor)
        nn = normals[ok]
        T = (nn * w[:, None]).T @ nn
        mean_pole = np.linalg.eigh(T)[1][:, -1]
        mp = equal_area(mean_pole[None, :], vertical)[0]
        ax.plot(*mp, "+", color="C2", ms=12, mew=2, label="γ̇-weighted mean normal")
        dip, az = plane_attitude(band.normal, vertical)
        ax.set_title(f"{short_label(lab)}\nband pole: dip {dip:.1f}°, azimuth {az:.0f}°", fontsize=8)
        ax.set_xlim(-1.08, 1.08)
        ax.set_ylim(-1.08, 1.08)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.text(1.04, 0, AXES[h1], fontsize=8, va="center")
        ax.text(0, 1.03, AXES[h2], fontsize=8, ha="center")
        cos_mean = float(abs(mean_pole @ band.normal))
        per.append({"step": snap.step, "density": H, "pole_xy": pole, "mean_normal": mean_pole,
                    "angle_mean_to_pole_deg": float(np.degrees(np.arccos(min(cos_mean, 1.0)))), "n": int(ok.sum())})
    fig.colorbar(im, ax=list(axes), shrink=0.75, fraction=0.04, pad=0.02).set_label(
        "share of the γ̇_max weight per cell", fontsize=8)
    h, lab = axes[0].get_legend_handles_labels()
    fig.legend(h, lab, loc="lower center", ncol=3, fontsize=7, frameon=False)
    fig.suptitle(f"Shear-plane normals weighted by γ̇_max, equal-area lower hemisphere (3D fig. 10); up: "
                 f"{AXES[vertical]}\n(a pole plots opposite its plane's dip direction; colour: square root scale)",
                 fontsize=9)
    return {"states": per, "vertical": vertical, "_paths": [_save(fig, path, dpi)]}


def fig_mean_D(run: RunData, rows: Sequence[Dict[str, Any]], path: Path, *, dpi: int = 110) -> Dict[str, Any]:
    """Mean D of the regions against time: from the VTU simplices, and stats.csv's columns where recorded."""
    if not rows:
        raise Missing("no 3D step with a cell array D")
    regions = list(dict.fromkeys(r["region"] for r in rows))
    comps = ("D11", "D22", "D33", "D12", "D13", "D23")
    fig = _figure(6.8 * len(regions), 4.6)
    axes = np.atleast_1d(fig.subplots(1, len(regions), squeeze=False).ravel())
    out: Dict[str, Any] = {"regions": regions}
    for ax, reg in zip(axes, regions):
        rs = sorted((r for r in rows if r["region"] == reg), key=lambda r: r["time"])
        t = np.array([r["time"] for r in rs])
        out[reg] = {"time": t}
        for k, comp in enumerate(comps):
            y = np.array([r[comp] for r in rs])
            out[reg][comp] = y
            ax.plot(t, y, "-o" if k < 3 else ":", ms=3, lw=1.4 if k < 3 else 1.0, color=f"C{k}", label=comp)
            col = run.column(stat_column(reg, comp, "mean"))
            if col is not None and run.stats is not None and "time" in run.stats:
                ax.plot(run.stats["time"], col, "x", color=f"C{k}", ms=5)
        bc = run.column("D22_bc")
        if bc is not None and reg != "all" and run.stats is not None:
            ax.plot(run.stats["time"], bc, "k--", lw=1.0, label="D22_bc (eq. 17)")
        ax.axhline(0.0, color="0.6", lw=0.6)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("mean D (1/s)")
        ax.set_title(f"region {reg}", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=2)
    fig.suptitle("Mean rate of deformation D of the regions (lines: the VTU simplices; x: stats.csv)", fontsize=9)
    fig.tight_layout()
    out["_paths"] = [_save(fig, path, dpi)]
    return out
