"""The particle-block standard error (stats.particle_block_sem) on small cases with known answers.

- its pieces: shape gradients give L exactly, the smooth field is exact for an affine field;
- independent data (simplices sharing no particle, independent non-affine noise): it is the plain standard error,
  and both are the Monte Carlo spread of the mean;
- strongly correlated data (heavily overlapping simplices on a field whose non-affine part is correlated over
  more than an edge): the plain standard error is several times too small; the particle-block one is close to
  the Monte Carlo spread;
- the Tracker writes it as the *_block_* columns for the quantities linear in L, none for gdot_max.
"""
from __future__ import annotations

import numpy as np
import pytest

from reftri.core.config import TrackerConfig
from reftri.core.frame import Frame
from reftri.core.region_stats import linear_component
from reftri.core.regions import Box
from reftri.core.sampling import sample_simplices
from reftri.core.stats import ParticleBlocks, local_affine_field, particle_block_sem, shape_gradients
from reftri.core.tracker import Tracker
from reftri.io import schema


def jittered(rng, d, n_side):
    g = np.stack(np.meshgrid(*[np.arange(n_side)] * d, indexing="ij"), -1).reshape(-1, d).astype(float)
    return g + rng.uniform(-0.2, 0.2, g.shape)


@pytest.mark.parametrize("d", [2, 3])
def test_shape_gradients_and_smooth_field_are_exact_for_affine_motion(d):
    rng = np.random.default_rng(1)
    x = jittered(rng, d, 12 if d == 3 else 30)
    L0 = rng.normal(size=(d, d))
    v = x @ L0.T + rng.normal(size=d)
    s = sample_simplices(x, np.full(len(x), 0.4), 4.0, 500, seed=2)
    G = shape_gradients(x, s)
    L = np.einsum("mki,mkj->mij", v[s], G)
    np.testing.assert_allclose(L, np.broadcast_to(L0, L.shape), atol=1e-10)
    np.testing.assert_allclose(local_affine_field(x, v, 3.0), v, atol=1e-9)
    flat = np.array([[0, 1, 2] + ([3] if d == 3 else [])])
    xf = np.zeros((d + 1, d))
    xf[1, 0], xf[2, 0] = 1.0, 2.0  # collinear vertices: degenerate
    assert np.isnan(shape_gradients(xf, flat)).all()


def disjoint_triangles(rng, m, edge=1.0, spacing=3.0):
    """m equilateral triangles of random orientation on a grid of spacing 3 edges: no shared particle."""
    side = int(np.ceil(np.sqrt(m)))
    c = np.stack(np.meshgrid(np.arange(side), np.arange(side), indexing="ij"), -1).reshape(-1, 2)[:m] * spacing
    ang = rng.uniform(0, 2 * np.pi, m)[:, None] + np.array([0.0, 2 * np.pi / 3, 4 * np.pi / 3])
    r = edge / np.sqrt(3)
    x = (c[:, None, :] + r * np.stack([np.cos(ang), np.sin(ang)], -1)).reshape(-1, 2)
    return x, np.arange(3 * m).reshape(m, 3)


def test_on_independent_data_it_is_the_plain_standard_error():
    rng = np.random.default_rng(3)
    x, s = disjoint_triangles(rng, 400)
    L0 = np.array([[0.0, 1.0], [0.0, 0.0]])
    A = linear_component("L12", 2)
    means, plain, block = [], [], []
    G = shape_gradients(x, s)
    for k in range(300):
        v = x @ L0.T + 0.3 * rng.normal(size=x.shape)
        q = np.einsum("mk,mk->m", v[s][:, :, 0], G[:, :, 1])  # L12 = dv_x/dy
        means.append(q.mean())
        plain.append(q.std(ddof=1) / np.sqrt(q.size))
        # blocks of 3 edges: each holds one triangle's particles
        e = particle_block_sem(x, v, s, np.full(len(s), 1.0 / len(s)), A, cell=15.0, block=3.0, gradients=G)
        block.append(e.sem)
    plain, block = np.asarray(plain), np.asarray(block)
    assert np.median(block / plain) == pytest.approx(1.0, abs=0.05)
    mc = np.std(means, ddof=1)  # the spread of the mean over the noise: what a standard error must estimate
    assert np.mean(plain) == pytest.approx(mc, rel=0.15)
    assert np.mean(block) == pytest.approx(mc, rel=0.15)


def smooth_noise(rng, x, xi, amp, k=200):
    w = rng.normal(scale=1.0 / xi, size=(k, x.shape[1]))
    ph = rng.uniform(0, 2 * np.pi, k)
    a = rng.normal(size=(k, x.shape[1]))
    return amp * np.sqrt(2.0 / k) * np.cos(x @ w.T + ph) @ a


def test_on_strongly_correlated_data_it_is_larger_and_right():
    """3D, non-affine motion correlated over a particle spacing, each particle the vertex of about 12 tetrahedra.

    The known answer of a realization is the material's own mean, the exact piecewise-linear field of a
    Delaunay tiling of all centres."""
    from reftri.analysis.validation3d import integrated_gradient
    from reftri.core.tiling import material_tiling_simplices, tiling_measure

    rng = np.random.default_rng(4)
    x = jittered(rng, 3, 12)
    edge = 4.0
    s = sample_simplices(x, np.full(len(x), 0.4), edge, 3 * len(x), seed=5)
    G = shape_gradients(x, s)
    tiles = material_tiling_simplices(x, np.full(len(x), 0.4))
    vol = tiling_measure(x, tiles)[1]
    A = linear_component("D11", 3)
    a = np.full(len(s), 1.0 / len(s))
    err, plain, block = [], [], []
    for k in range(60):
        v = smooth_noise(rng, x, 0.25 * edge, 1.0)
        q = np.einsum("mk,mk->m", v[s][:, :, 0], G[:, :, 0])
        err.append(q.mean() - integrated_gradient(x, v, tiles)[:, 0, 0].sum() / vol.sum())
        plain.append(q.std(ddof=1) / np.sqrt(q.size))
        block.append(particle_block_sem(x, v, s, a, A, cell=edge, gradients=G).sem)
    rms = np.sqrt(np.mean(np.square(err)))  # what a standard error must estimate
    assert np.mean(plain) < 0.4 * rms  # the plain error is several times too small
    assert np.mean(block) > 2.5 * np.mean(plain)
    assert 0.8 * rms < np.mean(block) < 1.6 * rms  # the particle-block one is about right


def test_sem_columns_equal_one_by_one_and_strata_add_the_placement_variance():
    rng = np.random.default_rng(6)
    x = jittered(rng, 3, 10)
    v = x @ rng.normal(size=(3, 3)).T + 0.2 * rng.normal(size=x.shape)
    v[:, 0] += 0.3 * np.sin(x[:, 1])  # a smooth non-linear part: simplices in different places differ
    s = sample_simplices(x, np.full(len(x), 0.4), 3.0, 800, seed=7)
    pb = ParticleBlocks(x, v, s, cell=3.0)
    comps = np.stack([linear_component(q, 3) for q in ("D11", "D22", "L12", "W12", "tr_L")])
    rows = np.arange(len(s))
    a = np.full(len(s), 1.0 / len(s))
    strata = (x[s].mean(axis=1)[:, 1] // 3.0).astype(int)
    many = pb.sem_columns(rows, a, comps, strata)
    for A, e in zip(comps, many):
        one = pb.sem(rows, a, A, strata)
        assert one.sem == pytest.approx(e.sem, rel=1e-12)
        assert one.sem == pytest.approx(np.hypot(one.noise_sem, one.trend_sem), rel=1e-12)
    assert many[2].trend_sem > 0  # L12 varies along y: where the simplices sit matters


def test_tracker_writes_block_columns_for_linear_quantities_only():
    rng = np.random.default_rng(8)
    x = jittered(rng, 2, 30) * 0.01
    L0 = np.array([[0.1, 0.3], [0.0, -0.2]])
    v = x @ L0.T + 1e-4 * rng.normal(size=x.shape)
    frame = Frame(np.arange(len(x)), x, v, np.full(len(x), 0.004))
    tr = Tracker(TrackerConfig(edge_length=0.04, count=800, seed=1, regions={"middle": Box((0.07, 0.0), (0.22, 0.3))}))
    res = tr.step(frame)
    row = schema.stats_row(res)
    for region in ("all", "middle"):
        for q in ("D11", "D22", "D12", "W12", "tr_L"):
            for est in ("plain", "area"):
                lo, hi = (row[schema.stat_column(region, q, k, est)] for k in ("block_ci_lo", "block_ci_hi"))
                mean = row[schema.stat_column(region, q, "mean", est)]
                assert lo < mean < hi
                assert row[schema.stat_column(region, q, "block_sem", est)] > 0
        assert schema.stat_column(region, "gdot_max", "block_sem") not in row
    p = schema.parse_stat_column("middle_D22_area_block_ci_lo")
    assert (p.region, p.quantity, p.estimator, p.stat) == ("middle", "D22", "area", "block_ci_lo")
    # the affine part is exact: the means hold L0 well inside their intervals
    assert abs(row["all_D22_area_mean"] - L0[1, 1]) < row["all_D22_area_block_ci_hi"] - row["all_D22_area_mean"]


def test_block_sem_off_leaves_out_only_the_block_columns():
    rng = np.random.default_rng(9)
    x = jittered(rng, 2, 30) * 0.01
    v = x @ np.array([[0.1, 0.3], [0.0, -0.2]]).T + 1e-4 * rng.normal(size=x.shape)
    frame = Frame(np.arange(len(x)), x, v, np.full(len(x), 0.004))
    rows = {}
    for mode in ("particles", "off"):
        tr = Tracker(TrackerConfig(edge_length=0.04, count=800, seed=1, block_sem=mode))
        rows[mode] = schema.stats_row(tr.step(frame))
    on, off = rows["particles"], rows["off"]
    block = {c for c in on if (p := schema.parse_stat_column(c)) is not None and p.stat.startswith("block_")}
    assert schema.stat_column("all", "D22", "block_sem") in block and schema.stat_column("all", "D22", "block_sem",
                                                                                        "area") in block
    assert set(on) - set(off) == block and set(off) <= set(on)
    for c in off:  # everything else is the same number
        assert off[c] == on[c] or (off[c] != off[c] and on[c] != on[c]), c
    with pytest.raises(ValueError, match="block_sem"):
        TrackerConfig(block_sem="none")


def test_a_3d_run_summarizes_every_principal_rate_by_default():
    rng = np.random.default_rng(10)
    x = jittered(rng, 3, 11) * 0.01
    L0 = np.diag([0.1, -0.3, 0.15])
    frame = Frame(np.arange(len(x)), x, x @ L0.T, np.full(len(x), 0.004))
    row = schema.stats_row(Tracker(TrackerConfig(edge_length=0.04, count=400, seed=1)).step(frame))
    cols = list(row)
    assert {"D11", "D22", "D33"} <= set(schema.stats_quantities(cols))
    for k, q in enumerate(("D11", "D22", "D33")):
        assert row[schema.stat_column("all", q, "mean")] == pytest.approx(L0[k, k], rel=1e-9)
        assert schema.stat_column("all", q, "block_sem", "area") in row
    # an explicit choice is kept as given; a 2D run's default has no D33
    row = schema.stats_row(Tracker(TrackerConfig(edge_length=0.04, count=400, seed=1,
                                                 quantities=("D22",))).step(frame))
    assert schema.stats_quantities(list(row)) == ["D22"]
    x2 = jittered(rng, 2, 20) * 0.01
    f2 = Frame(np.arange(len(x2)), x2, x2 @ L0[:2, :2].T, np.full(len(x2), 0.004))
    assert "D33" not in schema.stats_quantities(list(schema.stats_row(Tracker(TrackerConfig(
        edge_length=0.04, count=300, seed=1)).step(f2))))


@pytest.mark.parametrize("d", [2, 3])
def test_compiled_and_array_code_give_the_same_errors(d):
    from reftri.core.neighbours import numba_kernels

    if numba_kernels() is None:
        pytest.skip("numba not importable (or REFTRI_NO_NUMBA set): only the array code runs")
    rng = np.random.default_rng(11)
    x = jittered(rng, d, 10 if d == 3 else 30)
    v = x @ rng.normal(size=(d, d)).T + 0.1 * rng.normal(size=x.shape)
    s = sample_simplices(x, np.full(len(x), 0.4), 3.0, 900, seed=3)
    s[5] = s[4]
    s[5, 1] = s[5, 0]  # a degenerate one: weight 0 either way
    A = np.stack([linear_component(q, d) for q in ("D11", "D22", "D12", "W12", "tr_L")])
    rows = np.arange(len(s))
    a = rng.uniform(0.5, 1.5, len(s))
    strata = rng.integers(0, 7, len(s))
    got = {}
    for compiled in (True, False):
        pb = ParticleBlocks(x, v, s, cell=3.0, use_numba=compiled)
        assert (pb._k is not None) == compiled
        got[compiled] = [(e.sem, e.n_blocks, e.noise_sem, e.trend_sem) for st in (None, strata)
                         for e in pb.sem_columns(rows, a, A, st)]
    np.testing.assert_allclose(np.array(got[True]), np.array(got[False]), rtol=1e-12)


@pytest.mark.parametrize("d", [2, 3])
def test_compiled_and_array_smooth_fields_agree(d):
    from reftri.core.neighbours import numba_kernels

    if numba_kernels() is None:
        pytest.skip("numba not importable (or REFTRI_NO_NUMBA set): only the array code runs")
    rng = np.random.default_rng(12)
    x = jittered(rng, d, 12 if d == 3 else 40)  # > 1000 particles: one far away is beyond the 0.999 quantile
    v = np.sin(x) + 0.05 * rng.normal(size=x.shape)
    for cell, far in ((2.5, False), (3.7, False), (2.5, True)):
        y = x.copy()
        if far:
            y[0] = 1e9  # the grid spans where the particles are (issue #13)
        a = local_affine_field(y, v, cell, use_numba=True)
        b = local_affine_field(y, v, cell, use_numba=False)
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12 * np.abs(b).max())


@pytest.mark.parametrize("d", [2, 3])
def test_field_at_a_few_particles_is_the_field_there(d):
    """The compiled field at some particles fits only the cells their blend reads, from the particles of the cells
    around those: the values are the full field's, to the last bit, however few the particles (a few simplices
    in a large scene: most cells are skipped) and wherever they sit (edges of the grid, a stray particle)."""
    from reftri.core.neighbours import numba_kernels

    if numba_kernels() is None:
        pytest.skip("numba not importable (or REFTRI_NO_NUMBA set): only the array code runs")
    rng = np.random.default_rng(13)
    x = jittered(rng, d, 14 if d == 3 else 60)
    v = np.sin(x) + 0.05 * rng.normal(size=x.shape)
    corner = np.argmin(x.sum(axis=1))
    for far in (False, True):
        y = x.copy()
        if far:
            y[1] = 1e9
        full = local_affine_field(y, v, 2.5, use_numba=True)
        for at in (np.array([corner]), np.unique(rng.integers(0, len(y), 7)), np.array([1, 2, corner]),
                   np.arange(0, len(y), 3)):
            np.testing.assert_array_equal(local_affine_field(y, v, 2.5, at=at, use_numba=True), full[at])
    # and the particle-block errors of a few simplices in a large scene agree with the array code
    s = sample_simplices(x, np.full(len(x), 0.4), 3.0, 12, seed=4)
    A = np.stack([linear_component(q, d) for q in ("D11", "L12")])
    rows, a = np.arange(len(s)), np.full(len(s), 1.0 / len(s))
    got = [[(e.sem, e.n_blocks) for e in ParticleBlocks(x, v, s, cell=3.0, use_numba=c).sem_columns(rows, a, A)]
           for c in (True, False)]
    np.testing.assert_allclose(np.array(got[0]), np.array(got[1]), rtol=1e-12)
