"""VTK particle files -> raw frames: LIGGGHTS ``dump custom/vtk`` and YADE ``VTKRecorder`` output.

One file is one frame. Its arrays are named like the text dump's columns, so the same column discovery
applies (`reftri.io.dump_frames`):

- POINTS -> ``x y z``. LIGGGHTS writes the atoms' wrapped positions there whatever the column list says
  (``xu``/``xs`` columns become an array named ``unknown``), so positions are unwrapped with the image flags
  (array ``i`` -> ``ix iy iz``) and the box from the ``*_boundingBox_*`` file LIGGGHTS writes beside each
  dump (``chute_1000.vtk`` -> ``chute_boundingBox_1000.vtk``, ``.vtp``/``.vtu`` -> ``.vtr``). A VTK file does
  not say whether the box is periodic: without image flags a warning says that positions may jump;
- a 3-component array NAME -> NAMEx NAMEy NAMEz (``v`` -> vx vy vz, ``f`` -> fx fy fz, ``omega`` -> omegax
  ...); other component counts -> NAME_0, NAME_1, ...; scalars keep their name (``id``, ``type``, ``radius``,
  ``c_contacts``, ``f_Temp[0]``);
- YADE VTKRecorder names: ``radii`` -> radius, ``linVelVec`` (the ``velocity`` recorder) -> vx vy vz,
  ``angVelVec`` -> omegax..., ``id`` (the ``id`` recorder) -> id, ``coordNumber`` (cell data, one vertex cell
  per sphere) -> a contact count. Without ``id`` particles are numbered by their order in the file (and
  the frame says so in its assumptions).

Step: the last number in the file name (the ``*`` of LIGGGHTS's ``post/chute_*.vtk``, the iteration of
VTKRecorder's ``NAME-spheres.ITER.vtu``); 0 if the name has none. Time: step * timestep when a time step
is given, else a ``TimeValue``/``TIME`` field of the file if it has one, else the step number.

Parallel files (.pvtp/.pvtu, LIGGGHTS under MPI) are read piece by piece and joined.
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Callable, Iterator, List, Optional

import numpy as np

from reftri.io.dump_base import Box, DumpError, Incomplete, PathLike, RawFrame, step_from_name
from reftri.io.sniff import sniff_bytes
from reftri.io.vtk_data import VtkData
from reftri.io.vtk_legacy import read_legacy
from reftri.io.vtk_xml import read_xml

#: YADE VTKRecorder array names -> the dump's names
YADE_NAMES = {"radii": "radius", "linVelVec": "v", "angVelVec": "omega"}
_TIME_FIELDS = ("TimeValue", "TIME", "Time", "time")


def read_vtk_bytes(buf: bytes, path: str) -> VtkData:
    """A legacy or XML VTK file's content; pieces of a parallel file are read and joined."""
    kind = sniff_bytes(buf[:4096], len(buf))
    if kind.kind == "vtk_legacy":
        return read_legacy(buf, path)
    if kind.kind == "vtk_xml":
        data = read_xml(buf, path)
        if data.role == "parallel":
            return _read_pieces(data, path)
        return data
    if kind.kind == "empty":
        raise Incomplete("the file is empty so far", reason="an empty file: nothing was written")
    raise DumpError(path, None, f"not a VTK file: {kind.what}")


def read_vtk(path: PathLike) -> VtkData:
    p = Path(path)
    return read_vtk_bytes(p.read_bytes(), str(p))


def _read_pieces(data: VtkData, path: str) -> VtkData:
    parts: List[VtkData] = []
    for src in data.pieces:
        piece = Path(path).parent / src
        if not piece.exists():
            raise Incomplete(f"piece {src} of {Path(path).name} does not exist (yet)",
                             reason=f"piece file {piece} listed in the parallel file is missing")
        parts.append(read_vtk(piece))
    if not parts:
        raise DumpError(path, None, "a parallel VTK file that lists no pieces")
    out = VtkData(dataset=data.dataset.lstrip("P"), path=path)
    roles = {p.role for p in parts}
    if roles != {"particles"}:
        out.role = parts[0].role if len(roles) == 1 else "mesh"
        out.why = parts[0].why
        return out
    out.role = "particles"
    out.points = np.concatenate([p.points for p in parts if p.points is not None])
    names = [k for k in parts[0].point_data if all(k in p.point_data for p in parts)]
    out.point_data = {k: np.concatenate([p.point_data[k] for p in parts]) for k in names}
    out.field_data = parts[0].field_data
    return out


def box_file(path: Path) -> Optional[Path]:
    """The bounding-box file LIGGGHTS writes beside a custom/vtk dump, if there is one."""
    name = path.name
    stem, dot, ext = name.rpartition(".")
    if not dot:
        stem, ext = name, ""
    exts = {"vtk": ["vtk"], "vtp": ["vtr"], "vtu": ["vtr"], "pvtp": ["pvtr", "vtr"], "pvtu": ["pvtr", "vtr"]}.get(
        ext, [ext])
    m = list(re.finditer(r"\d+", stem))
    candidates = []
    for e in exts:
        if m:
            k = m[-1].start()
            candidates.append(f"{stem[:k]}boundingBox_{stem[k:]}.{e}")
        candidates.append(f"{stem}_boundingBox.{e}")
    for c in candidates:
        q = path.with_name(c)
        if q.exists():
            return q
    return None


def read_box(path: Path) -> Optional[Box]:
    try:
        data = read_vtk(path)
    except (DumpError, Incomplete, OSError):
        return None
    if data.role != "box" or data.bounds is None:
        return None
    lo = tuple(b[0] for b in data.bounds)
    hi = tuple(b[1] for b in data.bounds)
    return Box(lo=lo, hi=hi)  # type: ignore[arg-type]


def raw_from_vtk(data: VtkData, path: Path, final: bool = True) -> RawFrame:
    """The raw frame of a VTK particle file (see the module docstring for the names).

    Not `final` (a watcher, the run still going): image flags without the bounding-box file yet raise
    `Incomplete`, to wait for LIGGGHTS to write it.
    """
    if data.role != "particles":
        raise DumpError(str(path), None, f"not a particle dump: {data.why or 'no particles'}. reftri reads LIGGGHTS "
                                         "'dump custom' (text, maybe gzipped) and 'dump custom/vtk' files and YADE "
                                         "VTKRecorder 'spheres' files")
    pts = data.points if data.points is not None else np.zeros((0, 3))
    columns: List[str] = ["x", "y", "z"]
    sources: List[np.ndarray] = [pts[:, k] for k in range(3)]
    yade = "radii" in data.point_data
    taken = set(columns)

    def add(name: str, a: np.ndarray) -> None:
        if name in taken:
            return
        taken.add(name)
        columns.append(name)
        sources.append(a)

    if not len(pts) and not data.point_data:  # a frame without particles (before any insertion)
        for name in ("id", "radius"):
            add(name, np.zeros(0))
    for name, a in data.point_data.items():
        nm = YADE_NAMES.get(name, name) if yade else name
        if a.ndim == 1:
            add(nm, a)
        elif a.shape[1] == 3:
            for k, s in enumerate("xyz"):
                add(nm + s, a[:, k])
        else:
            for k in range(a.shape[1]):
                add(f"{nm}_{k}", a[:, k])
    # one (N, K) float64 table, row-major like a text dump's: sorting by id is then one pass over whole rows
    matrix = np.empty((len(pts), len(columns)))
    for j, a in enumerate(sources):
        matrix[:, j] = a
    arrays = [matrix[:, j] for j in range(len(columns))]
    step = step_from_name(path.name)
    time = None
    for t in _TIME_FIELDS:
        if t in data.field_data and np.size(data.field_data[t]):
            time = float(np.ravel(data.field_data[t])[0])
            break
    box = None
    bfile = box_file(path)
    if bfile is not None:
        box = read_box(bfile)
    if box is None and not final and "i" in data.point_data:
        raise Incomplete(f"waiting for {_expected_box_name(path)} (the box, to unwrap with the image flags)",
                         reason=f"the bounding-box file {_expected_box_name(path)} is missing")
    notes = {"ids_optional": True, "format": "vtk"}
    if yade:
        notes["step_word"] = "iteration"
        notes["dt_hint"] = "pass --timestep DT (YADE's O.dt, if it was constant during the run)"
    else:
        notes["box_hint"] = (f" (LIGGGHTS writes the box to a file beside the dump, here "
                             f"{_expected_box_name(path)}, which is missing)")
    return RawFrame(step=int(step or 0), time=time, box=box, columns=columns, arrays=arrays,
                    frame_line=None, step_line=None, atoms_line=None, row_line=None, notes=notes, matrix=matrix)


def _expected_box_name(path: Path) -> str:
    stem, _, ext = path.name.rpartition(".")
    m = list(re.finditer(r"\d+", stem))
    e = {"vtp": "vtr", "vtu": "vtr"}.get(ext, ext)
    if m:
        k = m[-1].start()
        return f"{stem[:k]}boundingBox_{stem[k:]}.{e}"
    return f"{stem}_boundingBox.{e}"


class VtkDumpFile:
    """Reading state of one VTK particle file (one frame), with the interface of `TextDumpFile`."""

    def __init__(self, path: PathLike):
        self.path = Path(path)
        self.name = str(path)
        self.nframes = 0
        self.done = False
        self.tail: Optional[str] = None
        self.size = -1

    def first_step(self) -> Optional[int]:
        return step_from_name(self.path.name)

    def read(self, final: bool, build: Optional[Callable[[RawFrame], object]] = None) -> Iterator[object]:
        if self.done:
            return
        try:
            buf = self.path.read_bytes()
        except FileNotFoundError:
            if final:
                raise
            return
        self.size = len(buf)
        self.tail = None
        try:
            data = read_vtk_bytes(buf, self.name)
            raw = raw_from_vtk(data, self.path, final=final)
        except Incomplete as inc:
            self.tail = inc.description
            if final:
                raise DumpError(self.name, inc.line, inc.reason) from None
            return
        del data, buf
        self.nframes = 1
        self.done = True
        box = [raw if build is None else build(raw)]
        del raw
        yield box.pop()
