"""stats.csv is appended a complete line per step: valid after an interrupted write, a killed writer's partial
last line dropped by the readers and cut off by `repair_csv`."""
import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from reftri.analysis.rundata import read_stats
from reftri.io import vtu
from reftri.io.vtu import CsvTable, read_csv, repair_csv


def rows(n, start=0):
    return [{"step": k, "time": 0.1 * k, "x": np.float64(k) / 3} for k in range(start, start + n)]


def test_appended_rows_equal_a_rewrite_and_a_new_column_rewrites(tmp_path):
    t = CsvTable(tmp_path / "stats.csv")
    for r in rows(5):
        t.append(r)
    t.append({"step": 5, "time": 0.5, "x": 5 / 3, "y": 1.0})  # a new column: the whole table again
    t.append({"step": 6, "time": 0.6, "x": 2.0, "y": 2.0})
    text = (tmp_path / "stats.csv").read_text().splitlines()
    assert text[0] == "step,time,x,y" and len(text) == 8
    assert text[1] == "0,0.0,0.0," and text[-1] == "6,0.6,2.0,2.0"
    c = read_csv(tmp_path / "stats.csv")
    assert c["step"].tolist() == list(range(7)) and np.isnan(c["y"][:5]).all() and c["y"][5:].tolist() == [1, 2]


@pytest.mark.parametrize("exc", [KeyboardInterrupt, OSError])
def test_a_write_interrupted_mid_line_leaves_the_rows_before_it(tmp_path, monkeypatch, exc):
    """A signal (KeyboardInterrupt) or a full disk (OSError) after half of a line was written: the file is cut
    back to the complete rows, the next row is appended after them."""
    path = tmp_path / "stats.csv"
    t = CsvTable(path)
    for r in rows(3):
        t.append(r)
    before = path.read_bytes()
    real_write = os.write

    def half_then_fail(fd, data):
        real_write(fd, bytes(data[: len(data) // 2]))
        raise exc("interrupted mid-write (simulated)")

    monkeypatch.setattr(vtu.os, "write", half_then_fail)
    with pytest.raises(exc):
        t.append(rows(1, 3)[0])
    monkeypatch.undo()
    assert path.read_bytes() == before  # the half line is gone
    t.append(rows(1, 4)[0])
    assert read_csv(path)["step"].tolist() == [0, 1, 2, 4]
    assert path.read_bytes().endswith(b"\n") and not repair_csv(path)


def test_a_writer_killed_mid_line_leaves_a_partial_line_the_readers_drop(tmp_path):
    """SIGKILL while a line is half written (os.write of the first half, then the process is killed): the readers
    see the complete rows only, and repair_csv cuts the partial line off so appending can go on."""
    path = tmp_path / "stats.csv"
    script = textwrap.dedent(f"""
        import os, signal
        from reftri.io import vtu
        t = vtu.CsvTable({str(path)!r})
        for k in range(4):
            t.append({{"step": k, "time": 0.1 * k, "x": k / 3}})
        real = os.write
        def half_and_die(fd, data):
            real(fd, bytes(data[: len(data) // 2]))
            os.kill(os.getpid(), signal.SIGKILL)
        vtu.os.write = half_and_die
        t.append({{"step": 4, "time": 0.4, "x": 4 / 3}})
    """)
    p = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    assert p.returncode == -signal.SIGKILL, p.stderr
    data = path.read_bytes()
    assert not data.endswith(b"\n") and data.rsplit(b"\n", 1)[1].startswith(b"4,0.4")  # the partial line
    for read in (read_csv, read_stats):
        c = read(path)
        assert c["step"].tolist() == [0, 1, 2, 3] and np.allclose(c["x"], np.arange(4) / 3)
    assert repair_csv(path) and path.read_bytes().endswith(b"3,0.30000000000000004,1.0\n")
    assert not repair_csv(path)


def test_quoteattr_is_the_standard_librarys():
    """The VTU/PVD writers' own quoteattr (no xml.sax.saxutils import on the worker's path) gives the same text."""
    from xml.sax.saxutils import quoteattr as reference

    for s in ["", "gdot_max", "a&b<c>d", 'say "hi"', "it's", "both ' and \"", "tab\tnew\nline\rret", "&amp;\"'<"]:
        assert vtu.quoteattr(s) == reference(s), s
