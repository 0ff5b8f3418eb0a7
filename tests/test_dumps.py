"""Tests of reftri.io.dumps: LIGGGHTS `dump custom` files -> Frames.

Real dumps: a short LIGGGHTS run (marked `liggghts`) and two small fixtures in
tests/data/dumps written by LIGGGHTS 3.8.0. Broken dumps are written by hand in
tmp dirs. The watch tests write dumps in a background thread the way LIGGGHTS
does (final name, 4 KiB chunks, no rename) while the watcher reads them.
"""
from __future__ import annotations

import pickle
import subprocess
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from reftri.core.frame import Frame
from reftri.io.dumps import (
    Box,
    DumpError,
    DumpWarning,
    DumpWatcher,
    dump_files,
    iter_dump_frames,
    read_dump,
    watch_dumps,
)

DATA = Path(__file__).parent / "data" / "dumps"
LIGGGHTS = Path("/usr/bin/liggghts")


# --------------------------------------------------------------- helpers
def frame_text(step, columns, rows, *, flags="ff ff ff", bounds=((0, 1), (0, 1), (0, 1)), tilt=None, natoms=None):
    """One frame as LIGGGHTS writes it (trailing space on each line). Rows start at line 10."""
    n = len(rows) if natoms is None else natoms
    out = ["ITEM: TIMESTEP", str(step), "ITEM: NUMBER OF ATOMS", str(n)]
    if tilt is None:
        out.append(f"ITEM: BOX BOUNDS {flags}")
        out += [f"{lo:g} {hi:g}" for lo, hi in bounds]
    else:
        out.append(f"ITEM: BOX BOUNDS xy xz yz {flags}")
        out += [f"{lo:.17g} {hi:.17g} {t:.17g}" for (lo, hi), t in zip(bounds, tilt)]
    out.append("ITEM: ATOMS " + " ".join(columns) + " ")
    for r in rows:
        out.append(" ".join(v if isinstance(v, str) else f"{v:.17g}" for v in r) + " ")
    return "\n".join(out) + "\n"


def simple_rows(ids, step=0, z=None):
    """Rows of `id type x y z vx vy vz radius` for the given ids."""
    rows = []
    for i in ids:
        zz = 0.1 * i if z is None else z
        rows.append([i, 1, 0.01 * i + 0.001 * step, 0.02 * i, zz, 0.1 * i, -0.2, 0.0 if z is not None else 0.3, 0.005])
    return rows


COLS = ["id", "type", "x", "y", "z", "vx", "vy", "vz", "radius"]


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def expect_error(path, match, line=None, **kw):
    with pytest.raises(DumpError, match=match) as info:
        read_dump(path, **kw)
    err = info.value
    assert err.path == str(path)
    assert str(path) in str(err)
    if line is not None:
        assert err.line == line, str(err)
        assert f"line {line}" in str(err)
    return err


# ------------------------------------------------------------ parsing
def test_columns_any_order_rows_sorted_by_id(tmp_path):
    cols = ["radius", "vz", "id", "x", "vx", "type", "y", "z", "vy"]
    ids = [7, 3, 11, 1, 5]
    rows = []
    for i in ids:
        rows.append([0.001 * i, 0.3 * i, i, 0.1 * i, 0.2 * i, 2, 0.01 * i, 0.5, -0.1 * i])
    f = write(tmp_path / "d.liggghts", frame_text(1200, cols, rows))
    (fr,) = read_dump(f, timestep=1e-5)
    assert isinstance(fr, Frame)
    assert fr.ids.tolist() == [1, 3, 5, 7, 11]
    i = fr.ids.astype(float)
    np.testing.assert_allclose(fr.x, np.column_stack([0.1 * i, 0.01 * i, np.full(5, 0.5)]))
    np.testing.assert_allclose(fr.v, np.column_stack([0.2 * i, -0.1 * i, 0.3 * i]))
    np.testing.assert_allclose(fr.radii, 0.001 * i)
    assert fr.step == 1200 and fr.time == pytest.approx(1200 * 1e-5)
    assert fr.extra["type"].dtype == np.int64 and fr.extra["type"].tolist() == [2] * 5
    assert isinstance(fr.extra["box"], Box) and fr.extra["box"].boundary == ("ff", "ff", "ff")
    assert fr.extra["dump_line"] == 1
    assert str(f) in fr.source


def test_time_defaults_to_step_and_lammps_time_item(tmp_path):
    f = write(tmp_path / "a", frame_text(40, COLS, simple_rows([1, 2, 3])))
    assert read_dump(f)[0].time == 40.0
    # LAMMPS `dump_modify time yes units yes` adds items before TIMESTEP
    text = "ITEM: UNITS\nsi\nITEM: TIME\n0.25\n" + frame_text(40, COLS, simple_rows([1, 2, 3]))
    g = write(tmp_path / "b", text)
    assert read_dump(g)[0].time == 0.25
    assert read_dump(g, timestep=1e-3)[0].time == pytest.approx(0.04)  # explicit dt wins


def test_diameter_column_and_extra_columns(tmp_path):
    cols = ["id", "x", "y", "z", "diameter", "c_cn", "mass"]
    rows = [[2, 0, 0, 0, 0.01, 4, 1e-3], [1, 1, 1, 1, 0.02, 3, 2e-3]]
    (fr,) = read_dump(write(tmp_path / "d", frame_text(0, cols, rows)))
    np.testing.assert_allclose(fr.radii, [0.01, 0.005])
    np.testing.assert_allclose(fr.extra["c_cn"], [3, 4])
    np.testing.assert_allclose(fr.extra["mass"], [2e-3, 1e-3])


def test_position_only_dump_has_no_velocity(tmp_path):
    rows = [[i, 0.1 * i, 0.2, 0.3, 0.01] for i in (3, 1, 2)]
    (fr,) = read_dump(write(tmp_path / "p", frame_text(5, ["id", "x", "y", "z", "radius"], rows)))
    assert fr.v is None and fr.ids.tolist() == [1, 2, 3]


def test_multi_frame_file_and_particles_appearing_disappearing(tmp_path):
    text = (
        frame_text(0, COLS, simple_rows([1, 2, 3, 4]))
        + frame_text(100, COLS, simple_rows([2, 3, 4, 5, 6], 100))  # 1 leaves, 5 and 6 come
        + frame_text(200, COLS, simple_rows([6, 2], 200))
        + frame_text(300, COLS, [])  # everything gone: legal, empty frame
    )
    frames = read_dump(write(tmp_path / "m", text))
    assert [f.step for f in frames] == [0, 100, 200, 300]
    assert [f.ids.tolist() for f in frames] == [[1, 2, 3, 4], [2, 3, 4, 5, 6], [2, 6], []]
    assert frames[3].n == 0 and frames[3].x.shape == (0, 3)
    np.testing.assert_allclose(frames[2].x[:, 0], [0.02 + 0.2, 0.06 + 0.2])


def test_blank_and_crlf_lines_tolerated_between_frames(tmp_path):
    text = frame_text(0, COLS, simple_rows([1, 2])) + "\n\n" + frame_text(1, COLS, simple_rows([1, 2]))
    assert len(read_dump(write(tmp_path / "b", text))) == 2
    crlf = tmp_path / "crlf"
    crlf.write_bytes(text.replace("\n", "\r\n").encode())
    frames = read_dump(crlf)
    assert len(frames) == 2 and frames[1].ids.tolist() == [1, 2]


def test_last_line_without_newline_is_truncation(tmp_path):
    # LIGGGHTS ends every line with a newline: a last line without one was cut
    # (possibly inside a number, "0.0123" -> "0.01"), so it is not trusted
    text = frame_text(0, COLS, simple_rows([1, 2, 3])).rstrip("\n")
    expect_error(write(tmp_path / "n", text), "truncated frame: .*file ends after 2 rows and an incomplete line", line=1)
    text = frame_text(0, COLS, simple_rows([1, 2, 3])) + "ITEM: TIMES"
    expect_error(write(tmp_path / "m", text), "truncated file: the last line has no end-of-line", line=13)


# --------------------------------------------------------- coordinates
def test_scaled_coordinates_orthogonal(tmp_path):
    bounds = ((-1, 3), (0, 2), (10, 11))
    rows = [[1, 0.25, 0.5, 0.0, 0.1], [2, 1.0, 0.0, 0.5, 0.1]]
    (fr,) = read_dump(write(tmp_path / "s", frame_text(0, ["id", "xs", "ys", "zs", "radius"], rows, bounds=bounds)))
    np.testing.assert_allclose(fr.x, [[0.0, 1.0, 10.0], [3.0, 0.0, 10.5]])


def test_image_flags_unwrap_orthogonal(tmp_path):
    bounds = ((0, 2), (0, 1), (0, 1))
    cols = ["ix", "id", "x", "y", "z", "iy", "iz", "radius"]
    rows = [[1, 1, 0.5, 0.5, 0.5, 0, 0, 0.1], [-2, 2, 1.5, 0.2, 0.3, 3, 0, 0.1]]
    (fr,) = read_dump(write(tmp_path / "i", frame_text(0, cols, rows, flags="pp pp ff", bounds=bounds)))
    np.testing.assert_allclose(fr.x, [[2.5, 0.5, 0.5], [1.5 - 4.0, 3.2, 0.3]])


def test_scaled_with_image_flags_triclinic(tmp_path):
    # box edges a=(lx,0,0), b=(xy,ly,0), c=(xz,yz,lz); the dump lists the bounding box
    lo, hi, (xy, xz, yz) = np.array([0.0, 0.0, 0.0]), np.array([1.0, 2.0, 3.0]), (0.2, -0.3, 0.1)
    bounds = (
        (lo[0] + min(0, xy, xz, xy + xz), hi[0] + max(0, xy, xz, xy + xz)),
        (lo[1] + min(0, yz), hi[1] + max(0, yz)),
        (lo[2], hi[2]),
    )
    H = np.array([[1.0, xy, xz], [0, 2.0, yz], [0, 0, 3.0]])
    s = np.array([[0.5, 0.25, 0.1], [0.9, 0.9, 0.9]])
    img = np.array([[1, 0, -1], [0, 2, 1]])
    rows = [[i + 1, *s[i], *img[i], 0.05] for i in range(2)]
    f = write(tmp_path / "t", frame_text(0, ["id", "xs", "ys", "zs", "ix", "iy", "iz", "radius"], rows, flags="pp pp pp", bounds=bounds, tilt=(xy, xz, yz)))
    (fr,) = read_dump(f)
    box = fr.extra["box"]
    assert box.triclinic and box.tilt == (xy, xz, yz)
    np.testing.assert_allclose(box.lo, lo, atol=1e-15)
    np.testing.assert_allclose(box.hi, hi, atol=1e-15)
    np.testing.assert_allclose(fr.x, lo + s @ H.T + img @ H.T, atol=1e-14)


def test_unwrapped_columns_preferred_and_image_ignored(tmp_path):
    cols = ["id", "x", "y", "z", "xu", "yu", "zu", "ix", "iy", "iz", "radius"]
    rows = [[1, 0.5, 0.5, 0.5, 7.5, 0.5, 0.5, 7, 0, 0, 0.1]]
    (fr,) = read_dump(write(tmp_path / "u", frame_text(0, cols, rows, flags="pp pp pp")), dim=3)
    np.testing.assert_allclose(fr.x, [[7.5, 0.5, 0.5]])
    assert fr.extra["x"].tolist() == [0.5] and fr.extra["ix"].tolist() == [7]


def test_wrapped_positions_in_periodic_box_warn(tmp_path):
    f = write(tmp_path / "w", frame_text(0, COLS, simple_rows([1, 2]), flags="pp ff ff"))
    with pytest.warns(DumpWarning, match="wrapped"):
        read_dump(f)
    g = write(tmp_path / "nw", frame_text(0, COLS, simple_rows([1, 2]), flags="ff ff ff"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_dump(g)


def test_real_liggghts_periodic_fixture_unwraps_to_xu(tmp_path):
    path = DATA / "periodic.liggghts"
    frames = read_dump(path, timestep=1e-5)
    assert [f.step for f in frames] == [0, 500, 1000, 1500, 2000]
    crossed = False
    for fr in frames:
        assert fr.n == 64 and np.all(np.diff(fr.ids) > 0)
        box = fr.extra["box"]
        x = np.column_stack([fr.extra["x"], fr.extra["y"], fr.extra["z"]])
        image = np.column_stack([fr.extra["ix"], fr.extra["iy"], fr.extra["iz"]])
        np.testing.assert_allclose(fr.x, x + image * box.lengths, atol=1e-9)  # fr.x is xu
        from_scaled = box.from_scaled(np.column_stack([fr.extra["xs"], fr.extra["ys"], fr.extra["zs"]]))
        np.testing.assert_allclose(from_scaled, np.column_stack([fr.extra["x"], fr.extra["y"], fr.extra["z"]]), atol=1e-9)
        crossed |= bool(np.any(fr.extra["ix"] != 0))
        assert fr.v is not None and fr.time == pytest.approx(fr.step * 1e-5)
    assert crossed  # the fixture does exercise the image flags
    # the same positions from x y z + image flags and from xs ys zs + image flags
    text = path.read_text()
    for tag in ("x", "xs"):
        keep = ("id", tag, tag.replace("x", "y"), tag.replace("x", "z"), "ix", "iy", "iz", "radius")
        sub = write(tmp_path / f"{tag}.liggghts", _select_columns(text, keep))
        for a, b in zip(frames, read_dump(sub)):
            np.testing.assert_allclose(b.x, a.x, atol=1e-9)


def _select_columns(text: str, keep) -> str:
    """Rewrite a dump keeping only the columns `keep` (in that order)."""
    out, cols, idx = [], None, None
    for line in text.splitlines():
        if line.startswith("ITEM: ATOMS"):
            cols = line.split()[2:]
            idx = [cols.index(k) for k in keep]
            out.append("ITEM: ATOMS " + " ".join(keep))
        elif idx is not None and line and not line.startswith("ITEM:") and len(line.split()) == len(cols):
            parts = line.split()
            out.append(" ".join(parts[i] for i in idx))
        else:
            if line.startswith("ITEM: TIMESTEP"):
                idx = None
            out.append(line)
    return "\n".join(out) + "\n"


def test_real_liggghts_triclinic_fixture():
    frames = read_dump(DATA / "triclinic.liggghts")
    assert [f.n for f in frames] == [63, 51, 25]  # LIGGGHTS loses atoms in triclinic boxes
    for fr in frames:
        box = fr.extra["box"]
        assert box.triclinic and box.tilt == (0.02, -0.03, 0.01)
        np.testing.assert_allclose(box.lo, (0, 0, 0), atol=1e-15)
        np.testing.assert_allclose(box.hi, (0.1, 0.1, 0.1), atol=1e-15)
        x = np.column_stack([fr.extra["x"], fr.extra["y"], fr.extra["z"]])
        np.testing.assert_allclose(box.from_scaled(np.column_stack([fr.extra["xs"], fr.extra["ys"], fr.extra["zs"]])), x, atol=1e-10)
        np.testing.assert_allclose(box.from_scaled(np.column_stack([fr.extra["xsu"], fr.extra["ysu"], fr.extra["zsu"]])), fr.x, atol=1e-10)


# ------------------------------------------------------------------ dim
def test_dim_forced_auto_and_inconsistent(tmp_path):
    flat = frame_text(0, COLS, simple_rows([1, 2, 3], z=0.0)) + frame_text(10, COLS, simple_rows([1, 2, 3], 10, z=0.0))
    f = write(tmp_path / "flat", flat)
    assert all(fr.dim == 2 for fr in read_dump(f))  # auto: z all equal, vz all zero
    assert all(fr.dim == 3 for fr in read_dump(f, dim=3))
    assert read_dump(f, dim=2)[0].v.shape == (3, 2)
    solid = write(tmp_path / "solid", frame_text(0, COLS, simple_rows([1, 2, 3])))
    assert read_dump(solid)[0].dim == 3
    assert read_dump(solid, dim=2)[0].x.shape == (3, 2)  # forced: z dropped unchecked
    # a flat first frame, then a 3D one: auto mode refuses to guess on
    mixed = write(tmp_path / "mixed", frame_text(0, COLS, simple_rows([1, 2, 3], z=0.0)) + frame_text(10, COLS, simple_rows([1, 2, 3], 10)))
    err = expect_error(mixed, "not planar.*pass dim=3", line=13)
    assert "dim=2 was chosen automatically" in str(err)
    assert [fr.dim for fr in read_dump(mixed, dim=3)] == [3, 3]
    with pytest.raises(ValueError, match="dim must be"):
        read_dump(mixed, dim=1)


def test_no_z_column_means_2d(tmp_path):
    rows = [[1, 0.1, 0.2, 1.0, 0.0, 0.01], [2, 0.3, 0.4, 0.0, 1.0, 0.01]]
    f = write(tmp_path / "xy", frame_text(0, ["id", "x", "y", "vx", "vy", "radius"], rows))
    (fr,) = read_dump(f)
    assert fr.dim == 2 and fr.v.shape == (2, 2)
    expect_error(f, "dim=3 but the frame has no z column", dim=3)


def test_small_read_chunks_give_same_frames_and_lines(tmp_path, monkeypatch):
    from reftri.io import dump_text as dumps

    frames_text = [frame_text(10 * k, COLS, simple_rows(range(1, 8 + k), k)) for k in range(6)]
    bad = simple_rows(range(1, 9))
    bad[3][0] = 2  # duplicate id in the last frame
    text = "".join(frames_text) + frame_text(60, COLS, bad)
    f = write(tmp_path / "m", text)
    with pytest.raises(DumpError) as big:
        read_dump(f)
    good = read_dump(write(tmp_path / "g", "".join(frames_text)))
    for chunk in (64, 999, 4096):
        monkeypatch.setattr(dumps, "_CHUNK", chunk)
        with pytest.raises(DumpError) as small:
            read_dump(f)
        assert str(small.value) == str(big.value) and "id 2 at lines" in str(small.value)
        again = read_dump(tmp_path / "g")
        assert [a.step for a in again] == [a.step for a in good]
        for a, b in zip(again, good):
            np.testing.assert_array_equal(a.x, b.x)
            assert a.extra["dump_line"] == b.extra["dump_line"]


# --------------------------------------------------------------- errors
def test_truncated_frame_before_next_frame(tmp_path):
    text = frame_text(0, COLS, simple_rows([1, 2, 3])) + frame_text(100, COLS, simple_rows([1, 2]), natoms=3) + frame_text(200, COLS, simple_rows([1, 2, 3]))
    f = write(tmp_path / "trunc", text)
    # frame 2 starts at line 13; its rows at 22, 23; line 24 is already the next ITEM: TIMESTEP
    err = expect_error(f, "truncated frame: step 100 .*declares 3 atoms.*only 2 rows follow", line=24)
    assert "line 13" in err.reason and "line 15" in err.reason


def test_truncated_last_frame_strict(tmp_path):
    text = frame_text(0, COLS, simple_rows([1, 2, 3])) + frame_text(100, COLS, simple_rows([1, 2, 3]))
    cut = text[: text.rindex("\n", 0, len(text) - 1) - 5]  # mid-way through the last row
    f = write(tmp_path / "cut", cut)
    expect_error(f, "truncated frame: step 100 .*declares 3 atoms .*file ends after 1 row and an incomplete line", line=13)
    header_only = write(tmp_path / "hdr", text[: text.index("ITEM: NUMBER OF ATOMS", 20)])
    expect_error(header_only, "truncated frame: the file ends in the header", line=13)


def test_more_rows_than_declared(tmp_path):
    text = frame_text(0, COLS, simple_rows([1, 2, 3]), natoms=2)
    expect_error(write(tmp_path / "more", text), r"more rows than its NUMBER OF ATOMS \(2\)", line=12)


def test_missing_columns_are_named(tmp_path):
    rows = [[1, 0.1, 0.2, 0.3]]
    err = expect_error(write(tmp_path / "r", frame_text(0, ["id", "x", "y", "z"], rows)), "missing column 'radius'", line=9)
    assert "columns found: id x y z" in str(err)
    expect_error(write(tmp_path / "i", frame_text(0, ["x", "y", "z", "radius"], rows)), "missing column 'id'.*found: x y z radius", line=9)
    expect_error(write(tmp_path / "p", frame_text(0, ["id", "type", "vx", "radius"], rows)), "missing position columns.*found: id type vx radius", line=9)
    rows5 = [[1, 0.1, 0.2, 0.3, 0.0, 0.01]]
    expect_error(write(tmp_path / "v", frame_text(0, ["id", "x", "y", "z", "vx", "radius"], rows5)), "incomplete velocity columns: found vx, missing vy vz", line=9)
    expect_error(write(tmp_path / "dup", frame_text(0, ["id", "x", "y", "z", "x", "radius"], rows5)), "column 'x' appears twice", line=9)


def test_duplicate_ids_name_ids_and_lines(tmp_path):
    rows = simple_rows([4, 1, 4, 2, 1])
    err = expect_error(write(tmp_path / "d", frame_text(0, COLS, rows)), "duplicate particle ids", line=12)
    assert "id 1 at lines 11, 14" in str(err) and "id 4 at lines 10, 12" in str(err)


def test_non_numeric_field_and_wrong_field_count(tmp_path):
    rows = simple_rows([1, 2, 3])
    rows[1][3] = "0.2x"
    expect_error(write(tmp_path / "nn", frame_text(0, COLS, rows)), r"non-numeric value '0.2x' in column 'y' \(field 4\)", line=11)
    rows = simple_rows([1, 2, 3])
    rows[2] = rows[2][:-1]
    expect_error(write(tmp_path / "wc", frame_text(0, COLS, rows)), r"expected 9 fields \(id type x y z vx vy vz radius\) but found 8 fields", line=12)
    lines = frame_text(0, COLS, simple_rows([1, 2, 3])).split("\n")
    lines.insert(10, "")  # blank line inside the rows
    expect_error(write(tmp_path / "bl", "\n".join(lines)), "but found a blank line", line=11)
    bad_step = frame_text(0, COLS, simple_rows([1])).replace("ITEM: TIMESTEP\n0", "ITEM: TIMESTEP\nzero")
    expect_error(write(tmp_path / "bs", bad_step), "expected an integer after ITEM: TIMESTEP, found 'zero'", line=2)


def test_nan_and_inf_name_particle_and_line(tmp_path):
    rows = simple_rows([5, 6, 7])
    rows[1][6] = "-nan"  # LIGGGHTS prints -nan
    err = expect_error(write(tmp_path / "nan", frame_text(0, COLS, rows)), "non-finite value in column 'vy' for particle id 6 at line 11", line=11)
    rows = simple_rows([5, 6, 7])
    rows[2][2] = "inf"
    expect_error(write(tmp_path / "inf", frame_text(0, COLS, rows)), "column 'x' for particle id 7 at line 12", line=12)
    # NaN in a column the tracker does not use is passed through
    cols = COLS + ["c_stress"]
    rows = [r + ["nan"] for r in simple_rows([1, 2])]
    (fr,) = read_dump(write(tmp_path / "ok", frame_text(0, cols, rows)))
    assert np.isnan(fr.extra["c_stress"]).all()


def test_non_positive_radius_and_non_integer_id(tmp_path):
    rows = simple_rows([1, 2])
    rows[1][8] = 0
    expect_error(write(tmp_path / "r0", frame_text(0, COLS, rows)), "non-positive radius 0.0 for particle id 2 at line 11", line=11)
    rows = simple_rows([1, 2])
    rows[0][0] = 1.5
    expect_error(write(tmp_path / "fid", frame_text(0, COLS, rows)), "particle id 1.5 is not an integer", line=10)


def test_steps_must_increase(tmp_path):
    text = frame_text(100, COLS, simple_rows([1])) + frame_text(100, COLS, simple_rows([1]))
    f = write(tmp_path / "rep", text)
    expect_error(f, "step 100 does not come after step 100", line=11)
    assert [fr.step for fr in read_dump(f, check_order=False)] == [100, 100]


def test_empty_file_and_unsupported_sections(tmp_path):
    expect_error(write(tmp_path / "empty", ""), "no frames: the file is empty")
    local = "ITEM: TIMESTEP\n0\nITEM: NUMBER OF ENTRIES\n0\n"
    expect_error(write(tmp_path / "local", local), "unsupported section 'ITEM: NUMBER OF ENTRIES'", line=3)
    err = expect_error(write(tmp_path / "junk", "hello\n"), "not a particle dump: not a dump \\(first line 'hello'\\)")
    assert "reads LIGGGHTS 'dump custom'" in str(err)
    # a text dump with a stray line instead of a header item
    bad = frame_text(0, COLS, simple_rows([1])) + "hello\n"
    expect_error(write(tmp_path / "junk2", bad), "expected an 'ITEM:' line, found 'hello'", line=11)


def test_dump_error_is_value_error_and_picklable(tmp_path):
    err = DumpError("f.liggghts", 12, "something")
    assert isinstance(err, ValueError) and str(err) == "f.liggghts, line 12: something"
    back = pickle.loads(pickle.dumps(err))
    assert (back.path, back.line, back.reason, str(back)) == (err.path, err.line, err.reason, str(err))


# ------------------------------------------------------------- series
def test_series_in_numeric_step_order(tmp_path):
    for step in (1000, 5, 200, 10, 0):
        write(tmp_path / f"dump.{step}.liggghts", frame_text(step, COLS, simple_rows([1, 2], step)))
    write(tmp_path / "log.txt", "not a dump\n")
    expected = [0, 5, 10, 200, 1000]
    assert [f.name for f in dump_files(tmp_path / "dump.*.liggghts")] == [f"dump.{s}.liggghts" for s in expected]
    assert [f.step for f in iter_dump_frames(str(tmp_path / "dump.*.liggghts"))] == expected
    assert [f.step for f in iter_dump_frames(tmp_path)] == expected  # directory: default pattern dump*
    shuffled = sorted(tmp_path.glob("dump.*"))  # lexical order: 0, 1000, 10, 200, 5
    assert [f.step for f in iter_dump_frames(shuffled)] == expected
    frames = list(iter_dump_frames(tmp_path / "dump.*.liggghts", timestep=0.5))
    assert frames[-1].time == 500.0


def test_series_errors(tmp_path):
    write(tmp_path / "dump.0.liggghts", frame_text(0, COLS, simple_rows([1])))
    write(tmp_path / "dump.liggghts", frame_text(0, COLS, simple_rows([1])))
    with pytest.raises(DumpError, match="2 different series"):
        list(iter_dump_frames(tmp_path / "dump*"))
    with pytest.raises(FileNotFoundError):
        list(iter_dump_frames(tmp_path / "nothing.*"))
    # a file named after a later step but holding an earlier one
    d = tmp_path / "s"
    d.mkdir()
    write(d / "dump.100.liggghts", frame_text(100, COLS, simple_rows([1])))
    write(d / "dump.200.liggghts", frame_text(50, COLS, simple_rows([1])))
    with pytest.raises(DumpError, match=r"dump.200.liggghts, line 1: step 50 does not come after step 100"):
        list(iter_dump_frames(d / "dump.*.liggghts"))


# ---------------------------------------------------------------- watch
def test_watcher_waits_on_incomplete_frame(tmp_path):
    f = tmp_path / "dump.liggghts"
    w = DumpWatcher(f)
    assert w.poll() == []  # file does not exist yet
    text = frame_text(0, COLS, simple_rows([1, 2, 3])) + frame_text(10, COLS, simple_rows([1, 2, 3, 4], 10))
    second = text.index("ITEM: TIMESTEP", 5)
    cuts = [0, 5, 14, second - 30, second, second + 20, len(text) - 40, len(text) - 1, len(text)]
    got = []
    for a, b in zip(cuts[:-1], cuts[1:]):
        with open(f, "a") as fh:
            fh.write(text[a:b])
        new = w.poll()
        got += new
        if b < second:
            assert new == [] and w.pending is not None
        if second <= b < len(text):
            assert [fr.step for fr in got] == [0]
    assert [fr.step for fr in got] == [0, 10] and got[1].n == 4
    assert w.pending is None and w.poll() == []


def test_watcher_rows_cut_at_line_end_are_not_a_frame(tmp_path):
    # a chunk boundary right after a complete row: complete lines, incomplete frame
    f = tmp_path / "dump.0.liggghts"
    text = frame_text(0, COLS, simple_rows(range(1, 11)))
    lines = text.splitlines(keepends=True)
    w = DumpWatcher(tmp_path / "dump.*.liggghts")
    with open(f, "w") as fh:
        fh.write("".join(lines[:15]))  # header + 6 of 10 rows
    assert w.poll() == []
    assert "declares 10 atoms" in w.pending and "after 6 rows" in w.pending
    with open(f, "a") as fh:
        fh.write("".join(lines[15:]))
    (fr,) = w.poll()
    assert fr.n == 10


def test_watcher_next_file_finishes_previous(tmp_path):
    w = DumpWatcher(tmp_path, name_pattern="dump.*.liggghts")
    good = frame_text(0, COLS, simple_rows([1, 2, 3]))
    write(tmp_path / "dump.0.liggghts", good)
    write(tmp_path / "dump.100.liggghts", frame_text(100, COLS, simple_rows([1, 2]), natoms=3))  # short
    assert [fr.step for fr in w.poll()] == [0]  # dump.100 is the last file: maybe still written
    assert w.pending and "dump.100" in w.pending
    write(tmp_path / "dump.200.liggghts", frame_text(200, COLS, simple_rows([1, 2, 3])))
    with pytest.raises(DumpError, match=r"dump.100.liggghts, line 1: truncated frame: step 100 .* file ends after 2 rows"):
        w.poll()


def test_watcher_returns_good_frames_then_raises(tmp_path):
    f = tmp_path / "a.liggghts"
    bad = simple_rows([1, 2])
    bad[0][2] = "oops"
    write(f, frame_text(0, COLS, simple_rows([1, 2])) + frame_text(1, COLS, bad))
    w = DumpWatcher(f)
    assert [fr.step for fr in w.poll()] == [0]
    with pytest.raises(DumpError, match="non-numeric value 'oops'"):
        w.poll()


def test_watcher_final_poll_is_strict(tmp_path):
    f = tmp_path / "a.liggghts"
    text = frame_text(0, COLS, simple_rows([1, 2]))
    write(f, text[:-10])
    w = DumpWatcher(f)
    assert w.poll() == []
    with pytest.raises(DumpError, match="truncated frame"):
        w.poll(final=True)


def test_watcher_file_appearing_out_of_order_or_shrinking(tmp_path):
    w = DumpWatcher(tmp_path / "dump.*.liggghts")
    write(tmp_path / "dump.100.liggghts", frame_text(100, COLS, simple_rows([1])))
    write(tmp_path / "dump.200.liggghts", frame_text(200, COLS, simple_rows([1])))
    assert len(w.poll()) == 2
    write(tmp_path / "dump.50.liggghts", frame_text(50, COLS, simple_rows([1])))
    with pytest.raises(DumpError, match="appeared after"):
        w.poll()
    g = tmp_path / "single.liggghts"
    write(g, frame_text(0, COLS, simple_rows([1, 2])))
    w2 = DumpWatcher(g)
    assert len(w2.poll()) == 1
    write(g, "ITEM: TIMESTEP\n")
    with pytest.raises(DumpError, match="shrank"):
        w2.poll()


def test_watch_idle_timeout_and_stop_file(tmp_path):
    write(tmp_path / "dump.0.liggghts", frame_text(0, COLS, simple_rows([1, 2])))
    t0 = time.monotonic()
    frames = list(watch_dumps(tmp_path, idle_timeout=0.3, interval=0.02))
    assert [f.step for f in frames] == [0] and time.monotonic() - t0 < 5
    stop = tmp_path / "done"
    stop.touch()
    t0 = time.monotonic()
    assert len(list(DumpWatcher(tmp_path).watch(stop_file=stop, idle_timeout=None))) == 1
    assert time.monotonic() - t0 < 1.0
    t0 = time.monotonic()
    assert len(list(DumpWatcher(tmp_path).watch(timeout=0.2, idle_timeout=None, interval=0.05))) == 1
    assert time.monotonic() - t0 < 2.0


# ---------------------------------------------- watch while being written
def _series_texts(nframes=25, seed=10007):
    """Frames of a churning particle set: ids appear and disappear; ~200 rows each."""
    rng = np.random.default_rng(seed)
    texts, expected = [], []
    for k in range(nframes):
        step = 100 * k
        ids = np.flatnonzero(rng.random(260) < 0.8) + 1
        ids = rng.permutation(ids)
        rows = [[int(i), 1, *rng.random(3), *rng.normal(size=3), 0.001 + 0.001 * rng.random()] for i in ids]
        texts.append(frame_text(step, COLS, rows))
        expected.append((step, np.sort(ids)))
    return texts, expected


def _write_chunked(fh, data: bytes, chunk=4096, pause=0.002, after_chunk=None):
    for i in range(0, len(data), chunk):
        fh.write(data[i : i + chunk])
        fh.flush()
        if after_chunk is not None:
            after_chunk()
        time.sleep(pause)


def _check_frames(frames, expected, reference):
    assert [f.step for f in frames] == [s for s, _ in expected]
    for fr, (step, ids), ref in zip(frames, expected, reference):
        assert fr.ids.tolist() == ids.tolist()
        np.testing.assert_array_equal(fr.x, ref.x)
        np.testing.assert_array_equal(fr.v, ref.v)


def test_watch_per_step_files_being_written(tmp_path):
    texts, expected = _series_texts()
    polled = threading.Semaphore(0)

    def wait_for_poll():  # hand-shake: the reader polls after every chunk
        polled.acquire(timeout=5)

    def writer():
        for text, (step, _) in zip(texts, expected):
            with open(tmp_path / f"dump.{step}.liggghts", "wb") as fh:  # final name, no rename
                _write_chunked(fh, text.encode(), after_chunk=wait_for_poll, pause=0)
        (tmp_path / "done").touch()

    w = DumpWatcher(tmp_path / "dump.*.liggghts")
    th = threading.Thread(target=writer, daemon=True)
    th.start()
    frames, saw_pending = [], 0
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        done = (tmp_path / "done").exists()
        new = w.poll(final=done)
        for fr in new:  # never a partial frame
            step, ids = expected[len(frames)]
            assert fr.step == step and fr.ids.tolist() == ids.tolist()
            frames.append(fr)
        saw_pending += w.pending is not None
        polled.release()
        if done:
            break
        time.sleep(0.001)
    th.join(5)
    assert saw_pending > len(texts)  # the reader did see frames half written
    _check_frames(frames, expected, list(iter_dump_frames(tmp_path / "dump.*.liggghts")))


def test_watch_appended_file_being_written(tmp_path):
    texts, expected = _series_texts(seed=10009)
    f = tmp_path / "dump.liggghts"

    def writer():
        with open(f, "ab") as fh:  # LIGGGHTS `dump ... dump.liggghts`: one file, flushed per frame
            for text in texts:
                _write_chunked(fh, text.encode(), pause=0.003)
        time.sleep(0.05)
        (tmp_path / "done").touch()

    th = threading.Thread(target=writer, daemon=True)
    th.start()
    frames = []
    for fr in watch_dumps(f, stop_file=tmp_path / "done", interval=0.001, idle_timeout=30, timeout=60):
        step, ids = expected[len(frames)]
        assert fr.step == step and fr.ids.tolist() == ids.tolist()
        frames.append(fr)
    th.join(5)
    _check_frames(frames, expected, read_dump(f))


def test_watch_per_step_files_free_running(tmp_path):
    texts, expected = _series_texts(nframes=15, seed=10037)

    def writer():
        for text, (step, _) in zip(texts, expected):
            with open(tmp_path / f"dump.{step}.liggghts", "wb") as fh:
                _write_chunked(fh, text.encode(), chunk=4096, pause=0.004)
            time.sleep(0.01)
        (tmp_path / "done").touch()

    th = threading.Thread(target=writer, daemon=True)
    th.start()
    frames = list(watch_dumps(tmp_path, name_pattern="dump.*.liggghts", stop_file=tmp_path / "done", interval=0.002, timeout=60))
    th.join(5)
    _check_frames(frames, expected, list(iter_dump_frames(tmp_path / "dump.*.liggghts")))


# -------------------------------------------------------- real LIGGGHTS
LIGGGHTS_INPUT = """\
# reftri test: ~40 spheres on a lattice, periodic in x, walls in y and z, gravity;
# 20 spheres inserted at step 1000, the ones with y < 0.02 deleted at step 2500
atom_style granular
atom_modify map array
boundary p f f
newton off
communicate single vel yes
units si
region domain block 0 0.1 0 0.05 0 0.1 units box
create_box 1 domain
neighbor 0.002 bin
neigh_modify delay 0
fix m1 all property/global youngsModulus peratomtype 5.e6
fix m2 all property/global poissonsRatio peratomtype 0.45
fix m3 all property/global coefficientRestitution peratomtypepair 1 0.5
fix m4 all property/global coefficientFriction peratomtypepair 1 0.5
pair_style gran model hertz tangential history
pair_coeff * *
timestep 0.00001
fix gravi all gravity 9.81 vector 0.0 0.0 -1.0
fix zwall1 all wall/gran model hertz tangential history primitive type 1 zplane 0.0
fix zwall2 all wall/gran model hertz tangential history primitive type 1 zplane 0.1
fix ywall1 all wall/gran model hertz tangential history primitive type 1 yplane 0.0
fix ywall2 all wall/gran model hertz tangential history primitive type 1 yplane 0.05
lattice sc 0.012
region fill block 0.005 0.095 0.005 0.045 0.005 0.03 units box
create_atoms 1 region fill
set group all diameter 0.008 density 2500
velocity all set 3.0 0.0 0.0 units box
fix pts1 all particletemplate/sphere 10007 atom_type 1 density constant 2500 radius constant 0.003
fix pdd1 all particledistribution/discrete 10009 1 pts1 1.0
region ins block 0.01 0.09 0.01 0.04 0.06 0.09 units box
fix integr all nve/sphere
dump d1 all custom {every} post/dump.*.liggghts vz radius ix id y x vy type z vx iy iz
dump d2 all custom {every} post/pos.liggghts id xs ys zs ix iy iz radius
dump d3 all custom {every} post/unw.*.liggghts id xu yu zu radius
run 1000
fix ins all insert/pack seed 10037 distributiontemplate pdd1 insert_every once overlapcheck yes all_in yes particles_in_region 20 region ins
run {run2}
region del block 0.0 0.1 0.0 0.02 0.0 0.1 units box
delete_atoms region del compress no
run 500
"""
LIGGGHTS_REASON = "LIGGGHTS is not installed at /usr/bin/liggghts"


def _run_liggghts(workdir: Path, every=250, run2=1500, background=False):
    (workdir / "post").mkdir(parents=True, exist_ok=True)
    (workdir / "in.test").write_text(LIGGGHTS_INPUT.format(every=every, run2=run2))
    cmd = [str(LIGGGHTS), "-in", "in.test", "-log", "log.txt", "-screen", "screen.txt"]
    if background:
        return subprocess.Popen(cmd, cwd=workdir, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    res = subprocess.run(cmd, cwd=workdir, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, (workdir / "screen.txt").read_text()[-2000:]
    return res


@pytest.fixture(scope="module")
def liggghts_run(tmp_path_factory):
    if not LIGGGHTS.exists():
        pytest.skip(LIGGGHTS_REASON)
    d = tmp_path_factory.mktemp("liggghts")
    _run_liggghts(d)
    return d


@pytest.mark.liggghts
def test_real_liggghts_dumps(liggghts_run):
    post = liggghts_run / "post"
    steps = list(range(0, 3001, 250))
    full = list(iter_dump_frames(post / "dump.*.liggghts", timestep=1e-5))
    pos = read_dump(post / "pos.liggghts", timestep=1e-5)
    unw = list(iter_dump_frames(str(post / "unw.*.liggghts"), timestep=1e-5))
    for frames in (full, pos, unw):
        assert [f.step for f in frames] == steps
    counts = [f.n for f in full]
    assert counts == [42] * 5 + [62] * 6 + [42] * 2  # 20 inserted after step 1000, 20 deleted after 2500
    assert set(full[0].ids) < set(full[5].ids) and not set(full[-1].ids) >= set(full[5].ids)
    crossed = False
    for a, b, c in zip(full, pos, unw):
        assert np.all(np.diff(a.ids) > 0)
        assert a.ids.tolist() == b.ids.tolist() == c.ids.tolist()
        assert a.v is not None and a.v.shape == (a.n, 3)
        assert b.v is None and c.v is None  # position-only dumps
        assert a.time == pytest.approx(a.step * 1e-5)
        box = a.extra["box"]
        assert box.boundary == ("pp", "ff", "ff")
        lo, hi = np.array(box.lo), np.array(box.hi)
        r = a.radii[:, None]
        assert np.all(a.x[:, 1:] >= lo[1:] - r) and np.all(a.x[:, 1:] <= hi[1:] + r)
        crossed |= bool(np.any(a.x[:, 0] > hi[0]))
        # x + ix*L (dump d1), xs -> x + ix*L (d2) and xu (d3) agree (6 significant digits)
        np.testing.assert_allclose(a.x, c.x, atol=1e-6)
        np.testing.assert_allclose(b.x, c.x, atol=1e-6)
        assert a.extra["type"].tolist() == [1] * a.n
    np.testing.assert_allclose(full[0].v, np.tile([3.0, 0.0, 0.0], (42, 1)))  # velocity set 3 0 0
    assert crossed  # particles did move through the periodic x boundary


@pytest.mark.liggghts
def test_real_liggghts_watched_while_running(tmp_path):
    if not LIGGGHTS.exists():
        pytest.skip(LIGGGHTS_REASON)
    proc = _run_liggghts(tmp_path, every=2000, run2=150000, background=True)
    try:
        post = tmp_path / "post"
        per_step = DumpWatcher(post, name_pattern="dump.*.liggghts", timestep=1e-5)
        single = DumpWatcher(post / "pos.liggghts", timestep=1e-5)
        got_a, got_b, polls_while_running = [], [], 0
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline:
            finished = proc.poll() is not None
            got_a += per_step.poll(final=finished)
            got_b += single.poll(final=finished)
            polls_while_running += not finished
            if finished:
                break
            time.sleep(0.002)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
    assert proc.returncode == 0, (tmp_path / "screen.txt").read_text()[-2000:]
    assert polls_while_running > 0
    ref_a = list(iter_dump_frames(post / "dump.*.liggghts", timestep=1e-5))
    ref_b = read_dump(post / "pos.liggghts", timestep=1e-5)
    assert len(ref_a) == len(ref_b) > 70
    for got, ref in ((got_a, ref_a), (got_b, ref_b)):
        assert [f.step for f in got] == [f.step for f in ref]
        for g, r in zip(got, ref):
            assert g.ids.tolist() == r.ids.tolist()
            np.testing.assert_array_equal(g.x, r.x)
