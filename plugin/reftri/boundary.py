"""Boundary records (platen positions, stresses, strains) written by the scenes, matched to output steps.

A scene writes one row per output step (YADE `boundary.csv`, LIGGGHTS `boundary.txt`); adapters that only see
particles (dump post-hook, in-process hook) look the row up by step, or interpolate linearly in time for the
midpoint of an increment, and pass it to `Tracker.step(frame, scalars=...)`.
"""
from __future__ import annotations

from pathlib import Path
from typing import Dict, Optional

import numpy as np


class BoundaryTable:
    """Columns of a whitespace- or comma-separated table with a header line (a leading '#' is allowed)."""

    def __init__(self, columns: Dict[str, np.ndarray], source: str = ""):
        self.columns = columns
        self.source = source
        if "step" not in columns and "time" not in columns:
            raise ValueError(f"boundary table {source}: needs a 'step' or 'time' column, has {sorted(columns)}")

    @classmethod
    def read(cls, path: Path) -> "BoundaryTable":
        path = Path(path)
        lines = [ln.strip() for ln in path.read_text().splitlines() if ln.strip()]
        if not lines:
            raise ValueError(f"{path}: empty boundary table")
        header = lines[0].lstrip("#").replace(",", " ").split()
        rows = []
        for k, ln in enumerate(lines[1:], start=2):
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
        return cls({h: arr[:, i] for i, h in enumerate(header)}, str(path))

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
