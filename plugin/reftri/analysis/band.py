"""Finding the dominant shear band in the gdot_max field, with uncertainties (beyond the paper).

The paper shows bands by eye (fig. 9) and by the gdot_max-weighted direction
histograms (fig. 10). This module measures them. `locate_band` runs a
Radon/Hough-like scan: for each candidate band normal n it projects the simplex
centroids onto n (s = c . n) and asks how much of the variance of gdot_max the
profile along s explains (the correlation ratio eta^2 of gdot_max binned by s,
adjusted for the number of bins, averaged over two bin phases). Across a band the
profile is sharp only when n is the band normal, so the best n is the one that
explains most. Then, on the smoothed profile of mean gdot_max along that normal:

- position: the band's centre line (plane in 3D) {x : x . n = offset}, the centre of
  the half-maximum interval around the peak;
- thickness: the full width of that interval (FWHM above the background, taken
  as the 25th percentile of the profile), in length units and in mean diameters.
  For a band of uniform shear thickness T measured with simplices smaller than T
  the FWHM is T (a box convolved with a narrower box keeps its half-width);
  larger simplices smear it (method.md sec. 5);
- n_bands: separate peaks in the same profile that reach half maximum and stand out
  from their surroundings by a fifth of peak - background (scipy's peak prominence):
  parallel bands (paper fig. 9 states 3-5). The main peak's half-maximum interval
  stops at the valleys towards its neighbours. conjugate: the best local maximum
  of the orientation scan at least 20 deg away (the other band family);
- uncertainties: standard deviations over bootstrap resamples of the simplices
  (each resample repeats the whole scan, a little coarser), and 95 % intervals from
  their spread (`*_ci_lo`, `*_ci_hi`). Overlapping simplices are correlated, so these
  are lower bounds, like every standard error of overlapping queries;
- 3D: the band is a plane, its normal `normal`; `dip_deg` and `azimuth_deg` give its
  attitude about a vertical axis (`plane_attitude`), with bootstrap intervals;
- detected / dominant: `detected` when the strength is well above that of shuffled
  gdot_max values and the peak well above the background; `dominant` when, in
  addition, >= 80 % of the resamples find the same orientation (within 10 deg) and
  the conjugate direction is clearly weaker. Crossed bands of similar activity (the
  X of a constrained specimen) are detected, not dominant;
- margin: simplices near the convex hull of the particles can be left out; a
  flexible (membrane) boundary shears its outermost particles, and that strip is
  not a band (`reftri inspect` leaves out half a simplex edge).

Angles follow the `theta` convention of the kinematics (method.md sec. 3): the
angle of the band normal in [0, 180) deg, so for an ideal band it equals th_max
and is comparable with the weighted direction means of fig. 10. The band's trace
(the line along which it runs, the flow direction) is at `trace_deg` = angle - 90.
In 3D the normal is a unit vector (`normal`); `angle_deg` is the angle of its
projection onto the plane of `plane_axes` (by default the two largest extents).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from reftri.core.kinematics import shear_direction_2d

__all__ = ["Band", "locate_band", "band_profile", "band_polygon", "scan_strength", "candidate_normals",
           "plane_attitude", "horizontal_axes"]


@dataclass
class Band:
    """The dominant band of one step (see the module docstring for definitions)."""

    dim: int
    detected: bool  #: strength clearly above what shuffled gdot_max values give
    normal: np.ndarray  #: (d,) unit normal of the band
    angle_deg: float  #: normal angle in [0, 180) (theta convention); 3D: of the projection on plane_axes
    angle_std: float  #: bootstrap standard deviation of angle_deg (deg)
    trace_deg: float  #: angle of the band's trace (angle_deg - 90, in [0, 180))
    offset: float  #: the centre line is {x : x . normal = offset}
    offset_std: float
    point: np.ndarray  #: (d,) the point of the centre line nearest the centroid of the simplices
    thickness: float  #: FWHM of the gdot_max profile across the band (length units)
    thickness_std: float
    thickness_d: float  #: thickness in mean diameters (NaN without mean_diameter)
    thickness_d_std: float
    peak: float  #: peak of the smoothed mean gdot_max profile (1/s)
    background: float  #: 25th percentile of the profile (1/s)
    strength: float  #: adjusted correlation ratio eta^2 at the best normal (0: no structure, 1: all explained)
    null_strength: float  #: the same, maximized over normals, for shuffled gdot_max values
    n_bands: int  #: separate peaks above half maximum along the best normal (parallel bands)
    dominant: bool = False  #: detected, stable under the bootstrap, and clearly stronger than the conjugate
    boot_agreement: float = float("nan")  #: fraction of bootstrap resamples finding this normal (within 10 deg)
    band_offsets: List[float] = field(default_factory=list)  #: their centres (along the normal)
    truncated: bool = False  #: the half-maximum interval reaches the end of the profile
    conjugate_angle_deg: float = float("nan")  #: best normal at least 20 deg from the best one
    conjugate_strength: float = float("nan")
    mean_diameter: float = float("nan")
    n_simplices: int = 0
    n_boot: int = 0
    plane_axes: Tuple[int, int] = (0, 1)
    #: 95 % bootstrap percentile intervals (over the resamples that find this band, within 10 deg)
    angle_ci_lo: float = float("nan")
    angle_ci_hi: float = float("nan")
    offset_ci_lo: float = float("nan")
    offset_ci_hi: float = float("nan")
    thickness_ci_lo: float = float("nan")
    thickness_ci_hi: float = float("nan")
    #: 3D: the plane's attitude about `vertical_axis` (`plane_attitude`): dip of the plane from the horizontal
    #: (0-90 deg) and azimuth of its dip direction (0-360 deg, from the first horizontal axis towards the second)
    vertical_axis: int = -1
    dip_deg: float = float("nan")
    dip_ci_lo: float = float("nan")
    dip_ci_hi: float = float("nan")
    azimuth_deg: float = float("nan")
    azimuth_ci_lo: float = float("nan")
    azimuth_ci_hi: float = float("nan")
    # the evidence, for plots
    scan_angles_deg: np.ndarray = field(default_factory=lambda: np.empty(0), repr=False)
    scan_strength: np.ndarray = field(default_factory=lambda: np.empty(0), repr=False)
    profile_s: np.ndarray = field(default_factory=lambda: np.empty(0), repr=False)
    profile: np.ndarray = field(default_factory=lambda: np.empty(0), repr=False)
    half_interval: Tuple[float, float] = (float("nan"), float("nan"))
    boot_normals: np.ndarray = field(default_factory=lambda: np.empty((0, 3)), repr=False)  #: 3D, oriented as normal

    @property
    def direction(self) -> np.ndarray:
        """Unit vector along the band (2D: the flow direction t = (sin th, -cos th))."""
        if self.dim == 2:
            return shear_direction_2d(np.radians(self.angle_deg))
        a, b = self.plane_axes
        t = np.zeros(3)
        t[a], t[b] = self.normal[b], -self.normal[a]
        nrm = np.linalg.norm(t)
        return t / nrm if nrm > 0 else t

    def as_dict(self, arrays: bool = False) -> Dict[str, object]:
        """Plain numbers (and lists) for JSON/CSV; the profile and scan only with `arrays`."""
        out: Dict[str, object] = {}
        for k, v in self.__dict__.items():
            if isinstance(v, np.ndarray):
                if v.ndim == 1 and v.size <= 3:
                    out[k] = [float(x) for x in v]
                elif arrays:
                    out[k] = v.tolist()
            elif isinstance(v, tuple):
                out[k] = list(v)
            elif isinstance(v, (np.floating, np.integer, np.bool_)):
                out[k] = v.item()
            else:
                out[k] = v
        return out


# ----------------------------------------------------------------------------- directions
def _angle_normals(angles_deg: np.ndarray) -> np.ndarray:
    a = np.radians(angles_deg)
    return np.stack([np.cos(a), np.sin(a)], axis=1)


def _fibonacci_hemisphere(k: int) -> np.ndarray:
    """k nearly evenly spread unit normals with z > 0 (a Fibonacci lattice; n and -n are one band plane)."""
    i = np.arange(k) + 0.5
    z = i / k
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _cap(n0: np.ndarray, radius_deg: float, step_deg: float) -> np.ndarray:
    """Unit vectors within radius_deg of n0 on a square grid of the tangent plane (includes n0)."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(n0[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(n0, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n0, e1)
    g = np.radians(np.arange(-radius_deg, radius_deg + 0.5 * step_deg, step_deg))
    u, v = np.meshgrid(g, g, indexing="ij")
    keep = u * u + v * v <= np.radians(radius_deg) ** 2 + 1e-12
    n = n0[None, :] + u[keep, None] * e1[None, :] + v[keep, None] * e2[None, :]
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def candidate_normals(dim: int, step_deg: float = 1.0) -> np.ndarray:
    """Candidate band normals: 2D every step_deg on [0, 180); 3D a Fibonacci hemisphere of about that spacing."""
    if dim == 2:
        return _angle_normals(np.arange(0.0, 180.0, step_deg))
    k = int(np.ceil(2.0 * np.pi / np.radians(max(step_deg, 3.0)) ** 2))
    return _fibonacci_hemisphere(min(k, 3000))


def _plane_angle(n: np.ndarray, axes: Tuple[int, int]) -> np.ndarray:
    n = np.atleast_2d(n)
    a = np.degrees(np.arctan2(n[:, axes[1]], n[:, axes[0]])) % 180.0
    return np.where(a >= 180.0, 0.0, a)


# ----------------------------------------------------------------------------- the scan
def scan_strength(c: np.ndarray, g: np.ndarray, normals: np.ndarray, bin_width: float) -> np.ndarray:
    """Adjusted correlation ratio of g binned by c . n, for each candidate normal (A,).

    eta^2 = between-bin sum of squares / total; adjusted like R^2 for the number of
    occupied bins K (1 - (1 - eta^2)(M - 1)/(M - K)); averaged over bin phases 0 and 1/2.
    """
    c = np.asarray(c, dtype=float)
    g = np.asarray(g, dtype=float)
    M = g.size
    A = normals.shape[0]
    if M < 4:
        return np.full(A, np.nan)
    S = normals @ c.T  # (A, M)
    gm = g.mean()
    sst = float(np.sum((g - gm) ** 2))
    if not sst > 1e-20 * M * max(gm * gm, 1e-300):  # constant values: no structure to explain
        return np.zeros(A)
    lo = S.min(axis=1, keepdims=True)
    gb = np.broadcast_to(g, S.shape).ravel()
    out = np.zeros(A)
    for phase in (0.0, 0.5):
        k = np.floor((S - lo) / bin_width + phase).astype(np.int64)
        K = int(k.max()) + 1
        flat = (np.arange(A)[:, None] * K + k).ravel()
        cnt = np.bincount(flat, minlength=A * K).reshape(A, K)
        sm = np.bincount(flat, weights=gb, minlength=A * K).reshape(A, K)
        with np.errstate(divide="ignore", invalid="ignore"):
            ssb = np.where(cnt > 0, sm * sm / np.maximum(cnt, 1), 0.0).sum(axis=1) - M * gm * gm
        occupied = (cnt > 0).sum(axis=1)
        eta2 = ssb / sst
        denom = np.maximum(M - occupied, 1)
        out += 1.0 - (1.0 - eta2) * (M - 1) / denom
    return out / 2.0


def band_profile(
    s: np.ndarray, g: np.ndarray, sigma: float, *, step: Optional[float] = None, min_count: float = 8.0
) -> Tuple[np.ndarray, np.ndarray]:
    """Smoothed mean of g along s (Gaussian kernel regression of width sigma, on a grid of `step`).

    Returns (grid, profile); the profile is NaN where fewer than `min_count` samples
    (kernel-weighted) support it.
    """
    s = np.asarray(s, dtype=float)
    g = np.asarray(g, dtype=float)
    step = sigma / 2.0 if step is None else step
    lo, hi = s.min() - 2 * sigma, s.max() + 2 * sigma
    nb = int(np.ceil((hi - lo) / step)) + 1
    grid = lo + step * np.arange(nb)
    k = np.clip(np.round((s - lo) / step).astype(np.int64), 0, nb - 1)
    cnt = np.bincount(k, minlength=nb).astype(float)
    sm = np.bincount(k, weights=g, minlength=nb)
    half = int(np.ceil(4 * sigma / step))
    u = np.arange(-half, half + 1) * step
    ker = np.exp(-0.5 * (u / sigma) ** 2)
    cw = np.convolve(cnt, ker, mode="same")
    sw = np.convolve(sm, ker, mode="same")
    # kernel weight relative to its peak: cw counts samples within about sigma*sqrt(2 pi)
    with np.errstate(divide="ignore", invalid="ignore"):
        prof = sw / cw
    prof[cw < min_count] = np.nan
    return grid, prof


def _fwhm(grid: np.ndarray, prof: np.ndarray) -> Dict[str, object]:
    """Half-maximum interval around the peak of a profile with NaN ends, and the separate peaks."""
    ok = np.isfinite(prof)
    out = {"peak": np.nan, "background": np.nan, "lo": np.nan, "hi": np.nan, "truncated": True,
           "n_bands": 0, "offsets": []}
    if ok.sum() < 5:
        return out
    vals = prof[ok]
    bg = float(np.percentile(vals, 25))
    i_pk = int(np.nanargmax(np.where(ok, prof, -np.inf)))
    pk = float(prof[i_pk])
    out["peak"], out["background"] = pk, bg
    if not pk > bg:
        return out
    half = bg + 0.5 * (pk - bg)
    above = ok & (prof >= half)

    def crossing(i_in: int, i_out: int) -> float:
        if not (0 <= i_out < prof.size) or not np.isfinite(prof[i_out]):
            return float(grid[i_in])
        f = (prof[i_in] - half) / (prof[i_in] - prof[i_out])
        return float(grid[i_in] + f * (grid[i_out] - grid[i_in]))

    # separate peaks (parallel bands): maxima above half maximum standing out by a fifth of peak - background
    from scipy.signal import find_peaks

    filled = np.where(ok, prof, bg)
    peaks, _ = find_peaks(filled, height=half, prominence=0.2 * (pk - bg))
    peaks = np.union1d(peaks, [i_pk]).astype(int)
    out["n_bands"] = int(peaks.size)
    out["offsets"] = [float(grid[k]) for k in peaks]
    # the half-maximum interval of the main peak, bounded by the valleys towards its neighbours
    k = int(np.flatnonzero(peaks == i_pk)[0])
    left_bound = (peaks[k - 1] + int(np.argmin(filled[peaks[k - 1]: i_pk + 1]))) if k > 0 else 0
    right_bound = (i_pk + int(np.argmin(filled[i_pk: peaks[k + 1] + 1]))) if k + 1 < peaks.size else prof.size - 1
    i = i_pk
    while i - 1 >= left_bound and above[i - 1]:
        i -= 1
    j = i_pk
    while j + 1 <= right_bound and above[j + 1]:
        j += 1
    truncated = (i - 1 < 0 or not ok[i - 1]) or (j + 1 >= prof.size or not ok[j + 1])
    lo = crossing(i, i - 1) if not (i == left_bound and above[i] and k > 0) else float(grid[i])
    hi = crossing(j, j + 1) if not (j == right_bound and above[j] and k + 1 < peaks.size) else float(grid[j])
    out["lo"], out["hi"] = lo, hi
    out["truncated"] = bool(truncated)
    return out


def _evaluate(c, g, normals, bin_width, sigma):
    """Scan normals, take the best, profile along it: (index, strengths, grid, profile, fwhm)."""
    st = scan_strength(c, g, normals, bin_width)
    i = int(np.nanargmax(st))
    s = c @ normals[i]
    grid, prof = band_profile(s, g, sigma)
    return i, st, grid, prof, _fwhm(grid, prof)


def horizontal_axes(vertical: int) -> Tuple[int, int]:
    """The horizontal axes (h1, h2) of a vertical axis, (h1, h2, vertical) in cyclic order (z: x, y; y: z, x)."""
    return (vertical + 1) % 3, (vertical + 2) % 3


def plane_attitude(normal: np.ndarray, vertical: int = 2) -> Tuple[np.ndarray, np.ndarray]:
    """Dip (deg, 0-90: the plane's angle from the horizontal) and dip azimuth (deg, 0-360: the horizontal
    direction the plane descends towards, from the first horizontal axis towards the second) of planes
    with unit normals `normal` (..., 3); `vertical` is the axis pointing up (`horizontal_axes`)."""
    n = np.asarray(normal, dtype=float)
    n = np.where((n[..., vertical] < 0)[..., None], -n, n)  # the upward normal points down-dip horizontally
    h1, h2 = horizontal_axes(vertical)
    dip = np.degrees(np.arccos(np.clip(n[..., vertical], -1.0, 1.0)))
    az = np.degrees(np.arctan2(n[..., h2], n[..., h1])) % 360.0
    return dip, az


def _interval(v, estimate: float, period: Optional[float] = None) -> Tuple[float, float]:
    """A 95 % bootstrap interval about `estimate`: the 2.5-97.5 % spread of the bootstrap values about their
    median, placed about the estimate (the resamples scan a coarser grid of normals, so their values are
    offset by up to a grid step; the spread is what they measure). Circular values with `period`."""
    v = np.asarray(v, dtype=float)
    v = v[np.isfinite(v)]
    if v.size < 2 or not np.isfinite(estimate):
        return float("nan"), float("nan")
    if period is not None:
        v = estimate + (v - estimate + 0.5 * period) % period - 0.5 * period
    lo, med, hi = np.percentile(v, [2.5, 50.0, 97.5])
    return float(estimate + lo - med), float(estimate + hi - med)


def locate_band(
    centroids: np.ndarray,
    gdot_max: np.ndarray,
    *,
    mean_diameter: Optional[float] = None,
    valid: Optional[np.ndarray] = None,
    region=None,
    bin_width: Optional[float] = None,
    sigma: Optional[float] = None,
    angle_step: float = 1.0,
    n_boot: int = 30,
    seed=0,
    plane_axes: Optional[Sequence[int]] = None,
    margin: float = 0.0,
    hull_points: Optional[np.ndarray] = None,
    vertical: Optional[int] = None,
) -> Band:
    """Locate the dominant shear band from per-simplex gdot_max at their centroids (2D or 3D).

    Parameters
    ----------
    centroids : (M, d) simplex centroids (d = 2 or 3; a z column of zeros is dropped).
    gdot_max : (M,) maximum shear flow rates; NaN/invalid entries are left out.
    mean_diameter : mean particle diameter, to express the thickness in diameters and
        set the default resolution.
    valid, region : keep only simplices where `valid` and whose centroid `region.contains`.
    bin_width : bin width of the orientation scan (default: max(2 mean diameters, 15 extent / M)).
    sigma : smoothing width of the profile (default: max(mean diameter / 2, 4 extent / M)).
    angle_step : coarse scan step in degrees (refined to a tenth near the best).
    n_boot : bootstrap resamples for the standard deviations (0: none).
    seed : for the bootstrap and the shuffled null.
    plane_axes : 3D only, the plane in which angle_deg is measured.
    margin, hull_points : leave out simplices whose centroid lies closer than `margin`
        to the convex hull of `hull_points` (default: of the centroids). Flexible
        (membrane) boundaries shear fast along the specimen edge; this keeps the
        edge strip from being taken for a band.
    vertical : 3D only, the axis pointing up for the plane's dip and azimuth (default:
        the axis of largest extent).

    Returns a `Band`. `detected`: the field has band-like structure (strength well
    above the shuffled null, peak well above background); `dominant`: moreover the
    bootstrap resamples find the same orientation (>= 80 % within 10 deg) and the
    conjugate direction is clearly weaker (< 0.7 x the strength). Crossing bands of
    equal activity (an X) are detected but not dominant.
    """
    c = np.asarray(centroids, dtype=float)
    if c.ndim != 2 or c.shape[1] not in (2, 3):
        raise ValueError(f"centroids must have shape (M, 2) or (M, 3), got {c.shape}")
    if c.shape[1] == 3 and np.allclose(c[:, 2], c[0, 2]):
        c = c[:, :2]
    d = c.shape[1]
    g = np.asarray(gdot_max, dtype=float).reshape(-1)
    if g.shape[0] != c.shape[0]:
        raise ValueError(f"{c.shape[0]} centroids but {g.shape[0]} gdot_max values")
    keep = np.isfinite(g) & np.all(np.isfinite(c), axis=1)
    if valid is not None:
        keep &= np.asarray(valid, dtype=bool)
    if region is not None:
        keep &= np.asarray(region.contains(c), dtype=bool)
    if margin > 0 and keep.sum() > d + 1:
        from scipy.spatial import ConvexHull

        hp = c[keep] if hull_points is None else np.asarray(hull_points, dtype=float)[:, :d]
        eq = ConvexHull(hp).equations  # n . x + b <= 0 inside, n outward unit normals
        depth = -(c @ eq[:, :-1].T + eq[:, -1]).max(axis=1)  # distance to the nearest facet
        keep &= depth >= margin
    c, g = c[keep], g[keep]
    M = g.size
    if plane_axes is None:
        if d == 3 and M:
            ext = np.ptp(c, axis=0)
            plane_axes = tuple(sorted(np.argsort(ext)[-2:].tolist()))
        else:
            plane_axes = (0, 1)
    plane_axes = (int(plane_axes[0]), int(plane_axes[1]))
    md = float(mean_diameter) if mean_diameter is not None and mean_diameter > 0 else np.nan
    nan = float("nan")
    if M < 10:
        return Band(dim=d, detected=False, normal=np.full(d, np.nan), angle_deg=nan, angle_std=nan, trace_deg=nan,
                    offset=nan, offset_std=nan, point=np.full(d, np.nan), thickness=nan, thickness_std=nan,
                    thickness_d=nan, thickness_d_std=nan, peak=nan, background=nan, strength=nan,
                    null_strength=nan, n_bands=0, mean_diameter=md, n_simplices=M, plane_axes=plane_axes)
    extent = float(np.max(np.ptp(c, axis=0)))
    if bin_width is None:
        bin_width = max(2.0 * md if np.isfinite(md) else extent / 100.0, 15.0 * extent / M)
    if sigma is None:
        sigma = max(0.5 * md if np.isfinite(md) else extent / 200.0, 4.0 * extent / M)
    rng = np.random.default_rng(seed)

    coarse = candidate_normals(d, angle_step)
    st = scan_strength(c, g, coarse, bin_width)
    i0 = int(np.nanargmax(st))

    def fine_normals(n0: np.ndarray, radius: float, step: float) -> np.ndarray:
        if d == 2:
            a0 = np.degrees(np.arctan2(n0[1], n0[0]))
            return _angle_normals(a0 + np.arange(-radius, radius + 0.5 * step, step))
        return _cap(n0, radius, step)

    if d == 2:
        fine = fine_normals(coarse[i0], 1.5 * angle_step, 0.1 * angle_step)
        n_best = fine[int(np.nanargmax(scan_strength(c, g, fine, bin_width)))]
    else:  # the hemisphere grid is coarser: refine twice
        spacing = float(np.degrees(np.sqrt(2.0 * np.pi / coarse.shape[0])))
        fine = fine_normals(coarse[i0], 1.5 * spacing, 0.1 * spacing)
        n_best = fine[int(np.nanargmax(scan_strength(c, g, fine, bin_width)))]
        fine = fine_normals(n_best, 0.15 * spacing, 0.015 * spacing)
        n_best = fine[int(np.nanargmax(scan_strength(c, g, fine, bin_width)))]
    # orient canonically: 2D angle in [0, 180); 3D normal with a non-negative last plane component
    if d == 2:
        ang = float(np.degrees(np.arctan2(n_best[1], n_best[0])) % 180.0)
        n_best = _angle_normals(np.array([ang]))[0]
    else:
        if n_best[plane_axes[1]] < 0 or (n_best[plane_axes[1]] == 0 and n_best[plane_axes[0]] < 0):
            n_best = -n_best
        ang = float(_plane_angle(n_best, plane_axes)[0])
    s = c @ n_best
    grid, prof = band_profile(s, g, sigma)
    fw = _fwhm(grid, prof)
    strength = float(scan_strength(c, g, n_best[None], bin_width)[0])

    # the null: the same scan for shuffled values (no spatial structure)
    null = float(np.nanmax(scan_strength(c, rng.permutation(g), coarse, bin_width)))

    # conjugate: the best coarse normal at least 20 deg away
    if d == 2:
        ca = np.degrees(np.arctan2(coarse[:, 1], coarse[:, 0])) % 180.0
        far = np.abs((ca - ang + 90.0) % 180.0 - 90.0) >= 20.0
        far &= (st >= np.roll(st, 1)) & (st >= np.roll(st, -1))  # local maxima of the circular scan
    else:
        # another orientation in the view plane (a tilt out of it is poorly constrained in thin
        # specimens), and a local maximum among the neighbouring directions (n and -n alike)
        ca = _plane_angle(coarse, plane_axes)
        far = np.abs((ca - ang + 90.0) % 180.0 - 90.0) >= 20.0
        from scipy.spatial import cKDTree

        spacing = np.sqrt(2.0 * np.pi / coarse.shape[0])
        both = np.concatenate([coarse, -coarse])
        nbrs = cKDTree(both).query_ball_point(coarse, 1.6 * spacing)
        st2 = np.concatenate([st, st])
        far &= np.array([st[i] >= np.nanmax(st2[nb]) for i, nb in enumerate(nbrs)])
    if far.any() and np.isfinite(st[far]).any():
        j = int(np.flatnonzero(far)[np.nanargmax(st[far])])
        conj_a, conj_s = float(ca[j]), float(st[j])
    else:
        conj_a, conj_s = nan, nan

    # bootstrap over simplices
    # (each resample repeats the whole scan, coarser: a resample may prefer another orientation)
    b_ang, b_off, b_th, b_ang_ok, b_normals = [], [], [], [], []
    if d == 2:
        boot_coarse = candidate_normals(2, 2.0 * angle_step)
        b_rad, b_step = 2.0 * angle_step, 0.2 * angle_step
    else:
        boot_coarse = _fibonacci_hemisphere(600)
        b_rad, b_step = 9.0, 1.2
    agree = 0
    for _ in range(int(n_boot)):
        k = rng.integers(0, M, M)
        cb, gb = c[k], g[k]
        stb = scan_strength(cb, gb, boot_coarse, bin_width)
        nb_cand = fine_normals(boot_coarse[int(np.nanargmax(stb))], b_rad, b_step)
        ib, _, _, _, fwb = _evaluate(cb, gb, nb_cand, bin_width, sigma)
        nb = nb_cand[ib]
        if d == 2:
            ab = float(np.degrees(np.arctan2(nb[1], nb[0])))
            dev = (ab - ang + 90.0) % 180.0 - 90.0
            b_ang.append(dev)
            sign = 1.0 if np.dot(nb, n_best) >= 0 else -1.0
        else:  # the angle in the view plane, like angle_deg
            sign = 1.0 if np.dot(nb, n_best) >= 0 else -1.0
            dev = (float(_plane_angle(nb, plane_axes)[0]) - ang + 90.0) % 180.0 - 90.0
            b_ang.append(dev)
        if abs(dev) > 10.0:
            continue  # another band: its position and thickness say nothing about this one
        agree += 1
        b_ang_ok.append(dev)
        if d == 3:
            b_normals.append(sign * nb)
        lo_b, hi_b = fwb["lo"], fwb["hi"]
        if np.isfinite(lo_b) and np.isfinite(hi_b):
            b_off.append(sign * 0.5 * (lo_b + hi_b))
            b_th.append(hi_b - lo_b)
    agreement = agree / int(n_boot) if n_boot else nan
    def sd(v):
        v = np.asarray(v, dtype=float)
        v = v[np.isfinite(v)]
        return float(v.std(ddof=1)) if v.size > 1 else nan

    ang_std = sd(b_ang)
    lo, hi = fw["lo"], fw["hi"]
    thickness = float(hi - lo) if np.isfinite(lo) and np.isfinite(hi) else nan
    offset = float(0.5 * (lo + hi)) if np.isfinite(thickness) else nan
    th_std = sd(b_th)
    cbar = c.mean(axis=0)
    point = cbar + (offset - float(cbar @ n_best)) * n_best if np.isfinite(offset) else np.full(d, np.nan)
    peak, bg = fw["peak"], fw["background"]
    contrast = (peak - bg) / abs(bg) if np.isfinite(bg) and bg != 0 else np.inf
    detected = bool(np.isfinite(strength) and strength > max(3.0 * null, 0.05) and contrast > 0.5
                    and np.isfinite(thickness))
    dominant = bool(detected and (not n_boot or agreement >= 0.8)
                    and not (np.isfinite(conj_s) and conj_s >= 0.7 * strength))
    trace = (ang - 90.0) % 180.0
    ci = {}
    ci["angle_ci_lo"], ci["angle_ci_hi"] = _interval(ang + np.asarray(b_ang_ok, dtype=float), ang, 180.0)
    ci["offset_ci_lo"], ci["offset_ci_hi"] = _interval(b_off, offset)
    ci["thickness_ci_lo"], ci["thickness_ci_hi"] = _interval(b_th, thickness)
    boot_n = np.asarray(b_normals, dtype=float).reshape(-1, 3) if d == 3 else np.empty((0, 3))
    if d == 3:
        if vertical is None:
            vertical = int(np.argmax(np.ptp(c, axis=0)))
        dip, az = plane_attitude(n_best, vertical)
        ci["vertical_axis"], ci["dip_deg"], ci["azimuth_deg"] = int(vertical), float(dip), float(az)
        if boot_n.size:
            bd, baz = plane_attitude(boot_n, vertical)
            ci["dip_ci_lo"], ci["dip_ci_hi"] = _interval(bd, float(dip))
            ci["azimuth_ci_lo"], ci["azimuth_ci_hi"] = _interval(baz, float(az), 360.0)
    return Band(
        dim=d, detected=detected, normal=n_best, angle_deg=ang, angle_std=ang_std, trace_deg=float(trace),
        offset=offset, offset_std=sd(b_off), point=point, thickness=thickness, thickness_std=th_std,
        thickness_d=thickness / md if np.isfinite(md) else nan,
        thickness_d_std=th_std / md if np.isfinite(md) else nan,
        peak=float(peak), background=float(bg), strength=strength, null_strength=null,
        n_bands=int(fw["n_bands"]), dominant=dominant, boot_agreement=agreement,
        band_offsets=list(fw["offsets"]), truncated=bool(fw["truncated"]),
        conjugate_angle_deg=conj_a, conjugate_strength=conj_s, mean_diameter=md, n_simplices=M,
        n_boot=int(n_boot), plane_axes=plane_axes,
        scan_angles_deg=(np.degrees(np.arctan2(coarse[:, 1], coarse[:, 0])) % 180.0 if d == 2
                         else _plane_angle(coarse, plane_axes)),
        scan_strength=st, profile_s=grid, profile=prof, half_interval=(float(lo), float(hi)),
        boot_normals=boot_n, **ci,
    )


def band_polygon(band: Band, points: np.ndarray, *, along_fraction: float = 0.6,
                 thickness_factor: float = 1.0) -> np.ndarray:
    """Corners (4, 2) of a mask over the middle part of a band (paper fig. 11's virtual mask).

    2D, or 3D with the band normal within 30 deg of the x-y plane: the mask is then a prism along z over the
    band's trace at the located point (in a thin slab the normal's z component is poorly determined: on the
    3D demo, 2500 particles in a slab 0.3 deep, it scatters by up to 20 deg from step to step).

    The band's extent along its trace is taken from the `points` (particle centres)
    lying inside it; the mask covers the central `along_fraction` of that length and
    `thickness_factor` times the band thickness.
    """
    if not np.isfinite(band.thickness):
        raise ValueError("band_polygon needs a located band")
    n = np.asarray(band.normal, dtype=float)
    if band.dim == 3:  # a prism along z: only for bands whose normal lies (nearly) in the x-y plane
        if abs(n[2]) > np.sin(np.radians(30.0)):
            raise ValueError(f"the 3D band's normal is {np.degrees(np.arcsin(min(1.0, abs(n[2])))):.0f} deg out of "
                             "the x-y plane (more than 30): no x-y mask polygon")
        n = n[:2] / np.linalg.norm(n[:2])
    t = np.array([n[1], -n[0]])
    p = np.asarray(points, dtype=float)[:, :2]
    p0 = np.asarray(band.point, dtype=float)[:2]
    s = (p - p0) @ n
    half = 0.5 * band.thickness * thickness_factor
    inside = np.abs(s) <= half
    if inside.sum() < 2:
        raise ValueError("no particles inside the band")
    u = (p[inside] - p0) @ t
    uc = 0.5 * (u.min() + u.max())
    hl = 0.5 * along_fraction * (u.max() - u.min())
    base = p0 + uc * t
    return np.array([base - hl * t - half * n, base + hl * t - half * n,
                     base + hl * t + half * n, base - hl * t + half * n])
