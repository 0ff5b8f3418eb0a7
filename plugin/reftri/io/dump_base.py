"""What every dump reader shares: the error and warning types, the simulation box, a raw frame.

A raw frame is one frame's particle table before interpretation: column names and one 1-D array per
column, the step, the box and where it came from. The text reader (`reftri.io.dump_text`) and the VTK
reader (`reftri.io.dump_vtk`) both produce raw frames; `reftri.io.dump_frames` turns them into `Frame`s
with one set of rules (column discovery, unwrapping, checks), whatever the format.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple, Union

import numpy as np

PathLike = Union[str, "os.PathLike[str]"]

#: a number as a dump prints it (used to tell a data row from a header line and in messages)
NUMBER = re.compile(r"[+-]?(?:(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|nan|inf|infinity)", re.IGNORECASE)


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


class Incomplete(Exception):
    """The frame being read runs past the end of the data written so far.

    ``description``: what is missing (for a watcher waiting on it); ``line`` and ``reason``: the error to
    raise if the file is finished; ``need``: an estimate of the bytes the frame needs from where it starts.
    """

    def __init__(self, description: str, *, line: Optional[int] = None, reason: str = "", need: int = 0):
        super().__init__(description)
        self.description = description
        self.line = line
        self.reason = reason or description
        self.need = need


# ---------------------------------------------------------------------- box
@dataclass(frozen=True)
class Box:
    """The simulation box of one frame, from ``ITEM: BOX BOUNDS`` (or LIGGGHTS's VTK bounding-box file).

    ``lo``/``hi`` are the box edges (for a triclinic box: of the parallelepiped
    before tilting, i.e. LAMMPS's xlo..zhi, not the bounding box that the dump
    lists); ``tilt`` is (xy, xz, yz) or None; ``boundary`` the three LAMMPS
    boundary flags (e.g. ("pp", "ff", "ff")), or None if the dump does not give
    them (old format, VTK).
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


def parse_box(header: str, lines: List[str], path: str, line: int) -> Box:
    """The Box of an ``ITEM: BOX BOUNDS ...`` header and its three lines (line: the header's line number)."""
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


# ---------------------------------------------------------------- raw frame
@dataclass
class RawFrame:
    """One complete frame's particle table, before interpretation.

    ``arrays[j]`` is the (N,) float64 column named ``columns[j]``. Text dumps: ``row_line`` is the file line of
    the first particle row (row r is at line row_line + r), ``frame_line``/``step_line``/``atoms_line`` are
    header lines. VTK files have no lines: those are None and particles are named by their point index.
    ``time`` is a time written in the file (LAMMPS ``ITEM: TIME``), if any. ``notes`` are format-specific
    facts for the builder (e.g. ``{"positions": "wrapped-unknown"}`` for VTK, whose POINTS are LIGGGHTS's
    wrapped x y z and which does not say whether the box is periodic).
    """

    step: int
    time: Optional[float]
    box: Optional[Box]
    columns: List[str]
    arrays: List[np.ndarray]
    frame_line: Optional[int] = 1
    step_line: Optional[int] = 1
    atoms_line: Optional[int] = None
    row_line: Optional[int] = None
    notes: Dict[str, object] = field(default_factory=dict)
    #: the (N, K) row-major table the arrays are columns of (text dumps), for a fast reordering of the rows
    matrix: Optional[np.ndarray] = None

    @property
    def n(self) -> int:
        return int(self.arrays[0].shape[0]) if self.arrays else 0

    def row_text(self, r: int) -> str:
        """Where particle row r is, for a message: 'at line L' or '(point r)'."""
        if self.row_line is not None:
            return f"at line {self.row_line + int(r)}"
        return f"(point {int(r)})"

    def row_lineno(self, r: int) -> Optional[int]:
        return None if self.row_line is None else self.row_line + int(r)

    def permuted(self, order: np.ndarray) -> "RawFrame":
        """The same frame with its rows taken in `order` (row numbers in messages are then meaningless)."""
        if self.matrix is not None:
            m = np.take(self.matrix, order, axis=0)  # one pass over whole rows: far fewer cache misses
            arrays = [m[:, j] for j in range(m.shape[1])]
        else:
            m = None
            arrays = [a[order] for a in self.arrays]
        out = RawFrame(step=self.step, time=self.time, box=self.box, columns=self.columns, arrays=arrays,
                       frame_line=self.frame_line, step_line=self.step_line, atoms_line=self.atoms_line,
                       row_line=None, notes=self.notes, matrix=m)
        return out


def merge_raw(parts: List[RawFrame], path: str) -> RawFrame:
    """One raw frame from the per-processor pieces of one step (files of a ``dump ... %`` series)."""
    first = parts[0]
    for p in parts[1:]:
        if p.columns != first.columns:
            raise DumpError(path, p.atoms_line, f"per-processor files of step {first.step} have different columns: "
                            f"{' '.join(first.columns)} / {' '.join(p.columns)}")
    matrix = None
    if all(p.matrix is not None for p in parts):
        matrix = np.concatenate([p.matrix for p in parts])
        arrays = [matrix[:, j] for j in range(matrix.shape[1])]
    else:
        arrays = [np.concatenate([p.arrays[j] for p in parts]) for j in range(len(first.columns))]
    notes = dict(first.notes, pieces=len(parts))
    flags = [p.notes.get("nonfinite") for p in parts]
    notes.pop("nonfinite", None)
    if all(f is not None for f in flags):
        notes["nonfinite"] = np.logical_or.reduce(flags)
    return RawFrame(step=first.step, time=first.time, box=first.box, columns=list(first.columns), arrays=arrays,
                    frame_line=first.frame_line, step_line=first.step_line, atoms_line=first.atoms_line,
                    row_line=None, notes=notes, matrix=matrix)


# ----------------------------------------------------------------- file names
def natural_key(path: PathLike) -> tuple:
    """Sort key ordering numbers numerically: dump.200 before dump.1000."""
    return tuple(int(t) if t.isdigit() else t for t in re.split(r"(\d+)", str(path)))


def series_key(name: str) -> str:
    """The name with every number replaced by '#': the files of one dump series share it."""
    return re.sub(r"\d+", "#", name)


def step_from_name(name: str) -> Optional[int]:
    """The step number in a per-step file name: the last number in it (chute_1000.vtk, a-spheres.1000.vtu)."""
    nums = re.findall(r"\d+", name)
    return int(nums[-1]) if nums else None
