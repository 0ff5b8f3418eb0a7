"""reftri: the reference-triangle method of Fu & Dafalias for DEM granular simulations.

Random, overlapping reference triangles (tetrahedra in 3D) attached to particle
centres each give a velocity gradient L, its rate of deformation D and spin W,
and the maximum local shear flow rate and direction; statistics over many such
queries measure the deformation of any region (see method.md).

Public interface: `velocity_gradient`, `velocity_gradient_from_positions`,
`shear_flow`, `sample_simplices`, `delaunay_simplices` (periodic cells: `PeriodicCell`,
`sample_periodic_simplices`, `tiling_mean_gradient`); the pipeline is `Frame` -> `Tracker`.
Importing this package never imports vtk or pyvista.
"""
__version__ = "0.1.0"

from .core.cell import PeriodicCell
from .core.frame import Frame, FrameError
from .core.kinematics import (
    FLAG_DEGENERATE,
    FLAG_FLIPPED,
    FLAG_MISSING,
    FLAG_NO_SHEAR_PLANE,
    FLAG_OK,
    SimplexFields,
    principal_rates,
    rate_of_deformation,
    shear_flow,
    shear_flow_2d,
    shear_flow_3d,
    simplex_fields,
    simplex_fields_from_positions,
    simplex_quality,
    spin,
    trace,
    velocity_gradient,
    velocity_gradient_from_positions,
)
from .core.periodic import sample_periodic_simplices, tiling_mean_gradient
from .core.regions import Box, ParticlePolygon, Polygon
from .core.sampling import delaunay_simplices, rattler_mask, sample_simplices
from .core.stats import adaptive_sample, bootstrap_ci, conjugate_direction_means, direction_histogram, summarize
from .core.tracker import Tracker, TrackerConfig

__all__ = [
    "__version__", "Frame", "FrameError", "FLAG_OK", "FLAG_FLIPPED", "FLAG_DEGENERATE", "FLAG_MISSING", "FLAG_NO_SHEAR_PLANE",
    "SimplexFields", "principal_rates", "rate_of_deformation", "shear_flow", "shear_flow_2d", "shear_flow_3d",
    "simplex_fields", "simplex_fields_from_positions", "simplex_quality", "spin", "trace", "velocity_gradient",
    "velocity_gradient_from_positions", "Box", "ParticlePolygon", "Polygon", "delaunay_simplices",
    "rattler_mask", "sample_simplices", "adaptive_sample", "bootstrap_ci", "conjugate_direction_means",
    "direction_histogram", "summarize", "Tracker", "TrackerConfig", "PeriodicCell", "sample_periodic_simplices",
    "tiling_mean_gradient",
]
