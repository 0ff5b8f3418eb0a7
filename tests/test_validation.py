"""`reftri validate`: its exit status says whether the run passed (issue #14, item 4), and it reads the run
folder through the schema (boundary columns under their common names and signs)."""
from __future__ import annotations

import csv
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from reftri.analysis.validation import boundary_validation, find_stats, format_table
from reftri.cli import main as reftri_main

DATA = Path(__file__).parent / "data" / "biaxial_small"


@pytest.fixture(scope="module")
def dumps_run(tmp_path_factory):
    """The small LIGGGHTS biaxial series through `reftri dumps`, persistent simplices, position increments."""
    out = tmp_path_factory.mktemp("validate") / "run"
    rc = reftri_main(["dumps", str(DATA / "dump.*.liggghts"), "--out", str(out), "--boundary",
                      str(DATA / "boundary.txt"), "--dim", "2", "--mode", "persistent", "--rate", "increment",
                      "--seed", "7", "--count", "600", "--middle", "0.5", "1.0", "--edge-diameters", "4"])
    assert rc == 0
    return out


def rewrite_stats(src: Path, dst: Path, change) -> None:
    """Copy a run folder, then rewrite its stats.csv row by row through `change(row) -> row`."""
    shutil.copytree(src, dst)
    with open(dst / "stats.csv", newline="") as fh:
        rows = [change(r) for r in csv.DictReader(fh)]
    with open(dst / "stats.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def test_exit_status_follows_the_criteria(dumps_run, tmp_path, capsys):
    v = boundary_validation(find_stats(dumps_run))
    assert v["steps"] == 7 and v["passed"] and v["failures"] == []
    assert reftri_main(["validate", str(dumps_run)]) == 0
    assert "validation PASSED" in capsys.readouterr().out

    # the boundary estimate 20 % larger: the median ratio is about 0.83, so the run must fail
    def scaled(r):
        r["D22_bc"] = repr(1.2 * float(r["D22_bc"]))
        return r

    bad = tmp_path / "bad"
    rewrite_stats(dumps_run, bad, scaled)
    vb = boundary_validation(find_stats(bad))
    assert not vb["median_ok"] and not vb["passed"]
    assert vb["median_ratio"] == pytest.approx(v["median_ratio"] / 1.2, rel=1e-9)
    assert reftri_main(["validate", str(bad)]) == 1
    text = capsys.readouterr().out
    assert "NOT within 5%" in text and "validation FAILED" in text and "not within 5% of 1" in text
    assert reftri_main(["validate", str(bad), "--report-only"]) == 0  # the report, and no verdict in the status
    assert "validation FAILED" in capsys.readouterr().out
    # no step to judge is a failure, not a pass
    assert reftri_main(["validate", str(dumps_run), "--after", "0.5"]) == 1
    assert "no output step" in capsys.readouterr().out
    # an unreadable run folder: 2
    assert reftri_main(["validate", str(tmp_path / "absent")]) == 2


def test_boundary_columns_through_the_schema(dumps_run, tmp_path):
    """A scene's own column names (eps_a, vol_strain = A/A0 - 1, dilation positive) give the same figures."""
    base = boundary_validation(find_stats(dumps_run), eq14_region=None)

    def renamed(r):
        r["eps_a"] = r.pop("axial_strain")
        r["vol_strain"] = repr(-float(r.pop("volumetric_strain")))  # the YADE scene's sign
        r.pop("eps_v")
        return r

    alias = tmp_path / "alias"
    rewrite_stats(dumps_run, alias, renamed)
    assert "volumetric_strain" not in open(alias / "stats.csv").readline()
    got = boundary_validation(find_stats(alias), eq14_region=None)
    for k in ("steps", "median_ratio", "frac_pass_each_step", "whole_median_ratio"):
        assert got[k] == base[k], k
    # eq. 14 needs ln(A/A0) = ln(1 - volumetric_strain): right only if vol_strain's sign is flipped
    assert got["eq14"]["ln_area_ratio"] == pytest.approx(base["eq14"]["ln_area_ratio"], rel=1e-12)
    assert base["eq14"]["ln_area_ratio"] < 0  # the specimen compacts over these 3 %
    assert format_table(got).splitlines()[1:] == format_table(base).splitlines()[1:]  # the first names the file


def test_simulator_folder(dumps_run, tmp_path):
    """A simulator's folder with the tracker's files in reftri/ is validated the same."""
    outer = tmp_path / "yade_like"
    shutil.copytree(dumps_run, outer / "reftri")
    (outer / "boundary.csv").write_text("time,H\n0,1\n")
    assert find_stats(outer) == outer / "reftri" / "stats.csv"
    a = boundary_validation(find_stats(outer), eq14_region=None)
    b = boundary_validation(find_stats(dumps_run), eq14_region=None)
    assert a["median_ratio"] == b["median_ratio"] and not math.isnan(a["median_ratio"])
    assert np.isfinite(a["eq14"]["mean_int_tr_L"])


def test_the_table_names_the_strain_it_starts_after(dumps_run):
    """The header said "after 1% axial strain" whatever --after was."""
    for after in (0.0, 0.002, 0.01):
        v = boundary_validation(find_stats(dumps_run), after=after, eq14_region=None)
        assert format_table(v).splitlines()[0].startswith(f"{v['steps']} output steps after {100 * after:g}% axial")


def test_steps_are_judged_with_the_chosen_ci(dumps_run, tmp_path, capsys):
    """--ci simplices (the 2D default) judges each step by the simplices' own CI, --ci block by the
    particle-block one; a run without the block columns falls back to the simplices' CI (#16 item 6)."""
    cols = open(dumps_run / "stats.csv").readline().strip().split(",")
    assert "middle_D22_area_block_ci_lo" in cols
    simpl = boundary_validation(find_stats(dumps_run), eq14_region=None)
    block = boundary_validation(find_stats(dumps_run), ci="block", eq14_region=None)
    assert block["ci"] == "block" and simpl["ci"] == "simplices"
    assert block["frac_bc_inside_other_ci95"] == simpl["frac_bc_inside_ci95"]
    assert simpl["frac_bc_inside_other_ci95"] == block["frac_bc_inside_ci95"]
    assert block["median_ratio"] == simpl["median_ratio"]

    # D22_bc just inside each step's block CI where that is the wider one (then outside the simplices' CI)
    def between(r):
        m = float(r["middle_D22_area_mean"])
        blo, bhi = float(r["middle_D22_area_block_ci_lo"]), float(r["middle_D22_area_block_ci_hi"])
        slo, shi = float(r["middle_D22_area_ci_lo"]), float(r["middle_D22_area_ci_hi"])
        if (bhi - blo) > (shi - slo):
            bc = blo + 1e-6 * (bhi - blo) if abs(blo - m) >= abs(bhi - m) else bhi - 1e-6 * (bhi - blo)
            r["D22_bc"] = repr(bc)
        return r

    moved = tmp_path / "moved"
    rewrite_stats(dumps_run, moved, between)
    vb = boundary_validation(find_stats(moved), ci="block", eq14_region=None)
    vs = boundary_validation(find_stats(moved), eq14_region=None)
    assert vb["frac_bc_inside_ci95"] > vs["frac_bc_inside_ci95"]
    assert reftri_main(["validate", str(moved), "--report-only"]) == 0
    assert "judged with the simplices' own 95% CIs" in capsys.readouterr().out
    assert reftri_main(["validate", str(moved), "--ci", "block", "--report-only"]) == 0
    text = capsys.readouterr().out
    assert "judged with particle-block 95% CIs" in text and "inside the simplices 95% CI instead" in text

    # without the block columns: the simplices' CI, and no "other" coverage
    def no_block(r):
        return {k: v for k, v in r.items() if "block" not in k}

    old = tmp_path / "old"
    rewrite_stats(dumps_run, old, no_block)
    vo = boundary_validation(find_stats(old), ci="block", eq14_region=None)
    assert vo["ci"] == "simplices" and "frac_bc_inside_other_ci95" not in vo
    assert vo["frac_bc_inside_ci95"] == simpl["frac_bc_inside_ci95"]
    with pytest.raises(ValueError, match="ci must be"):
        boundary_validation(find_stats(dumps_run), ci="bootstrap", eq14_region=None)


def test_every_step_is_judged_with_simultaneous_bounds():
    """(b) of the criteria holds all n steps at once: each 95 % CI widened to the per-step level 0.95^(1/n)."""
    from scipy.stats import norm

    from reftri.analysis.step_criteria import sidak_widening, simultaneous_bounds, step_criteria

    assert sidak_widening(1) == 1.0
    k = sidak_widening(93)
    assert k == pytest.approx(norm.ppf(0.5 + 0.5 * 0.95 ** (1 / 93)) / norm.ppf(0.975), rel=1e-12)
    assert 1.75 < k < 1.78
    lo, hi = simultaneous_bounds(np.array([1.0]), np.array([0.5]), np.array([1.2]), 93)  # sides scaled apart
    assert lo[0] == pytest.approx(1 - 0.5 * k) and hi[0] == pytest.approx(1 + 0.2 * k)

    # 93 steps, an exact estimator with its errors right: a step at z = 2.45 off by 10.03 % (the default
    # scene's worst step) fails "inside its 95 % CI" and passes the simultaneous bounds
    n = 93
    bc = np.full(n, -26.41)
    se = np.full(n, 0.04 * 26.41)
    m = bc.copy()
    m[40] = bc[40] * 1.1003
    se[40] = abs(m[40] - bc[40]) / 2.45
    z = norm.ppf(0.975)
    lo, hi = m - z * se, m + z * se
    c = step_criteria(bc, m, lo, hi, np.ones(n, bool), median_tolerance=0.05)
    assert c["frac_bc_inside_ci95"] == pytest.approx(92 / 93) and c["frac_within_10pct"] == pytest.approx(92 / 93)
    assert c["each_step_ok"] and c["median_ok"]
    one = step_criteria(bc[40:41], m[40:41], lo[40:41], hi[40:41], np.ones(1, bool), median_tolerance=0.05)
    assert not one["each_step_ok"]  # alone it is judged with its 95 % CI, which misses
    # a step 4 standard errors and 16 % off fails whatever the number of steps
    m[40] = bc[40] * 1.16
    se[40] = abs(m[40] - bc[40]) / 4.0
    lo, hi = m - z * se, m + z * se
    assert not step_criteria(bc, m, lo, hi, np.ones(n, bool), median_tolerance=0.05)["each_step_ok"]
    # a biased estimator fails the median
    assert not step_criteria(bc, 1.06 * bc, 1.06 * bc - 1, 1.06 * bc + 1, np.ones(n, bool),
                             median_tolerance=0.05)["median_ok"]
