"""Per-particle and gridded fields from reference simplices incident to each particle (method.md secs. 1, 5).

A field, not region statistics: every particle gets L (hence D, W, gdot_max)
from random near-equilateral simplices of edge E that have it as a vertex.

Sampling (`incident_simplices`). Each eligible particle i owns, on average,
``per_point / (d + 1)`` simplices: a regular simplex of edge E with one vertex
at x_i and a uniformly random orientation, whose other d ideal vertices are
snapped to the nearest eligible particle within ``snap_tolerance * E``
(`SNAP_TOLERANCE` = 0.5: every fan vertex finds one even at an edge of one spacing)
(method.md sec. 5: vertices attached to particle centres). A simplex whose
snapped shape has quality below ``min_quality``, repeats a particle, or (given
``dt``) turns inside out between x - v dt/2 and x + v dt/2 is drawn again. Each
simplex is incident to its d + 1 vertices, so every particle is a vertex of
about ``per_point`` simplices: a moving average of L (eq. 1, L = V X^-1 per
simplex) over the star of the particle, support radius E (the resolution, as a
least-squares cutoff of E). Random numbers are a counter-based hash of (seed,
particle index, attempt): the sample does not depend on the thread count.

Combination (`combine_incident`) at each particle p:

* ``'mean'``: the plain mean of L over its simplices.
* ``'robust'`` (default): a particle whose motion is not that of its neighbours
  (a rattler, when no contact data says so) spoils every simplex it is a
  vertex of. First the componentwise median Lmed_p over p's simplices; then
  p's residual r_p = median over its simplex neighbours j of
  |v_p - v_j - Lmed_j (x_p - x_j)|, the part of p's motion that the robust
  field of its neighbours does not explain.
  p is an *outlier* when r_p > outlier_factor (median of r_j over its simplex
  neighbours + the median of r over all particles): its motion is far less
  affine than that of the particles around it (a scale-free, local test: in a
  rigid region nothing is flagged; at the sharp edge of a shear band some
  particles are, and take a neighbour's value, which keeps the edge sharp).
  The field is then the mean over the simplices without an outlier vertex:
  exact for a linear field at every other particle. Up to ``iterations`` passes: after the first, the medians and
  residuals are recomputed without the outliers found so far, for the
  particles whose residual exceeded ``candidate_share`` of the limit (a rattler
  next to a rattler shows once its neighbour is left out).
  Then the *rescue* (``rescue=True``): the residual test also flags particles
  at the sharp edge of a shear band (half their neighbours move with the other
  side's gradient), and leaving them out coarsens the edge. An outlier whose
  motion IS explained by at least one clean neighbour j (the smallest
  |v_p - v_j - Lmed_j (x_p - x_j)|, with Lmed_j now the median over j's
  simplices without outliers, so p's own simplices play no part) within the
  limit it exceeded is given back; a rattler moves as no neighbour's field
  says and stays out.

A particle with no simplex left (an outlier, an excluded rattler, a particle
no simplex could reach) takes the value of the nearest particle that has one,
within one edge length (``fallback``), else it is invalid (NaN). With contact
data the caller passes the rattlers as ``exclude`` (not vertices), as the
statistics do.

Grids (`grid_field`): the mean of L over the clean simplices that contain each
node of a regular grid (barycentric test), NaN where none does.

Kernels: numba (Debian's python3-numba; parallel over particles in cell order,
both cores) when importable, else the same algorithm vectorized in numpy and
scipy (several times slower; the results differ only in the random sample).
The three loops over a particle's simplex neighbours (its residual, the median
of its neighbours' residuals, the rescue's best misfit) are one kernel
(`_nb_neighbour_stat`); the small medians sort with Batcher networks, whose
branches do not depend on the data (a sort's branches mispredict on values
known only to rounding), and the neighbours' median residual is taken only where it can
decide anything. `benchmarks/fields_vs_ovito.py` measures both.
"""
from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from typing import Any, Dict, Optional, Tuple

import numpy as np

from reftri.core.kinematics import rate_of_deformation, spin
from reftri.core.neighbours import column_bounds

#: how long numba's OpenMP workers spin after a parallel kernel before they sleep (GNU libgomp's GOMP_SPINCOUNT):
#: its default, 300,000 spins (milliseconds), has the second core burn CPU through every serial step between
#: the kernels of a field and take it from a simulation running beside it. Set, as GOMP_SPINCOUNT, only if neither
#: it nor OMP_WAIT_POLICY is set, and only where libgomp is not yet loaded (it reads them once, at load): a YADE
#: process has its own.
OMP_SPIN = "10000"
if "OMP_WAIT_POLICY" not in os.environ and "GOMP_SPINCOUNT" not in os.environ:
    os.environ["GOMP_SPINCOUNT"] = OMP_SPIN

try:  # optional compiled kernels
    import numba as _numba
    from numba import njit, prange

    HAVE_NUMBA = os.environ.get("REFTRI_NO_NUMBA", "") in ("", "0")
except ImportError:  # pragma: no cover - exercised where numba is absent
    _numba = None
    HAVE_NUMBA = False

#: below this many particles (or active particles of a later robust pass) the kernels run on one thread: waking
#: the second thread costs more than the work (about 15 ms a launch on a loaded 2-core machine, measured)
PARALLEL_MIN = 20000


class _threads:
    """Run the numba kernels on `k` threads inside the block (k None: unchanged)."""

    def __init__(self, k):
        self.k = k
        self.old = None

    def __enter__(self):
        if self.k is not None and HAVE_NUMBA:
            self.old = _numba.get_num_threads()
            _numba.set_num_threads(max(1, min(int(self.k), self.old)))
        return self

    def __exit__(self, *exc):
        if self.old is not None:
            _numba.set_num_threads(self.old)


#: default mean number of simplices per particle
PER_POINT = 8.0
#: snap radius of a fan's ideal vertices, as a fraction of the edge. 0.3 (the statistics sampler's) leaves most
#: fan vertices unsnapped when the edge is 1-1.5 spacings (2 a resolution: 3.2 simplices per particle instead of
#: 8, and a coarser, lopsided star); 0.5 reaches a particle nearly always (benchmarks/fields_vs_ovito.py)
SNAP_TOLERANCE = 0.5
#: outlier threshold of the robust combination, in units of the neighbourhood's own relative motion
OUTLIER_FACTOR = 3.0


@dataclass
class ParticleField:
    """A per-particle field (freud habit: results as attributes).

    L : (N, d, d) velocity gradient at each particle; NaN where not valid.
    valid : (N,) bool.
    count : (N,) int, simplices combined at each particle (0 for fallback values).
    outlier : (N,) bool, particles whose motion the robust combination left out.
    fallback : (N,) bool, value copied from the nearest particle with simplices.
    simplices : (M, d+1) particle indices of the sampled simplices; simplex_L (M, d, d) their L;
    clean : (M,) bool, simplices without an outlier vertex (those the field and grids use).
    edge : the simplex edge length; info: counts and timings.
    """

    L: np.ndarray
    valid: np.ndarray
    count: np.ndarray
    outlier: np.ndarray
    fallback: np.ndarray
    simplices: np.ndarray
    simplex_L: np.ndarray
    clean: np.ndarray
    edge: float
    info: Dict[str, Any] = field(default_factory=dict)

    @property
    def D(self) -> np.ndarray:
        return rate_of_deformation(self.L)

    @property
    def W(self) -> np.ndarray:
        return spin(self.L)

    def point_data(self) -> Dict[str, np.ndarray]:
        """Arrays for a VTU's point data: field_L, field_D, field_W, field_tr_L, field_gdot_max (and
        field_theta_deg in 2D), field_count, field_outlier, field_valid."""
        from reftri.core.kinematics import shear_flow

        out: Dict[str, np.ndarray] = {"field_L": self.L, "field_D": self.D, "field_W": self.W,
                                      "field_tr_L": np.trace(self.L, axis1=1, axis2=2)}
        sf = shear_flow(self.L)
        out["field_gdot_max"] = sf[0]
        if self.L.shape[-1] == 2:
            out["field_theta_deg"] = np.degrees(sf[1])
        out["field_count"] = self.count.astype(np.int32)
        out["field_outlier"] = self.outlier.astype(np.int8)
        out["field_valid"] = self.valid.astype(np.int8)
        return out


# ----------------------------------------------------------------------------- shared small pieces
def _fan(d: int, edge: float) -> Tuple[np.ndarray, np.ndarray]:
    """A fan of simplices around a vertex at the origin: (ideal points (K, d) at distance `edge`, faces (T, d)).

    2D: the 6 corners of a regular hexagon, 6 equilateral triangles (origin, k, k+1), anticlockwise.
    3D: the 12 vertices of a regular icosahedron of circumradius `edge` and its 20 faces: tetrahedra
    (origin, face), edges `edge` to the origin and 1.05 `edge` on the face (quality 0.99).
    """
    if d == 2:
        ang = np.arange(6) * np.pi / 3.0
        pts = edge * np.stack([np.cos(ang), np.sin(ang)], axis=1)
        faces = np.stack([np.arange(6), (np.arange(6) + 1) % 6], axis=1)
        return pts, faces.astype(np.int64)
    g = (1.0 + math.sqrt(5.0)) / 2.0
    pts = []
    for s1 in (-1.0, 1.0):
        for s2 in (-g, g):
            pts += [(0.0, s1, s2), (s1, s2, 0.0), (s2, 0.0, s1)]
    pts = np.array(pts)
    pts *= edge / np.linalg.norm(pts[0])
    dist = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    near = dist < 1.5 * dist[dist > 0].min()
    faces = []
    for i in range(12):
        for j in range(i + 1, 12):
            for k in range(j + 1, 12):
                if near[i, j] and near[j, k] and near[i, k]:
                    # orient (origin, i, j, k) positively
                    if np.linalg.det(np.stack([pts[i], pts[j], pts[k]])) < 0:
                        j, k = k, j
                    faces.append((i, j, k))
    return pts, np.array(faces, dtype=np.int64)


def _grid_geometry(x: np.ndarray, n_cells_wanted: int):
    """Origin, cell size and shape of a cell list over `x` with about `n_cells_wanted` cells (a flat axis,
    e.g. the plane of a coplanar 3D set, gets one cell)."""
    lo, hi = column_bounds(x)  # (numpy's min/max over axis 0 of an (N, 2) array: 1 ms each for 45,000)
    span = hi - lo
    top = float(span.max()) if span.size else 0.0
    if not top > 0:
        return lo.astype(np.float64), 1.0, np.ones(x.shape[1], dtype=np.int64)
    wide = span > 1e-9 * top
    h = float((np.prod(span[wide]) / max(n_cells_wanted, 1)) ** (1.0 / wide.sum()))
    shape = np.maximum(1, np.ceil(span / h).astype(np.int64) + 1)
    return lo.astype(np.float64), h, shape


# ----------------------------------------------------------------------------- numba kernels


def _batcher_network(m: int) -> np.ndarray:
    """Compare-exchange pairs (i < j) of Batcher's odd-even merge sort of m inputs (Knuth, TAOCP 5.2.2, algorithm
    M; any m)."""
    pairs = []
    p = 1
    while p < m:
        k = p
        while k >= 1:
            for j in range(k % p, m - k, 2 * k):
                for i in range(min(k, m - j - k)):
                    if (i + j) // (2 * p) == (i + j + k) // (2 * p):
                        pairs.append((i + j, i + j + k))
            k //= 2
        p *= 2
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


#: sorting networks of the small medians (`_nb_middle`), one for each size k = 2..NET_MAX: the compare-exchanges
#: NETS[NET_START[k]:NET_START[k + 1]] (19 for 8 values, 63 for 16, 191 for 32)
NET_MAX = 32
_nets = [_batcher_network(k) for k in range(NET_MAX + 1)]  # (sizes 0 and 1: none)
NET_START = np.cumsum([0, 0] + [len(a) for a in _nets[1:]]).astype(np.int64)
NETS = np.concatenate(_nets)
del _nets
#: statistics of `_nb_neighbour_stat` over a particle's simplex neighbours j
NB_RESIDUAL = 0  # median of |v_p - v_j - Lmed_j (x_p - x_j)| (p's residual)
NB_MEDIAN_OF = 1  # median of vals[j]
NB_BEST = 2  # min of the same misfit over the j not in `skip`, over all p's simplices

if HAVE_NUMBA:
    from reftri.core._grid_numba import quaternion_rotation

    @njit(cache=True)
    def _hash01(seed, a, b):
        """Uniform [0, 1) from (seed, a, b): splitmix64 of a combined counter."""
        z = np.uint64(seed) * np.uint64(0x9E3779B97F4A7C15) + np.uint64(a) * np.uint64(0xBF58476D1CE4E5B9) \
            + np.uint64(b) * np.uint64(0x94D049BB133111EB) + np.uint64(0x632BE59BD9B4E019)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
        return float(z >> np.uint64(11)) * (1.0 / 9007199254740992.0)

    @njit(cache=True)
    def _nb_cell_list(x, members_in, lo, h, shape):
        """Counting sort of the particles `members_in` into cells: (start (ncell+1), members, their positions)."""
        d = x.shape[1]
        K = members_in.shape[0]
        ncell = 1
        for a in range(d):
            ncell *= shape[a]
        cell = np.empty(K, np.int64)
        for k in range(K):
            c = 0
            for a in range(d):
                ia = int((x[members_in[k], a] - lo[a]) / h)
                if ia < 0:
                    ia = 0
                elif ia >= shape[a]:
                    ia = shape[a] - 1
                c = c * shape[a] + ia
            cell[k] = c
        start = np.zeros(ncell + 1, np.int64)
        for k in range(K):
            start[cell[k] + 1] += 1
        for c in range(ncell):
            start[c + 1] += start[c]
        fill = start[:-1].copy()
        members = np.empty(K, np.int64)
        for k in range(K):
            c = cell[k]
            members[fill[c]] = members_in[k]
            fill[c] += 1
        xc = np.empty((K, d))
        for k in range(K):
            for a in range(d):
                xc[k, a] = x[members[k], a]
        return start, members, xc

    @njit(cache=True, fastmath=True, inline="always")
    def _nb_scan2(xc, members, k0, k1, px, py, best, bi):
        """The nearest of the members k0..k1-1 (2D) to (px, py) if nearer than sqrt(best): (best, bi)."""
        for k in range(k0, k1):
            t0 = xc[k, 0] - px
            t1 = xc[k, 1] - py
            r2 = t0 * t0 + t1 * t1
            if r2 < best:
                best = r2
                bi = members[k]
        return best, bi

    @njit(cache=True, fastmath=True)
    def _nb_snap(p, xc, members, start, lo, h, shape, r2max, nring):
        """The nearest member particle to point p within sqrt(r2max), or -1.

        Rings of cells around p's cell, each cut to the cells that overlap the box of the snap disc (ball):
        after ring k every unseen particle is at least k h away, so the search stops as soon as the best is
        within k h or k h reaches the snap radius."""
        d = p.shape[0]
        px = p[0]
        py = p[1]
        pz = p[2] if d == 3 else 0.0
        c0 = int(math.floor((px - lo[0]) / h))
        c1 = int(math.floor((py - lo[1]) / h))
        c2 = int(math.floor((pz - lo[2]) / h)) if d == 3 else 0
        n0 = shape[0]
        n1 = shape[1]
        n2 = shape[2] if d == 3 else 1
        # only the cells that overlap the box of the snap disc or ball (most of the 3^d of a ring when the cells
        # are about the radius): the others hold no particle within it
        rad = math.sqrt(r2max) * (1.0 + 1e-9)  # (a superset, whatever the rounding of the cell indices)
        m0 = max(int(math.floor((px - rad - lo[0]) / h)), 0)
        M0 = min(int(math.floor((px + rad - lo[0]) / h)), n0 - 1)
        m1 = max(int(math.floor((py - rad - lo[1]) / h)), 0)
        M1 = min(int(math.floor((py + rad - lo[1]) / h)), n1 - 1)
        m2 = max(int(math.floor((pz - rad - lo[2]) / h)), 0) if d == 3 else 0
        M2 = min(int(math.floor((pz + rad - lo[2]) / h)), n2 - 1) if d == 3 else 0
        best = r2max
        bi = -1
        for ring in range(1, nring + 1):
            a0 = max(c0 - ring, m0)
            b0 = min(c0 + ring, M0)
            a1 = max(c1 - ring, m1)
            b1 = min(c1 + ring, M1)
            a2 = max(c2 - ring, m2) if d == 3 else 0
            b2 = min(c2 + ring, M2) if d == 3 else 0
            for i0 in range(a0, b0 + 1):
                e0 = abs(i0 - c0) == ring
                if d == 2:  # the cells (i0, a1..b1) hold consecutive members: one range (same order)
                    if a1 > b1:
                        continue
                    if ring == 1 or e0:
                        best, bi = _nb_scan2(xc, members, start[i0 * n1 + a1], start[i0 * n1 + b1 + 1], px, py,
                                             best, bi)
                    else:  # the ring's two cells in this row, if not cut
                        if a1 == c1 - ring:
                            c = i0 * n1 + a1
                            best, bi = _nb_scan2(xc, members, start[c], start[c + 1], px, py, best, bi)
                        if b1 == c1 + ring:
                            c = i0 * n1 + b1
                            best, bi = _nb_scan2(xc, members, start[c], start[c + 1], px, py, best, bi)
                    continue
                for i1 in range(a1, b1 + 1):
                    e1 = e0 or abs(i1 - c1) == ring
                    for i2 in range(a2, b2 + 1):
                        if ring > 1 and not (e1 or abs(i2 - c2) == ring):
                            continue  # searched in an inner ring
                        c = (i0 * n1 + i1) * n2 + i2
                        for k in range(start[c], start[c + 1]):
                            t0 = xc[k, 0] - px
                            t1 = xc[k, 1] - py
                            t2 = xc[k, 2] - pz
                            r2 = t0 * t0 + t1 * t1 + t2 * t2
                            if r2 < best:
                                best = r2
                                bi = members[k]
            reach = ring * h
            if (bi >= 0 and best <= reach * reach) or reach * reach >= r2max:
                break
        return bi

    @njit(cache=True, fastmath=True)
    def _nb_simplex(x, v, vs, d, dt, L):
        """L = V X^-1 of the simplex with vertex indices vs (eq. 1) into L (d*d,); returns its quality
        (1 equilateral, <= 0 flipped or flat; -1 if it turns inside out between x -/+ v dt/2)."""
        if d == 2:
            e1x = x[vs[1], 0] - x[vs[0], 0]
            e1y = x[vs[1], 1] - x[vs[0], 1]
            e2x = x[vs[2], 0] - x[vs[0], 0]
            e2y = x[vs[2], 1] - x[vs[0], 1]
            det = e1x * e2y - e2x * e1y
            sq = e1x * e1x + e1y * e1y + e2x * e2x + e2y * e2y + (e2x - e1x) ** 2 + (e2y - e1y) ** 2
            q = 2.0 * math.sqrt(3.0) * det / sq
            if q <= 0.0:
                return q
            f1x = v[vs[1], 0] - v[vs[0], 0]
            f1y = v[vs[1], 1] - v[vs[0], 1]
            f2x = v[vs[2], 0] - v[vs[0], 0]
            f2y = v[vs[2], 1] - v[vs[0], 1]
            if dt > 0.0:
                h = 0.5 * dt
                for sgn in (-1.0, 1.0):
                    dd = (e1x + sgn * h * f1x) * (e2y + sgn * h * f2y) - (e2x + sgn * h * f2x) * (e1y + sgn * h * f1y)
                    if dd <= 0.0:
                        return -1.0
            inv = 1.0 / det
            L[0] = (f1x * e2y - f2x * e1y) * inv
            L[1] = (f2x * e1x - f1x * e2x) * inv
            L[2] = (f1y * e2y - f2y * e1y) * inv
            L[3] = (f2y * e1x - f1y * e2x) * inv
            return q
        E = np.empty((3, 3))
        F = np.empty((3, 3))
        for k in range(3):
            for a in range(3):
                E[k, a] = x[vs[k + 1], a] - x[vs[0], a]
                F[k, a] = v[vs[k + 1], a] - v[vs[0], a]
        C = np.empty((3, 3))  # C[k] = cofactor vector: e2 x e3, e3 x e1, e1 x e2
        for k in range(3):
            u = (k + 1) % 3
            w = (k + 2) % 3
            C[k, 0] = E[u, 1] * E[w, 2] - E[u, 2] * E[w, 1]
            C[k, 1] = E[u, 2] * E[w, 0] - E[u, 0] * E[w, 2]
            C[k, 2] = E[u, 0] * E[w, 1] - E[u, 1] * E[w, 0]
        det = E[0, 0] * C[0, 0] + E[0, 1] * C[0, 1] + E[0, 2] * C[0, 2]
        sq = 0.0
        for k in range(3):
            for a in range(3):
                sq += E[k, a] * E[k, a]
        for k in range(3):
            for m in range(k + 1, 3):
                for a in range(3):
                    t = E[m, a] - E[k, a]
                    sq += t * t
        q = math.sqrt(2.0) * det / (sq / 6.0) ** 1.5
        if q <= 0.0:
            return q
        if dt > 0.0:
            h = 0.5 * dt
            for sgn in (-1.0, 1.0):
                G = np.empty((3, 3))
                for k in range(3):
                    for a in range(3):
                        G[k, a] = E[k, a] + sgn * h * F[k, a]
                dd = G[0, 0] * (G[1, 1] * G[2, 2] - G[1, 2] * G[2, 1]) - G[0, 1] * (G[1, 0] * G[2, 2] - G[1, 2] * G[2, 0]) \
                    + G[0, 2] * (G[1, 0] * G[2, 1] - G[1, 1] * G[2, 0])
                if dd <= 0.0:
                    return -1.0
        for a in range(3):
            for b in range(3):
                L[a * 3 + b] = (F[0, a] * C[0, b] + F[1, a] * C[1, b] + F[2, a] * C[2, b]) / det
        return q

    @njit(cache=True, fastmath=True, parallel=True)
    def _nb_fans(x, v, owners, xc, members, start, lo, h, shape, pts, faces, snap_r2, nring, per_owner, min_q, dt,
                 seed):
        """Fans of simplices owned by each particle in `owners` (cell order), see `_fan`: about `per_owner` fans
        each, the fan's ideal points snapped once and shared by its simplices.
        Returns (S (F*T, d+1), L (F*T, d*d)), F the number of fans drawn, T simplices each, in owner order;
        rows of simplices not kept -1 (S) and unset (L)."""
        d = x.shape[1]
        n = owners.shape[0]
        K = pts.shape[0]
        T = faces.shape[0]
        kbase = int(math.floor(per_owner))
        frac = per_owner - kbase
        first = np.empty(n + 1, np.int64)  # owner o's fans are fans first[o] ... first[o + 1] - 1
        first[0] = 0
        for o in range(n):
            first[o + 1] = first[o] + kbase + (1 if _hash01(seed, owners[o], 0) < frac else 0)
        S = np.full((first[n] * T, d + 1), -1, np.int64)
        L = np.empty((first[n] * T, d * d))
        nchunk = min(n, 256)
        for c in prange(nchunk):
            p = np.empty(d)
            u = np.empty(K, np.int64)
            vs = np.empty(d + 1, np.int64)
            Ls = np.empty(d * d)
            R = np.empty((d, d))
            for o in range(c * n // nchunk, (c + 1) * n // nchunk):
                i = owners[o]
                for f in range(first[o + 1] - first[o]):
                    if d == 2:
                        ang = 2.0 * math.pi * _hash01(seed, i, f + 1)
                        ca = math.cos(ang)
                        sa = math.sin(ang)
                        R[0, 0] = ca
                        R[0, 1] = -sa
                        R[1, 0] = sa
                        R[1, 1] = ca
                    else:  # uniform random rotation from a uniform unit quaternion (Shoemake)
                        u1 = _hash01(seed, i, 3 * f + 1)
                        u2 = _hash01(seed, i, 3 * f + 2)
                        u3 = _hash01(seed, i, 3 * f + 3)
                        qa = math.sqrt(1 - u1) * math.sin(2 * math.pi * u2)
                        qb = math.sqrt(1 - u1) * math.cos(2 * math.pi * u2)
                        qc = math.sqrt(u1) * math.sin(2 * math.pi * u3)
                        qw = math.sqrt(u1) * math.cos(2 * math.pi * u3)
                        quaternion_rotation(qw, qa, qb, qc, R)
                    for k in range(K):
                        for a in range(d):
                            s_ = x[i, a]
                            for b in range(d):
                                s_ += R[a, b] * pts[k, b]
                            p[a] = s_
                        j = _nb_snap(p, xc, members, start, lo, h, shape, snap_r2, nring)
                        u[k] = -1 if j == i else j
                    vs[0] = i
                    for t in range(T):
                        ok = True
                        for m in range(d):
                            j = u[faces[t, m]]
                            if j < 0:
                                ok = False
                                break
                            for m2 in range(m):
                                if vs[m2 + 1] == j:
                                    ok = False
                            vs[m + 1] = j
                        if not ok:
                            continue
                        q = _nb_simplex(x, v, vs, d, dt, Ls)
                        if q < min_q:
                            continue
                        row = (first[o] + f) * T + t
                        for m in range(d + 1):
                            S[row, m] = vs[m]
                        for m in range(d * d):
                            L[row, m] = Ls[m]
        return S, L

    @njit(cache=True)
    def _nb_csr(S, n):
        """Incidence lists: for each particle the rows of S it is a vertex of (start (n+1), rows)."""
        M, k = S.shape
        start = np.zeros(n + 1, np.int64)
        for r in range(M):
            for m in range(k):
                start[S[r, m] + 1] += 1
        for i in range(n):
            start[i + 1] += start[i]
        fill = start[:-1].copy()
        rows = np.empty(start[n], np.int64)
        for r in range(M):
            for m in range(k):
                p = S[r, m]
                rows[fill[p]] = r
                fill[p] += 1
        return start, rows

    @njit(cache=True)
    def _nb_sort_median(buf, k):
        """Median of buf[:k] (insertion sort in place; k is small)."""
        for m in range(1, k):
            t = buf[m]
            j = m - 1
            while j >= 0 and buf[j] > t:
                buf[j + 1] = buf[j]
                j -= 1
            buf[j + 1] = t
        return buf[k // 2] if k % 2 == 1 else 0.5 * (buf[k // 2 - 1] + buf[k // 2])

    @njit(cache=True)
    def _nb_network_sort(buf, k):
        """Sort buf[:k] in place, 2 <= k <= NET_MAX, with Batcher's network of k inputs (min/max compare-exchanges:
        no branch on the data, which a sort's branches mispredict on noisy values, a field's L known to rounding
        or the residuals of rattlers)."""
        for c in range(NET_START[k], NET_START[k + 1]):
            i = NETS[c, 0]
            j = NETS[c, 1]
            u = buf[i]
            w = buf[j]
            buf[i] = min(u, w)
            buf[j] = max(u, w)

    @njit(cache=True)
    def _nb_middle(buf, k):
        """The two middle values (sorted[k//2 - 1], sorted[k//2]) of the non-NaN values buf[:k], k >= 1 (both
        sorted[k//2] for odd k), buf sorted in place unless it is already: by a sorting network up to NET_MAX
        values (`_nb_network_sort`), by insertion beyond (`_nb_sort_median`). The same values either way."""
        h = k // 2
        down = 0
        for t in range(k - 1):  # already sorted (e.g. all equal: a field known exactly, a rigid region)?
            down += buf[t + 1] < buf[t]
        if down > 0:
            if k <= NET_MAX:
                _nb_network_sort(buf, k)
            else:
                _nb_sort_median(buf, k)
        return (buf[h - 1] if k % 2 == 0 else buf[h]), buf[h]

    @njit(cache=True)
    def _nb_median_of(buf, k):
        """Median of buf[:k], k >= 1 (`_nb_middle`; the value of `_nb_sort_median`)."""
        lo_v, hi_v = _nb_middle(buf, k)
        return hi_v if k % 2 == 1 else 0.5 * (lo_v + hi_v)

    @njit(cache=True, parallel=True)
    def _nb_median(L, start, rows, use, active, out):
        """Componentwise median of L over each particle's rows in `use`, into out[p] for the `active` p."""
        n = start.shape[0] - 1
        c = L.shape[1]
        kmax = 0
        for i in range(n):
            kmax = max(kmax, start[i + 1] - start[i])
        nchunk = min(n, 256)
        for ch in prange(nchunk):
            buf = np.empty((max(kmax, 1), c))
            col = np.empty(max(kmax, 1))
            for i in range(ch * n // nchunk, (ch + 1) * n // nchunk):
                if not active[i]:
                    continue
                k = 0
                for m in range(start[i], start[i + 1]):  # one gather of all components
                    r = rows[m]
                    if use[r]:
                        for a in range(c):
                            buf[k, a] = L[r, a]
                        k += 1
                if k == 0:
                    for a in range(c):
                        out[i, a] = np.nan
                    continue
                if k > NET_MAX:  # (rare) one component at a time
                    for a in range(c):
                        for t in range(k):
                            col[t] = buf[t, a]
                        out[i, a] = _nb_median_of(col, k)
                    continue
                down = 0
                for t in range(k - 1):  # all components already sorted (e.g. a field known exactly)?
                    for a in range(c):
                        down += buf[t + 1, a] < buf[t, a]
                if down > 0:  # `_nb_network_sort` of the c columns side by side
                    for q in range(NET_START[k], NET_START[k + 1]):
                        u = NETS[q, 0]
                        w = NETS[q, 1]
                        for a in range(c):
                            y0 = buf[u, a]
                            y1 = buf[w, a]
                            buf[u, a] = min(y0, y1)
                            buf[w, a] = max(y0, y1)
                h = k // 2
                for a in range(c):
                    out[i, a] = buf[h, a] if k % 2 == 1 else 0.5 * (buf[h - 1, a] + buf[h, a])
        return out

    @njit(cache=True)
    def _nb_simplex_neighbours(p, S, start, rows, use, all_rows, nb):
        """The other vertices j of p's simplices (rows in `use`, or all of p's rows if `all_rows`), into
        nb[:k] in row order, a vertex once per shared simplex; returns k."""
        k = 0
        for m in range(start[p], start[p + 1]):
            r = rows[m]
            if all_rows or use[r]:
                for u in range(S.shape[1]):
                    j = S[r, u]
                    if j != p:
                        nb[k] = j
                        k += 1
        return k

    @njit(cache=True, inline="always")
    def _nb_misfit2(x, v, Lmed, p, j, d):
        """|v_p - v_j - Lmed_j (x_p - x_j)|^2: how far p's motion is from that predicted by j's field."""
        if d == 2:  # written out (the same operations in the same order as below)
            dx0 = x[p, 0] - x[j, 0]
            dx1 = x[p, 1] - x[j, 1]
            t0 = v[p, 0] - ((v[j, 0] + Lmed[j, 0] * dx0) + Lmed[j, 1] * dx1)
            t1 = v[p, 1] - ((v[j, 1] + Lmed[j, 2] * dx0) + Lmed[j, 3] * dx1)
            return t0 * t0 + t1 * t1
        s2 = 0.0
        for a in range(d):
            pred = v[j, a]
            for b in range(d):
                pred += Lmed[j, a * d + b] * (x[p, b] - x[j, b])
            t = v[p, a] - pred
            s2 += t * t
        return s2

    @njit(cache=True, parallel=True)
    def _nb_neighbour_stat(mode, x, v, S, Lmed, vals, start, rows, use, skip, active, out):
        """One loop over each `active` particle's simplex neighbours j (`_nb_simplex_neighbours`; j whose
        Lmed_j (modes 0, 2) or vals[j] (mode 1) is NaN left out), three statistics (NaN without a neighbour):

        NB_RESIDUAL: out[p] = median_j |v_p - v_j - Lmed_j (x_p - x_j)|, p's residual (rows in `use`);
        NB_MEDIAN_OF: out[p] = median_j vals[j] (rows in `use`);
        NB_BEST: out[p] = min over the j not in `skip` of the misfit above, over all p's rows.
        The misfits are compared squared; the root is taken of the selected ones only (the same values)."""
        n = start.shape[0] - 1
        d = x.shape[1]
        kv = S.shape[1]
        kmax = 0
        for i in range(n):
            kmax = max(kmax, start[i + 1] - start[i])
        nchunk = min(n, 256)
        for ch in prange(nchunk):
            nb = np.empty(max(kmax * (kv - 1), 1), np.int64)
            buf = np.empty(max(kmax * (kv - 1), 1))
            for p in range(ch * n // nchunk, (ch + 1) * n // nchunk):
                if not active[p]:
                    continue
                k = _nb_simplex_neighbours(p, S, start, rows, use, mode == NB_BEST, nb)
                nr = 0
                if mode == NB_MEDIAN_OF:
                    for t in range(k):
                        w = vals[nb[t]]
                        if np.isfinite(w):
                            buf[nr] = w
                            nr += 1
                    out[p] = _nb_median_of(buf, nr) if nr > 0 else np.nan
                elif mode == NB_RESIDUAL:
                    last = -1
                    s2 = 0.0
                    for t in range(k):
                        j = nb[t]
                        if np.isfinite(Lmed[j, 0]):
                            if j != last:  # a fan's neighbouring triangles share a vertex: listed twice in a row
                                s2 = _nb_misfit2(x, v, Lmed, p, j, d)
                                last = j
                            buf[nr] = s2
                            nr += 1
                    if nr == 0:
                        out[p] = np.nan
                    else:  # the middle squares' roots: the roots are in the squares' order
                        lo2, hi2 = _nb_middle(buf, nr)
                        out[p] = math.sqrt(hi2) if nr % 2 == 1 else 0.5 * (math.sqrt(lo2) + math.sqrt(hi2))
                else:
                    best = np.inf
                    for t in range(k):
                        j = nb[t]
                        if skip[j] or not np.isfinite(Lmed[j, 0]):
                            continue
                        s2 = _nb_misfit2(x, v, Lmed, p, j, d)
                        if s2 < best:
                            best = s2
                    out[p] = math.sqrt(best) if best < np.inf else np.nan
        return out

    @njit(cache=True)
    def _nb_clean_rows(S, outlier):
        """True for the rows of S without an outlier vertex."""
        out = np.empty(S.shape[0], np.bool_)
        for r in range(S.shape[0]):
            ok = True
            for m in range(S.shape[1]):
                if outlier[S[r, m]]:
                    ok = False
            out[r] = ok
        return out

    @njit(cache=True)
    def _nb_expand(mask, S, start, rows):
        """The particles of `mask` and every particle that shares a simplex with one of them."""
        n = start.shape[0] - 1
        out = mask.copy()
        for p in range(n):
            if mask[p]:
                for m in range(start[p], start[p + 1]):
                    r = rows[m]
                    for u in range(S.shape[1]):
                        out[S[r, u]] = True
        return out

    @njit(cache=True, parallel=True)
    def _nb_nearest(x, want, xc, members, start, lo, h, shape, r2max, nring):
        """For each particle index in `want`: the nearest member particle within sqrt(r2max) (or -1)."""
        out = np.full(want.shape[0], -1, np.int64)
        for k in prange(want.shape[0]):
            out[k] = _nb_snap(x[want[k]], xc, members, start, lo, h, shape, r2max, nring)
        return out

    @njit(cache=True, parallel=True)
    def _nb_mean(L, start, rows, use):
        """Mean of L over the rows in `use` incident to each particle (NaN for none) and their count ((n, c),
        (n,)), from the incidence lists (rows in increasing order: the sums of a scatter over the rows)."""
        n = start.shape[0] - 1
        c = L.shape[1]
        out = np.empty((n, c))
        cnt = np.empty(n, np.int64)
        nchunk = min(n, 256)
        for ch in prange(nchunk):
            tot = np.empty(c)
            for p in range(ch * n // nchunk, (ch + 1) * n // nchunk):
                for a in range(c):
                    tot[a] = 0.0
                k = 0
                for m in range(start[p], start[p + 1]):
                    r = rows[m]
                    if use[r]:
                        k += 1
                        for a in range(c):
                            tot[a] += L[r, a]
                cnt[p] = k
                for a in range(c):
                    out[p, a] = tot[a] / k if k > 0 else np.nan
        return out, cnt

    @njit(cache=True)
    def _nb_grid(x, S, L, use, lo, h, shape):
        """Sum and count of L over the rows in `use` whose simplex contains each grid node (barycentric)."""
        d = x.shape[1]
        c = L.shape[1]
        nn = 1
        for a in range(d):
            nn *= shape[a]
        tot = np.zeros((nn, c))
        cnt = np.zeros(nn, np.int64)
        E = np.empty((d, d))
        Inv = np.empty((d, d))
        bl = np.empty(d, np.int64)
        bh = np.empty(d, np.int64)
        p = np.empty(d)
        for r in range(S.shape[0]):
            if not use[r]:
                continue
            for a in range(d):
                mn = x[S[r, 0], a]
                mx = mn
                for m in range(1, d + 1):
                    t = x[S[r, m], a]
                    mn = min(mn, t)
                    mx = max(mx, t)
                bl[a] = max(0, int(math.ceil((mn - lo[a]) / h)))
                bh[a] = min(shape[a] - 1, int(math.floor((mx - lo[a]) / h)))
            if bl[0] > bh[0] or bl[1] > bh[1] or (d == 3 and bl[2] > bh[2]):
                continue
            for k in range(d):  # columns of X are edges: E[a, k] = x_{k+1,a} - x_{0,a}
                for a in range(d):
                    E[a, k] = x[S[r, k + 1], a] - x[S[r, 0], a]
            if d == 2:
                det = E[0, 0] * E[1, 1] - E[0, 1] * E[1, 0]
                Inv[0, 0] = E[1, 1] / det
                Inv[0, 1] = -E[0, 1] / det
                Inv[1, 0] = -E[1, 0] / det
                Inv[1, 1] = E[0, 0] / det
            else:
                det = E[0, 0] * (E[1, 1] * E[2, 2] - E[1, 2] * E[2, 1]) - E[0, 1] * (E[1, 0] * E[2, 2] - E[1, 2] * E[2, 0]) \
                    + E[0, 2] * (E[1, 0] * E[2, 1] - E[1, 1] * E[2, 0])
                for a in range(3):
                    for b in range(3):
                        a1, a2 = (b + 1) % 3, (b + 2) % 3
                        b1, b2 = (a + 1) % 3, (a + 2) % 3
                        Inv[a, b] = (E[a1, b1] * E[a2, b2] - E[a1, b2] * E[a2, b1]) / det
            lo2 = bl[2] if d == 3 else 0
            hi2 = bh[2] if d == 3 else 0
            for i0 in range(bl[0], bh[0] + 1):
                for i1 in range(bl[1], bh[1] + 1):
                    for i2 in range(lo2, hi2 + 1):
                        p[0] = lo[0] + i0 * h - x[S[r, 0], 0]
                        p[1] = lo[1] + i1 * h - x[S[r, 0], 1]
                        if d == 3:
                            p[2] = lo[2] + i2 * h - x[S[r, 0], 2]
                        tot_l = 0.0
                        inside = True
                        for a in range(d):
                            lam = 0.0
                            for b in range(d):
                                lam += Inv[a, b] * p[b]
                            if lam < -1e-12:
                                inside = False
                            tot_l += lam
                        if not inside or tot_l > 1.0 + 1e-12:
                            continue
                        node = i0 + shape[0] * (i1 + shape[1] * i2)  # VTK order: x fastest
                        cnt[node] += 1
                        for a in range(c):
                            tot[node, a] += L[r, a]
        return tot, cnt


# ----------------------------------------------------------------------------- numpy versions (no numba)
def _np_rotations(rng: np.random.Generator, m: int, d: int) -> np.ndarray:
    """m uniform random rotations (m, d, d)."""
    if d == 2:
        a = rng.uniform(0, 2 * np.pi, m)
        c, s = np.cos(a), np.sin(a)
        return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    u1, u2, u3 = rng.random((3, m))
    qa, qb = np.sqrt(1 - u1) * np.sin(2 * np.pi * u2), np.sqrt(1 - u1) * np.cos(2 * np.pi * u2)
    qc, qw = np.sqrt(u1) * np.sin(2 * np.pi * u3), np.sqrt(u1) * np.cos(2 * np.pi * u3)
    return np.stack([
        np.stack([1 - 2 * (qb * qb + qc * qc), 2 * (qa * qb - qc * qw), 2 * (qa * qc + qb * qw)], -1),
        np.stack([2 * (qa * qb + qc * qw), 1 - 2 * (qa * qa + qc * qc), 2 * (qb * qc - qa * qw)], -1),
        np.stack([2 * (qa * qc - qb * qw), 2 * (qb * qc + qa * qw), 1 - 2 * (qa * qa + qb * qb)], -1)], -2)


def _np_fans(x, v, owners, elig_tree, elig_idx, pts, faces, snap_r, per_owner, min_q, dt, seed):
    """The vectorized numpy/scipy version of `_nb_fans` (its own random stream)."""
    from reftri.core.kinematics import gradient_and_quality

    d = x.shape[1]
    rng = np.random.default_rng(seed)
    kbase = int(math.floor(per_owner))
    nf = kbase + (rng.random(owners.size) < per_owner - kbase).astype(np.int64)
    who = np.repeat(owners, nf)  # one row per fan
    if who.size == 0:
        return np.empty((0, d + 1), np.int64), np.empty((0, d * d))
    R = _np_rotations(rng, who.size, d)
    ideal = x[who][:, None, :] + np.einsum("mab,kb->mka", R, pts)  # (F, K, d)
    dist, nb = elig_tree.query(ideal.reshape(-1, d), k=1, distance_upper_bound=snap_r)
    K = pts.shape[0]
    u = np.where(np.isfinite(dist), elig_idx[np.minimum(nb, elig_idx.size - 1)], -1).reshape(-1, K)
    u[u == who[:, None]] = -1
    S = np.concatenate([np.repeat(who, faces.shape[0])[:, None], u[:, faces].reshape(-1, d)], axis=1)
    srt = np.sort(S, axis=1)
    S = S[(S >= 0).all(axis=1) & (srt[:, 1:] != srt[:, :-1]).all(axis=1)]
    if S.shape[0] == 0:
        return np.empty((0, d + 1), np.int64), np.empty((0, d * d))
    L, q, _ = gradient_and_quality(x, v, S)
    good = q >= min_q
    if dt > 0 and good.any():
        E = x[S[:, 1:]] - x[S[:, :1]]
        F = v[S[:, 1:]] - v[S[:, :1]]
        for sgn in (-0.5, 0.5):
            good &= np.linalg.det(E + sgn * dt * F) > 0
    return S[good].astype(np.int64), L[good].reshape(-1, d * d)


def _np_groups(S: np.ndarray, n: int):
    """(particle of each incidence, row of each incidence) sorted by particle, and the group starts."""
    k = S.shape[1]
    p = S.ravel()
    r = np.repeat(np.arange(S.shape[0]), k)
    order = np.argsort(p, kind="stable")
    p, r = p[order], r[order]
    start = np.searchsorted(p, np.arange(n + 1))
    return p, r, start


def _np_group_median(vals: np.ndarray, p: np.ndarray, start: np.ndarray, n: int) -> np.ndarray:
    """Median of vals (P, c) within each group of the sorted group labels p (NaN for empty groups)."""
    c = vals.shape[1]
    out = np.full((n, c), np.nan)
    cnt = np.diff(start)
    for a in range(c):
        order = np.lexsort((vals[:, a], p))
        sv = vals[order, a]
        has = cnt > 0
        lo = start[:-1][has] + (cnt[has] - 1) // 2
        hi = start[:-1][has] + cnt[has] // 2
        out[has, a] = 0.5 * (sv[lo] + sv[hi])
    return out


def _np_residuals(x, v, S, Lmed, n):
    """numpy version of `_nb_neighbour_stat`'s NB_RESIDUAL and NB_MEDIAN_OF: (r_p, median of r_j over neighbours j)."""
    d = x.shape[1]
    k = S.shape[1]
    P = np.concatenate([S[:, u] for u in range(k) for w in range(k) if u != w])
    J = np.concatenate([S[:, w] for u in range(k) for w in range(k) if u != w])
    Lj = Lmed[J].reshape(-1, d, d)
    pred = v[J] + np.einsum("mab,mb->ma", Lj, x[P] - x[J])
    r = np.linalg.norm(v[P] - pred, axis=1)
    ok = np.isfinite(r)
    order = np.argsort(P[ok], kind="stable")
    pp = P[ok][order]
    start = np.searchsorted(pp, np.arange(n + 1))
    res = _np_group_median(r[ok][order][:, None], pp, start, n)[:, 0]
    rj = res[J]
    ok = np.isfinite(rj)
    order = np.argsort(P[ok], kind="stable")
    pp = P[ok][order]
    around = _np_group_median(rj[ok][order][:, None], pp, np.searchsorted(pp, np.arange(n + 1)), n)[:, 0]
    return res, around


def _residual_scales(res: np.ndarray, Lmed: np.ndarray, edge: float) -> Tuple[float, float]:
    """(the median residual over all particles, the rounding level of a linear field's residuals) of the
    robust combination's first pass."""
    finite = np.isfinite(res)
    floor = float(np.median(res[finite])) if finite.any() else 0.0
    g = np.sum(Lmed * Lmed, axis=1)
    g = float(np.sqrt(np.mean(g[np.isfinite(g)]))) if np.isfinite(g).any() else 0.0
    return floor, 1e-6 * edge * g + 1e-300


def _clean_rows(S: np.ndarray, outlier: np.ndarray, numba_ok: bool) -> np.ndarray:
    """True for the simplices (rows of S) without an outlier vertex."""
    if numba_ok and S.shape[0]:
        return _nb_clean_rows(S, outlier)
    return ~outlier[S].any(axis=1)


def _np_best_residuals(x, v, S, Lmed, outlier, n):
    """numpy version of `_nb_neighbour_stat`'s NB_BEST for the outliers."""
    d = x.shape[1]
    k = S.shape[1]
    P = np.concatenate([S[:, u] for u in range(k) for w in range(k) if u != w])
    J = np.concatenate([S[:, w] for u in range(k) for w in range(k) if u != w])
    keep = outlier[P] & ~outlier[J] & np.isfinite(Lmed[J, 0])
    P, J = P[keep], J[keep]
    pred = v[J] + np.einsum("mab,mb->ma", Lmed[J].reshape(-1, d, d), x[P] - x[J])
    best = np.full(n, np.inf)
    np.minimum.at(best, P, np.linalg.norm(v[P] - pred, axis=1))
    best[~np.isfinite(best)] = np.nan
    return best


def _np_mean(L, S, use, n):
    Sk = S[use]
    Lk = L[use]
    k = S.shape[1]
    p = Sk.ravel()
    c = L.shape[1]
    tot = np.empty((n, c))
    for a in range(c):
        tot[:, a] = np.bincount(p, weights=np.repeat(Lk[:, a], k), minlength=n)
    return tot, np.bincount(p, minlength=n)


# ----------------------------------------------------------------------------- public functions
def incident_simplices(
    x: np.ndarray,
    v: np.ndarray,
    edge: float,
    *,
    per_point: float = PER_POINT,
    exclude: Optional[np.ndarray] = None,
    min_quality: float = 0.6,
    snap_tolerance: float = SNAP_TOLERANCE,
    dt: Optional[float] = None,
    seed: int = 0,
    use_numba: Optional[bool] = None,
) -> Tuple[np.ndarray, np.ndarray]:
    """Random simplices incident to every eligible particle and their L (see the module docstring).

    Returns (S (M, d+1) particle indices, vertex 0 the owner; L (M, d, d), eq. 1).
    """
    x = np.ascontiguousarray(x, dtype=np.float64)
    v = np.ascontiguousarray(v, dtype=np.float64)
    n, d = x.shape
    if d not in (2, 3) or v.shape != x.shape:
        raise ValueError(f"positions and velocities must both have shape (N, 2) or (N, 3); got {x.shape}, {v.shape}")
    if not (np.isfinite(edge) and edge > 0):
        raise ValueError(f"edge must be positive, got {edge}")
    elig = np.ones(n, bool) if exclude is None else ~np.asarray(exclude, dtype=bool)
    elig &= np.isfinite(x).all(axis=1) & np.isfinite(v).all(axis=1)
    elig_idx = np.flatnonzero(elig)
    if elig_idx.size < d + 1:
        return np.empty((0, d + 1), np.int64), np.empty((0, d, d))
    pts, faces = _fan(d, float(edge))
    per_owner = float(per_point) / (faces.shape[0] * (d + 1))  # fans per particle
    snap_r = float(snap_tolerance) * float(edge)
    dtv = float(dt) if dt is not None else 0.0
    numba_ok = HAVE_NUMBA if use_numba is None else (bool(use_numba) and HAVE_NUMBA)
    if use_numba and not HAVE_NUMBA:
        raise RuntimeError("use_numba=True but numba is not importable (Debian: apt-get install python3-numba)")
    if numba_ok:
        lo, h, shape = _grid_geometry(x[elig_idx], elig_idx.size)
        start, members, xc = _nb_cell_list(x, elig_idx, lo, h, shape)
        nring = max(1, int(math.ceil(snap_r / h)))
        args = (xc, members, start, lo, h, shape, pts, faces, snap_r * snap_r, nring)
        S, L = _nb_fans(x, v, members, *args, per_owner, float(min_quality), dtv, int(seed) & 0x7FFFFFFF)
        keep = S[:, 0] >= 0
        S, L = S[keep], L[keep]
        # every eligible particle a vertex: a fan of its own for those no fan reached
        lonely = np.ones(n, bool)
        lonely[S.ravel()] = False
        lonely = np.flatnonzero(lonely & elig)
        if lonely.size:
            with _threads(1 if lonely.size < PARALLEL_MIN else None):
                S2, L2 = _nb_fans(x, v, lonely, *args, 1.0, float(min_quality), dtv, (int(seed) + 1) & 0x7FFFFFFF)
            keep = S2[:, 0] >= 0
            S, L = np.concatenate([S, S2[keep]]), np.concatenate([L, L2[keep]])
    else:
        from scipy.spatial import cKDTree

        tree = cKDTree(x[elig_idx])
        S, L = _np_fans(x, v, elig_idx, tree, elig_idx, pts, faces, snap_r, per_owner, float(min_quality), dtv, seed)
        lonely = np.ones(n, bool)
        lonely[S.ravel()] = False
        lonely = np.flatnonzero(lonely & elig)
        if lonely.size:
            S2, L2 = _np_fans(x, v, lonely, tree, elig_idx, pts, faces, snap_r, 1.0, float(min_quality), dtv, seed + 1)
            S, L = np.concatenate([S, S2]), np.concatenate([L, L2])
    return S, L.reshape(-1, d, d)


def combine_incident(
    x: np.ndarray,
    v: np.ndarray,
    S: np.ndarray,
    L: np.ndarray,
    edge: float,
    *,
    combine: str = "robust",
    outlier_factor: float = OUTLIER_FACTOR,
    iterations: int = 5,
    candidate_share: float = 0.01,
    fallback: bool = True,
    rescue: bool = True,
    use_numba: Optional[bool] = None,
) -> ParticleField:
    """The per-particle field from incident simplices S with gradients L (see the module docstring)."""
    if combine not in ("mean", "robust"):
        raise ValueError(f"combine must be 'mean' or 'robust', got {combine!r}")
    x = np.ascontiguousarray(x, dtype=np.float64)
    v = np.ascontiguousarray(v, dtype=np.float64)
    n, d = x.shape
    numba_ok = HAVE_NUMBA if use_numba is None else (bool(use_numba) and HAVE_NUMBA)
    Lf = np.ascontiguousarray(L.reshape(-1, d * d))
    S = np.ascontiguousarray(S, dtype=np.int64)
    outlier = np.zeros(n, bool)
    t_start = time.perf_counter()
    timings: Dict[str, float] = {}
    info: Dict[str, Any] = {"n_simplices": int(S.shape[0]), "timings": timings}
    start = rows = None
    if numba_ok and S.shape[0]:
        start, rows = _nb_csr(S, n)
    if combine == "robust" and S.shape[0]:
        if numba_ok:
            Lmed = np.full((n, d * d), np.nan)
            res = np.full(n, np.nan)
            around = np.full(n, np.nan)
            new = np.ones(n, bool)
        limit_of = np.full(n, np.nan)  # the limit each outlier exceeded when it was flagged
        for it in range(int(iterations)):
            use = _clean_rows(S, outlier, numba_ok)
            if numba_ok:  # after the first pass only for the candidates (and their neighbours' medians)
                a_res = new if it == 0 else cand
                a_med = new if it == 0 else _nb_expand(cand, S, start, rows)
                t0 = time.perf_counter()
                with _threads(1 if it > 0 and a_med.sum() < PARALLEL_MIN else None):
                    _nb_median(Lf, start, rows, use, a_med, Lmed)
                    t1 = time.perf_counter()
                    _nb_neighbour_stat(NB_RESIDUAL, x, v, S, Lmed, res, start, rows, use, outlier, a_res, res)
                    t2 = time.perf_counter()
                    if it == 0:
                        floor, tiny = _residual_scales(res, Lmed, edge)
                    # the neighbours' median residual enters only the limit, and a particle whose residual is
                    # within candidate_share of the smallest limit (around = 0) is neither an outlier nor a
                    # candidate whatever it is: only the others need it (a few percent in a clean field)
                    with np.errstate(invalid="ignore"):
                        a_nb = a_res & ~(res <= min(candidate_share, 1.0) * (outlier_factor * floor + tiny)) \
                            if outlier_factor >= 0 and candidate_share >= 0 else a_res
                    _nb_neighbour_stat(NB_MEDIAN_OF, x, v, S, Lmed, res, start, rows, use, outlier, a_nb, around)
                t3 = time.perf_counter()
                timings[f"median{it + 1}"] = t1 - t0
                timings[f"residuals{it + 1}"] = t2 - t1
                timings[f"neighbours{it + 1}"] = t3 - t2
            else:
                p, r, gstart = _np_groups(S[use], n)
                Lmed = _np_group_median(Lf[use][r], p, gstart, n)
                res, around = _np_residuals(x, v, S[use], Lmed, n)
                if it == 0:
                    floor, tiny = _residual_scales(res, Lmed, edge)
            finite = np.isfinite(res)
            with np.errstate(invalid="ignore"):
                limit = outlier_factor * (np.where(np.isfinite(around), around, 0.0) + floor) + tiny
                new = finite & (res > limit) & ~outlier
                # next pass: the particles whose residual is notable (once the new outliers are left out of
                # their neighbours' fits, a rattler next to a rattler shows)
                cand = finite & ~outlier & ~new & (res > candidate_share * limit)
            limit_of[new] = limit[new]
            outlier |= new
            info[f"n_outliers_pass{it + 1}"] = int(new.sum())
            if not new.any():
                break
        if rescue and outlier.any():
            # a particle at the sharp edge of a band moves as the field on its own side says; a rattler as none:
            # keep an outlier only if no clean neighbour's robust field (fitted without the outliers) explains it
            t0 = time.perf_counter()
            use = _clean_rows(S, outlier, numba_ok)
            best = np.full(n, np.nan)
            if numba_ok:
                a_med = _nb_expand(outlier, S, start, rows) & ~outlier
                with _threads(1 if a_med.sum() < PARALLEL_MIN else None):
                    _nb_median(Lf, start, rows, use, a_med, Lmed)
                    _nb_neighbour_stat(NB_BEST, x, v, S, Lmed, best, start, rows, use, outlier, outlier, best)
            else:
                p, r, gstart = _np_groups(S[use], n)
                Lmed = _np_group_median(Lf[use][r], p, gstart, n)
                best = _np_best_residuals(x, v, S, Lmed, outlier, n)
            with np.errstate(invalid="ignore"):
                back = outlier & (best <= limit_of)
            outlier &= ~back
            info["n_rescued"] = int(back.sum())
            timings["rescue"] = time.perf_counter() - t0
        info["n_outliers"] = int(outlier.sum())
        info["residual_median"] = floor
    t_mean = time.perf_counter()
    clean = _clean_rows(S, outlier, numba_ok) if S.shape[0] else np.zeros(0, bool)
    if numba_ok and S.shape[0]:
        Lp, cnt = _nb_mean(Lf, start, rows, clean)
        has = cnt > 0
    else:
        if S.shape[0]:
            tot, cnt = _np_mean(Lf, S, clean, n)
        else:
            tot, cnt = np.zeros((n, d * d)), np.zeros(n, np.int64)
        Lp = np.full((n, d * d), np.nan)
        has = cnt > 0
        Lp[has] = tot[has] / cnt[has, None]
    timings["mean"] = time.perf_counter() - t_mean
    t_fb = time.perf_counter()
    fb = np.zeros(n, bool)
    if fallback and has.any() and not has.all():  # the nearest particle that has a value, within one edge
        src = np.flatnonzero(has)
        mi = np.flatnonzero(~has)
        if numba_ok:
            lo, h, shape = _grid_geometry(x[src], src.size)
            cstart, members, xc = _nb_cell_list(x, src, lo, h, shape)
            with _threads(1 if mi.size < PARALLEL_MIN else None):
                near = _nb_nearest(x, mi, xc, members, cstart, lo, h, shape, float(edge) ** 2,
                                   max(1, int(math.ceil(edge / h))))
            hit = near >= 0
            Lp[mi[hit]] = Lp[near[hit]]
        else:
            from scipy.spatial import cKDTree

            dist, near = cKDTree(x[src]).query(x[mi], k=1, distance_upper_bound=edge)
            hit = np.isfinite(dist)
            Lp[mi[hit]] = Lp[src[near[hit]]]
        fb[mi[hit]] = True
    timings["fallback"] = time.perf_counter() - t_fb
    timings["combine"] = time.perf_counter() - t_start
    valid = np.isfinite(Lp).all(axis=1)
    info["n_fallback"] = int(fb.sum())
    info["n_invalid"] = int((~valid).sum())
    return ParticleField(L=Lp.reshape(n, d, d), valid=valid, count=cnt, outlier=outlier, fallback=fb,
                         simplices=S, simplex_L=L.reshape(-1, d, d), clean=clean, edge=float(edge), info=info)


def particle_field(
    x: np.ndarray,
    v: np.ndarray,
    edge: float,
    *,
    per_point: float = PER_POINT,
    exclude: Optional[np.ndarray] = None,
    combine: str = "robust",
    outlier_factor: float = OUTLIER_FACTOR,
    min_quality: float = 0.6,
    snap_tolerance: float = SNAP_TOLERANCE,
    dt: Optional[float] = None,
    seed: int = 0,
    fallback: bool = True,
    rescue: bool = True,
    use_numba: Optional[bool] = None,
) -> ParticleField:
    """L, D, W at every particle from ~`per_point` random simplices of edge `edge` incident to it.

    x, v : (N, d) positions and velocities (or the midpoint and (x1 - x0)/dt of two frames, with `dt`
    given so that simplices that turn inside out are drawn again). exclude : (N,) particles that may not
    be vertices (rattlers from contact data); they still get a value (fallback). See the module docstring.
    """
    t_start = time.perf_counter()
    x = np.ascontiguousarray(x, dtype=np.float64)
    v = np.ascontiguousarray(v, dtype=np.float64)
    numba_ok = HAVE_NUMBA if use_numba is None else (bool(use_numba) and HAVE_NUMBA)
    perm = None
    if numba_ok and x.ndim == 2 and x.shape[0] > 1 and np.isfinite(x).all():
        # work in spatial (cell) order whatever the given order: neighbours sit close in memory
        lo, h, shape = _grid_geometry(x, x.shape[0])
        perm = _nb_cell_list(x, np.arange(x.shape[0]), lo, h, shape)[1]
        x, v = x[perm], v[perm]
        if exclude is not None:
            exclude = np.asarray(exclude, dtype=bool)[perm]
    t0 = time.perf_counter()
    with _threads(1 if x.shape[0] < PARALLEL_MIN else None):
        S, L = incident_simplices(x, v, edge, per_point=per_point, exclude=exclude, min_quality=min_quality,
                                  snap_tolerance=snap_tolerance, dt=dt, seed=seed, use_numba=use_numba)
        t1 = time.perf_counter()
        pf = combine_incident(x, v, S, L, edge, combine=combine, outlier_factor=outlier_factor, fallback=fallback,
                              rescue=rescue, use_numba=use_numba)
    pf.info["timings"]["order"] = t0 - t_start
    pf.info["timings"]["simplices"] = t1 - t0
    if perm is not None:  # back to the given order
        for name in ("L", "valid", "count", "outlier", "fallback"):
            a = getattr(pf, name)
            back = np.empty_like(a)
            back[perm] = a
            setattr(pf, name, back)
        pf.simplices = perm[pf.simplices]
    return pf


def warm_up(d: int = 2) -> None:
    """Compile (or load from numba's on-disk cache) every kernel for d dimensions on a tiny example, so that a
    timed or memory-traced first call does not include the compilation (tens of seconds the first time)."""
    if not HAVE_NUMBA:
        return
    rng = np.random.default_rng(0)
    x = rng.random((400, d)) * 400 ** (1.0 / d)
    v = x @ np.eye(d)[::-1]
    v[:5] += 10.0
    pf = particle_field(x, v, 2.0, dt=1e-3, exclude=np.arange(400) < 3)
    grid_field(x, pf, 1.0)


@dataclass
class GridField:
    """A field on a regular grid (VTK image data): node (i, j, k) at origin + (i, j, k) * spacing.

    L : (nx*ny*nz, d, d) in VTK order (x fastest), NaN where no simplex contains the node; count : simplices
    per node; shape : (nx, ny, nz) (nz = 1 in 2D); origin : (3,); spacing : float.
    """

    L: np.ndarray
    count: np.ndarray
    shape: Tuple[int, int, int]
    origin: np.ndarray
    spacing: float

    def point_data(self) -> Dict[str, np.ndarray]:
        from reftri.core.kinematics import shear_flow

        L = self.L
        out = {"L": L, "D": 0.5 * (L + np.swapaxes(L, 1, 2)), "W": 0.5 * (L - np.swapaxes(L, 1, 2)),
               "tr_L": np.trace(L, axis1=1, axis2=2)}
        sf = shear_flow(L)
        out["gdot_max"] = sf[0]
        if L.shape[-1] == 2:
            out["theta_deg"] = np.degrees(sf[1])
        out["count"] = self.count.astype(np.int32)
        return out


def grid_field(x: np.ndarray, pf: ParticleField, spacing: float, *, use_numba: Optional[bool] = None) -> GridField:
    """The mean of L over the clean simplices of `pf` that contain each node of a regular grid of `spacing`
    over the particles' bounding box (see the module docstring)."""
    x = np.ascontiguousarray(x, dtype=np.float64)
    n, d = x.shape
    if not (np.isfinite(spacing) and spacing > 0):
        raise ValueError(f"grid spacing must be positive, got {spacing}")
    lo = x.min(axis=0)
    span = x.max(axis=0) - lo
    shape = (np.floor(span / spacing + 1e-9).astype(np.int64) + 1)
    if np.prod(shape) > 5e7:
        raise ValueError(f"a grid of spacing {spacing:g} over this specimen has {int(np.prod(shape))} nodes; "
                         "choose a coarser spacing")
    S = pf.simplices
    Lf = np.ascontiguousarray(pf.simplex_L.reshape(-1, d * d))
    tot, cnt = raster_simplices(x, S, Lf, pf.clean, lo, spacing, shape, use_numba=use_numba)
    L = np.full_like(tot, np.nan)
    has = cnt > 0
    L[has] = tot[has] / cnt[has, None]
    shape3 = tuple(int(s) for s in shape) + ((1,) if d == 2 else ())
    origin = np.zeros(3)
    origin[:d] = lo
    return GridField(L=L.reshape(-1, d, d), count=cnt, shape=shape3, origin=origin, spacing=float(spacing))


def raster_simplices(x: np.ndarray, S: np.ndarray, L: np.ndarray, use: np.ndarray, lo: np.ndarray, spacing: float,
                     shape: np.ndarray, *, use_numba: Optional[bool] = None) -> Tuple[np.ndarray, np.ndarray]:
    """Sum of L (M, d, d) over the simplices S (M, d+1) in `use` that contain each node lo + i * spacing of a grid
    of `shape` (barycentric test; a node on a shared face counts for each), and their count: ((nodes, d*d),
    (nodes,)), nodes in VTK order (x fastest). The kernel of `grid_field`."""
    x = np.ascontiguousarray(x, dtype=np.float64)
    d = x.shape[1]
    S = np.ascontiguousarray(S, dtype=np.int64)
    Lf = np.ascontiguousarray(np.asarray(L, dtype=np.float64).reshape(-1, d * d))
    use = np.ascontiguousarray(use, dtype=bool)
    shape = np.asarray(shape, dtype=np.int64)
    lo = np.asarray(lo, dtype=np.float64)
    if (HAVE_NUMBA if use_numba is None else (bool(use_numba) and HAVE_NUMBA)):
        return _nb_grid(x, S, Lf, use, lo, float(spacing), shape)
    return _np_grid(x, S[use], Lf[use], lo, float(spacing), shape)


def _np_grid(x, S, Lf, lo, h, shape):
    """numpy version of `_nb_grid`: nodes of each simplex's bounding box, barycentric test (vectorized)."""
    d = x.shape[1]
    nn = int(np.prod(shape))
    tot = np.zeros((nn, Lf.shape[1]))
    cnt = np.zeros(nn, np.int64)
    if S.shape[0] == 0:
        return tot, cnt
    xs = x[S]
    bl = np.maximum(0, np.ceil((xs.min(axis=1) - lo) / h)).astype(np.int64)
    bh = np.minimum(shape - 1, np.floor((xs.max(axis=1) - lo) / h)).astype(np.int64)
    ext = np.maximum(bh - bl + 1, 0)
    k = ext.prod(axis=1)
    r = np.repeat(np.arange(S.shape[0]), k)
    local = np.arange(k.sum()) - np.repeat(np.cumsum(k) - k, k)
    idx = np.empty((r.size, d), np.int64)
    for a in range(d):
        stride = np.prod(ext[r, a + 1:], axis=1) if a + 1 < d else np.ones(r.size, np.int64)
        idx[:, a] = bl[r, a] + (local // stride) % ext[r, a]
    p = lo + idx * h - xs[r, 0]
    E = np.swapaxes(xs[:, 1:] - xs[:, :1], 1, 2)
    inv = np.linalg.inv(E)
    lam = np.einsum("mab,mb->ma", inv[r], p)
    inside = (lam >= -1e-12).all(axis=1) & (lam.sum(axis=1) <= 1 + 1e-12)
    node = idx[:, 0] + shape[0] * (idx[:, 1] + (shape[1] * idx[:, 2] if d == 3 else 0))
    node, r = node[inside], r[inside]
    cnt += np.bincount(node, minlength=nn)
    for a in range(Lf.shape[1]):
        tot[:, a] = np.bincount(node, weights=Lf[r, a], minlength=nn)
    return tot, cnt
