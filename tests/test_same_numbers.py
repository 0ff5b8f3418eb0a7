"""A refactor keeps the numbers: `reftri dumps` on a fixed dump series at fixed seeds gives the statistics the code
gave before the architecture refactor (tests/data/biaxial_small/README.md says how the baselines were made).

Every column present in both tables must agree to rounding; a column that is only in one of them is listed
(added or renamed on purpose, and said so in the note that made the change).
"""
from __future__ import annotations

import csv
import math
from pathlib import Path

import pytest

from reftri.cli import main as reftri_main

DATA = Path(__file__).parent / "data" / "biaxial_small"

#: columns whose values changed on purpose, with the reason (none: the refactor keeps every number)
CHANGED_ON_PURPOSE: dict = {}


def read_table(path: Path):
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    return rows


def close(a: str, b: str) -> bool:
    if a == b:
        return True
    try:
        x, y = float(a), float(b)
    except ValueError:
        return False
    if math.isnan(x) and math.isnan(y):
        return True
    return math.isclose(x, y, rel_tol=1e-9, abs_tol=1e-12)


@pytest.mark.parametrize("mode,rate", [("resample", "velocity"), ("persistent", "increment")])
def test_stats_equal_the_baseline(tmp_path, mode, rate):
    out = tmp_path / "run"
    rc = reftri_main([
        "dumps", str(DATA / "dump.*.liggghts"), "--out", str(out), "--boundary", str(DATA / "boundary.txt"),
        "--dim", "2", "--mode", mode, "--rate", rate, "--seed", "7", "--count", "600", "--middle", "0.5", "1.0",
        "--edge-diameters", "4",
    ])
    assert rc == 0
    base = read_table(DATA / f"baseline_{mode}_{rate}.csv")
    new = read_table(out / "stats.csv")
    assert len(new) == len(base)
    common = [c for c in base[0] if c in new[0] and c not in CHANGED_ON_PURPOSE]
    assert len(common) > 100, "the comparison must cover the statistics columns"
    diffs = []
    for i, (rb, rn) in enumerate(zip(base, new)):
        for c in common:
            if not close(rb[c], rn[c]):
                diffs.append(f"row {i} {c}: {rb[c]} -> {rn[c]}")
    assert not diffs, f"{len(diffs)} values differ:\n" + "\n".join(diffs[:30])
