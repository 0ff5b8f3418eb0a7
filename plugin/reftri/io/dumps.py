"""Read LIGGGHTS (and LAMMPS) ``dump custom`` text files into `Frame`s.

Works on finished runs and on runs that are still writing their dumps.

File format (one frame; frames repeat in a multi-frame file)::

    ITEM: TIMESTEP
    1000
    ITEM: NUMBER OF ATOMS
    196
    ITEM: BOX BOUNDS pp ff ff          (triclinic: ITEM: BOX BOUNDS xy xz yz pp ff ff)
    0 0.1                              (triclinic: xlo_bound xhi_bound xy)
    0 0.1                              (           ylo_bound yhi_bound xz)
    0 0.1                              (           zlo_bound zhi_bound yz)
    ITEM: ATOMS id type x y z vx vy vz radius
    1 1 0.012 0.012 0.0108 2 0 -0.17 0.004
    ...                                (NUMBER OF ATOMS rows, any row order)

Columns are found by name and may come in any order:

- ``id`` (required), ``radius`` or ``diameter`` (required);
- positions (required), the first of these sets that is present: ``xu yu zu``
  (unwrapped), ``xsu ysu zsu`` (scaled unwrapped), ``x y z`` (wrapped), ``xs ys zs``
  (scaled wrapped). Scaled coordinates are mapped to box coordinates with the
  frame's BOX BOUNDS (triclinic boxes too). Wrapped coordinates are unwrapped with
  the image flags ``ix iy iz`` when they are dumped; if they are not and the box
  is periodic, a `DumpWarning` says that particles crossing the periodic boundary
  will jump;
- velocities ``vx vy vz`` (optional: without them ``Frame.v`` is None and the
  tracker uses central differences of positions);
- every other column (``type``, ``mass``, ``c_...``, ``f_...``) is kept, sorted
  like the particles, in ``Frame.extra`` under its own name.

Rows are sorted by id in the Frame (LIGGGHTS writes them in its internal storage
order, which is not id order). ``Frame.extra`` also holds ``box`` (a `Box`, or
None if the frame has no BOX BOUNDS), ``dump_file`` and ``dump_line`` (1-based
line of the frame's first ``ITEM:`` line).

Time: LIGGGHTS dumps carry only the step number. With ``timestep=dt`` (the
value of LIGGGHTS's ``timestep`` command) ``Frame.time = step * dt``; without it
``Frame.time`` is the LAMMPS ``ITEM: TIME`` value if the dump has one, else
``float(step)``. (``step * dt`` is wrong if the run changed ``timestep`` or used
``reset_timestep``; pass the right times yourself then.)

Dimension (`dim`): 3 keeps x, y, z; 2 drops z (quasi-2D scenes such as the
biaxial test: one layer of spheres at z = 0 with vz = 0), without checking that
the frame is planar. ``dim=None`` decides from the first non-empty frame of the
file or series: 2 if all its z are exactly equal and all vz (if dumped) are
exactly 0 (or if there is no z column at all), else 3; the choice is then kept,
and a later frame that is not planar raises `DumpError` (a single flat layer at
step 0 of a 3D run, or a lone particle, would otherwise silently lose z). Empty
frames before that decision have 3 columns. Pass `dim` explicitly whenever you
know it.

Completeness: a frame is accepted only when all its NUMBER OF ATOMS rows are
present as complete lines (ending in a newline: LIGGGHTS ends every line with
one, so a last line without it was cut, maybe inside a number, and is never
trusted, not even in a finished file). LIGGGHTS opens per-step files
(``dump ... post/dump*.liggghts``) under their final name and writes them in
4 KiB chunks without renaming, and it appends to a single file frame by frame,
so a reader can see any prefix of a frame. The strict readers (`read_dump`,
`iter_dump_frames`) treat files as finished: a trailing incomplete frame is a
`DumpError`. `DumpWatcher` treats the last file of a series as being written:
its incomplete trailing frame is left for a later poll; an earlier file (a later
one exists, so LIGGGHTS has closed it) is finished and read strictly.

Errors: every problem raises `DumpError` (a ValueError) naming the file and the
1-based line number: truncated frames, rows with the wrong number of fields or
non-numeric values, missing columns (naming the columns found), duplicate ids,
NaN/inf in the id, position, velocity, radius or image columns (naming the
particle), steps that do not increase. NaN in other columns is passed through.
Particles may appear and disappear between frames: each frame has its own ids.

Not handled: ``dump local`` (ITEM: ENTRIES), binary or gzipped dumps, and
per-processor files (``dump.%.*``: several files per step; they show up as a
repeated step and raise).
"""
from __future__ import annotations

import io
import os
import re
import time as _time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, Iterable, Iterator, List, Optional, Tuple, Union

import numpy as np

from reftri.core.frame import Frame, FrameError

__all__ = [
    "Box",
    "DumpError",
    "DumpWarning",
    "DumpWatcher",
    "dump_files",
    "iter_dump_frames",
    "read_dump",
    "watch_dumps",
]

PathLike = Union[str, "os.PathLike[str]"]

#: default file name pattern when a directory is given (LIGGGHTS examples: post/dump*.liggghts)
DEFAULT_PATTERN = "dump*"

_CHUNK = 1 << 24  # bytes read at a time from a dump file
_NUMBER = re.compile(r"[+-]?(?:(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|nan|inf|infinity)", re.IGNORECASE)
_POSITION_SETS = (("xu", "yu", "zu"), ("xsu", "ysu", "zsu"), ("x", "y", "z"), ("xs", "ys", "zs"))


class DumpError(ValueError):
    """A malformed, truncated or inconsistent dump file.

    Attributes: ``path`` (file or pattern, may be None), ``line`` (1-based line
    number, or None when the problem is not at one line) and ``reason`` (the
    message without the location).
    """

    def __init__(self, path: Optional[PathLike], line: Optional[int], reason: str):
        self.path = None if path is None else str(path)
        self.line = line
        self.reason = reason
        if self.path is None:
            text = reason
        elif line is None:
            text = f"{self.path}: {reason}"
        else:
            text = f"{self.path}, line {line}: {reason}"
        super().__init__(text)

    def __reduce__(self):  # keep the exception picklable (multiprocessing)
        return (type(self), (self.path, self.line, self.reason))


class DumpWarning(UserWarning):
    """Something in a dump that is legal but likely to give wrong results."""


# ---------------------------------------------------------------------- box
@dataclass(frozen=True)
class Box:
    """The simulation box of one frame, from ``ITEM: BOX BOUNDS``.

    ``lo``/``hi`` are the box edges (for a triclinic box: of the parallelepiped
    before tilting, i.e. LAMMPS's xlo..zhi, not the bounding box that the dump
    lists); ``tilt`` is (xy, xz, yz) or None; ``boundary`` the three LAMMPS
    boundary flags (e.g. ("pp", "ff", "ff")), or None if the dump does not give
    them (old format).
    """

    lo: Tuple[float, float, float]
    hi: Tuple[float, float, float]
    tilt: Optional[Tuple[float, float, float]] = None
    boundary: Optional[Tuple[str, str, str]] = None

    @property
    def lengths(self) -> np.ndarray:
        """Edge lengths (lx, ly, lz)."""
        return np.asarray(self.hi, dtype=float) - np.asarray(self.lo, dtype=float)

    @property
    def triclinic(self) -> bool:
        return self.tilt is not None

    @property
    def periodic(self) -> Tuple[bool, bool, bool]:
        """Periodicity per axis; unknown (no flags in the dump) counts as periodic."""
        if self.boundary is None:
            return (True, True, True)
        return tuple(flag.startswith("p") for flag in self.boundary)  # type: ignore[return-value]

    @property
    def matrix(self) -> np.ndarray:
        """H with the box edge vectors a, b, c as columns: x = lo + H @ s."""
        lx, ly, lz = self.lengths
        xy, xz, yz = self.tilt if self.tilt is not None else (0.0, 0.0, 0.0)
        return np.array([[lx, xy, xz], [0.0, ly, yz], [0.0, 0.0, lz]])

    def from_scaled(self, s: np.ndarray) -> np.ndarray:
        """Box coordinates of scaled (fractional) coordinates s, shape (N, 3)."""
        return np.asarray(self.lo, dtype=float) + s @ self.matrix.T

    def image_shift(self, image: np.ndarray) -> np.ndarray:
        """Displacement that unwraps positions with image flags, shape (N, 3)."""
        return image @ self.matrix.T


def _parse_box(header: str, lines: List[str], path: str, line: int) -> Box:
    words = header.split()[2:]  # after "BOX BOUNDS"
    triclinic = words[:3] == ["xy", "xz", "yz"]
    flags = words[3:] if triclinic else words
    values = []
    for k, text in enumerate(lines):
        parts = text.split()
        want = 3 if triclinic else 2
        if len(parts) != want:
            raise DumpError(path, line + 1 + k, f"BOX BOUNDS line should have {want} numbers, found {text.strip()!r}")
        try:
            values.append([float(p) for p in parts])
        except ValueError:
            raise DumpError(path, line + 1 + k, f"non-numeric BOX BOUNDS line {text.strip()!r}") from None
    v = np.array(values)
    if not np.isfinite(v).all():
        raise DumpError(path, line + 1, "non-finite BOX BOUNDS")
    boundary = tuple(flags) if len(flags) == 3 else None
    if not triclinic:
        return Box(lo=tuple(v[:, 0]), hi=tuple(v[:, 1]), boundary=boundary)  # type: ignore[arg-type]
    # the dump lists the bounding box of the tilted cell: undo it (LAMMPS dump docs)
    xy, xz, yz = v[0, 2], v[1, 2], v[2, 2]
    xlo = v[0, 0] - min(0.0, xy, xz, xy + xz)
    xhi = v[0, 1] - max(0.0, xy, xz, xy + xz)
    ylo = v[1, 0] - min(0.0, yz)
    yhi = v[1, 1] - max(0.0, yz)
    return Box(
        lo=(float(xlo), float(ylo), float(v[2, 0])),
        hi=(float(xhi), float(yhi), float(v[2, 1])),
        tilt=(float(xy), float(xz), float(yz)),
        boundary=boundary,  # type: ignore[arg-type]
    )


# ------------------------------------------------------------- raw scanning
@dataclass
class _RawFrame:
    """One complete frame as text-level data, before interpretation."""

    step: int
    time: Optional[float]
    box: Optional[Box]
    columns: List[str]
    values: np.ndarray  # (N, K) float64
    frame_line: int  # first ITEM: line of the frame
    step_line: int
    atoms_line: int  # the ITEM: ATOMS header
    natoms_line: int

    @property
    def row_line(self) -> int:
        return self.atoms_line + 1


def _rows(k: int) -> str:
    return f"{k} row" if k == 1 else f"{k} rows"


class _Incomplete(Exception):
    """The frame being scanned runs past the end of the available lines."""

    def __init__(self, description: str):
        super().__init__(description)
        self.description = description


def _parse_rows(block: bytes, n: int, columns: List[str], row_line: int, path: str) -> np.ndarray:
    """The (n, K) values of n data rows; DumpError at the first bad line."""
    k = len(columns)
    if n == 0:
        return np.empty((0, k))
    text = block.decode("latin-1")
    vals = None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            vals = np.loadtxt(io.StringIO(text), dtype=np.float64, comments=None, ndmin=2)
    except ValueError:
        vals = None
    if vals is not None and vals.shape == (n, k):
        return vals
    # slow path, only on error: find the first offending line
    for i, line in enumerate(text.split("\n")):
        fields = line.split()
        if len(fields) != k:
            what = "a blank line" if not fields else f"{len(fields)} fields"
            raise DumpError(
                path, row_line + i, f"expected {k} fields ({' '.join(columns)}) but found {what}"
            )
        for j, tok in enumerate(fields):
            if not _NUMBER.fullmatch(tok):
                raise DumpError(
                    path, row_line + i, f"non-numeric value {tok!r} in column {columns[j]!r} (field {j + 1})"
                )
    raise DumpError(path, row_line, "could not parse the atom rows of this frame")  # pragma: no cover


class _Scan:
    """Iterate over the complete frames at the start of `buf`.

    `first_line` is the file line number of buf's first line. Yields (raw frame,
    end byte offset in buf, lines used), one frame at a time (a bad frame raises
    only after the good ones before it were taken). Afterwards ``tail``
    describes an incomplete frame left at the end (None if only blank space is
    left). With ``final`` the buffer is the end of a finished file: an
    incomplete frame, or a last line without end-of-line, raises DumpError.
    """

    def __init__(self, buf: bytes, first_line: int, final: bool, path: str, prev: Optional[Tuple[int, int, int]] = None):
        self.buf, self.first_line, self.final, self.path, self.prev = buf, first_line, final, path, prev
        self.tail: Optional[str] = None

    def __iter__(self) -> Iterator[Tuple[_RawFrame, int, int]]:
        buf, path, first_line = self.buf, self.path, self.first_line
        arr = np.frombuffer(buf, dtype=np.uint8)
        ends = np.flatnonzero(arr == 10)
        nlines = len(ends)
        starts = np.empty(nlines, dtype=np.int64)
        if nlines:
            starts[0] = 0
            starts[1:] = ends[:-1] + 1
        rest = buf[(int(ends[-1]) + 1) if nlines else 0 :]
        partial = bool(rest.strip())  # a last line without end-of-line

        def text(i: int) -> str:
            return buf[starts[i] : ends[i]].decode("latin-1").strip()

        def loc(i: int) -> int:
            return first_line + i

        li = 0
        prev = self.prev
        while True:
            while li < nlines and not text(li):  # blank lines between frames
                li += 1
            if li >= nlines:
                if partial:
                    self.tail = f"incomplete line at line {loc(nlines)}"
                    if self.final:
                        raise DumpError(path, loc(nlines), "truncated file: the last line has no end-of-line")
                return
            frame_start = li
            try:
                raw, li = _scan_frame(buf, starts, ends, li, nlines, text, loc, path, prev)
            except _Incomplete as inc:
                self.tail = inc.description + (" and an incomplete line" if partial else "")
                if self.final:
                    raise DumpError(path, loc(frame_start), "truncated frame: " + self.tail) from None
                return
            prev = (raw.step, raw.values.shape[0], raw.frame_line)
            yield raw, int(ends[li - 1]) + 1, li


def _scan_frame(
    buf: bytes,
    starts: np.ndarray,
    ends: np.ndarray,
    li: int,
    nlines: int,
    text: Callable[[int], str],
    loc: Callable[[int], int],
    path: str,
    prev: Optional[Tuple[int, int, int]],
) -> Tuple[_RawFrame, int]:
    """Scan the frame starting at line index li; returns (raw frame, next line index)."""
    frame_line = loc(li)
    step = natoms = None
    step_line = natoms_line = 0
    box: Optional[Box] = None
    ftime: Optional[float] = None

    def need(i: int, what: str) -> None:
        if i >= nlines:
            raise _Incomplete(f"the file ends in the {what} of the frame starting at line {frame_line}")

    def value_line(i: int, item: str, kind):
        need(i, "header")
        s = text(i)
        try:
            return kind(s)
        except ValueError:
            raise DumpError(path, loc(i), f"expected {'an integer' if kind is int else 'a number'} after ITEM: {item}, found {s!r}") from None

    while True:
        need(li, "header")
        s = text(li)
        if not s:
            li += 1
            continue
        if not s.startswith("ITEM:"):
            if prev is not None and _NUMBER.fullmatch(s.split()[0] if s.split() else ""):
                pstep, pn, pline = prev
                raise DumpError(
                    path,
                    loc(li),
                    f"expected 'ITEM: TIMESTEP' but found a data row: the frame of step {pstep} "
                    f"(line {pline}) has more rows than its NUMBER OF ATOMS ({pn})",
                )
            raise DumpError(path, loc(li), f"expected an 'ITEM:' line, found {s[:60]!r}")
        item = s[5:].strip()
        if item == "TIMESTEP":
            if step is not None:
                raise DumpError(path, loc(li), f"new ITEM: TIMESTEP but the frame starting at line {frame_line} has no ITEM: ATOMS section")
            step = value_line(li + 1, item, int)
            step_line = loc(li)
            li += 2
        elif item == "NUMBER OF ATOMS":
            natoms = value_line(li + 1, item, int)
            natoms_line = loc(li)
            if natoms < 0:
                raise DumpError(path, loc(li + 1), f"negative NUMBER OF ATOMS {natoms}")
            li += 2
        elif item.startswith("BOX BOUNDS"):
            need(li + 3, "header")
            box = _parse_box(item, [text(li + k) for k in (1, 2, 3)], path, loc(li))
            li += 4
        elif item == "TIME":  # LAMMPS dump_modify time yes
            ftime = value_line(li + 1, item, float)
            li += 2
        elif item == "UNITS":  # LAMMPS dump_modify units yes
            need(li + 1, "header")
            li += 2
        elif item == "ATOMS" or item.startswith("ATOMS "):
            columns = item[5:].split()
            atoms_line = loc(li)
            if step is None:
                raise DumpError(path, atoms_line, f"ITEM: ATOMS without ITEM: TIMESTEP in the frame starting at line {frame_line}")
            if natoms is None:
                raise DumpError(path, atoms_line, f"ITEM: ATOMS without ITEM: NUMBER OF ATOMS in the frame of step {step}")
            if not columns:
                raise DumpError(path, atoms_line, "ITEM: ATOMS line names no columns")
            li += 1
            break
        else:
            raise DumpError(path, loc(li), f"unsupported section {s!r} (this reader handles 'dump custom' atom files)")

    # data rows: exactly natoms complete lines, none of them an ITEM: line
    avail = min(natoms, nlines - li)
    if avail > 0:
        first = starts[li : li + avail]
        arr = np.frombuffer(buf, dtype=np.uint8)
        cand = np.flatnonzero(arr[np.minimum(first, len(buf) - 1)] == ord("I"))
        for c in cand:
            if buf.startswith(b"ITEM:", int(first[c])):
                raise DumpError(
                    path,
                    loc(li + int(c)),
                    f"truncated frame: step {step} (line {step_line}) declares {natoms} atoms "
                    f"(line {natoms_line}) but only {_rows(int(c))} follow before this line",
                )
    if avail < natoms:
        raise _Incomplete(
            f"step {step} (line {step_line}) declares {natoms} atoms (line {natoms_line}) "
            f"but the file ends after {_rows(avail)}"
        )
    if natoms:
        block = buf[starts[li] : ends[li + natoms - 1]]
    else:
        block = b""
    values = _parse_rows(block, natoms, columns, loc(li), path)
    raw = _RawFrame(
        step=step,
        time=ftime,
        box=box,
        columns=columns,
        values=values,
        frame_line=frame_line,
        step_line=step_line,
        atoms_line=atoms_line,
        natoms_line=natoms_line,
    )
    return raw, li + natoms


# ----------------------------------------------------- interpreting columns
@dataclass
class _Layout:
    """Which column holds what, for one ITEM: ATOMS header."""

    id: int
    radius: int
    radius_scale: float
    pos_kind: str  # "u", "su", "", "s"
    pos: List[int]  # 2 or 3 column indices (z may be missing)
    vel: Optional[List[int]]
    image: Optional[List[Optional[int]]]  # per axis, None where not dumped
    extra: List[Tuple[str, int]]
    used: List[int]


def _layout(columns: List[str], path: str, line: int) -> _Layout:
    index: Dict[str, int] = {}
    for j, name in enumerate(columns):
        if name in index:
            raise DumpError(path, line, f"column {name!r} appears twice in ITEM: ATOMS")
        index[name] = j
    found = " ".join(columns)
    if "id" not in index:
        raise DumpError(path, line, f"missing column 'id' (columns found: {found})")
    if "radius" in index:
        radius, scale = index["radius"], 1.0
    elif "diameter" in index:
        radius, scale = index["diameter"], 0.5
    else:
        raise DumpError(path, line, f"missing column 'radius' (or 'diameter') (columns found: {found})")
    chosen = None
    for names in _POSITION_SETS:  # a complete set first, then one without z
        if all(n in index for n in names):
            chosen = names
            break
    if chosen is None:
        for names in _POSITION_SETS:
            if names[0] in index and names[1] in index:
                chosen = names[:2]
                break
    if chosen is None:
        raise DumpError(
            path,
            line,
            "missing position columns: need x y z, xu yu zu, xs ys zs or xsu ysu zsu "
            f"(columns found: {found})",
        )
    kind = chosen[0][1:]
    pos = [index[n] for n in chosen]
    vnames = [n for n in ("vx", "vy", "vz") if n in index]
    if not vnames:
        vel = None
    elif vnames in (["vx", "vy", "vz"], ["vx", "vy"]):
        vel = [index[n] for n in vnames]
    else:
        missing = [n for n in ("vx", "vy", "vz") if n not in index]
        raise DumpError(path, line, f"incomplete velocity columns: found {' '.join(vnames)}, missing {' '.join(missing)}")
    image = None
    if kind in ("", "s") and any(n in index for n in ("ix", "iy", "iz")):
        image = [index.get(n) for n in ("ix", "iy", "iz")]
    used = [index["id"], radius] + pos + (vel or []) + [j for j in (image or []) if j is not None]
    extra = [(name, j) for j, name in enumerate(columns) if j not in used]
    return _Layout(index["id"], radius, scale, kind, pos, vel, image, extra, used)


def _list_particles(rows: np.ndarray, ids: Optional[np.ndarray], row_line: int, limit: int = 5) -> str:
    parts = []
    for r in rows[:limit]:
        who = f"particle id {int(ids[r])}" if ids is not None else "particle"
        parts.append(f"{who} at line {row_line + int(r)}")
    more = len(rows) - limit
    return ", ".join(parts) + (f" and {more} more" if more > 0 else "")


class _FrameBuilder:
    """Turns raw frames into Frames; holds the per-series state (dim, order)."""

    def __init__(self, timestep: Optional[float], dim: Optional[int], check_order: bool):
        if dim not in (None, 2, 3):
            raise ValueError(f"dim must be 2, 3 or None, got {dim!r}")
        if timestep is not None and not (np.isfinite(timestep) and timestep > 0):
            raise ValueError(f"timestep (dt) must be a positive number, got {timestep!r}")
        self.timestep = timestep
        self.dim = dim
        self.check_order = check_order
        self.auto_dim: Optional[int] = None
        self.auto_from = ""
        self.last: Optional[Tuple[int, str]] = None  # (step, where)
        self.warned_wrapped = False
        self._layouts: Dict[Tuple[str, ...], _Layout] = {}

    def build(self, raw: _RawFrame, path: str) -> Frame:
        where = f"{path} (step {raw.step}, line {raw.frame_line})"
        if self.check_order and self.last is not None and raw.step <= self.last[0]:
            raise DumpError(
                path,
                raw.step_line,
                f"step {raw.step} does not come after step {self.last[0]} of the previous frame "
                f"({self.last[1]}); frames must be in increasing step order (pass check_order=False "
                "to accept e.g. a reset_timestep)",
            )
        key = tuple(raw.columns)
        lay = self._layouts.get(key)
        if lay is None:
            lay = _layout(raw.columns, path, raw.atoms_line)
            self._layouts[key] = lay
        vals = raw.values
        n = vals.shape[0]
        row_line = raw.row_line
        ids_f = vals[:, lay.id]

        bad = np.flatnonzero(~np.isfinite(vals[:, lay.used]).all(axis=1))
        if bad.size:
            r = int(bad[0])
            cols = [raw.columns[j] for j in lay.used if not np.isfinite(vals[r, j])]
            ids_known = np.isfinite(ids_f[bad]).all()
            raise DumpError(
                path,
                row_line + r,
                f"non-finite value in column {', '.join(repr(c) for c in cols)} for "
                + _list_particles(bad, ids_f if ids_known else None, row_line),
            )
        ids = ids_f.astype(np.int64)
        nonint = np.flatnonzero(ids != ids_f)
        if nonint.size:
            r = int(nonint[0])
            raise DumpError(path, row_line + r, f"particle id {ids_f[r]!r} is not an integer")
        order = np.argsort(ids, kind="stable")
        sids = ids[order]
        dup = np.flatnonzero(sids[1:] == sids[:-1])
        if dup.size:
            _, first = np.unique(ids, return_index=True)
            repeat = np.ones(n, dtype=bool)
            repeat[first] = False
            rows = np.flatnonzero(repeat)  # rows repeating an id seen before, in file order
            dup_ids = list(dict.fromkeys(int(i) for i in ids[rows]))
            msgs = []
            for d in dup_ids[:5]:
                lines = row_line + np.flatnonzero(ids == d)
                msgs.append(f"id {d} at lines {', '.join(str(int(x)) for x in lines)}")
            more = f" and {len(dup_ids) - 5} more ids" if len(dup_ids) > 5 else ""
            raise DumpError(path, row_line + int(rows[0]), "duplicate particle ids: " + "; ".join(msgs) + more)
        radii = vals[:, lay.radius] * lay.radius_scale
        nonpos = np.flatnonzero(radii <= 0)
        if nonpos.size:
            r = int(nonpos[0])
            raise DumpError(path, row_line + r, f"non-positive radius {radii[r]!r} for " + _list_particles(nonpos, ids, row_line))

        x = self._positions(raw, lay, vals, path)
        v = vals[:, lay.vel] if lay.vel is not None else None
        d = self._choose_dim(raw, lay, x, v, path, where)
        if x.shape[1] > d:
            x = x[:, :d]
        if v is not None:
            if v.shape[1] < d:
                raise DumpError(path, raw.atoms_line, "velocity columns vx vy without vz in a 3D frame")
            v = v[:, :d]

        extra: Dict[str, object] = {"box": raw.box, "dump_file": path, "dump_line": raw.frame_line}
        for name, j in lay.extra:
            col = vals[order, j]
            if name in ("type", "mol") and np.isfinite(col).all() and (col == np.round(col)).all():
                col = col.astype(np.int64)
            extra[name] = col
        if self.timestep is not None:
            t = raw.step * self.timestep
        elif raw.time is not None:
            t = raw.time
        else:
            t = float(raw.step)
        fields = dict(
            ids=sids,
            x=x[order],
            v=None if v is None else v[order],
            radii=radii[order],
            time=float(t),
            step=int(raw.step),
            source=where,
            extra=extra,
        )
        if n == 0:
            frame = _empty_frame(fields)
        else:
            try:
                frame = Frame(**fields)
            except FrameError as e:  # pragma: no cover - the checks above should catch everything
                raise DumpError(path, raw.frame_line, str(e)) from None
        self.last = (raw.step, where)
        return frame

    def _positions(self, raw: _RawFrame, lay: _Layout, vals: np.ndarray, path: str) -> np.ndarray:
        p = vals[:, lay.pos]
        kind = lay.pos_kind
        box = raw.box
        needs_box = kind in ("s", "su") or lay.image is not None
        if needs_box and box is None:
            what = "scaled coordinates" if kind in ("s", "su") else "image flags"
            raise DumpError(path, raw.atoms_line, f"{what} need ITEM: BOX BOUNDS, which this frame does not have")
        if kind in ("", "s") and lay.image is None and box is not None and not self.warned_wrapped:
            per = box.periodic[: 2 if (self.dim == 2 or len(lay.pos) == 2) else 3]
            if any(per):
                self.warned_wrapped = True
                warnings.warn(
                    f"{path}: positions are wrapped into the periodic box and there are no image "
                    "flags; particles crossing a periodic boundary will jump. Dump xu yu zu or add ix iy iz.",
                    DumpWarning,
                    stacklevel=2,
                )
        if not needs_box:
            return p
        if kind == "u":
            return p
        two = p.shape[1] == 2
        if two:
            if box is not None and box.tilt is not None and (box.tilt[1] != 0 or box.tilt[2] != 0):
                raise DumpError(path, raw.atoms_line, "no z column, but the triclinic box has xz/yz tilt")
            p = np.column_stack([p, np.zeros(len(p))])
        if kind in ("s", "su"):
            p = box.from_scaled(p)
        if lay.image is not None:
            img = np.zeros((len(p), 3))
            for a, j in enumerate(lay.image):
                if j is not None:
                    img[:, a] = vals[:, j]
            nonint = np.flatnonzero((img != np.round(img)).any(axis=1))
            if nonint.size:
                raise DumpError(path, raw.row_line + int(nonint[0]), "image flag is not an integer")
            p = p + box.image_shift(img)
        return p[:, :2] if two else p

    def _choose_dim(self, raw, lay, x, v, path, where) -> int:
        if self.dim == 2:
            return 2
        if x.shape[1] == 2:
            if self.dim == 3:
                raise DumpError(path, raw.atoms_line, "dim=3 but the frame has no z column")
            return 2
        if self.dim == 3:
            return 3
        # automatic
        if len(x) == 0:
            return self.auto_dim or 3
        z = x[:, 2]
        planar = bool(z.min() == z.max()) and (v is None or v.shape[1] < 3 or not v[:, 2].any())
        if self.auto_dim is None:
            self.auto_dim = 2 if planar else 3
            self.auto_from = where
        elif self.auto_dim == 2 and not planar:
            raise DumpError(
                path,
                raw.frame_line,
                f"frame is not planar (z from {z.min():g} to {z.max():g}"
                + ("" if v is None or v.shape[1] < 3 else f", |vz| up to {np.abs(v[:, 2]).max():g}")
                + f"), but dim=2 was chosen automatically from the planar first frame ({self.auto_from}); "
                "pass dim=3 (or dim=2 to drop z anyway)",
            )
        return self.auto_dim


def _empty_frame(fields: Dict[str, object]) -> Frame:
    """A Frame without particles (e.g. before LIGGGHTS's fix insert/pour has inserted any).

    ``Frame.check`` currently fails on (0, d) arrays (``nonfinite_rows`` cannot
    reshape an empty array), so when it does, the frame is assembled without the
    checks, which have nothing to check anyway.
    """
    try:
        return Frame(**fields)  # type: ignore[arg-type]
    except ValueError:
        frame = object.__new__(Frame)
        for name, value in fields.items():
            object.__setattr__(frame, name, value)
        frame.ids = np.asarray(frame.ids, dtype=np.int64).reshape(-1)
        frame.radii = np.asarray(frame.radii, dtype=np.float64).reshape(-1)
        return frame


# ------------------------------------------------------------ file readers
class _DumpFile:
    """Reading state of one dump file: how far it has been consumed."""

    def __init__(self, path: PathLike):
        self.path = Path(path)
        self.name = str(path)
        self.offset = 0  # bytes consumed (end of the last accepted frame)
        self.line = 1  # line number at offset
        self.nframes = 0
        self.done = False
        self.tail: Optional[str] = None  # incomplete frame waiting at the end
        self.size = -1  # size at the last read
        self.prev: Optional[Tuple[int, int, int]] = None  # (step, natoms, line) of the last frame

    def read(self, builder: _FrameBuilder, final: bool) -> Iterator[Frame]:
        """New complete frames from offset on. ``final``: the file is finished."""
        try:
            fh = open(self.path, "rb")
        except FileNotFoundError:
            if final:
                raise
            return
        with fh:
            size = os.fstat(fh.fileno()).st_size
            self.size = size
            if size < self.offset:
                raise DumpError(
                    self.name, None,
                    f"file shrank from {self.offset} to {size} bytes while being read (rewritten by a new run?)",
                )
            fh.seek(self.offset)
            buf = b""
            self.tail = None
            while True:
                data = fh.read(_CHUNK)
                at_end = not data
                buf = buf + data if buf else data
                base_offset, base_line = self.offset, self.line
                scan = _Scan(buf, base_line, final and at_end, self.name, self.prev)
                used = 0
                for raw, end_byte, nlines in scan:
                    frame = builder.build(raw, self.name)
                    self.offset = base_offset + end_byte
                    self.line = base_line + nlines
                    self.prev = (raw.step, raw.values.shape[0], raw.frame_line)
                    used = end_byte
                    self.nframes += 1
                    yield frame
                tail = scan.tail
                buf = buf[used:]
                if at_end:
                    self.tail = tail
                    break
        if final:
            if self.nframes == 0:
                raise DumpError(self.name, None, "no frames: the file is empty (no ITEM: TIMESTEP)")
            self.done = True


def _natural_key(path: PathLike) -> tuple:
    """Sort key ordering numbers numerically: dump.200 before dump.1000."""
    return tuple(int(t) if t.isdigit() else t for t in re.split(r"(\d+)", str(path)))


def _has_magic(s: str) -> bool:
    return any(c in s for c in "*?[")


def _series_key(path: Path) -> str:
    return re.sub(r"\d+", "#", path.name)


def dump_files(pattern: PathLike, *, name_pattern: str = DEFAULT_PATTERN) -> List[Path]:
    """The files of a dump series in step order.

    `pattern` is a glob (``post/dump*.liggghts``, ``run/dump.*.liggghts``) or a
    directory (then `name_pattern` is globbed inside it). Files are ordered by
    the numbers in their names, numerically (dump.200 before dump.1000). Raises
    DumpError if the matched files form several series (e.g. ``dump.*.liggghts``
    and ``dump.liggghts``, or per-step files of two different dumps).
    """
    p = Path(pattern)
    if p.is_file():
        return [p]
    glob_text = str(p / name_pattern) if p.is_dir() else str(pattern)
    if _has_magic(glob_text):
        import glob as _glob

        files = [Path(f) for f in _glob.glob(glob_text) if os.path.isfile(f)]
    else:
        files = [p] if p.is_file() else []
    files.sort(key=_natural_key)
    series = sorted({_series_key(f) for f in files})
    if len(series) > 1:
        raise DumpError(
            glob_text, None,
            f"the files form {len(series)} different series ({', '.join(series[:6])}"
            f"{', ...' if len(series) > 6 else ''}); "
            "pass a pattern that matches one dump only",
        )
    return files


# --------------------------------------------------------------- public API
def read_dump(
    path: PathLike,
    *,
    timestep: Optional[float] = None,
    dim: Optional[int] = None,
    check_order: bool = True,
) -> List[Frame]:
    """All frames of one finished dump file (one or many frames), in file order.

    Strict: any problem, including a truncated last frame, raises `DumpError`
    naming the file and line. `timestep` is the simulation time step dt (time =
    step * dt); `dim` is 2, 3 or None (automatic, see the module docstring);
    `check_order` requires increasing steps.
    """
    p = Path(path)
    if p.is_dir() or (not p.exists() and _has_magic(str(path))):
        raise ValueError(f"read_dump reads one file; use iter_dump_frames for {path}")
    builder = _FrameBuilder(timestep, dim, check_order)
    return list(_DumpFile(p).read(builder, final=True))


def iter_dump_frames(
    pattern_or_paths: Union[PathLike, Iterable[PathLike]],
    *,
    timestep: Optional[float] = None,
    dim: Optional[int] = None,
    name_pattern: str = DEFAULT_PATTERN,
    check_order: bool = True,
) -> Iterator[Frame]:
    """Frames of a finished dump series, in time order, one file at a time.

    `pattern_or_paths`: a glob pattern of per-step files (``post/dump*.liggghts``,
    ordered by the step number in their names, numerically), a directory
    (`name_pattern` is globbed inside it), a single (multi-frame) file, or a list
    of files (also ordered numerically by name). Strict like `read_dump`; the
    steps must increase across all files unless ``check_order=False``.
    """
    if isinstance(pattern_or_paths, (str, os.PathLike)):
        files = dump_files(pattern_or_paths, name_pattern=name_pattern)
        if not files:
            raise FileNotFoundError(f"no dump files match {pattern_or_paths}")
    else:
        files = sorted((Path(f) for f in pattern_or_paths), key=_natural_key)
    builder = _FrameBuilder(timestep, dim, check_order)
    for f in files:
        yield from _DumpFile(f).read(builder, final=True)


class DumpWatcher:
    """Frames of a dump series that LIGGGHTS may still be writing.

    `source` is a directory (files matching `name_pattern` in it, default
    ``dump*``), a glob pattern (``post/dump*.liggghts``) or a single appended
    file (which may not exist yet). `poll` returns the frames completed since
    the last poll, in step order, and never a partial frame:

    - the last file of the series is taken to be still written: an incomplete
      frame at its end (header or rows missing, or a last line without newline)
      is left for a later poll;
    - a file followed by a later file is finished (LIGGGHTS closes a per-step
      file before it opens the next): it is read strictly, so a truncated
      frame there raises `DumpError`;
    - a malformed complete frame raises `DumpError`. Frames that precede a bad
      frame in the same poll are returned first, the error is raised by the
      next `poll`.

    Example::

        w = DumpWatcher("post", name_pattern="dump*.liggghts", timestep=1e-5, dim=2)
        for frame in w.watch(idle_timeout=600, stop_file="post/done"):
            tracker.step(frame)
    """

    def __init__(
        self,
        source: PathLike,
        *,
        name_pattern: str = DEFAULT_PATTERN,
        timestep: Optional[float] = None,
        dim: Optional[int] = None,
        check_order: bool = True,
    ):
        self.source = str(source)
        self.name_pattern = name_pattern
        self._builder = _FrameBuilder(timestep, dim, check_order)
        self._files: Dict[str, _DumpFile] = {}
        self._max_key: Optional[tuple] = None
        self._max_name = ""
        self._error: Optional[DumpError] = None
        self._signature: Tuple = ()
        self.frames_read = 0
        self.last_change = _time.monotonic()  # when new bytes or files were last seen

    # ---------------------------------------------------------------- files
    def files(self) -> List[Path]:
        """The files of the series present now, in step order."""
        p = Path(self.source)
        if p.is_dir() or _has_magic(self.source):
            return dump_files(self.source, name_pattern=self.name_pattern)
        return [p] if p.is_file() else []

    @property
    def pending(self) -> Optional[str]:
        """What the watcher waits for at the end of the series (an incomplete frame), or None."""
        for st in self._files.values():
            if not st.done and st.tail:
                return f"{st.name}: {st.tail}"
        return None

    # ----------------------------------------------------------------- poll
    def poll(self, *, final: bool = False) -> List[Frame]:
        """New complete frames since the last poll (possibly none).

        ``final=True`` declares that the writer has finished: the last file is
        then read strictly too (an incomplete last frame raises DumpError).
        """
        if self._error is not None:
            err, self._error = self._error, None
            raise err
        files = self.files()
        sig = tuple((str(f), _size(f)) for f in files)
        if sig != self._signature:
            self._signature = sig
            self.last_change = _time.monotonic()
        out: List[Frame] = []
        try:
            for k, f in enumerate(files):
                name = str(f)
                st = self._files.get(name)
                if st is None:
                    key = _natural_key(f)
                    if self._max_key is not None and key < self._max_key:
                        raise DumpError(
                            name, None,
                            f"file appeared after {self._max_name}, which comes later in step order; "
                            "files must appear in step order",
                        )
                    st = _DumpFile(f)
                    self._files[name] = st
                    self._max_key, self._max_name = key, name
                if st.done:
                    continue
                finished = final or k < len(files) - 1
                try:
                    for frame in st.read(self._builder, final=finished):
                        out.append(frame)
                except FileNotFoundError:
                    if final:
                        raise
                    break  # deleted meanwhile: look again at the next poll
                if not st.done:
                    break  # an incomplete file: later files wait for it
        except DumpError as err:
            if out:
                self._error = err
            else:
                raise
        self.frames_read += len(out)
        return out

    # ---------------------------------------------------------------- watch
    def watch(
        self,
        *,
        timeout: Optional[float] = None,
        idle_timeout: Optional[float] = 60.0,
        interval: float = 0.5,
        stop_file: Optional[PathLike] = None,
        stop: Optional[Callable[[], bool]] = None,
    ) -> Iterator[Frame]:
        """Yield frames as they are completed, until one of:

        - `stop_file` exists or `stop()` returns True: both mean the writer has
          finished (e.g. ``shell touch post/done`` at the end of the LIGGGHTS
          input, or ``stop=lambda: proc.poll() is not None``); the rest is
          then read strictly (``poll(final=True)``) and the generator ends;
        - nothing changed in the files (no new file, no size change) for
          `idle_timeout` seconds (None: no limit);
        - `timeout` seconds have passed since the start (None: no limit).

        An incomplete last frame is not yielded when the watch ends on a
        timeout; `pending` tells what is missing. `interval` is the poll period
        in seconds.
        """
        start = _time.monotonic()
        self.last_change = start
        while True:
            done = (stop_file is not None and os.path.exists(stop_file)) or (stop is not None and bool(stop()))
            frames = self.poll(final=done)
            yield from frames
            if done:
                if self._error is not None:
                    err, self._error = self._error, None
                    raise err
                return
            now = _time.monotonic()
            if timeout is not None and now - start >= timeout:
                return
            if idle_timeout is not None and now - self.last_change >= idle_timeout:
                return
            _time.sleep(interval)


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return -1


def watch_dumps(
    source: PathLike,
    *,
    name_pattern: str = DEFAULT_PATTERN,
    timestep: Optional[float] = None,
    dim: Optional[int] = None,
    check_order: bool = True,
    timeout: Optional[float] = None,
    idle_timeout: Optional[float] = 60.0,
    interval: float = 0.5,
    stop_file: Optional[PathLike] = None,
    stop: Optional[Callable[[], bool]] = None,
) -> Iterator[Frame]:
    """``DumpWatcher(source, ...).watch(...)`` in one call; see `DumpWatcher.watch`."""
    watcher = DumpWatcher(source, name_pattern=name_pattern, timestep=timestep, dim=dim, check_order=check_order)
    return watcher.watch(timeout=timeout, idle_timeout=idle_timeout, interval=interval, stop_file=stop_file, stop=stop)
