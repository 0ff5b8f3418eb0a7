"""What `reftri inspect` writes besides the figures: ``index.html``, ``inspect.json``, ``band.csv``, ``inspect.log``.

`InspectResult` holds what an inspection made (figure files by registry key, the arrays each figure plotted,
the problems, the band per step); the writers here turn it into files, the captions and order from
`reftri.analysis.figure_registry.REGISTRY`.
"""
from __future__ import annotations

import csv
import html
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np

from reftri import __version__
from reftri.analysis.figure_registry import REGISTRY
from reftri.analysis.rundata import RunData


@dataclass
class InspectResult:
    """What `inspect_run` made: figure paths, the arrays each figure plotted, and the problems."""

    out: Path
    figures: Dict[str, List[Path]] = field(default_factory=dict)
    data: Dict[str, Any] = field(default_factory=dict)
    problems: List[str] = field(default_factory=list)
    info: List[str] = field(default_factory=list)
    bands: List[Dict[str, Any]] = field(default_factory=list)
    index: Optional[Path] = None

    def all_files(self) -> List[Path]:
        return [p for ps in self.figures.values() for p in ps]


def band_rows(run: RunData, bands: Dict[int, Any]) -> List[Dict[str, Any]]:
    """One row per step with a located band: step, time, axial strain and the band's numbers."""
    rows = []
    for i in sorted(bands):
        e = run.entries[i]
        row = {"step": e.step, "time": e.time, "axial_strain": run.value("axial_strain", e)}
        row.update({k: v for k, v in bands[i].as_dict().items()
                    if not isinstance(v, list) or k in ("normal", "point")})
        rows.append(row)
    return rows


def write_band_csv(path: Path, rows: List[Dict[str, Any]]) -> None:
    if not rows:
        return
    cols: List[str] = []
    for r in rows:
        for k, v in r.items():
            if k not in cols and not isinstance(v, (list, tuple, dict)):
                cols.append(k)
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols, extrasaction="ignore", lineterminator="\n")
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in cols})


def write_inspect_json(path: Path, res: InspectResult, run: RunData, mask_source: Optional[str],
                       seconds: float) -> None:
    from reftri.io.vtu import write_json

    write_json(path, {
        "reftri_version": __version__, "run": str(run.root), "n_steps": len(run.entries),
        "problems": run.problems, "info": run.info, "states": res.data.get("states"),
        "mask_ids": res.data.get("mask_ids"), "mask_source": mask_source, "band": res.bands,
        "figures": {k: [p.name for p in v] for k, v in res.figures.items()},
        "seconds": round(seconds, 2),
    })


def _pct_text(eps: float) -> str:
    if not np.isfinite(eps):
        return ""
    v = 100.0 * eps
    return f"{0.0 if abs(v) < 5e-3 else v:.2f} %"


def write_index(res: InspectResult, run: RunData, mask_source: Optional[str] = None) -> Path:
    """index.html: the figures with captions, the problems, the states and the band table."""
    e = html.escape
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'><title>reftri inspect</title>",
        "<style>body{font-family:sans-serif;max-width:1300px;margin:1em auto;padding:0 1em}"
        "img{max-width:100%;border:1px solid #ccc;margin:4px 0}table{border-collapse:collapse;font-size:90%}"
        "td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}.prob{color:#a40}"
        ".grid{display:flex;flex-wrap:wrap;gap:6px}.grid img{max-width:32%}</style></head><body>",
        f"<h1>reftri inspect: {e(str(run.root))}</h1>",
        f"<p>reftri {e(__version__)}; {len(run.entries)} VTU steps; regions: "
        f"{e(', '.join(run.stats_regions) or 'none')}; statistics region used: {e(run.stat_region)}.</p>",
    ]
    if res.problems:
        parts.append("<h2>Missing or damaged</h2><ul>" + "".join(f"<li class='prob'>{e(p)}</li>"
                                                               for p in res.problems) + "</ul>")
    if res.info:
        parts.append("<ul>" + "".join(f"<li>{e(p)}</li>" for p in res.info) + "</ul>")
    states = res.data.get("states") or []
    if states:
        parts.append("<h2>States</h2><table><tr><th>state</th><th>step</th><th>time (s)</th>"
                     "<th>axial strain</th></tr>")
        for k, s in enumerate(states):
            eps = s["axial_strain"]
            parts.append(f"<tr><td>{k + 1}</td><td>{s['step']}</td><td>{s['time']:.4g}</td>"
                         f"<td>{_pct_text(eps)}</td></tr>")
        parts.append("</table>")
    if mask_source:
        parts.append(f"<p>Mask (fig. 11): particle ids {e(str(res.data.get('mask_ids')))}, {e(mask_source)}.</p>")
    for spec in REGISTRY:
        paths = res.figures.get(spec.key)
        if not paths:
            continue
        cap = spec.caption
        parts.append(f"<h2>{e(cap.split(':')[0] if cap else spec.key)}</h2><p>{e(cap)}</p>")
        cls = " class='grid'" if len(paths) > 2 else ""
        parts.append(f"<div{cls}>" + "".join(
            f"<a href='{e(p.name)}'><img src='{e(p.name)}' alt='{e(p.name)}'></a>" for p in paths) + "</div>")
    if res.bands:
        three = any(b.get("dim") == 3 for b in res.bands)
        extra = "<th>dip (deg)</th><th>dip azimuth (deg)</th>" if three else ""
        parts.append("<h2>Band per step</h2><table><tr><th>step</th><th>axial strain</th><th>band</th>"
                     "<th>normal angle (deg)</th>" + extra + "<th>thickness (d)</th><th>parallel bands</th>"
                     "<th>strength</th></tr>")
        for b in res.bands:
            eps = b.get("axial_strain", float("nan"))
            att = (f"<td>{b['dip_deg']:.1f} [{b['dip_ci_lo']:.1f}, {b['dip_ci_hi']:.1f}]</td>"
                   f"<td>{b['azimuth_deg']:.0f} [{b['azimuth_ci_lo']:.0f}, {b['azimuth_ci_hi']:.0f}]</td>"
                   if three else "")
            parts.append(
                f"<tr><td>{b['step']}</td><td>{_pct_text(eps)}</td>"
                f"<td>{'dominant' if b['dominant'] else ('competing' if b['detected'] else 'none')}</td>"
                f"<td>{b['angle_deg']:.1f} ± {b['angle_std']:.1f}</td>{att}"
                f"<td>{b['thickness_d']:.1f} ± {b['thickness_d_std']:.1f}</td><td>{b['n_bands']}</td>"
                f"<td>{b['strength']:.2f}</td></tr>")
        note = ("<p>3D: dip of the band plane from the horizontal and azimuth of its dip direction about the "
                "loading axis (the most compressive mean D_ii), 95 % bootstrap intervals.</p>" if three else "")
        parts.append("</table>" + note + "<p>Numbers: <a href='band.csv'>band.csv</a>, "
                     "<a href='inspect.json'>inspect.json</a>.</p>")
    parts.append("</body></html>")
    path = res.out / "index.html"
    path.write_text("\n".join(parts))
    return path
