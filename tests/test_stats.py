"""Statistics tests (method.md sec. 5)."""
import numpy as np
import pytest

import reftri
from reftri.core.stats import adaptive_sample, bootstrap_ci, conjugate_direction_means, direction_histogram, summarize


def test_summary_counts_invalid_and_ci_covers():
    rng = np.random.default_rng(0)
    hits = 0
    for k in range(200):
        v = rng.normal(3.0, 2.0, 100)
        v[:5] = np.nan
        s = summarize(v)
        assert s.n == 95 and s.n_invalid == 5
        hits += s.ci_low <= 3.0 <= s.ci_high
    assert 0.90 <= hits / 200 <= 0.99  # a 95% interval
    v = rng.normal(size=500)
    b = summarize(v, method="bootstrap", seed=1)
    t = summarize(v)
    assert abs(b.half_width / t.half_width - 1) < 0.15
    assert b.ci_low < b.mean < b.ci_high


def test_bootstrap_matches_normal_theory():
    rng = np.random.default_rng(1)
    v = rng.normal(0, 1, 2000)
    lo, hi = bootstrap_ci(v, seed=2)
    s = summarize(v)
    assert abs((hi - lo) / (s.ci_high - s.ci_low) - 1) < 0.1
    lo2, hi2 = bootstrap_ci(v, lambda a: np.median(a, axis=1), seed=2)
    assert lo2 < np.median(v) < hi2


def test_direction_histogram_and_conjugate_means():
    rng = np.random.default_rng(2)
    th = np.concatenate([rng.normal(np.radians(55), 0.05, 800), rng.normal(np.radians(125), 0.05, 200)])
    g = np.concatenate([np.full(800, 1.0), np.full(200, 3.0)])
    h, e = direction_histogram(th)
    assert abs(h.sum() - 1) < 1e-12 and e[0] == 0 and e[-1] == 180
    hw, _ = direction_histogram(th, g)
    assert hw[(e[:-1] >= 110) & (e[:-1] < 140)].sum() > h[(e[:-1] >= 110) & (e[:-1] < 140)].sum()
    m = conjugate_direction_means(th, g)
    assert abs(m["mean_lo"] - 55) < 1 and abs(m["mean_hi"] - 125) < 1
    assert abs(m["share_lo"] - 800 / 1400) < 1e-9
    assert m["sem_lo"] > 0


def test_adaptive_sampling_stops_at_tolerance():
    x = np.random.default_rng(3).random((20000, 2)) * 100
    r = np.full(len(x), 0.3)
    rng = np.random.default_rng(4)
    v = x @ np.array([[0.0, 0.0], [0.0, -1.0]]).T + rng.normal(0, 0.5, x.shape)

    def sample(k, taken):
        return reftri.sample_simplices(x, r, 5.0, k, seed=rng, avoid=taken, warn=False)

    def evaluate(s):
        return reftri.simplex_fields(x, v, s).D[:, 1, 1]

    res = adaptive_sample(sample, evaluate, tolerance=0.01, batch=200, cap=20000)
    assert res.converged and res.summary.half_width <= 0.01
    assert len(res.simplices) < 20000
    res2 = adaptive_sample(sample, evaluate, tolerance=1e-6, batch=200, cap=1000)
    assert not res2.converged and len(res2.simplices) == 1000


def test_area_summary_undoes_uneven_sampling_density():
    """Simplices 4x denser in the left half, value 1 there and 0 on the right: the area average is 1/2."""
    from reftri.core.stats import CellGrid, area_summary

    rng = np.random.default_rng(3)
    material = rng.uniform(0, 1, (20000, 2))  # particles: uniform, the region's area
    left = rng.uniform(0, 1, (4000, 2)) * [0.5, 1.0]
    right = rng.uniform(0, 1, (1000, 2)) * [0.5, 1.0] + [0.5, 0.0]
    pts = np.concatenate([left, right])
    vals = (pts[:, 0] < 0.5).astype(float) + rng.normal(0, 0.3, len(pts))
    plain = summarize(vals)
    assert abs(plain.mean - 0.8) < 0.03  # what the plain mean reads
    grid = CellGrid.over(material, 0.1)
    a = area_summary(vals, grid.index(pts), grid.weight)
    assert abs(a.mean - 0.5) < 0.03
    assert a.ci_low < 0.5 < a.ci_high
    assert a.n == len(pts) and a.sem > 0


def test_area_summary_weights_cells_by_their_material():
    """Material in the triangle y > x of the unit square: cells cut by the diagonal count by their particles."""
    from reftri.core.stats import CellGrid, area_summary

    rng = np.random.default_rng(4)
    p = rng.uniform(0, 1, (60000, 2))
    material = p[p[:, 1] > p[:, 0]]
    s = rng.uniform(0, 1, (40000, 2))
    s = s[s[:, 1] > s[:, 0]]
    s = s[np.abs(s[:, 1] - s[:, 0]) > 0.03]  # like simplices, none within a strip of the edge
    vals = s[:, 0]  # area average of x over the triangle: 1/3
    grid = CellGrid.over(material, 0.1)
    weighted = area_summary(vals, grid.index(s), grid.weight)
    equal = area_summary(vals, grid.index(s))
    assert abs(weighted.mean - 1 / 3) < 0.008
    assert abs(equal.mean - 1 / 3) > 2 * abs(weighted.mean - 1 / 3)  # equal weights over-count the cut cells
    nan_vals = vals.copy()
    nan_vals[:100] = np.nan
    assert area_summary(nan_vals, grid.index(s), grid.weight).n_invalid == 100
    with pytest.raises(ValueError, match="cells"):
        area_summary(vals, grid.index(s)[:-1])


@pytest.mark.parametrize("case", ["clean", "invalid rows", "odd column", "singletons", "one cell"])
def test_summarize_columns_equals_the_one_column_functions(case):
    """The tracker's all-quantities-at-once statistics give the numbers of summarize and area_summary."""
    from reftri.core.stats import CellGrid, area_summary, summarize_columns

    rng = np.random.default_rng(7)
    n, Q = 900, 5
    x = rng.random((n, 2)) * [3.0, 6.0]
    V = rng.normal(size=(n, Q)) * [1, 2, 3, 4, 5] + x[:, :1] * 4.0  # a trend the cells pick up
    cell = 1.0
    if case == "invalid rows":
        V[rng.random(n) < 0.05] = np.nan
    if case == "odd column":
        V[rng.random(n) < 0.03] = np.nan
        V[rng.random(n) < 0.1, 2] = np.inf
    if case == "singletons":
        cell = 0.12  # many cells with one value (pooled variance)
    if case == "one cell":
        cell = 100.0
    grid = CellGrid.over(x, cell, x, rng.random(n) + 0.5)
    cells = grid.index(x)
    plain, area = summarize_columns(V, ci=0.9, cells=cells, cell_weight=grid.weight)

    def stratified(v):
        """The post-stratified mean and its standard error, cell by cell (a direct loop, as the docstring says)."""
        ok = np.isfinite(v)
        v, c = v[ok], cells[ok]
        groups = [v[c == k] for k in np.unique(c)]
        w = np.array([grid.weight[k] for k in np.unique(c)])
        several = [g for g in groups if g.size > 1]
        pooled = sum(((g - g.mean()) ** 2).sum() for g in several) / sum(g.size - 1 for g in several)
        var = np.array([g.var(ddof=1) if g.size > 1 else pooled for g in groups])
        n_c = np.array([g.size for g in groups])
        mean = sum(wk * g.mean() for wk, g in zip(w, groups)) / w.sum()
        return mean, np.sqrt(np.sum((w / w.sum()) ** 2 * var / n_c))

    for q in range(Q):
        p1 = summarize(V[:, q], ci=0.9)
        assert plain[q].n == p1.n and plain[q].n_invalid == p1.n_invalid and plain[q].method == "t"
        np.testing.assert_allclose([plain[q].mean, plain[q].std, plain[q].sem, plain[q].ci_low, plain[q].ci_high],
                                   [p1.mean, p1.std, p1.sem, p1.ci_low, p1.ci_high], rtol=1e-10)
        a = area[q]
        assert a.n == p1.n and a.n_invalid == p1.n_invalid and a.method == "area"
        mean, sem = stratified(V[:, q])
        np.testing.assert_allclose([a.mean, a.sem, a.std], [mean, sem, p1.std], rtol=1e-10)
        h = a.ci_high - a.mean
        assert np.isclose(a.mean - a.ci_low, h) and h > 0
        one = area_summary(V[:, q], cells, grid.weight, ci=0.9)  # the one-column case
        np.testing.assert_allclose([one.mean, one.sem, one.ci_low, one.ci_high], [a.mean, a.sem, a.ci_low, a.ci_high],
                                   rtol=1e-12)
    plain_only, none = summarize_columns(V[:, :2])
    assert none is None and plain_only[1].mean == summarize(V[:, 1]).mean


def test_cell_grid_with_a_stray_particle_is_sparse():
    """One particle at 1e12 would make the dense grid 10^22 cells (MemoryError in the Tracker's area means): the
    grid lists the cells that hold particles, and any other point goes to one extra cell of weight 0."""
    from reftri.core.stats import CellGrid, area_summary

    rng = np.random.default_rng(8)
    p = rng.uniform(0, 10, (5000, 2))
    dense = CellGrid.over(p, 1.0)
    assert not dense.sparse and dense.shape == (10, 10) and dense.weight.sum() == 5000
    far = np.vstack([p, [[1e12, 5.0]]])
    g = CellGrid.over(far, 1.0)
    assert g.sparse and g.n_cells == g.keys.size + 1 <= 11 * 11 + 2  # cells counted from a typical particle
    assert g.weight.sum() == 5001 and g.weight[-1] == 0
    assert g.index(np.array([[-50.0, -50.0]]))[0] == g.n_cells - 1  # not a listed cell
    assert g.index(np.array([[1e12, 5.0]]))[0] < g.n_cells - 1
    vals = p[:, 0] + rng.normal(0, 0.1, len(p))
    a = area_summary(vals, g.index(p), g.weight)
    b = area_summary(vals, dense.index(p), dense.weight)
    assert abs(a.mean - b.mean) < 0.05 and np.isfinite(a.sem)
    with np.errstate(all="raise"):
        CellGrid.over(np.vstack([p, [[1e300, -1e300]]]), 1.0)  # no overflow on any coordinate


def test_compiled_area_moments_and_field_gradient_match_the_array_code(monkeypatch):
    """summarize_columns' compiled cell moments and the tetrahedra/triangles branches of field_gradient give the
    array code's numbers to the last bit (the same sums in the same order)."""
    pytest.importorskip("numba")
    from reftri.core import _blocks_numba as B
    from reftri.core.stats import summarize_columns

    rng = np.random.default_rng(3)
    V = rng.normal(size=(20000, 5)) * np.array([1.0, 1e-3, 1e3, 5.0, 1e-8])
    V[::97] = np.nan  # invalid simplices: NaN in every column
    cells = rng.integers(0, 300, size=V.shape[0])
    cells[cells == 7] = 8  # an empty cell
    weight = rng.uniform(0.5, 2.0, 300)
    with_numba = summarize_columns(V, cells=cells, cell_weight=weight)
    monkeypatch.setenv("REFTRI_NO_NUMBA", "1")
    without = summarize_columns(V, cells=cells, cell_weight=weight)
    monkeypatch.delenv("REFTRI_NO_NUMBA")
    assert with_numba == without
    for d in (2, 3):
        M, n = 3000, 500
        field = rng.normal(size=(n, d))
        s = rng.integers(0, n, size=(M, d + 1))
        G = rng.normal(size=(M, d + 1, d))
        G[5] = -0.0
        got = B.field_gradient(field, s, G)
        want = np.einsum("mki,mkj->mij", field[s], G).reshape(M, d * d)
        generic = np.zeros((M, d * d))
        for k in range(d + 1):  # the sums' order: vertex by vertex from 0.0
            generic += (field[s[:, k]][:, :, None] * G[:, k][:, None, :]).reshape(M, d * d)
        assert np.array_equal(got, generic) and np.array_equal(np.signbit(got), np.signbit(generic))
        assert np.allclose(got, want, rtol=1e-12, atol=1e-12)
    from reftri.core.stats import shape_gradients

    x = rng.normal(size=(400, 3))
    s = rng.integers(0, 400, size=(2000, 4))
    s[3, 1:] = s[3, 0]  # a degenerate one (det = 0 exactly): NaN
    got, valid = B.shape_gradients(x, s)
    assert np.array_equal(valid, np.isfinite(got).all(axis=(1, 2))) and not valid[3] and valid.mean() > 0.9
    e = x[s[:, 1:]] - x[s[:, :1]]  # (M, 3, 3): the edges, cofactor rows and sums, in the kernel's order
    r = np.empty((s.shape[0], 3, 3))
    for k, (a, b) in enumerate(((1, 2), (2, 0), (0, 1))):
        r[:, k, 0] = e[:, a, 1] * e[:, b, 2] - e[:, a, 2] * e[:, b, 1]
        r[:, k, 1] = e[:, a, 2] * e[:, b, 0] - e[:, a, 0] * e[:, b, 2]
        r[:, k, 2] = e[:, a, 0] * e[:, b, 1] - e[:, a, 1] * e[:, b, 0]
    det = e[:, 0, 0] * r[:, 0, 0] + e[:, 0, 1] * r[:, 0, 1] + e[:, 0, 2] * r[:, 0, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(det != 0, 1.0 / det, np.nan)
    want = np.empty_like(got)
    want[:, 1:] = r * inv[:, None, None]
    want[:, 0] = -(((0.0 + want[:, 1]) + want[:, 2]) + want[:, 3])
    assert np.array_equal(got, want, equal_nan=True) and np.isnan(got[3]).all()
    assert np.allclose(got[:50], shape_gradients(x, s)[:50], rtol=1e-6, atol=1e-6, equal_nan=True)


def test_t_quantile_imports_scipy_special_at_first_use():
    """Importing reftri (as YADE's process does) loads no scipy.special; the quantile is scipy.stats' t.ppf."""
    import subprocess
    import sys

    code = ("import sys\nimport reftri, reftri.yade\nfrom reftri.core.stats import _t_quantile\n"
            "assert 'scipy.special' not in sys.modules, sorted(m for m in sys.modules if m.startswith('scipy'))\n"
            "q = _t_quantile(0.975, 10)\nimport scipy.stats\nassert q == scipy.stats.t.ppf(0.975, 10), q\n"
            "print('ok')\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]


def test_compiled_triangle_gradients_match_the_generic_order():
    pytest.importorskip("numba")
    from reftri.core import _blocks_numba as B

    rng = np.random.default_rng(5)
    x = rng.normal(size=(300, 2))
    s = rng.integers(0, 300, size=(3000, 3))
    s[7, 1:] = s[7, 0]
    got, valid = B.shape_gradients(x, s)
    e = x[s[:, 1:]] - x[s[:, :1]]
    det = e[:, 0, 0] * e[:, 1, 1] - e[:, 0, 1] * e[:, 1, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(det != 0, 1.0 / det, np.nan)
    want = np.empty_like(got)
    want[:, 1, 0], want[:, 1, 1] = e[:, 1, 1] * inv, -e[:, 1, 0] * inv
    want[:, 2, 0], want[:, 2, 1] = -e[:, 0, 1] * inv, e[:, 0, 0] * inv
    want[:, 0] = -((0.0 + want[:, 1]) + want[:, 2])
    assert np.array_equal(got, want, equal_nan=True)
    assert np.array_equal(valid, np.isfinite(want).all(axis=(1, 2))) and not valid[7]

