"""Frame sources on files: each yields ``(Frame, boundary scalars)`` for `Tracker.run` (design.md).

- `DumpSource`: a finished LIGGGHTS dump series (`reftri.io.dumps.iter_dump_frames`), with the scene's
  boundary table (`BoundaryTable`, looked up at each frame's own step/time);
- `WatchSource`: the same while LIGGGHTS writes it (`watch_dumps`);
- `NpzSource`: frames saved with `save_frames_npz` (a test fixture, a replay of a saved state);
- `RunFolderSource`: a run folder's own VTU series read back (positions, ids, radii, velocities of its points),
  to analyse a run again with other options.

The simulators' sources are `reftri.sim.yade` (the engine reads YADE's state) and `reftri.sim.liggghts` (the
library's atoms). Every source hands scalars sampled at the frame's own time; the Tracker refers them to the
row's time (`reftri.core.boundary`).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Iterable, Iterator, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from reftri.core.frame import Frame, choose_dim

SourceItem = Tuple[Frame, Optional[Dict[str, Any]]]

#: dump columns that may hold a contact count, in the order they are tried
COORDINATION_COLUMNS = ("coordination", "c_contacts", "c_contact", "c_cn", "c_coord")


def with_coordination(frame: Frame, column: Optional[str] = None) -> Frame:
    """The frame with ``extra['coordination']`` from a contact-count column (`column`, or the usual names)."""
    names = [column] if column else list(COORDINATION_COLUMNS)
    for name in names:
        if name in frame.extra:
            frame.extra["coordination"] = frame.extra[name]
            return frame
    if column:
        raise ValueError(f"{frame.source}: no column {column!r} in the dump")
    return frame


class _TableScalars:
    """Boundary scalars of a frame from a scene's table (re-read when the file grows, for a live run)."""

    def __init__(self, path: Optional[Path], live: bool = False):
        self.path = None if path is None else Path(path)
        self.live = live
        self._table = None
        self._mtime = None

    def at(self, frame: Frame) -> Optional[Dict[str, Any]]:
        if self.path is None:
            return None
        from reftri.io.boundary import BoundaryTable

        if self._table is None or (self.live and self.path.exists() and self.path.stat().st_mtime != self._mtime):
            if not self.path.exists():
                if self.live:
                    return None
                raise FileNotFoundError(f"boundary table not found: {self.path}")
            self._mtime = self.path.stat().st_mtime
            self._table = BoundaryTable.read(self.path)
        row = self._table.at(step=frame.step, time=frame.time)
        return row or None


def _frames_with_scalars(frames: Iterable[Frame], *, dim: Optional[int], coordination_column: Optional[str],
                         table: _TableScalars) -> Iterator[SourceItem]:
    for frame in frames:
        if frame.n == 0:
            continue
        frame = with_coordination(choose_dim(frame, dim), coordination_column)
        yield frame, table.at(frame)


class DumpSource:
    """A finished LIGGGHTS dump series as (Frame, scalars)."""

    def __init__(self, pattern: Any, *, timestep: Optional[float] = None, dim: Optional[int] = None,
                 name_pattern: Optional[str] = None, boundary: Optional[Path] = None,
                 coordination_column: Optional[str] = None, check_order: bool = True):
        from reftri.io.dumps import DEFAULT_PATTERN

        self.pattern = pattern
        self.timestep = timestep
        self.dim = dim
        self.name_pattern = name_pattern or DEFAULT_PATTERN
        self.table = _TableScalars(boundary)
        self.coordination_column = coordination_column
        self.check_order = check_order

    def files(self) -> List[Path]:
        from reftri.io.dumps import dump_files

        return dump_files(self.pattern, name_pattern=self.name_pattern)

    def __iter__(self) -> Iterator[SourceItem]:
        from reftri.io.dumps import iter_dump_frames

        frames = iter_dump_frames(self.pattern, timestep=self.timestep, dim=self.dim, name_pattern=self.name_pattern,
                                  check_order=self.check_order)
        return _frames_with_scalars(frames, dim=self.dim, coordination_column=self.coordination_column,
                                    table=self.table)


class WatchSource:
    """A dump series while LIGGGHTS writes it, as (Frame, scalars); ends on the stop file or when idle."""

    def __init__(self, directory: Any, *, timestep: Optional[float] = None, dim: Optional[int] = None,
                 name_pattern: Optional[str] = None, boundary: Optional[Path] = None,
                 coordination_column: Optional[str] = None, idle_timeout: Optional[float] = 60.0,
                 interval: float = 0.5, stop_file: Optional[Path] = None, check_order: bool = True):
        from reftri.io.dumps import DEFAULT_PATTERN

        self.directory = directory
        self.options = dict(timestep=timestep, dim=dim, name_pattern=name_pattern or DEFAULT_PATTERN,
                            idle_timeout=idle_timeout, interval=interval, stop_file=stop_file,
                            check_order=check_order)
        self.dim = dim
        self.table = _TableScalars(boundary, live=True)
        self.coordination_column = coordination_column

    def __iter__(self) -> Iterator[SourceItem]:
        from reftri.io.dumps import watch_dumps

        frames = watch_dumps(self.directory, **self.options)
        return _frames_with_scalars(frames, dim=self.dim, coordination_column=self.coordination_column,
                                    table=self.table)


# ------------------------------------------------------------------------------------------------ npz
def save_frames_npz(path: Path, items: Sequence[Any]) -> Path:
    """Save frames (or (frame, scalars) pairs) to one .npz that `NpzSource` reads back.

    Arrays ``f<k>_ids``, ``f<k>_x``, ``f<k>_radii``, optionally ``f<k>_v`` and ``f<k>_coordination``;
    ``f<k>_meta`` = [time, step]; scalars as ``f<k>_s_<name>``.
    """
    arrays: Dict[str, np.ndarray] = {"n_frames": np.array(len(items))}
    for k, item in enumerate(items):
        frame, scalars = item if isinstance(item, tuple) else (item, None)
        arrays[f"f{k}_ids"] = frame.ids
        arrays[f"f{k}_x"] = frame.x
        arrays[f"f{k}_radii"] = frame.radii
        arrays[f"f{k}_meta"] = np.array([frame.time, frame.step], dtype=float)
        if frame.v is not None:
            arrays[f"f{k}_v"] = frame.v
        if "coordination" in frame.extra:
            arrays[f"f{k}_coordination"] = np.asarray(frame.extra["coordination"])
        for name, val in (scalars or {}).items():
            arrays[f"f{k}_s_{name}"] = np.asarray(float(val))
    path = Path(path)
    np.savez_compressed(path, **arrays)
    return path if path.suffix == ".npz" else path.with_name(path.name + ".npz")


class NpzSource:
    """Frames saved with `save_frames_npz`, as (Frame, scalars)."""

    def __init__(self, path: Path, *, dim: Optional[int] = None):
        self.path = Path(path)
        self.dim = dim

    def __iter__(self) -> Iterator[SourceItem]:
        with np.load(self.path) as z:
            if "n_frames" not in z:
                raise ValueError(f"{self.path}: not a reftri frames file (no n_frames; see save_frames_npz)")
            n = int(z["n_frames"])
            for k in range(n):
                p = f"f{k}_"
                t, step = z[p + "meta"]
                extra = {}
                if p + "coordination" in z:
                    extra["coordination"] = z[p + "coordination"]
                frame = Frame(z[p + "ids"], z[p + "x"], z[p + "v"] if p + "v" in z else None, z[p + "radii"],
                              time=float(t), step=int(step), source=f"{self.path.name} frame {k}", extra=extra)
                scalars = {name[len(p) + 2:]: float(z[name]) for name in z.files if name.startswith(p + "s_")}
                yield choose_dim(frame, self.dim), (scalars or None)


# ----------------------------------------------------------------------------------------- run folder
class RunFolderSource:
    """A run folder's VTU series read back as frames: the points of each step with id, radius, velocity.

    In rate='increment' runs the points are the increments' midpoints and the velocities the increments over
    dt; a new analysis of such a folder sees those. Boundary scalars come from the run's stats.csv row of the
    same step (columns that are not statistics).
    """

    def __init__(self, folder: Path, *, dim: Optional[int] = None):
        from reftri.io.schema import PVD_NAME

        self.folder = Path(folder)
        self.pvd = self.folder / PVD_NAME if self.folder.is_dir() else self.folder
        if not self.pvd.exists():
            raise FileNotFoundError(f"no {PVD_NAME} in {self.folder}")
        self.dim = dim

    def _scalars(self) -> Dict[int, Dict[str, Any]]:
        from reftri.io.schema import STATS_NAME, boundary_columns
        from reftri.io.vtu import read_csv

        stats = self.pvd.parent / STATS_NAME
        if not stats.exists():
            return {}
        cols = read_csv(stats)
        if "step" not in cols:
            return {}
        names = boundary_columns(cols)
        out: Dict[int, Dict[str, Any]] = {}
        for i, s in enumerate(cols["step"]):
            out[int(s)] = {c: float(cols[c][i]) for c in names if np.isfinite(cols[c][i])}
        return out

    def __iter__(self) -> Iterator[SourceItem]:
        import meshio

        from reftri.io.schema import vtu_step
        from reftri.io.vtu import read_pvd

        scalars = self._scalars()
        for t, path in read_pvd(self.pvd):
            m = meshio.read(str(path))
            pd = m.point_data
            if "id" not in pd or "radius" not in pd:
                raise ValueError(f"{path}: not a reftri VTU (point arrays id and radius missing)")
            step = vtu_step(path)
            if step is None:
                raise ValueError(f"{path}: not a reftri VTU name (<name>_<step>.vtu)")
            x = np.asarray(m.points, dtype=float)
            v = np.asarray(pd["velocity"], dtype=float) if "velocity" in pd else None
            extra = {}
            if "coordination" in pd:
                extra["coordination"] = np.asarray(pd["coordination"])
            frame = Frame(np.asarray(pd["id"]).astype(np.int64), x, v, np.asarray(pd["radius"], dtype=float),
                          time=float(t), step=step, source=str(path), extra=extra)
            yield choose_dim(frame, self.dim), scalars.get(step)
