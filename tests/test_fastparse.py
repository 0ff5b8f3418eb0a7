"""The number-row parser of the dump readers (numba kernel and numpy fallback) and the read-ahead thread."""
from __future__ import annotations

import importlib.util
import os
import threading
import time

import numpy as np
import pytest

from reftri.io import fastparse
from reftri.io.prefetch import prefetch


def _tokens(rng, n):
    vals = np.concatenate([rng.normal(size=n) * 10.0 ** rng.integers(-30, 30, n),
                           rng.integers(-10 ** 6, 10 ** 6, n // 3).astype(float),
                           [0.0, -0.0, 1e308, 5e-324, 2.2250738585072014e-308, 1e23, 9007199254740993.0]])
    fmts = ["%g", "%.17g", "%.10g", "%.6e", "%.3f", "%.15g", "%.16g", "%.20e", "%.1f"]
    toks = [fmts[rng.integers(len(fmts))] % v for v in vals]
    toks += ["nan", "-nan", "inf", "-inf", "Infinity", "-INF", "NaN", "+1.5", ".5", "5.", "-.5e3", "1E+05", "00012",
             "0.000000000000000000000000001234", "123456789012345678901234567890", "1e400", "-1e-400"]
    return toks


def _reference(rows):
    return np.array([[float(t) for t in r] for r in rows])


def _same(a, b):
    """Equal, NaN where NaN, and the same sign of zero (the sign of a NaN does not matter)."""
    nan = np.isnan(a) & np.isnan(b)
    return bool(np.all((a == b) | nan)) and bool(np.all((np.signbit(a) == np.signbit(b)) | nan))


@pytest.mark.parametrize("kernel", ["default", "numpy"])
def test_values_are_those_of_float(kernel):
    rng = np.random.default_rng(1)
    toks = _tokens(rng, 3000)
    ncols = 7
    toks += ["0"] * ((-len(toks)) % ncols)
    rows = [toks[i:i + ncols] for i in range(0, len(toks), ncols)]
    text = ("\n".join(" ".join(r) + " " for r in rows) + "\n").encode()
    ref = _reference(rows)
    if kernel == "numpy":
        res = fastparse._rows_numpy(np.frombuffer(text, np.uint8), 0, len(rows), ncols)
    else:
        res = fastparse.parse_rows(text, 0, len(rows), ncols)
    assert res.status == fastparse.OK and res.end == len(text)
    assert _same(res.values, ref)  # correctly rounded, like float()
    flat = fastparse.parse_numbers(text, 0, len(text), len(toks))
    assert flat.status == fastparse.OK and _same(flat.values, ref.ravel())
    if res.nonfinite is not None:  # the kernel flags the columns where it read NaN or inf
        np.testing.assert_array_equal(res.nonfinite, ~np.isfinite(ref).all(axis=0))


def test_numba_kernel_is_used_when_numba_is_installed():
    if importlib.util.find_spec("numba") is None or os.environ.get("REFTRI_NO_NUMBA"):
        pytest.skip("numba is not installed (or REFTRI_NO_NUMBA is set): the numpy fallback runs")
    assert fastparse.HAVE_NUMBA


@pytest.mark.parametrize("text,status,row,field", [
    (b"1 2 3\n4 5\n", fastparse.TOO_FEW, 1, 2),
    (b"1 2 3\n4 5 6 7\n", fastparse.TOO_MANY, 1, 3),
    (b"1 2 x\n4 5 6\n", fastparse.BAD_TOKEN, 0, 2),
    (b"1 2 3\n4 5 6", fastparse.INCOMPLETE, 1, None),  # no newline after the last row: not trusted
    (b"1 2 3\n4 5", fastparse.INCOMPLETE, 1, None),
    (b"1 2 3\r\n4 5 6\r\n", fastparse.OK, 2, None),
    (b"1 2 3\n\x00\x00\x00\n", fastparse.BAD_TOKEN, 1, 0),
    (b"1 2 1e\n4 5 6\n", fastparse.BAD_TOKEN, 0, 2),
    (b"1 2 1.5.5\n4 5 6\n", fastparse.BAD_TOKEN, 0, 2),
    (b"1 2 3\nITEM: TIMESTEP\n", fastparse.BAD_TOKEN, 1, 0),
])
def test_where_a_parse_stops(text, status, row, field):
    for res in (fastparse.parse_rows(text, 0, 2, 3), fastparse._rows_numpy(np.frombuffer(text, np.uint8), 0, 2, 3)):
        assert (res.status, res.row) == (status, row)
        if field is not None:
            assert res.field == field


# ------------------------------------------------------------------------------------------------ prefetch
def test_prefetch_keeps_order_and_runs_ahead():
    produced = []

    def items():
        for k in range(6):
            produced.append(k)
            yield k

    it = prefetch(items(), depth=1)
    assert next(it) == 0
    deadline = time.monotonic() + 5
    while len(produced) < 3 and time.monotonic() < deadline:  # item 1 queued, item 2 produced and waiting
        time.sleep(0.01)
    assert len(produced) >= 2
    assert list(it) == [1, 2, 3, 4, 5]


def test_prefetch_raises_where_the_source_raised():
    def items():
        yield 1
        yield 2
        raise ValueError("bad frame 3")

    got = []
    with pytest.raises(ValueError, match="bad frame 3"):
        for x in prefetch(items()):
            got.append(x)
    assert got == [1, 2]


def test_prefetch_stops_its_thread_when_the_consumer_stops():
    def items():
        k = 0
        while True:
            yield k
            k += 1

    before = threading.active_count()
    it = prefetch(items(), depth=2)
    assert [next(it) for _ in range(3)] == [0, 1, 2]
    it.close()
    deadline = time.monotonic() + 5
    while threading.active_count() > before and time.monotonic() < deadline:
        time.sleep(0.01)
    assert threading.active_count() == before
    assert list(prefetch(iter([1, 2]), depth=0)) == [1, 2]


@pytest.mark.parametrize("kernel", ["default", "numpy"])
def test_flat_numbers_may_end_at_the_stop_but_not_at_the_end_of_the_data(kernel):
    # XML: "... 3</DataArray>" is complete; a legacy file that ends in "... 3" may be cut inside the number
    def parse(text, stop, count):
        if kernel == "numpy":
            return fastparse._flat_numpy(np.frombuffer(text, np.uint8), 0, stop, count)
        return fastparse.parse_numbers(text, 0, stop, count)

    assert parse(b"1 2 3</DataArray>", 5, 3).status == fastparse.OK
    assert parse(b"1 2 3", 5, 3).status == fastparse.INCOMPLETE
    assert parse(b"1 2 3e", 6, 3).status == fastparse.INCOMPLETE
    assert parse(b"1 2 3 ", 6, 3).status == fastparse.OK
    assert parse(b"1 2 3x</DataArray>", 6, 3).status == fastparse.BAD_TOKEN
