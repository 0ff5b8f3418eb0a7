"""`reftri liggghts INPUT`: run an unmodified LIGGGHTS input through the library with the reference-simplex hook.

    reftri liggghts in.bed --out runs/bed [--runs last] [--every N] [--var NAME VALUE ...]
    mpirun -np K reftri liggghts in.bed --out runs/bed ...

This module is the command line only: options, messages, the progress bar, exit statuses, the worker that
runs the Tracker. The frame source is `reftri.sim.liggghts` (reading the library's state), the input driver
`reftri.sim.liggghts_input`, the MPI part `reftri.sim.liggghts_mpi`.

Processes. Run directly, the library lives in a child process (`LiggghtsProcess`): an input error makes
LIGGGHTS call ``exit(1)`` (or ``MPI_Abort``), which ends that child only; this process then reports what
LIGGGHTS wrote last (its screen is line-buffered, so the ERROR line is there) and closes the run folder.
Under mpirun each rank is a process of the MPI job, so the library runs in the rank itself: rank 0 drives
the input and owns the worker, the other ranks follow (`reftri.sim.liggghts_mpi`). An error LIGGGHTS finds
on all ranks (``error->all``: MPI_Finalize, then exit(1) on every rank) is reported from a C ``on_exit``
handler on rank 0, the other ranks leaving with status 0 so that mpirun waits for it; an error found on one
rank (``MPI_Abort``: a missing file, mostly) kills the job at once, with MPI's message, so files the input
names (meshes, data files) are checked before LIGGGHTS sees them.

Signals. SIGINT and SIGTERM end the command at the end of the current LIGGGHTS call (a chunk of a hooked
run, or a whole unhooked run under mpirun): the worker finishes the step it is on and starts none of the
queued ones (however far behind it is; summary.json lists them, ``steps_not_processed_at_stop``), summary.json
records ``"interrupted"``, one line is printed, the exit status is 130 or 143. A signal while the command
finishes after the last run does the same. The worker's "cannot keep up" report, if it came, is one line of
its own, printed when it happened (once). The LIGGGHTS child and the MPI
followers ignore both signals (this process or rank 0 decides). mpirun itself sends SIGTERM to the ranks and
SIGKILL one second later (``--mca odls_base_sigkill_timeout S`` gives them S seconds).

Exit status: 0 done; 1 LIGGGHTS or the Tracker failed, or the run produced no output step or no simplex;
2 bad options or input files; 130/143 stopped by SIGINT/SIGTERM.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional

from reftri.cli.options import add_options, add_tracker_options, tracker_config
from reftri.core.adapter_config import LiggghtsOptions


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", help="the LIGGGHTS input script (unmodified; run from its directory unless --workdir)")
    add_options(p, LiggghtsOptions)  # the command's own flags, defined once (reftri.core.adapter_config)
    add_tracker_options(p)


@contextlib.contextmanager
def _signals_blocked() -> Iterator[None]:
    """Block SIGINT and SIGTERM while starting a child process: the child inherits the blocked mask (so a
    Ctrl-C at the terminal, sent to the whole process group, does not reach it: no traceback from it), and
    a signal that arrives meanwhile is delivered here when the block ends."""
    sigs = {signal.SIGINT, signal.SIGTERM}
    old = signal.pthread_sigmask(signal.SIG_BLOCK, sigs)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _say(msg: str) -> None:
    print(f"reftri liggghts: {msg}", file=sys.stderr, flush=True)


class _Plan:
    """What the options resolve to, before LIGGGHTS starts (the same on every MPI rank)."""

    def __init__(self, args: argparse.Namespace, rank: int = 0):
        self.input = Path(args.input).resolve()
        if not self.input.is_file():
            raise _Usage(f"input file not found: {args.input}")
        from reftri.sim.liggghts_lib import library_available

        if not library_available():
            raise _Usage("libliggghts.so.3 not found (install Debian package liggghts, or set REFTRI_LIGGGHTS_LIB)")
        try:  # every option checked before LIGGGHTS starts (--middle needs the first frame: checked then)
            tracker_config(argparse.Namespace(**{**vars(args), "middle": None}), has_velocities=True)
        except SystemExit as exc:
            raise _Usage(str(exc).removeprefix("error: ")) from None
        if args.every is not None and args.every < 1:
            raise _Usage(f"--every must be at least 1, got {args.every}")
        if args.steps is not None and args.steps < 0:
            raise _Usage(f"--steps must be >= 0, got {args.steps}")
        self.out = Path(args.out).resolve()
        # the command runs in the input's directory (--workdir): the run folder the Tracker writes is the one
        # named relative to the caller's directory, as every path on our command line
        args.out = str(self.out)
        if rank == 0:  # a folder holding an earlier run is refused (or cleared) before LIGGGHTS starts
            from reftri.io.sinks import RunFolderError, prepare_run_folder

            try:
                prepare_run_folder(self.out, getattr(args, "name", None) or "reftri",
                                   overwrite=bool(getattr(args, "overwrite", False)))
            except RunFolderError as exc:
                raise _Usage(str(exc)) from None
        self.workdir = Path(args.workdir).resolve() if args.workdir else self.input.parent
        if not self.workdir.is_dir():
            raise _Usage(f"--workdir {args.workdir}: no such directory")
        self.variables: Dict[str, str] = {k: v for k, v in args.var}
        # paths given on our command line are relative to the caller's directory, the input's to workdir
        if "dumpdir" in self.variables and not os.path.isabs(self.variables["dumpdir"]):
            self.variables["dumpdir"] = str(Path(self.variables["dumpdir"]).resolve())
        if "dumpdir" in self.variables:
            Path(self.variables["dumpdir"]).mkdir(parents=True, exist_ok=True)
        self.boundary = Path(args.boundary).resolve() if args.boundary else None
        self.screen, self.log, self.stderr = (self.out / "screen.liggghts", self.out / "log.liggghts",
                                              self.out / "stderr.liggghts")


class _Usage(Exception):
    pass


def run(args: argparse.Namespace) -> int:
    from reftri.sim.liggghts_lib import ZEROED_HEAP, reexec_with_zeroed_heap
    from reftri.sim.liggghts_mpi import launched_by_mpirun, world

    if launched_by_mpirun():
        reexec_with_zeroed_heap()  # LIGGGHTS reads uninitialised memory (liggghts_lib); before MPI starts
        os.environ.pop(ZEROED_HEAP[0], None)  # read at start-up: the worker need not inherit it
    comm = world() if launched_by_mpirun() else None
    rank = 0 if comm is None else comm.Get_rank()
    error = None
    try:
        plan = _Plan(args, rank)
    except _Usage as exc:
        error = str(exc)
    if comm is not None:  # every rank stops if one refused (rank 0 checked the run folder)
        error = next((e for e in comm.allgather(error) if e is not None), None)
    if error is not None:
        if rank == 0:
            _say(error)
        if comm is not None:
            _leave_mpi(2)
        return 2
    if comm is None:
        return _Driver(args, plan, None).run()
    try:
        status = _follow(plan, comm) if rank != 0 else _Driver(args, plan, comm).run()
    except BaseException:  # noqa: BLE001 - a bug: say it, and still leave MPI cleanly
        import traceback

        traceback.print_exc()
        status = 1
    _leave_mpi(status)
    return status


def _leave_mpi(status: int) -> None:
    """End an MPI rank without C ``exit()``: its ``on_exit`` handlers (`on_process_exit`) call into Python,
    which is finalized by then; so flush, finalize MPI and ``_exit``."""
    from mpi4py import MPI

    for f in (sys.stdout, sys.stderr):
        try:
            f.flush()
        except Exception:
            pass
    if not MPI.Is_finalized():
        MPI.Finalize()
    os._exit(int(status))


def _follow(plan: _Plan, comm: Any) -> int:
    """An MPI rank other than 0: LIGGGHTS here, every call as rank 0 makes it."""
    import signal

    from reftri.sim.liggghts_lib import Liggghts
    from reftri.sim.liggghts_mpi import exit_quietly_on_error_all, follow

    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, signal.SIG_IGN)  # rank 0 decides when the run ends
    os.chdir(plan.workdir)
    exit_quietly_on_error_all()
    lig = Liggghts(screen=plan.screen, log=plan.log, variables=plan.variables, comm=comm, screen_to_stdout=True)
    return follow(lig, comm)


class _Progress:
    """A progress bar over the steps of the current run (stderr, only on a terminal); lines with -v."""

    def __init__(self, verbose: bool):
        from tqdm import tqdm

        self.verbose = verbose
        self.bar = tqdm(total=0, unit="step", desc="reftri liggghts", disable=None, dynamic_ncols=True,
                        file=sys.stderr)

    def write(self, msg: str) -> None:
        if self.bar.disable:
            print(msg, file=sys.stderr, flush=True)
        else:
            self.bar.write(msg, file=sys.stderr)

    def run(self, rec: Any, what: str) -> None:
        hooked = "hooked, output every %s steps" % rec.every if rec.hooked and rec.every else (
            "hooked" if rec.hooked else "not hooked")
        if what == "start":
            self.bar.reset(total=max(rec.steps, 1))
            self.bar.set_description(f"run #{rec.ordinal} ({Path(rec.where).name}"
                                     f"{'' if rec.hooked else ', not hooked'})")
            if self.verbose:
                self.write(f"reftri liggghts: run #{rec.ordinal} at {rec.where}: {rec.steps} steps from step "
                           f"{rec.first_step} ({'hooked' if rec.hooked else 'not hooked'})")
        else:
            self.bar.n = max(rec.steps, 1)
            self.bar.refresh()
            if self.verbose:
                self.write(f"reftri liggghts: run #{rec.ordinal} done: step {rec.last_step}, {rec.seconds:.1f} s "
                           f"({hooked})")

    def frame(self, point: Any, frame: Any, worker: Any) -> None:
        lag = worker.n_submitted - worker.n_done
        self.bar.n = point.steps_done
        self.bar.set_postfix_str(f"step {frame.step}, t {frame.time:.4g}, worker lag {lag}", refresh=True)
        r = worker.last_row
        if self.verbose:
            done = "" if r is None else (f"; last done: step {r['step']}, {r['n_simplices']} simplices, mean D22 "
                                         f"{r.get('all_D22_mean', float('nan')):.4g}")
            self.write(f"reftri: step {frame.step} (t {frame.time:.6g}) handed over, {lag} in the worker{done}")

    def close(self) -> None:
        self.bar.close()


class _Driver:
    """Rank 0 (or the only process): drive the input, hand frames to the worker, report."""

    def __init__(self, args: argparse.Namespace, plan: _Plan, comm: Any):
        self.args, self.plan, self.comm = args, plan, comm
        self.session: Any = None
        self.source: Any = None
        self.worker: Any = None
        self.hook_seconds = 0.0
        self.hook_cpu_seconds = 0.0  # CPU of this thread handing frames over (reading them: the source's)
        self.hooked_run_cpu: List[Dict[str, Any]] = []  # MPI: every rank's CPU accounts over each hooked run
        self._cpu_at_start: Optional[List[Dict[str, float]]] = None
        self.startup_seconds = 0.0
        self.t_start = time.perf_counter()
        self.t_first_frame: Optional[float] = None
        self.finished = False
        self.signals: Any = None  # the SignalState of stop_on_signals (its name once a signal arrived)

    # ------------------------------------------------------------------------------------------ main
    def run(self) -> int:
        from reftri.core.frame import FrameError
        from reftri.sim.liggghts import NoOutput
        from reftri.sim.liggghts_input import InputError
        from reftri.sim.liggghts_lib import LiggghtsError
        from reftri.sim.signals import Interrupted, stop_on_signals
        from reftri.sim.worker import WorkerError

        cwd = os.getcwd()
        progress = _Progress(self.args.verbose)
        try:
            with stop_on_signals() as self.signals:
                try:
                    os.chdir(self.plan.workdir)
                    self._open()
                    status = self._loop(progress)
                    progress.close()
                    return self._finish() if status == 0 else status
                except Interrupted as exc:
                    progress.close()
                    return self._stopped(exc)
                except NoOutput as exc:
                    progress.close()
                    return self._fail(f"no output step: {exc}")
                except InputError as exc:
                    progress.close()
                    return self._fail(str(exc), status=2)
                except SystemExit as exc:  # an option that needed the first frame (--middle)
                    progress.close()
                    return self._fail(str(exc).removeprefix("error: "), status=2)
                except LiggghtsError as exc:
                    progress.close()
                    return self._fail(f"LIGGGHTS failed{self._at()}:\n{exc}")
                except WorkerError as exc:  # its message holds the worker's traceback: the first line says it
                    progress.close()
                    return self._fail(f"the tracker failed{self._at()}: {str(exc).splitlines()[0]}")
                except (FrameError, ValueError, OSError) as exc:
                    progress.close()
                    return self._fail(f"error{self._at()}: {exc}")
        finally:
            self.finished = True
            self._close_session()
            os.chdir(cwd)

    def _at(self) -> str:
        d = getattr(self.source, "driver", None)
        line = getattr(d, "current", None)
        if line is None:
            return ""
        text = line.text if len(line.text) <= 90 else line.text[:87] + "..."
        return f" at {line.where} ({text})"

    def _open(self) -> None:
        from reftri.sim.liggghts import LiggghtsSource, parse_scalar_specs
        from reftri.sim.liggghts_lib import Liggghts, LiggghtsProcess, on_process_exit

        plan, args = self.plan, self.args
        if self.comm is None:
            with _signals_blocked():  # also while the child imports, before it ignores them itself
                self.session = LiggghtsProcess(screen=plan.screen, log=plan.log, variables=plan.variables,
                                               stderr=plan.stderr)
        else:
            from reftri.sim.liggghts_mpi import MpiSession

            on_process_exit(self._on_exit)
            lig = Liggghts(screen=plan.screen, log=plan.log, variables=plan.variables, comm=self.comm,
                           screen_to_stdout=True)
            self.session = MpiSession(lig, self.comm)
        self.source = LiggghtsSource(
            self.session, plan.input, runs=args.runs, every=args.every, steps=args.steps, dim=args.dim,
            scalar_vars=parse_scalar_specs(args.scalar_var), boundary=plan.boundary,
            coordination_compute=args.coordination_compute, rattlers=not args.keep_rattlers,
            timestep=args.timestep, variables=plan.variables,
            on_run=self._on_run, on_message=lambda m: _say(m))
        self._progress_run = None

    def _on_run(self, rec: Any, what: str) -> None:
        if self._progress_run is not None:
            self._progress_run(rec, what)
        if self.comm is not None and rec.hooked:  # every rank's CPU over the hooked run (one collective call)
            accounts = self.session.cpu_accounts()
            if what == "start":
                self._cpu_at_start = accounts
            elif self._cpu_at_start is not None:
                self.hooked_run_cpu.append({"ordinal": rec.ordinal, "ranks": [
                    {k: b[k] - a[k] for k in b} for a, b in zip(self._cpu_at_start, accounts)]})
                self._cpu_at_start = None

    def _loop(self, progress: _Progress) -> int:
        from reftri.sim.worker import TrackerWorker

        self._progress_run = progress.run
        for frame, scalars in self.source:
            th, ch = time.perf_counter(), time.thread_time()
            if self.worker is None:
                config = tracker_config(self.args, has_velocities=True, first=frame)
                with _signals_blocked():  # the worker starts with SIGINT/SIGTERM blocked: this process decides
                    self.worker = TrackerWorker(
                        config, inline=self.args.inline, name="reftri liggghts", stop_requested=self.signals,
                        slow_hint="fewer simplices per output step (--count) or fewer output steps (--every)")
                self.t_first_frame = th
            self.worker.submit(frame, scalars=scalars)  # raw: the Tracker aligns them and derives D22_bc
            dt = time.perf_counter() - th
            self.hook_seconds += dt
            self.hook_cpu_seconds += time.thread_time() - ch
            if self.source.n_frames == 1:
                self.startup_seconds = dt + self.source.read_seconds
            progress.frame(self.source.last_point, frame, self.worker)
        return 0

    # ----------------------------------------------------------------------------------------- endings
    def _summary(self, **more: Any) -> Dict[str, Any]:
        total = time.perf_counter() - self.t_start
        hook = self.hook_seconds + (self.source.read_seconds if self.source is not None else 0.0)
        out: Dict[str, Any] = {"input": str(self.plan.input), "variables": self.plan.variables,
                               "mpi_ranks": getattr(self.session, "size", 1),
                               "tracker": "inline" if self.args.inline else "worker process",
                               "wall_seconds": total, "hook_seconds": hook,
                               "hook_startup_seconds": self.startup_seconds,
                               "hook_fraction": hook / max(total - hook, 1e-12)}
        if self.source is not None:
            out.update(self.source.summary())
            hooked_s = sum(r["seconds"] for r in out["runs"] if r["hooked"])
            out["run_seconds"] = hooked_s
            # during the hooked runs (all reading happens in them): hook time after the first frame (which
            # starts the worker) over LIGGGHTS' time (their wall time less the hook's)
            out["hook_fraction_steady"] = (hook - self.startup_seconds) / max(hooked_s - hook, 1e-12)
            # CPU of rank 0's main thread in the hook: reading frames (the gather) and handing them over
            out["hook_cpu_seconds"] = self.hook_cpu_seconds + self.source.read_cpu_seconds
        if self.hooked_run_cpu:
            # per hooked run and rank, main-thread CPU: in LIGGGHTS' run commands ("run"), in snapshots
            # ("snapshot": pack, Gatherv, unpack) and in all ("total": the rest is the driver, the hand-over on
            # rank 0 and, on the others, waiting for rank 0's next call)
            out["hooked_run_cpu"] = self.hooked_run_cpu
        out.update(more)
        return out

    def _close_worker(self, summary: Dict[str, Any]) -> Optional[Dict[str, Any]]:
        if self.worker is None:
            from reftri.io.vtu import write_json

            summary.setdefault("n_steps", 0)
            write_json(self.plan.out / "summary.json", summary)
            return summary
        try:
            return self.worker.close(summary)
        except Exception as exc:  # noqa: BLE001 - the worker may be gone; the files it wrote stay valid
            try:
                self.worker.abort()
            except Exception:
                pass
            _say(f"the worker could not finish: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}")
            return None

    def _finish(self) -> int:
        from reftri.io.vtu import read_csv

        summary = self._summary()
        t_close = time.perf_counter()
        with self.signals.deferred():  # a signal now: the worker stops after its current step (close)
            self._close_session()  # MPI followers stop polling: the worker gets the cores to finish on
            final = self._close_worker(summary)
        drain = time.perf_counter() - t_close
        if final is None:
            return 1
        if self.signals.signum is not None:
            self._say_stopped(self.signals(), final, " after the last run")
            return self.signals.exit_status
        out = self.plan.out
        try:
            n = read_csv(out / "stats.csv")["n_simplices"]
        except (OSError, KeyError, ValueError):
            n = []
        if len(n) == 0 or not (n > 0).any():
            _say(f"no simplex at any output step ({final.get('n_steps', 0)} steps in {out}): the edge length "
                 f"({final.get('edge_length')}) may be too long for the specimen or too short for the particle "
                 "spacing (--edge-length, --edge-diameters), or too few particles are vertices (rattlers: "
                 "--keep-rattlers)")
            return 1
        s = final
        _say(f"{s['n_steps']} output steps in {out}; hook {s['hook_seconds']:.2f} s of {s['wall_seconds']:.1f} s "
             f"wall ({100 * s['hook_fraction']:.2f}% of LIGGGHTS time; {100 * s.get('hook_fraction_steady', 0):.2f}% "
             f"during the hooked runs, after {s['hook_startup_seconds']:.2f} s of start-up; "
             f"{s['mpi_ranks']} rank{'s' if s['mpi_ranks'] > 1 else ''}; tracker {s['tracker']}, {drain:.2f} s to "
             f"finish after the run)")
        if s.get("worker_cpu_seconds") is not None:
            _say(f"the worker process used {s['worker_cpu_seconds']:.1f} s of CPU "
                 f"({100 * s['worker_cpu_seconds'] / s['wall_seconds']:.1f}% of one core over the wall time)")
        return 0

    def _stopped(self, exc: Any) -> int:
        from reftri.sim.signals import ignore_after_first

        ignore_after_first()
        if self.worker is not None:  # at once: it finishes its current step while LIGGGHTS ends
            self.worker.request_stop()
        summary = self._summary(interrupted=exc.name)
        self._close_session(grace=5.0)  # LIGGGHTS may be inside a run: it gets 5 s to end it, then is killed
        final = self._close_worker(summary)
        self._say_stopped(exc.name, final or {}, self._at())
        return exc.exit_status

    def _say_stopped(self, name: str, final: Dict[str, Any], where: str) -> None:
        n = final.get("n_steps", 0)
        left = final.get("steps_not_processed_at_stop", {}).get("count", 0)
        _say(f"stopped by {name}{where}; {n} output step{'s' if n != 1 else ''} written to {self.plan.out}"
             + (f", {left} handed over not processed" if left else "") + " (summary.json records it)")

    def _fail(self, message: str, status: int = 1) -> int:
        _say(message)
        summary = self._summary(error=message.splitlines()[0] if message else "error")
        self._close_session()
        self._close_worker(summary)
        return status

    def _close_session(self, grace: float = 30.0) -> None:
        if self.session is None:
            return
        try:
            if self.comm is None:
                self.session.close(grace=grace)
            else:
                self.session.close()
        except Exception:  # noqa: BLE001 - LIGGGHTS may be gone already
            pass
        self.session = None

    def _on_exit(self, status: int) -> None:
        """MPI only: LIGGGHTS ended every rank (error->all); report and close the run folder from here."""
        if self.finished or status == 0:
            return
        from reftri.sim.liggghts_lib import failure_report

        self.finished = True
        msg = f"LIGGGHTS failed{self._at()} (exit status {status}):\n" + failure_report(self.plan.screen,
                                                                                      self.plan.log)
        _say(msg)
        self._close_worker(self._summary(error=msg.splitlines()[0]))
        sys.stdout.flush()
        sys.stderr.flush()
