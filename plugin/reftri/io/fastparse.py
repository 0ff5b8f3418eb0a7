"""C-speed parsing of whitespace-separated number rows (the ATOMS block of a dump, ASCII VTK arrays).

`parse_rows(buf, start, nrows, ncols)` reads `nrows` lines of exactly `ncols` numbers each from the bytes
`buf` at byte offset `start` and returns a `RowsResult`: the (nrows, ncols) float64 values, the byte offset
after the last row's end-of-line, or where and why it stopped. `parse_numbers(buf, start, stop, count)`
reads `count` numbers in any line layout (VTK's ASCII arrays wrap at 9 numbers a line).

The kernel is compiled with numba (Debian's python3-numba, installed by scripts/setup.sh, which also
compiles it once with `warm_up`: about 4 s, the machine code then cached in ``__pycache__``) with the GIL
released, so a reader thread parses the next frame while the main thread works on the current one
(`reftri.io.prefetch`). Numbers are correctly rounded, exactly as `float(text)` would give them: the usual
case of at most 15 significant digits and a power of ten within 10^+-22 is exact in double arithmetic
(mantissa times or divided by an exact power of ten: one rounding, Clinger's fast path); anything else
(17-digit ``%.17g`` output, large exponents) goes to the C library's ``strtod``. ``nan``, ``-nan``, ``inf``
and ``infinity`` (any case) are read as NaN and infinities, as LIGGGHTS prints them.

Without numba the same functions fall back to numpy (``np.loadtxt``; about 3 times slower, holding the
GIL); the values are the same. `HAVE_NUMBA` says which one runs; ``REFTRI_NO_NUMBA=1`` forces the fallback.
"""
from __future__ import annotations

import io
import os
import warnings
from dataclasses import dataclass
from typing import Optional

import numpy as np

__all__ = ["HAVE_NUMBA", "RowsResult", "parse_rows", "parse_numbers", "OK", "INCOMPLETE", "BAD_TOKEN",
           "TOO_FEW", "TOO_MANY"]

#: status codes of a parse
OK, INCOMPLETE, BAD_TOKEN, TOO_FEW, TOO_MANY = 0, 1, 2, 3, 4


@dataclass
class RowsResult:
    """What `parse_rows` found.

    ``status`` is OK (all rows read; ``end`` is the offset after the last row's newline), INCOMPLETE (the
    buffer ends first; ``row`` complete rows were read), BAD_TOKEN (a field that is not a number), TOO_FEW or
    TOO_MANY (a row with the wrong number of fields); for the last three ``row`` is the 0-based row and
    ``field`` the 0-based field where it went wrong.
    """

    values: np.ndarray
    status: int
    row: int
    field: int
    end: int
    #: (ncols,) bool: a NaN or infinite value was read in that column (None: not known, check the values)
    nonfinite: Optional[np.ndarray] = None


def _load_kernels():
    if os.environ.get("REFTRI_NO_NUMBA"):
        return None
    try:
        with warnings.catch_warnings():  # llvmlite's own DeprecationWarning on import
            warnings.simplefilter("ignore", DeprecationWarning)
            from reftri.io import _fastparse_kernels as k
    except Exception:  # pragma: no cover - numba missing or broken
        return None
    return k.rows, k.flat


try:
    _KERNELS = _load_kernels()
except Exception:  # pragma: no cover - a numba that cannot compile here
    _KERNELS = None
HAVE_NUMBA = _KERNELS is not None


def _as_array(buf) -> np.ndarray:
    """A read-only uint8 view (bytes and bytearray alike: one compiled signature of each kernel)."""
    arr = buf if isinstance(buf, np.ndarray) else np.frombuffer(buf, dtype=np.uint8)
    if arr.flags.writeable:
        arr = arr.view()
        arr.flags.writeable = False
    return arr


def warm_up() -> bool:
    """Compile (or load from the cache) the kernels now; scripts/setup.sh calls it once after installing.

    Returns whether the numba kernels are in use.
    """
    parse_rows(b"1 2\n", 0, 1, 2)
    parse_numbers(b"1 2\n", 0, 4, 2)
    return HAVE_NUMBA


def _base(arr: np.ndarray) -> int:
    return int(arr.ctypes.data) if arr.size else 0


def parse_rows(buf, start: int, nrows: int, ncols: int) -> RowsResult:
    """Parse `nrows` rows of `ncols` numbers from bytes `buf` at offset `start` (see `RowsResult`).
    ``values`` is (nrows, ncols), C order.
    Every row must end in a newline (``\\r\\n`` too); a buffer that ends inside the rows, or whose last
    row has no newline yet, is INCOMPLETE: the writer may not have finished it.
    """
    arr = _as_array(buf)
    out = np.empty((nrows, ncols), dtype=np.float64)
    if nrows == 0 or ncols == 0:
        return RowsResult(out, OK, nrows, 0, start)
    if _KERNELS is not None:
        flags = np.zeros(ncols, dtype=np.bool_)
        status, row, field, pos = _KERNELS[0](arr, start, nrows, ncols, out, _base(arr), flags)
        return RowsResult(out, int(status), int(row), int(field), int(pos), flags)
    return _rows_numpy(arr, start, nrows, ncols)


def parse_numbers(buf, start: int, stop: int, count: int) -> RowsResult:
    """Parse `count` whitespace-separated numbers (any line breaks) from buf[start:stop].

    ``values`` has shape (count,); ``row`` is how many were read; INCOMPLETE if `stop` (the end of the
    buffer) comes first, BAD_TOKEN at a field that is not a number.
    """
    arr = _as_array(buf)
    out = np.empty(count, dtype=np.float64)
    if count == 0:
        return RowsResult(out, OK, 0, 0, start)
    if _KERNELS is not None:
        status, k, pos = _KERNELS[1](arr, start, stop, count, out, _base(arr))
        return RowsResult(out, int(status), int(k), 0, int(pos))
    return _flat_numpy(arr, start, stop, count)


# ------------------------------------------------------------------------------------------ numpy fallback
def _loadtxt(text: str) -> Optional[np.ndarray]:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return np.loadtxt(io.StringIO(text), dtype=np.float64, comments=None, ndmin=2)
    except ValueError:
        return None


def _rows_numpy(arr: np.ndarray, start: int, nrows: int, ncols: int) -> RowsResult:
    data = arr[start:].tobytes()
    newlines = np.flatnonzero(arr[start:] == 10)
    if len(newlines) >= nrows:
        pos = int(newlines[nrows - 1])
        vals = _loadtxt(data[: pos + 1].decode("latin-1"))
        if vals is not None and vals.shape == (nrows, ncols):
            return RowsResult(vals, OK, nrows, 0, start + pos + 1)
    return _diagnose(data, start, nrows, ncols)


def _diagnose(data: bytes, start: int, nrows: int, ncols: int) -> RowsResult:
    """Line-by-line parse of the rows: slow, used only when the fast route failed or for small blocks."""
    out = np.empty((nrows, ncols), dtype=np.float64)
    pos = 0
    for r in range(nrows):
        nl = data.find(b"\n", pos)
        if nl < 0:
            return RowsResult(out, INCOMPLETE, r, 0, start + pos)
        fields = data[pos:nl].split()
        for c, tok in enumerate(fields[:ncols]):
            try:
                out[r, c] = float(tok)
            except ValueError:
                return RowsResult(out, BAD_TOKEN, r, c, start + pos)
        if len(fields) < ncols:
            return RowsResult(out, TOO_FEW, r, len(fields), start + pos)
        if len(fields) > ncols:
            return RowsResult(out, TOO_MANY, r, ncols, start + pos)
        pos = nl + 1
    return RowsResult(out, OK, nrows, 0, start + pos)


def _flat_numpy(arr: np.ndarray, start: int, stop: int, count: int) -> RowsResult:
    data = arr[start:stop].tobytes()
    tokens = data.split()
    out = np.empty(count, dtype=np.float64)
    # a last token that touches the end of the data may be cut (a file being written)
    cut = stop >= len(arr) and bool(data) and data[-1:] not in (b" ", b"\t", b"\r", b"\n")
    for k, tok in enumerate(tokens[:count]):
        try:
            out[k] = float(tok)
        except ValueError:
            status = INCOMPLETE if (cut and k == len(tokens) - 1) else BAD_TOKEN
            return RowsResult(out, status, k, 0, start)
    if len(tokens) < count or (cut and len(tokens) == count):
        return RowsResult(out, INCOMPLETE, min(len(tokens), count - 1) if cut else len(tokens), 0, stop)
    # the offset after the count-th number
    pos, seen = 0, 0
    n = len(data)
    while seen < count:
        while pos < n and data[pos] in b" \t\r\n":
            pos += 1
        while pos < n and data[pos] not in b" \t\r\n":
            pos += 1
        seen += 1
    return RowsResult(out, OK, count, 0, start + pos)
