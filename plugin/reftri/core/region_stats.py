"""Statistics of one output step over its regions (method.md sec. 4): structured, without file names.

For every region ('all' and the configured ones) and quantity: the plain mean over the simplices whose
centroid is inside, with std, standard error and CI (`reftri.core.stats.summarize_columns`); the
post-stratified area mean (cells of `area_cell` edge lengths weighted by their area of material); and the
gdot_max-weighted mean directions of the two conjugate shear families (paper fig. 10, 2D).
`reftri.io.schema.stats_row` turns a step's statistics into a stats.csv row.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Dict, List, Mapping, Optional, Tuple

import numpy as np

from reftri.core.kinematics import SimplexFields
from reftri.core.stats import CellGrid, Summary, area_summary, conjugate_direction_means, summarize, summarize_columns

#: fewer valid simplices than this in a region: its confidence interval is not to be trusted (and is NaN below 2)
MIN_SIMPLICES_FOR_CI = 10


@dataclass
class RegionStatistics:
    """The statistics of one region at one step."""

    n: int  #: simplices whose centroid is inside (valid or not)
    plain: Dict[str, Summary]  #: quantity -> plain mean over the simplices
    area: Optional[Dict[str, Summary]]  #: quantity -> area mean (None when area_cell is 0)
    directions: Optional[Dict[str, float]]  #: conjugate direction means (2D), keys of conjugate_direction_means
    n_valid: int = 0  #: valid simplices inside


def region_statistics(
    values: Mapping[str, np.ndarray],
    centroids: np.ndarray,
    fields: SimplexFields,
    regions: Mapping[str, Optional[object]],
    *,
    ci: float,
    ci_method: str,
    cell_size: Optional[float],
    points: np.ndarray,
    tiling: Optional[Callable[[], Tuple[Optional[np.ndarray], Optional[np.ndarray]]]] = None,
    cell_grid: Optional[Callable[[str, np.ndarray], CellGrid]] = None,
) -> Dict[str, RegionStatistics]:
    """Statistics of every region.

    `values`: quantity -> per-simplex values (NaN where invalid); `regions`: name -> resolved region (None:
    the whole specimen); `cell_size`: side of the area means' cells (None: no area means). The cells' weights:
    `cell_grid(region name, the region's particle centres)` gives the weighted `CellGrid` (the Tracker's,
    `tiling.MaterialCells`); or `tiling()` gives (centroids, areas) of a tiling of all centres, called at most
    once, or (None, None) (cells then weigh by particle count).
    """
    out: Dict[str, RegionStatistics] = {}
    names: List[str] = list(values)
    whole_tiling = None
    for rname, reg in regions.items():
        inside = np.ones(len(centroids), dtype=bool) if reg is None else reg.contains(centroids)
        grid = cells = None
        if cell_size is not None and cell_grid is not None:
            grid = cell_grid(rname, points if reg is None else points[reg.contains(points)])
            cells = grid.index(centroids[inside])
        elif cell_size is not None:
            if whole_tiling is None:
                whole_tiling = tiling()
            tc, ta = whole_tiling
            if reg is not None and tc is not None:
                keep = reg.contains(tc)
                tc, ta = tc[keep], ta[keep]
            grid = CellGrid.over(points if reg is None else points[reg.contains(points)], cell_size, tc, ta)
            cells = grid.index(centroids[inside])
        V = np.stack([values[q][inside] for q in names], axis=1) if names else np.empty((int(inside.sum()), 0))
        if ci_method == "t":  # all quantities at once
            plain, area = summarize_columns(V, ci=ci, cells=cells, cell_weight=None if grid is None else grid.weight)
        else:
            plain = [summarize(V[:, j], ci=ci, method=ci_method) for j in range(len(names))]
            area = None if cells is None else [area_summary(V[:, j], cells, grid.weight, ci=ci)
                                               for j in range(len(names))]
        directions = None
        if fields.theta is not None:
            ok = inside & fields.valid
            directions = conjugate_direction_means(fields.theta[ok], fields.gdot_max[ok])
        out[rname] = RegionStatistics(
            n=int(inside.sum()),
            plain={q: plain[j] for j, q in enumerate(names)},
            area=None if area is None else {q: area[j] for j, q in enumerate(names)},
            directions=directions,
            n_valid=int((inside & fields.valid).sum()),
        )
    return out
