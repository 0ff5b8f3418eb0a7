"""The regression area mean (core/regression_mean.py): each cell's simplices fitted linearly in their centroids and
read at the cell's material centroid."""
from __future__ import annotations

import numpy as np
import pytest

from reftri.core.regression_mean import MIN_COUNT, CellCentroids, regression_summaries, regression_weights
from reftri.core.stats import CellGrid, area_summary
from reftri.core.tiling import material_moments, material_volumes


def _cells(y: np.ndarray, shape=(2, 4, 2)) -> np.ndarray:
    k = np.floor(y).astype(int)
    return (k[:, 0] * shape[1] + k[:, 1]) * shape[2] + k[:, 2]


def test_a_field_linear_in_each_cell_is_read_at_the_material_centroid():
    rng = np.random.default_rng(3)
    # the simplices' centroids crowd towards the middle of x (as they stay inside the outer centres), the
    # material's centroids sit elsewhere: the cell mean reads the field at the wrong place, the fit does not
    y = np.column_stack([1 + 0.8 * (rng.random(4000) - 0.5) ** 3 * 4, 4 * rng.random(4000), 2 * rng.random(4000)])
    c = _cells(y)
    W = 0.5 + rng.random(16)
    m = np.column_stack([np.repeat([0.4, 1.6], 8), np.tile(np.repeat(np.arange(4) + 0.5, 2), 2),
                         np.tile([0.5, 1.5], 8)])
    # faster towards both walls (x = 0 and 2), linear inside each cell (they split at x = 1)
    f = lambda p: 1.0 + 3.0 * np.abs(p[:, 0] - 1) - p[:, 1] + 0.5 * p[:, 2]  # noqa: E731
    exact = float(W @ f(m) / W.sum())
    w = regression_weights(c, y, W, m)
    assert w.sum() == pytest.approx(1.0, abs=1e-12)
    per_cell = np.bincount(c, weights=w, minlength=16)
    np.testing.assert_allclose(per_cell, W / W.sum(), atol=1e-12)
    assert w @ f(y) == pytest.approx(exact, rel=1e-12)
    cells_mean = area_summary(f(y), c, W).mean
    assert cells_mean < exact - 0.5  # the cell means read it inward, where it is slower (the check can fail)
    s, ww, rows = regression_summaries(np.column_stack([f(y), -f(y)]), c, y, W, m)
    assert s[0].mean == pytest.approx(exact, rel=1e-12) and s[1].mean == pytest.approx(-exact, rel=1e-12)
    np.testing.assert_allclose(ww, w)


def test_where_the_centroids_agree_it_is_the_area_mean_and_few_simplices_keep_the_cell_mean():
    rng = np.random.default_rng(4)
    y = rng.random((3000, 3)) * [2, 4, 2]
    c = _cells(y)
    W = 0.5 + rng.random(16)
    ybar = np.stack([np.bincount(c, weights=y[:, a], minlength=16) / np.bincount(c, minlength=16) for a in range(3)], 1)
    v = np.sin(3 * y[:, 0]) + rng.normal(0, 0.3, len(y))
    area = area_summary(v, c, W)
    s, _, _ = regression_summaries(v[:, None], c, y, W, ybar)
    assert s[0].mean == pytest.approx(area.mean, rel=1e-10)
    assert s[0].sem == pytest.approx(area.sem, rel=1e-10)  # the stratified error, the same weights
    # a cell with fewer than MIN_COUNT simplices keeps its plain mean whatever its centroid
    few = np.flatnonzero(c == 5)[: MIN_COUNT - 1]
    keep = np.r_[np.flatnonzero(c != 5), few]
    m = ybar.copy()
    m[5] += 0.3
    w = regression_weights(c[keep], y[keep], W, m)
    sel = c[keep] == 5
    np.testing.assert_allclose(w[sel], W[5] / W.sum() / sel.sum())
    # NaN centroid (no material moments): the plain cell mean too
    m[7] = np.nan
    w = regression_weights(c, y, W, m)
    np.testing.assert_allclose(w[c == 7], W[7] / W.sum() / (c == 7).sum())


def test_material_moments_match_the_volumes_and_the_centroids_follow_the_grid():
    rng = np.random.default_rng(5)
    x = rng.random((4000, 3)) * [10, 20, 10]
    g = CellGrid.geometry(x, 4.0)
    vol, cen = material_moments(g, x, 0.4)
    np.testing.assert_allclose(vol, material_volumes(g, x, 0.4))
    lo = g.lo + np.stack(np.unravel_index(np.arange(g.n_cells), g.shape), 1) * g.size
    assert np.all((cen >= lo - 1e-12) & (cen <= lo + g.size + 1e-12))
    # the material of a half-filled box: each cell's centroid moves towards the filled half
    half = x[x[:, 0] < 5]
    g2 = CellGrid.geometry(x, 5.0)
    _, c2 = material_moments(g2, np.r_[half, x[[np.argmax(x[:, 0])]]], 0.4)
    col = np.stack(np.unravel_index(np.arange(g2.n_cells), g2.shape), 1)[:, 0]
    assert np.nanmean(c2[col == 0, 0]) == pytest.approx(2.5, abs=0.2)
    # carried between recomputations as a fraction of the cell: a grid stretched by 10 % along y
    cc = CellCentroids()
    first = cc.centroids("r", g, x, 0.4, computed=0)
    y = x * [1.0, 1.1, 1.0]
    g3 = CellGrid.geometry(y, 4.0)
    carried = cc.centroids("r", g3, y, 0.4, computed=0)
    np.testing.assert_allclose(carried[:, 1], first[:, 1] * 1.1, rtol=1e-9, atol=1e-9)
    fresh = cc.centroids("r", g3, y, 0.4, computed=10)
    assert np.nanmax(np.abs(fresh - carried)) < 0.3


def test_compiled_kernel_gives_the_array_codes_numbers_to_rounding():
    pytest.importorskip("numba")
    from reftri.core import _regression_numba
    from reftri.core.regression_mean import _array_summaries, _padded

    rng = np.random.default_rng(11)
    for trial in range(6):
        d = 2 + trial % 2
        n = int(rng.integers(40, 3000))
        y = rng.random((n, d)) * 3
        c = np.floor(y[:, 0]).astype(np.int64) * 3 + np.floor(y[:, 1]).astype(np.int64)
        if trial == 2:
            c[:5] = 9  # a cell of few simplices (the plain cell mean) ...
            c[5] = 10  # ... and one of a single simplex (the pooled variance)
        n_cells = int(c.max()) + 1
        W = 0.2 + rng.random(n_cells)
        m = rng.random((n_cells, d)) * 3
        m[1] = np.nan  # a sparse cell's centroid: the plain mean
        G = np.column_stack([np.sin(2 * y[:, 0]) + rng.normal(0, 0.2, n), y @ rng.normal(size=d), rng.random(n)])
        nc, Wp, Mp = _padded(c, W, m, d)
        a = _array_summaries(c, y, G, Wp, Mp, nc)
        b = _regression_numba.regression_fit(c, y, G, Wp, Mp, float(MIN_COUNT))
        for x1, x2, what in zip(a, b, ("weights", "mean", "std", "sem")):
            np.testing.assert_allclose(x2, x1, rtol=1e-11, atol=1e-14, err_msg=f"{what}, trial {trial}")


@pytest.mark.parametrize("d", [2, 3])
def test_material_centroids_are_the_mean_of_the_material_fine_cells(d):
    """material_moments sums each coarse cell's fine cells by reshaping (no index arrays): the centroids equal the
    mean position of the material's fine cells listed one by one (np.nonzero of the same closed mask)."""
    from reftri.core import tiling

    rng = np.random.default_rng(7 + d)
    x = rng.random((3000, d)) * 30
    x = x[(x[:, 0] < 12) | (x[:, 1] > 22)]  # an L-shaped body: empty cells (NaN centroids), part-filled ones
    g = CellGrid.geometry(np.r_[x, np.zeros((1, d)), np.full((1, d), 30.0)], 4.5)
    seen = {}
    real = tiling._closed_mask

    def spy(*a):
        seen["mask"] = real(*a)
        seen["m"] = np.asarray(a[6])
        seen["fs"] = np.asarray(a[2], dtype=float)
        return seen["mask"]

    tiling._closed_mask = spy
    try:
        vol, cen = material_moments(g, x, 0.5)
    finally:
        tiling._closed_mask = real
    idx = np.nonzero(seen["mask"])
    cell = np.ravel_multi_index([idx[a] // seen["m"][a] for a in range(d)], g.shape)
    count = np.bincount(cell, minlength=g.n_cells)
    assert (count == 0).any() and (count > 0).sum() > 4
    for a in range(d):
        pos = g.lo[a] + (idx[a] + 0.5) * seen["fs"][a]
        want = np.bincount(cell, weights=pos, minlength=g.n_cells) / np.maximum(count, 1)
        np.testing.assert_allclose(cen[count > 0, a], want[count > 0], rtol=1e-12)
        assert np.isnan(cen[count == 0, a]).all()
    np.testing.assert_allclose(vol, count * np.prod(seen["fs"]))
