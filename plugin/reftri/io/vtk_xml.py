"""VTK XML files (.vtp PolyData, .vtu UnstructuredGrid, .vtr RectilinearGrid, .pvtp/.pvtu) -> `VtkData`.

Writers met in practice: LIGGGHTS ``dump custom/vtk`` with a .vtp/.vtu name (ASCII, or ``binary yes``:
inline base64 with a UInt32 size header), YADE's VTKRecorder (``spheres.N.vtu``: appended base64 data,
zlib-compressed in 32 KiB blocks) and pyvista/ParaView (appended raw). So: formats ascii, binary and
appended (raw or base64); no compression, vtkZLibDataCompressor or vtkLZMADataCompressor
(vtkLZ4DataCompressor is refused with a message: Python has no LZ4 decoder); header_type UInt32 or UInt64;
LittleEndian or BigEndian. A .pvtp/.pvtu is returned with role ``parallel`` and the piece files it lists.

The XML header is read with a tag scanner, not an XML parser: appended raw data is not XML.

meshio 5.3.5 reads .vtu but not .vtp (``ReadError: Could not deduce file format``) nor .pvtu; on a
10^6-point .vtu its reader takes about as long as this one (benchmarks/dump_parse.py prints both).
"""
from __future__ import annotations

import base64
import binascii
import lzma
import re
import zlib
from typing import Dict, List, Optional, Tuple

import numpy as np

from reftri.io import fastparse
from reftri.io.dump_base import DumpError, Incomplete
from reftri.io.vtk_data import VtkData

_DTYPES = {"Int8": "i1", "UInt8": "u1", "Int16": "i2", "UInt16": "u2", "Int32": "i4", "UInt32": "u4",
           "Int64": "i8", "UInt64": "u8", "Float32": "f4", "Float64": "f8"}
_TAG = re.compile(rb"<(/?)([A-Za-z_][\w.-]*)((?:[^>\"']|\"[^\"]*\"|'[^']*')*?)(/?)>")
_ATTR = re.compile(rb"([A-Za-z_][\w.:-]*)\s*=\s*(\"[^\"]*\"|'[^']*')")


def _lstrip(content) -> memoryview:
    """`content` without its leading white space, without copying it."""
    mv = memoryview(content)
    k = 0
    n = len(mv)
    while k < n and mv[k] in (32, 9, 10, 13):
        k += 1
    return mv[k:]


def _attrs(text: bytes) -> Dict[str, str]:
    return {m.group(1).decode(): m.group(2)[1:-1].decode("utf-8", "replace") for m in _ATTR.finditer(text)}


class _Reader:
    def __init__(self, buf: bytes, path: str):
        self.buf, self.path = buf, path
        head_end = buf.find(b"<AppendedData")
        self.head = buf if head_end < 0 else buf[:head_end]
        self.appended: Optional[int] = None  # offset of the first appended byte (after '_')
        self.app_encoding = "raw"
        if head_end >= 0:
            m = _TAG.match(buf, head_end)
            if m is None:
                raise Incomplete("the file ends inside <AppendedData>", reason="truncated VTK XML file")
            self.app_encoding = _attrs(m.group(3)).get("encoding", "raw")
            us = buf.find(b"_", m.end())
            if us < 0:
                raise Incomplete("the file ends before the appended data", reason="truncated VTK XML file")
            self.appended = us + 1
        self.header_type = "UInt32"
        self.byte_order = "<"
        self.compressor = ""

    def line_of(self, pos: int) -> int:
        return self.buf.count(b"\n", 0, pos) + 1

    # -------------------------------------------------------------------------------------- arrays
    def array(self, attrs: Dict[str, str], content: bytes, pos: int, count_tuples: int) -> np.ndarray:
        name = attrs.get("Name", "?")
        code = _DTYPES.get(attrs.get("type", ""))
        if code is None:
            raise DumpError(self.path, self.line_of(pos), f"DataArray {name!r}: unsupported type {attrs.get('type')!r}")
        ncomp = int(attrs.get("NumberOfComponents", "1"))
        count = count_tuples * ncomp
        fmt = attrs.get("format", "ascii")
        dtype = np.dtype(self.byte_order + code)
        if fmt == "ascii":  # parsed in place in the file's bytes (a number may end at '</DataArray>')
            res = fastparse.parse_numbers(self.head, pos, pos + len(content), count)
            if res.status != fastparse.OK:
                raise DumpError(self.path, self.line_of(pos), f"DataArray {name!r}: {res.row} of {count} values "
                                                              "readable in its ASCII data")
            vals = res.values
        elif fmt == "binary":
            vals = self._decode_binary(_lstrip(content), dtype, count, name, pos)
        elif fmt == "appended":
            if self.appended is None:
                raise DumpError(self.path, self.line_of(pos), f"DataArray {name!r} is appended but the file has no "
                                                              "<AppendedData>")
            vals = self._decode_appended(int(attrs.get("offset", "0")), dtype, count, name, pos)
        else:
            raise DumpError(self.path, self.line_of(pos), f"DataArray {name!r}: unknown format {fmt!r}")
        if len(vals) != count:
            raise DumpError(self.path, self.line_of(pos), f"DataArray {name!r}: {len(vals)} values, expected {count}")
        return vals.reshape(count_tuples, ncomp) if ncomp > 1 else vals

    def _hsize(self) -> int:
        return 8 if self.header_type == "UInt64" else 4

    def _hdtype(self) -> np.dtype:
        return np.dtype(self.byte_order + ("u8" if self.header_type == "UInt64" else "u4"))

    def _decompress(self, header: np.ndarray, blocks: bytes, name: str, pos: int) -> bytes:
        nblocks = int(header[0])
        sizes = header[3:3 + nblocks].astype(np.int64)
        out, at = [], 0
        for k in range(nblocks):
            chunk = blocks[at:at + int(sizes[k])]
            at += int(sizes[k])
            try:
                if self.compressor == "vtkZLibDataCompressor":
                    out.append(zlib.decompress(chunk))
                elif self.compressor == "vtkLZMADataCompressor":
                    out.append(lzma.decompress(chunk))
                else:
                    raise DumpError(self.path, self.line_of(pos), f"DataArray {name!r}: compressor "
                                    f"{self.compressor!r} is not supported (only zlib and LZMA); write the file "
                                    "uncompressed or with zlib")
            except (zlib.error, lzma.LZMAError) as exc:
                raise DumpError(self.path, self.line_of(pos), f"DataArray {name!r}: corrupt compressed block "
                                                              f"{k + 1} ({exc})") from None
        return b"".join(out)

    def _decode_binary(self, text: bytes, dtype: np.dtype, count: int, name: str, pos: int) -> np.ndarray:
        h = self._hsize()
        try:
            if self.compressor:
                first = base64.b64decode(text[: 4 * -(-h // 3)])
                nblocks = int(np.frombuffer(first[:h], dtype=self._hdtype())[0])
                hlen = (3 + nblocks) * h
                henc = 4 * -(-hlen // 3)
                header = np.frombuffer(base64.b64decode(text[:henc]), dtype=self._hdtype(), count=3 + nblocks)
                raw = self._decompress(header, base64.b64decode(text[henc:]), name, pos)
            else:
                data = base64.b64decode(text)
                nbytes = int(np.frombuffer(data[:h], dtype=self._hdtype())[0])
                raw = data[h:h + nbytes]
        except (binascii.Error, ValueError, IndexError) as exc:
            raise DumpError(self.path, self.line_of(pos), f"DataArray {name!r}: bad base64 data ({exc})") from None
        return np.frombuffer(raw, dtype=dtype, count=min(count, len(raw) // dtype.itemsize))

    def _decode_appended(self, offset: int, dtype: np.dtype, count: int, name: str, pos: int) -> np.ndarray:
        assert self.appended is not None
        start = self.appended + offset
        h = self._hsize()
        buf = self.buf
        if self.app_encoding == "base64":
            return self._appended_base64(start, dtype, count, name, pos)
        if self.compressor:
            need_end = start + 3 * h
            if need_end > len(buf):
                raise Incomplete("the file ends inside the appended data", reason="truncated VTK XML file")
            nblocks = int(np.frombuffer(buf, dtype=self._hdtype(), count=1, offset=start)[0])
            header = np.frombuffer(buf, dtype=self._hdtype(), count=3 + nblocks, offset=start)
            body = start + (3 + nblocks) * h
            total = int(header[3:].sum())
            if body + total > len(buf):
                raise Incomplete("the file ends inside the appended data", reason="truncated VTK XML file")
            raw = self._decompress(header, buf[body:body + total], name, pos)
            return np.frombuffer(raw, dtype=dtype, count=min(count, len(raw) // dtype.itemsize))
        if start + h > len(buf):
            raise Incomplete("the file ends inside the appended data", reason="truncated VTK XML file")
        nbytes = int(np.frombuffer(buf, dtype=self._hdtype(), count=1, offset=start)[0])
        if start + h + nbytes > len(buf):
            raise Incomplete("the file ends inside the appended data", reason="truncated VTK XML file")
        return np.frombuffer(buf, dtype=dtype, count=min(count, nbytes // dtype.itemsize), offset=start + h)

    def _appended_base64(self, start: int, dtype: np.dtype, count: int, name: str, pos: int) -> np.ndarray:
        h = self._hsize()
        buf = self.buf
        try:
            if self.compressor:
                first = base64.b64decode(buf[start:start + 4 * -(-h // 3)])
                nblocks = int(np.frombuffer(first[:h], dtype=self._hdtype())[0])
                hlen = (3 + nblocks) * h
                henc = 4 * -(-hlen // 3)
                header = np.frombuffer(base64.b64decode(buf[start:start + henc]), dtype=self._hdtype(),
                                       count=3 + nblocks)
                total = int(header[3:].sum())
                denc = 4 * -(-total // 3)
                if start + henc + denc > len(buf):
                    raise Incomplete("the file ends inside the appended data", reason="truncated VTK XML file")
                raw = self._decompress(header, base64.b64decode(buf[start + henc:start + henc + denc]), name, pos)
            else:
                first = base64.b64decode(buf[start:start + 4 * -(-h // 3)])
                nbytes = int(np.frombuffer(first[:h], dtype=self._hdtype())[0])
                enc = 4 * -(-(h + nbytes) // 3)
                if start + enc > len(buf):
                    raise Incomplete("the file ends inside the appended data", reason="truncated VTK XML file")
                raw = base64.b64decode(buf[start:start + enc])[h:h + nbytes]
        except (binascii.Error, ValueError) as exc:
            raise DumpError(self.path, self.line_of(pos), f"DataArray {name!r}: bad base64 data ({exc})") from None
        return np.frombuffer(raw, dtype=dtype, count=min(count, len(raw) // dtype.itemsize))


def read_xml(buf: bytes, path: str) -> VtkData:
    """Parse a whole VTK XML file held in `buf`."""
    rd = _Reader(buf, path)
    if not buf[-256:].rstrip().endswith(b"</VTKFile>"):
        raise Incomplete("the file has no closing </VTKFile> yet", line=None,
                         reason="truncated VTK XML file: no closing </VTKFile>")
    head = rd.head
    stack: List[Tuple[str, Dict[str, str], int]] = []
    data: Optional[VtkData] = None
    piece_n = {"points": 0, "cells": 0}
    pieces: List[Dict[str, object]] = []
    cur: Dict[str, object] = {}
    at = 0
    view = memoryview(head)
    while True:
        m = _TAG.search(head, at)
        if m is None:
            break
        at = m.end()
        closing, name = m.group(1) == b"/", m.group(2).decode()
        if name.startswith("?") or name.startswith("!"):
            continue
        attrs = _attrs(m.group(3))
        selfclose = m.group(4) == b"/"
        if closing:
            while stack and stack[-1][0] != name:
                stack.pop()
            if stack:
                tag, a, start = stack.pop()
                if tag == "Piece" and data is not None:
                    pieces.append(cur)
            continue
        if name == "VTKFile":
            dtype = attrs.get("type", "")
            rd.header_type = attrs.get("header_type", "UInt32")
            rd.byte_order = ">" if attrs.get("byte_order", "LittleEndian") == "BigEndian" else "<"
            rd.compressor = attrs.get("compressor", "")
            data = VtkData(dataset=dtype, path=path)
        elif name == "Piece" and data is not None:
            if data.dataset in ("PPolyData", "PUnstructuredGrid"):
                data.pieces.append(attrs.get("Source", ""))
            else:
                cur = {"points": None, "point_data": {}, "cell_data": {}, "cells": {}}
                piece_n["points"] = int(attrs.get("NumberOfPoints", "0"))
                piece_n["cells"] = int(attrs.get("NumberOfCells", "0"))
                for k in ("Verts", "Lines", "Strips", "Polys"):
                    if f"NumberOf{k}" in attrs:
                        cur["cells"][k] = int(attrs[f"NumberOf{k}"])  # type: ignore[index]
                if data.dataset == "RectilinearGrid":
                    cur["extent"] = attrs.get("Extent", "")
        if name == "DataArray" and selfclose and data is not None:
            _take_array(rd, data, stack, attrs, b"", m.end(), cur, piece_n)
            continue
        if name == "DataArray" and not selfclose and data is not None:  # jump over the (maybe huge) content
            end = head.find(b"</DataArray>", m.end())
            if end < 0:
                raise Incomplete("the file ends inside a DataArray", reason="truncated VTK XML file")
            _take_array(rd, data, [s_ for s_ in stack], attrs, view[m.end():end], m.end(), cur, piece_n)
            at = end + len(b"</DataArray>")
            continue
        if not selfclose:
            stack.append((name, attrs, m.end()))
    if data is None:
        raise DumpError(path, 1, "not a VTK XML file (no <VTKFile> element)")
    return _assemble(data, pieces)


def _take_array(rd: _Reader, data: VtkData, stack, attrs, content: bytes, pos: int, cur, piece_n) -> None:
    parent = stack[-1][0] if stack else ""
    name = attrs.get("Name", "")
    if parent == "Points":
        cur["points"] = rd.array(attrs, content, pos, piece_n["points"])
    elif parent == "PointData":
        cur["point_data"][name] = rd.array(attrs, content, pos, piece_n["points"])
    elif parent == "CellData":
        ncells = piece_n["cells"] or sum(cur.get("cells", {}).values())
        cur["cell_data"][name] = rd.array(attrs, content, pos, ncells)
    elif parent in ("Cells", "Verts"):
        if name in ("types", "offsets", "connectivity"):
            n = piece_n["cells"] if parent == "Cells" else cur["cells"].get("Verts", 0)
            if name == "connectivity":
                # length known only from the offsets (read before or after): count the values present
                cur.setdefault("conn_attrs", (attrs, content, pos, parent))
            else:
                cur.setdefault(parent, {})[name] = rd.array(attrs, content, pos, n)
    elif parent == "FieldData":
        n = int(attrs.get("NumberOfTuples", "1"))
        data.field_data[name] = rd.array(attrs, content, pos, n)
    elif parent == "Coordinates":
        ext = [int(v) for v in str(cur.get("extent", "0 1 0 1 0 1")).split()]
        axis = len(cur.setdefault("coords", []))
        n = ext[2 * axis + 1] - ext[2 * axis] + 1 if len(ext) == 6 else 2
        cur["coords"].append(rd.array(attrs, content, pos, n))
    cur["_reader"] = rd


def _assemble(data: VtkData, pieces: List[Dict[str, object]]) -> VtkData:
    kind = data.dataset
    if kind in ("PPolyData", "PUnstructuredGrid"):
        data.role = "parallel"
        return data
    if kind == "RectilinearGrid":
        data.role = "box"
        data.why = "a LIGGGHTS bounding-box file (the simulation box), not particles"
        coords = pieces[0].get("coords", []) if pieces else []
        if len(coords) == 3:
            data.bounds = tuple((float(np.min(c)), float(np.max(c))) for c in coords)  # type: ignore[arg-type]
        return data
    if kind not in ("PolyData", "UnstructuredGrid"):
        data.role = "unsupported"
        data.why = f"a VTK XML {kind or 'file'} (not particle data)"
        return data
    pts, pdata, cdata, types, verts = [], {}, {}, [], []
    counts: Dict[str, int] = {}
    base = 0
    for p in pieces:
        x = p.get("points")
        n = 0 if x is None else len(x)  # type: ignore[arg-type]
        if x is not None:
            pts.append(np.asarray(x, dtype=np.float64))
        for k, v in p["cells"].items():  # type: ignore[union-attr]
            counts[k] = counts.get(k, 0) + v
        cells = p.get("Cells") or p.get("Verts") or {}
        if "types" in cells:
            types.append(np.asarray(cells["types"], dtype=np.int64))
            counts["Cells"] = counts.get("Cells", 0) + len(cells["types"])
        if "offsets" in cells and "conn_attrs" in p:
            offsets = np.asarray(cells["offsets"], dtype=np.int64)
            attrs, content, pos, _ = p["conn_attrs"]  # type: ignore[misc]
            total = int(offsets[-1]) if len(offsets) else 0
            conn = p["_reader"].array(attrs, content, pos, total)  # type: ignore[union-attr]
            sizes = np.diff(np.concatenate([[0], offsets]))
            if len(sizes) and np.all(sizes == 1):
                verts.append(np.asarray(conn, dtype=np.int64) + base)
            else:
                verts.append(None)
        for name, v in p["point_data"].items():  # type: ignore[union-attr]
            pdata.setdefault(name, []).append(v)
        for name, v in p["cell_data"].items():  # type: ignore[union-attr]
            cdata.setdefault(name, []).append(v)
        base += n
    data.points = np.concatenate(pts) if pts else np.zeros((0, 3))
    data.point_data = {k: np.concatenate(v) for k, v in pdata.items() if len(v) == len(pieces)}
    data.cell_data = {k: np.concatenate(v) for k, v in cdata.items() if len(v) == len(pieces)}
    data.cell_kinds = counts
    if types:
        data.cell_types = np.concatenate(types)
    if verts and all(v is not None for v in verts):
        data.vertex_points = np.concatenate(verts)  # type: ignore[arg-type]
    data.classify()
    return data
