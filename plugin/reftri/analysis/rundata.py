"""A run folder as the readers see it: its steps (`Entry`), one step's VTU (`Snapshot`), and the folder (`RunData`).

The one reader of what `reftri.Tracker` writes (VTU/PVD series, ``stats.csv``, ``summary.json``) for
`reftri inspect`, its figures and `reftri.analysis.volumetric`. Every name it looks up comes from
`reftri.io.schema`: file names, statistics columns (`schema.stat_column`, `schema.stats_regions`), the
boundary columns under their common names and signs (`schema.boundary_column`), regions (`schema.summary_regions`).
Reading never raises for missing or damaged files: each problem is a line in `RunData.problems`.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from reftri.io import schema


class Missing(Exception):
    """Data a figure needs is not in the run folder: the figure is skipped with this message."""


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
        """(M, d) unit vectors along the shear flow (cell array shear_direction, or from theta, eq. 8)."""
        t = self.cell_data.get("shear_direction")
        if t is not None:
            return np.asarray(t, dtype=float)[:, : self.dim]
        if "theta" in self.cell_data:
            from reftri.core.kinematics import shear_direction_2d

            return shear_direction_2d(np.asarray(self.cell_data["theta"], dtype=float).reshape(-1))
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

    def slim(self) -> "Snapshot":
        """The same step with only what a particle-attached mask needs (positions, ids, gdot_max, flags)."""
        keep = {k: v for k, v in self.cell_data.items() if k in ("gdot_max", "flag")}
        return Snapshot(step=self.step, time=self.time, path=self.path, dim=self.dim, x=self.x, ids=self.ids,
                        radii=self.radii, velocity=None, excluded=self.excluded, cells=self.cells, cell_data=keep,
                        point_data={}, problems=[])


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
        step = schema.vtu_step(path) or 0
    return Snapshot(step=int(step), time=float(time) if time is not None else float("nan"), path=path, dim=dim,
                    x=x, ids=ids, radii=radii, velocity=vel, excluded=excluded, cells=cells, cell_data=cell_data,
                    point_data=pd, problems=problems)


def read_stats(path: Path) -> Dict[str, np.ndarray]:
    """stats.csv as float columns; unparsable entries become NaN (a damaged row does not break a column); a
    partial last line (a run killed mid-write) is left out."""
    import csv
    import io

    from reftri.io.vtu import complete_text

    rows = list(csv.reader(io.StringIO(complete_text(path), newline="")))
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
        sub = schema.run_folder(root, skip=("inspect",))
        if sub is not None and sub != root:  # a simulator's folder keeps the tracker's files in a subfolder
            self.info.append(f"the series is in {sub}")
            self.root = root = sub
        self._read_summary()
        self._read_stats()
        self._read_series(pvd)
        self._read_regions(region)

    # ------------------------------------------------------------------ loading
    def _read_summary(self) -> None:
        p = self.root / schema.SUMMARY_NAME
        if not p.exists():
            self.problems.append(f"{schema.SUMMARY_NAME} is missing (run still being written, or interrupted): "
                                 "regions and configuration unknown")
            return
        try:
            self.summary = json.loads(p.read_text())
        except Exception as exc:
            self.problems.append(f"{schema.SUMMARY_NAME} unreadable ({type(exc).__name__}: {exc})")

    def _read_stats(self) -> None:
        p = self.root / schema.STATS_NAME
        if not p.exists():
            self.problems.append(f"{schema.STATS_NAME} is missing: figures 6, 8b and the statistics comparisons "
                                 "are skipped")
            return
        try:
            self.stats = read_stats(p)
        except Exception as exc:
            self.problems.append(f"{schema.STATS_NAME} unreadable ({type(exc).__name__}: {exc})")
            return
        if not self.stats or "step" not in self.stats:
            self.problems.append(f"{schema.STATS_NAME} has no rows or no step column")
            self.stats = self.stats or None

    def _read_series(self, pvd: Optional[Path]) -> None:
        from reftri.io.vtu import read_pvd

        if pvd is None:
            cands = [p for p in sorted(self.root.glob("*.pvd")) if not p.name.startswith(".")]
            pref = [p for p in cands if p.stem == schema.summary_series_name(self.summary)]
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
            step = schema.vtu_step(p)
            step = len(self.entries) if step is None else step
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
        if isinstance(self.summary, dict):
            self.regions.update(schema.summary_regions(self.summary, self.problems))

    # ------------------------------------------------------------------ access
    def note(self, text: str) -> None:
        """Record a problem once."""
        if text not in self.problems:
            self.problems.append(text)

    def info_once(self, text: str) -> None:
        if text not in self.info:
            self.info.append(text)

    def column(self, name: str) -> Optional[np.ndarray]:
        """A statistics column (float array, one per CSV row), or None if absent or all NaN.

        Boundary quantities are found under their common names (`schema.BOUNDARY_ALIASES`: stress_ratio
        as sigma_ratio, volumetric_strain as eps_v or as -vol_strain, ...), in the common sign.
        """
        if not self.stats:
            return None
        values, used = schema.boundary_column(self.stats, name)
        if used is not None and used != name:
            flipped = dict(schema.BOUNDARY_ALIASES.get(name, ())).get(used, 1.0) != 1.0
            self.info_once(f"column {used} used as {name}" + (" (sign flipped)" if flipped else ""))
        return values

    def stat(self, region: str, quantity: str, stat: str, estimator: str = "plain") -> Optional[np.ndarray]:
        """A statistics column of a region (`schema.stat_column`), or None."""
        return self.column(schema.stat_column(region, quantity, stat, estimator))

    def direction(self, region: str, key: str) -> Optional[np.ndarray]:
        """A column of the gdot_max-weighted direction means (`schema.direction_column`), or None."""
        return self.column(schema.direction_column(region, key))

    def entry_for(self, step: int) -> Optional[Entry]:
        for e in self.entries:
            if e.step == step:
                return e
        return None

    def value(self, name: str, entry: Optional[Entry]) -> float:
        """A statistics value at a step (NaN if absent)."""
        c = self.column(name)
        if c is None or entry is None or entry.row is None:
            return float("nan")
        return float(c[entry.row])

    @property
    def stats_regions(self) -> List[str]:
        """Regions with statistics columns: 'all' first."""
        return schema.stats_regions(self.stats) if self.stats else []

    @property
    def stat_region(self) -> str:
        """The region the paper's statistics use: 'middle' when there is one, else 'all'."""
        return "middle" if "middle" in self.stats_regions or "middle" in self.regions else "all"

    def edge_length(self) -> float:
        e = schema.summary_edge_length(self.summary)
        if e is not None:
            return e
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
            self.note(f"{entry.path.name} unreadable, skipped ({type(exc).__name__}: {why[:160]})")
            return None
        for p in snap.problems:
            if p not in self.problems:
                self.problems.append(p)
        return snap
