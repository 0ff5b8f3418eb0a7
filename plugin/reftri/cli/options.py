"""Command-line options shared by the simulator adapters (`reftri liggghts`, `reftri dumps`, `reftri watch`).

All of them end in a `TrackerConfig`, so every adapter offers the same choices.
"""
from __future__ import annotations

import argparse
from typing import Dict, List, Optional

import numpy as np

from reftri.core.frame import Frame
from reftri.core.regions import Box
from reftri.core.tracker import TrackerConfig


def add_tracker_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("reference simplices")
    g.add_argument("--out", required=True, help="run folder for the VTU/PVD series, stats.csv and summary.json")
    g.add_argument("--edge-length", type=float, default=None,
                   help="simplex edge length in length units (default: --edge-diameters mean diameters)")
    g.add_argument("--edge-diameters", type=float, default=5.0, help="edge length in mean diameters (default 5)")
    g.add_argument("--count", type=int, default=3000, help="simplices per output step (default 3000)")
    g.add_argument("--rate", choices=["velocity", "increment"], default=None,
                   help="L from velocities, or from position increments between output steps "
                        "(central difference, method.md sec. 2). Default: velocity when available")
    g.add_argument("--mode", choices=["resample", "persistent"], default="resample",
                   help="fresh simplices each step, or simplices attached to the same particles with integrals")
    g.add_argument("--region", action="append", default=[], metavar="NAME=X0,Y0,X1,Y1",
                   help="a statistics window (axis-aligned box); repeatable")
    g.add_argument("--middle", nargs=2, type=float, default=None, metavar=("FX", "FY"),
                   help="add a region 'middle': the central FX x FY fraction of the first frame's particle "
                        "bounding box (a fixed window away from bulging sides, paper fig. 8b)")
    g.add_argument("--radius-quantile", type=float, default=0.0,
                   help="only particles at or above this radius quantile are vertices")
    g.add_argument("--prefer-large", type=float, default=0.0, help="weight of radius when snapping vertices")
    g.add_argument("--keep-rattlers", action="store_true",
                   help="do not exclude particles with fewer than d contacts (needs a contact count)")
    g.add_argument("--min-contacts", type=int, default=None, help="rattler threshold (default: d)")
    g.add_argument("--area-cell", type=float, default=1.0,
                   help="cell side, in edge lengths, of the post-stratified area means written beside the plain "
                        "means ({region}_{Q}_area_mean ...; 0: none; default 1)")
    g.add_argument("--seed", type=int, default=None)
    g.add_argument("--vtu-every", type=int, default=1, help="write a VTU every N output steps (0: never)")
    g.add_argument("--vtu-count", type=int, default=None,
                   help="write only the first N simplices of each step to the VTU (a random subset; the statistics "
                        "use all --count of them)")
    f = p.add_argument_group("per-particle fields")
    f.add_argument("--point-fields", action="store_true",
                   help="write per-particle L, D, W, tr L, gdot_max (field_* point data of the VTU series): the "
                        "robust combination of the simplices incident to each particle")
    f.add_argument("--field-edge", type=float, default=None,
                   help="edge length of the field's simplices in length units (default: the statistics edge length)")
    f.add_argument("--field-per-point", type=float, default=8.0, help="simplices per particle of the field (default 8)")
    f.add_argument("--field-combine", choices=["robust", "mean"], default="robust",
                   help="robust (particles moving unlike their neighbours, e.g. rattlers, left out) or mean")
    f.add_argument("--field-grid", type=float, default=None, metavar="SPACING",
                   help="also the field on a regular grid of this spacing in field edge lengths (e.g. 0.5): a VTI "
                        "series field_<step>.vti with field.pvd beside the VTU series")
    g.add_argument("--dim", type=int, choices=[2, 3], default=None,
                   help="2 for quasi-2D scenes (one layer of spheres at z = 0), 3, or automatic")


def parse_regions(specs: List[str]) -> Dict[str, Box]:
    out: Dict[str, Box] = {}
    for spec in specs:
        try:
            name, vals = spec.split("=", 1)
            nums = [float(v) for v in vals.split(",")]
        except ValueError:
            raise SystemExit(f"--region {spec!r}: expected NAME=X0,Y0,X1,Y1 (or 6 numbers in 3D)")
        k = len(nums) // 2
        if len(nums) not in (4, 6):
            raise SystemExit(f"--region {spec!r}: expected 4 numbers (2D box) or 6 (3D box), got {len(nums)}")
        out[name] = Box(nums[:k], nums[k:])
    return out


def middle_box(frame: Frame, fx: float, fy: float) -> Box:
    """The central fx x fy fraction of the frame's particle bounding box (in x and y)."""
    lo = frame.x[:, :2].min(axis=0)
    hi = frame.x[:, :2].max(axis=0)
    c = 0.5 * (lo + hi)
    h = 0.5 * (hi - lo) * np.array([fx, fy])
    return Box(c - h, c + h)


def tracker_config(args: argparse.Namespace, *, has_velocities: bool, first: Optional[Frame] = None,
                   **overrides) -> TrackerConfig:
    regions = parse_regions(args.region)
    if args.middle is not None:
        if first is None:
            raise SystemExit("--middle needs a first frame")
        regions["middle"] = middle_box(first, *args.middle)
    rate = args.rate or ("velocity" if has_velocities else "increment")
    if rate == "velocity" and not has_velocities:
        raise SystemExit("--rate velocity: the frames have no velocities (dump vx vy vz, or use --rate increment)")
    kw = dict(
        edge_length=args.edge_length, edge_diameters=args.edge_diameters, count=args.count, rate=rate,
        mode=args.mode, regions=regions, radius_quantile=args.radius_quantile, prefer_large=args.prefer_large,
        exclude_rattlers=not args.keep_rattlers, min_contacts=args.min_contacts, seed=args.seed, out=args.out,
        vtu_every=args.vtu_every, vtu_count=args.vtu_count, area_cell=args.area_cell,
        point_fields=bool(getattr(args, "point_fields", False)), field_edge=getattr(args, "field_edge", None),
        field_per_point=getattr(args, "field_per_point", 8.0), field_combine=getattr(args, "field_combine", "robust"),
        field_grid=getattr(args, "field_grid", None),
    )
    kw.update(overrides)
    return TrackerConfig(**kw)
