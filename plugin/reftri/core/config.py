"""The options of a run, each defined once: `TrackerConfig`.

Every field carries its help, unit, group and command-line flag in its metadata (`option(...)`). The command
line of `reftri liggghts`, `reftri dumps` and `reftri watch` (`reftri.cli.options`), the keywords of
`reftri.yade.engine(...)` (which are these field names) and the option table of the README
(`reftri options --markdown`, checked by tests/test_pipeline.py) are all made from it. What each adapter adds
(the engine's own keywords, the commands' own flags) is defined the same way in `reftri.core.adapter_config`.

Triangle size: `edge_length` in length units, or `edge_diameters` times the *mean particle diameter*
(2 x the mean radius of the first frame's particles, after the dimension is chosen). That is the one unit of
triangle size in every interface of reftri.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Dict, Iterator, List, Mapping, Optional, Sequence

from reftri.core.kinematics import DEGENERATE_QUALITY
from reftri.core.regions import RegionLike

#: option groups, in the order of the help and the README table
GROUPS = {
    "size": "triangle size and number",
    "vertices": "which particles are vertices",
    "rate": "rate and persistence",
    "statistics": "statistics",
    "fields": "per-particle fields",
    "output": "output files",
}

#: quantities the statistics know (`reftri.core.quantities`); tensor components L11..W33 besides
DEFAULT_QUANTITIES = ("D11", "D22", "D12", "W12", "tr_L", "gdot_max")
#: what the default quantities are in a 3D run: every principal rate of the axes (D33 too)
DEFAULT_QUANTITIES_3D = ("D11", "D22", "D33", "D12", "W12", "tr_L", "gdot_max")


def quantities_for(quantities: Sequence[str], dim: int) -> tuple:
    """The quantities a run of dimension `dim` summarizes: the default set gains D33 in 3D (the validation
    checks every principal rate against the walls); any other choice is kept as given."""
    q = tuple(quantities)
    return DEFAULT_QUANTITIES_3D if dim == 3 and q == DEFAULT_QUANTITIES else q


def option(default: Any = dataclasses.MISSING, *, help: str, group: str, unit: str = "", cli: Optional[str] = None,
           choices: Optional[Sequence[Any]] = None, default_factory: Any = dataclasses.MISSING,
           aliases: Sequence[str] = (), deprecated: Sequence[str] = (),
           argparse: Optional[Mapping[str, Any]] = None) -> Any:
    """A dataclass field with its documentation: `cli` is the command-line flag (None: not on the command line).

    `aliases`: more flags of the same option (e.g. ``-v``); `deprecated`: old flags that still work, with a
    deprecation note in their help; `argparse`: extra keywords of ``add_argument`` (nargs, action, metavar).
    """
    meta = {"help": help, "group": group, "unit": unit, "cli": cli, "choices": tuple(choices) if choices else None,
            "aliases": tuple(aliases), "deprecated": tuple(deprecated), "argparse": dict(argparse or {})}
    if default_factory is not dataclasses.MISSING:
        return field(default_factory=default_factory, metadata=meta)
    return field(default=default, metadata=meta)


def check_choices(options: Any) -> None:
    """Raise ValueError for a field of the dataclass `options` whose value is not one of its `choices`."""
    for f in dataclasses.fields(options):
        choices = f.metadata.get("choices")
        if choices and getattr(options, f.name) not in choices:
            raise ValueError(f"{f.name} must be one of {', '.join(map(repr, choices))}, "
                             f"got {getattr(options, f.name)!r}")


def default_of(cls: Any, name: str) -> Any:
    """The registered default of option `name` of the options dataclass `cls` (for signatures built from it)."""
    f = {g.name: g for g in dataclasses.fields(cls)}[name]
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        return f.default_factory()  # type: ignore[misc]
    return f.default


@dataclass
class TrackerConfig:
    """Options of a `Tracker` (and of the YADE engine, the LIGGGHTS hook and the dump post-hook)."""

    # ---------------------------------------------------------------- size
    edge_length: Optional[float] = option(
        None, group="size", unit="length", cli="--edge-length",
        help="edge length of the reference simplices; None: edge_diameters x the mean particle diameter")
    count: int = option(3000, group="size", cli="--count",
                        help="simplices per output step (the cap when adaptive_tolerance is set)")
    edge_diameters: float = option(
        5.0, group="size", unit="mean particle diameters", cli="--edge-diameters",
        help="edge length in mean particle diameters (2 x mean radius of the first frame), used when edge_length "
             "is None; method.md: 4-6 resolve a shear band")
    # ---------------------------------------------------------------- vertices
    radius_quantile: float = option(0.0, group="vertices", cli="--radius-quantile",
                                    help="only particles at or above this radius quantile are vertices")
    prefer_large: float = option(0.0, group="vertices", cli="--prefer-large",
                                 help="weight of the radius when snapping vertices to particle centres")
    exclude_rattlers: bool = option(True, group="vertices", cli=None,
                                    help="particles with fewer than min_contacts contacts are not vertices "
                                         "(needs contact counts; command line: --keep-rattlers turns it off)")
    min_contacts: Optional[int] = option(None, group="vertices", cli="--min-contacts",
                                         help="rattler threshold: fewer contacts than this (default: d)")
    min_quality: float = option(0.6, group="vertices", help="least shape quality of a new simplex (1 = regular)")
    degenerate_quality: float = option(DEGENERATE_QUALITY, group="vertices",
                                       help="simplices below this |quality| are flagged degenerate, not averaged in")
    sample_region: RegionLike = option(None, group="vertices", help="sample simplices only in this region")
    sampling: str = option("random", group="vertices", cli="--sampling", choices=("random", "delaunay"),
                           help="random reference simplices (the method), or the Delaunay tiling of every vertex "
                                "particle, the smallest simplices possible (paper fig. 13's baseline; count does not "
                                "apply; mode='resample' only)")
    seed: Optional[int] = option(None, group="vertices", cli="--seed", help="random seed of the sampling")
    # ---------------------------------------------------------------- rate
    rate: str = option("velocity", group="rate", cli="--rate", choices=("velocity", "increment"),
                       help="L from velocities (eq. 1), or from position increments between output steps "
                            "(central difference, eq. 7)")
    mode: str = option("resample", group="rate", cli="--mode", choices=("resample", "persistent"),
                       help="fresh simplices each step, or simplices attached to the same particles with their "
                            "time integrals (eqs. 14-16)")
    replace_quality: float = option(0.2, group="rate",
                                    help="persistent: replace simplices whose |quality| fell below this")
    # ---------------------------------------------------------------- statistics
    regions: Mapping[str, RegionLike] = option(
        group="statistics", default_factory=dict,
        help="statistics regions besides 'all' (name -> Box, Polygon, ParticlePolygon or a function of the frame); "
             "command line: --region NAME=X0,Y0,X1,Y1 and --middle FX FY")
    quantities: Sequence[str] = option(DEFAULT_QUANTITIES, group="statistics",
                                       help="quantities summarized per region (L11..W33, tr_L, gdot_max); the default "
                                            "gains D33 in a 3D run")
    ci: float = option(0.95, group="statistics", help="confidence level of the intervals")
    ci_method: str = option("t", group="statistics", choices=("t", "bootstrap"),
                            help="confidence intervals from Student's t or a bootstrap")
    block_sem: str = option(
        "particles", group="statistics", cli="--block-sem", choices=("particles", "off"),
        help="particles: also the particle-block standard error and CI of the linear quantities' plain and area "
             "means (the *_block_* columns: the particles, in blocks of block_cell, as the units; about "
             "a fifth of the worker's CPU per step); off: not computed (no *_block_* columns)")
    area_cell: float = option(
        1.0, group="statistics", unit="edge lengths", cli="--area-cell",
        help="cell side of the post-stratified area means written beside the plain means (0: none)")
    area_mean: str = option(
        "auto", group="statistics", cli="--area-mean", choices=("auto", "cells", "regression"),
        help="the area means: cells, each cell's plain mean of its simplices; regression, each cell's simplices "
             "fitted linearly in their centroids and read at the cell's material centroid (core.regression_mean: "
             "the cells along the specimen's surface, whose simplices sit inward of their material); auto: "
             "regression in 3D, cells in 2D")
    block_cell: Optional[float] = option(
        None, group="statistics", unit="edge lengths", cli="--block-cell",
        help="side of the particle blocks (and of the smooth field's cells) of the *_block_* errors (None: "
             "area_cell, or 1 edge when area_cell is 0); set it to keep the blocks when area_cell is made finer")
    tiling_every: int = option(10, group="statistics",
                               help="recompute the area means' cell weights (each cell's area of material) every "
                                    "this many steps")
    adaptive_tolerance: Optional[float] = option(
        None, group="statistics",
        help="resample until the CI half-width of adaptive_quantity is below this (None: a fixed count)")
    adaptive_quantity: str = option("D22", group="statistics", help="quantity that adaptive_tolerance applies to")
    adaptive_batch: int = option(500, group="statistics", help="simplices added per adaptive round")
    # ---------------------------------------------------------------- output
    out: Optional[str] = option(None, group="output", cli="--out",
                                help="run folder for the VTU/PVD series, stats.csv and summary.json")
    name: str = option("reftri", group="output", help="base name of the PVD and VTU files")
    vtu_every: int = option(1, group="output", cli="--vtu-every",
                            help="write a VTU every this many output steps, and the last one (0: never)")
    vtu_count: Optional[int] = option(
        None, group="output", cli="--vtu-count",
        help="write only the first N simplices of each step to the VTU (a random subset; statistics use all)")
    overwrite: bool = option(False, group="output", cli="--overwrite",
                             help="a run folder that holds an earlier run is refused unless overwrite, which removes "
                                  "that run's files (and only those) first")
    compression: Optional[str] = option(None, group="output", choices=(None, "zlib", "lzma"),
                                        help="VTU compression (None, raw binary, is ~7x faster than 'zlib')")
    # ---------------------------------------------------------------- per-particle fields (core.particle_fields)
    point_fields: bool = option(
        False, group="fields", cli="--point-fields",
        help="per-particle L, D, W, tr L, gdot_max as VTU point data field_*: the robust combination of about "
             "field_per_point simplices incident to each particle")
    field_edge: Optional[float] = option(
        None, group="fields", unit="length", cli="--field-edge",
        help="edge length of the field's simplices; None: edge_length (fans of edge 0.7 R match a least-squares "
             "cutoff R)")
    field_per_point: float = option(8.0, group="fields", cli="--field-per-point",
                                    help="mean number of simplices per particle of the field")
    field_combine: str = option("robust", group="fields", cli="--field-combine", choices=("robust", "mean"),
                                help="robust: particles moving unlike their neighbours (rattlers) left out; or mean")
    field_grid: Optional[float] = option(
        None, group="fields", unit="field edge lengths", cli="--field-grid",
        help="also the field on a regular grid of this spacing: a VTI series field_<step>.vti with field.pvd "
             "beside the VTU series (None: no grid)")

    def __post_init__(self) -> None:
        from reftri.core.quantities import QUANTITY_NAMES

        check_choices(self)
        if self.sampling == "delaunay" and self.mode != "resample":
            raise ValueError("sampling='delaunay' tiles each frame afresh: it needs mode='resample'")
        if self.sampling == "delaunay" and self.adaptive_tolerance is not None:
            raise ValueError("sampling='delaunay' takes every Delaunay simplex: adaptive_tolerance does not apply")
        if self.edge_length is not None and not (self.edge_length > 0):
            raise ValueError(f"edge_length must be positive, got {self.edge_length}")
        if not (self.edge_diameters > 0):
            raise ValueError(f"edge_diameters must be positive, got {self.edge_diameters}")
        if isinstance(self.count, bool) or int(self.count) != self.count or int(self.count) <= 0:
            raise ValueError(f"count must be a positive whole number, got {self.count!r}")
        self.count = int(self.count)
        if self.block_cell is not None and not (self.block_cell > 0):
            raise ValueError(f"block_cell must be positive or None, got {self.block_cell}")
        if int(self.tiling_every) < 1:
            raise ValueError(f"tiling_every must be >= 1, got {self.tiling_every}")
        if self.field_edge is not None and not (self.field_edge > 0):
            raise ValueError(f"field_edge must be positive, got {self.field_edge}")
        if not (self.field_per_point > 0):
            raise ValueError(f"field_per_point must be positive, got {self.field_per_point}")
        if self.field_grid is not None and not (self.field_grid > 0):
            raise ValueError(f"field_grid must be positive (grid spacing in field edge lengths), got {self.field_grid}")
        if int(self.vtu_every) < 0:
            raise ValueError(f"vtu_every must be >= 0, got {self.vtu_every}")
        if self.vtu_count is not None and int(self.vtu_count) <= 0:
            raise ValueError(f"vtu_count must be positive or None, got {self.vtu_count}")
        for q in self.quantities:
            if q not in QUANTITY_NAMES:
                raise ValueError(f"unknown quantity {q!r}; known: {sorted(QUANTITY_NAMES)}")
        if "all" in self.regions:
            raise ValueError("region name 'all' is reserved for the whole specimen")

    @classmethod
    def options(cls) -> List[dataclasses.Field]:
        """The fields with their metadata (help, unit, group, cli, choices), in definition order."""
        return list(dataclasses.fields(cls))

    def replace(self, **changes: Any) -> "TrackerConfig":
        """A copy with some options changed (regions stay regions; `dataclasses.asdict` would turn them into dicts)."""
        return dataclasses.replace(self, **changes)


def iter_options(group: Optional[str] = None, of: Any = None) -> Iterator[dataclasses.Field]:
    """The option fields of `of` (default: TrackerConfig), all or those of one group."""
    for f in dataclasses.fields(of or TrackerConfig):
        if group is None or f.metadata.get("group") == group:
            yield f


def default_text(f: dataclasses.Field) -> str:
    if f.default is not dataclasses.MISSING:
        d = f.default
    elif f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        d = f.default_factory()  # type: ignore[misc]
    else:
        return ""
    if isinstance(d, tuple):
        return ", ".join(map(str, d))
    if isinstance(d, dict):
        return "{}" if not d else repr(d)
    if isinstance(d, list):
        return "[]" if not d else repr(d)
    return repr(d) if isinstance(d, str) else str(d)


def flags_text(f: dataclasses.Field) -> str:
    """The flags of an option as the tables show them: `--flag`, aliases, deprecated ones marked."""
    m = f.metadata
    if not m.get("cli"):
        return ""
    out = [f"`{m['cli']}`"] + [f"`{a}`" for a in m.get("aliases", ())]
    out += [f"`{a}` (deprecated)" for a in m.get("deprecated", ())]
    return ", ".join(out)


def options_table(markdown: bool = True, *, of: Any = None, groups: Optional[Mapping[str, str]] = None,
                  keyword: str = "keyword") -> str:
    """The table of every option of `of` (default: TrackerConfig, grouped as `GROUPS`): name, command-line
    flag, default, unit, meaning. `reftri options` prints it; the README's tables are its output."""
    of = of or TrackerConfig
    groups = groups if groups is not None else getattr(of, "GROUPS", GROUPS)
    lines: List[str] = []
    with_flags = any(f.metadata.get("cli") for f in iter_options(None, of))  # the engine's keywords have none
    for g, title in groups.items():
        fs = list(iter_options(g, of))
        if not fs:
            continue
        if markdown:
            if len(groups) > 1:
                lines += [f"*{title[:1].upper() + title[1:]}*", ""]
            flag_head = " flag |" if with_flags else ""
            lines += [f"| {keyword} |{flag_head} default | unit | meaning |",
                      "|---|---|---|---|---|" if with_flags else "|---|---|---|---|"]
            for f in fs:
                m = f.metadata
                flag = f" {flags_text(f)} |" if with_flags else ""
                lines.append(f"| `{f.name}` |{flag} `{default_text(f)}` | {m.get('unit', '')} | {m['help']} |")
            lines.append("")
        else:
            lines.append(title)
            for f in fs:
                m = f.metadata
                flag = f" ({flags_text(f).replace('`', '')})" if m.get("cli") else ""
                unit = f" [{m['unit']}]" if m.get("unit") else ""
                lines.append(f"  {f.name}{flag} = {default_text(f)}{unit}: {m['help']}")
    return "\n".join(lines).rstrip() + "\n"


def config_to_data(config: TrackerConfig, region_to_data: Any = repr) -> Dict[str, Any]:
    """The options as plain data (regions through `region_to_data`; functions by name)."""
    out: Dict[str, Any] = {}
    for f in dataclasses.fields(config):
        v = getattr(config, f.name)
        if f.name == "regions":
            v = {k: region_to_data(r) if not callable(r) or hasattr(r, "contains") else _callable_name(r)
                 for k, r in v.items()}
        elif f.name == "sample_region":
            v = None if v is None else (region_to_data(v) if hasattr(v, "contains") else _callable_name(v))
        elif isinstance(v, tuple):
            v = list(v)
        out[f.name] = v
    return out


def _callable_name(fn: Any) -> Dict[str, str]:
    return {"type": "function", "name": f"{getattr(fn, '__module__', '?')}.{getattr(fn, '__qualname__', repr(fn))}"}
