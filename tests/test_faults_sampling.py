"""Bad or unlucky input to the sampler (issue 13): each case as the issue reported it, then what must happen.

A stray particle far from the rest, collinear points, a fractional or huge `count`, bad radii. The two cases
that used to run for minutes or forever run in a child process with a time limit, so that a regression
fails instead of hanging the suite (the limit is 20-60x what they take now; speed itself is benchmarked).
"""
from __future__ import annotations

import subprocess
import sys
import warnings

import numpy as np
import pytest

import reftri
from conftest import ROOT, packing

ONE_LINER = ("import numpy as np,reftri;x=np.random.default_rng(0).random((300,2));x[0,0]=1e10;"
             "print(len(reftri.sample_simplices(x,np.full(300,0.02),0.15,300,seed=1)))")


def run_python(code: str, timeout: float) -> subprocess.CompletedProcess:
    env = {"PYTHONPATH": str(ROOT / "plugin"), "PATH": "/usr/bin:/bin"}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout, env=env)


def test_the_issues_one_liner_returns_all_300():
    """x[0] at 1e10 on a unit square never returned; now all 300 simplices come back, at once."""
    p = run_python(ONE_LINER, timeout=60)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "300"


@pytest.mark.parametrize("where", [1e2, 1e4, 1e6, 1e8, 1e10, 1e300, -1e300])
@pytest.mark.parametrize("axis", [0, 1])
def test_a_stray_particle_is_simply_not_a_vertex(where, axis):
    """The issue: 130, 5, 0, 0 of 300 simplices at 1e2..1e8. The stray particle has no neighbours: never a vertex,
    and the others give what they give without it."""
    x = np.random.default_rng(0).random((300, 2))
    r = np.full(300, 0.02)
    alone = reftri.sample_simplices(x[1:], r[1:], 0.15, 300, seed=1)
    x[0, axis] = where
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no shortfall, no overflow or cast warnings
        s = reftri.sample_simplices(x, r, 0.15, 300, seed=1)
    assert len(s) == len(alone) == 300
    assert not (s == 0).any()
    e = np.linalg.norm(x[s[:, 1]] - x[s[:, 0]], axis=1)
    assert abs(e.mean() / 0.15 - 1) < 0.1


def test_a_stray_particle_in_3d_and_with_a_region():
    x, r = packing(3000, 3)
    x[5] = [1e9, -3e8, 7e12]
    s = reftri.sample_simplices(x, r, 4.0, 1000, seed=2)
    assert len(s) == 1000 and not (s == 5).any()
    box = reftri.Box([2, 2, 2], [10, 12, 12])
    s = reftri.sample_simplices(x, r, 4.0, 200, seed=2, region=box)
    assert len(s) == 200 and box.contains(x[s].reshape(-1, 3)).all()


@pytest.mark.parametrize("where", [1e9, 1e300])
def test_tracker_statistics_with_a_stray_particle(where):
    """YADE: one sphere flung 1e4 m away left every later step with 0 simplices and NaN statistics (1e4 m in a
    scene of 1 mm grains is 1e7 diameters; 1e9 here); the area means' grid then had 10^16 cells."""
    from reftri.io.schema import stats_row

    x, r = packing(2000, 2)
    L = np.array([[0.0, 0.02], [0.0, -0.01]])
    v = x @ L.T
    x[17] = [where, 0.3 * where]
    tr = reftri.Tracker(edge_length=4.0, count=800, seed=1, regions={"middle": reftri.Box([10, 10], [30, 30])})
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        row = stats_row(tr.step(reftri.Frame(np.arange(len(x)), x, v, r)))
    assert row["n_simplices"] == 800
    assert row["all_D12_mean"] == pytest.approx(0.01, abs=1e-12)  # (L + L^T)/2 of a linear field, exactly
    assert row["all_D22_area_mean"] == pytest.approx(-0.01, abs=1e-12)
    assert np.isfinite(row["all_D22_area_sem"]) and np.isfinite(row["middle_D22_area_sem"])


@pytest.mark.parametrize("n_far", [1, 3])
def test_block_errors_of_a_few_hundred_particles_with_strays(n_far):
    """`reftri dumps` on a 288-particle frame with one particle at x = 1e10 asked for a 43 TiB grid (the
    affine field's 0.999 quantile of a few hundred points still lay near the stray one); three strays, or
    two far clusters, must not either: the field's grid stays bounded, the statistics finite."""
    from reftri.core.stats import local_affine_field
    from reftri.io.schema import stats_row

    x, r = packing(288, 2)
    L = np.array([[0.0, 0.02], [0.0, -0.01]])
    v = x @ L.T
    x[[5, 77, 200][:n_far], 0] = [1e10, -3e9, 7e12][:n_far]
    tr = reftri.Tracker(edge_length=3.0, count=100, seed=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        row = stats_row(tr.step(reftri.Frame(np.arange(len(x)), x, v, r)))
    assert row["n_simplices"] == 100 and np.isfinite(row["all_D22_area_sem"])
    assert row["all_D12_mean"] == pytest.approx(0.01, abs=1e-12)
    two = np.r_[x[:144] , x[144:] + 1e10]  # two clusters far apart: coarser cells, not a huge grid
    f = local_affine_field(two, two @ L.T, 1.0)
    assert np.isfinite(f).all()


@pytest.mark.parametrize("direction", ["diagonal", "along x"])
def test_collinear_points_give_one_clear_warning(direction):
    """All-collinear points: 0 simplices plus about 60 "invalid value encountered in cast" warnings."""
    t = np.random.default_rng(1).random(500)
    x = np.c_[t, t * 0.5] if direction == "diagonal" else np.c_[t, np.full_like(t, 0.3)]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        s = reftri.sample_simplices(x, np.full(500, 0.01), 0.1, 300, seed=1)
    assert s.shape == (0, 3)
    assert len(caught) == 1, [str(w.message) for w in caught]
    msg = str(caught[0].message)
    assert issubclass(caught[0].category, RuntimeWarning)
    assert ("line" in msg) if direction == "diagonal" else ("flat" in msg)


def test_delaunay_of_collinear_or_coplanar_points_says_so():
    """delaunay_simplices raised a raw QhullError."""
    t = np.linspace(0, 1, 50)
    with pytest.raises(ValueError, match="lie on a line"):
        reftri.delaunay_simplices(np.c_[t, 2 * t + 1])
    x, _ = packing(200, 2)
    with pytest.raises(ValueError, match="lie on a plane"):
        reftri.delaunay_simplices(np.c_[x, x @ [0.3, -0.2]])
    with pytest.raises(ValueError, match=r"non-finite positions for particle indices \[4\]"):
        bad = x.copy()
        bad[4, 1] = np.inf
        reftri.delaunay_simplices(bad)


@pytest.mark.parametrize("count", [2.7, float("nan"), float("inf"), True, "12", None])
def test_count_must_be_a_whole_number(count):
    """A non-integer count (2.7) was silently 2."""
    x, r = packing(400, 2)
    with pytest.raises(ValueError, match="whole number"):
        reftri.sample_simplices(x, r, 4.0, count, seed=1)


def test_whole_counts_of_any_type_are_accepted():
    x, r = packing(400, 2)
    for count in (5, 5.0, np.int32(5), np.float64(5.0)):
        assert len(reftri.sample_simplices(x, r, 4.0, count, seed=1)) == 5


def test_a_count_the_particles_cannot_hold_is_bounded():
    """count = 10**6 on 400 points took 175 s: it now stops when the particles hold no new simplex, saying so."""
    code = ("import numpy as np,reftri,warnings\n"
            "x=np.random.default_rng(0).random((400,2));r=np.full(400,0.02)\n"
            "with warnings.catch_warnings(record=True) as w:\n"
            "    warnings.simplefilter('always')\n"
            "    s=reftri.sample_simplices(x,r,0.15,10**6,seed=1)\n"
            "k=np.sort(s,axis=1)\n"
            "print(len(s), len(np.unique(k,axis=0)), len(w), str(w[0].message) if w else '')\n")
    p = run_python(code, timeout=60)
    assert p.returncode == 0, p.stderr
    found, distinct, n_warn, msg = p.stdout.split(" ", 3)
    assert 0 < int(found) == int(distinct) < 10**6
    assert n_warn == "1" and "found" in msg and "drawn already" in msg


@pytest.mark.parametrize("value,word", [(-0.1, "non-positive"), (0.0, "non-positive"), (np.nan, "non-finite"),
                                        (np.inf, "non-finite")])
def test_bad_radii_are_rejected_naming_the_particle(value, word):
    """Negative, zero or NaN radii passed sample_simplices (Frame rejects them)."""
    x, r = packing(300, 2)
    r[[41, 200]] = value
    with pytest.raises(ValueError, match=rf"{word} radius for particle index 41 .*index 200"):
        reftri.sample_simplices(x, r, 4.0, 10, seed=1)
