"""VTU/PVD series and CSV statistics, written atomically (no vtk import: runs inside YADE).

Every file is written to a temporary name in the same folder and renamed
(`os.replace`, atomic on POSIX), so an interrupted run never leaves a truncated
file and the `.pvd` collection always lists only complete steps.
"""
from __future__ import annotations

import csv
import errno
import io
import json
import math
import os
import struct
import sys
import threading
from functools import lru_cache
from itertools import repeat
from pathlib import Path
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

CELL_TYPES = {2: "triangle", 3: "tetra"}


def _temporary_name(path: Path) -> Path:
    """A hidden name beside `path`, unique to this process and thread (the worker writes from one thread)."""
    return Path(_temporary_path(os.fspath(path)))


def _temporary_path(path: str) -> str:
    """`_temporary_name` as a string, by os.path (pathlib's parsing costs more than the rest of a small write)."""
    head, name = os.path.split(path)
    return os.path.join(head, f".{name}.tmp{os.getpid()}_{threading.get_ident()}")


def _remove_quietly(tmp: Path) -> None:
    try:
        os.unlink(tmp)
    except OSError:  # never created, or the folder itself is gone: nothing to clean up
        pass


@lru_cache(maxsize=1024)
def quoteattr(data: str) -> str:
    """An XML attribute value with its quotes, as `xml.sax.saxutils.quoteattr` makes it (the same text).

    Written out here: importing xml.sax.saxutils imports urllib.request, http.client and email (about 0.03-0.05 s
    of every worker's start-up), which nothing else on the worker's path needs. Cached: the writers quote the same
    array and file names at every step.
    """
    data = data.replace("&", "&amp;").replace(">", "&gt;").replace("<", "&lt;")
    data = data.replace("\n", "&#10;").replace("\r", "&#13;").replace("\t", "&#9;")
    if '"' not in data:
        return f'"{data}"'
    if "'" not in data:
        return f"'{data}'"
    return '"' + data.replace('"', "&quot;") + '"'


def atomic_write_bytes(path: Path, data) -> None:
    """Write `data` (bytes, or a list of byte chunks) to `path` through a temporary file and an atomic rename.

    If anything fails (a full disk, a folder removed meanwhile, a signal) the temporary file is removed and
    the exception propagates: `path` keeps its old content (or stays absent) and no temporary file is left.
    A full disk may only show when the file is closed (buffered data is flushed then): that is inside too.
    """
    path = os.fspath(path)
    tmp = _temporary_path(path)
    try:
        with open(tmp, "wb") as fh:
            if isinstance(data, (bytes, bytearray, memoryview)):
                fh.write(data)
            else:
                _write_chunks(fh, data)
        os.replace(tmp, path)
    except OSError as exc:
        _remove_quietly(tmp)
        if exc.errno is not None and exc.filename in (None, tmp):  # name the file meant, not the temporary
            raise OSError(exc.errno, exc.strerror, path) from exc
        raise
    except BaseException:
        _remove_quietly(tmp)
        raise


#: at most this many buffers per os.writev (Linux's IOV_MAX)
_IOV_MAX = 1024


def _write_chunks(fh, chunks) -> None:
    """Write byte chunks (bytes, views of arrays) to the open file `fh`: by os.writev on its descriptor, a few
    system calls for the whole file (the buffered writer's writelines makes about two per chunk, which for a VTU of
    ~40 chunks cost more than the copy of its megabyte); partial writes go on where they stopped. A file object
    without a descriptor gets writelines."""
    views = [memoryview(c).cast("B") for c in chunks]
    try:
        fd = fh.fileno()
    except (AttributeError, OSError, ValueError):  # (io.UnsupportedOperation is an OSError and a ValueError)
        fh.writelines(views)
        return
    fh.flush()
    i, n = 0, len(views)
    while i < n:
        batch = views[i:i + _IOV_MAX]
        done = os.writev(fd, batch)
        if not done and any(map(len, batch)):
            raise OSError(errno.EIO, "write made no progress", getattr(fh, "name", None))
        while i < n and len(views[i]) <= done:  # the chunks written whole (and empty ones)
            done -= len(views[i])
            i += 1
        if done:  # a partial write: the rest of that chunk next
            views[i] = views[i][done:]


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def pad3(a: np.ndarray) -> np.ndarray:
    """(N, 2) vectors -> (N, 3) with z = 0; (N, 3) unchanged."""
    a = np.asarray(a, dtype=float)
    if a.ndim == 2 and a.shape[1] == 2:
        return np.column_stack([a, np.zeros(a.shape[0])])
    return a


def tensor9(T: np.ndarray) -> np.ndarray:
    """(M, d, d) tensors -> (M, 9) row-major full 3x3 tensors (2D padded with zeros), as ParaView expects."""
    T = np.asarray(T, dtype=float)
    M, d = T.shape[0], T.shape[-1]
    if d == 3:
        return T.reshape(M, 9)  # a view of a contiguous T (the writers only read it)
    out = np.zeros((M, 3, 3))
    out[:, :2, :2] = T
    return out.reshape(M, 9)


def _prepare(name: str, a: np.ndarray, n: int, kind: str) -> np.ndarray:
    a = np.asarray(a)
    if a.shape[0] != n:
        raise ValueError(f"{kind} array {name!r} has {a.shape[0]} rows, expected {n}")
    if a.ndim == 3:
        a = tensor9(a)
    elif a.ndim == 2 and a.shape[1] == 2:
        a = pad3(a)
    if a.dtype.kind == "b":
        a = a.astype(np.int8)
    return a if a.flags.c_contiguous else np.ascontiguousarray(a)


_VTK_TYPES = {("f", 8): "Float64", ("f", 4): "Float32", ("i", 8): "Int64", ("i", 4): "Int32", ("i", 2): "Int16",
              ("i", 1): "Int8", ("u", 8): "UInt64", ("u", 4): "UInt32", ("u", 2): "UInt16", ("u", 1): "UInt8"}
_VTK_CELL_TYPE = {2: 5, 3: 10}  # VTK_TRIANGLE, VTK_TETRA
_BIG_ENDIAN_HOST = sys.byteorder != "little"


def _vtk_array(name: str, a: np.ndarray):
    """(contiguous little-endian array, VTK type name, number of components) of one data array."""
    a = np.asarray(a)
    dt = a.dtype
    if dt.kind == "b":
        a = a.astype(np.int8)
        dt = a.dtype
    vtype = _VTK_TYPES.get((dt.kind, dt.itemsize))
    if vtype is None:
        raise ValueError(f"data array {name!r} has dtype {a.dtype}; VTU arrays must be numbers")
    if dt.byteorder == ">" or (dt.byteorder == "=" and _BIG_ENDIAN_HOST):
        a = np.ascontiguousarray(a, dtype=dt.newbyteorder("<"))
    elif not a.flags.c_contiguous or a.ndim == 0:
        a = np.ascontiguousarray(a)
    return a, vtype, (1 if a.ndim == 1 else math.prod(a.shape[1:]))


_UINT64 = struct.Struct("<Q")


@lru_cache(maxsize=8)
def _cell_arrays(n_cells: int, nv: int, cell_type: int) -> Tuple[np.ndarray, np.ndarray]:
    """The VTU's offsets and types arrays of n_cells cells of nv vertices (the same every step: made once, read
    only)."""
    offs = np.arange(1, n_cells + 1, dtype="<i8") * nv
    types = np.full(n_cells, cell_type, dtype=np.uint8)
    offs.flags.writeable = types.flags.writeable = False
    return offs, types


@lru_cache(maxsize=16)
def _vtu_head(n_pts: int, n_cells: int, n_point_arrays: int, arrays: Tuple[tuple, ...]) -> bytes:
    """The XML of a raw appended VTU, from its arrays' (name, VTK type, components or None for scalars, bytes):
    the point data, the cell data, then Points, connectivity, offsets, types. The same text every step of a run
    (the same arrays and counts): made once."""
    xml = []
    offset = 0
    for name, vtype, ncomp, nbytes in arrays:
        comps = "" if ncomp is None else f' NumberOfComponents="{ncomp}"'  # scalars: readers give (N,)
        xml.append(f'<DataArray type="{vtype}" Name={quoteattr(name)}{comps} format="appended" offset="{offset}"/>')
        offset += 8 + nbytes
    pd, cd = "".join(xml[:n_point_arrays]), "".join(xml[n_point_arrays:-4])
    pts, conn, offs, types = xml[-4:]
    return (
        '<?xml version="1.0"?>\n'
        '<VTKFile type="UnstructuredGrid" version="1.0" byte_order="LittleEndian" header_type="UInt64">\n'
        f'<UnstructuredGrid><Piece NumberOfPoints="{n_pts}" NumberOfCells="{n_cells}">\n'
        f"<PointData>{pd}</PointData>\n<CellData>{cd}</CellData>\n"
        f"<Points>{pts}</Points>\n<Cells>{conn}{offs}{types}</Cells>\n"
        "</Piece></UnstructuredGrid>\n"
        '<AppendedData encoding="raw">\n_'
    ).encode("utf-8")


_VTU_TAIL = b"\n</AppendedData>\n</VTKFile>\n"


def _raw_vtu_chunks(points: np.ndarray, cells: np.ndarray, cell_type: int, point_data, cell_data) -> list:
    """A VTU (XML UnstructuredGrid, version 1.0) with every array as raw little-endian appended data.

    Each appended block is a UInt64 byte count followed by the bytes: no base64, no compression, so
    writing costs about one copy of the data. VTK, ParaView, pyvista and meshio read it. Returns the
    file as chunks (bytes and views of the arrays) for `atomic_write_bytes`.
    """
    n_pts, n_cells = points.shape[0], cells.shape[0]
    nv = cells.shape[1] if cells.ndim == 2 else 0
    offs, types = _cell_arrays(n_cells, nv, cell_type)
    named = [*point_data.items(), *cell_data.items(), ("Points", points),
             ("connectivity", np.ascontiguousarray(cells, dtype="<i8").reshape(-1)), ("offsets", offs),
             ("types", types)]
    blocks: list = []
    layout = []
    pack = _UINT64.pack
    for name, a in named:
        arr, vtype, ncomp = _vtk_array(name, a)
        nbytes = arr.nbytes
        layout.append((name, vtype, None if arr.ndim == 1 else ncomp, nbytes))
        blocks.append(pack(nbytes))
        blocks.append(arr.reshape(-1).view(np.uint8).data)  # no copy
    return [_vtu_head(n_pts, n_cells, len(point_data), tuple(layout)), *blocks, _VTU_TAIL]


def write_vtu(
    path: Path,
    points: np.ndarray,
    simplices: np.ndarray,
    point_data: Mapping[str, np.ndarray],
    cell_data: Mapping[str, np.ndarray],
    *,
    compression: Optional[str] = None,
) -> None:
    """One VTU: particles as points (with point data), simplices as triangle/tetra cells (with cell data).

    (M, d, d) arrays are written as full 9-component tensors, (N, 2) vectors padded to 3. Without
    `compression` the file holds raw appended binary (`_raw_vtu_chunks`, the fast path inside a running
    simulation); with compression='zlib' (or 'lzma') meshio writes it, several times slower.
    Written to a temporary name and renamed: an interrupted run never leaves a truncated file.
    """
    pts = pad3(points)
    s = np.asarray(simplices, dtype=np.int64)
    d = s.shape[1] - 1 if s.size else (2 if np.asarray(points).shape[1] == 2 else 3)
    if s.size == 0:
        s = s.reshape(0, d + 1)
    n_pts, n_cells = pts.shape[0], s.shape[0]
    pd = {k: _prepare(k, v, n_pts, "point") for k, v in point_data.items()}
    cd = {k: _prepare(k, v, n_cells, "cell") for k, v in cell_data.items()}
    if compression is None:
        atomic_write_bytes(path, _raw_vtu_chunks(pts, s, _VTK_CELL_TYPE[d], pd, cd))
        return
    import meshio  # imported here: the package imports without it

    path = Path(path)
    mesh = meshio.Mesh(pts, [(CELL_TYPES[d], s.reshape(-1, d + 1))], point_data=pd,
                       cell_data={k: [v] for k, v in cd.items()})
    tmp = _temporary_name(path)
    try:
        meshio.write(str(tmp), mesh, file_format="vtu", compression=compression)
        os.replace(tmp, path)
    except BaseException:
        _remove_quietly(tmp)
        raise


_PVD_HEAD = ('<?xml version="1.0"?>\n<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">\n'
             "  <Collection>\n")
_PVD_TAIL = "  </Collection>\n</VTKFile>\n"
_PVD_HEAD_BYTES, _PVD_TAIL_BYTES = _PVD_HEAD.encode("utf-8"), _PVD_TAIL.encode("utf-8")


def _pvd_line(t: float, fname) -> str:
    """One entry of a .pvd collection, with its newline."""
    return f'    <DataSet timestep="{float(t)!r}" group="" part="0" file={quoteattr(str(fname))}/>\n'


def pvd_text(entries: Sequence[tuple]) -> str:
    """A ParaView collection listing (time, relative file name) entries."""
    return "".join([_PVD_HEAD, *(_pvd_line(t, fname) for t, fname in entries), _PVD_TAIL])


def read_pvd(path: Path) -> List[tuple]:
    """(time, absolute path) entries of a .pvd collection."""
    import xml.etree.ElementTree as ET

    path = Path(path)
    root = ET.parse(path).getroot()
    out = []
    for ds in root.iter("DataSet"):
        out.append((float(ds.get("timestep")), path.parent / ds.get("file")))
    return out


class PvdSeries:
    """The PVD bookkeeping of a file series in one folder: `<name>.pvd` listing `<name>_<step>.<ext>` files.

    `_publish(time, fname)`, called once a file is written atomically, rewrites the PVD atomically, so the
    collection only ever lists complete files (a step written again replaces its entry). Re-opening an existing
    folder with `resume=True` keeps its entries.
    """

    extension = ""

    def __init__(self, out: Path, name: str, *, resume: bool = False):
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.name = name
        self.entries: List[tuple] = []
        self._folder = os.fspath(self.out)
        self._pvd = os.path.join(self._folder, f"{name}.pvd")
        if resume and self.pvd_path.exists():
            self.entries = [(t, p.name) for t, p in read_pvd(self.pvd_path)]
        # the PVD's entries as encoded lines (`_pvd_line`), each made once: the PVD is rewritten every step
        self._lines: List[bytes] = []
        self._listed: Dict[str, float] = {}

    @property
    def pvd_path(self) -> Path:
        return self.out / f"{self.name}.pvd"

    def _file_name(self, step: int) -> str:
        return f"{self.name}_{int(step):09d}.{self.extension}"

    def _path(self, fname: str) -> str:
        """The path of a file of the series, as a string (os.path: cheaper than pathlib)."""
        return os.path.join(self._folder, fname)

    def _publish(self, time: float, fname: str) -> Path:
        if len(self._lines) != len(self.entries):  # (entries set from outside, or resumed): formatted again
            self._lines = [_pvd_line(t, f).encode("utf-8") for t, f in self.entries]
            self._listed = {f: t for t, f in self.entries}
        if fname in self._listed:  # a step written again: its entry moves to the end
            keep = [k for k, e in enumerate(self.entries) if e[1] != fname]
            self.entries = [self.entries[k] for k in keep]
            self._lines = [self._lines[k] for k in keep]
        self.entries.append((time, fname))
        self._lines.append(_pvd_line(time, fname).encode("utf-8"))
        self._listed[fname] = time
        atomic_write_bytes(self._pvd, [_PVD_HEAD_BYTES, *self._lines, _PVD_TAIL_BYTES])
        return self.out / fname


class SeriesWriter(PvdSeries):
    """A VTU/PVD time series in one folder: `<name>_<step>.vtu` files and `<name>.pvd`.

    `write(time, step, ...)` writes the VTU atomically and then rewrites the PVD
    atomically, so the collection only ever lists complete files. Re-opening an
    existing folder with `resume=True` keeps its entries.
    """

    extension = "vtu"

    def __init__(self, out: Path, name: str = "reftri", *, compression: Optional[str] = None, resume: bool = False):
        super().__init__(out, name, resume=resume)
        self.compression = compression

    def write(self, time: float, step: int, points, simplices, point_data, cell_data) -> Path:
        fname = self._file_name(step)
        write_vtu(self._path(fname), points, simplices, point_data, cell_data, compression=self.compression)
        return self._publish(time, fname)


class CsvTable:
    """Per-step statistics as CSV: each row appended as one complete line (columns may grow).

    Rows are formatted once and kept as text. A row with the known columns is appended (one ``write`` of the
    whole line, on a file opened for appending, so the cost per step does not grow with the run); the first
    row, and a row that brings a new column, rewrite the file atomically (`atomic_write_bytes`). A failed or
    interrupted append (a full disk, a signal) is cut back to the rows before it, so the file stays valid;
    a process killed in the middle of a write (SIGKILL, power loss) can leave a partial last line, which the
    readers drop (`read_csv`, `complete_text`) and `repair_csv` removes.
    """

    def __init__(self, path: Path):
        self.path = Path(path)
        self.rows: List[Dict[str, object]] = []
        self.columns: List[str] = []
        self._known: set = set()
        self._lines: List[bytes] = []  # the rows, formatted and encoded once
        self._header = b""
        self._size = 0  # bytes of the complete rows written so far
        self._sink = _LastLine()
        self._writer = csv.writer(self._sink, lineterminator="\n")  # made once: it writes one line per row

    def _line(self, row: Mapping[str, object]) -> bytes:
        get = row.get
        # _fmt of every value; a finite or not Python float (nearly every value of a statistics row) is its repr
        # (what _fmt gives), without the call
        self._writer.writerow([repr(v) if v.__class__ is float else _fmt(v) for v in map(get, self.columns,
                                                                                          repeat(""))])
        return self._sink.text.encode("utf-8")

    def append(self, row: Mapping[str, object]) -> None:
        self.rows.append(dict(row))
        new = [k for k in row if k not in self._known]
        if new or not self._header:
            self.columns.extend(new)
            self._known.update(new)
            self._lines = [self._line(r) for r in self.rows]
            self._header = self._line({k: k for k in self.columns})
            try:
                atomic_write_bytes(self.path, [self._header, *self._lines])
            except BaseException:
                self.rows.pop()  # not written: the next row rewrites the file (with the columns known now)
                self._header = b""
                raise
            self._size = len(self._header) + sum(map(len, self._lines))
            return
        line = self._line(row)
        try:
            _append_line(self.path, line, self._size)
        except BaseException:
            self.rows.pop()
            raise
        self._lines.append(line)
        self._size += len(line)


class _LastLine:
    """What the CSV writer writes to: it keeps the line of the last row (csv.writer writes a row in one call)."""

    __slots__ = ("text",)

    def __init__(self) -> None:
        self.text = ""

    def write(self, text: str) -> None:
        self.text = text


def _append_line(path: Path, line: bytes, size: int) -> None:
    """Append `line` to `path` (which holds `size` bytes of complete lines); on any failure cut it back to `size`.

    Never creates the file (a folder removed during the run is an error, as for the atomic writes).
    """
    fd = os.open(path, os.O_WRONLY | os.O_APPEND)
    try:
        view = memoryview(line)
        while view:
            view = view[os.write(fd, view):]
    except BaseException:
        try:
            os.ftruncate(fd, size)
        except OSError:
            pass
        raise
    finally:
        os.close(fd)


def complete_text(path: Path) -> str:
    """The text of `path` up to its last newline: a partial last line (a process killed mid-write) is left out."""
    data = Path(path).read_bytes()
    end = data.rfind(b"\n") + 1
    return data[:end].decode("utf-8")


def repair_csv(path: Path) -> bool:
    """Cut a partial last line (a process killed mid-write) off `path`; True if there was one."""
    path = Path(path)
    data = path.read_bytes()
    end = data.rfind(b"\n") + 1
    if end == len(data):
        return False
    with open(path, "r+b") as fh:
        fh.truncate(end)
    return True


def _fmt(v):
    if type(v) is float and v - v == 0.0:  # the common case, a finite Python float (inf - inf and NaN are NaN)
        return repr(v)
    if isinstance(v, (float, np.floating)):
        return repr(float(v)) if math.isfinite(v) else ("nan" if math.isnan(v) else str(float(v)))
    if isinstance(v, np.integer):
        return int(v)
    return v


def write_json(path: Path, obj) -> None:
    """Atomic JSON (NaN written as null)."""

    def clean(o):
        if isinstance(o, dict):
            return {str(k): clean(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [clean(v) for v in o]
        if isinstance(o, (np.floating, float)):
            return float(o) if math.isfinite(o) else None
        if isinstance(o, np.integer):
            return int(o)
        if isinstance(o, np.ndarray):
            return clean(o.tolist())
        if isinstance(o, (str, int, bool)) or o is None:
            return o
        return str(o)

    atomic_write_text(Path(path), json.dumps(clean(obj), indent=2) + "\n")


def read_csv(path: Path) -> Dict[str, np.ndarray]:
    """A statistics CSV as columns (numbers where they parse); a partial last line is left out (`complete_text`)."""
    rows = list(csv.DictReader(io.StringIO(complete_text(path), newline="")))
    cols: Dict[str, np.ndarray] = {}
    if not rows:
        return cols
    for k in rows[0].keys():
        vals = [r.get(k, "") for r in rows]
        try:
            cols[k] = np.array([float(v) if v not in ("", None) else np.nan for v in vals])
        except ValueError:
            cols[k] = np.array(vals, dtype=object)
    return cols
