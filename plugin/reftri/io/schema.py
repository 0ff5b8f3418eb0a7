"""The run folder's schema: every name a run folder holds, built and parsed here and nowhere else.

A run folder (what the YADE engine, `reftri liggghts`, `reftri dumps` and `reftri watch` write) holds

- ``reftri.pvd`` and ``reftri_<step>.vtu``: the simplices of each output step (`CELL_ARRAYS`, `POINT_ARRAYS`);
- ``stats.csv``: one row per output step. Columns: the step columns (`STEP_COLUMNS`), the statistics
  ``<region>_<quantity>_<stat>`` (plain mean over the simplices, method.md sec. 4) and
  ``<region>_<quantity>_area_<stat>`` (post-stratified area mean), the counts ``<region>_n``, the
  gdot_max-weighted direction means ``<region>_theta_w_<key>`` (paper fig. 10), and boundary scalars;
- ``summary.json`` (`SUMMARY_KEYS`), with the regions stored as data (`region_to_json`);
- ``persistent/``: the same for simplices attached to the same particles, with their integrals.

Readers (validate, volumetric, inspect) go through `parse_stat_column`, `boundary_column` and
`region_from_json` (`summary_regions`), find the files with `run_folder` and `vtu_step`; writers go through
`stat_column` and `region_to_json`.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from reftri.core.regions import Box, ParticlePolygon, Polygon

# ----------------------------------------------------------------------------------------------- files
PVD_NAME = "reftri.pvd"
STATS_NAME = "stats.csv"
SUMMARY_NAME = "summary.json"
PERSISTENT_DIR = "persistent"
ERROR_LOG_NAME = "error.log"


#: the subfolder a simulator's own output folder keeps the tracker's files in (the YADE scene's ``reftri/``)
TRACKER_SUBFOLDER = "reftri"
#: the series name (``<name>.pvd``, ``<name>_<step>.vtu``) when summary.json does not say
DEFAULT_SERIES_NAME = "reftri"


def vtu_name(base: str, step: int) -> str:
    """File name of one output step's VTU (``reftri_000001200.vtu``)."""
    return f"{base}_{int(step):09d}.vtu"


_VTU_STEP = re.compile(r"_(\d+)\.vtu$")


def vtu_step(name: Union[str, Path]) -> Optional[int]:
    """The step number in a VTU file name (`vtu_name`'s inverse), None if the name carries none."""
    m = _VTU_STEP.search(Path(name).name)
    return int(m.group(1)) if m else None


def holds_series(folder: Path) -> bool:
    """Whether `folder` holds a tracker's files: a .pvd, stats.csv or VTU files (temporary files aside)."""
    folder = Path(folder)
    return (any(p for p in folder.glob("*.pvd") if not p.name.startswith("."))
            or (folder / STATS_NAME).exists()
            or any(p for p in folder.glob("*.vtu") if not p.name.startswith(".")))


def run_folder(path: Union[str, Path], skip: Sequence[str] = ()) -> Optional[Path]:
    """The folder holding a run's files: `path` itself, else its `TRACKER_SUBFOLDER`, else its only
    subfolder that holds a series (subfolders named in `skip` aside); None if there is none."""
    path = Path(path)
    if not path.is_dir():
        return None
    if holds_series(path):
        return path
    subs = [p for p in sorted(path.iterdir()) if p.is_dir() and p.name not in skip and holds_series(p)]
    pref = [p for p in subs if p.name == TRACKER_SUBFOLDER]
    if pref:
        return pref[0]
    return subs[0] if len(subs) == 1 else None


# ------------------------------------------------------------------------------------------ stats.csv
#: columns every statistics row starts with (dt only in rate='increment')
STEP_COLUMNS = ("step", "time", "dt", "n_simplices", "n_invalid", "n_flipped", "n_replaced", "edge_length")
#: statistics of the plain mean over the simplices (method.md sec. 4)
PLAIN_STATS = ("mean", "std", "sem", "ci_lo", "ci_hi")
#: statistics of the post-stratified area mean (cells weighted by their area of material)
AREA_STATS = ("mean", "sem", "ci_lo", "ci_hi")
#: keys of the gdot_max-weighted direction means of the two conjugate families (paper fig. 10)
DIRECTION_KEYS = ("mean_lo", "sem_lo", "share_lo", "mean_hi", "sem_hi", "share_hi")
#: the particle-block standard error of either mean and its CI (`stats.particle_block_sem`; quantities linear in
#: L): ``<region>_<quantity>_block_sem`` beside the plain statistics, ``<region>_<quantity>_area_block_sem``
#: beside the area ones
BLOCK_STATS = ("block_sem", "block_ci_lo", "block_ci_hi")
ESTIMATORS = ("plain", "area")
#: quantities with a fixed name; tensor components are L11..L33, D11..D33, W11..W33
NAMED_QUANTITIES = ("tr_L", "gdot_max", "int_tr_L", "gamma_max")
_TENSOR = re.compile(r"^[LDW][1-3][1-3]$")


def is_quantity(name: str) -> bool:
    """Whether `name` is a quantity the statistics know (L11..W33, tr_L, gdot_max, int_tr_L, gamma_max)."""
    return name in NAMED_QUANTITIES or bool(_TENSOR.match(name))


def stat_column(region: str, quantity: str, stat: str, estimator: str = "plain") -> str:
    """The stats.csv column of one statistic: ``all_D22_mean``, ``middle_D22_area_ci_lo``."""
    if estimator == "plain":
        if stat not in PLAIN_STATS + BLOCK_STATS:
            raise ValueError(f"plain statistic must be one of {PLAIN_STATS + BLOCK_STATS}, got {stat!r}")
        return f"{region}_{quantity}_{stat}"
    if estimator == "area":
        if stat not in AREA_STATS + BLOCK_STATS:
            raise ValueError(f"area statistic must be one of {AREA_STATS + BLOCK_STATS}, got {stat!r}")
        return f"{region}_{quantity}_area_{stat}"
    raise ValueError(f"estimator must be one of {ESTIMATORS}, got {estimator!r}")


def count_column(region: str) -> str:
    """The column counting the simplices of a region at a step (``middle_n``)."""
    return f"{region}_n"


def direction_column(region: str, key: str) -> str:
    """A column of the gdot_max-weighted direction means (``all_theta_w_share_hi``)."""
    if key not in DIRECTION_KEYS:
        raise ValueError(f"direction key must be one of {DIRECTION_KEYS}, got {key!r}")
    return f"{region}_theta_w_{key}"


@dataclass(frozen=True)
class StatColumn:
    """A parsed statistics column."""

    region: str
    quantity: str
    estimator: str  #: 'plain' or 'area'
    stat: str  #: one of PLAIN_STATS / AREA_STATS / BLOCK_STATS

    @property
    def name(self) -> str:
        return stat_column(self.region, self.quantity, self.stat, self.estimator)


_STAT_RE = re.compile(
    r"^(?P<region>.+?)_(?P<quantity>[LDW][1-3][1-3]|tr_L|gdot_max|int_tr_L|gamma_max)_"
    r"(?:(?P<area>area)_)?(?P<stat>mean|std|sem|ci_lo|ci_hi|block_sem|block_ci_lo|block_ci_hi)$"
)


def parse_stat_column(name: str) -> Optional[StatColumn]:
    """The parts of a statistics column, or None if `name` is not one (a step or boundary column)."""
    m = _STAT_RE.match(name)
    if m is None:
        return None
    est = "area" if m.group("area") else "plain"
    if est == "area" and m.group("stat") == "std":
        return None
    return StatColumn(m.group("region"), m.group("quantity"), est, m.group("stat"))


_DIRECTION_RE = re.compile(r"^.+_theta_w_(?:" + "|".join(DIRECTION_KEYS) + r")$")


def is_statistics_column(name: str, regions: Iterable[str] = ()) -> bool:
    """Whether a stats.csv column is one of the Tracker's own (a step column, a statistic, a region's count
    ``<region>_n`` for a region of `regions` or with statistics, a direction mean), not a boundary column."""
    if name in STEP_COLUMNS or parse_stat_column(name) is not None or _DIRECTION_RE.match(name):
        return True
    return name.endswith("_n") and name[:-2] in set(regions)


def boundary_columns(columns: Iterable[str]) -> List[str]:
    """The boundary (scalar) columns of a stats.csv: every column that is not the Tracker's own."""
    columns = list(columns)
    regions = set(stats_regions(columns)) | {"all"}
    return [c for c in columns if not is_statistics_column(c, regions)]


def stats_regions(columns: Iterable[str]) -> List[str]:
    """The regions with statistics in a table's columns, 'all' first."""
    names = {p.region for p in map(parse_stat_column, columns) if p is not None}
    return sorted(names, key=lambda s: (s != "all", s))


def stats_quantities(columns: Iterable[str], region: str = "all") -> List[str]:
    """The quantities with a plain mean for `region`."""
    out = []
    for c in columns:
        p = parse_stat_column(c)
        if p is not None and p.region == region and p.estimator == "plain" and p.stat == "mean":
            out.append(p.quantity)
    return out


# --------------------------------------------------------------------------------------- boundary columns
#: the common name of a boundary quantity -> (name in a scene's table, factor to the common name's sign).
#: volumetric_strain is compaction positive (geomechanics); YADE's biaxial scene writes vol_strain = A/A0 - 1,
#: dilation positive, hence the factor -1. The first name present wins.
BOUNDARY_ALIASES: Dict[str, Tuple[Tuple[str, float], ...]] = {
    "axial_strain": (("axial_strain", 1.0), ("eps_a", 1.0)),
    "volumetric_strain": (("volumetric_strain", 1.0), ("eps_v", 1.0), ("vol_strain", -1.0)),
    "stress_ratio": (("stress_ratio", 1.0), ("sigma_ratio", 1.0), ("ratio", 1.0)),
    # wall gaps along x, y, z (3D validation: d ln span/dt); the scenes' W, H, D
    "span_x": (("span_x", 1.0), ("W", 1.0)),
    "span_y": (("span_y", 1.0), ("H", 1.0)),
    "span_z": (("span_z", 1.0), ("D", 1.0)),
}


def boundary_column(columns: Mapping[str, Any], name: str) -> Tuple[Optional[np.ndarray], Optional[str]]:
    """A boundary quantity under its common name: (values in the common sign, the column used), or (None, None).

    Columns that are all NaN count as absent.
    """
    for alias, factor in BOUNDARY_ALIASES.get(name, ((name, 1.0),)):
        if alias in columns:
            v = np.asarray(columns[alias], dtype=float)
            if v.size and np.isfinite(v).any():
                return (v * factor if factor != 1.0 else v), alias
    return None, None


def with_common_boundary_names(row: Mapping[str, Any]) -> Dict[str, Any]:
    """A row (or table of columns) with the common boundary names added where only an alias is present."""
    out = dict(row)
    for name in BOUNDARY_ALIASES:
        if name in out:
            continue
        for alias, factor in BOUNDARY_ALIASES[name]:
            if alias in out:
                v = out[alias]
                out[name] = v * factor if factor != 1.0 else v
                break
    return out


# ----------------------------------------------------------------------------------------------- regions
def region_to_json(region: Any) -> Any:
    """A region as JSON data: {"type": "Box", "lo": [...], "hi": [...]} and likewise; None stays None."""
    if region is None:
        return None
    if isinstance(region, Box):
        return {"type": "Box", "lo": [float(v) for v in region.lo], "hi": [float(v) for v in region.hi]}
    if isinstance(region, Polygon):
        return {"type": "Polygon", "vertices": np.asarray(region.vertices, dtype=float).tolist()}
    if isinstance(region, ParticlePolygon):
        return {"type": "ParticlePolygon", "ids": [int(i) for i in region.ids]}
    return {"type": "unknown", "repr": repr(region)}


def region_from_json(data: Any):
    """The region stored by `region_to_json`; None for None or a region that cannot be rebuilt."""
    if data is None or not isinstance(data, Mapping):
        return None
    kind = data.get("type")
    if kind == "Box":
        return Box(tuple(data["lo"]), tuple(data["hi"]))
    if kind == "Polygon":
        return Polygon(np.asarray(data["vertices"], dtype=float))
    if kind == "ParticlePolygon":
        return ParticlePolygon(tuple(int(i) for i in data["ids"]))
    return None


# ------------------------------------------------------------------------------------------ VTU arrays
#: cell arrays of every step's VTU (2D runs add theta, theta_deg; persistent runs add the integrals)
CELL_ARRAYS = ("L", "D", "W", "tr_L", "gdot_max", "quality", "flag", "simplex_id", "plane_normal",
               "shear_direction")
CELL_ARRAYS_2D = ("theta", "theta_deg")
CELL_ARRAYS_PERSISTENT = ("int_tr_L", "int_D", "gamma_max", "born")
#: point arrays (coordination where the source knows contact counts)
POINT_ARRAYS = ("id", "radius", "velocity", "excluded")
POINT_ARRAY_COORDINATION = "coordination"
#: periodic runs: -1 for a particle, else the point row of the particle an image copy is of (the copies that
#: simplices across the periodic faces use come after the particles)
POINT_ARRAY_IMAGE_OF = "image_of"

# --------------------------------------------------------------------------------------- summary.json
#: keys every summary.json holds (adapters add their own: engine_seconds, hook_seconds, ...)
SUMMARY_KEYS = ("reftri_version", "config", "edge_length", "n_steps", "n_replaced_total", "last_row")


def summary_regions(summary: Mapping[str, Any], problems: Optional[List[str]] = None) -> Dict[str, Any]:
    """The regions of a run from its summary.json (stored as data; older runs stored repr strings).

    A region that cannot be rebuilt is left out; with `problems`, a line saying so is appended to it.
    """
    cfg = summary.get("config") if isinstance(summary, Mapping) else None
    regs = (cfg.get("regions") if isinstance(cfg, Mapping) else None) or {}
    out = {}
    if not isinstance(regs, Mapping):
        return out
    for name, data in regs.items():
        try:
            r = region_from_json(data) if isinstance(data, Mapping) else _region_from_repr(str(data))
        except (KeyError, TypeError, ValueError):
            r = None
        if r is not None:
            out[name] = r
        elif problems is not None:
            problems.append(f"region {name!r} ({str(data)[:60]}) cannot be rebuilt from {SUMMARY_NAME}")
    return out


def summary_edge_length(summary: Optional[Mapping[str, Any]]) -> Optional[float]:
    """The run's simplex edge length (length units) from summary.json, None if it does not say."""
    v = summary.get("edge_length") if isinstance(summary, Mapping) else None
    try:
        v = float(v) if v else None
    except (TypeError, ValueError):
        return None
    return v if v is not None and np.isfinite(v) and v > 0 else None


def summary_series_name(summary: Optional[Mapping[str, Any]]) -> str:
    """The series name (``<name>.pvd``) from summary.json's config, `DEFAULT_SERIES_NAME` if it does not say."""
    cfg = summary.get("config") if isinstance(summary, Mapping) else None
    name = cfg.get("name") if isinstance(cfg, Mapping) else None
    return str(name) if name else DEFAULT_SERIES_NAME


_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?|[-+]?inf|nan"


def _region_from_repr(text: str):
    """Regions of run folders written before regions were stored as data (their repr)."""
    def numbers(s: str) -> Sequence[float]:
        s = re.sub(r"\b[A-Za-z_][\w.]*(?=\()", "", s)
        return [float(v) for v in re.findall(_NUM, s)]

    text = text.strip()
    m = re.match(r"Box\(lo=(.*), hi=(.*)\)$", text, re.S)
    if m:
        return Box(tuple(numbers(m.group(1))), tuple(numbers(m.group(2))))
    m = re.match(r"ParticlePolygon\(ids=(.*)\)$", text, re.S)
    if m:
        return ParticlePolygon(tuple(int(v) for v in numbers(m.group(1))))
    m = re.match(r"Polygon\(vertices=(.*)\)$", text, re.S)
    if m:
        return Polygon(np.array(numbers(m.group(1)), dtype=float).reshape(-1, 2))
    return None


# ------------------------------------------------------------------------------------------- rows
def _region_columns(rname: str, s: Any) -> Tuple[str, ...]:
    """The stats.csv columns of one region's statistics, in `stats_row`'s order (cached by `_region_layout`)."""
    plain_block = getattr(s, "plain_block", None) or {}
    area_block = getattr(s, "area_block", None) or {}
    names = [count_column(rname)]
    for q in s.plain:
        names += [stat_column(rname, q, k) for k in PLAIN_STATS]
        if plain_block.get(q) is not None:
            names += [stat_column(rname, q, k) for k in BLOCK_STATS]
        if s.area is not None:
            names += [stat_column(rname, q, k, "area") for k in AREA_STATS]
            if area_block.get(q) is not None:
                names += [stat_column(rname, q, k, "area") for k in BLOCK_STATS]
    if s.directions is not None:
        names += [direction_column(rname, k) for k in DIRECTION_KEYS]
    return tuple(names)


_LAYOUTS: Dict[tuple, Tuple[str, ...]] = {}


def _region_layout(rname: str, s: Any) -> Tuple[str, ...]:
    """The column names of one region's statistics, made once per layout (the region's name, its quantities,
    which have block errors, area means, directions: a run's steps share theirs), not ~100 `stat_column` calls
    per region and step."""
    plain_block = getattr(s, "plain_block", None) or {}
    area_block = getattr(s, "area_block", None) or {}
    key = (rname, tuple(s.plain), tuple(q for q, b in plain_block.items() if b is not None),
           s.area is not None, tuple(q for q, b in area_block.items() if b is not None), s.directions is not None)
    names = _LAYOUTS.get(key)
    if names is None:
        if len(_LAYOUTS) > 256:
            _LAYOUTS.clear()
        names = _LAYOUTS[key] = _region_columns(rname, s)
    return names


def stats_row(result: Any) -> Dict[str, Any]:
    """The stats.csv row of a `reftri.core.tracker.StepResult`: step columns, statistics, boundary scalars.

    Per region, in this order: ``<region>_n``; per quantity the plain statistics then the area ones; the
    direction means. Boundary scalars follow and never replace a statistics column. Made once per result (kept
    in ``result.row``); callers do not change it. The column names of a region come from `_region_layout`
    (made once per layout), the values in the same order.
    """
    if getattr(result, "row", None) is not None:
        return result.row
    row: Dict[str, Any] = {"step": int(result.step), "time": float(result.time)}
    if result.dt is not None:
        row["dt"] = float(result.dt)
    row.update(result.counts)
    for rname, s in result.statistics.items():
        names = _region_layout(rname, s)
        plain_block = getattr(s, "plain_block", None) or {}
        area_block = getattr(s, "area_block", None) or {}
        area = s.area
        values: List[Any] = [int(s.n)]
        add = values.extend
        for q, p in s.plain.items():
            add((p.mean, p.std, p.sem, p.ci_low, p.ci_high))
            b = plain_block.get(q)
            if b is not None:
                add((b.sem, b.ci_low, b.ci_high))
            if area is not None:
                a = area[q]
                add((a.mean, a.sem, a.ci_low, a.ci_high))
                b = area_block.get(q)
                if b is not None:
                    add((b.sem, b.ci_low, b.ci_high))
        if s.directions is not None:
            d = s.directions
            add([d[k] for k in DIRECTION_KEYS])
        row.update(zip(names, values))
    for k, v in (result.scalars or {}).items():
        row.setdefault(k, v)
    if hasattr(result, "row"):
        result.row = row
    return row
