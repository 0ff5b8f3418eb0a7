"""Sampler tests (method.md sec. 5)."""
import warnings

import numpy as np
import pytest

import reftri
from conftest import packing


def edges(x, s):
    d = s.shape[1] - 1
    i, j = np.triu_indices(d + 1, 1)
    return np.linalg.norm(x[s[:, i]] - x[s[:, j]], axis=-1)


@pytest.mark.parametrize("d,edge", [(2, 4.0), (2, 8.0), (3, 4.0)])
def test_mean_edge_and_quality(d, edge):
    x, r = packing(6000 if d == 2 else 8000, d)
    s = reftri.sample_simplices(x, r, edge, 2000, seed=3)
    assert s.shape == (2000, d + 1)
    e = edges(x, s)
    assert abs(e.mean() / edge - 1) < 0.15
    q = reftri.simplex_quality(x, s)
    assert (q > 0).all()  # positively oriented
    assert np.median(q) > 0.85 and (q > 0.6).all()
    canon = np.sort(s, axis=1)
    assert len(np.unique(canon, axis=0)) == len(s)  # no duplicates
    assert (np.diff(np.sort(s, axis=1), axis=1) > 0).all()  # no repeated vertex


def test_reproducible_with_seed():
    x, r = packing(3000, 2)
    a = reftri.sample_simplices(x, r, 5.0, 500, seed=42)
    b = reftri.sample_simplices(x, r, 5.0, 500, seed=42)
    c = reftri.sample_simplices(x, r, 5.0, 500, seed=43)
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_region_box_and_polygon():
    x, r = packing(5000, 2)
    box = reftri.Box([10, 20], [40, 50])
    s = reftri.sample_simplices(x, r, 4.0, 300, seed=1, region=box)
    assert len(s) == 300 and box.contains(x[s].reshape(-1, 2)).all()
    poly = reftri.Polygon([[10, 10], [60, 20], [30, 60]])
    s = reftri.sample_simplices(x, r, 4.0, 300, seed=1, region=poly)
    assert len(s) == 300 and poly.contains(x[s].reshape(-1, 2)).all()


def test_particle_polygon_follows_particles():
    x, r = packing(400, 2)
    ids = np.arange(400) + 1000
    f0 = reftri.Frame(ids, x, np.zeros_like(x), r)
    corners = [ids[0], ids[19], ids[399], ids[380]]
    mask = reftri.ParticlePolygon(corners)
    p0 = mask.resolve(f0)
    f1 = reftri.Frame(ids, x * [1.1, 0.9], np.zeros_like(x), r)
    p1 = mask.resolve(f1)
    np.testing.assert_allclose(p1.vertices, p0.vertices * [1.1, 0.9])
    with pytest.raises(ValueError, match="not in frame"):
        reftri.ParticlePolygon([1, 2, 3]).resolve(f0)


def test_radius_preference_and_exclusion():
    x, r = packing(5000, 2)
    base = reftri.sample_simplices(x, r, 5.0, 1000, seed=5)
    q = reftri.sample_simplices(x, r, 5.0, 1000, seed=5, radius_quantile=0.5)
    assert r[q].min() >= np.quantile(r, 0.5)
    w = reftri.sample_simplices(x, r, 5.0, 1000, seed=5, prefer_large=2.0)
    assert r[w].mean() > r[base].mean() + 0.02
    excl = np.zeros(len(x), bool)
    excl[::3] = True
    e = reftri.sample_simplices(x, r, 5.0, 1000, seed=5, exclude=excl)
    assert not excl[e].any()
    coord = np.where(excl, 1, 4)
    assert np.array_equal(reftri.rattler_mask(coord, 2), excl)


def test_avoid_and_shortfall_warns():
    x, r = packing(200, 2)
    a = reftri.sample_simplices(x, r, 3.0, 50, seed=1)
    b = reftri.sample_simplices(x, r, 3.0, 50, seed=2, avoid=a)
    both = np.sort(np.concatenate([a, b]), axis=1)
    assert len(np.unique(both, axis=0)) == len(both)
    with pytest.warns(RuntimeWarning, match="found"):
        reftri.sample_simplices(x, r, 3.0, 100000, seed=1, max_rounds=3)
    with pytest.warns(RuntimeWarning, match="eligible"):
        reftri.sample_simplices(x, r, 3.0, 10, exclude=np.ones(len(x), bool))


def test_bad_input_messages():
    x, r = packing(100, 2)
    x[7] = np.nan
    with pytest.raises(ValueError, match=r"non-finite positions for particle indices \[7\]"):
        reftri.sample_simplices(x, r, 3.0, 10)
    with pytest.raises(ValueError, match="edge_length"):
        reftri.sample_simplices(np.zeros((5, 2)), np.ones(5), -1.0, 10)


def test_delaunay_baseline():
    x, r = packing(500, 2)
    s = reftri.delaunay_simplices(x)
    assert (reftri.simplex_quality(x, s) > 0).all()
    x3, _ = packing(300, 3)
    s3 = reftri.delaunay_simplices(x3)
    assert s3.shape[1] == 4 and (reftri.simplex_quality(x3, s3) >= 0).all()


def test_large_scale_runs():
    """10^5 particles, 10^4 simplices: must simply work here (speed is the benchmark's job)."""
    x, r = packing(100000, 2)
    s = reftri.sample_simplices(x, r, 5.0, 10000, seed=0)
    assert s.shape == (10000, 3)
