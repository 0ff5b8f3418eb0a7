"""The LIGGGHTS library as a frame source: an unmodified input, driven through the library, yields
``(Frame, scalars)`` at the output steps of its hooked runs.

    source = LiggghtsSource(session, Path("in.bed"), runs="last", every=1000)
    for frame, scalars in source:
        tracker.submit(frame, scalars)

`session` is the library in this process (`reftri.sim.liggghts_lib.Liggghts`), in a child process
(`LiggghtsProcess`), or on all MPI ranks (`reftri.sim.liggghts_mpi.MpiSession`); the input is driven by
`reftri.sim.liggghts_input.InputDriver`, which says which runs are hooked and where their chunks end.

At each output step the source reads (LIGGGHTS paused):

- the particles of all ranks (id, x, v, radius, image flags, contact count), sorted by id, so that deleted and
  inserted particles are handled; positions are unwrapped with the image flags through the box (orthogonal
  or tilted), and the periodic cell goes into ``frame.extra["cell"]`` as data (``xlo xhi ylo yhi zlo zhi xy
  xz yz`` floats, ``periodic_x/y/z`` bools);
- contact counts from ``compute contact/atom`` (the driver defines ``reftri_contacts_`` for a granular pair
  style, or ``coordination_compute`` names the input's own), for rattler exclusion;
- the time (LIGGGHTS' elapsed simulation time) and step;
- boundary scalars, raw, at the frame's own time: equal-style variables named by ``scalar_vars`` and by the
  input's ``variable reftri_scalars string "NAME=VAR ..."``; the computes those variables use are invoked
  first (LIGGGHTS refuses, and ends the process, on "Compute used in variable between runs is not current"
  otherwise); and the row of a boundary table file at the frame's step. Averaging them to an increment's
  midpoint and deriving D22_bc is the Tracker's business, not the source's.

The 2D decision is `reftri.core.frame.choose_dim` (a single layer of spheres with vz = 0 is 2D).

Which runs: ``runs="last"`` hooks the input's last run command (in the text); after the input, a run of
``steps`` steps is added when asked, or when no run was hooked and the input follows the old ``dorun``
convention (variables ``nsteps`` and ``reftri_every``, its own run skipped with ``-var dorun 0``).
"""
from __future__ import annotations

import re
import time
from pathlib import Path
from typing import Any, Callable, Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np

from reftri.core.cell import PeriodicCell, cell_from_lammps, continuous_matrix
from reftri.core.frame import Frame, choose_dim
from reftri.sim.liggghts_input import InputDriver, OutputPoint, RunRecord
from reftri.sim.liggghts_lib import LiggghtsError, thermo_computes, unpack_state, unwrap

__all__ = ["LiggghtsSource", "NoOutput", "parse_scalar_specs"]

SourceItem = Tuple[Frame, Dict[str, Any]]


class NoOutput(RuntimeError):
    """The input ran, but no run was hooked (the message lists the runs it executed)."""


def parse_scalar_specs(specs: Sequence[str]) -> List[Tuple[str, str]]:
    """``NAME=VARIABLE`` (or ``NAME``, the variable of that name) -> [(NAME, VARIABLE)]."""
    out = []
    for spec in specs:
        for word in str(spec).split():
            name, _, var = word.partition("=")
            out.append((name, var or name))
    return out


class LiggghtsSource:
    """Frames of a LIGGGHTS input driven through the library (see the module docstring).

    Parameters
    ----------
    session : the library (see the module docstring).
    input_path : the input; relative paths in it are resolved from the current directory, as LIGGGHTS does.
    runs, every : which runs are hooked and the steps between output steps (`InputDriver`).
    steps : a hooked run of this many steps after the input (None: only for the dorun convention).
    dim : 2, 3 or None (`choose_dim`).
    scalar_vars : [(name, equal-style variable)] written beside the statistics.
    boundary : a boundary table file (header line, one row per output step) looked up at each frame's step.
    coordination_compute : a per-atom compute of contact counts (default: ``contact/atom``, defined by the
        driver for granular pair styles); ``rattlers=False``: read none.
    timestep : time = step * timestep instead of LIGGGHTS' elapsed time.
    """

    def __init__(self, session: Any, input_path: Path, *, runs: str = "last", every: Optional[int] = None,
                 steps: Optional[int] = None, dim: Optional[int] = None,
                 scalar_vars: Sequence[Tuple[str, str]] = (), boundary: Optional[Path] = None,
                 coordination_compute: Optional[str] = None, rattlers: bool = True,
                 timestep: Optional[float] = None, variables: Optional[Dict[str, Any]] = None,
                 on_run: Optional[Callable[[RunRecord, str], None]] = None,
                 on_message: Optional[Callable[[str], None]] = None):
        self.session = session
        self.input_path = Path(input_path)
        self.steps = steps
        self.dim = dim
        self.scalar_vars = list(scalar_vars)
        self._previous_cell: Optional[Tuple[float, np.ndarray]] = None  # (time, box matrix) of the last frame
        self.boundary = None if boundary is None else Path(boundary)
        self.user_coordination = coordination_compute
        self.timestep = timestep
        self.driver = InputDriver(session, self.input_path, runs=runs, every=every, variables=variables,
                                  setup_frame=rattlers, coordination=rattlers and coordination_compute is None,
                                  on_run=on_run, on_message=on_message)
        self.rattlers = rattlers
        self.read_seconds = 0.0  #: time spent reading frames (LIGGGHTS waiting)
        self.read_cpu_seconds = 0.0  #: CPU of this thread in it (on rank 0 under MPI: its share of the gather)
        self.n_frames = 0
        self.n_empty = 0
        self.appended_steps: Optional[int] = None
        self._input_scalars: List[Tuple[str, str]] = []
        self._scalars_run: Optional[int] = None
        self.last_point: Optional[OutputPoint] = None

    # ------------------------------------------------------------------------------------------ iterate
    def __iter__(self) -> Iterator[SourceItem]:
        for point in self.driver:
            item = self.read(point)
            if item[0].n:
                yield item
        extra = self._steps_after_input()
        if extra:
            self.appended_steps = extra
            for point in self.driver.run_after_input(extra):
                item = self.read(point)
                if item[0].n:
                    yield item
        if self.n_frames == 0:
            raise NoOutput(self._why_no_output())

    def _steps_after_input(self) -> Optional[int]:
        if self.steps is not None:
            return int(self.steps)
        if any(r.hooked for r in self.driver.runs):
            return None
        try:  # the dorun convention: the input prepared everything and skipped its production run
            nsteps = float(self.session.variable("nsteps"))
            self.session.variable("reftri_every")
        except (KeyError, ValueError, TypeError, LiggghtsError):
            return None
        return int(round(nsteps)) if nsteps >= 1 else None

    def _why_no_output(self) -> str:
        runs = self.driver.runs
        listed = "; ".join(f"#{r.ordinal} at {r.where}, {r.steps} steps" for r in runs[:12])
        if len(runs) > 12:
            listed += f"; ... ({len(runs)} in all)"
        last = self.driver.selector.last_site
        if not runs:
            return "the input ran no `run` command, so there is no output step (add one, or --steps N)"
        if self.driver.selector.spec == "last" and last is not None:
            return (f"no run was hooked: the last run command of the input ({last[0]}:{last[1]}) was never "
                    f"executed. Runs executed: {listed}. Choose with --runs (ordinals or FILE:LINE), or "
                    "add a run after the input with --steps N")
        return f"no run was hooked (--runs {self.driver.selector.spec}). Runs executed: {listed}"

    # --------------------------------------------------------------------------------------------- read
    @property
    def coordination_compute(self) -> Optional[str]:
        if not self.rattlers:
            return None
        return self.user_coordination or self.driver.coordination_compute

    def read(self, point: OutputPoint) -> SourceItem:
        """The frame and scalars of the state LIGGGHTS is paused at (one library call: `snapshot`)."""
        t0, c0 = time.perf_counter(), time.thread_time()
        self.last_point = point
        pairs = self._scalar_pairs(point)
        computes: List[str] = []
        for _, var in pairs:
            computes += [c for c in self._computes_of(var) if c not in computes]
        try:
            snap = self.session.snapshot(self.coordination_compute, computes, [var for _, var in pairs])
        except LiggghtsError as exc:
            if pairs and "equal-style" in str(exc):
                raise LiggghtsError(f"boundary scalars {', '.join(f'{n}={v}' for n, v in pairs)}: {exc} "
                                    "(--scalar-var and reftri_scalars name equal-style variables)") from None
            raise
        frame = self.frame(snap, point)
        scalars: Dict[str, Any] = {}
        if self.boundary is not None and self.boundary.exists():
            from reftri.io.boundary import BoundaryTable

            scalars.update(BoundaryTable.read(self.boundary).at(step=frame.step, time=frame.time))
        scalars.update({name: float(v) for (name, _), v in zip(pairs, snap["values"])})
        self.read_seconds += time.perf_counter() - t0
        self.read_cpu_seconds += time.thread_time() - c0
        if frame.n:
            self.n_frames += 1
        else:
            self.n_empty += 1  # (e.g. before particles are inserted): not handed over
        return frame, scalars

    def frame(self, snap: Dict[str, Any], point: OutputPoint) -> Frame:
        """A `Frame` of a `snapshot`: sorted by id, unwrapped, the cell and contact counts in ``extra``."""
        st = unpack_state(snap["state"])
        cell = snap["cell"]
        step = int(snap["step"])
        t = step * self.timestep if self.timestep else float(snap["time"])
        extra: Dict[str, Any] = {"cell": cell}
        if self.coordination_compute is not None:
            extra["coordination"] = np.rint(st["coordination"]).astype(np.int64)
        periodic, v = self.periodic_cell(cell, st["image"], t), st["v"]
        if periodic is not None and cell.get("remap_v") and v is not None:
            if periodic.rate is not None:  # remap v: the velocity of the wrapped position; unwrapped, + Hdot n
                v = v + st["image"] @ periodic.rate.T
            else:
                extra["assumptions"] = [("liggghts_remap_v_first", "fix deform ... remap v: the velocities of the "
                                         "first frame are those of the wrapped positions (the box's rate is not "
                                         "known before the second frame)")]
        frame = Frame(st["id"], unwrap(st["x"], st["image"], cell), v, st["radius"], time=t, step=step,
                      source=f"LIGGGHTS step {step} (run #{point.run.ordinal} at {point.run.where})",
                      extra=extra, cell=periodic)
        return choose_dim(frame, self.dim)

    def periodic_cell(self, cell: Dict[str, Any], image: np.ndarray, t: float) -> Optional[PeriodicCell]:
        """The box as a `PeriodicCell` (None unless some axis is periodic), its rate from the ``fix deform``
        commands where they give it in closed form, else the backward difference of the box since the
        previous frame (exact for a constant rate; None at the first).

        A periodicity LIGGGHTS does not tell (after ``read_restart``) is taken from the image flags."""
        img = np.asarray(image)
        per = [bool(p) if p is not None else bool(img.size and img[:, a].any())
               for a, p in enumerate(cell.get(f"periodic_{c}") for c in "xyz")]
        if not any(per):
            return None
        pc = cell_from_lammps(cell, per)
        prev, self._previous_cell = self._previous_cell, (t, pc.matrix)
        if cell.get("rate") is not None:  # from the fix deform commands (`Liggghts.cell`)
            pc.rate = np.asarray(cell["rate"], dtype=float)
        elif prev is not None and t > prev[0]:
            pc.rate = (continuous_matrix(prev[1], pc.matrix) - prev[1]) / (t - prev[0])  # across a box flip too
        return pc

    def _scalar_pairs(self, point: OutputPoint) -> List[Tuple[str, str]]:
        if self._scalars_run != point.run.ordinal:  # the input's own list, read once per hooked run
            self._scalars_run = point.run.ordinal
            try:
                self._input_scalars = parse_scalar_specs([self.session.variable("reftri_scalars")])
            except (KeyError, LiggghtsError):
                self._input_scalars = []
        names = dict(self.scalar_vars)
        return self.scalar_vars + [p for p in self._input_scalars if p[0] not in names]

    def _computes_of(self, var: str, depth: int = 0) -> List[str]:
        """Computes a variable's formula uses, through the variables it uses (LIGGGHTS checks that they
        are current between runs), the thermo computes of its thermo keywords included."""
        formula = self.driver.formulas.get(var)
        if formula is None or depth > 20:
            return []
        found = re.findall(r"\bc_([A-Za-z0-9_]+)", formula)
        found += thermo_computes(formula)
        for sub in re.findall(r"\bv_([A-Za-z0-9_]+)", formula):
            found += self._computes_of(sub, depth + 1)
        return found

    # ------------------------------------------------------------------------------------------ summary
    def summary(self) -> Dict[str, Any]:
        runs = self.driver.runs
        hooked = [r for r in runs if r.hooked]
        return {
            "input": str(self.input_path),
            "runs": [r.as_dict() for r in runs],
            "hooked_runs": [r.ordinal for r in hooked],
            "every": hooked[-1].every if hooked else None,
            "steps": sum(r.steps for r in hooked),
            "appended_steps": self.appended_steps,
            "frames_read": self.n_frames,
            "frames_without_particles": self.n_empty,
            "read_seconds": self.read_seconds,
            "read_cpu_seconds": self.read_cpu_seconds,
            "coordination_compute": self.coordination_compute,
        }
