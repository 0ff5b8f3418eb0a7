"""The periodic cell of a frame: cell matrix, origin, periodic axes, rate (see `reftri.core.periodic`).

Kept apart from the sampling of `reftri.core.periodic` so that `reftri.core.frame` can hold a cell without
importing the kernels.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Optional, Sequence, Tuple

import numpy as np


@dataclass
class PeriodicCell:
    """A periodic (possibly tilted) cell.

    matrix : (d, d) cell vectors as columns (H). origin : (d,) the cell's corner.
    periodic : (d,) bool, which fractional axes are periodic (the others are open: no images along them).
    rate : (d, d) dH/dt (L_cell H) when the simulator knows it, else None (rate='increment' takes it from
        the two frames' cells).
    """

    matrix: np.ndarray
    origin: np.ndarray
    periodic: np.ndarray
    rate: Optional[np.ndarray] = None

    def __post_init__(self) -> None:
        self.matrix = np.asarray(self.matrix, dtype=float)
        d = self.matrix.shape[0]
        if self.matrix.shape != (d, d) or d not in (2, 3):
            raise ValueError(f"cell matrix must be (2, 2) or (3, 3), got {self.matrix.shape}")
        self.origin = np.zeros(d) if self.origin is None else np.asarray(self.origin, dtype=float).reshape(d)
        self.periodic = np.broadcast_to(np.asarray(self.periodic, dtype=bool), (d,)).copy()
        if self.rate is not None:
            self.rate = np.asarray(self.rate, dtype=float).reshape(d, d)
        if not np.all(np.isfinite(self.matrix)) or not abs(np.linalg.det(self.matrix)) > 0:
            raise ValueError(f"cell matrix must be finite and invertible, got {self.matrix.tolist()}")
        self._inverse = np.linalg.inv(self.matrix)

    @property
    def dim(self) -> int:
        return int(self.matrix.shape[0])

    @property
    def any_periodic(self) -> bool:
        return bool(self.periodic.any())

    @property
    def volume(self) -> float:
        """Area (2D) or volume (3D) of the cell, |det H|."""
        return float(abs(np.linalg.det(self.matrix)))

    @property
    def inverse(self) -> np.ndarray:
        """H^-1 (computed once: the cell is not changed after it is made)."""
        return self._inverse

    @property
    def heights(self) -> np.ndarray:
        """Distance between the opposite faces of each fractional axis (1 / |row i of H^-1|)."""
        return 1.0 / np.linalg.norm(self.inverse, axis=1)

    def fractional(self, x: np.ndarray) -> np.ndarray:
        """Fractional coordinates f with x = origin + H f."""
        return (np.asarray(x, dtype=float) - self.origin) @ self.inverse.T

    def wrap(self, x: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """(x_w, n): positions moved into the primary cell along the periodic axes, x = x_w + H n (n integer)."""
        f = self.fractional(x)
        n = np.where(self.periodic, np.floor(f), 0.0).astype(np.int64)
        return np.asarray(x, dtype=float) - n @ self.matrix.T, n

    def images(self, x_wrapped: np.ndarray, margin: float) -> Tuple[np.ndarray, np.ndarray]:
        """The particles and their images within `margin` of the primary cell (fractional -m .. 1 + m).

        Returns (rows, shifts): row of each copy and its integer shift (the primary copies, shift 0, first,
        in order). Images along the periodic axes only.
        """
        x_wrapped = np.asarray(x_wrapped, dtype=float)
        n, d = x_wrapped.shape
        f = self.fractional(x_wrapped)
        m = np.where(self.periodic, margin / self.heights, 0.0)
        k = np.where(self.periodic, np.ceil(m).astype(np.int64), 0)
        rows = [np.arange(n)]
        shifts = [np.zeros((n, d), dtype=np.int64)]
        for s in itertools.product(*[range(-int(ki), int(ki) + 1) for ki in k]):
            s = np.asarray(s, dtype=np.int64)
            if not s.any():
                continue
            g = f + s
            keep = np.all(~self.periodic | ((g >= -m) & (g < 1.0 + m)), axis=1)
            idx = np.flatnonzero(keep)
            rows.append(idx)
            shifts.append(np.broadcast_to(s, (idx.size, d)).copy())
        return np.concatenate(rows), np.concatenate(shifts)

    def shift_vectors(self, shifts: np.ndarray) -> np.ndarray:
        """H n for integer shifts n (any leading shape)."""
        return np.asarray(shifts, dtype=float) @ self.matrix.T

    def reduced(self) -> Tuple["PeriodicCell", np.ndarray]:
        """The same lattice with short, nearly orthogonal periodic vectors: (cell H' = H U, U).

        A cell sheared far (YADE's velGrad keeps tilting hSize; LAMMPS flips its box only past half a side)
        has long, slanted vectors whose faces are close together; the minimum image is the same through the
        reduced matrix (pairwise Gauss reduction of the periodic vectors; U unimodular, integer). Shifts n'
        in the reduced basis are U n' in this one.
        """
        d = self.dim
        H = self.matrix.copy()
        U = np.eye(d, dtype=np.int64)
        per = np.flatnonzero(self.periodic)
        for _ in range(64):
            changed = False
            for i in per:
                for j in per:
                    if i == j:
                        continue
                    bi = H[:, i]
                    ratio = float(H[:, j] @ bi) / float(bi @ bi)
                    if abs(ratio) > 0.5 + 1e-9:
                        mu = int(np.round(ratio))
                        H[:, j] -= mu * bi
                        U[:, j] -= mu * U[:, i]
                        changed = True
            if not changed:
                break
        if np.array_equal(U, np.eye(d, dtype=np.int64)):
            return self, U
        return PeriodicCell(H, self.origin, self.periodic, None if self.rate is None else self.rate @ U), U

    def as_2d(self) -> "PeriodicCell":
        """The x-y block (for quasi-2D runs in a 3D cell; the z cell vector must be along z)."""
        if self.dim == 2:
            return self
        return PeriodicCell(self.matrix[:2, :2], self.origin[:2], self.periodic[:2],
                            None if self.rate is None else self.rate[:2, :2])

    def with_rate(self, rate: Optional[np.ndarray]) -> "PeriodicCell":
        return PeriodicCell(self.matrix, self.origin, self.periodic, rate)


def cell_from_lammps(box: dict, periodic: Sequence[Optional[bool]], d: int = 3) -> PeriodicCell:
    """A PeriodicCell from LAMMPS box data (``xlo xhi ylo yhi zlo zhi`` and tilts ``xy xz yz``)."""
    lx, ly, lz = (box["xhi"] - box["xlo"], box["yhi"] - box["ylo"], box["zhi"] - box["zlo"])
    H = np.array([[lx, box.get("xy", 0.0) or 0.0, box.get("xz", 0.0) or 0.0],
                  [0.0, ly, box.get("yz", 0.0) or 0.0],
                  [0.0, 0.0, lz]])
    return PeriodicCell(H, np.array([box["xlo"], box["ylo"], box["zlo"]]), [bool(p) for p in periodic])


def minimum_image_increment(x0: np.ndarray, x1: np.ndarray, cell0: PeriodicCell, cell1: PeriodicCell) -> np.ndarray:
    """x0 moved by whole cell vectors (of the earlier cell) so that x1 - x0 is the short way round.

    Frames whose positions are unwrapped (YADE's ``b.state.pos``, LIGGGHTS with image flags) are unchanged;
    wrapped positions that jumped across a periodic face come back next to their partner. The later cell is
    taken in the basis that continues the earlier one (`continuous_matrix`: across a box flip).
    """
    H1 = continuous_matrix(cell0.matrix, cell1.matrix)
    f = (x1 - x0) @ np.linalg.inv(H1).T
    n = np.where(cell1.periodic, np.round(f), 0.0)
    if not n.any():
        return x0
    return x0 + n @ cell0.matrix.T


def continuous_matrix(H0: np.ndarray, H1: np.ndarray) -> np.ndarray:
    """H1 in the basis of the same lattice that continues H0: H1 U^-1 with U = round(H0^-1 H1) unimodular.

    A simulator may change the cell vectors between frames without changing the lattice (LAMMPS / LIGGGHTS
    flip a tilted box past half a side; YADE's ``flipCell``); the rate of the cell and the cell at an
    increment's midpoint must be taken between matrices of one basis. Where U is not unimodular (not a flip:
    a jump of the cell itself) H1 is returned unchanged.
    """
    H0 = np.asarray(H0, dtype=float)
    H1 = np.asarray(H1, dtype=float)
    U = np.round(np.linalg.solve(H0, H1))
    if np.array_equal(U, np.eye(H0.shape[0])) or abs(abs(np.linalg.det(U)) - 1.0) > 1e-9:
        return H1
    return H1 @ np.round(np.linalg.inv(U))

