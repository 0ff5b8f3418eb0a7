"""Dump formats beyond plain text: LIGGGHTS `dump custom/vtk` (real LIGGGHTS), VTK XML variants (written by
pyvista/VTK), gzip, per-processor files (real LIGGGHTS under mpirun, and split by hand), format detection,
and the messages for files that are not particle dumps.

The central check: one LIGGGHTS run (tests/data/liggghts_vtk/in.vtk_and_text) writes the same particles as a
text dump and as custom/vtk in every flavour; every route gives the same frames to the precision written.
"""
from __future__ import annotations

import gzip
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from reftri.io.dumps import DumpError, DumpWarning, dump_files, iter_dump_frames, read_dump
from reftri.io.sniff import sniff

DATA = Path(__file__).parent / "data"
LIGGGHTS = Path("/usr/bin/liggghts")
MPIRUN = shutil.which("mpirun")
DT = 1e-5
STEPS = list(range(0, 2001, 400))


def _frame_text(step, columns, rows, bounds=((0, 1), (0, 1), (0, 1)), flags="ff ff ff"):
    out = ["ITEM: TIMESTEP", str(step), "ITEM: NUMBER OF ATOMS", str(len(rows)), f"ITEM: BOX BOUNDS {flags}"]
    out += [f"{lo:g} {hi:g}" for lo, hi in bounds]
    out.append("ITEM: ATOMS " + " ".join(columns))
    out += [" ".join(f"{v:.17g}" if not isinstance(v, str) else v for v in r) for r in rows]
    return "\n".join(out) + "\n"


def _rows(ids, step=0):
    return [[i, 1, 0.01 * i + 1e-4 * step, 0.02 * i, 0.03 * i, 0.1 * i, -0.2, 0.3, 0.004] for i in ids]


COLS = ["id", "type", "x", "y", "z", "vx", "vy", "vz", "radius"]


# ------------------------------------------------------------------------------ the real LIGGGHTS run
@pytest.fixture(scope="module")
def vtk_run(tmp_path_factory):
    if not LIGGGHTS.exists():
        pytest.skip("LIGGGHTS is not installed at /usr/bin/liggghts")
    d = tmp_path_factory.mktemp("vtk_run")
    src = DATA / "liggghts_vtk"
    for f in src.iterdir():
        shutil.copy(f, d / f.name)
    (d / "post").mkdir()
    res = subprocess.run([str(LIGGGHTS), "-in", "in.vtk_and_text", "-log", "log.txt", "-screen", "screen.txt"],
                         cwd=d, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, (d / "screen.txt").read_text()[-2000:]
    return d / "post"


@pytest.mark.liggghts
def test_files_found_by_content(vtk_run):
    kinds = {f.name: sniff(f).kind for f in vtk_run.iterdir()}
    assert kinds["dump.400.liggghts"] == "text_dump"
    assert kinds["chute_400.vtk"] == kinds["bin_400.vtk"] == kinds["chute_mesh400.vtk"] == "vtk_legacy"
    assert kinds["xml_400.vtp"] == kinds["xml_400.vtu"] == kinds["xml_boundingBox_400.vtr"] == "vtk_xml"
    assert kinds["dump400.stl"] == "mesh"
    # a glob that also matches the bounding boxes and the mesh dump keeps the particle files only
    assert [f.name for f in dump_files(vtk_run / "chute_*.vtk")] == [f"chute_{s}.vtk" for s in STEPS]
    # `dump*` matches the text dumps and the STL meshes: the meshes are left aside
    assert [f.name for f in dump_files(vtk_run / "dump*")] == [f"dump.{s}.liggghts" for s in STEPS]
    # a directory with several particle series must be told which one
    with pytest.raises(DumpError, match="5 different series"):
        dump_files(vtk_run)
    assert [f.name for f in dump_files(vtk_run, name_pattern="xml_*.vtp")] == [f"xml_{s}.vtp" for s in STEPS]


@pytest.mark.liggghts
def test_vtk_routes_give_the_text_dump_fields(vtk_run):
    text = list(iter_dump_frames(vtk_run / "dump.*.liggghts", timestep=DT))
    assert [f.step for f in text] == STEPS
    crossed = any(np.any((f.x[:, 0] < 0) | (f.x[:, 0] > 0.1)) for f in text)  # unwrapped x beyond the box
    assert crossed, "the run must move particles through the periodic boundary"
    routes = {
        "chute_*.vtk": 5e-6,  # legacy ASCII: POINTS written with 6 significant digits
        "bin_*.vtk": 1e-7,  # legacy binary: float32 POINTS
        "xml_*.vtp": 1e-7,  # XML ASCII: float32 POINTS, all digits
        "xml_*.vtu": 1e-7,  # XML binary (base64)
    }
    for pattern, rel in routes.items():
        frames = list(iter_dump_frames(vtk_run / pattern, timestep=DT))
        assert [f.step for f in frames] == STEPS, pattern
        for t, v in zip(text, frames):
            assert v.ids.tolist() == t.ids.tolist(), pattern
            assert v.time == pytest.approx(t.time)
            box = v.extra["box"]
            assert box is not None and np.allclose(box.lengths, [0.1, 0.05, 0.1])
            # unwrapped with the image flags and the bounding-box file, like the text dump
            np.testing.assert_allclose(v.x, t.x, rtol=0, atol=rel * 0.2, err_msg=pattern)
            np.testing.assert_allclose(v.v, t.v, rtol=1e-9, atol=1e-12, err_msg=pattern)
            np.testing.assert_allclose(v.radii, t.radii, rtol=1e-9)
            assert v.extra["type"].tolist() == t.extra["type"].tolist()
            np.testing.assert_array_equal(v.extra["coordination"], t.extra["coordination"])
    # the tutorial column list: forces and angular velocities under the text dump's names
    full = list(iter_dump_frames(vtk_run / "chute_*.vtk", timestep=DT))
    for t, v in zip(text, full):
        for name in ("fx", "fy", "fz", "omegax", "omegay", "omegaz"):
            np.testing.assert_allclose(v.extra[name], t.extra[name], rtol=1e-9, atol=1e-12)


@pytest.mark.liggghts
def test_vtk_without_bounding_box_file_needs_it_for_image_flags(vtk_run, tmp_path):
    shutil.copy(vtk_run / "chute_800.vtk", tmp_path / "chute_800.vtk")
    with pytest.raises(DumpError, match=r"image flags need the box.*chute_boundingBox_800.vtk, which is missing"):
        read_dump(tmp_path / "chute_800.vtk")


@pytest.mark.liggghts
def test_cli_on_vtk_series_and_mesh_named_explicitly(vtk_run, tmp_path, capsys):
    from reftri.cli import main

    rc = main(["dumps", str(vtk_run / "xml_*.vtu"), "--out", str(tmp_path / "o"), "--timestep", str(DT),
               "--count", "40", "--edge-diameters", "3", "--keep-rattlers"])
    assert rc == 0
    lines = (tmp_path / "o" / "stats.csv").read_text().splitlines()
    assert len(lines) == 1 + len(STEPS)
    with pytest.raises(DumpError, match=r"not a particle dump: a mesh \(2 polygons\)"):
        read_dump(vtk_run / "chute_mesh400.vtk")
    with pytest.raises(DumpError, match="not a particle dump: an ASCII STL mesh"):
        read_dump(vtk_run / "dump400.stl")


# --------------------------------------------------------------------------- VTK XML variants (pyvista)
def _particles(n=30, seed=3):
    rng = np.random.default_rng(seed)
    x = rng.random((n, 3))
    return rng.permutation(n) + 1, x, rng.normal(size=(n, 3)), rng.uniform(0.01, 0.02, n)


@pytest.mark.parametrize("ext,compression", [("vtu", None), ("vtu", "zlib"), ("vtu", "lzma"), ("vtp", "zlib"),
                                             ("vtk", None)])
def test_vtk_files_written_by_vtk_itself(tmp_path, ext, compression):
    pv = pytest.importorskip("pyvista")
    ids, x, v, r = _particles()
    cloud = pv.PolyData(x)
    if ext == "vtu":
        cloud = cloud.cast_to_unstructured_grid()
    cloud.point_data["id"] = ids.astype(np.int32)
    cloud.point_data["v"] = v
    cloud.point_data["radius"] = r
    cloud.point_data["c_contacts"] = np.arange(len(ids), dtype=float)
    path = tmp_path / f"p_100.{ext}"
    kw = {} if ext == "vtk" else {"compression": compression}
    cloud.save(path, binary=True, **kw)
    (fr,) = read_dump(path, dim=3)
    order = np.argsort(ids)
    assert fr.step == 100 and fr.ids.tolist() == sorted(ids.tolist())
    np.testing.assert_allclose(fr.x, x[order], rtol=1e-6)  # float32 or float64 points
    np.testing.assert_array_equal(fr.v, v[order])
    np.testing.assert_array_equal(fr.radii, r[order])
    np.testing.assert_array_equal(fr.extra["coordination"], np.arange(len(ids), dtype=float)[order])


def test_truncated_vtk_is_an_error_when_finished_and_pending_when_watched(tmp_path):
    pv = pytest.importorskip("pyvista")
    from reftri.io.dumps import DumpWatcher

    ids, x, v, r = _particles(200)
    cloud = pv.PolyData(x)
    cloud.point_data["id"] = ids.astype(np.int32)
    cloud.point_data["radius"] = r
    full = tmp_path / "full_10.vtp"
    cloud.save(full, binary=True, compression=None)
    data = full.read_bytes()
    d = tmp_path / "w"
    d.mkdir()
    cut = d / "p_10.vtp"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(DumpError, match="truncated VTK XML file"):
        read_dump(cut)
    folder, single = DumpWatcher(d), DumpWatcher(cut)
    assert folder.poll() == [] and single.poll() == []
    assert "no closing </VTKFile>" in (single.pending or "")
    cut.write_bytes(data)
    (a,), (b,) = folder.poll(), single.poll()
    assert a.n == b.n == 200


# ------------------------------------------------------------------------------------------------ gzip
def test_gzip_dumps_read_like_plain(tmp_path):
    text = _frame_text(0, COLS, _rows([3, 1, 2])) + _frame_text(10, COLS, _rows([1, 2, 3], 10))
    plain = tmp_path / "dump.liggghts"
    plain.write_text(text)
    gz = tmp_path / "dump.liggghts.gz"
    gz.write_bytes(gzip.compress(text.encode()))
    a, b = read_dump(plain), read_dump(gz)
    assert [f.step for f in b] == [0, 10]
    for fa, fb in zip(a, b):
        np.testing.assert_array_equal(fa.x, fb.x)
    # two gzip members (e.g. `cat a.gz b.gz`), and a series of per-step .gz files
    two = tmp_path / "two.gz"
    two.write_bytes(gzip.compress(text[: text.index("ITEM: TIMESTEP", 5)].encode())
                    + gzip.compress(text[text.index("ITEM: TIMESTEP", 5):].encode()))
    assert [f.step for f in read_dump(two)] == [0, 10]
    s = tmp_path / "series"
    s.mkdir()
    for step in (0, 5, 20):
        (s / f"dump.{step}.liggghts.gz").write_bytes(gzip.compress(_frame_text(step, COLS, _rows([1, 2])).encode()))
    assert [f.step for f in iter_dump_frames(s)] == [0, 5, 20]
    # a gzip file cut short: the error says so
    cut = tmp_path / "cut.gz"
    cut.write_bytes(gz.read_bytes()[:-30])
    with pytest.raises(DumpError, match="truncated|ends early"):
        read_dump(cut)


# ----------------------------------------------------------------------------------- per-processor files
def test_per_processor_files_are_joined(tmp_path):
    ids = list(range(1, 11))
    for step in (0, 100, 200):
        rows = _rows(ids, step)
        (tmp_path / f"dump.{step}.0.liggghts").write_text(_frame_text(step, COLS, rows[::2]))
        (tmp_path / f"dump.{step}.1.liggghts").write_text(_frame_text(step, COLS, rows[1::2]))
        (tmp_path / f"whole.{step}.liggghts").write_text(_frame_text(step, COLS, rows))
    joined = list(iter_dump_frames(tmp_path / "dump.*.*.liggghts"))
    whole = list(iter_dump_frames(tmp_path / "whole.*.liggghts"))
    assert [f.step for f in joined] == [0, 100, 200]
    for a, b in zip(joined, whole):
        assert a.ids.tolist() == b.ids.tolist() == ids
        np.testing.assert_array_equal(a.x, b.x)
    # one processor's file of a step missing
    (tmp_path / "dump.100.1.liggghts").unlink()
    with pytest.raises(DumpError, match="step 100 is in 1 per-processor files .* the first step was in 2"):
        list(iter_dump_frames(tmp_path / "dump.*.*.liggghts"))


@pytest.mark.liggghts
@pytest.mark.skipif(MPIRUN is None, reason="mpirun is not installed")
def test_real_per_processor_dumps_under_mpirun(tmp_path):
    if not LIGGGHTS.exists():
        pytest.skip("LIGGGHTS is not installed at /usr/bin/liggghts")
    src = (DATA / "liggghts_vtk" / "in.vtk_and_text").read_text()
    keep = [ln for ln in src.splitlines() if not ln.startswith(("dump", "fix plate", "fix walls"))]
    keep.insert(next(i for i, ln in enumerate(keep) if ln.startswith("create_box")), "processors 2 1 1")
    keep.insert(len(keep) - 1, "dump pp all custom 400 post/dump.*.%.liggghts id type x y z ix iy iz vx vy vz radius")
    keep.insert(len(keep) - 1, "dump mf all custom 400 post/multi.%.liggghts id type x y z ix iy iz vx vy vz radius")
    keep.insert(len(keep) - 1, "dump one all custom 400 post/one.*.liggghts id type x y z ix iy iz vx vy vz radius")
    (tmp_path / "in.mpi").write_text("\n".join(keep) + "\n")
    (tmp_path / "post").mkdir()
    res = subprocess.run([MPIRUN, "--allow-run-as-root", "-np", "2", str(LIGGGHTS), "-in", "in.mpi", "-log", "log.txt",
                          "-screen", "screen.txt"], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    post = tmp_path / "post"
    counts = [int(p.read_text().split("\n")[3]) for p in sorted(post.glob("dump.400.*.liggghts"))]
    assert len(counts) == 2 and min(counts) > 0, counts  # both processors hold atoms
    one = list(iter_dump_frames(post / "one.*.liggghts"))
    for pattern in ("dump.*.*.liggghts", "multi.*.liggghts"):
        joined = list(iter_dump_frames(post / pattern))
        assert [f.step for f in joined] == [f.step for f in one] == STEPS, pattern
        for a, b in zip(joined, one):
            assert a.ids.tolist() == b.ids.tolist()
            np.testing.assert_array_equal(a.x, b.x)
            np.testing.assert_array_equal(a.v, b.v)


# ------------------------------------------------------------------------------------ detection, messages
@pytest.mark.parametrize("content,match", [
    ("ITEM: TIMESTEP\n0\nITEM: NUMBER OF ENTRIES\n2\nITEM: BOX BOUNDS ff ff ff\n0 1\n0 1\n0 1\nITEM: ENTRIES c_1\n1\n2\n",
     "'dump local' file"),
    ("3\n Atoms. Timestep: 0\n1 0 0 0\n", "'dump xyz' file"),
    ("LIGGGHTS data file\n\n4 atoms\n1 atom types\n0 1 xlo xhi\n", "data file"),
    ('<?xml version="1.0"?>\n<VTKFile type="Collection" version="0.1">\n<Collection>\n', "ParaView collection"),
    ("\x00" * 5000, "only NUL bytes"),
])
def test_known_kinds_that_are_not_read_are_named(tmp_path, content, match):
    f = tmp_path / "file.dat"
    f.write_text(content) if not content.startswith("\x00") else f.write_bytes(content.encode())
    with pytest.raises(DumpError, match=match):
        read_dump(f)


def test_nul_bytes_report_the_line_where_they_are(tmp_path):
    text = _frame_text(0, COLS, _rows(range(1, 40)))
    lines = text.split("\n")
    good = "\n".join(lines[:25]) + "\n"
    f = tmp_path / "nul.liggghts"
    f.write_bytes(good.encode() + b"\x00" * 300 + "\n".join(lines[30:]).encode())
    with pytest.raises(DumpError, match="NUL bytes") as err:
        read_dump(f)
    assert err.value.line == 26
    # zero-filled blocks after the last complete frame (a crash): named at their line
    g = tmp_path / "tail.liggghts"
    g.write_bytes(text.encode() + b"\x00" * 4096)
    with pytest.raises(DumpError, match="NUL bytes") as err:
        read_dump(g)
    assert err.value.line == text.count("\n") + 1
    # NUL bytes before the first frame
    h = tmp_path / "head.liggghts"
    h.write_bytes(b"\x00" * 10 + text.encode())
    with pytest.raises(DumpError, match="NUL bytes") as err:
        read_dump(h)
    assert err.value.line == 1


def test_duplicate_type_column_of_the_tutorials(tmp_path):
    cols = ["id", "type", "type", "x", "y", "z", "radius"]
    rows = [[1, 2, 2, 0.1, 0.2, 0.3, 0.01], [2, 1, 1, 0.4, 0.5, 0.6, 0.01]]
    (fr,) = read_dump(_write(tmp_path / "tt", _frame_text(0, cols, rows)))
    assert fr.extra["type"].tolist() == [2, 1]
    cols = ["id", "type", "x", "y", "z", "y", "radius"]  # a position column named twice, different values
    rows = [[1, 2, 0.1, 0.2, 0.3, 0.25, 0.01]]
    with pytest.raises(DumpError, match="column 'y' appears twice .* with different values"):
        read_dump(_write(tmp_path / "yy", _frame_text(0, cols, rows)))


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


# ------------------------------------------------------------------------------------------ assumptions
def test_assumptions_recorded_once_on_the_first_frame(tmp_path):
    pos_only = ["id", "x", "y", "z", "radius"]
    text = "".join(_frame_text(s, pos_only, [[1, 0.1 + s * 1e-3, 0.2, 0.3, 0.01], [2, 0.4, 0.5, 0.6, 0.01]])
                   for s in (0, 10, 20))
    frames = read_dump(_write(tmp_path / "p", text))
    keys = [k for k, _ in frames[0].extra["assumptions"]]
    assert keys == ["rates_per_step"]  # (a missing contact count is the Tracker's to judge)
    assert all("assumptions" not in f.extra for f in frames[1:])
    frames = read_dump(tmp_path / "p", timestep=1e-5)
    assert "assumptions" not in frames[0].extra
    with_contacts = _frame_text(0, COLS + ["c_contacts"], [r + [3] for r in _rows([1, 2])])
    (fr,) = read_dump(_write(tmp_path / "c", with_contacts))
    assert [k for k, _ in fr.extra["assumptions"]] == ["time_is_step"]
    np.testing.assert_array_equal(fr.extra["coordination"], [3, 3])
    (fr,) = read_dump(tmp_path / "c", timestep=1e-5)
    assert "assumptions" not in fr.extra


def _series(tmp_path: Path, columns, rows_of) -> Path:
    d = tmp_path / "series"
    d.mkdir()
    rng = np.random.default_rng(5)
    base = rng.random((60, 2)) * 0.1
    for k, step in enumerate((0, 100, 200, 300)):
        rows = rows_of(base, step, k)
        (d / f"dump.{step}.liggghts").write_text(_frame_text(step, columns, rows))
    return d


def test_cli_warns_once_about_rates_per_step_and_rattlers(tmp_path, capsys):
    from reftri.cli import main

    def rows_of(base, step, k):
        return [[i + 1, base[i, 0] * (1 + 0.01 * k), base[i, 1], 0.0, 0.004] for i in range(len(base))]

    d = _series(tmp_path, ["id", "x", "y", "z", "radius"], rows_of)
    rc = main(["dumps", str(d), "--out", str(tmp_path / "o"), "--count", "30", "--edge-diameters", "4", "--seed", "1"])
    err = capsys.readouterr().err
    assert rc == 0
    assert err.count("reftri: warning: no velocity columns and no time step") == 1
    assert "rates from position increments (and time integrals) are per step" in err
    assert err.count("rattlers cannot be excluded") == 1
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert set(summary["assumptions"]) == {"rates_per_step", "rattlers_not_excluded"}
    # told the time step and that rattlers are kept: nothing assumed, nothing said
    rc = main(["dumps", str(d), "--out", str(tmp_path / "o2"), "--count", "30", "--edge-diameters", "4",
               "--timestep", "1e-5", "--keep-rattlers"])
    err = capsys.readouterr().err
    assert rc == 0 and "reftri: warning" not in err


# ---------------------------------------------------------------------------------- errors of the CLI
def test_out_of_order_steps_advice_and_flag(tmp_path, capsys):
    from reftri.cli import main

    d = tmp_path / "d"
    d.mkdir()
    rng = np.random.default_rng(1)
    x = rng.random((50, 2)) * 0.1
    for name, step in (("dump.1.liggghts", 500), ("dump.2.liggghts", 0), ("dump.3.liggghts", 100)):
        rows = [[i + 1, 1, x[i, 0] + 1e-5 * step, x[i, 1], 0.0, 1.0, 0, 0, 0.004] for i in range(50)]
        (d / name).write_text(_frame_text(step, COLS, rows))
    rc = main(["dumps", str(d), "--out", str(tmp_path / "o"), "--count", "20", "--edge-diameters", "4"])
    err = capsys.readouterr().err
    assert rc == 1 and "step 0 does not come after step 500" in err and "--no-check-order" in err
    rc = main(["dumps", str(d), "--out", str(tmp_path / "o2"), "--count", "20", "--edge-diameters", "4",
               "--no-check-order", "--rate", "velocity"])
    assert rc == 0


def test_watch_on_a_folder_that_does_not_exist(tmp_path, capsys):
    from reftri.cli import main

    rc = main(["watch", str(tmp_path / "no" / "such"), "--out", str(tmp_path / "o"), "--idle-timeout", "0.2"])
    err = capsys.readouterr().err
    assert rc == 1
    assert "no such directory" in err and "no frames with particles found" not in err
    # its parent exists: a file of that name may still appear, so watch waits; then says what did not appear
    rc = main(["watch", str(tmp_path / "nosuch"), "--out", str(tmp_path / "o"), "--idle-timeout", "0.2"])
    err = capsys.readouterr().err
    assert rc == 1 and f"{tmp_path / 'nosuch'} does not exist" in err and "no frames with particles" not in err


@pytest.mark.parametrize("content,match", [
    (None, r"boundary.txt: no such file"),
    ("step time H v_bc\n0 0 1.0 0.1\n10 1e-4 0.99x 0.1\n20 2e-4 0.98 0.1\n",
     r"boundary.txt, line 3: '0.99x' in column 'H' is not a number"),
    ("step time H v_bc\n0 0 1.0 0.1\n10 1e-4 0.99\n20 2e-4 0.98 0.1\n",
     r"boundary.txt, line 3: 3 fields, the header \(line 1\) has 4"),
])
def test_boundary_table_errors_are_messages(tmp_path, capsys, content, match):
    from reftri.cli import main

    table = tmp_path / "boundary.txt"
    if content is not None:
        table.write_text(content)
    d = _series(tmp_path, COLS, lambda base, step, k: [[i + 1, 1, base[i, 0], base[i, 1], 0, 1, 0, 0, 0.004]
                                                       for i in range(len(base))])
    rc = main(["dumps", str(d), "--out", str(tmp_path / "o"), "--boundary", str(table), "--count", "20"])
    err = capsys.readouterr().err
    assert rc == 1 and "Traceback" not in err
    import re

    assert re.search(r"reftri dumps: error: .*" + match, err), err


def test_wrapped_vtk_positions_warn_once(tmp_path):
    pv = pytest.importorskip("pyvista")
    ids, x, v, r = _particles()
    for step in (0, 10):
        cloud = pv.PolyData(x)
        cloud.point_data["id"] = ids.astype(np.int32)
        cloud.point_data["radius"] = r
        cloud.save(tmp_path / f"noimg_{step}.vtp", binary=True)
        pv.RectilinearGrid(np.array([0.0, 1.0]), np.array([0.0, 1.0]), np.array([0.0, 1.0])).save(
            tmp_path / f"noimg_boundingBox_{step}.vtr")
    with pytest.warns(DumpWarning, match="wrapped into the box if it is periodic") as rec:
        frames = list(iter_dump_frames(tmp_path / "noimg_*.vtp"))
    assert len(frames) == 2 and len([w for w in rec if issubclass(w.category, DumpWarning)]) == 1


@pytest.mark.liggghts
def test_real_liggghts_vtk_watched_while_running(tmp_path):
    """custom/vtk files read by the watcher while LIGGGHTS writes them: the same frames as read afterwards."""
    from reftri.io.dumps import DumpWatcher

    if not LIGGGHTS.exists():
        pytest.skip("LIGGGHTS is not installed at /usr/bin/liggghts")
    import time as _time

    src = (DATA / "liggghts_vtk" / "in.vtk_and_text").read_text()
    keep = [ln for ln in src.splitlines() if not ln.startswith(("dump", "fix plate", "fix walls", "run"))]
    keep += ["dump a all custom/vtk 1000 post/w_*.vtk id type x y z ix iy iz vx vy vz radius c_contacts",
             "dump b all custom/vtk 1000 post/w_*.vtu id type x y z ix iy iz vx vy vz radius c_contacts",
             "dump_modify b binary yes", "run 80000"]
    (tmp_path / "in.watch").write_text("\n".join(keep) + "\n")
    (tmp_path / "post").mkdir()
    proc = subprocess.Popen([str(LIGGGHTS), "-in", "in.watch", "-log", "log.txt", "-screen", "screen.txt"],
                            cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    got = {".vtk": [], ".vtu": []}
    watchers = {ext: DumpWatcher(tmp_path / "post" / f"w_*{ext}", timestep=DT) for ext in got}
    polls_while_running = 0
    try:
        deadline = _time.monotonic() + 240
        while _time.monotonic() < deadline:
            finished = proc.poll() is not None
            for ext, w in watchers.items():
                got[ext] += w.poll(final=finished)
            polls_while_running += not finished
            if finished:
                break
            _time.sleep(0.002)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
    assert proc.returncode == 0
    assert polls_while_running > 0
    for ext, frames in got.items():
        ref = list(iter_dump_frames(tmp_path / "post" / f"w_*{ext}", timestep=DT))
        assert len(ref) == 81 and [f.step for f in frames] == [f.step for f in ref], ext
        for g, r in zip(frames, ref):
            assert g.ids.tolist() == r.ids.tolist()
            np.testing.assert_array_equal(g.x, r.x)


@pytest.mark.liggghts
def test_every_prefix_of_a_vtk_file_is_incomplete_or_the_whole_frame(vtk_run):
    """What a watcher may see while LIGGGHTS writes a file: never a wrong frame, never an error."""
    from reftri.io.dump_base import Incomplete
    from reftri.io.dump_vtk import raw_from_vtk, read_vtk_bytes

    for name in ("chute_800.vtk", "bin_800.vtk", "xml_800.vtp", "xml_800.vtu"):
        path = vtk_run / name
        data = path.read_bytes()
        full = raw_from_vtk(read_vtk_bytes(data, str(path)), path)
        cuts = sorted(set(range(0, len(data), max(1, len(data) // 400))) | set(range(0, 40)) | {len(data) - 1})
        for k in cuts:
            try:
                raw = raw_from_vtk(read_vtk_bytes(data[:k], str(path)), path, final=False)
            except Incomplete:
                continue
            assert raw.columns == full.columns, (name, k)
            for a, b in zip(raw.arrays, full.arrays):
                np.testing.assert_array_equal(a, b, err_msg=f"{name} cut at {k}")
