"""Boundary records (platen positions, stresses, strains) written by the scenes, matched to output steps.

A scene writes one row per output step (YADE `boundary.csv`, LIGGGHTS `boundary.txt`); adapters that only see
particles (dump post-hook, in-process hook) look the row up by step, or interpolate linearly in time for the
midpoint of an increment, and pass it to `Tracker.step(frame, scalars=...)`.
"""
from __future__ import annotations

from pathlib import Path
from typing import Dict, Optional

import numpy as np

from reftri.core.boundary import platen_rate
from reftri.io.schema import with_common_boundary_names


class BoundaryError(ValueError):
    """A boundary table that cannot be read; the message names the file (and the line)."""


class BoundaryTable:
    """Columns of a whitespace- or comma-separated table with a header line (a leading '#' is allowed)."""

    def __init__(self, columns: Dict[str, np.ndarray], source: str = "", meta: Optional[Dict[str, float]] = None):
        self.columns = columns
        self.source = source
        self.meta = meta or {}  #: "# name value name value ..." comment lines (e.g. H0, dt)
        if "step" not in columns and "time" not in columns:
            raise ValueError(f"boundary table {source}: needs a 'step' or 'time' column, has {sorted(columns)}")

    @classmethod
    def read(cls, path: Path) -> "BoundaryTable":
        """Header: the first line if it is not a comment, else the last comment line before the first data row.

        Raises `BoundaryError` (a ValueError) naming the file, and the line for a bad row: a missing file, an
        empty table, a row with the wrong number of fields or a field that is not a number. A last row cut
        short (a table still being written) is dropped.
        """
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8", errors="replace")
        except FileNotFoundError:
            raise BoundaryError(f"{path}: no such file") from None
        except IsADirectoryError:
            raise BoundaryError(f"{path}: is a folder, not a boundary table") from None
        except OSError as exc:
            raise BoundaryError(f"{path}: cannot read it ({exc.strerror or exc})") from None
        numbered = [(k, ln.strip()) for k, ln in enumerate(text.splitlines(), start=1) if ln.strip()]
        ends_cleanly = text.endswith("\n")
        if not numbered:
            raise BoundaryError(f"{path}: empty boundary table")
        start = 0
        if numbered[0][1].startswith("#"):
            first_data = next((i for i, (_, ln) in enumerate(numbered) if not ln.startswith("#")), len(numbered))
            start = max(first_data - 1, 0)
        header = numbered[start][1].lstrip("#").replace(",", " ").split()
        if not header:
            raise BoundaryError(f"{path}, line {numbered[start][0]}: empty header line")
        meta: Dict[str, float] = {}
        for _, ln in numbered[:start]:
            words = ln.lstrip("#").split()
            if len(words) >= 2 and len(words) % 2 == 0:
                try:
                    meta.update({words[i]: float(words[i + 1]) for i in range(0, len(words), 2)})
                except ValueError:
                    pass
        rows = []
        data = numbered[start + 1:]
        for idx, (k, ln) in enumerate(data):
            if ln.startswith("#"):
                continue
            last = idx == len(data) - 1
            parts = ln.replace(",", " ").split()
            if len(parts) != len(header):
                if last and (not ends_cleanly or len(parts) < len(header)):  # a last line being written
                    break
                raise BoundaryError(f"{path}, line {k}: {len(parts)} fields, the header (line {numbered[start][0]}) "
                                    f"has {len(header)}: {' '.join(header)}")
            values = []
            for name, field in zip(header, parts):
                try:
                    values.append(float(field))
                except ValueError:
                    if last and not ends_cleanly:
                        break
                    raise BoundaryError(f"{path}, line {k}: {field!r} in column {name!r} is not a number") from None
            else:
                rows.append(values)
        arr = np.array(rows, dtype=float).reshape(-1, len(header))
        cols = {h: arr[:, i] for i, h in enumerate(header)}
        cols = with_common_boundary_names(cols)  # the scenes' own names -> the common ones (schema's one table)
        if "D22_bc" not in cols and "H" in cols and "v_bc" in cols:
            cols["D22_bc"] = np.array([platen_rate(v, h) for v, h in zip(cols["v_bc"], cols["H"])])  # eq. 17
        try:
            return cls(cols, str(path), meta)
        except ValueError as exc:
            raise BoundaryError(str(exc)) from None

    def __len__(self) -> int:
        return len(next(iter(self.columns.values())))

    def at(self, *, step: Optional[int] = None, time: Optional[float] = None) -> Dict[str, float]:
        """The row of `step` exactly, else linear interpolation in `time` (empty dict outside the table)."""
        c = self.columns
        if step is not None and "step" in c:
            hit = np.flatnonzero(c["step"] == step)
            if hit.size:
                return {k: float(v[hit[-1]]) for k, v in c.items()}
        key = "time" if "time" in c else None
        if time is None or key is None or len(self) == 0:
            return {}
        t = c[key]
        if time < t.min() or time > t.max():
            return {}
        return {k: float(np.interp(time, t, v)) for k, v in c.items() if k != key} | {key: float(time)}
