"""The numba kernels of `reftri.io.fastparse` (imported only when numba is there; see that module).

Compiled once per machine (``cache=True``: the machine code is kept in ``__pycache__``) with the GIL
released. The slow path of a number calls the C library's ``strtod`` by symbol name, so the compiled
code can be cached.
"""
from __future__ import annotations

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

_POW10 = np.array([10.0 ** k for k in range(23)])  # exact in double precision


@intrinsic
def _strtod(typingctx, addr):
    """strtod(addr, NULL): the correctly rounded value of the number at address `addr`."""
    sig = types.float64(types.intp)

    def codegen(context, builder, signature, args):
        char_p = ir.IntType(8).as_pointer()
        fnty = ir.FunctionType(ir.DoubleType(), [char_p, char_p.as_pointer()])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "strtod")
        ptr = builder.inttoptr(args[0], char_p)
        return builder.call(fn, [ptr, ir.Constant(char_p.as_pointer(), None)])

    return sig, codegen


@numba.njit(nogil=True, cache=True, inline="always")  # inlined into the row loops: 10-20 % faster
def number(buf, i, end, base):
    """Parse one number at buf[i]; returns (value, next index, ok).

    ok: 0 not a number, 1 a finite number, 2 ran off the end, 3 NaN or infinite.
    """
    start = i
    neg = False
    ch = buf[i]
    if ch == 45:
        neg = True
        i += 1
    elif ch == 43:
        i += 1
    mant = 0  # int64: up to 18 significant digits
    nd = 0
    exp10 = 0
    inexact = False
    digits = False
    while i < end and buf[i] == 48:  # leading zeros
        i += 1
        digits = True
    while i < end:
        d = np.int64(buf[i]) - 48
        if d < 0 or d > 9:
            break
        digits = True
        if nd < 18:
            mant = mant * 10 + d
            nd += 1
        else:
            exp10 += 1
            inexact = True
        i += 1
    if i < end and buf[i] == 46:
        i += 1
        if mant == 0:
            while i < end and buf[i] == 48:
                i += 1
                exp10 -= 1
                digits = True
        while i < end:
            d = np.int64(buf[i]) - 48
            if d < 0 or d > 9:
                break
            digits = True
            if nd < 18:
                mant = mant * 10 + d
                nd += 1
                exp10 -= 1
            else:
                inexact = True
            i += 1
    if not digits:
        # nan, inf, infinity (any case), with an optional sign
        j = i
        word = 0
        while j < end and j - i < 8:
            c = buf[j] | 32
            if c < 97 or c > 122:
                break
            j += 1
        word = j - i
        if j >= end:
            return 0.0, j, 2
        if word == 3:
            a, b, c = buf[i] | 32, buf[i + 1] | 32, buf[i + 2] | 32
            if a == 110 and b == 97 and c == 110:
                return np.nan, j, 3
            if a == 105 and b == 110 and c == 102:
                return (-np.inf if neg else np.inf), j, 3
        if word == 8:
            ok = True
            ref = (105, 110, 102, 105, 110, 105, 116, 121)  # infinity
            for k in range(8):
                if (buf[i + k] | 32) != ref[k]:
                    ok = False
            if ok:
                return (-np.inf if neg else np.inf), j, 3
        return 0.0, i, 0
    if i < end and (buf[i] == 101 or buf[i] == 69):
        i += 1
        eneg = False
        if i < end and (buf[i] == 45 or buf[i] == 43):
            eneg = buf[i] == 45
            i += 1
        e = 0
        edig = False
        while i < end:
            d = np.int64(buf[i]) - 48
            if d < 0 or d > 9:
                break
            edig = True
            if e < 100000:
                e = e * 10 + d
            i += 1
        if not edig:
            if i >= end:
                return 0.0, i, 2
            return 0.0, i, 0
        exp10 += -e if eneg else e
    if i >= end:
        return 0.0, i, 2
    if mant == 0:
        v = 0.0
    elif not inexact and nd <= 15 and -22 <= exp10 <= 22:
        v = float(mant)
        if exp10 >= 0:
            v = v * _POW10[exp10]
        else:
            v = v / _POW10[-exp10]
    else:
        v = _strtod(base + start)
        return v, i, (1 if np.isfinite(v) else 3)
    return (-v if neg else v), i, 1

@numba.njit(nogil=True, cache=True)
def rows(buf, start, nrows, ncols, out, base, nonfinite):
    end = buf.shape[0]
    i = start
    for r in range(nrows):
        for c in range(ncols):
            while i < end and (buf[i] == 32 or buf[i] == 9 or buf[i] == 13):
                i += 1
            if i >= end:
                return 1, r, c, i
            if buf[i] == 10:
                return 3, r, c, i
            v, j, ok = number(buf, i, end, base)
            if ok == 2:
                return 1, r, c, i
            if ok == 0:
                return 2, r, c, i
            if ok == 3:
                nonfinite[c] = True
            ch = buf[j]
            if not (ch == 32 or ch == 9 or ch == 13 or ch == 10):
                return 2, r, c, i
            out[r, c] = v
            i = j
        while i < end and (buf[i] == 32 or buf[i] == 9 or buf[i] == 13):
            i += 1
        if i >= end:
            return 1, r, ncols, i
        if buf[i] != 10:
            return 4, r, ncols, i
        i += 1
    return 0, nrows, 0, i

@numba.njit(nogil=True, cache=True)
def flat(buf, start, stop, count, out, base):
    """`count` numbers in buf[start:stop], any white space between; a number may end right at `stop`."""
    end = buf.shape[0]
    i = start
    for k in range(count):
        while i < stop and (buf[i] == 32 or buf[i] == 9 or buf[i] == 13 or buf[i] == 10):
            i += 1
        if i >= stop:
            return 1, k, i
        v, j, ok = number(buf, i, end, base)
        if ok == 2:  # ran off the end of the buffer: still being written
            return 1, k, i
        if ok == 0 or j > stop:
            return 2, k, i
        if j < stop:
            ch = buf[j]
            if not (ch == 32 or ch == 9 or ch == 13 or ch == 10):
                return 2, k, i
        out[k] = v
        i = j
    return 0, count, i
