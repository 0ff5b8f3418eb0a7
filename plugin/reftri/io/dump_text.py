"""LIGGGHTS/LAMMPS ``dump custom`` text files (plain or gzip-compressed) -> raw frames.

One frame::

    ITEM: TIMESTEP
    1000
    ITEM: NUMBER OF ATOMS
    196
    ITEM: BOX BOUNDS pp ff ff          (triclinic: ITEM: BOX BOUNDS xy xz yz pp ff ff)
    0 0.1                              (triclinic: xlo_bound xhi_bound xy)
    0 0.1                              (           ylo_bound yhi_bound xz)
    0 0.1                              (           zlo_bound zhi_bound yz)
    ITEM: ATOMS id type x y z vx vy vz radius
    1 1 0.012 0.012 0.0108 2 0 -0.17 0.004
    ...                                (NUMBER OF ATOMS rows, any row order)

The header is read line by line; the ATOMS block by `reftri.io.fastparse` (numba, GIL released). A frame
counts only when all its rows are complete lines (LIGGGHTS ends every line with a newline: a last line
without one was cut and is never trusted). `TextDumpFile` keeps how far a file has been read, so a file that
LIGGGHTS is still appending to is read on from where the last complete frame ended.
"""
from __future__ import annotations

import mmap
import os
import zlib
from pathlib import Path
from typing import Callable, Iterator, List, Optional, Tuple

from reftri.io import fastparse
from reftri.io.dump_base import NUMBER, DumpError, Incomplete, PathLike, RawFrame, parse_box

_CHUNK = 1 << 24  # bytes read at a time from a multi-frame file (a frame larger than this is read whole)
GZIP_MAGIC = b"\x1f\x8b"

_NUL_REASON = ("NUL bytes: the file was not completely written (a crash or a full disk leaves zero-filled "
               "blocks); the frames before this line are intact")


def _rows(k: int) -> str:
    return f"{k} row" if k == 1 else f"{k} rows"


class _Header:
    """The header items of the frame being scanned."""

    def __init__(self, frame_line: int):
        self.frame_line = frame_line
        self.step: Optional[int] = None
        self.step_line = frame_line
        self.natoms: Optional[int] = None
        self.natoms_line = frame_line
        self.box = None
        self.time: Optional[float] = None


def scan_frame(buf: bytes, pos: int, line: int, path: str,
               prev: Optional[Tuple[int, int, int]], more: bool = False) -> Optional[Tuple[RawFrame, int, int]]:
    """The frame starting at byte `pos` (file line `line`) of `buf`: (raw frame, next pos, next line).

    None if only blank space is left. Raises `Incomplete` if `buf` ends inside the frame (its
    ``reason`` is the message for a finished file), `DumpError` for anything malformed. `prev` is
    (step, natoms, frame line) of the frame before, for the message when a frame has too many rows.
    `more`: more data can be read after `buf`; then a frame that clearly needs more bytes than `buf` holds
    raises `Incomplete` before its rows are parsed (so that a large frame is parsed once).
    """
    end = len(buf)

    def next_line(p: int) -> Tuple[Optional[str], int]:
        nl = buf.find(b"\n", p)
        if nl < 0:
            return None, end
        return buf[p:nl].decode("latin-1").strip(), nl + 1

    # blank lines between frames
    while True:
        s, nxt = next_line(pos)
        if s is None:
            rest = buf[pos:]
            if rest.strip():
                reason = (_NUL_REASON if b"\x00" in rest else "truncated file: the last line has no end-of-line")
                raise Incomplete(f"incomplete line at line {line}", line=line, reason=reason, need=1 << 16)
            return None
        if s:
            break
        pos, line = nxt, line + 1

    hdr = _Header(line)
    frame_pos = pos

    def need_more(what: str, p: int):
        partial = bool(buf[p:].strip())
        raise Incomplete(f"the file ends in the {what} of the frame starting at line {hdr.frame_line}",
                         line=hdr.frame_line,
                         reason=f"truncated frame: the file ends in the {what} of the frame starting at line "
                                f"{hdr.frame_line}" + (" and an incomplete line" if partial else ""),
                         need=1 << 16)

    def value(p: int, ln: int, item: str, kind):
        s, nxt = next_line(p)
        if s is None:
            need_more("header", p)
        try:
            return kind(s), nxt
        except ValueError:
            raise DumpError(path, ln, f"expected {'an integer' if kind is int else 'a number'} after ITEM: {item}, "
                                      f"found {s!r}") from None

    columns: List[str] = []
    while True:
        s, nxt = next_line(pos)
        if s is None:
            need_more("header", pos)
        if not s:
            pos, line = nxt, line + 1
            continue
        if "\x00" in s:
            raise DumpError(path, line, _NUL_REASON)
        if not s.startswith("ITEM:"):
            words = s.split()
            if prev is not None and words and NUMBER.fullmatch(words[0]):
                pstep, pn, pline = prev
                raise DumpError(path, line,
                                f"expected 'ITEM: TIMESTEP' but found a data row: the frame of step {pstep} "
                                f"(line {pline}) has more rows than its NUMBER OF ATOMS ({pn})")
            raise DumpError(path, line, f"expected an 'ITEM:' line, found {s[:60]!r}")
        item = s[5:].strip()
        if item == "TIMESTEP":
            if hdr.step is not None:
                raise DumpError(path, line, f"new ITEM: TIMESTEP but the frame starting at line {hdr.frame_line} "
                                            "has no ITEM: ATOMS section")
            hdr.step, pos = value(nxt, line + 1, item, int)
            hdr.step_line = line
            line += 2
        elif item == "NUMBER OF ATOMS":
            hdr.natoms, pos = value(nxt, line + 1, item, int)
            hdr.natoms_line = line
            if hdr.natoms < 0:
                raise DumpError(path, line + 1, f"negative NUMBER OF ATOMS {hdr.natoms}")
            line += 2
        elif item.startswith("BOX BOUNDS"):
            lines, p = [], nxt
            for _ in range(3):
                t, p = next_line(p)
                if t is None:
                    need_more("header", p)
                lines.append(t)
            hdr.box = parse_box(item, lines, path, line)
            pos, line = p, line + 4
        elif item == "TIME":  # LAMMPS dump_modify time yes
            hdr.time, pos = value(nxt, line + 1, item, float)
            line += 2
        elif item == "UNITS":  # LAMMPS dump_modify units yes
            t, p = next_line(nxt)
            if t is None:
                need_more("header", nxt)
            pos, line = p, line + 2
        elif item == "ATOMS" or item.startswith("ATOMS "):
            columns = item[5:].split()
            atoms_line = line
            if hdr.step is None:
                raise DumpError(path, line, f"ITEM: ATOMS without ITEM: TIMESTEP in the frame starting at line "
                                            f"{hdr.frame_line}")
            if hdr.natoms is None:
                raise DumpError(path, line, f"ITEM: ATOMS without ITEM: NUMBER OF ATOMS in the frame of step "
                                            f"{hdr.step}")
            if not columns:
                raise DumpError(path, line, "ITEM: ATOMS line names no columns")
            pos, line = nxt, line + 1
            break
        elif item.startswith("ENTRIES") or item.startswith("NUMBER OF ENTRIES"):
            raise DumpError(path, line, f"unsupported section {s!r}: this is a 'dump local' file (pair or "
                                        "contact data); reftri reads per-particle dumps ('dump custom' or "
                                        "'dump custom/vtk')")
        else:
            raise DumpError(path, line, f"unsupported section {s!r} (this reader handles 'dump custom' atom files)")

    natoms = hdr.natoms
    assert natoms is not None and hdr.step is not None
    if more and natoms:
        probe, p = min(natoms, 64), pos
        for _ in range(probe):
            p = buf.find(b"\n", p) + 1
            if p <= 0:
                break
        if p <= 0 or pos + (p - pos) * natoms / probe * 1.02 + 4096 > len(buf):
            row_bytes = (p - pos) / probe if p > 0 else 16 * len(columns)
            raise Incomplete("more data needed", need=int(pos - frame_pos + row_bytes * natoms * 1.05) + (1 << 16))
    res = fastparse.parse_rows(buf, pos, natoms, len(columns))
    if res.status == fastparse.INCOMPLETE:
        last_nl = buf.rfind(b"\n", pos)
        partial = bool(buf[(last_nl + 1) if last_nl >= 0 else pos:].strip())
        done = res.row
        used = max((last_nl + 1) - pos, 1)
        est = int(used * natoms / max(done, 1) * 1.1) + (1 << 16) if done else (natoms * 64 * len(columns) // 4 + (1 << 16))
        desc = (f"step {hdr.step} (line {hdr.step_line}) declares {natoms} atoms (line {hdr.natoms_line}) "
                f"but the file ends after {_rows(done)}")
        desc_full = desc + (" and an incomplete line" if partial else "")
        nul = buf.find(b"\x00", pos)
        if partial and nul >= 0:
            raise Incomplete(desc_full, line=line + bytes(buf[pos:nul]).count(b"\n"),
                             reason=_NUL_REASON, need=est)
        raise Incomplete(desc_full, line=hdr.frame_line, reason="truncated frame: " + desc_full, need=est)
    if res.status != fastparse.OK:
        _raise_row_error(buf, pos, line, res, columns, hdr, path)
    arrays = [res.values[:, j] for j in range(len(columns))]
    raw = RawFrame(step=hdr.step, time=hdr.time, box=hdr.box, columns=columns, arrays=arrays,
                   frame_line=hdr.frame_line, step_line=hdr.step_line, atoms_line=atoms_line, row_line=line,
                   matrix=res.values)
    raw.notes["natoms_line"] = hdr.natoms_line
    if res.nonfinite is not None:
        raw.notes["nonfinite"] = res.nonfinite
    return raw, res.end, line + natoms


def _raise_row_error(buf: bytes, pos: int, row_line: int, res, columns: List[str], hdr: _Header, path: str):
    """DumpError for the row where the fast parse stopped, with the message of a line-by-line reader."""
    r = res.row
    at = min(res.end, len(buf))
    ls = buf.rfind(b"\n", pos, at)
    ls = pos if ls < 0 else ls + 1
    le = buf.find(b"\n", ls)
    text = buf[ls: le if le >= 0 else len(buf)]
    line = row_line + r
    k = len(columns)
    if text.startswith(b"ITEM:"):
        raise DumpError(path, line,
                        f"truncated frame: step {hdr.step} (line {hdr.step_line}) declares {hdr.natoms} atoms "
                        f"(line {hdr.natoms_line}) but only {_rows(r)} follow before this line")
    if b"\x00" in text:
        raise DumpError(path, line, _NUL_REASON)
    fields = text.decode("latin-1").split()
    if len(fields) != k:
        what = "a blank line" if not fields else f"{len(fields)} fields"
        raise DumpError(path, line, f"expected {k} fields ({' '.join(columns)}) but found {what}")
    for j, tok in enumerate(fields):
        if not NUMBER.fullmatch(tok):
            raise DumpError(path, line, f"non-numeric value {tok!r} in column {columns[j]!r} (field {j + 1})")
    raise DumpError(path, line, "could not parse this row")  # pragma: no cover


# ------------------------------------------------------------------------------------------ byte sources
def _gunzip(fh, skip: int) -> Iterator[Tuple[bytes, bool]]:
    """Decompressed chunks of a gzip file (members concatenated), the first `skip` bytes dropped.

    Ends with (b"", complete): complete is False when the file stops inside a member (still being written,
    or cut short).
    """
    fh.seek(0)
    d = zlib.decompressobj(wbits=31)
    in_member = False
    dropped = 0
    while True:
        comp = fh.read(1 << 22)
        if not comp:
            break
        while comp:
            out = d.decompress(comp)
            in_member = True
            comp = b""
            if d.eof:
                in_member = False
                comp = d.unused_data
                d = zlib.decompressobj(wbits=31)
                if not comp.strip(b"\x00"):  # zero padding after the last member
                    comp = b""
            if dropped < skip:
                cut = min(skip - dropped, len(out))
                out = out[cut:]
                dropped += cut
            if out:
                yield out, True
    yield b"", not in_member


class TextDumpFile:
    """Reading state of one text dump file: how far it has been consumed.

    `read(final)` yields the raw frames completed since the last call; ``final`` says the file is
    finished (a truncated last frame is then an error, not something to wait for).
    """

    def __init__(self, path: PathLike):
        self.path = Path(path)
        self.name = str(path)
        self.offset = 0  # bytes consumed (end of the last accepted frame; of the decompressed text for gzip)
        self.line = 1  # line number at offset
        self.nframes = 0
        self.done = False
        self.tail: Optional[str] = None  # incomplete frame waiting at the end
        self.size = -1  # size at the last read
        self.prev: Optional[Tuple[int, int, int]] = None  # (step, natoms, line) of the last frame
        self.gzip: Optional[bool] = None

    def first_step(self) -> Optional[int]:
        """The step of the file's first frame, from its first lines (None if not readable yet)."""
        try:
            with open(self.path, "rb") as fh:
                head = fh.read(1 << 12)
                if head.startswith(GZIP_MAGIC):
                    fh.seek(0)
                    head = b"".join(c for c, _ in _take(_gunzip(fh, 0), 1 << 12))
        except OSError:
            return None
        lines = head.split(b"\n")
        for k, ln in enumerate(lines[:-1]):
            if ln.strip() == b"ITEM: TIMESTEP" and k + 1 < len(lines) - 1:
                try:
                    return int(lines[k + 1])
                except ValueError:
                    return None
        return None

    def read(self, final: bool, build: Optional[Callable[[RawFrame], object]] = None) -> Iterator[object]:
        """New complete frames from offset on: raw frames, or ``build(raw)`` of each.

        With `build`, the raw frame is dropped before the built one is handed out, so that only one frame's
        table is held while the caller works on it. The file is read in chunks (a frame larger than a chunk
        is read whole, its size estimated from its first rows).
        """
        try:
            fh = open(self.path, "rb")
        except FileNotFoundError:
            if final:
                raise
            return
        with fh:
            size = os.fstat(fh.fileno()).st_size
            if self.gzip is None:
                if size == 0 and not final:
                    return
                self.gzip = fh.read(2) == GZIP_MAGIC
            if size < self.size or (not self.gzip and size < self.offset):
                raise DumpError(self.name, None,
                                f"file shrank from {max(self.offset, self.size)} to {size} bytes while being read "
                                "(rewritten by a new run?)")
            self.size = size
            self.tail = None
            if self.gzip:
                src = _GzipSource(fh, self.offset, self.name)
                buf = bytearray()
                base_offset, pos = self.offset, 0
            else:  # the whole file mapped: no copy of its text, the pages come from the page cache
                src = _Mapped()
                buf = mmap.mmap(fh.fileno(), size, access=mmap.ACCESS_READ) if size else b""
                base_offset, pos = 0, self.offset
            want = 0
            try:
                while True:
                    if not src.at_end and (len(buf) - pos < want or pos >= len(buf)):
                        if pos:
                            del buf[:pos]
                            base_offset += pos
                            pos = 0
                        src.fill(buf, max(want - len(buf), 0))
                    try:
                        got = scan_frame(buf, pos, self.line, self.name, self.prev, more=not src.at_end)
                    except Incomplete as inc:
                        if not src.at_end:
                            want = max(inc.need, 2 * (len(buf) - pos), 1 << 16)
                            continue
                        self.tail = inc.description
                        if final:
                            raise DumpError(self.name, inc.line, inc.reason) from None
                        break
                    if got is None:
                        if not src.at_end:
                            want = len(buf) - pos + 1
                            continue
                        if self.gzip and not src.complete and final:
                            raise DumpError(self.name, self.line, "the gzip stream ends early: the file was not "
                                                                  "completely written")
                        break
                    raw, pos, self.line = got
                    want = 0
                    self.offset = base_offset + pos
                    if self.gzip and pos > len(buf) // 2:  # drop this frame's text before its table is sorted
                        buf = bytearray(buf[pos:])
                        base_offset += pos
                        pos = 0
                    self.prev = (raw.step, raw.n, raw.frame_line or 0)
                    self.nframes += 1
                    box = [raw if build is None else build(raw)]
                    del raw, got
                    yield box.pop()  # hold no reference while the caller works on it
            finally:
                if isinstance(buf, mmap.mmap):
                    buf.close()
        if final:
            if self.nframes == 0:
                raise DumpError(self.name, None, "no frames: the file is empty (no ITEM: TIMESTEP)")
            self.done = True


class _Mapped:
    """A mapped file: everything up to its size when opened is there at once."""

    at_end = True
    complete = True

    def fill(self, buf, need: int) -> None:  # pragma: no cover - never asked: at_end
        raise AssertionError("a mapped file has nothing more to read")


class _GzipSource:
    """The decompressed text of a gzip file from decompressed offset `offset`, appended on demand."""

    def __init__(self, fh, offset: int, name: str):
        self.chunks = _gunzip(fh, offset)
        self.name = name
        self.at_end = False
        self.complete = True

    def fill(self, buf: bytearray, need: int) -> None:
        goal = len(buf) + max(need, _CHUNK)
        try:
            for data, complete in self.chunks:
                if not data:
                    self.at_end, self.complete = True, complete
                    return
                buf += data
                if len(buf) >= goal:
                    return
        except zlib.error as exc:
            raise DumpError(self.name, None, f"corrupt gzip data ({exc})") from None
        self.at_end = True


def _take(chunks: Iterator[Tuple[bytes, bool]], n: int) -> Iterator[Tuple[bytes, bool]]:
    got = 0
    for c, ok in chunks:
        yield c, ok
        got += len(c)
        if got >= n:
            return

