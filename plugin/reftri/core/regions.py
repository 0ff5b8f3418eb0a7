"""Regions for sampling and statistics (method.md sec. 5): fixed windows and particle-attached masks.

A region answers `contains(points) -> bool mask`. `ParticlePolygon` is given by
particle ids and must first be resolved against a frame (its vertices move with
the specimen, paper fig. 11); `resolve_region` does that for any region.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional, Sequence, Union

import numpy as np

from reftri.core.frame import Frame


@dataclass(frozen=True)
class Box:
    """Axis-aligned box lo <= x <= hi (any dimension; in 3D a 2D box ignores z)."""

    lo: Sequence[float]
    hi: Sequence[float]

    def __post_init__(self) -> None:
        lo = np.asarray(self.lo, dtype=float)
        hi = np.asarray(self.hi, dtype=float)
        if lo.shape != hi.shape or lo.ndim != 1 or lo.size not in (2, 3):
            raise ValueError(f"Box needs lo and hi of equal length 2 or 3, got {self.lo} and {self.hi}")
        if np.any(hi <= lo) or not np.all(np.isfinite(np.r_[lo, hi])):
            raise ValueError(f"Box needs finite lo < hi in every axis, got lo={self.lo}, hi={self.hi}")
        object.__setattr__(self, "lo", tuple(float(v) for v in lo))  # tuples: equal boxes compare equal
        object.__setattr__(self, "hi", tuple(float(v) for v in hi))

    def contains(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=float)
        k = len(self.lo)
        if p.ndim == 2 and p.shape[1] >= k:  # axis by axis: (N, d) broadcasts cost several times more
            inside = (p[:, 0] >= self.lo[0]) & (p[:, 0] <= self.hi[0])
            for a in range(1, k):
                inside &= (p[:, a] >= self.lo[a]) & (p[:, a] <= self.hi[a])
            return inside
        lo = np.asarray(self.lo, dtype=float)
        hi = np.asarray(self.hi, dtype=float)
        return np.all((p[..., :k] >= lo) & (p[..., :k] <= hi), axis=-1)

    @property
    def bounds(self) -> tuple:
        return np.asarray(self.lo, dtype=float), np.asarray(self.hi, dtype=float)


@dataclass(frozen=True)
class Polygon:
    """A simple polygon in the x-y plane given by its vertices (K, 2), in order."""

    vertices: np.ndarray

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, dtype=float)
        if v.ndim != 2 or v.shape[1] != 2 or v.shape[0] < 3:
            raise ValueError(f"Polygon needs at least 3 vertices of shape (K, 2), got {v.shape}")
        if not np.all(np.isfinite(v)):
            raise ValueError("Polygon vertices must be finite")
        object.__setattr__(self, "vertices", v)

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Even-odd ray casting, vectorized over points and edges."""
        p = np.asarray(points, dtype=float)[..., :2]
        flat = p.reshape(-1, 2)
        a = self.vertices
        b = np.roll(a, -1, axis=0)
        px = flat[:, 0:1]
        py = flat[:, 1:2]
        straddle = (a[None, :, 1] > py) != (b[None, :, 1] > py)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_cross = a[None, :, 0] + (py - a[None, :, 1]) * (b[None, :, 0] - a[None, :, 0]) / (
                b[None, :, 1] - a[None, :, 1]
            )
        inside = np.count_nonzero(straddle & (px < x_cross), axis=1) % 2 == 1
        return inside.reshape(p.shape[:-1])

    @property
    def bounds(self) -> tuple:
        return self.vertices.min(axis=0), self.vertices.max(axis=0)

    @property
    def area(self) -> float:
        x, y = self.vertices[:, 0], self.vertices[:, 1]
        return float(0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


@dataclass(frozen=True)
class ParticlePolygon:
    """A mask polygon whose vertices are particle ids: it deforms with the specimen (paper fig. 11)."""

    ids: Sequence[int]

    def resolve(self, frame: Frame) -> Polygon:
        idx = frame.index_of(np.asarray(self.ids, dtype=np.int64))
        missing = np.asarray(self.ids)[idx < 0]
        if missing.size:
            raise ValueError(f"mask polygon vertex particle ids not in frame{' ' + frame.source if frame.source else ''}: "
                             f"{missing[:10].tolist()}")
        return Polygon(frame.x[idx, :2])


RegionLike = Union[Box, Polygon, ParticlePolygon, Callable[[Frame], object], None]


def resolve_region(region: RegionLike, frame: Optional[Frame]):
    """A region with `contains`, given the current frame: callables are called, particle masks placed."""
    if region is None:
        return None
    if isinstance(region, ParticlePolygon):
        if frame is None:
            raise ValueError("a ParticlePolygon region needs a frame to be placed")
        return region.resolve(frame)
    if isinstance(region, (Box, Polygon)):
        return region
    if callable(region):
        if frame is None:
            raise ValueError("a callable region needs a frame")
        return resolve_region(region(frame), frame)
    if hasattr(region, "contains"):
        return region
    raise TypeError(f"not a region: {region!r} (use Box, Polygon, ParticlePolygon or a callable of the frame)")
