"""VTI (VTK XML ImageData) files and their PVD series, written atomically (no vtk import: runs inside YADE).

A regular grid field (`reftri.core.particle_fields.GridField`): node (i, j, k) at origin + (i, j, k) h,
point data in VTK order (x fastest), every array raw little-endian appended binary like the VTU writer
(`reftri.io.vtu`). (N, d, d) tensors become 9-component tensors, (N, 2) vectors 3-component ones. Read by
VTK, ParaView (pvpython) and pyvista (`pyvista.read`); a `.pvd` lists the steps.
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from reftri.io.vtu import PvdSeries, _prepare, _vtk_array, atomic_write_bytes, quoteattr


def _vti_chunks(shape: Sequence[int], origin: Sequence[float], spacing: float, point_data) -> list:
    nx, ny, nz = (int(s) for s in shape)
    blocks: list = []
    offset = 0
    arrays = []
    for name, a in point_data.items():
        arr, vtype, ncomp = _vtk_array(name, a)
        blocks.extend((np.uint64(arr.nbytes).tobytes(), arr.reshape(-1).view(np.uint8).data))
        comps = "" if arr.ndim == 1 else f' NumberOfComponents="{ncomp}"'
        arrays.append(f'<DataArray type="{vtype}" Name={quoteattr(name)}{comps} format="appended" offset="{offset}"/>')
        offset += 8 + arr.nbytes
    ext = f"0 {nx - 1} 0 {ny - 1} 0 {nz - 1}"
    o = " ".join(repr(float(v)) for v in origin)
    h = repr(float(spacing))
    head = (
        '<?xml version="1.0"?>\n'
        '<VTKFile type="ImageData" version="1.0" byte_order="LittleEndian" header_type="UInt64">\n'
        f'<ImageData WholeExtent="{ext}" Origin="{o}" Spacing="{h} {h} {h}">\n'
        f'<Piece Extent="{ext}">\n<PointData>{"".join(arrays)}</PointData>\n<CellData></CellData>\n'
        "</Piece></ImageData>\n"
        '<AppendedData encoding="raw">\n_'
    )
    return [head.encode("utf-8"), *blocks, b"\n</AppendedData>\n</VTKFile>\n"]


def write_vti(path: Path, shape: Sequence[int], origin: Sequence[float], spacing: float,
              point_data: Mapping[str, np.ndarray]) -> None:
    """One VTI: a regular grid of shape (nx, ny, nz) with point data of nx*ny*nz rows (x fastest)."""
    shape = tuple(int(s) for s in shape)
    if len(shape) != 3 or min(shape) < 1:
        raise ValueError(f"grid shape must be three positive numbers (nz = 1 in 2D), got {shape}")
    if not (np.isfinite(spacing) and spacing > 0):
        raise ValueError(f"grid spacing must be positive, got {spacing}")
    n = int(np.prod(shape))
    pd = {k: _prepare(k, v, n, "point") for k, v in point_data.items()}
    origin3 = list(origin) + [0.0] * (3 - len(origin))
    atomic_write_bytes(Path(path), _vti_chunks(shape, origin3, spacing, pd))


class ImageSeriesWriter(PvdSeries):
    """A VTI/PVD time series in one folder: `<name>_<step>.vti` files and `<name>.pvd` (rewritten atomically
    after each file, so it lists only complete steps)."""

    extension = "vti"

    def __init__(self, out: Path, name: str = "field", *, resume: bool = False):
        super().__init__(out, name, resume=resume)

    def write(self, time: float, step: int, shape, origin, spacing, point_data) -> Path:
        fname = self._file_name(step)
        write_vti(self.out / fname, shape, origin, spacing, point_data)
        return self._publish(time, fname)
