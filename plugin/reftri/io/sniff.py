"""What kind of file is this? Found from the content (the first bytes), never from the name.

`sniff(path)` returns a `Kind`: ``text_dump`` (LIGGGHTS/LAMMPS ``dump custom``, maybe gzip-compressed),
``vtk_legacy`` and ``vtk_xml`` (read by `reftri.io.dump_vtk`, which then tells particles from meshes and
bounding boxes), ``mesh`` (STL, from ``dump mesh/stl``), ``empty`` (nothing written yet), ``other`` (not a
dump at all: a log, a table, a stop file), or ``unsupported``: a known kind that reftri does not read,
with a message that names it and says what to do instead.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass
from pathlib import Path

from reftri.io.dump_base import PathLike

READABLE = ("text_dump", "vtk_legacy", "vtk_xml")


@dataclass(frozen=True)
class Kind:
    kind: str
    what: str = ""  # a description for messages
    gzip: bool = False

    @property
    def readable(self) -> bool:
        return self.kind in READABLE


def _gunzip_head(data: bytes) -> bytes:
    try:
        return zlib.decompressobj(wbits=31).decompress(data, 4096)
    except zlib.error:
        return b""


def sniff_bytes(head: bytes, size: int = -1) -> Kind:
    """The kind of a file whose first bytes are `head` (`size`: the whole file's, for binary STL)."""
    if not head:
        return Kind("empty", "an empty file")
    if head[:2] == b"\x1f\x8b":
        inner = sniff_bytes(_gunzip_head(head))
        if inner.kind == "text_dump":
            return Kind("text_dump", "a gzip-compressed LIGGGHTS/LAMMPS text dump", gzip=True)
        if inner.kind == "empty":
            return Kind("empty", "a gzip file being written")
        return Kind("unsupported", f"gzip-compressed {inner.what or 'data'} (only gzipped text dumps are read; "
                                   "decompress it with gunzip)")
    if head.strip(b"\x00") == b"":
        return Kind("unsupported", "only NUL bytes (a file that was never written: a crash or a full disk)")
    text = head.lstrip()
    if not text:
        return Kind("empty", "only blank space so far")
    for magic in (b"# vtk datafile version", b"<?xml", b"<vtkfile", b"item:"):
        if len(text) < len(magic) and magic.startswith(text.lower()):  # the first bytes of a file being written
            return Kind("empty", "the first bytes of a file being written")
    if text.lstrip(b"\x00").startswith(b"ITEM:"):  # the text reader names the line with the NUL bytes
        return Kind("text_dump", "a LIGGGHTS/LAMMPS text dump")
    low = text[:200].lower()
    if low.startswith(b"# vtk datafile"):
        return Kind("vtk_legacy", "a legacy VTK file")
    if low.startswith(b"<?xml") or low.startswith(b"<vtkfile"):
        if b"<vtkfile" in head[:2000].lower():
            if b'type="collection"' in head[:2000].lower():
                return Kind("unsupported", "a ParaView collection (.pvd); pass the data files it lists "
                                           "(a glob of them) instead")
            if b'type="vtkmultiblockdataset"' in head[:2000].lower():
                return Kind("unsupported", "a VTK multiblock file (.vtm); pass its particle files instead")
            return Kind("vtk_xml", "a VTK XML file")
        if b"<" not in text[5:] or (size == len(head) and b">" not in text[text.find(b"<", 5):]):
            return Kind("empty", "the first bytes of an XML file being written")
        return Kind("other", "an XML file that is not VTK")
    if low.startswith(b"solid") and (b"facet" in low or size < 200):
        return Kind("mesh", "an ASCII STL mesh (dump mesh/stl)")
    if size >= 84 and len(head) >= 84:
        ntri = int.from_bytes(head[80:84], "little")
        if size == 84 + 50 * ntri:
            return Kind("mesh", "a binary STL mesh (dump mesh/stl)")
    if head.startswith(b"\x89HDF"):
        return Kind("unsupported", "an HDF5 file (dump h5md?); write 'dump custom' or 'dump custom/vtk' instead")
    if head.startswith(b"CDF\x01") or head.startswith(b"CDF\x02"):
        return Kind("unsupported", "a NetCDF file (dump netcdf); write 'dump custom' or 'dump custom/vtk' instead")
    if b"LammpS RestartT" in head[:64] or head.startswith(b"LammpS"):
        return Kind("unsupported", "a LAMMPS/LIGGGHTS restart file; write 'dump custom' from the run instead")
    lines = text.split(b"\n", 3)
    if len(lines) >= 2 and lines[0].strip().isdigit() and (b"Atoms" in lines[1] or b"Timestep" in lines[1]):
        return Kind("unsupported", "a 'dump xyz' file, which has no ids or radii; write 'dump custom ... id x y z "
                                   "vx vy vz radius' instead")
    if b"atoms" in low and (b"lammps" in low or b"liggghts" in low or b"xlo xhi" in low):
        return Kind("unsupported", "a LAMMPS/LIGGGHTS data file (write_data); reftri reads dumps: write "
                                   "'dump custom ... id x y z vx vy vz radius' instead")
    if b"\x00" in head[:4096]:
        return Kind("other", "a binary file of unknown format (a LAMMPS binary dump, *.bin? reftri reads text "
                             "'dump custom' and 'dump custom/vtk')")
    first = text.split(b"\n", 1)[0][:60].decode("latin-1", "replace").strip()
    return Kind("other", f"not a dump (first line {first!r})")


def sniff(path: PathLike) -> Kind:
    """The kind of the file at `path` (from its first 4 KiB)."""
    p = Path(path)
    try:
        with open(p, "rb") as fh:
            head = fh.read(4096)
            size = p.stat().st_size
    except FileNotFoundError:
        return Kind("empty", "a file that does not exist (yet)")
    return sniff_bytes(head, size)
