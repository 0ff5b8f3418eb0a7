"""The sampler of issue 13 draws from the same distribution as the one before it (method.md sec. 5).

It proposes centres only near eligible particles and snaps through a compiled cell list; the accepted
simplices must still be those of uniform centres over the sampling box, snapped to the nearest eligible
particle. Checked three ways: against the algorithm before (written out below: a jittered grid over the
whole bounding box, a cKDTree over all candidates), distribution by distribution; the compiled and the cKDTree
paths of the new sampler give the same simplices; and on the shipped LIGGGHTS dumps (tests/data/biaxial_small)
the statistics lie within the 95 % confidence intervals of the baselines the old code wrote.
"""
from __future__ import annotations

import csv
import math
import warnings
from pathlib import Path

import numpy as np
import pytest
from scipy import stats
from scipy.spatial import cKDTree

import reftri
from reftri.core.sampling import _random_turns, _regular_simplex, _rotations
from conftest import packing

DATA = Path(__file__).parent / "data" / "biaxial_small"


def sampler_before_issue_13(x, radii, edge, count, rng, min_quality=0.6, snap_tolerance=0.3, max_rounds=60):
    """The algorithm before issue 13 (k = 1, no region): one uniform centre per cell of a grid of about
    1.25 count + 32 cells over the candidates' bounding box, then uniform refills over the box; each vertex to
    its nearest particle within snap_tolerance * edge (cKDTree); distinct vertices, quality, no duplicates."""
    n, d = x.shape
    tree = cKDTree(x)
    lo, hi = x.min(axis=0), x.max(axis=0)
    template = _regular_simplex(d, edge)
    r = snap_tolerance * edge
    chosen, taken, have = [], set(), 0
    for k in range(max_rounds):
        need = count - have
        if need <= 0:
            break
        batch = int(need * (2.0 if k else 1.25)) + 32
        if k == 0:
            span = hi - lo
            shape = np.maximum(1, np.round(span / (np.prod(span) / batch) ** (1.0 / d))).astype(int)
            idx = np.stack(np.meshgrid(*[np.arange(m) for m in shape], indexing="ij"), -1).reshape(-1, d)
            centres = lo + (idx + rng.random(idx.shape)) * (span / shape)
            centres = centres[rng.permutation(len(centres))]
        else:
            centres = rng.uniform(lo, hi, size=(batch, d))
        ideal = centres[:, None, :] + np.matmul(_rotations(_random_turns(rng, len(centres), d), d), template.T
                                                ).transpose(0, 2, 1)
        dist, nbr = tree.query(ideal.reshape(-1, d), k=1, distance_upper_bound=r)
        nbr = nbr.reshape(-1, d + 1)[np.all(dist.reshape(-1, d + 1) <= r, axis=1)]
        nbr = nbr[np.all(np.diff(np.sort(nbr, axis=1), axis=1) > 0, axis=1)]
        q = reftri.simplex_quality(x, nbr)
        nbr = nbr[np.abs(q) >= min_quality]
        for s in nbr:
            key = tuple(sorted(s))
            if key not in taken and have < count:
                taken.add(key)
                chosen.append(s)
                have += 1
    return np.array(chosen)


def holey_specimen():
    """A 2D packing with a free outline and holes: a disk of radius 30 with two round holes."""
    x, r = packing(6400, 2, seed=4)
    c = x - 40.0
    keep = (np.linalg.norm(c, axis=1) < 30) & (np.linalg.norm(c - [8, 5], axis=1) > 6) & \
        (np.linalg.norm(c + [10, 9], axis=1) > 4)
    return x[keep], r[keep]


@pytest.mark.parametrize("d", [2, 3])
def test_same_distribution_as_the_sampler_before(d):
    """Centroids (each axis), edge lengths, quality and how often each particle is a vertex: the two samplers
    agree (two-sample Kolmogorov-Smirnov over 20 draws each, and per-particle counts correlated as two
    draws of the one sampler are)."""
    if d == 2:
        x, r = holey_specimen()
        edge, count = 5.0, 1500
    else:
        x, r = packing(4000, 3, seed=2)
        x = x[np.linalg.norm(x[:, :2] - 7.5, axis=1) < 7.5]  # a cylinder
        r = r[: len(x)]
        edge, count = 4.0, 1500
    old, new, again = [], [], []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for seed in range(20):
            old.append(sampler_before_issue_13(x, r, edge, count, np.random.default_rng(seed)))
            new.append(reftri.sample_simplices(x, r, edge, count, seed=1000 + seed))
            again.append(reftri.sample_simplices(x, r, edge, count, seed=2000 + seed))
    old, new, again = (np.concatenate(a) for a in (old, new, again))
    assert abs(len(new) / len(old) - 1) < 0.02  # as many found
    co, cn = x[old].mean(axis=1), x[new].mean(axis=1)
    for a in range(d):
        assert stats.ks_2samp(co[:, a], cn[:, a]).pvalue > 1e-3, a
    radial = lambda c: np.linalg.norm(c[:, :2] - c[:, :2].mean(axis=0), axis=1)  # noqa: E731
    assert stats.ks_2samp(radial(co), radial(cn)).pvalue > 1e-3  # the outline is sampled alike
    eo = np.linalg.norm(x[old[:, 1]] - x[old[:, 0]], axis=1)
    en = np.linalg.norm(x[new[:, 1]] - x[new[:, 0]], axis=1)
    assert stats.ks_2samp(eo, en).pvalue > 1e-3
    qo, qn = reftri.simplex_quality(x, old), reftri.simplex_quality(x, new)
    assert stats.ks_2samp(qo, qn).pvalue > 1e-3 and (qn >= 0.6).all()
    uo, un, ua = (np.bincount(s.ravel(), minlength=len(x)) for s in (old, new, again))
    assert np.corrcoef(uo, un)[0, 1] > np.corrcoef(un, ua)[0, 1] - 0.05  # vertex use: particle by particle alike


def test_compiled_and_kdtree_paths_give_the_same_simplices(monkeypatch):
    """With numba the proposals are snapped, checked and oriented in one compiled pass; without it by a cKDTree
    and numpy. The same random draws give the same simplices (2D, 3D, prefer_large, a region, avoid, a stray
    particle that makes the grids hashed)."""
    pytest.importorskip("numba")
    from reftri.core.neighbours import numba_kernels

    assert numba_kernels() is not None  # loaded: every call below takes the compiled path, however small
    x2, r2 = holey_specimen()
    x3, r3 = packing(3000, 3)
    far = x3.copy()
    far[0] = 1e9
    cases = [
        (x2, r2, 5.0, 2000, {}),
        (x2, r2, 5.0, 800, {"prefer_large": 2.0}),
        (x2, r2, 4.0, 300, {"region": reftri.Box([20, 20], [45, 50])}),
        (x3, r3, 4.0, 1500, {}),
        (x3, r3, 4.0, 500, {"prefer_large": 1.0, "avoid": reftri.sample_simplices(x3, r3, 4.0, 300, seed=9)}),
        (far, r3, 4.0, 500, {}),
    ]
    for x, r, edge, count, kw in cases:
        monkeypatch.setenv("REFTRI_NO_NUMBA", "1")
        slow = reftri.sample_simplices(x, r, edge, count, seed=5, **kw)
        monkeypatch.delenv("REFTRI_NO_NUMBA")
        fast = reftri.sample_simplices(x, r, edge, count, seed=5, **kw)
        assert len(fast) == count and np.array_equal(fast, slow), kw


@pytest.mark.parametrize("hashed", [False, True])
@pytest.mark.parametrize("d", [2, 3])
def test_cell_list_finds_the_nearest_particle_within_the_radius(d, hashed):
    """SnapIndex (compiled cell list, dense or hashed) against cKDTree: the same particle for every query point,
    the 4 nearest scored as prefer_large scores them too."""
    pytest.importorskip("numba")
    from reftri.core.neighbours import SnapIndex

    rng = np.random.default_rng(d)
    x = rng.random((5000, d)) * 20
    cand = np.flatnonzero(rng.random(5000) < 0.8)
    q = rng.random((20000, d)) * 22 - 1
    score = rng.random(5000)  # per particle
    fast = SnapIndex(x, cand, 0.7, use_numba=True, dense_limit=1 if hashed else None)
    slow = SnapIndex(x, cand, 0.7, use_numba=False)
    for k, prefer in ((1, 0.0), (4, 1.5)):
        a, da = fast.query(q, k=k, score_radius=score, edge=2.0, prefer=prefer)
        b, db = slow.query(q, k=k, score_radius=score, edge=2.0, prefer=prefer)
        assert np.array_equal(a, b) and np.allclose(da, db)
        assert 0.3 < (a >= 0).mean() < 1.0  # hits and misses both


def test_homogeneous_field_gives_the_exact_mean_everywhere():
    """A linear velocity field: every simplex gives L exactly, so every mean (plain, area, region) is exact."""
    from reftri.io.schema import stats_row

    x, r = holey_specimen()
    L0 = np.array([[0.01, 0.03], [-0.02, -0.005]])
    box = reftri.Box([15, 15], [45, 60])
    tr = reftri.Tracker(edge_length=5.0, count=2000, seed=4, regions={"middle": box})
    row = stats_row(tr.step(reftri.Frame(np.arange(len(x)), x, x @ L0.T, r)))
    for region in ("all", "middle"):
        assert row[f"{region}_D11_mean"] == pytest.approx(0.01, abs=1e-12)
        assert row[f"{region}_D12_area_mean"] == pytest.approx(0.005, abs=1e-12)
        assert row[f"{region}_W12_mean"] == pytest.approx(0.025, abs=1e-12)
        assert row[f"{region}_tr_L_area_mean"] == pytest.approx(0.005, abs=1e-12)


def read_table(path: Path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_shipped_dumps_lie_within_the_old_confidence_intervals(tmp_path):
    """`reftri dumps` on tests/data/biaxial_small as its README says (resample, velocity, seed 7): every mean
    column (plain and area, 'all' and 'middle') against what the code before the new sampler wrote
    (before_sampler_resample_velocity.csv, the baseline made at 1bca98a): within the old 95 %
    CI at 98 % of (step, column) pairs here (the bar: 85 %), and no column off to one side (mean of
    (new - old) / sqrt(sem_old^2 + sem_new^2) over the steps within +-0.6 here; the bar: +-1)."""
    from reftri.cli import main as reftri_main

    out = tmp_path / "run"
    rc = reftri_main(["dumps", str(DATA / "dump.*.liggghts"), "--out", str(out), "--boundary",
                      str(DATA / "boundary.txt"), "--dim", "2", "--mode", "resample", "--rate", "velocity",
                      "--seed", "7", "--count", "600", "--middle", "0.5", "1.0", "--edge-diameters", "4"])
    assert rc == 0
    base = read_table(DATA / "before_sampler_resample_velocity.csv")  # stats.csv of the code before (1bca98a)
    new = read_table(out / "stats.csv")
    assert len(new) == len(base)
    cols = [c for c in base[0] if c.endswith("_mean") and c in new[0]]
    assert len(cols) >= 24
    inside = []
    for c in cols:
        stem = c[: -len("_mean")]
        z = []
        for rb, rn in zip(base, new):
            mb, mn = float(rb[c]), float(rn[c])
            lo, hi, sb, sn = (float(rb[stem + "_ci_lo"]), float(rb[stem + "_ci_hi"]), float(rb[stem + "_sem"]),
                              float(rn[stem + "_sem"]))
            inside.append(lo <= mn <= hi)
            z.append((mn - mb) / math.hypot(sb, sn))
        assert abs(np.mean(z)) < 1.0, (c, z)
    assert np.mean(inside) >= 0.85


@pytest.mark.parametrize("d", [2, 3])
def test_dense_snap_is_the_nearest_within_the_radius_ties_to_the_lowest_index(d):
    """The proposal's snap on a dense grid (`_grid_numba._snap_dense`, runs of cells over sorted coordinates)
    against a brute force: the nearest candidate within the radius, on a lattice (many exact ties: the lowest
    index wins), for query points inside the grid, beyond its edges and far away."""
    pytest.importorskip("numba")
    from reftri.core import _grid_numba as G
    from reftri.core.neighbours import SnapIndex

    rng = np.random.default_rng(10 + d)
    x = np.round(rng.random((3000, d)) * 12 * 2) / 2  # half-integer lattice points, some repeated
    cand = np.flatnonzero(rng.random(3000) < 0.7)
    q = np.concatenate([np.round(rng.random((4000, d)) * 28 - 2) / 2, rng.random((4000, d)) * 16 - 2,
                        np.full((5, d), 1e6)])
    r = 0.75
    idx = SnapIndex(x, cand, r, use_numba=True)
    assert idx._bits == 0  # the dense grid
    got = np.array([G._snap_dense(p[0], p[1], p[2] if d == 3 else 0.0, d == 3, idx._starts, idx._xs, idx._pid,
                                  idx._lo, idx._inv, 1.0 / idx._inv, idx._dims, r * r)[0] for p in q])
    diff = q[:, None, :] - x[cand][None]
    dd = diff[..., 0] ** 2 + diff[..., 1] ** 2  # summed in the kernel's order
    if d == 3:
        dd = dd + diff[..., 2] ** 2
    dd[dd > r * r] = np.inf
    best = dd.min(axis=1)
    # lowest index among the nearest: cand is sorted, so the first column reaching the minimum
    want = np.where(np.isfinite(best), cand[np.argmax(dd == best[:, None], axis=1)], -1)
    assert np.array_equal(got, want)
    assert (got >= 0).mean() > 0.3 and (got < 0).any()
    ties = (np.isfinite(dd) & (dd == best[:, None])).sum(axis=1) > 1
    assert ties.sum() > 100  # the tie rule was exercised


def test_key_set_marks_first_occurrences_as_np_unique_does():
    """`sampling._KeySet`: a simplex is new unless its vertex set was inserted before or appears earlier in the
    same batch (any vertex order); the set grows past its first size."""
    pytest.importorskip("numba")
    from reftri.core.neighbours import numba_kernels
    from reftri.core.sampling import _canonical, _KeySet

    rng = np.random.default_rng(3)
    seen = _KeySet(numba_kernels(), 40, 8)
    taken = np.empty(0, dtype=np.int64)
    for _ in range(6):
        s = rng.integers(0, 40, (500, 4))
        s = s[np.apply_along_axis(lambda r: len(set(r)) == 4, 1, s)]
        s[::7] = s[::7, ::-1]  # the same vertex sets in another order
        keys = _canonical(s, 40)
        allc = np.concatenate([taken, keys])
        _, first = np.unique(allc, return_index=True)
        want = np.zeros(allc.size, dtype=bool)
        want[first] = True
        want = want[taken.size:]
        assert np.array_equal(seen.insert(s), want)
        taken = np.concatenate([taken, keys[want]])
    assert seen.size == taken.size and seen.table.size >= 2 * seen.size


@pytest.mark.parametrize("every", [False, True])
@pytest.mark.parametrize("d", [2, 3])
def test_lazy_cell_list_proposes_what_the_whole_one_does(d, every):
    """`SnapIndex(lazy=...)` places the candidates only in the cells the proposals' snaps read, round by round;
    over several rounds of proposals (each asking for more cells) it gives the simplices of the index with every
    candidate in place, and after a query (which places the rest) the same nearest particles. On a lattice
    (exact ties) and with proposals reaching past the particles' box."""
    pytest.importorskip("numba")
    from reftri.core.neighbours import SnapIndex

    rng = np.random.default_rng(30 + d)
    n = 4000
    x = np.round(rng.random((n, d)) * 40) / 2 if d == 2 else np.round(rng.random((n, d)) * 14 * 2) / 2
    cand = np.arange(n) if every else np.flatnonzero(rng.random(n) < 0.75)
    edge, r = 2.0, 0.6
    template = _regular_simplex(d, edge)
    lo, hi = x[cand].min(axis=0), x[cand].max(axis=0)
    whole = SnapIndex(x, cand, r, lo=lo, hi=hi, use_numba=True)
    lazy = SnapIndex(x, cand, r, lo=lo, hi=hi, use_numba=True, lazy=1.0, every_row=every)
    assert lazy._lazy and not whole._lazy
    placed, accepted, rejected = [], 0, 0
    for batch in (10, 60, 600):
        centres = lo - 1.0 + rng.random((batch, d)) * (hi - lo + 2.0)
        turns = _random_turns(rng, batch, d)
        a = whole.propose(centres, turns, template, 0.5)
        b = lazy.propose(centres, turns, template, 0.5)
        assert np.array_equal(a, b)
        placed.append(int((lazy._state > 0).sum()))
        accepted += int((a[:, 0] >= 0).sum())
        rejected += int((a[:, 0] < 0).sum())
    assert accepted > 30 and rejected > 10
    assert placed[0] < placed[1] < placed[2] and placed[0] < 0.5 * lazy._state.size  # round by round
    q = lo - 1.0 + rng.random((3000, d)) * (hi - lo + 2.0)
    assert np.array_equal(whole.query(q)[0], lazy.query(q)[0])
    assert not lazy._lazy


@pytest.mark.parametrize("d", [2, 3])
def test_sampler_gives_the_same_simplices_with_the_lazy_cell_list_or_without(d, monkeypatch):
    """sample_simplices with the lazy cell list forced on (LAZY_COVER huge) and off (0): the same simplices."""
    pytest.importorskip("numba")
    from reftri.core import neighbours

    x, r = packing(3000 if d == 2 else 1500, d, 7)
    out = []
    for cover in (0.0, 1e9):
        monkeypatch.setattr(neighbours, "LAZY_COVER", cover)
        out.append(reftri.sample_simplices(x, r, 3.0, 400, seed=5, warn=False))
    assert out[0].shape[0] > 300 and np.array_equal(out[0], out[1])


@pytest.mark.parametrize("d", [2, 3])
def test_compiled_support_gives_the_array_codes_cells_and_points(d):
    """`_Support` with the kernels (`support_cells`: the dilation and each cell's part of the box;
    `uniform_points`: the refills' cells and points) against its array code, on random occupancies of a dense
    grid (sparse, half and nearly full) with a sampling box that cuts cells off: the same cells, volumes and
    points bit for bit, from the same draws."""
    pytest.importorskip("numba")
    from reftri.core.neighbours import numba_kernels
    from reftri.core.sampling import _Support

    kern = numba_kernels()
    rng = np.random.default_rng(40 + d)
    drawn = 0
    for dims_d, frac in (((9, 14, 5)[:d], 0.05), ((30, 7, 11)[:d], 0.5), ((4, 5, 6)[:d], 0.95), ((1, 3, 1)[:d], 1.0)):
        dims = np.ones(3, dtype=np.int64)
        dims[:d] = dims_d
        occ = rng.random(int(np.prod(dims))) < frac
        side = 1.7
        blo = rng.normal(size=d)
        lo = blo + rng.random(d) * 0.45 * side
        hi = blo + np.asarray(dims_d) * side - rng.random(d) * 0.45 * side
        x = np.zeros((1, d))
        fast = _Support(x, np.arange(1), blo, None, side, lo, hi, dims, occ.copy(), kernels=kern)
        slow = _Support(x, np.arange(1), blo, None, side, lo, hi, dims, occ.copy(), kernels=None)
        for name in ("cell_lo", "cell_hi", "volume"):
            assert np.array_equal(getattr(fast, name), getattr(slow, name)), name
        assert np.array_equal(fast._dense, slow._dense)
        assert fast.total == slow.total
        drawn += fast.total > 0
        for batch in (1, 50, 3000) if fast.total > 0 else ():
            a, b = np.random.default_rng(batch), np.random.default_rng(batch)
            assert np.array_equal(fast.uniform(a, batch), slow.uniform(b, batch))
            assert a.bit_generator.state == b.bit_generator.state
    assert drawn >= 3
