"""Boundary quantities beside the statistics: the one place for their rules.

- `platen_rate` is method.md eq. 17, the boundary estimate of the mean axial rate of deformation of a
  specimen between two platens: D22_bc = -2 v_bc / H (v_bc the speed of each platen towards the other,
  H their separation).
- `BoundaryAligner` refers the scalars an adapter samples at each frame's own time to the time of the
  statistics row: the frame's time for rate='velocity', the midpoint of the increment for rate='increment'
  (the mean of the two frames' values, method.md sec. 2). Adapters pass raw values; only the Tracker aligns.
"""
from __future__ import annotations

import math
from typing import Any, Dict, Mapping, Optional


def platen_rate(v_bc: float, H: float) -> float:
    """Eq. 17: D22_bc = -2 v_bc / H (NaN when H is not positive)."""
    H = float(H)
    return -2.0 * float(v_bc) / H if H > 0 else math.nan


def with_derived(scalars: Mapping[str, Any]) -> Dict[str, Any]:
    """The scalars with D22_bc (eq. 17) added when H and v_bc are given and D22_bc is not."""
    out = dict(scalars)
    if "D22_bc" not in out and "H" in out and "v_bc" in out:
        out["D22_bc"] = platen_rate(out["v_bc"], out["H"])
    return out


def _mean(a: Any, b: Any) -> Any:
    try:
        return 0.5 * (float(a) + float(b))
    except (TypeError, ValueError):
        return b


class BoundaryAligner:
    """Scalars of the frames -> scalars of the rows (see the module docstring)."""

    def __init__(self, increment: bool):
        self.increment = bool(increment)
        self._previous: Optional[Dict[str, Any]] = None

    def row_scalars(self, scalars: Optional[Mapping[str, Any]]) -> Optional[Dict[str, Any]]:
        """Call once per frame, in order; returns what the row of this frame gets (None: no scalars).

        In increment mode the first frame only primes (its row does not exist); a quantity the previous
        frame lacked keeps this frame's value.
        """
        now = dict(scalars) if scalars else None
        prev, self._previous = self._previous, now
        if now is None:
            return None
        if self.increment and prev is not None:
            now = {k: (_mean(prev[k], v) if k in prev else v) for k, v in now.items()}
        return with_derived(now)
