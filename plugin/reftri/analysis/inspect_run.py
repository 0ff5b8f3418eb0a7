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
  axial strain) and ``band_profiles.png`` (the gdot_max profiles across it); see `reftri.band`.

Python: ``reftri.analysis.inspect_run.inspect_run(run_dir)`` does the same and returns an
`InspectResult` whose ``data`` holds the arrays every figure plotted.
``make_demo_run(out)`` writes a small synthetic biaxial-like run (a band at 55 deg
nucleating from parallel bands) to try it on. `run_paraview` runs the ParaView
script shipped with the package (``paraview_state.py``, see `paraview_script`).

The series in pyvista, three lines (load the PVD, last step, plot gdot_max)::

    import pyvista as pv
    reader = pv.get_reader("RUN_DIR/reftri.pvd"); reader.set_active_time_point(len(reader.time_values) - 1)
    reader.read()[0].plot(scalars="gdot_max", cpos="xy", cmap="viridis", show_edges=False)

This module imports neither pyvista, vtk nor matplotlib at import time.
"""
from __future__ import annotations

import argparse
import html
import json
import math
import os
import re
import shutil
import subprocess
import sys
import time as _time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from reftri import __version__

__all__ = [
    "make_demo_run", "RunData", "Snapshot", "InspectResult", "inspect_run", "choose_states",
    "paraview_script", "paraview_command", "run_paraview", "configure_parser", "run",
]

FIGURES = ("fig6", "fig8b", "fig9", "fig10", "fig11", "fig13", "fig14", "band")


class Missing(Exception):
    """Data a figure needs is not in the run folder: the figure is skipped with this message."""


# =============================================================================== demo run
def _demo_field(x: np.ndarray, t: float, p: Dict[str, float], rng: np.random.Generator, rattler: np.ndarray,
                noise: bool = True) -> np.ndarray:
    """Velocities of the demo: homogeneous compression + a 55 deg band nucleating from parallel bands."""
    d = x.shape[1]
    tau = t / p["T"]
    H = p["H0"] - 2.0 * p["v_bc"] * t
    centre = np.array(p["centre"][:d])
    r = x - centre
    share = 1.0 / (1.0 + math.exp(-(tau - 0.5) / 0.07))  # platen motion taken up by the main band
    nucleation = math.exp(-(((tau - 0.28) / 0.13) ** 2))  # parallel bands, both directions, then gone
    rate = 2.0 * p["v_bc"] / H  # -D22 of the boundary estimate (eq. 17)
    v = np.zeros_like(x)
    # the platens' approach is shared: main band 0.8 share, parallel bands 0.67 nucleation, the rest homogeneous
    d22 = -max(1.0 - 0.8 * share - 0.666 * nucleation, 0.1) * rate
    d11 = -d22 * (0.9 + 0.3 * share)
    v[:, 0] = d11 * r[:, 0]
    v[:, 1] = d22 * r[:, 1]
    if d == 3:
        v[:, 2] = 0.0
    b = math.radians(p["angle"])
    T = p["thickness"]
    lam0 = 2.0 * p["v_bc"] / (T * math.cos(b))
    for sign, ang in ((1.0, b), (-1.0, math.pi - b)):  # the conjugate band is the mirror image: -lam
        n = np.zeros(d)
        tv = np.zeros(d)
        n[0], n[1] = math.cos(ang), math.sin(ang)
        tv[0], tv[1] = math.sin(ang), -math.cos(ang)
        s = r @ n
        for off in (-0.3 * p["W0"], 0.0, 0.3 * p["W0"]):
            lam = sign * 0.2 * nucleation * lam0 * (1.0 if sign > 0 else 0.85)
            if sign > 0 and off == 0.0:
                lam += 0.8 * share * lam0
            half = 0.5 * T * (1.0 if (sign > 0 and off == 0.0) else 0.6)
            if lam != 0.0:
                v += lam * np.clip(s - off, -half, half)[:, None] * tv[None, :]
    if noise:
        sig = 0.01 * p["v_bc"] * np.where(rattler, 40.0, 1.0)
        v += rng.normal(size=x.shape) * sig[:, None]
    return v


def make_demo_run(
    out,
    *,
    n_particles: int = 2500,
    n_steps: int = 12,
    count: int = 1500,
    mode: str = "persistent",
    dim: int = 2,
    band_angle: float = 55.0,
    band_thickness_d: float = 10.0,
    edge_diameters: float = 4.0,
    final_strain: float = 0.12,
    rattler_fraction: float = 0.03,
    scalars: bool = True,
    seed: int = 0,
    progress: bool = False,
) -> Path:
    """Write a small synthetic biaxial-like run folder with `reftri.Tracker`; returns its path.

    A W0 x H0 = 1 x 2 specimen (3D: 1 x 2 x 0.3, vertical y) of random disks is
    compressed by platens moving at v_bc each (10 % axial strain per second, like
    the paper's virtual time). A shear band with normal at `band_angle` deg
    (theta convention: theta_max = band_angle in it) and `band_thickness_d` mean
    diameters nucleates: parallel bands in both conjugate directions (tau = t/T
    about 0.3), then the one through the centre takes over (tau > 0.5), from the
    ideal band field v = lam clip(x . n, -T/2, T/2) t (method.md eqs. 12-13).
    Rattlers (`rattler_fraction`, coordination 1, excluded) get 40x the velocity
    noise, which shows in the Delaunay simplices (figs. 13, 14). The platens'
    approach is shared between the bands and a homogeneous compression, so the
    whole-specimen mean D22 follows -2 v_bc/H; the 'middle' window, crossed by the
    band, is more compressive (the demo has no bulging sides). With `scalars`,
    the boundary columns axial_strain, volumetric_strain, stress_ratio, H, W, v_bc,
    D22_bc and area_fraction are synthetic but shaped like a dense specimen's
    (peak then softening; contraction then dilation).
    """
    from reftri import Box, Frame
    from reftri.io.sinks import run_folder_tracker

    out = Path(out)
    rng = np.random.default_rng(seed)
    W0, H0, Z0 = 1.0, 2.0, 0.3
    vol = W0 * H0 * (Z0 if dim == 3 else 1.0)
    a = (vol / n_particles) ** (1.0 / dim)  # lattice spacing
    axes = [np.arange(0.5 * a, L, a) for L in ((W0, H0) if dim == 2 else (W0, H0, Z0))]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, dim)
    x = grid + rng.uniform(-0.25 * a, 0.25 * a, grid.shape)
    n = x.shape[0]
    radii = 0.5 * a * rng.uniform(0.7, 1.0, n)
    ids = np.arange(n, dtype=np.int64) * 2 + 1
    rattler = rng.random(n) < rattler_fraction
    coordination = np.where(rattler, 1, 4)
    d_mean = 2.0 * radii.mean()
    v_bc = 0.05 * H0  # 2 v_bc / H0 = 0.1 per second
    T = final_strain * H0 / (2.0 * v_bc)
    p = {"T": T, "H0": H0, "W0": W0, "v_bc": v_bc, "centre": (0.5 * W0, 0.5 * H0, 0.5 * Z0),
         "angle": band_angle, "thickness": band_thickness_d * d_mean}
    regions = {"middle": Box((0.15 * W0, 0.25 * H0), (0.85 * W0, 0.75 * H0))}
    tracker = run_folder_tracker(edge_length=edge_diameters * d_mean, count=count, out=str(out), regions=regions,
                                 mode=mode, seed=seed, overwrite=True)
    times = np.linspace(0.0, T, n_steps)
    it = range(n_steps)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="demo run", unit="step", file=sys.stderr)
    for k in it:
        t = float(times[k])
        v = _demo_field(x, t, p, rng, rattler)
        H = H0 - 2.0 * v_bc * t
        e = 2.0 * v_bc * t / H0  # compressive axial strain magnitude
        sc = {}
        if scalars:
            ratio = 1.0 + 2.2 * (1.0 - math.exp(-e / 0.008)) * (0.55 + 0.45 * math.exp(-max(e - 0.03, 0.0) / 0.025))
            ed = max(e - 0.004, 0.0)
            ev = -0.5 * e + 0.9 * ed * ed / (ed + 0.01)  # contraction, then dilation
            Wt = float(np.ptp(x[:, 0]) + 2 * radii.mean())
            area = float(np.sum(np.pi * radii ** 2)) if dim == 2 else float(np.sum(4.0 / 3.0 * np.pi * radii ** 3))
            sc = {"axial_strain": -e, "volumetric_strain": ev, "stress_ratio": ratio, "H": H, "W": Wt,
                  "v_bc": v_bc, "D22_bc": -2.0 * v_bc / H,
                  "area_fraction": area / (Wt * H * (Z0 if dim == 3 else 1.0))}
        frame = Frame(ids, x.copy(), v, radii, time=t, step=k * 1000, source=f"demo step {k}",
                      extra={"coordination": coordination})
        tracker.step(frame, scalars=sc)
        if k + 1 < n_steps:  # move the particles with the smooth field to the next output
            dt = (times[k + 1] - t) / 4.0
            for j in range(4):
                x = x + dt * _demo_field(x, t + j * dt, p, rng, rattler, noise=False)
    tracker.close({"demo": {"band_angle": band_angle, "band_thickness": p["thickness"],
                            "band_thickness_d": band_thickness_d, "mean_diameter": d_mean, "dim": dim}})
    return out


# =============================================================================== reading a run
@dataclass
class Entry:
    """One output step of the series: its VTU (listed in the PVD, or found) and CSV row."""

    step: int
    time: float
    path: Path
    row: Optional[int] = None  #: row index in stats.csv, if the step is there


@dataclass
class Snapshot:
    """The content of one VTU: particles (points) and simplices (cells) with their arrays."""

    step: int
    time: float
    path: Path
    dim: int
    x: np.ndarray  #: (N, d) particle centres
    ids: np.ndarray
    radii: np.ndarray
    velocity: Optional[np.ndarray]  #: (N, d) or None
    excluded: np.ndarray  #: (N,) bool rattler/excluded flags
    cells: np.ndarray  #: (M, d+1) vertex indices
    cell_data: Dict[str, np.ndarray]
    point_data: Dict[str, np.ndarray]
    problems: List[str] = field(default_factory=list)

    @property
    def centroids(self) -> np.ndarray:
        if self.cells.size == 0:
            return np.empty((0, self.dim))
        return self.x[self.cells].mean(axis=1)

    @property
    def gdot(self) -> np.ndarray:
        g = self.cell_data.get("gdot_max")
        if g is None:
            raise Missing(f"{self.path.name} has no cell array gdot_max")
        return np.asarray(g, dtype=float).reshape(-1)

    @property
    def valid(self) -> np.ndarray:
        """Simplices neither degenerate nor missing a vertex, with finite gdot_max (when present)."""
        m = self.cells.shape[0]
        ok = np.ones(m, dtype=bool)
        if "flag" in self.cell_data:
            ok &= (np.asarray(self.cell_data["flag"]).astype(np.int64).reshape(-1) & 6) == 0
        if "gdot_max" in self.cell_data:
            ok &= np.isfinite(self.gdot)
        return ok

    @property
    def mean_diameter(self) -> float:
        return float(2.0 * np.mean(self.radii)) if self.radii.size else float("nan")

    def tensor(self, name: str, i: int, j: int) -> np.ndarray:
        """Component (i, j) (0-based) of a 9-component tensor cell array such as D."""
        a = self.cell_data.get(name)
        if a is None:
            raise Missing(f"{self.path.name} has no cell array {name}")
        a = np.asarray(a, dtype=float)
        return a.reshape(a.shape[0], -1)[:, 3 * i + j]

    def theta_deg(self, plane_axes: Tuple[int, int] = (0, 1)) -> np.ndarray:
        """Shear plane normal angles in [0, 180) deg: 2D `theta_deg`; 3D the projection of `plane_normal`."""
        if self.dim == 2:
            if "theta_deg" in self.cell_data:
                return np.asarray(self.cell_data["theta_deg"], dtype=float).reshape(-1)
            if "theta" in self.cell_data:
                return np.degrees(np.asarray(self.cell_data["theta"], dtype=float).reshape(-1))
        n = self.cell_data.get("plane_normal")
        if n is None:
            raise Missing(f"{self.path.name} has neither theta nor plane_normal")
        n = np.asarray(n, dtype=float)
        a = np.degrees(np.arctan2(n[:, plane_axes[1]], n[:, plane_axes[0]])) % 180.0
        return np.where(a >= 180.0, 0.0, a)

    def shear_direction(self) -> np.ndarray:
        """(M, d) unit vectors along the shear flow (cell array shear_direction, or from theta)."""
        t = self.cell_data.get("shear_direction")
        if t is not None:
            return np.asarray(t, dtype=float)[:, : self.dim]
        if "theta" in self.cell_data:
            th = np.asarray(self.cell_data["theta"], dtype=float)
            return np.stack([np.sin(th), -np.cos(th)], axis=1)
        raise Missing(f"{self.path.name} has no shear_direction")

    def frame(self):
        """The particles as a `reftri.Frame` (for masks and recomputation)."""
        from reftri.core.frame import Frame

        v = self.velocity
        if v is not None and not np.all(np.isfinite(v)):
            v = None
        r = np.where(np.isfinite(self.radii) & (self.radii > 0), self.radii, 1.0)
        return Frame(self.ids, self.x, v, r, time=self.time, step=self.step, source=self.path.name)

    def plane_axes(self) -> Tuple[int, int]:
        """The two axes of largest extent (2D: (0, 1))."""
        if self.dim == 2:
            return (0, 1)
        ext = np.ptp(self.x, axis=0)
        return tuple(sorted(np.argsort(ext)[-2:].tolist()))  # type: ignore[return-value]


def read_snapshot(path: Path, step: Optional[int] = None, time: Optional[float] = None) -> Snapshot:
    """Read one VTU written by the tracker (meshio, no vtk). Raises on unreadable files."""
    import meshio

    path = Path(path)
    mesh = meshio.read(str(path))
    block = None
    for i, cb in enumerate(mesh.cells):
        if cb.type in ("triangle", "tetra"):
            block = i
            break
    problems: List[str] = []
    pts = np.asarray(mesh.points, dtype=float)
    if block is None:
        cells = np.empty((0, 3), dtype=np.int64)
        dim = 2 if pts.shape[1] == 2 or np.allclose(pts[:, 2], 0.0) else 3
        cell_data: Dict[str, np.ndarray] = {}
        problems.append(f"{path.name}: no triangle/tetra cells")
    else:
        cb = mesh.cells[block]
        cells = np.asarray(cb.data, dtype=np.int64)
        dim = 2 if cb.type == "triangle" else 3
        cell_data = {k: np.asarray(v[block]) for k, v in mesh.cell_data.items() if len(v) > block}
    x = pts[:, :dim]
    pd = {k: np.asarray(v) for k, v in mesh.point_data.items()}
    n = x.shape[0]
    if "id" in pd:
        ids = pd["id"].astype(np.int64).reshape(-1)
    else:
        ids = np.arange(n, dtype=np.int64)
        problems.append(f"{path.name}: no point array id (using point order)")
    if "radius" in pd:
        radii = pd["radius"].astype(float).reshape(-1)
    else:
        radii = np.full(n, np.nan)
        problems.append(f"{path.name}: no point array radius")
    vel = pd.get("velocity")
    if vel is not None:
        vel = np.asarray(vel, dtype=float)[:, :dim]
    else:
        problems.append(f"{path.name}: no point array velocity")
    excluded = pd["excluded"].astype(bool).reshape(-1) if "excluded" in pd else np.zeros(n, dtype=bool)
    if step is None:
        m = re.search(r"_(\d+)\.vtu$", path.name)
        step = int(m.group(1)) if m else 0
    return Snapshot(step=int(step), time=float(time) if time is not None else float("nan"), path=path, dim=dim,
                    x=x, ids=ids, radii=radii, velocity=vel, excluded=excluded, cells=cells, cell_data=cell_data,
                    point_data=pd, problems=problems)


def read_stats(path: Path) -> Dict[str, np.ndarray]:
    """stats.csv as float columns; unparsable entries become NaN (a damaged row does not break a column)."""
    import csv

    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows:
        return {}
    header = rows[0]
    cols: Dict[str, np.ndarray] = {}
    body = rows[1:]
    for j, name in enumerate(header):
        vals = []
        for r in body:
            v = r[j] if j < len(r) else ""
            try:
                vals.append(float(v) if v not in ("", None) else np.nan)
            except ValueError:
                vals.append(np.nan)
        cols[name] = np.array(vals, dtype=float)
    return cols


_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?|[-+]?inf|nan"


def _numbers(text: str) -> List[float]:
    text = re.sub(r"\b[A-Za-z_][\w.]*(?=\()", "", text)  # array(, np.float64( ...
    return [float(v) for v in re.findall(_NUM, text)]


def parse_region(text: str):
    """A region from its repr in summary.json (Box, Polygon, ParticlePolygon); None if not reconstructable."""
    from reftri.core.regions import Box, ParticlePolygon, Polygon

    text = str(text).strip()
    m = re.match(r"Box\(lo=(.*), hi=(.*)\)$", text, re.S)
    if m:
        lo, hi = _numbers(m.group(1)), _numbers(m.group(2))
        return Box(tuple(lo), tuple(hi))
    m = re.match(r"ParticlePolygon\(ids=(.*)\)$", text, re.S)
    if m:
        return ParticlePolygon(tuple(int(v) for v in _numbers(m.group(1))))
    m = re.match(r"Polygon\(vertices=(.*)\)$", text, re.S)
    if m:
        v = np.array(_numbers(m.group(1)), dtype=float)
        return Polygon(v.reshape(-1, 2))
    return None


class RunData:
    """A run folder: the complete steps of its series, its statistics and summary, and what is missing.

    Never raises for missing or damaged files: every problem is a line in `problems`.
    """

    def __init__(self, root, *, region=None):
        root = Path(root)
        pvd = None
        if root.is_file() and root.suffix == ".pvd":
            pvd, root = root, root.parent
        self.root = root
        self.problems: List[str] = []
        self.info: List[str] = []
        self.entries: List[Entry] = []
        self.stats: Optional[Dict[str, np.ndarray]] = None
        self.summary: Optional[Dict[str, Any]] = None
        self.regions: Dict[str, Any] = {}
        if not root.is_dir():
            self.problems.append(f"{root} is not a folder")
            return
        sub = self._find_series_folder(root)
        if sub is not None:
            self.info.append(f"the series is in {sub}")
            self.root = root = sub
        self._read_summary()
        self._read_stats()
        self._read_series(pvd)
        self._read_regions(region)

    # ------------------------------------------------------------------ loading
    @staticmethod
    def _find_series_folder(root: Path) -> Optional[Path]:
        """A simulator's output folder may hold the tracker's files in a subfolder (e.g. YADE's reftri/)."""
        def has_series(p: Path) -> bool:
            return any(p.glob("*.pvd")) or (p / "stats.csv").exists() or any(
                q for q in p.glob("*.vtu") if not q.name.startswith("."))

        if has_series(root):
            return None
        subs = [p for p in sorted(root.iterdir()) if p.is_dir() and p.name != "inspect" and has_series(p)]
        pref = [p for p in subs if p.name == "reftri"]
        if pref:
            return pref[0]
        return subs[0] if len(subs) == 1 else None

    def _read_summary(self) -> None:
        p = self.root / "summary.json"
        if not p.exists():
            self.problems.append("summary.json is missing (run still being written, or interrupted): "
                                 "regions and configuration unknown")
            return
        try:
            self.summary = json.loads(p.read_text())
        except Exception as exc:
            self.problems.append(f"summary.json unreadable ({type(exc).__name__}: {exc})")

    def _read_stats(self) -> None:
        p = self.root / "stats.csv"
        if not p.exists():
            self.problems.append("stats.csv is missing: figures 6, 8b and the statistics comparisons are skipped")
            return
        try:
            self.stats = read_stats(p)
        except Exception as exc:
            self.problems.append(f"stats.csv unreadable ({type(exc).__name__}: {exc})")
            return
        if not self.stats or "step" not in self.stats:
            self.problems.append("stats.csv has no rows or no step column")
            self.stats = self.stats or None

    def _read_series(self, pvd: Optional[Path]) -> None:
        from reftri.io.vtu import read_pvd

        name = None
        if self.summary and isinstance(self.summary.get("config"), dict):
            name = self.summary["config"].get("name")
        if pvd is None:
            cands = [p for p in sorted(self.root.glob("*.pvd")) if not p.name.startswith(".")]
            pref = [p for p in cands if p.stem == (name or "reftri")]
            pvd = (pref or cands or [None])[0]
        listed: List[Tuple[float, Path]] = []
        if pvd is not None:
            try:
                listed = read_pvd(pvd)
            except Exception as exc:
                self.problems.append(f"{pvd.name} unreadable ({type(exc).__name__}: {exc}); using the VTU files found")
                pvd = None
        if pvd is None:
            found = [p for p in sorted(self.root.glob("*.vtu")) if not p.name.startswith(".")]
            if found:
                self.problems.append("no .pvd collection: using the VTU files in the folder")
            listed = [(float("nan"), p) for p in found]
        step_row: Dict[int, int] = {}
        if self.stats and "step" in self.stats:
            for i, s in enumerate(self.stats["step"]):
                if np.isfinite(s):
                    step_row[int(s)] = i
        missing = []
        for t, p in listed:
            if not p.exists():
                missing.append(p.name)
                continue
            m = re.search(r"_(\d+)\.vtu$", p.name)
            step = int(m.group(1)) if m else len(self.entries)
            row = step_row.get(step)
            if not np.isfinite(t) and row is not None and "time" in self.stats:
                t = float(self.stats["time"][row])
            self.entries.append(Entry(step, float(t), p, row))
        if missing:
            self.problems.append(f"{len(missing)} VTU files listed in the collection are missing: "
                                 + ", ".join(missing[:5]) + (" ..." if len(missing) > 5 else ""))
        self.entries.sort(key=lambda e: (e.step, e.time))
        if not self.entries:
            self.problems.append("no VTU files: the figures from the simplices (9-14, band) are skipped")
        tmp = [p.name for p in self.root.glob(".*.tmp*")]
        if tmp:
            self.info.append(f"ignored {len(tmp)} temporary file(s) of a run being written")
        if self.stats and "step" in self.stats and self.entries:
            n_rows = int(np.isfinite(self.stats["step"]).sum())
            if n_rows != len(self.entries):
                self.info.append(f"{n_rows} statistics rows, {len(self.entries)} VTU steps")

    def _read_regions(self, override) -> None:
        if override is not None:
            self.regions["middle"] = override
            return
        cfg = (self.summary or {}).get("config") if isinstance(self.summary, dict) else None
        regs = cfg.get("regions") if isinstance(cfg, dict) else None
        if isinstance(regs, dict):
            for k, v in regs.items():
                from reftri.io.schema import region_from_json

                try:
                    r = region_from_json(v) if isinstance(v, dict) else parse_region(v)
                except Exception:
                    r = None
                if r is None:
                    self.problems.append(f"region {k!r} ({str(v)[:60]}) cannot be rebuilt from summary.json")
                else:
                    self.regions[k] = r

    # ------------------------------------------------------------------ access
    def note(self, text: str) -> None:
        """Record a problem once."""
        if text not in self.problems:
            self.problems.append(text)

    #: other names simulator adapters use for the boundary columns (the first present wins)
    ALIASES = {
        "stress_ratio": ("stress_ratio", "sigma_ratio"),
        "volumetric_strain": ("volumetric_strain", "vol_strain", "eps_v"),
    }

    def column(self, name: str) -> Optional[np.ndarray]:
        """A statistics column (float array, one per CSV row), or None if absent or all NaN.

        stress_ratio and volumetric_strain are also found under their aliases (sigma_ratio, vol_strain).
        """
        if not self.stats:
            return None
        for n in self.ALIASES.get(name, (name,)):
            c = self.stats.get(n)
            if c is not None and np.isfinite(c).any():
                if n != name:
                    self.info_once(f"column {n} used as {name}")
                return c
        return None

    def info_once(self, text: str) -> None:
        if text not in self.info:
            self.info.append(text)

    def entry_for(self, step: int) -> Optional[Entry]:
        for e in self.entries:
            if e.step == step:
                return e
        return None

    def value(self, name: str, entry: Optional[Entry]) -> float:
        """A statistics value at a step (NaN if absent)."""
        c = self.column(name)
        if c is None or entry.row is None:
            return float("nan")
        return float(c[entry.row])

    @property
    def stats_regions(self) -> List[str]:
        """Regions with statistics columns: 'all' first."""
        if not self.stats:
            return []
        names = sorted({k[: -len("_n")] for k in self.stats if k.endswith("_n") and k != "R_n"})
        return sorted(names, key=lambda s: (s != "all", s))

    @property
    def stat_region(self) -> str:
        """The region the paper's statistics use: 'middle' when there is one, else 'all'."""
        return "middle" if "middle" in self.stats_regions or "middle" in self.regions else "all"

    def edge_length(self) -> float:
        if self.summary and self.summary.get("edge_length"):
            return float(self.summary["edge_length"])
        c = self.column("edge_length")
        return float(np.nanmedian(c)) if c is not None else float("nan")

    def load(self, entry: Entry) -> Optional[Snapshot]:
        """Read a step's VTU; None (and a problem line) if it is unreadable."""
        import contextlib
        import io

        err = io.StringIO()
        try:
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(err):  # meshio prints, then sys.exit
                snap = read_snapshot(entry.path, entry.step, entry.time)
        except (Exception, SystemExit) as exc:
            why = str(exc) if not isinstance(exc, SystemExit) else " ".join(err.getvalue().split())
            self.problems.append(f"{entry.path.name} unreadable, skipped ({type(exc).__name__}: {why[:160]})")
            return None
        for p in snap.problems:
            if p not in self.problems:
                self.problems.append(p)
        return snap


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


def _parse_floats(text: Optional[str]) -> Optional[List[float]]:
    if text is None or str(text).strip() == "":
        return None
    return [float(v) for v in re.split(r"[,\s]+", str(text).strip()) if v]


def _parse_ints(text: Optional[str]) -> Optional[List[int]]:
    if text is None or str(text).strip() == "":
        return None
    return [int(float(v)) for v in re.split(r"[,\s]+", str(text).strip()) if v]


def _mask_from_band(snap: Snapshot, band) -> List[int]:
    """Particle ids at the corners of a mask over the middle of a located 2D band (paper fig. 11)."""
    from reftri.analysis.band import band_polygon

    corners = band_polygon(band, snap.x)
    ok = ~snap.excluded
    cand = np.flatnonzero(ok) if ok.any() else np.arange(snap.x.shape[0])
    ids = []
    for c in corners:
        j = cand[int(np.argmin(np.sum((snap.x[cand, :2] - c) ** 2, axis=1)))]
        ids.append(int(snap.ids[j]))
    if len(set(ids)) < 3:
        raise Missing("the band is too small for a mask polygon")
    return ids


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
    log: Callable[[str], None] = print,
) -> InspectResult:
    """Make the figures of a run folder (see the module docstring). Never raises for bad data.

    states: step numbers to show (nearest available); strains: axial strains instead;
    n_states: how many evenly spaced states otherwise. mask_ids: particle ids of the
    fig. 11 mask polygon (default: drawn around the middle of the last step's band).
    region: a Box/Polygon overriding the 'middle' region. edge_diameters: fig. 13 edge
    lengths in mean diameters; count: simplices per size. n_boot: bootstrap resamples
    of the band locator. only: subset of FIGURES.
    """
    from reftri.analysis import figures as F
    from reftri.analysis.band import locate_band

    t_start = _time.time()
    run = RunData(run_dir, region=region)
    out = Path(out) if out is not None else run.root / "inspect"
    res = InspectResult(out=out)
    res.problems = run.problems
    res.info = run.info
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        run.problems.append(f"cannot create {out}: {exc}")
        return res
    want = set(only) if only else set(FIGURES)
    unknown = want - set(FIGURES)
    if unknown:
        run.problems.append(f"unknown figure name(s) {sorted(unknown)}; known: {', '.join(FIGURES)}")
    logf = out / "inspect.log"
    log_lines: List[str] = []

    def attempt(name: str, fn: Callable[[], Any]):
        try:
            return fn()
        except Missing as exc:
            run.problems.append(f"{name} skipped: {exc}")
        except Exception as exc:  # report and go on; details in inspect.log
            run.problems.append(f"{name} failed ({type(exc).__name__}: {str(exc)[:200]}); see inspect.log")
            log_lines.append(f"--- {name}\n{traceback.format_exc()}")
        return None

    def add(name: str, r):
        if r is None:
            return
        paths = r.pop("_paths", [])
        res.figures.setdefault(name, []).extend(paths)
        res.data[name] = r

    sel = choose_states(run, n=n_states, steps=states, strains=strains)
    state_labels: Dict[int, str] = {}
    for k, i in enumerate(sel):
        state_labels[i] = F.state_label(run, run.entries[i], k + 1)

    # ------------------------------------------------------------------ figures from the statistics
    if "fig6" in want:
        add("fig6", attempt("fig. 6", lambda: F.fig6_response(run, sel, out / "fig06_response.png", dpi=dpi)))
    if "fig8b" in want:
        add("fig8b", attempt("fig. 8b", lambda: F.fig8b_d22(run, out / "fig08b_D22.png", dpi=dpi)))

    # ------------------------------------------------------------------ one pass over the series
    snaps: Dict[int, Snapshot] = {}
    bands: Dict[int, Any] = {}
    mask_rows: List[Dict[str, float]] = []
    need_series = want & {"fig9", "fig10", "fig11", "fig13", "fig14", "band"}
    mask: Optional[List[int]] = list(mask_ids) if mask_ids else None
    mask_source = "given (--mask-ids)" if mask else None
    edge = run.edge_length()

    def band_of(s: Snapshot):
        # leave out the edge strip (flexible boundaries shear fast there): half a simplex edge from the hull
        margin = 0.5 * (edge if np.isfinite(edge) and edge > 0 else 4.0 * s.mean_diameter)
        return locate_band(s.centroids, s.gdot, mean_diameter=s.mean_diameter, valid=s.valid, n_boot=n_boot,
                           seed=seed, margin=margin if np.isfinite(margin) else 0.0, hull_points=s.x)

    def mask_from(i: int, s: Snapshot) -> bool:
        nonlocal mask, mask_source
        b = bands[i]
        try:
            mask = _mask_from_band(s, b)
        except (Missing, ValueError) as exc:
            run.problems.append(f"fig. 11 mask: {exc}")
            return False
        mask_source = f"drawn around the middle of the band at step {s.step}"
        return True

    def collect_mask(i: int, s: Snapshot) -> None:
        e = run.entries[i]
        r = attempt(f"fig. 11 at step {e.step}", lambda: F.mask_statistics(s, mask))
        if r is not None:
            r["index"] = i
            r["axial_strain"] = run.value("axial_strain", e)
            mask_rows.append(r)

    def progress_bar(n: int, what: str):
        if not progress:
            return None
        from tqdm import tqdm

        return tqdm(total=n, desc=what, unit="step", file=sys.stderr, disable=n < 2)

    need_bands = bool(want & {"band", "fig9", "fig11"})
    if need_series and run.entries:
        order = list(range(len(run.entries)))
        last = order[-1]
        # the last readable step first: its band draws the default mask (the paper's steady-state band)
        for i in reversed(order):
            s = run.load(run.entries[i])
            if s is not None:
                last = i
                snaps[i] = s
                break
        if "fig11" in want and mask is None and last in snaps and "gdot_max" in snaps[last].cell_data:
            s = snaps[last]
            bands[last] = attempt("band at the last step", lambda: band_of(s))
            if bands[last] is not None and bands[last].dominant:
                mask_from(last, s)
        bar = progress_bar(len(order), "reftri inspect")
        for i in order:
            e = run.entries[i]
            s = snaps.get(i) or run.load(e)
            if bar is not None:
                bar.update(1)
            if s is None:
                continue
            if i in sel:
                snaps[i] = s
            elif i != last:
                snaps.pop(i, None)
            if need_bands and bands.get(i) is None and "gdot_max" in s.cell_data and s.cells.size:
                b = attempt(f"band at step {e.step}", lambda: band_of(s))
                if b is not None:
                    bands[i] = b
            if "fig11" in want and mask is not None:
                collect_mask(i, s)
        if bar is not None:
            bar.close()
        bands = {k: v for k, v in bands.items() if v is not None}
        if "fig11" in want and mask is None:
            # no single dominant band at the end: the latest step that has one, then a second pass
            dom = [i for i in sorted(bands) if bands[i].dominant]
            if dom:
                j = dom[-1]
                s = snaps.get(j) or run.load(run.entries[j])
                if s is not None and mask_from(j, s):
                    run.note(f"fig. 11: no single dominant band at the last step; the mask follows the band "
                             f"of step {s.step}, the latest with one")
                    bar = progress_bar(len(order), "fig. 11 mask")
                    for i in order:
                        s = snaps.get(i) or run.load(run.entries[i])
                        if bar is not None:
                            bar.update(1)
                        if s is not None:
                            collect_mask(i, s)
                    if bar is not None:
                        bar.close()
            else:
                run.note("fig. 11: no step has a single dominant band to draw the mask from: give --mask-ids")
        if last not in sel:
            snaps.pop(last, None)
        if snaps and "gdot_max" not in next(iter(snaps.values())).cell_data:
            run.problems.append("the VTU files have no gdot_max cell array")

    shown = [i for i in sel if i in snaps]
    if need_series and run.entries and not shown:
        run.problems.append("none of the chosen states could be read")

    # ------------------------------------------------------------------ figures from the simplices
    if "fig9" in want and shown:
        add("fig9", attempt("fig. 9", lambda: F.fig9_segments(
            run, [snaps[i] for i in shown], [state_labels[i] for i in shown], out / "fig09_segments.png",
            bands=[bands.get(i) for i in shown], mask_ids=mask, dpi=dpi)))
        if use_pyvista:
            ok, why = pyvista_available()
            if ok:
                paths = []
                for i in shown:
                    p = attempt(f"fig. 9 (pyvista) at step {snaps[i].step}", lambda: F.fig9_pyvista(
                        snaps[i], state_labels[i], out / f"fig09_pyvista_{snaps[i].step:09d}.png",
                        edge_length=run.edge_length(), mask_ids=mask))
                    if p is not None:
                        paths.append(p)
                if paths:
                    res.figures.setdefault("fig9_pyvista", []).extend(paths)
            else:
                run.problems.append(f"fig. 9 (pyvista) skipped: {why}")
    if "fig10" in want and shown:
        add("fig10", attempt("fig. 10", lambda: F.fig10_directions(
            run, [snaps[i] for i in shown], [state_labels[i] for i in shown], out / "fig10_directions.png",
            dpi=dpi)))
    if "fig11" in want:
        if mask is None:
            run.note("fig. 11 skipped: no mask (give --mask-ids)")
        elif mask_rows:
            add("fig11", attempt("fig. 11", lambda: F.fig11_mask(run, mask_rows, mask, mask_source,
                                                                 out / "fig11_mask.png", dpi=dpi)))
    two = ([shown[1] if len(shown) >= 3 else shown[0], shown[-1]] if shown else [])
    two = list(dict.fromkeys(two))
    if "fig13" in want and two:
        add("fig13", attempt("fig. 13", lambda: F.fig13_size_effect(
            run, [snaps[i] for i in two], [state_labels[i] for i in two], out / "fig13_size_effect.png",
            edge_diameters=edge_diameters, count=count, seed=seed, dpi=dpi)))
    if "fig14" in want and two:
        add("fig14", attempt("fig. 14", lambda: F.fig14_symbols(
            run, snaps[two[0]], state_labels[two[0]], out / "fig14_D22_symbols.png", dpi=dpi)))
    if "band" in want and bands:
        add("band", attempt("band figures", lambda: F.fig_band(
            run, bands, {i: state_labels[i] for i in shown}, out, dpi=dpi)))
        for i in sorted(bands):
            e = run.entries[i]
            row = {"step": e.step, "time": e.time, "axial_strain": run.value("axial_strain", e)}
            row.update({k: v for k, v in bands[i].as_dict().items()
                        if not isinstance(v, list) or k in ("normal", "point")})
            res.bands.append(row)
        _write_band_csv(out / "band.csv", res.bands)
    if paraview:
        shot = out / "paraview.png"
        try:
            cp = run_paraview(run.root, screenshot=shot)
            if cp.returncode != 0:  # once more: xvfb-run -a can race with another X server starting
                cp = run_paraview(run.root, screenshot=shot)
            if cp.returncode == 0 and shot.exists():
                res.figures["paraview"] = [shot]
            else:
                run.problems.append(f"ParaView screenshot failed (exit {cp.returncode}): "
                                    + (cp.stderr or cp.stdout or "")[-300:].strip())
        except Exception as exc:
            run.problems.append(f"ParaView screenshot failed: {exc}")

    res.data["states"] = [{"index": i, "step": run.entries[i].step, "time": run.entries[i].time,
                           "axial_strain": run.value("axial_strain", run.entries[i]), "label": state_labels[i]}
                          for i in sel]
    res.data["mask_ids"] = mask
    if log_lines:
        logf.write_text("\n".join(log_lines))
    _write_json(out / "inspect.json", {
        "reftri_version": __version__, "run": str(run.root), "n_steps": len(run.entries),
        "problems": run.problems, "info": run.info, "states": res.data["states"], "mask_ids": mask,
        "mask_source": mask_source, "band": res.bands,
        "figures": {k: [p.name for p in v] for k, v in res.figures.items()},
        "seconds": round(_time.time() - t_start, 2),
    })
    res.index = write_index(res, run, mask_source)
    return res


def _write_json(path: Path, obj) -> None:
    from reftri.io.vtu import write_json

    write_json(path, obj)


def _write_band_csv(path: Path, rows: List[Dict[str, Any]]) -> None:
    import csv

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


_CAPTIONS = {
    "fig6": "Fig. 6: stress ratio and volumetric strain against axial strain; the chosen states are numbered.",
    "fig8b": "Fig. 8b: mean (with its confidence interval) and standard deviation of D22 over the simplices, "
             "whole specimen and middle portion, with the boundary estimate -2 v_bc/H(t) (eq. 17).",
    "fig9": "Fig. 9: a segment at each simplex centre along the shear flow direction, length proportional "
            "to gdot_max (scale per state), over the particles; dashed: the located band, blue: the mask.",
    "fig9_pyvista": "Fig. 9 (pyvista): rendered offscreen, one image per state.",
    "fig10": "Fig. 10: histograms of the shear direction theta_max, unweighted and weighted by gdot_max; "
             "the weighted means on [0, 90) and [90, 180) deg are marked.",
    "fig11": "Fig. 11: mean and standard deviation of gdot_max inside the mask polygon whose vertices are "
             "attached to particles (it deforms with the specimen).",
    "fig13": "Fig. 13: mean and standard deviation of D22 against the simplex edge length (random simplices "
             "recomputed from the stored particles; Delaunay of all centres as the smallest).",
    "fig14": "Fig. 14: D22 symbol maps (circle: positive, square: negative, area proportional to |D22|, scale "
             "per panel) for the run's simplices and for Delaunay triangles; red dots: rattlers.",
    "band": "The band (beyond the paper): orientation (normal angle, theta convention) and thickness against axial strain, "
            "with bootstrap standard deviations; the number of parallel bands shows nucleation. Red: one "
            "dominant band; orange: the strongest of competing bands (e.g. a crossed X); grey: no band. "
            "Profiles: mean gdot_max across the band at the chosen states (FWHM shaded).",
    "paraview": "ParaView: pvpython, offscreen, screenshot of the last step from paraview_state.py.",
}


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
    for name in ("fig6", "fig8b", "fig9", "fig9_pyvista", "fig10", "fig11", "fig13", "fig14", "band", "paraview"):
        paths = res.figures.get(name)
        if not paths:
            continue
        cap = _CAPTIONS.get(name, "")
        parts.append(f"<h2>{e(cap.split(':')[0] if cap else name)}</h2><p>{e(cap)}</p>")
        cls = " class='grid'" if len(paths) > 2 else ""
        parts.append(f"<div{cls}>" + "".join(
            f"<a href='{e(p.name)}'><img src='{e(p.name)}' alt='{e(p.name)}'></a>" for p in paths) + "</div>")
    if res.bands:
        parts.append("<h2>Band per step</h2><table><tr><th>step</th><th>axial strain</th><th>band</th>"
                     "<th>normal angle (deg)</th><th>thickness (d)</th><th>parallel bands</th>"
                     "<th>strength</th></tr>")
        for b in res.bands:
            eps = b.get("axial_strain", float("nan"))
            parts.append(
                f"<tr><td>{b['step']}</td><td>{_pct_text(eps)}</td>"
                f"<td>{'dominant' if b['dominant'] else ('competing' if b['detected'] else 'none')}</td>"
                f"<td>{b['angle_deg']:.1f} ± {b['angle_std']:.1f}</td>"
                f"<td>{b['thickness_d']:.1f} ± {b['thickness_d_std']:.1f}</td><td>{b['n_bands']}</td>"
                f"<td>{b['strength']:.2f}</td></tr>")
        parts.append("</table><p>Numbers: <a href='band.csv'>band.csv</a>, <a href='inspect.json'>inspect.json</a>."
                     "</p>")
    parts.append("</body></html>")
    path = res.out / "index.html"
    path.write_text("\n".join(parts))
    return path


# =============================================================================== rendering backends
_PYVISTA_OK: Optional[Tuple[bool, str]] = None
_SET_EGL = False  #: whether pyvista_available set VTK_DEFAULT_OPENGL_WINDOW (not passed on to ParaView)


def pyvista_available() -> Tuple[bool, str]:
    """Whether pyvista can render offscreen here, and why not.

    VTK 9.4 and later fall back to EGL or OSMesa without an X display; older VTK
    needs a display (or xvfb), so without one a probe render runs in a subprocess
    first (a failed render there crashes the probe, not this process).
    """
    global _PYVISTA_OK
    if _PYVISTA_OK is not None:
        return _PYVISTA_OK
    try:
        import pyvista  # noqa: F401
        from vtkmodules.vtkCommonCore import vtkVersion
    except Exception as exc:
        _PYVISTA_OK = (False, f"pyvista not importable ({exc})")
        return _PYVISTA_OK
    headless = sys.platform.startswith("linux") and not os.environ.get("DISPLAY") \
        and not os.environ.get("WAYLAND_DISPLAY")
    if headless:
        # prefer EGL over trying X first (avoids a "bad X server connection" warning per window)
        global _SET_EGL
        if "VTK_DEFAULT_OPENGL_WINDOW" not in os.environ:
            os.environ["VTK_DEFAULT_OPENGL_WINDOW"] = "vtkEGLRenderWindow"
            _SET_EGL = True
        major, minor = vtkVersion.GetVTKMajorVersion(), vtkVersion.GetVTKMinorVersion()
        if (major, minor) < (9, 4):
            code = ("import pyvista as pv; p = pv.Plotter(off_screen=True, window_size=(40, 40)); "
                    "p.add_mesh(pv.Sphere()); p.screenshot(None, return_img=True); print('ok')")
            try:
                cp = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
                ok = cp.returncode == 0 and "ok" in cp.stdout
            except Exception:
                ok = False
            if not ok:
                _PYVISTA_OK = (False, "VTK cannot render without a display here (install xvfb and call "
                                      "pyvista.start_xvfb(), or run under xvfb-run)")
                return _PYVISTA_OK
    _PYVISTA_OK = (True, "")
    return _PYVISTA_OK


def paraview_script() -> Path:
    """Path of the pvpython script shipped with the package (plugin/reftri/viz/paraview_state.py)."""
    return Path(__file__).resolve().parent.parent / "viz" / "paraview_state.py"


def paraview_command(*script_args: str, pvpython: Optional[str] = None) -> List[str]:
    """The command line running paraview_state.py with pvpython, offscreen.

    `--force-offscreen-rendering` is enough where ParaView is built with EGL or
    OSMesa. Debian's ParaView needs an X display even then, so without DISPLAY
    the command runs under `xvfb-run -a` when that is installed.
    """
    exe = pvpython or shutil.which("pvpython")
    if exe is None:
        raise FileNotFoundError("pvpython not found (install ParaView)")
    cmd = [exe, "--force-offscreen-rendering", str(paraview_script()), *map(str, script_args)]
    if sys.platform.startswith("linux") and not os.environ.get("DISPLAY") and shutil.which("xvfb-run"):
        cmd = [shutil.which("xvfb-run"), "-a", *cmd]
    return cmd


def run_paraview(run_dir, *, screenshot=None, dump_arrays=None, state=None, step: Optional[int] = None,
                 timeout: float = 180, extra: Sequence[str] = ()) -> subprocess.CompletedProcess:
    """Run paraview_state.py on a run folder (screenshot PNG, array dump JSON, state file)."""
    args: List[str] = [str(run_dir)]
    if screenshot is not None:
        args += ["--screenshot", str(screenshot)]
    if dump_arrays is not None:
        args += ["--dump-arrays", str(dump_arrays)]
    if state is not None:
        args += ["--state", str(state)]
    if step is not None:
        args += ["--step", str(step)]
    args += list(extra)
    env = dict(os.environ)
    if _SET_EGL:  # our choice for pyvista's VTK; ParaView's own VTK aborts on it
        env.pop("VTK_DEFAULT_OPENGL_WINDOW", None)
    return subprocess.run(paraview_command(*args), capture_output=True, text=True, timeout=timeout, env=env)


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
        else:
            print(f"no band at the last step ({r['step']})")
    if res.index is not None:
        print(f"reftri inspect: {len(files)} figures; open {res.index}")
    return 0 if files else 1
