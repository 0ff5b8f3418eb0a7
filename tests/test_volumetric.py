"""Eq. 14 on a material region (reftri.analysis.volumetric): synthetic motions with a known area change."""
import numpy as np
import pytest
from scipy.special import erf

import reftri
from reftri.io.schema import stats_row
from reftri.io.sinks import run_folder_tracker
from reftri.analysis.volumetric import eq14_material_region, format_eq14
from conftest import packing


def dilating_band_frames(n=3025, steps=11, a=8.0, width=6.0, seed=0):
    """x2 -> x2 + a(t) S(x2): a dilatant band across y = 27 (J = 1 + a S'(x2), up to 1.75 inside the band; 6 wide, so that 5-long simplices resolve it)."""
    x0, r = packing(n, 2, seed=seed)
    S = 0.5 * (1 + erf((x0[:, 1] - 27.0) / width))
    for k in range(steps):
        ak = a * k / (steps - 1)
        x = x0.copy()
        x[:, 1] += ak * S
        v = np.zeros_like(x)
        v[:, 1] = a / (steps - 1) * S
        yield reftri.Frame(np.arange(n) + 100, x, v, r, time=float(k), step=k)


def test_area_weighted_int_tr_L_matches_the_material_region(tmp_path):
    tr = run_folder_tracker(edge_length=5.0, count=1500, rate="increment", mode="persistent", seed=4, out=tmp_path)
    for f in dilating_band_frames():
        tr.step(f)
    tr.close()
    r = eq14_material_region(tmp_path, fx=0.7, fy=0.8)
    ref = r["reference_ln_area_ratio"]
    # the region's area grows by about a * (S(top) - S(bottom)) / its height: the whole band is inside
    assert 0.1 < ref < 0.2
    # over seeds 0-5: +0.7, +1.4, +1.4, +1.0, +0.7, -1.0 %, with 95 % CI half-widths of about 2.2 %
    assert abs(r["area_weighted_int_tr_L"] - ref) < 0.05 * ref
    half = 0.5 * (r["ci"][1] - r["ci"][0])
    assert 0.005 * ref < half < 0.05 * ref
    assert r["ci"][0] - half < ref < r["ci"][1] + half
    # the plain mean of the per-simplex integrals is lower (Jensen: mean ln J < ln mean J): over seeds 0-5
    # by 7-13 %, more than twice the CI half-width
    assert r["plain_mean_int_tr_L"] < ref - 0.05 * ref
    # int tr(L) dt reproduces each simplex's own area change (eq. 14 per simplex, eq. 16 increments)
    assert abs(r["simplex_areas_ln_ratio"] - r["area_weighted_int_tr_L"]) < 0.002 * ref
    assert r["time_first"] == 1.0 and r["time_last"] == 10.0  # the ends of the increments
    assert "material region" in format_eq14(r)


def test_eq14_region_refuses_a_resampled_series(tmp_path):
    tr = run_folder_tracker(edge_length=5.0, count=300, rate="increment", mode="resample", seed=1, out=tmp_path)
    for f in dilating_band_frames(steps=3):
        tr.step(f)
    tr.close()
    with pytest.raises(ValueError, match="int_tr_L"):
        eq14_material_region(tmp_path)
