"""The adapters' own options, each defined once (the second half of the registry begun in `core.config`).

`TrackerConfig` holds what every adapter shares (triangle size, rate, regions, files). What an adapter adds
to it is here, with the same `option(...)` metadata (help, unit, default, flag):

- `EngineOptions`: the keywords of `reftri.yade.engine(...)` besides TrackerConfig's (`iterPeriod`,
  `label`, `worker`, `on_error`, `persistent_count`, ...). The engine's signature defaults, its checks and
  its docstring's table are made from it.
- `LiggghtsOptions`: the flags of `reftri liggghts` besides TrackerConfig's (`--runs`, `--every`, ...).
- `DumpsOptions` / `WatchOptions`: those of `reftri dumps` and `reftri watch` (watch has both).

`reftri options --of engine|liggghts|dumps|watch` prints a table; the README's tables are that output
(checked by tests/test_pipeline.py), and the command lines are made by `reftri.cli.options.add_options`.
Pure data: no simulator is imported here.
"""
from __future__ import annotations

import operator
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Mapping, Optional

from reftri.core.config import check_choices, option

#: the engine's default label. YADE makes every engine label a builtin name, so a label that names a
#: package ('reftri') shadows it in a script that did `from reftri.yade import engine` and later calls
#: `reftri.yade.close()` (the name `reftri` is then the PyRunner); this one names no module.
DEFAULT_LABEL = "reftri_engine"

#: the engine's run folder when `out` is not given (TrackerConfig's None means no files)
ENGINE_DEFAULT_OUT = "reftri_run/"


def whole_number(name: str, value: Any, least: int, what: str = "") -> int:
    """`value` as an int >= least (a float with an integer value is accepted), else a ValueError naming `name`."""
    what = f" ({what})" if what else ""
    try:
        n = operator.index(value)
    except TypeError:
        if isinstance(value, float) and value.is_integer():
            n = int(value)
        else:
            raise ValueError(f"{name} must be a whole number >= {least}{what}, got {value!r}") from None
    if n < least:
        raise ValueError(f"{name} must be >= {least}{what}, got {value!r}")
    return int(n)


@dataclass
class EngineOptions:
    """The YADE engine's own keywords (`reftri.yade.engine`); every TrackerConfig option is a keyword too."""

    GROUPS = {"engine": "the YADE engine's own keywords"}

    iterPeriod: int = option(1000, group="engine", unit="iterations",
                             help="iterations between output steps (a whole number >= 1); the first firing is at the "
                                  "iteration the engine is added (initRun: with rate='increment' it primes the "
                                  "central difference)")
    label: str = option(DEFAULT_LABEL, group="engine",
                        help="the PyRunner's label (a Python identifier; YADE makes it a builtin name, so it should "
                             "name no module); reftri.yade.hook(label) and reftri.yade.close(label) find the engine")
    dim: Any = option("auto", group="engine", choices=("auto", 2, 3),
                      help="2 when every counted particle has 'z' in blockedDOFs (auto), or 2 or 3")
    particles: Any = option("spheres", group="engine",
                            help="which bodies carry simplices: 'spheres' (spheres and clumps, a clump at its centre "
                                 "with the radius of the sphere of its members' volume), or a callable body -> bool")
    group_mask: Optional[int] = option(None, group="engine", help="only bodies with body.mask & group_mask")
    scalars: Optional[Callable[[], Mapping[str, Any]]] = option(
        None, group="engine",
        help="a callable returning a dict of boundary quantities, called at each firing (the frame's own time) and "
             "passed on raw: the Tracker refers them to the row's time and derives D22_bc")
    on_error: str = option("stop", group="engine", choices=("stop", "log"),
                           help="stop: a failed step is printed once with its iteration, summary.json records it and "
                                "the exception stops YADE (O.run raises, yade -x exits 1); log: each failed step is "
                                "printed once and logged to out/error.log, the run goes on")
    rattler_every: int = option(1, group="engine", unit="firings",
                                help="recount contacts (rattler exclusion) every this many firings (about 1 ms per "
                                     "3,000 bodies; 5 saves most of it in a quasi-static scene)")
    rescan_every: int = option(20, group="engine", unit="firings",
                               help="re-read the list of bodies fully every this many firings (erased or added "
                                    "bodies are also caught at every firing from the body count and a sample)")
    verbose: bool = option(False, group="engine", help="a line per output step")
    worker: str = option("process", group="engine", choices=("process", "inline"),
                         help="process: sampling, statistics and files in a worker process at nice 19, the engine "
                              "only reads state; inline: all in YADE's thread")
    max_pending: int = option(4, group="engine", unit="frames",
                              help="frames the worker may be behind before YADE waits for it (the wait is reported "
                                   "once and recorded in summary.json)")
    persistent_count: int = option(0, group="engine", unit="simplices",
                                   help="also follow this many persistent simplices (same frames, read once) with "
                                        "their time integrals (method.md sec. 4), written to OUT/persistent/; 0: none")
    persistent_vtu_every: int = option(1, group="engine", unit="firings",
                                       help="write the persistent simplices' VTU every this many firings and the last "
                                            "(0: never)")
    persistent_edge_diameters: Optional[float] = option(
        None, group="engine", unit="mean particle diameters",
        help="edge of the persistent simplices in mean particle diameters (None: the statistics' edge). Their "
             "eq. 14 check on a material box reads the region they stand for, up to 0.6 edge beyond the box, so "
             "where the dilation varies near the box's faces they must be smaller than the statistics' (README, "
             "eq. 14 in 3D: 12,000 of 3 on the LIGGGHTS prism)")

    def __post_init__(self) -> None:
        check_choices(self)
        self.iterPeriod = whole_number("iterPeriod", self.iterPeriod, 1, "iterations between output steps")
        if not isinstance(self.label, str) or not self.label.isidentifier():
            raise ValueError(f"label must be a Python identifier, got {self.label!r}")
        for name in ("rattler_every", "rescan_every", "max_pending"):
            setattr(self, name, whole_number(name, getattr(self, name), 1))
        for name in ("persistent_count", "persistent_vtu_every"):
            setattr(self, name, whole_number(name, getattr(self, name), 0))
        if self.persistent_edge_diameters is not None and not (self.persistent_edge_diameters > 0):
            raise ValueError(f"persistent_edge_diameters must be positive, got {self.persistent_edge_diameters!r}")


@dataclass
class LiggghtsOptions:
    """The flags of `reftri liggghts` besides TrackerConfig's."""

    GROUPS = {"liggghts": "reftri liggghts: the input and its runs"}

    runs: str = option("last", group="liggghts", cli="--runs", argparse=dict(metavar="SPEC"),
                       help="which runs are hooked: last (every execution of the input's last run command, in the "
                            "text), all, none, or ordinals and sites, comma-separated: 3 (the third run executed), "
                            "2-5, FILE:LINE, :LINE (a line of the input itself)")
    every: Optional[int] = option(None, group="liggghts", cli="--every", unit="time steps",
                                  help="steps between output steps in hooked runs (None: the input's variable "
                                       "reftri_every, else 20 output steps per hooked run)")
    steps: Optional[int] = option(None, group="liggghts", cli="--steps", unit="time steps",
                                  help="add a hooked run of this many steps after the input (None: none, unless no "
                                       "run was hooked and the input has the variables nsteps and reftri_every, "
                                       "the old dorun convention)")
    var: List[List[str]] = option(group="liggghts", cli="--var", default_factory=list,
                                  argparse=dict(nargs=2, action="append", metavar=("NAME", "VALUE")),
                                  help="an index variable for the input, as liggghts -var NAME VALUE; repeatable")
    boundary: Optional[str] = option(None, group="liggghts", cli="--boundary",
                                     help="a boundary table written beforehand (header line, one row per output "
                                          "step), read at each output step (LIGGGHTS buffers fix print files: for "
                                          "the running simulation use --scalar-var / reftri_scalars)")
    scalar_var: List[str] = option(group="liggghts", cli="--scalar-var", default_factory=list,
                                   argparse=dict(action="append", metavar="NAME[=VARIABLE]"),
                                   help="an equal-style variable evaluated at every output step and written to the "
                                        "statistics as NAME; repeatable. The input can declare them itself: "
                                        'variable reftri_scalars string "NAME=VARIABLE ..."')
    coordination_compute: Optional[str] = option(None, group="liggghts", cli="--coordination-compute",
                                                 argparse=dict(metavar="ID"),
                                                 help="a per-atom compute of contact counts for rattler exclusion "
                                                      "(None: compute contact/atom, defined by reftri for granular "
                                                      "pair styles)")
    timestep: Optional[float] = option(None, group="liggghts", cli="--timestep", unit="time",
                                       help="time = step * DT (None: LIGGGHTS' elapsed simulation time)")
    workdir: Optional[str] = option(None, group="liggghts", cli="--workdir",
                                    help="directory to run in (None: the input's directory)")
    inline: bool = option(False, group="liggghts", cli="--inline",
                          help="run the tracker in this process between chunks (default: in a worker process, "
                               "concurrently with LIGGGHTS)")
    verbose: bool = option(False, group="liggghts", cli="--verbose", aliases=("-v",),
                           help="a line per run and per output step")


@dataclass
class DumpsOptions:
    """The flags of `reftri dumps` (and `reftri watch`) besides TrackerConfig's."""

    GROUPS = {"dumps": "reftri dumps and reftri watch: the dump files"}

    timestep: Optional[float] = option(None, group="dumps", cli="--timestep", unit="time",
                                       help="the simulation's time step dt (LIGGGHTS timestep, YADE O.dt): time = "
                                            "step * dt (None: from the boundary table, else a time in the files, "
                                            "else time = step, with a warning)")
    boundary: Optional[str] = option(None, group="dumps", cli="--boundary",
                                     help="boundary table (header line, one row per output step; columns step or "
                                          "time, and e.g. H v_bc D22_bc stress_ratio) whose values are written "
                                          "beside each statistics row")
    coordination_column: Optional[str] = option(None, group="dumps", cli="--coordination-column",
                                                help="per-atom contact count column for rattler exclusion (None: the "
                                                     "first of the usual names present, reftri.io.sources."
                                                     "COORDINATION_COLUMNS)")
    name_pattern: Optional[str] = option(None, group="dumps", cli="--name-pattern",
                                         help="file pattern inside a directory (None: every file; meshes, bounding "
                                              "boxes and files that are not dumps are left aside by their content)")
    check_order: bool = option(True, group="dumps", cli="--no-check-order",
                               help="refuse frames whose step does not increase; --no-check-order accepts them (a "
                                    "reset_timestep, a restarted run)")
    verbose: bool = option(False, group="dumps", cli="--verbose", aliases=("-v",), help="a line per output step")


@dataclass
class WatchOptions:
    """The flags `reftri watch` adds to `DumpsOptions`."""

    GROUPS = {"watch": "reftri watch: the folder being written"}

    stop_file: Optional[str] = option(None, group="watch", cli="--stop-file",
                                      help="stop when this file exists (e.g. `shell touch` at the end)")
    idle_timeout: float = option(60.0, group="watch", cli="--idle-timeout", unit="s",
                                 help="stop after this many seconds without data")
    interval: float = option(0.5, group="watch", cli="--interval", unit="s", help="polling interval")


#: name -> options dataclass, for `reftri options --of NAME` and the README's tables
ADAPTER_OPTIONS: Dict[str, Any] = {"engine": EngineOptions, "liggghts": LiggghtsOptions, "dumps": DumpsOptions,
                                   "watch": WatchOptions}
