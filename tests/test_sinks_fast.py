"""The sinks' fast paths give the text of the plain ones: stats.csv lines and rows, the VTU header made once per
layout, the PVD's cached entry lines, the chunk writes by os.writev (partial writes resumed)."""
import csv
import io
import os

import numpy as np
import pytest

from reftri.core.region_stats import RegionStatistics
from reftri.core.stats import BlockError, Summary
from reftri.io import schema, vtu
from reftri.io.vtu import CsvTable, PvdSeries, atomic_write_bytes, pvd_text, read_pvd, write_vtu


def reference_line(values) -> str:
    """A stats.csv line as the writer made it before: csv.writer over _fmt of every value."""
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow([vtu._fmt(v) for v in values])
    return buf.getvalue()


def test_csv_lines_are_those_of_csv_writer_and_fmt(tmp_path):
    values = [0.1, -0.0, 1e-300, 1.5e300, float("nan"), float("inf"), -float("inf"), np.float64(1 / 3),
              np.float32(0.1), np.float64("nan"), np.int64(7), 3, True, None, "", "a,b", 'say "hi"', "line\nbreak"]
    columns = [f"c{k}" for k in range(len(values))]
    t = CsvTable(tmp_path / "stats.csv")
    t.append(dict(zip(columns, values)))
    t.append(dict(zip(columns, values[::-1])))
    t.append({"c0": 2.0})  # missing columns: empty fields
    text = (tmp_path / "stats.csv").read_text()
    assert text == (reference_line(columns) + reference_line(values) + reference_line(values[::-1])
                    + reference_line([2.0] + [""] * (len(values) - 1)))


def summary(x: float, method: str = "t") -> Summary:
    return Summary(10, 1, x, 2 * x, 0.1 * x, x - 1, x + 1, 0.95, method)


def region(quantities, block=(), area=True, area_block=(), directions=False, x=1.0) -> RegionStatistics:
    def blk(q):
        return summary(x + 0.5, "block")

    return RegionStatistics(
        n=12, plain={q: summary(x + k) for k, q in enumerate(quantities)},
        area={q: summary(x - k, "area") for k, q in enumerate(quantities)} if area else None,
        directions={k: x + i for i, k in enumerate(schema.DIRECTION_KEYS)} if directions else None,
        plain_block={q: blk(q) for q in block} or None, area_block={q: blk(q) for q in area_block} or None)


def reference_row(result) -> dict:
    """schema.stats_row as it was written before the column names were cached (stat_column per value)."""
    row = {"step": int(result.step), "time": float(result.time)}
    row.update(result.counts)
    for rname, s in result.statistics.items():
        row[schema.count_column(rname)] = int(s.n)
        for q, p in s.plain.items():
            for k, v in zip(schema.PLAIN_STATS, (p.mean, p.std, p.sem, p.ci_low, p.ci_high)):
                row[schema.stat_column(rname, q, k)] = v
            b = (s.plain_block or {}).get(q)
            if b is not None:
                for k, v in zip(schema.BLOCK_STATS, (b.sem, b.ci_low, b.ci_high)):
                    row[schema.stat_column(rname, q, k)] = v
            if s.area is not None:
                a = s.area[q]
                for k, v in zip(schema.AREA_STATS, (a.mean, a.sem, a.ci_low, a.ci_high)):
                    row[schema.stat_column(rname, q, k, "area")] = v
                b = (s.area_block or {}).get(q)
                if b is not None:
                    for k, v in zip(schema.BLOCK_STATS, (b.sem, b.ci_low, b.ci_high)):
                        row[schema.stat_column(rname, q, k, "area")] = v
        if s.directions is not None:
            for k in schema.DIRECTION_KEYS:
                row[schema.direction_column(rname, k)] = s.directions[k]
    for k, v in (result.scalars or {}).items():
        row.setdefault(k, v)
    return row


class Result:
    def __init__(self, statistics, step=3, scalars=None):
        self.step, self.time, self.dt, self.row = step, 0.25 * step, None, None
        self.counts = {"n_simplices": 12, "n_invalid": 1}
        self.statistics, self.scalars = statistics, scalars or {}


def test_stats_rows_follow_every_layout_the_cached_names_meet():
    """The names cached per layout are those of stat_column, whatever layout comes next (and back again)."""
    layouts = [
        {"all": region(["D11", "D22", "gdot_max"], block=["D11", "D22"], area_block=["D11", "D22"]),
         "middle": region(["D11", "D22", "gdot_max"], area=False, block=["D22"], directions=True)},
        {"all": region(["D11", "D22", "gdot_max"], x=2.0)},  # the same names, no block errors
        {"all": region(["D22", "D11"], block=["D11"], area_block=["D22"], directions=True, x=3.0),
         "a_D22": region(["D22"], area=False, x=4.0)},
    ]
    for stats in layouts + layouts[::-1]:
        r = Result(stats, scalars={"H": 1.5, "n_simplices": -1})  # a scalar never replaces a Tracker column
        row = schema.stats_row(r)
        ref = reference_row(r)
        assert list(row) == list(ref) and row == ref
        assert schema.stats_row(r) is row  # kept in result.row


def test_block_error_roots_are_numpys(monkeypatch):
    """sem_columns' roots by math.sqrt: numpy's values (NaN below zero, not an exception)."""
    from reftri.core.stats import _sqrt

    for x in (0.0, -0.0, 2.0, 1e-310, 1e300, float("inf"), float("nan"), -1.0, -float("inf")):
        want = float(np.sqrt(np.float64(x))) if x >= 0 or np.isnan(x) else float("nan")
        got = _sqrt(x)
        assert (np.isnan(got) and np.isnan(want)) or (got == want and np.signbit(got) == np.signbit(want)), x
    assert BlockError(_sqrt(4.0), 3, _sqrt(1.0), _sqrt(3.0)).sem == 2.0


def test_chunk_writes_resume_partial_writes(tmp_path, monkeypatch):
    """os.writev may write less than asked (and takes at most IOV_MAX buffers): the file still holds every byte."""
    chunks = [b"head", np.arange(2000, dtype="<i8").data, b"", np.linspace(0, 1, 12).reshape(3, 4).data,
              memoryview(np.zeros(5, np.uint8))] + [bytes([k % 251]) * (k % 5) for k in range(2500)]
    expect = b"".join(bytes(memoryview(c).cast("B")) for c in chunks)
    real = os.writev
    seen = []

    def short_writev(fd, buffers):
        buffers = list(buffers)
        seen.append(len(buffers))
        return os.write(fd, b"".join(bytes(b) for b in buffers)[:999])  # at most 999 bytes a call

    monkeypatch.setattr(vtu.os, "writev", short_writev)
    atomic_write_bytes(tmp_path / "short.bin", chunks)
    assert (tmp_path / "short.bin").read_bytes() == expect
    assert max(seen) <= vtu._IOV_MAX and len(seen) > len(expect) // 999
    monkeypatch.setattr(vtu.os, "writev", real)
    atomic_write_bytes(tmp_path / "whole.bin", iter(chunks))
    assert (tmp_path / "whole.bin").read_bytes() == expect
    assert sorted(p.name for p in tmp_path.iterdir()) == ["short.bin", "whole.bin"]  # no temporary file left


def test_a_write_that_makes_no_progress_fails_and_cleans_up(tmp_path, monkeypatch):
    monkeypatch.setattr(vtu.os, "writev", lambda fd, buffers: 0)
    with pytest.raises(OSError) as err:
        atomic_write_bytes(tmp_path / "x.bin", [b"abc", b"def"])
    assert str(tmp_path / "x.bin") in str(err.value)
    assert list(tmp_path.iterdir()) == []


def test_pvd_keeps_the_text_of_pvd_text(tmp_path):
    """Entry lines formatted once: the PVD is pvd_text(entries) after new steps, a step written again (its entry
    moves to the end), a resumed series and entries set from outside."""
    s = PvdSeries(tmp_path, "run")
    for k, t in enumerate([0.0, 0.1, 0.30000000000000004, 1e-7]):
        s._publish(t, s._file_name(k))
        assert s.pvd_path.read_text() == pvd_text(s.entries)
    s._publish(2.5, s._file_name(1))
    assert [e[1] for e in s.entries] == ["run_000000000.", "run_000000002.", "run_000000003.", "run_000000001."]
    assert s.pvd_path.read_text() == pvd_text(s.entries)
    r = PvdSeries(tmp_path, "run", resume=True)
    assert r.entries == s.entries
    r._publish(3.0, r._file_name(7))
    assert r.pvd_path.read_text() == pvd_text(s.entries + [(3.0, "run_000000007.")])
    r.entries = [(0.5, "a & b.vtu")]  # set from outside: the lines follow
    r._publish(0.75, "c.vtu")
    assert r.pvd_path.read_text() == pvd_text([(0.5, "a & b.vtu"), (0.75, "c.vtu")])
    assert [(t, p.name) for t, p in read_pvd(r.pvd_path)] == [(0.5, "a & b.vtu"), (0.75, "c.vtu")]


def test_vtu_headers_of_different_layouts_in_one_process(tmp_path):
    """The header cached per layout: VTUs with other arrays, counts or dtypes, written in between, read back with
    their own arrays."""
    meshio = pytest.importorskip("meshio")
    rng = np.random.default_rng(4)
    cases = []
    for n, m, names in ((20, 6, ("a", "b")), (20, 6, ("b", "a")), (21, 6, ("a", "b")), (20, 7, ("a", "b")),
                        (20, 6, ("a", "b"))):
        x = rng.random((n, 3))
        cells = rng.integers(0, n, size=(m, 4))
        cd = {names[0]: rng.random(m).astype(np.float32 if n == 21 else float), names[1]: rng.random((m, 3, 3))}
        pd = {"id": np.arange(n), "flag": rng.random(n) > 0.5}
        cases.append((x, cells, pd, cd))
    for k, (x, cells, pd, cd) in enumerate(cases):
        write_vtu(tmp_path / f"c{k}.vtu", x, cells, pd, cd)
    for k, (x, cells, pd, cd) in enumerate(cases):
        mesh = meshio.read(tmp_path / f"c{k}.vtu")
        np.testing.assert_array_equal(mesh.points, x)
        np.testing.assert_array_equal(mesh.cells[0].data, cells)
        np.testing.assert_array_equal(mesh.point_data["id"], pd["id"])
        np.testing.assert_array_equal(mesh.point_data["flag"], pd["flag"].astype(np.int8))
        for name, v in cd.items():
            got = np.asarray(mesh.cell_data[name][0])
            assert got.dtype == v.dtype
            np.testing.assert_array_equal(got.reshape(v.shape), v)
