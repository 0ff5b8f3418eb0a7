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
        """Header: the first line if it is not a comment, else the last comment line before the first data row."""
        path = Path(path)
        lines = [ln.strip() for ln in path.read_text().splitlines() if ln.strip()]
        if not lines:
            raise ValueError(f"{path}: empty boundary table")
        start = 0
        if lines[0].startswith("#"):
            first_data = next((i for i, ln in enumerate(lines) if not ln.startswith("#")), len(lines))
            start = max(first_data - 1, 0)
        header = lines[start].lstrip("#").replace(",", " ").split()
        meta: Dict[str, float] = {}
        for ln in lines[:start]:
            words = ln.lstrip("#").split()
            if len(words) >= 2 and len(words) % 2 == 0:
                try:
                    meta.update({words[i]: float(words[i + 1]) for i in range(0, len(words), 2)})
                except ValueError:
                    pass
        rows = []
        for k, ln in enumerate(lines[start + 1:], start=start + 2):
            if ln.startswith("#"):
                continue
            parts = ln.replace(",", " ").split()
            if len(parts) != len(header):
                if k == len(lines):  # a last line being written
                    break
                raise ValueError(f"{path}, line {k}: {len(parts)} fields, header has {len(header)}")
            try:
                rows.append([float(p) for p in parts])
            except ValueError:
                raise ValueError(f"{path}, line {k}: non-numeric field in {ln!r}")
        arr = np.array(rows, dtype=float).reshape(-1, len(header))
        cols = {h: arr[:, i] for i, h in enumerate(header)}
        cols = with_common_boundary_names(cols)  # the scenes' own names -> the common ones (schema's one table)
        if "D22_bc" not in cols and "H" in cols and "v_bc" in cols:
            cols["D22_bc"] = np.array([platen_rate(v, h) for v, h in zip(cols["v_bc"], cols["H"])])  # eq. 17
        return cls(cols, str(path), meta)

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
