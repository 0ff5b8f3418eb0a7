"""What a VTK file holds, as far as the dump readers need it: points, named arrays, and what it is.

Both VTK readers (`reftri.io.vtk_legacy`, `reftri.io.vtk_xml`) fill a `VtkData`; ``role`` says what the file
is: ``particles`` (points with vertex cells or none: LIGGGHTS ``dump custom/vtk``, YADE VTKRecorder
``spheres``), ``mesh`` (lines, polygons or other cells: ``dump mesh/vtk``, VTKRecorder ``facets``,
``intr``), ``box`` (LIGGGHTS's ``*_boundingBox_*`` rectilinear grid: the simulation box), ``parallel`` (a
.pvtp/.pvtu that lists piece files) or ``unsupported`` (``why`` says what it is).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import numpy as np

VTK_VERTEX = 1
VTK_POLY_VERTEX = 2


@dataclass
class VtkData:
    dataset: str
    title: str = ""
    path: str = ""
    points: Optional[np.ndarray] = None
    point_data: Dict[str, np.ndarray] = field(default_factory=dict)
    cell_data: Dict[str, np.ndarray] = field(default_factory=dict)
    #: arrays of the dataset as a whole (XML <FieldData>, e.g. TimeValue)
    field_data: Dict[str, np.ndarray] = field(default_factory=dict)
    #: number of cells of each kind (legacy section names, or XML Verts/Lines/Polys/Strips/Cells)
    cell_kinds: Dict[str, int] = field(default_factory=dict)
    cell_types: Optional[np.ndarray] = None
    #: the point of each cell, when every cell is a single vertex
    vertex_points: Optional[np.ndarray] = None
    role: str = ""
    why: str = ""
    bounds: Optional[Tuple[Tuple[float, float], ...]] = None
    pieces: List[str] = field(default_factory=list)

    @property
    def n(self) -> int:
        return 0 if self.points is None else int(self.points.shape[0])

    def set_cells(self, sizes: np.ndarray, connectivity: np.ndarray) -> None:
        """Cells given as sizes and a connectivity list (VTK 5.1 OFFSETS/CONNECTIVITY, XML offsets)."""
        if len(sizes) and bool(np.all(sizes == 1)):
            self.vertex_points = connectivity[: len(sizes)]

    def set_cells_flat(self, arr: np.ndarray) -> None:
        """Cells given as [n, id, id, ..., n, id, ...] (legacy VTK before 5.1)."""
        if len(arr) % 2 == 0 and len(arr) and bool(np.all(arr[0::2] == 1)):
            self.vertex_points = arr[1::2]

    def classify(self) -> None:
        """Set ``role`` to particles or mesh from the cells."""
        other = {k: v for k, v in self.cell_kinds.items()
                 if v and k.upper() in ("LINES", "POLYGONS", "TRIANGLE_STRIPS", "POLYS", "STRIPS")}
        types = self.cell_types
        non_vertex = types is not None and len(types) and bool(np.any((types != VTK_VERTEX) & (types != VTK_POLY_VERTEX)))
        if other or non_vertex:
            self.role = "mesh"
            if other:
                what = ", ".join(f"{v} {k.lower()}" for k, v in other.items())
            else:
                what = f"{int(np.sum(types != VTK_VERTEX))} cells that are not vertices"
            self.why = f"a mesh ({what}), not particles"
            return
        self.role = "particles"
        n = self.n
        if self.cell_data and self.vertex_points is not None and len(self.vertex_points) == n:
            vp = np.asarray(self.vertex_points, dtype=np.int64)
            if n == 0 or (vp.min() >= 0 and vp.max() < n and len(np.unique(vp)) == n):
                for name, vals in self.cell_data.items():
                    if name in self.point_data or vals.shape[0] != n:
                        continue
                    out = np.empty_like(vals)
                    out[vp] = vals
                    self.point_data[name] = out
