"""`reftri liggghts INPUT`: run a LIGGGHTS input in-process with the reference-simplex hook.

    reftri liggghts liggghts_inputs/biaxial.in --out runs/lig --var dumpdir runs/lig/dumps [--every N]

Protocol (what an input does to be driven by the hook):
1. The runner executes INPUT through the LIGGGHTS library (ctypes, `reftri.liggghts_lib`) in a child process
   (an input error calls exit(1): the child dies, the parent reports the ERROR lines of the screen file).
   It passes `-var dorun 0`: an input following the convention sets everything up and skips its own
   production `run` (`if "${dorun} != 0" then "run ${nsteps}"`); any other input simply runs as written.
2. Then the runner performs the production run itself in chunks of `--every` steps (default: the input's
   variable `reftri_every`), `--steps` in all (default: the input's variable `nsteps`), with `run N` first and
   `run N pre no post no` afterwards (facts measured on LIGGGHTS 3.8.0: each `run` costs about 3 ms of set-up,
   `pre no` saves most; the trajectory is bit-identical to a single run), calling the hook at the start and
   after each chunk.
3. The hook gathers id, x, v, radius (and a per-atom contact count, for rattler exclusion, from the input's
   atom-style variable `reftri_coordination`, or from `--coordination-compute ID`; LIGGGHTS refuses a compute
   in a variable between runs unless it is current, so the input must use it at every output step, e.g. as
   a dump column; the runner then does a `run 0` before the first frame, to make it current there) sorted by id
   (robust to deleted or inserted atoms), builds a `Frame` and
   hands it to the `Tracker`, with the boundary row of the same step from `--boundary` (the input's own
   boundary record, e.g. `boundary.txt`) and any `--scalar-var` equal-style variables.
If the input has no `nsteps`/`reftri_every` variables and no `--steps`/`--every` is given, the hook fires once,
after the input, and the runner says so.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Dict, Optional

import numpy as np

from reftri.cli.options import add_tracker_options, tracker_config


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", help="the LIGGGHTS input script")
    p.add_argument("--every", type=int, default=None,
                   help="steps between output steps (default: the input's variable reftri_every)")
    p.add_argument("--steps", type=int, default=None,
                   help="production steps run by the hook (default: the input's variable nsteps)")
    p.add_argument("--var", nargs=2, action="append", default=[], metavar=("NAME", "VALUE"),
                   help="an index variable for the input, as liggghts -var NAME VALUE; repeatable")
    p.add_argument("--boundary", default=None,
                   help="a boundary table written beforehand (header line, one row per output step), read at "
                        "each output step (LIGGGHTS buffers fix print files, so the input's own record of the "
                        "running simulation is not usable: use --scalar-var / reftri_scalars for that)")
    p.add_argument("--scalar-var", action="append", default=[], metavar="NAME[=VARIABLE]",
                   help="an equal-style variable evaluated at every output step and written to the statistics "
                        "as NAME; repeatable. The input can declare them itself: "
                        'variable reftri_scalars string "NAME=VARIABLE ..."')
    p.add_argument("--coordination-compute", default=None, metavar="ID",
                   help="a per-atom compute giving contact counts (e.g. compute ID all contact/atom), "
                        "for rattler exclusion; it must be current at every output step (e.g. a dump column). "
                        "Default: the input's atom-style variable reftri_coordination, if it has one")
    p.add_argument("--timestep", type=float, default=None, help="dt (default: read from the library)")
    p.add_argument("--workdir", default=None, help="directory to run in (default: the input's directory)")
    p.add_argument("--inline", action="store_true",
                   help="run the tracker in this process between chunks (default: in a worker process, "
                        "concurrently with LIGGGHTS)")
    add_tracker_options(p)


def _vars(args) -> Dict[str, str]:
    v = {k: val for k, val in args.var}
    v.setdefault("dorun", "0")
    return v


def run(args: argparse.Namespace) -> int:
    from reftri.io.boundary import BoundaryTable
    from reftri.core.frame import Frame
    from reftri.sim.liggghts_lib import LiggghtsError, LiggghtsProcess, library_available, read_input_variables
    from reftri.core.tracker import TrackerConfig
    from reftri.sim.worker import TrackerWorker

    inp = Path(args.input).resolve()
    if not inp.is_file():
        print(f"reftri liggghts: input file not found: {args.input}", file=sys.stderr)
        return 2
    if not library_available():
        print("reftri liggghts: libliggghts.so.3 not found (install Debian package liggghts, or set "
              "REFTRI_LIGGGHTS_LIB)", file=sys.stderr)
        return 2
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    args.out = str(out)  # the run happens in the input's directory
    variables = _vars(args)
    workdir = Path(args.workdir).resolve() if args.workdir else inp.parent
    # paths given on our command line are relative to the caller's directory, the input's to workdir
    for k, val in list(variables.items()):
        if k in ("dumpdir",) and not os.path.isabs(val):
            variables[k] = str(Path(val).resolve())
    if "dumpdir" in variables:
        Path(variables["dumpdir"]).mkdir(parents=True, exist_ok=True)
    try:
        known = read_input_variables(inp, variables)
    except (OSError, ValueError) as exc:
        print(f"reftri liggghts: cannot read {inp}: {exc}", file=sys.stderr)
        return 2
    cwd = os.getcwd()
    os.chdir(workdir)
    t_start = time.perf_counter()
    hook_seconds = 0.0
    lig = None
    state: Dict[str, object] = {"tracker": None}
    try:
        lig = LiggghtsProcess(screen=out / "screen.liggghts", log=out / "log.liggghts", variables=variables)
        t0 = time.perf_counter()
        lig.file(str(inp))
        setup_seconds = time.perf_counter() - t0
        every = args.every or _int_var(lig, "reftri_every")
        steps = args.steps if args.steps is not None else _int_var(lig, "nsteps")
        dt = args.timestep or float(lig.extract_global("dt"))
        lig.commands(["variable reftri_step_ equal step"])
        boundary_path = Path(args.boundary).resolve() if args.boundary else None
        scalar_vars = [spec.split("=", 1) if "=" in spec else (spec, spec) for spec in args.scalar_var]
        if "reftri_scalars" in known:
            scalar_vars += [w.split("=", 1) if "=" in w else (w, w) for w in lig.variable("reftri_scalars").split()]
        previous_scalars: Dict[str, float] = {}
        coordination_var = None
        if args.coordination_compute:
            lig.commands([f"variable reftri_coordination_ atom c_{args.coordination_compute}"])
            coordination_var = "reftri_coordination_"
        elif "reftri_coordination" in known:
            coordination_var = "reftri_coordination"
        if coordination_var:
            # `run 0` invokes the dump (and the compute in it) at the current step, so that the first frame
            # has its contact counts too; the state does not change
            lig.run(0, pre=True, post=False)
        if every is None or steps is None:
            print("reftri liggghts: no --every/--steps and no reftri_every/nsteps variables in the input: "
                  "one output step after the input", file=sys.stderr)
            n_chunks, every = 0, 0
        else:
            n_chunks = int(np.ceil(steps / every))

        def hook() -> None:
            nonlocal hook_seconds
            th = time.perf_counter()
            g = lig.gather(("id", "x", "v", "radius"))
            values = lig.extract_variables(["reftri_step_"] + [var for _, var in scalar_vars])
            step = int(values[0])
            extra = {}
            if coordination_var:
                ids_c, vals = lig.extract_atom_variable(coordination_var)
                order = np.searchsorted(ids_c, g["id"])
                extra["coordination"] = np.rint(np.asarray(vals)[order]).astype(int)
            x, v = g["x"], g["v"]
            frame = Frame(g["id"], x, v, g["radius"], time=step * dt, step=step,
                          source=f"LIGGGHTS step {step} of {inp.name}", extra=extra)
            if args.dim == 2 or (args.dim is None and np.all(x[:, 2] == x[0, 2]) and np.all(v[:, 2] == 0)):
                frame = frame.as_2d()
            if state["tracker"] is None:
                config: TrackerConfig = tracker_config(args, has_velocities=True, first=frame)
                state["tracker"] = TrackerWorker(config, inline=args.inline)
            tr = state["tracker"]
            increment = tr.config.rate == "increment"
            scalars: Dict[str, float] = {}
            if boundary_path is not None and boundary_path.exists():
                table = BoundaryTable.read(boundary_path)
                if increment and "time" in previous_scalars:
                    scalars.update(table.at(time=0.5 * (previous_scalars["time"] + frame.time)))
                else:
                    scalars.update(table.at(step=step, time=frame.time))
            now = {name: float(v) for (name, _), v in zip(scalar_vars, values[1:])}
            now["time"] = frame.time
            if increment and previous_scalars:
                # the increment's L refers to the midpoint in time: boundary values averaged likewise
                scalars.update({k: 0.5 * (v + previous_scalars.get(k, v)) for k, v in now.items()})
            else:
                scalars.update(now)
            previous_scalars.clear()
            previous_scalars.update(now)
            scalars.pop("time", None)
            if "H" in scalars and "v_bc" in scalars and "D22_bc" not in scalars:
                scalars["D22_bc"] = -2.0 * scalars["v_bc"] / scalars["H"]  # method.md eq. 17
            tr.submit(frame, scalars=scalars)
            hook_seconds += time.perf_counter() - th
            r = tr.last_row
            if r is not None:
                print(f"reftri: step {step} handed over; last done: step {r['step']}, {r['n_simplices']} "
                      f"simplices, mean D22 {r.get('all_D22_mean', float('nan')):.4g}", flush=True)

        hook()
        startup_seconds = hook_seconds  # the first call also starts the worker process (imports numpy, scipy)
        t_run = time.perf_counter()
        done = 0
        for k in range(n_chunks):
            n = min(every, steps - done)
            lig.run(n, pre=(k == 0), post=False)
            done += n
            hook()
        run_seconds = time.perf_counter() - t_run
        tracker = state["tracker"]
        t_close = time.perf_counter()
        total = t_close - t_start
        summary = {
            "input": str(inp), "variables": variables, "every": every, "steps": steps, "dt": dt,
            "wall_seconds": total, "setup_seconds": setup_seconds, "run_seconds": run_seconds,
            "hook_seconds": hook_seconds,
            "hook_startup_seconds": startup_seconds,
            "hook_fraction": hook_seconds / max(total - hook_seconds, 1e-12),
            # during the production run: hook time over LIGGGHTS time (run time less the hook's)
            "hook_fraction_steady": (hook_seconds - startup_seconds)
            / max(run_seconds - (hook_seconds - startup_seconds), 1e-12),
            "tracker": "inline" if args.inline else "worker process",
        }
        final = tracker.close(summary)
        drain = time.perf_counter() - t_close
        print(f"reftri liggghts: {final['n_steps']} output steps in {out}; hook {hook_seconds:.2f} s of "
              f"{total:.1f} s wall ({100 * summary['hook_fraction']:.2f}% of LIGGGHTS time; "
              f"{100 * summary['hook_fraction_steady']:.2f}% during the run, after {startup_seconds:.2f} s of "
              f"start-up; tracker {'inline' if args.inline else 'in a worker process'}, {drain:.2f} s to finish "
              f"after the run)")
        if final.get("worker_cpu_seconds") is not None:
            print(f"reftri liggghts: the worker process used {final['worker_cpu_seconds']:.1f} s of CPU on the other "
                  f"core ({100 * final['worker_cpu_seconds'] / total:.1f}% of one core over the wall time)")
        return 0
    except LiggghtsError as exc:
        print(f"reftri liggghts: LIGGGHTS failed on {inp}:\n{exc}", file=sys.stderr)
        _close_after_error(state["tracker"], exc)
        return 1
    except (ValueError, OSError, RuntimeError) as exc:
        print(f"reftri liggghts: error: {exc}", file=sys.stderr)
        _close_after_error(state["tracker"], exc)
        return 1
    finally:
        os.chdir(cwd)
        if lig is not None:
            try:
                lig.close()
            except Exception:  # the child may be gone already
                pass


def _int_var(lig, name: str) -> Optional[int]:
    try:
        return int(round(float(lig.variable(name))))
    except Exception:  # not defined, or not a number: the caller falls back to --every/--steps
        return None


def _close_after_error(worker, exc: BaseException) -> None:
    """Files written so far stay valid; record why the run ended in summary.json."""
    if worker is None:
        return
    try:
        worker.close({"error": str(exc)})
    except Exception:
        worker.abort()
