"""Named per-simplex quantities: what the statistics of a region summarize.

L11..L33, D11..D33, W11..W33 (components of L, D = sym L, W = skew L, method.md eqs. 2-3), ``tr_L``
(eq. 4, the rate of area or volume change) and ``gdot_max`` (eq. 8, the maximum shear flow rate).
"""
from __future__ import annotations

from typing import Callable, Dict, Optional

import numpy as np

from reftri.core.kinematics import SimplexFields

#: quantity name -> function of the fields giving one value per simplex
QUANTITIES: Dict[str, Callable[[SimplexFields], np.ndarray]] = {
    "tr_L": lambda f: f.tr_L,
    "gdot_max": lambda f: f.gdot_max,
}
for _i in range(3):
    for _j in range(3):
        QUANTITIES[f"L{_i + 1}{_j + 1}"] = (lambda i, j: lambda f: f.L[:, i, j])(_i, _j)
        QUANTITIES[f"D{_i + 1}{_j + 1}"] = (lambda i, j: lambda f: f.D[:, i, j])(_i, _j)
        QUANTITIES[f"W{_i + 1}{_j + 1}"] = (lambda i, j: lambda f: f.W[:, i, j])(_i, _j)
QUANTITY_NAMES = frozenset(QUANTITIES)


def quantity(fields: SimplexFields, name: str, invalid: Optional[np.ndarray] = None) -> np.ndarray:
    """Per-simplex values of a named quantity (L11.., D11.., W12.., tr_L, gdot_max), NaN where invalid.
    `invalid`: ~fields.valid, when the caller asks for several quantities of the same fields."""
    if name not in QUANTITIES:
        raise KeyError(f"unknown quantity {name!r}; known: {sorted(QUANTITIES)}")
    vals = np.array(QUANTITIES[name](fields), dtype=float)
    vals[~fields.valid if invalid is None else invalid] = np.nan
    return vals
