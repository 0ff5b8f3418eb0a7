"""The LIGGGHTS input driver (reftri.sim.liggghts_input) on real LIGGGHTS 3.8.0: an unmodified input run
command by command through the library must do exactly what LIGGGHTS' own reader does (same branches, same
trajectory to the last bit), with the chosen runs hooked."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from reftri.io.vtu import read_csv, read_pvd
from reftri.sim.liggghts_input import InputError, RunSelector, read_lines, scan_run_sites, tokenize
from conftest import ROOT

INPUTS = ROOT / "liggghts_inputs"
DATA = ROOT / "tests" / "data" / "liggghts"
LIGGGHTS = shutil.which("liggghts") or "/usr/bin/liggghts"
needs_liggghts = pytest.mark.skipif(not Path(LIGGGHTS).exists(), reason="LIGGGHTS is not installed")


def reftri_cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "reftri", *map(str, args)], capture_output=True, text=True,
                          timeout=600, cwd=cwd)


def plain_liggghts(inp: Path, out: Path, *var):
    """The input run by LIGGGHTS' own binary, from its directory."""
    out.mkdir(parents=True, exist_ok=True)
    args = [LIGGGHTS, "-in", inp.name, "-log", str(out / "log.plain"), "-screen", str(out / "screen.plain")]
    for k, v in var:
        args += ["-var", k, str(v)]
    p = subprocess.run(args, cwd=inp.parent, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, (out / "screen.plain").read_text()[-2000:]


# ------------------------------------------------------------------------------------------ no LIGGGHTS
def test_tokenize_keeps_quoted_words_and_their_quotes():
    toks = tokenize("""if "${n} == 40" then "print 'x y'" 'run ${k}' else NULL""")
    assert [t.text for t in toks] == ["if", "${n} == 40", "then", "print 'x y'", "run ${k}", "else", "NULL"]
    assert toks[1].raw == '"${n} == 40"' and toks[4].raw == "'run ${k}'" and toks[1].quoted
    with pytest.raises(InputError, match="unbalanced"):
        tokenize('print "no end')


def test_read_lines_joins_continuations_and_drops_comments(tmp_path):
    p = tmp_path / "in.x"
    p.write_text("# c\nvariable a index 1 # note\nif \"$a > 0\" then &\n  \"print '# not a comment'\"\n\nrun 5\n")
    lines = read_lines(p)
    assert [(ln.number, ln.text) for ln in lines] == [
        (2, "variable a index 1"), (3, "if \"$a > 0\" then    \"print '# not a comment'\""), (6, "run 5")]


def test_run_sites_follow_includes_and_jumps_and_runs_inside_if():
    sites, unresolved = scan_run_sites(INPUTS / "biaxial_small.in", {"inputdir": str(INPUTS)})
    biaxial = str(INPUTS / "biaxial.in")
    assert unresolved == [] and all(f == biaxial for f, _ in sites)
    lines = (INPUTS / "biaxial.in").read_text().splitlines()
    assert lines[sites[-1][1] - 1].startswith('if "${dorun} != 0" then "run ${nsteps}"')  # the production run
    assert lines[sites[0][1] - 1].split() == ["run", "${ncheck}"]  # the compaction loop
    sites, _ = scan_run_sites(DATA / "in.flow", {"fdir": str(DATA)})
    assert sites[-1] == (str(DATA / "flow_end.in"), 5) and (str(DATA / "in.flow"), 12) in sites


def test_run_selector():
    main = Path("/x/in.main")
    last = ("/x/in.main", 40)
    assert RunSelector("last", main, last).wants(7, last) and not RunSelector("last", main, last).wants(7, ("/x/in.main", 3))
    s = RunSelector("2-3, 5, :12, /y/in.b:4", main, last)
    assert [k for k in range(1, 7) if s.wants(k, ("/z", 1))] == [2, 3, 5]
    assert s.wants(9, ("/x/in.main", 12)) and s.wants(9, ("/y/in.b", 4)) and not s.wants(9, last)
    assert RunSelector("all", main, None).wants(1, ("/z", 1)) and not RunSelector("none", main, last).wants(1, last)
    with pytest.raises(InputError, match="--runs"):
        RunSelector("lst", main, last)


# --------------------------------------------------------------------------------------- real LIGGGHTS
@needs_liggghts
@pytest.mark.liggghts
def test_control_flow_and_trajectory_as_liggghts_itself(tmp_path):
    """include, if/elif/else with a run inside, a next/jump loop, an index list, run every, start/stop, a jump
    to a label in another file: with every run hooked in chunks of 7 steps, the same branches are taken and
    the final state is bit-identical to LIGGGHTS reading the file itself."""
    plain = tmp_path / "plain"
    plain_liggghts(DATA / "in.flow", plain, ("out", plain))
    hooked = tmp_path / "hooked"
    hooked.mkdir()
    p = reftri_cli("liggghts", DATA / "in.flow", "--var", "out", hooked, "--out", hooked / "run", "--runs", "all",
                   "--every", 7, "--count", 20, "--keep-rattlers", "--edge-diameters", 3)
    assert p.returncode == 0, p.stderr[-3000:]
    assert (hooked / "trace.txt").read_text() == (plain / "trace.txt").read_text()
    assert "if: elif branch at 40" in (plain / "trace.txt").read_text()
    assert (hooked / "final.txt").read_bytes() == (plain / "final.txt").read_bytes()
    s = json.loads((hooked / "run" / "summary.json").read_text())
    runs = [(Path(r["where"]).name, r["steps"], r["first_step"]) for r in s["runs"]]
    assert runs == [("in.flow:10", 40, 0), ("in.flow:12", 10, 40), ("in.flow:18", 15, 50), ("in.flow:18", 15, 65),
                    ("in.flow:18", 15, 80), ("in.flow:30", 30, 95), ("in.flow:31", 20, 125),
                    ("flow_end.in:5", 25, 145)]
    steps = read_csv(hooked / "run" / "stats.csv")["step"]
    # every run's start and each chunk end (every 7 steps and the run's end), each state once
    expect = sorted({b + k for _, n, b in runs for k in list(range(0, n, 7)) + [n]})
    assert steps.tolist() == expect


@needs_liggghts
@pytest.mark.liggghts
def test_stirred_bed_unmodified_last_run_hooked_bit_identical(tmp_path):
    """The tutorial-style input (poured, settled, a run issued by if, a stirring loop, the production run):
    the default hooks the last run only, the trajectory is LIGGGHTS' own to the last bit, a boundary scalar
    whose compute nothing else keeps current is read (LIGGGHTS would stop on 'Compute used in variable
    between runs is not current'), and the 3D frames give tetrahedra."""
    import pyvista as pv

    plain = tmp_path / "plain"
    plain_liggghts(INPUTS / "stirred_bed.in", plain, ("dumpdir", plain))
    out = tmp_path / "hooked"
    p = reftri_cli("liggghts", INPUTS / "stirred_bed.in", "--out", out, "--var", "dumpdir", out / "d",
                   "--every", 500, "--count", 200, "--scalar-var", "erot", "--keep-rattlers")
    assert p.returncode == 0, p.stderr[-3000:]
    assert (out / "d" / "final.liggghts").read_bytes() == (plain / "final.liggghts").read_bytes()
    s = json.loads((out / "summary.json").read_text())
    assert [r["hooked"] for r in s["runs"]] == [False] * 6 + [True]
    assert Path(s["runs"][2]["where"]).name == "stirred_bed.in:61"  # the run inside `if`
    c = read_csv(out / "stats.csv")
    assert c["step"].tolist() == [8500, 9000, 9500, 10000, 10500]
    assert np.all(c["erot"] > 0) and np.all(np.isfinite(c["erot"]))
    mesh = pv.read(read_pvd(out / "reftri.pvd")[-1][1])
    assert set(np.unique(mesh.celltypes)) == {pv.CellType.TETRA}


@needs_liggghts
@pytest.mark.liggghts
def test_stirred_bed_runs_of_the_loop_hooked(tmp_path):
    out = tmp_path / "loop"
    p = reftri_cli("liggghts", INPUTS / "stirred_bed.in", "--out", out, "--var", "dumpdir", out / "d",
                   "--runs", ":67", "--every", 250, "--count", 100, "--keep-rattlers")
    assert p.returncode == 0, p.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["hooked_runs"] == [4, 5, 6]
    assert read_csv(out / "stats.csv")["step"].tolist() == [7000, 7250, 7500, 7750, 8000, 8250, 8500]


@needs_liggghts
@pytest.mark.liggghts
def test_what_cannot_be_followed_is_refused_with_the_line(tmp_path):
    base = (DATA / "flow_setup.in").read_text()
    bad = tmp_path / "in.partition"
    bad.write_text(base + "partition yes 1 print 'x'\nrun 10\n")
    p = reftri_cli("liggghts", bad, "--out", tmp_path / "o1")
    assert p.returncode == 2
    assert f"{bad}:{len(base.splitlines()) + 1}" in p.stderr and "reftri dumps" in p.stderr
    bad = tmp_path / "in.label"
    bad.write_text(base + "run 10\njump SELF nowhere\nrun 10\n")
    p = reftri_cli("liggghts", bad, "--out", tmp_path / "o2")
    assert p.returncode == 2 and "'nowhere'" in p.stderr and "Label wasn't found" in p.stderr
    assert "Traceback" not in p.stderr
    assert "error" in json.loads((tmp_path / "o2" / "summary.json").read_text())
