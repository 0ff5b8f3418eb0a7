"""Tests of reftri.sim.liggghts_lib against the real LIGGGHTS library.

Every library session runs in a fresh process (LIGGGHTS calls MPI_Init, allows
one instance per process and exits the process on an input error): through
`LiggghtsProcess` (a spawned child) or `subprocess.run`.
"""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from reftri.sim.liggghts_lib import (
    Liggghts,
    LiggghtsError,
    LiggghtsProcess,
    find_library,
    library_available,
    read_input_variables,
)

REPO = Path(__file__).resolve().parents[1]
INPUTS = REPO / "liggghts_inputs"

needs_lib = pytest.mark.skipif(
    not library_available(),
    reason="LIGGGHTS shared library libliggghts.so.3 not installed (Debian package 'liggghts')",
)

TINY = textwrap.dedent("""\
    # 50 overlapping spheres flying apart: forces, velocities and rotation
    variable      seed  index 10007
    atom_style    granular
    atom_modify   map array
    boundary      f f f
    newton        off
    communicate   single vel yes
    units         si
    region        box block -0.02 0.02 -0.02 0.02 -0.02 0.02 units box
    create_box    1 box
    neighbor      0.0005 bin
    neigh_modify  delay 0
    lattice       sc 0.0019
    region        lat block -0.005 0.005 -0.005 0.005 -0.0003 0.0035 units box
    create_atoms  1 region lat
    variable      dia atom 0.0018+0.0004*random(0,1,${seed})
    set           group all diameter v_dia
    set           group all density 2500
    variable      vx0 atom 0.05*(random(0,1,10009)-0.5)
    variable      vy0 atom 0.05*(random(0,1,10037)-0.5)
    velocity      all set v_vx0 v_vy0 0.0 units box
    pair_style    gran model hertz tangential history
    pair_coeff    * *
    fix m1 all property/global youngsModulus peratomtype 1e7
    fix m2 all property/global poissonsRatio peratomtype 0.3
    fix m3 all property/global coefficientRestitution peratomtypepair 1 0.5
    fix m4 all property/global coefficientFriction peratomtypepair 1 0.5
    timestep      1e-6
    fix           integr all nve/sphere
    variable      st equal step
    variable      every equal 25*2
    variable      word string hello
    variable      twox atom 2.0*x
    thermo        50
    """)

DUMP_COLS = "id type x y z vx vy vz radius"
DUMP_FMT = '"%d %d %.17g %.17g %.17g %.17g %.17g %.17g %.17g"'


def write_dump_cmd(path: Path) -> str:
    return f"write_dump all custom {path} {DUMP_COLS} modify format {DUMP_FMT}"


def read_dump(path: Path):
    lines = Path(path).read_text().splitlines()
    i = next(k for k, l in enumerate(lines) if l.startswith("ITEM: ATOMS"))
    cols = lines[i].split()[2:]
    rows = [l.split() for l in lines[i + 1:] if l.strip()]
    out = {}
    for j, c in enumerate(cols):
        if c in ("id", "type"):
            out[c] = np.array([int(r[j]) for r in rows], dtype=np.int64)
        else:
            out[c] = np.array([float(r[j]) for r in rows], dtype=np.float64)
    order = np.argsort(out["id"])
    return int(lines[1]), {c: v[order] for c, v in out.items()}


def assert_bitwise(gathered, dump):
    assert np.array_equal(gathered["id"], dump["id"])
    x = np.c_[dump["x"], dump["y"], dump["z"]]
    v = np.c_[dump["vx"], dump["vy"], dump["vz"]]
    assert gathered["x"].dtype == np.float64
    # bit for bit: compare the IEEE-754 patterns, not values with a tolerance
    assert np.array_equal(gathered["x"].view(np.uint64), x.view(np.uint64))
    assert np.array_equal(gathered["v"].view(np.uint64), v.view(np.uint64))
    assert np.array_equal(gathered["radius"].view(np.uint64), dump["radius"].view(np.uint64))
    if "type" in gathered:
        assert np.array_equal(gathered["type"], dump["type"])


@pytest.fixture
def tiny(tmp_path):
    p = tmp_path / "tiny.in"
    p.write_text(TINY)
    return p


def test_find_library_reports_absence(monkeypatch, tmp_path):
    monkeypatch.setenv("REFTRI_LIGGGHTS_LIB", str(tmp_path / "nope.so"))
    assert find_library() is None
    assert not library_available()


def test_read_input_variables_precedence(tmp_path):
    p = tmp_path / "in.x"
    p.write_text("variable a index 1 # first\nvariable a index 2\nvariable b equal 2*${a}\n"
                 "variable c string \"x y\"\nvariable b equal 7 &\n   +1\n")
    v = read_input_variables(p)
    assert v["a"] == ("index", "1")
    assert v["b"] == ("equal", "7 +1")
    assert v["c"] == ("string", "x y")
    assert read_input_variables(p, {"a": 5})["a"] == ("index", "5")


def test_read_input_variables_biaxial():
    v = read_input_variables(INPUTS / "biaxial.in", {"nout": 20})
    assert v["nout"] == ("index", "20")
    assert v["strain"] == ("index", "0.15")
    assert v["reftri_every"][0] == "equal"
    small = read_input_variables(INPUTS / "biaxial_small.in")
    assert small["nx"] == ("index", "12")


def test_screen_none_refused():
    with pytest.raises(LiggghtsError, match="segfault"):
        Liggghts(screen="none")


@needs_lib
@pytest.mark.liggghts
def test_gather_equals_dump_bit_for_bit(tiny, tmp_path):
    with LiggghtsProcess(screen=tmp_path / "screen.txt", log=tmp_path / "log.txt",
                         variables={"seed": 10039}) as lmp:
        lmp.file(tiny)
        lmp.run(100)
        lmp.command(write_dump_cmd(tmp_path / "d100.txt"))
        g = lmp.gather(("id", "type", "x", "v", "radius", "omega"))
        assert lmp.natoms() == 50 and lmp.ids_consecutive()
        assert lmp.extract_variable("st") == 100.0
        assert lmp.variable_int("every") == 50
        assert lmp.variable("seed") == "10039"          # -var beats the index default
        assert lmp.variable("word") == "hello"
        assert lmp.extract_global("dt") == 1e-6
        with pytest.raises(LiggghtsError, match="equal-style"):
            lmp.extract_variable("word")
        with pytest.raises(KeyError):
            lmp.variable("never_defined")
        ga = lmp.gather_atoms("x")                     # consecutive ids: same result
        assert np.array_equal(ga.view(np.uint64), g["x"].view(np.uint64))
        ids, twox = lmp.extract_atom_variable("twox")
        assert np.array_equal(ids, g["id"])
        assert np.array_equal(twox, 2.0 * g["x"][:, 0])
    step, d = read_dump(tmp_path / "d100.txt")
    assert step == 100
    assert np.abs(g["v"]).max() > 0 and np.abs(g["omega"]).max() >= 0
    assert_bitwise(g, d)


@needs_lib
@pytest.mark.liggghts
def test_non_consecutive_ids_deleted_and_inserted(tiny, tmp_path):
    with LiggghtsProcess(screen=tmp_path / "screen.txt", log=tmp_path / "log.txt") as lmp:
        lmp.file(tiny)
        lmp.run(50)
        lmp.commands("""
            group gone id 3 7 11
            delete_atoms group gone compress no
            create_atoms 1 single 0.01 0.01 0.0 units box
            set atom 51 diameter 0.002
            set atom 51 density 2500
        """)
        lmp.run(50)
        lmp.command(write_dump_cmd(tmp_path / "d.txt"))
        assert lmp.natoms() == 48
        assert not lmp.ids_consecutive()
        g = lmp.gather(("id", "type", "x", "v", "radius"))
        with pytest.raises(LiggghtsError, match="not consecutive"):
            lmp.gather_atoms("x")
    ids = g["id"]
    assert ids.tolist() == sorted(set(range(1, 52)) - {3, 7, 11})
    _, d = read_dump(tmp_path / "d.txt")
    assert_bitwise(g, d)


@needs_lib
@pytest.mark.liggghts
def test_input_error_reaches_user(tiny, tmp_path):
    lmp = LiggghtsProcess(screen=tmp_path / "screen.txt", log=tmp_path / "log.txt")
    try:
        lmp.file(tiny)
        with pytest.raises(LiggghtsError) as err:
            lmp.command("fix bad all no_such_fix_style 1 2 3")
        msg = str(err.value)
        assert "exit status 1" in msg and "ERROR" in msg and "no_such_fix_style" in msg
        assert not lmp.alive
        with pytest.raises(LiggghtsError):
            lmp.natoms()
    finally:
        lmp.close()


@needs_lib
@pytest.mark.liggghts
def test_in_process_class_in_fresh_subprocess(tiny, tmp_path):
    script = textwrap.dedent(f"""
        import json, sys
        import numpy as np
        from reftri.sim.liggghts_lib import Liggghts, LiggghtsError
        with Liggghts(screen={str(tmp_path / 's.txt')!r}, log={str(tmp_path / 'l.txt')!r}) as lmp:
            lmp.file({str(tiny)!r})
            lmp.run(20)
            lmp.run(30, pre=False)
            g = lmp.gather(("id", "x"))
            out = dict(natoms=lmp.natoms(), step=lmp.extract_variable("st"),
                       ids=g["id"].tolist(), shape=list(g["x"].shape))
        try:
            Liggghts(screen={str(tmp_path / 's2.txt')!r}, log={str(tmp_path / 'l2.txt')!r})
            out["reopen"] = "allowed"
        except LiggghtsError as e:
            out["reopen"] = "refused"
        print("JSON" + json.dumps(out))
    """)
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                       timeout=120, cwd=tmp_path)
    assert r.returncode == 0, r.stderr + (tmp_path / "s.txt").read_text()
    out = json.loads(r.stdout.split("JSON", 1)[1])
    assert out["natoms"] == 50 and out["step"] == 50.0
    assert out["ids"] == list(range(1, 51)) and out["shape"] == [50, 3]
    assert out["reopen"] == "refused"


@needs_lib
@pytest.mark.liggghts
def test_in_process_error_exits_with_status_1(tiny, tmp_path):
    """The documented hazard: an input error ends the calling process."""
    script = textwrap.dedent(f"""
        from reftri.sim.liggghts_lib import Liggghts
        lmp = Liggghts(screen={str(tmp_path / 's.txt')!r}, log={str(tmp_path / 'l.txt')!r})
        lmp.command("this_is_not_a_command")
        print("still alive")
    """)
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                       timeout=120, cwd=tmp_path)
    assert r.returncode == 1 and "still alive" not in r.stdout
    assert "Unknown command" in (tmp_path / "s.txt").read_text(errors="replace")


@needs_lib
@pytest.mark.liggghts
@pytest.mark.slow
def test_biaxial_small_driven_by_hook(tmp_path):
    """biaxial_small.in with dorun 0; the caller runs the output steps itself
    and its gathered state equals each step's dump bit for bit."""
    with LiggghtsProcess(screen=tmp_path / "screen.txt", log=tmp_path / "log.txt",
                         variables=dict(dorun=0, dumpdir=tmp_path, inputdir=INPUTS,
                                        meshdir=INPUTS / "meshes")) as lmp:
        lmp.file(INPUTS / "biaxial_small.in")
        every = lmp.variable_int("reftri_every")
        nout = lmp.variable_int("nout")
        H0 = lmp.extract_variable("H0")
        vbc = float(lmp.variable("vbc"))               # index-style: text
        frames = []
        for k in range(nout):
            lmp.run(every, pre=(k == 0))
            g = lmp.gather(("id", "type", "x", "v", "radius"))
            W = lmp.extract_fix("right", 6) - lmp.extract_fix("left", 6)   # f_ID[7]: wall x
            assert W == lmp.extract_variable("W")
            fy = lmp.extract_fix("top", 1) - lmp.extract_fix("bot", 1)       # f_ID[2]: force y
            depth = lmp.extract_variable("depth")
            assert fy / (2.0 * W * depth) == pytest.approx(lmp.extract_variable("sax"), rel=1e-12)
            frames.append((lmp.variable_int("st"), g, lmp.extract_variable("H"), W))
        assert lmp.natoms() == 288
    assert every > 0 and nout == 10
    for step, g, H, W in frames:
        s, d = read_dump(tmp_path / f"dump.{step}.liggghts")
        assert s == step
        assert_bitwise(g, d)
        assert np.all(g["x"][:, 2] == 0.0) and np.all(g["v"][:, 2] == 0.0)
        assert H == pytest.approx(H0 - 2 * vbc * step * 2e-6, rel=1e-12)
        assert W > 0
    rows = np.loadtxt(tmp_path / "boundary.txt", comments="#")
    assert rows.shape == (nout + 1, 10)
    assert np.array_equal(rows[:, 0], every * np.arange(nout + 1))
    assert np.allclose(rows[:, 2], H0 - 2 * vbc * rows[:, 1], rtol=1e-12)
    assert np.allclose(rows[1:, 7], 1e5, rtol=0.05)      # lateral servo holds p
    assert rows[-1, 9] > 1.5                               # deviator builds up


@needs_lib
@pytest.mark.liggghts
@pytest.mark.slow
def test_triaxial3d_small_runs(tmp_path):
    """triaxial3d.in at 6 x 12 x 4 spheres: dumps in the biaxial format and a
    12-column boundary record (about 10 s)."""
    with LiggghtsProcess(screen=tmp_path / "screen.txt", log=tmp_path / "log.txt",
                         variables=dict(meshdir=INPUTS / "meshes", dumpdir=tmp_path, nx=6, ny=12,
                                        nz=4, strain=0.02, nout=4)) as lmp:
        lmp.file(INPUTS / "triaxial3d.in")
        assert lmp.natoms() == 288
    rows = np.loadtxt(tmp_path / "boundary.txt", comments="#")
    assert rows.shape == (5, 12)
    every = int(rows[1, 0])
    for k in range(5):
        step, d = read_dump(tmp_path / f"dump.{k * every}.liggghts")
        assert step == k * every and d["id"].shape == (288,)
        assert np.ptp(d["z"]) > 0.002                     # really 3D
    assert np.allclose(rows[1:, 7], 1e5, rtol=0.05)
    assert rows[-1, 5] == pytest.approx(0.02, rel=1e-3)
    assert rows[-1, 9] > 1.5


@needs_lib
@pytest.mark.liggghts
@pytest.mark.parametrize("route", ["raw", "command"])
def test_set_with_a_variable_after_a_negative_set(tiny, tmp_path, route):
    """LIGGGHTS 3.8.0 tests a `set` value it never assigned when the value is a variable (an uninitialised
    member of the Set object on the stack): after `set ... x -1.0` the same stack slot holds -1, and
    `set group all diameter v_dia` stops with "Invalid diameter" (what happened at random, one run in four,
    on 45,000 spheres on two ranks). `Liggghts.command` puts a valid value there first."""
    script = textwrap.dedent(f"""
        from reftri.sim.liggghts_lib import Liggghts
        lmp = Liggghts(screen={str(tmp_path / 's.txt')!r}, log={str(tmp_path / 'l.txt')!r})
        lmp.file({str(tiny)!r})
        lmp.command("variable d2 atom 0.0021")
        lmp.command("group zero id 0")
        raw = lambda c: lmp._lib.lammps_command(lmp._h, c.encode())
        raw("set group zero x -1.0")
        if {route!r} == "raw":
            raw("set group all diameter v_d2")
        else:
            lmp.command("set group all diameter v_d2")
        print("SET", lmp.gather(("id", "radius"))["radius"].max())
    """)
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    screen = (tmp_path / "s.txt").read_text(errors="replace")
    if route == "raw":
        assert r.returncode == 1 and "Invalid diameter in set command" in screen
    else:
        assert r.returncode == 0, screen[-2000:]
        assert float(r.stdout.split("SET", 1)[1]) == 0.00105
