"""Periodic cells (issue 16 item 5) on synthetic fields with known answers: simplices joining periodic images,
orthogonal and tilted cells, 2D and 3D, rate='velocity' and rate='increment', and the periodic tiling."""
import numpy as np
import pytest

from reftri.core.cell import PeriodicCell
from reftri.core.frame import Frame
from reftri.core.kinematics import velocity_gradient
from reftri.core.periodic import (extend_points, periodic_tiling, sample_periodic_simplices,
                                  tiling_mean_gradient)
from reftri.core.tracker import Tracker, TrackerConfig

CELLS = {
    "orthogonal3d": np.diag([10.0, 8.0, 9.0]),
    "tilted3d": np.array([[10.0, 3.0, 1.5], [0.0, 8.0, -2.0], [0.0, 0.0, 9.0]]),
    "orthogonal2d": np.diag([12.0, 9.0]),
    "tilted2d": np.array([[12.0, -4.0], [0.0, 9.0]]),
}


def _gradient(d):
    L = np.zeros((d, d))
    L[0, 1] = 6.0
    L[1, 0] = -0.5
    L[d - 1, d - 1] = 0.3
    return L


def _scene(H, n, seed, jitter=0.0):
    """Particles on a jittered lattice of the cell, unwrapped by random whole cell vectors (as YADE keeps
    state.pos), and the homogeneous velocity of their unwrapped positions."""
    rng = np.random.default_rng(seed)
    d = H.shape[0]
    m = int(round(n ** (1.0 / d)))
    g = np.stack(np.meshgrid(*[np.arange(m)] * d, indexing="ij"), -1).reshape(-1, d)
    f = (g + 0.5 + jitter * rng.uniform(-0.5, 0.5, g.shape)) / m
    origin = rng.normal(size=d)
    x = origin + f @ H.T + rng.integers(-2, 3, f.shape) @ H.T
    L = _gradient(d)
    cell = PeriodicCell(H, origin, np.ones(d, bool), L @ H)
    return x, x @ L.T, cell, L, H[0, 0] / m


@pytest.mark.parametrize("name", sorted(CELLS))
def test_simplices_join_images_and_cover_the_cell(name):
    H = CELLS[name]
    d = H.shape[0]
    x, v, cell, L, spacing = _scene(H, 1000 if d == 3 else 900, seed=1, jitter=0.6)
    rows, shifts = sample_periodic_simplices(x, np.full(len(x), 0.4 * spacing), cell, 2.5 * spacing, 2000, seed=2)
    assert rows.shape == (2000, d + 1) and shifts.shape == (2000, d + 1, d)
    e = extend_points(x, v, rows, shifts, cell.matrix, cell.rate)
    P = e.points[e.simplices]
    # minimum image: every edge about the requested one, never across the cell
    edges = np.linalg.norm(P[:, :, None] - P[:, None], axis=-1).max(axis=(1, 2))
    assert edges.max() < 2.5 * spacing * 1.7
    # the homogeneous field is recovered by every simplex, those across a face included
    Ls = velocity_gradient(e.points, e.velocities, e.simplices)
    ok = np.isfinite(Ls).all(axis=(1, 2))
    assert ok.mean() > 0.99
    assert np.abs(Ls[ok] - L).max() < 1e-9 * np.abs(L).max()
    # centroids in the primary cell, spread evenly: the emptiest tenth along each axis is not empty
    f = cell.fractional(P.mean(axis=1))
    assert f.min() >= 0.0 and f.max() < 1.0
    for a in range(d):
        h = np.histogram(f[:, a], bins=10, range=(0, 1))[0]
        assert h.min() > 0.6 * h.mean(), (a, h)
    # many simplices do join images (wrapped positions differ from the vertices' positions)
    wrapped = cell.wrap(x)[0]
    across = ~np.all(np.isclose(wrapped[rows], P), axis=(1, 2))
    assert across.mean() > 0.1
    # no physical simplex twice (a translate by a cell vector is the same simplex): vertices sorted by
    # particle, positions relative to the first vertex
    order = np.argsort(rows, axis=1)
    Ps = np.take_along_axis(P, order[..., None], axis=1)
    key = np.concatenate([np.take_along_axis(rows, order, axis=1),
                          np.round((Ps - Ps[:, :1]).reshape(len(P), -1), 6)], axis=1)
    assert len(np.unique(key, axis=0)) == len(rows)


@pytest.mark.parametrize("name", sorted(CELLS))
def test_periodic_tiling_volume_mean_is_exact(name):
    H = CELLS[name]
    d = H.shape[0]
    x, v, cell, L, _ = _scene(H, 800 if d == 3 else 600, seed=3, jitter=0.9)
    rows, shifts = periodic_tiling(x, cell)
    e = extend_points(x, v, rows, shifts, cell.matrix, cell.rate)
    P = e.points[e.simplices]
    vol = np.linalg.det(P[:, 1:] - P[:, :1]) / (2.0 if d == 2 else 6.0)
    assert vol.min() > 0
    assert abs(vol.sum() / cell.volume - 1.0) < 1e-12
    Lm, V = tiling_mean_gradient(x, v, cell)
    assert abs(V / cell.volume - 1.0) < 1e-12
    assert np.abs(Lm - L).max() < 1e-12 * np.abs(L).max() * 100
    # a non-affine field: the tiling mean is the cell's boundary integral, which for a periodic field
    # v = L x + periodic fluctuation is L again (the fluctuation's gradient integrates to zero)
    rng = np.random.default_rng(4)
    v2 = v + rng.normal(scale=0.5, size=v.shape)
    Lm2, _ = tiling_mean_gradient(x, v2, cell)
    assert np.abs(Lm2 - L).max() < 1e-10 * np.abs(L).max()


def _frame(x, v, cell, t=0.0, step=0):
    return Frame(np.arange(len(x)), x, v, np.full(len(x), 0.45), time=t, step=step, cell=cell,
                 extra={"coordination": np.full(len(x), 6)})


@pytest.mark.parametrize("name", ["tilted3d", "tilted2d"])
def test_tracker_velocity_rate_periodic_shear(name):
    H = CELLS[name]
    d = H.shape[0]
    x, v, cell, L, spacing = _scene(H, 1000 if d == 3 else 900, seed=5, jitter=0.6)
    tr = Tracker(TrackerConfig(count=1500, edge_length=2.5 * spacing, seed=1, quantities=("L12", "L21")))
    r = tr.step(_frame(x, v, cell))
    assert r.n_primary == len(x) and r.points.shape[0] > len(x)
    assert np.array_equal(r.point_ids[r.n_primary:], r.point_ids[r.image_of])
    ok = r.fields.valid
    assert np.abs(r.fields.L[ok] - L).max() < 1e-9 * 6
    s = r.statistics["all"].plain["L12"]
    assert abs(s.mean - 6.0) < 1e-9


@pytest.mark.parametrize("flip", [False, True])
@pytest.mark.parametrize("wrapped", [False, True])
@pytest.mark.parametrize("mode", ["resample", "persistent"])
def test_tracker_increment_rate_periodic_shear(wrapped, mode, flip):
    """Two frames of a homogeneous shear of a tilted cell; positions unwrapped (YADE, LIGGGHTS with image
    flags) or wrapped into the cell at each frame; with `flip` the last frame's box is given in another basis
    of the same lattice (b - a: LAMMPS flips a box tilted past half a side): the central difference gives
    L0 (I + L0 dt/2)^-1."""
    H0 = CELLS["tilted3d"]
    x0, _, cell0, L, spacing = _scene(H0, 1000, seed=6, jitter=0.6)
    dt = 0.01
    F = np.eye(3) + dt * L
    cells, xs = [cell0], [x0]
    for k in (1, 2):
        Fk = np.linalg.matrix_power(F, k)
        cells.append(PeriodicCell(Fk @ H0, Fk @ cell0.origin, cell0.periodic))
        xs.append(xs[0] @ Fk.T + k * dt * np.array([60.0, -40.0, 30.0]))  # and a drift: faces are crossed
    cells[0] = PeriodicCell(H0, cell0.origin, cell0.periodic)
    if flip:
        U = np.array([[1, -1, 0], [0, 1, 0], [0, 0, 1]])
        cells[2] = PeriodicCell(cells[2].matrix @ U, cells[2].origin, cells[2].periodic)
    if wrapped:
        images = [c.wrap(xk)[1] for c, xk in zip(cells, xs)]
        xs = [c.wrap(xk)[0] for c, xk in zip(cells, xs)]
        assert (images[1] != images[0]).any(axis=1).sum() > 10  # particles did cross the faces
    tr = Tracker(TrackerConfig(count=800, edge_length=2.5 * spacing, seed=1, rate="increment", mode=mode,
                               quantities=("L12",)))
    assert tr.step(_frame(xs[0], None, cells[0], 0.0, 0)) is None
    expect = L @ np.linalg.inv(np.eye(3) + 0.5 * dt * L)
    for k in (1, 2):
        r = tr.step(_frame(xs[k], None, cells[k], k * dt, k))
        ok = r.fields.valid
        assert ok.mean() > 0.99
        assert np.abs(r.fields.L[ok] - expect).max() < 1e-7 * 6



def test_open_axis_has_no_images():
    """A cell periodic in x only: no simplex reaches across y (an open axis), x is crossed."""
    H = np.diag([10.0, 8.0])
    rng = np.random.default_rng(7)
    x = rng.random((600, 2)) * [10.0, 8.0]
    cell = PeriodicCell(H, np.zeros(2), [True, False])
    rows, shifts = sample_periodic_simplices(x, np.full(600, 0.2), cell, 1.2, 500, seed=1)
    assert len(rows)
    assert not shifts[..., 1].any()
    assert shifts[..., 0].any()


def test_a_cell_sheared_far_is_reduced():
    """A cell tilted by several sides (YADE's velGrad keeps tilting hSize) has the same lattice as a reduced
    one: the simplices are those of the reduced cell, the field still exact, the shifts in the given basis."""
    H = np.array([[10.0, 37.0, 0.0], [0.0, 9.0, 0.0], [0.0, 0.0, 9.5]])
    x, v, cell, L, spacing = _scene(H, 1000, seed=8, jitter=0.6)
    red, U = cell.reduced()
    assert abs(abs(np.linalg.det(U)) - 1) < 1e-12 and abs(red.matrix[0, 1]) <= 0.5 * 10.0 + 1e-9
    assert np.allclose(red.matrix, cell.matrix @ U)
    rows, shifts = sample_periodic_simplices(x, np.full(len(x), 0.4 * spacing), cell, 2.5 * spacing, 1500, seed=2)
    assert len(rows) == 1500
    e = extend_points(x, v, rows, shifts, cell.matrix, cell.rate)
    Ls = velocity_gradient(e.points, e.velocities, e.simplices)
    ok = np.isfinite(Ls).all(axis=(1, 2))
    assert ok.mean() > 0.99 and np.abs(Ls[ok] - L).max() < 1e-9 * 6
    P = e.points[e.simplices]
    assert np.linalg.norm(P - P.mean(axis=1, keepdims=True), axis=-1).max() < 2.5 * spacing
    Lm, V = tiling_mean_gradient(x, v, cell)
    assert abs(V / cell.volume - 1) < 1e-12 and np.abs(Lm - L).max() < 1e-10


def test_tracker_delaunay_sampling_tiles_the_periodic_cell():
    """sampling='delaunay' in a periodic cell: the periodic tiling, which covers the cell once; its simplices
    read the homogeneous field exactly (slivers are flagged, not averaged in)."""
    H = CELLS["tilted3d"]
    x, v, cell, L, spacing = _scene(H, 1000, seed=9, jitter=0.6)
    tr = Tracker(TrackerConfig(sampling="delaunay", seed=1, quantities=("L12",)))
    r = tr.step(_frame(x, v, cell))
    P = r.points[r.simplices]
    vol = np.linalg.det(P[:, 1:] - P[:, :1]) / 6.0
    assert vol.min() > 0 and abs(vol.sum() / cell.volume - 1) < 1e-12
    ok = r.fields.valid
    assert ok.mean() > 0.9 and np.abs(r.fields.L[ok] - L).max() < 1e-8 * 6
