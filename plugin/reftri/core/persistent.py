"""Simplices attached to the same particles through a run, with their time integrals (method.md secs. 4-5).

`PersistentSimplices` owns everything indexed like the simplices: the vertex particle ids, a serial number
per simplex (a replaced simplex gets a new one), the integrals int tr(L) dt (eq. 14), int D dt and
gamma_max = int gdot_max dt (eqs. 15-16), the time each simplex was born, and the rates of the previous
step (for the trapezoid rule of rate='velocity').
"""
from __future__ import annotations

from typing import Dict, Optional

import numpy as np

from reftri.core.kinematics import SimplexFields

INTEGRALS = ("int_tr_L", "int_D", "gamma_max")


class PersistentSimplices:
    """The simplices a Tracker follows (all of its state that is indexed like the simplices)."""

    def __init__(self) -> None:
        self.ids: Optional[np.ndarray] = None  #: (M, d+1) vertex particle ids
        #: (M, d+1, d) periodic image shift of each vertex (relative to the frames' positions), or None
        self.shifts: Optional[np.ndarray] = None
        self.serial: Optional[np.ndarray] = None  #: (M,) serial numbers
        self.integrals: Dict[str, np.ndarray] = {}  #: int_tr_L, int_D, gamma_max, born
        self.previous_rates: Optional[Dict[str, np.ndarray]] = None
        self.previous_rate_time = 0.0
        self.next_serial = 0
        self.n_replaced_total = 0

    @property
    def empty(self) -> bool:
        return self.ids is None

    def _new_serials(self, k: int) -> np.ndarray:
        s = np.arange(self.next_serial, self.next_serial + k)
        self.next_serial += k
        return s

    @staticmethod
    def _zero_integrals(k: int, d: int, born: float) -> Dict[str, np.ndarray]:
        return {"int_tr_L": np.zeros(k), "int_D": np.zeros((k, d, d)), "gamma_max": np.zeros(k),
                "born": np.full(k, float(born))}

    def reset(self, vertex_ids: np.ndarray, d: int, born: float, shifts: Optional[np.ndarray] = None) -> None:
        """A fresh set (resample mode every step, persistent mode at the start)."""
        k = vertex_ids.shape[0]
        self.ids = vertex_ids
        self.shifts = shifts
        self.serial = self._new_serials(k)
        self.integrals = self._zero_integrals(k, d, born)
        self.previous_rates = None

    def replace(self, keep: np.ndarray, new_vertex_ids: np.ndarray, d: int, born: float,
                new_shifts: Optional[np.ndarray] = None) -> None:
        """Keep the simplices where `keep`, append new ones (whose integrals start at zero).

        The order becomes kept-then-new, as the row indices the caller uses.
        """
        k_new = new_vertex_ids.shape[0]
        self.ids = np.concatenate([self.ids[keep], new_vertex_ids])
        if self.shifts is not None:
            self.shifts = np.concatenate([self.shifts[keep], new_shifts])
        self.serial = np.concatenate([self.serial[keep], self._new_serials(k_new)])
        fresh = self._zero_integrals(k_new, d, born)
        self.integrals = {k: np.concatenate([v[keep], fresh[k]]) for k, v in self.integrals.items()}
        if self.previous_rates is not None:
            self.previous_rates = {
                k: np.concatenate([v[keep], np.full((k_new,) + v.shape[1:], np.nan)])
                for k, v in self.previous_rates.items()
            }
        self.n_replaced_total += int((~keep).sum())

    def integrate(self, fields: SimplexFields, rate: str, dt: Optional[float], t: float) -> None:
        """Accumulate eqs. 14-16 per simplex.

        rate='increment': L dt over the step is the exact increment dU X_mid^-1 (eq. 16);
        rate='velocity': trapezoid between the previous and this output step, from the rates kept per
        simplex (a newly sampled simplex starts integrating at its first step).
        """
        I = self.integrals
        cur = {"int_tr_L": fields.tr_L, "int_D": fields.D, "gamma_max": fields.gdot_max}
        if rate == "increment":
            ok = fields.valid
            for k, v in cur.items():
                I[k][ok] += v[ok] * dt
            return
        prev = self.previous_rates
        if prev is not None:
            h = t - self.previous_rate_time
            for k, v in cur.items():
                both = np.isfinite(prev[k]) & np.isfinite(v)
                if both.ndim > 1:
                    both = both.reshape(both.shape[0], -1).all(axis=1)
                I[k][both] += 0.5 * (prev[k][both] + v[both]) * h
        self.previous_rates = {k: np.array(v, copy=True) for k, v in cur.items()}
        self.previous_rate_time = t
