"""The YADE engine: reference simplices sampled on the fly, written as VTU/PVD + statistics.

Usage in any YADE script (Debian YADE 2023.02a, `python /usr/bin/yade -n -x script.py`)::

    import reftri.yade
    O.engines += [reftri.yade.engine(iterPeriod=500, edge_length=5e-3, count=3000, out='run/')]

The engine is a `PyRunner` whose command calls a hook kept in this module's
registry (facts measured on this YADE: a Python subclass of PyRunner is accepted
but its action() is never called, a subclass of GlobalEngine aborts; the command
string runs in `__main__`'s globals, 12-15 us per firing). The hook turns the
scene into a `reftri.Frame` and hands it, with the boundary scalars sampled at the
same firing (raw: the Tracker refers them to the row's time), to a Tracker in a
worker process (`reftri.sim.worker`): this module only reads YADE state. The
default label is 'reftri_engine': YADE makes a label a builtin name, and 'reftri'
shadowed the package in a script that did `from reftri.yade import engine`.

Reading state: `State` objects of the selected bodies are cached and their `pos`
(and `vel`, only for rate='velocity') indexed directly (about 0.3 us per body in
2D, against 10 us through `O.bodies`); the cache is rebuilt when bodies are erased or added (checked every
firing by the body count and a sample of the cached ids, and fully every
`rescan_every` firings). Only spheres count by default (walls, boxes and facets
are boundaries); clumps count as one particle at their centre, with the radius
of the sphere of equal member volume. Coordination numbers (for rattler
exclusion) are the real interactions of each body (a clump's: its members'), boundaries included.

Failures (measured facts in `reftri.sim.yade_stop`): with on_error='stop' (default) an error in the engine
or in a step the worker could not process is printed once, with the iteration of the step that failed,
recorded in summary.json (written then), and raised from the PyRunner: YADE stops the loop, `O.run(N, True)`
raises, and `yade -x` exits with status 1 (24 of 24 runs of a small scene, worker in a process or
inline). Calling `O.pause()` before raising, as this engine once did, made `O.run` return normally
instead: the script went on, and in 24 of 24 such runs YADE aborted at exit with
`Fatal Python error: PyGILState_Release` and no summary.json. With on_error='log' each failed step is printed once and the
run goes on; no frame is dropped. Particles whose position (or velocity) is not finite are left out of
the frames, reported once. Ctrl-C and SIGTERM: see `reftri.sim.yade_stop`.

Never imports vtk or pyvista (two VTK builds in one process segfault): VTU files
are written by `reftri.io.vtu` (raw binary; meshio when compressed).
"""
from __future__ import annotations

import dataclasses
import operator
import sys
import time
import warnings
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional

import numpy as np

from reftri.core.adapter_config import DEFAULT_LABEL, ENGINE_DEFAULT_OUT, EngineOptions
from reftri.core.cell import PeriodicCell
from reftri.core.config import default_of, options_table
from reftri.core.frame import Frame, decide_dim
from reftri.core.tracker import TrackerConfig
from reftri.sim import yade_stop
from reftri.sim.worker import TrackerWorker, WorkerError

#: label -> hook; the PyRunner command looks the hook up here, so it survives O.load in the same process
_HOOKS: Dict[str, "YadeHook"] = {}


def _yade():
    import yade  # noqa: F401  (only inside YADE)
    from yade import wrapper

    return sys.modules["yade"], wrapper


def fire(label: str) -> None:
    """Called by the PyRunner command; looks up the hook registered under `label`."""
    hook = _HOOKS.get(label)
    if hook is None:
        raise RuntimeError(
            f"reftri: no engine registered under label {label!r} in this process (after loading a saved "
            "scene in a new process, call reftri.yade.engine(...) again with the same label)"
        )
    hook()


def _one_line(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}".splitlines()[0]


class YadeHook:
    """Reads YADE state into Frames and feeds a Tracker; see `engine` for the options."""

    def __init__(
        self,
        sink: TrackerWorker,
        *,
        label: str,
        dim: Any = "auto",
        particles: Any = "spheres",
        group_mask: Optional[int] = None,
        scalars: Optional[Callable[[], Mapping[str, Any]]] = None,
        on_error: str = "stop",
        rattler_every: int = 1,
        rescan_every: int = 20,
        verbose: bool = False,
    ):
        if on_error not in ("stop", "log"):
            raise ValueError(f"on_error must be 'stop' or 'log', got {on_error!r}")
        if dim not in ("auto", 2, 3):
            raise ValueError(f"dim must be 'auto', 2 or 3, got {dim!r}")
        self.sink = sink
        self.sinks = [sink]  # more trackers (e.g. persistent integrals) fed the same frames
        self.config = sink.config
        self.label = label
        self.dim = dim
        self.particles = particles
        self.group_mask = group_mask
        self.scalars = scalars
        self.on_error = on_error
        self.rattler_every = max(1, int(rattler_every))
        self.rescan_every = max(1, int(rescan_every))
        self.verbose = verbose
        self.n_fired = 0
        self.n_errors = 0
        self.time_spent = 0.0  # wall time in YADE's thread, waiting for the worker included
        self.cpu_spent = 0.0  # CPU time of YADE's thread in the engine (time.thread_time)
        self.time_parts = {"read_state": 0.0, "scalars": 0.0, "hand_over": 0.0}  # CPU seconds
        self.errors: List[Dict[str, Any]] = []  # what on_error='log' went on after (summary.json)
        self.nonfinite_ids: set = set()
        self.nonfinite_first_iteration: Optional[int] = None
        self.summary: Optional[Dict[str, Any]] = None  # set by close()
        self.closed = False
        self._closed_notice = False
        self._ids: Optional[np.ndarray] = None
        self._states: list = []
        self._bodies: list = []
        self._radii: Optional[np.ndarray] = None
        self._n_slots = -1
        self._dim: Optional[int] = None
        self._coordination: Optional[np.ndarray] = None
        self._member_ids = np.empty(0, dtype=np.int64)
        self._member_owner = np.empty(0, dtype=np.int64)
        self._last_iter = -1
        self._process_cpu0: Optional[float] = None  # YADE's process CPU at the first firing

    # ------------------------------------------------------------------ selecting bodies
    def _counts(self, b, Sphere) -> bool:
        if b is None or b.isClumpMember:
            return False
        if self.group_mask is not None and not (b.mask & self.group_mask):
            return False
        if callable(self.particles):
            return bool(self.particles(b))
        if b.isClump:
            return True
        return isinstance(b.shape, Sphere)

    def _rescan(self) -> None:
        yade, wrapper = _yade()
        O = yade.Omega()
        Sphere = wrapper.Sphere
        bodies = [b for b in O.bodies if self._counts(b, Sphere)]
        if not bodies:
            raise RuntimeError("reftri: no particles to attach simplices to (no spheres or clumps selected)")
        ids = np.array([b.id for b in bodies], dtype=np.int64)
        radii = np.empty(len(bodies))
        member_ids, member_owner = [], []  # clump members, and the row of their clump
        for k, b in enumerate(bodies):
            if b.isClump:
                member_ids += list(b.shape.members.keys())
                member_owner += [k] * len(b.shape.members)
                members = [O.bodies[i] for i in b.shape.members.keys()]
                vol = sum(m.shape.radius ** 3 for m in members if isinstance(m.shape, Sphere))
                radii[k] = vol ** (1.0 / 3.0) if vol > 0 else np.nan
            else:
                radii[k] = b.shape.radius
        bad = np.flatnonzero(~(radii > 0))
        if bad.size:
            raise RuntimeError(f"reftri: bodies without a usable radius: ids {ids[bad][:10].tolist()}")
        self._bodies = bodies
        self._member_ids = np.array(member_ids, dtype=np.int64)
        self._member_owner = np.array(member_owner, dtype=np.int64)
        self._states = [b.state for b in bodies]
        self._ids = ids
        self._radii = radii
        self._n_slots = len(O.bodies)
        planar = self.dim == "auto" and all("z" in s.blockedDOFs for s in self._states)
        self._dim = decide_dim(None if self.dim == "auto" else int(self.dim), planar)  # the one 2D rule
        self._coordination = None

    def _stale(self, O) -> bool:
        if self._ids is None or len(O.bodies) != self._n_slots:
            return True
        if self.n_fired % self.rescan_every == 0:
            return True
        # erasing keeps the slot count: check a sample of the cached ids (cheap)
        probe = self._ids[:: max(1, len(self._ids) // 64)]
        return any(O.bodies[int(i)] is None for i in probe)

    # ------------------------------------------------------------------ reading state
    def _coordination_numbers(self) -> np.ndarray:
        """Real contacts per particle, boundaries (walls, facets) included: they constrain it too.

        A clump's contacts are its members' (the clump body itself has none). YADE's
        `_utils.numIntrsOfEachBody()` counts every body's real interactions in C++ (1 ms for 3,000 disks,
        against 4 ms for `b.intrs()` body by body, which is the fallback).
        """
        try:
            from yade import _utils

            per_body = np.asarray(_utils.numIntrsOfEachBody(), dtype=np.int64)
        except (ImportError, AttributeError):
            yade, _ = _yade()
            O = yade.Omega()
            per_body = np.zeros(len(O.bodies), dtype=np.int64)
            for i in np.r_[self._ids, self._member_ids]:
                per_body[int(i)] = sum(1 for it in O.bodies[int(i)].intrs() if it.isReal)
        coordination = per_body[self._ids]
        if self._member_ids.size:
            np.add.at(coordination, self._member_owner, per_body[self._member_ids])
        return coordination

    def _read_vectors(self, attribute: str, d: int) -> np.ndarray:
        """(N, d) array of `state.pos` or `state.vel` of the cached states (about 0.3 us per component)."""
        out: list = []
        put = out.extend
        vectors = map(operator.attrgetter(attribute), self._states)
        if d == 2:
            for p in vectors:
                put((p[0], p[1]))
        else:
            for p in vectors:
                put((p[0], p[1], p[2]))
        return np.array(out, dtype=float).reshape(-1, d)

    def frame(self) -> Frame:
        """The current scene as a Frame (positions unwrapped: YADE keeps state.pos unwrapped)."""
        yade, _ = _yade()
        O = yade.Omega()
        if self._stale(O):
            self._rescan()
        d = self._dim
        pos = self._read_vectors("pos", d)
        # rate='increment' takes L from positions only: velocities are not read
        vel = self._read_vectors("vel", d) if any(s.config.rate == "velocity" for s in self.sinks) else None
        extra: Dict[str, Any] = {}
        if self.config.exclude_rattlers:
            if self._coordination is None or self.n_fired % self.rattler_every == 0:
                self._coordination = self._coordination_numbers()
            extra["coordination"] = self._coordination
        ids, radii = self._ids, self._radii
        bad = ~np.isfinite(pos).all(axis=1)
        if vel is not None:
            bad |= ~np.isfinite(vel).all(axis=1)
        if bad.any():  # not vertices (like erased bodies); reported once, counted in summary.json
            self._note_nonfinite(ids[bad], O.iter)
            keep = ~bad
            ids, radii, pos = ids[keep], radii[keep], pos[keep]
            vel = None if vel is None else vel[keep]
            extra = {k: v[keep] for k, v in extra.items()}
        return Frame(
            ids=ids, x=pos, v=vel, radii=radii, time=O.time, step=O.iter,
            source=f"YADE iteration {O.iter}", extra=extra, cell=periodic_cell(O, d),
        )

    def _note_nonfinite(self, bad_ids: np.ndarray, iteration: int) -> None:
        new = set(int(i) for i in bad_ids) - self.nonfinite_ids
        if not new:
            return
        if not self.nonfinite_ids:
            self.nonfinite_first_iteration = int(iteration)
            shown = ", ".join(str(i) for i in sorted(new)[:10]) + (" ..." if len(new) > 10 else "")
            print(f"reftri engine {self.label!r}: {len(new)} particle(s) with a non-finite position or velocity "
                  f"at iteration {iteration} (body id {shown}) are left out of the simplices from now on "
                  "(reported once; summary.json: nonfinite_particles)", file=sys.stderr, flush=True)
        self.nonfinite_ids |= new

    # ------------------------------------------------------------------ firing
    def __call__(self) -> None:
        if self.closed:
            if not self._closed_notice:
                self._closed_notice = True
                print(f"reftri engine {self.label!r} is closed; it records nothing more in this run",
                      file=sys.stderr, flush=True)
            return
        t0, c0 = time.perf_counter(), time.thread_time()
        if self._process_cpu0 is None:
            self._process_cpu0 = time.process_time()
        yade, _ = _yade()
        O = yade.Omega()
        try:
            if O.iter == self._last_iter:
                return
            self._last_iter = O.iter
            frame = self.frame()
            c1 = time.thread_time()
            failed: List[Exception] = []
            try:
                scal = dict(self.scalars()) if self.scalars is not None else None  # sampled now, raw
            except Exception as exc:  # noqa: BLE001
                if self.on_error == "stop":
                    raise
                failed.append(exc)  # on_error='log': the frame still goes, without its boundary values
                scal = None
            c2 = time.thread_time()
            for sink in self.sinks:  # every sink gets the frame, whatever another one reports
                try:
                    sink.submit(frame, scalars=scal)
                except WorkerError as exc:
                    failed.append(exc)
            c3 = time.thread_time()
            self.time_parts["read_state"] += c1 - c0
            self.time_parts["scalars"] += c2 - c1
            self.time_parts["hand_over"] += c3 - c2
            if failed:
                self._failed(failed, O)
            elif self.verbose and self.sink.last_row is not None:
                r = self.sink.last_row
                print(f"reftri: iter {O.iter} t={O.time:.4g} (last done: step {r['step']}) "
                      f"simplices={r['n_simplices']} mean D22={r.get('all_D22_mean', float('nan')):.4g}")
        except Exception as exc:  # noqa: BLE001 - reading the state, the scalars, or a failed step
            if getattr(exc, "_reftri_reported", False):
                raise
            self._failed([exc], O)
        finally:
            self.n_fired += 1  # after reading the state: rescan_every / rattler_every count from firing 0
            self.time_spent += time.perf_counter() - t0
            self.cpu_spent += time.thread_time() - c0

    def flush(self) -> None:
        """Wait until the worker(s) processed every frame handed over so far (e.g. before a checkpoint)."""
        for sink in self.sinks:
            sink.flush()

    def _error_log(self, text: str) -> None:
        """Append to OUT/error.log if the run folder still exists (never re-created: see issue 13)."""
        if self.config.out is None or not Path(self.config.out).is_dir():
            return
        try:
            with open(Path(self.config.out) / "error.log", "a") as fh:
                fh.write(text + "\n")
        except OSError:
            pass

    def _failed(self, errors: List[Exception], O) -> None:
        """Report each failure once (with the iteration of the step that failed); stop, or go on."""
        import traceback

        records = []
        for exc in errors:
            failures = exc.failures if isinstance(exc, WorkerError) and exc.failures else None
            if failures:
                for f in failures:
                    where = "at start-up" if f.step is None else f"at iteration {f.step}"
                    records.append((f.step, f": the step {where} failed: {f.error}", f.detail))
            else:
                detail = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
                records.append((int(O.iter), f" failed at iteration {O.iter}: {_one_line(exc)}", detail))
        self.n_errors += len(records)
        late = [r for r in records if r[0] is not None and r[0] != O.iter]
        when = f" (reported at iteration {O.iter})" if late else ""
        for step, text, detail in records:
            self._error_log(f"reftri engine {self.label!r}{text}{when}\n{detail}")
        if self.on_error == "log":
            for step, text, _ in records:
                self.errors.append({"step": step, "error": text})
                print(f"reftri engine {self.label!r}{text}{when} (on_error='log': going on)",
                      file=sys.stderr, flush=True)
            return
        step, text, _ = records[0]
        msg = f"reftri engine {self.label!r}{text}{when}"
        if len(records) > 1:
            msg += f" (and {len(records) - 1} more:" + ";".join(r[1].lstrip(":") for r in records[1:4]) + ")"
        print(msg + "\n(the run stops here; files written so far are complete and summary.json records the "
              "error; on_error='log' logs and goes on)", file=sys.stderr, flush=True)
        try:
            self.close({"error": msg, "failed_at_iteration": step, "stopped_at_iteration": int(O.iter),
                        "engine_firings": self.n_fired + 1}, quiet=True)
        except Exception as exc:  # noqa: BLE001 - e.g. the run folder is gone: say so, raise the first error
            print(f"reftri engine {self.label!r}: {_one_line(exc)}", file=sys.stderr, flush=True)
        err = RuntimeError(msg)
        err._reftri_reported = True
        raise err from (errors[0] if len(errors) == 1 else None)

    def engine_summary(self) -> Dict[str, Any]:
        """The engine's own figures for summary.json."""
        out = {"engine_seconds": self.time_spent, "engine_cpu_seconds": self.cpu_spent,
               "engine_seconds_parts": dict(self.time_parts), "engine_firings": self.n_fired,
               "engine_errors": self.n_errors, "engine_label": self.label,
               "engine_worker": "inline" if self.sink.inline else "process"}
        if self._process_cpu0 is not None:  # every thread of YADE's process (the engine's included), since firing 0
            out["yade_process_cpu_seconds"] = time.process_time() - self._process_cpu0
        if self.errors:
            out["engine_logged_errors"] = self.errors[:100]
        if self.nonfinite_ids:
            out["nonfinite_particles"] = {"count": len(self.nonfinite_ids),
                                          "first_iteration": self.nonfinite_first_iteration,
                                          "ids": sorted(self.nonfinite_ids)[:100]}
        return out

    def close(self, summary: Optional[Mapping[str, Any]] = None, *, quiet: bool = False) -> Dict[str, Any]:
        """Wait for the worker to finish the queued steps (on a signal, `summary` holding "interrupted": only the step
        it is on) and write summary.json (engine costs included).

        Closing twice returns the first summary (the engine closes itself when it stops on an error, or on
        a signal). Steps that failed while the worker finished (reported only now) are printed; with
        on_error='stop' they are raised after summary.json is written; a summary.json that cannot be
        written is raised either way.
        """
        if self.closed:
            return dict(self.summary or {})
        self.closed = True
        extra = self.engine_summary()
        if summary:
            extra.update(summary)
        late: List[WorkerError] = []
        fatal: Optional[WorkerError] = None
        for other in self.sinks[1:]:
            try:
                done = other.close(extra)
            except WorkerError as exc:
                done = other.summary
                if done is None:
                    fatal = fatal or exc
                else:
                    late.append(exc)
            if done is not None:
                extra.setdefault("also", []).append({"out": other.config.out, "mode": other.config.mode,
                                                     "n_steps": done["n_steps"],
                                                     "worker_cpu_seconds": done.get("worker_cpu_seconds"),
                                                     "worker_step_cpu_median_seconds":
                                                         done.get("worker_step_cpu_median_seconds"),
                                                     "engine_wait_seconds": done.get("engine_wait_seconds")})
        try:
            self.summary = self.sink.close(extra)
        except WorkerError as exc:
            self.summary = self.sink.summary
            if self.summary is None:
                fatal = fatal or exc
            else:
                late.append(exc)
        if self.summary is None:
            self.summary = extra
        share = engine_cpu_share(self.summary)
        if share is not None:
            self.summary["engine_cpu_share"] = share
        self._report_close(late, fatal, quiet)
        return dict(self.summary)

    def _report_close(self, late: List[WorkerError], fatal: Optional[WorkerError], quiet: bool) -> None:
        for exc in late:
            for f in exc.failures:
                self.n_errors += 1
                print(f"reftri engine {self.label!r}: the step at iteration {f.step} failed: {f.error} "
                      "(reported at close; summary.json lists it)", file=sys.stderr, flush=True)
        for s in [self.sink] + self.sinks[1:]:
            if s.wait_seconds > 0 and not quiet:
                print(f"reftri engine {self.label!r}: YADE waited {s.wait_seconds:.1f} s in all for the worker "
                      f"({s.n_waits} of {s.n_submitted} hand-overs) and {s.close_wait_seconds:.1f} s at close"
                      + (f" ({s.config.out})" if len(self.sinks) > 1 else ""), file=sys.stderr, flush=True)
        share = (self.summary or {}).get("engine_cpu_share")
        if share and share["share"] > CPU_SHARE_NOTE and not quiet:
            print(f"reftri engine {self.label!r}: {share_text(share)}", file=sys.stderr, flush=True)
        if fatal is not None:
            raise RuntimeError(f"reftri engine {self.label!r}: {fatal} (summary.json not written)") from fatal
        if late and self.on_error == "stop" and not quiet:
            raise RuntimeError(f"reftri engine {self.label!r}: {late[0]}") from late[0]


#: above this share of YADE's own CPU the engine says at close what it cost (issue 16: 5 % where no core is spare)
CPU_SHARE_NOTE = 0.05


def engine_cpu_share(summary: Mapping[str, Any]) -> Optional[Dict[str, float]]:
    """The engine's CPU against YADE's own over the run, from a closed engine's summary: the engine's thread,
    the hand-over threads and the worker processes (start-up included) against YADE's process CPU less the
    engine's threads; of the workers' CPU, the part that grows with the steps (each tracker's median step CPU
    times its steps) and the rest (start-up: imports, numba's kernels loaded at the first step). None without
    the figures (an inline worker: its CPU is in YADE's thread)."""
    yade_cpu = summary.get("yade_process_cpu_seconds")
    trackers = [summary] + list(summary.get("also", []))
    # a worker process shared by several trackers reports its CPU in one of their summaries (the others: None)
    workers = [t.get("worker_cpu_seconds") for t in trackers if t.get("worker_cpu_seconds") is not None]
    if yade_cpu is None or not workers or summary.get("engine_worker") != "process":
        return None
    threads = float(sum((summary.get("engine_threads_cpu_seconds") or {}).values()))
    engine_thread = float(summary.get("engine_cpu_seconds") or 0.0)
    own = float(yade_cpu) - engine_thread - threads
    if not own > 0:
        return None
    total = engine_thread + threads + float(sum(workers))
    steps = int(summary.get("n_steps") or 0)
    per_steps = sum(float(t.get("worker_step_cpu_median_seconds") or 0.0) * int(t.get("n_steps") or 0)
                    for t in trackers)
    return {"share": total / own, "engine_cpu_seconds_total": total, "yade_own_cpu_seconds": own,
            "engine_thread_cpu_seconds": engine_thread, "handover_threads_cpu_seconds": threads,
            "workers_cpu_seconds": float(sum(workers)), "workers_steps_cpu_seconds": min(per_steps, sum(workers)),
            "workers_ms_per_step": 1e3 * per_steps / steps if steps else float("nan"), "n_steps": steps}


def share_text(share: Mapping[str, float]) -> str:
    """One line: what the engine cost against YADE's own CPU, what that means, and what to change."""
    fixed = share["engine_cpu_seconds_total"] - share["workers_steps_cpu_seconds"]
    room = CPU_SHARE_NOTE * share["yade_own_cpu_seconds"] - fixed
    text = (f"its CPU was {100 * share['share']:.1f} % of YADE's own ({share['engine_cpu_seconds_total']:.3g} s "
            f"against {share['yade_own_cpu_seconds']:.3g} s: the worker(s) {share['workers_cpu_seconds']:.3g} s, of "
            f"which {share['workers_ms_per_step']:.0f} ms per output step x {share['n_steps']} steps and the rest "
            f"start-up; YADE's thread and the hand-over {share['engine_thread_cpu_seconds'] + share['handover_threads_cpu_seconds']:.2f} s). "
            "With a spare core the worker runs beside YADE; where no core is spare the run takes about that "
            "much longer. ")
    steps_share = share["workers_steps_cpu_seconds"] / share["yade_own_cpu_seconds"]
    if steps_share < CPU_SHARE_NOTE and room <= 0:
        longer = fixed / ((CPU_SHARE_NOTE - steps_share) * share["yade_own_cpu_seconds"])
        return text + (f"Most of it is the start-up ({fixed:.1f} s), paid once: the steps' part is "
                       f"{100 * steps_share:.1f} %, and on a run {longer:.0f}x as long the whole would be about "
                       f"{100 * CPU_SHARE_NOTE:.0f} %.")
    factor = share["workers_steps_cpu_seconds"] / room if room > 0 else steps_share / CPU_SHARE_NOTE
    return text + (f"The steps' part ({100 * steps_share:.1f} %) grows with the simplices per output step (count, "
                   f"persistent_count) and with the output steps (iterPeriod): about {factor:.1f}x fewer simplices "
                   f"per step, or output steps {factor:.1f}x further apart, bring the whole to about "
                   f"{100 * CPU_SHARE_NOTE:.0f} %" + (f" on a longer run (the start-up, {fixed:.1f} s, is paid once)."
                                                        if room <= 0 else "."))


def _close_all(summary: Dict[str, Any]) -> List[str]:
    """Close every open engine (on a signal, or at exit); one line per engine, errors printed, not raised."""
    lines = []
    for label, h in list(_HOOKS.items()):
        if h.closed:
            continue
        try:
            s = h.close(summary, quiet=True)
            lines.append(f"engine {label!r}: {s.get('n_steps', 0)} output steps, summary.json in {h.config.out}")
        except Exception as exc:  # noqa: BLE001
            lines.append(f"engine {label!r}: {exc}")
    return lines


def _check_label(label: Any) -> None:
    if isinstance(label, str) and label in sys.modules:
        warnings.warn(f"engine label {label!r} is the name of a module: YADE makes engine labels builtins, so in a "
                      f"script without `import {label}` the name {label!r} becomes this PyRunner (default "
                      f"label: {DEFAULT_LABEL!r})", RuntimeWarning, stacklevel=3)


def engine(
    iterPeriod: int = default_of(EngineOptions, "iterPeriod"),
    edge_length: Optional[float] = default_of(TrackerConfig, "edge_length"),
    count: int = default_of(TrackerConfig, "count"),
    out: Optional[str] = ENGINE_DEFAULT_OUT,
    **options: Any,
):
    # the docstring is made from the registry: see _engine_doc below
    _, wrapper = _yade()
    _check_label(options.get("label", DEFAULT_LABEL))
    own = {k: options.pop(k) for k in list(options) if k in _ENGINE_KEYWORDS}
    eo = EngineOptions(iterPeriod=iterPeriod, **own)
    config = TrackerConfig(edge_length=edge_length, count=count, out=out, **options)
    label = eo.label
    if label in _HOOKS and not _HOOKS[label].closed:
        for old in _HOOKS[label].sinks:  # a script that re-creates its engine (e.g. after O.load) replaces the old
            old.abort()
        _HOOKS[label].closed = True
    hint = (f"fewer simplices per step (count={config.count}"
            + (f", persistent_count={eo.persistent_count}" if eo.persistent_count else "")
            + f"), a larger iterPeriod (now {eo.iterPeriod}), vtu_every=K or a smaller vtu_count"
            + ("" if config.block_sem == "off" else ", block_sem='off' (no particle-block errors)")
            + ", or a free core")
    worker_options = dict(inline=(eo.worker == "inline"), stop_on_error=(eo.on_error == "stop"),
                          max_pending=eo.max_pending, slow_hint=hint, name=f"reftri engine {label!r}",
                          stop_requested=yade_stop.stop_requested)
    h = YadeHook(
        TrackerWorker(config, **worker_options), label=label, dim=eo.dim, particles=eo.particles,
        group_mask=eo.group_mask, scalars=eo.scalars, on_error=eo.on_error, rattler_every=eo.rattler_every,
        rescan_every=eo.rescan_every, verbose=eo.verbose,
    )
    if eo.persistent_count:
        pconf = TrackerConfig(**{**config.__dict__, "mode": "persistent", "count": eo.persistent_count,
                                 "out": None if out is None else str(Path(out) / "persistent"),
                                 "vtu_every": eo.persistent_vtu_every, "vtu_count": None,
                                 "area_cell": 0.0,  # region means come from the resampled set
                                 **({} if eo.persistent_edge_diameters is None else
                                    {"edge_length": None, "edge_diameters": eo.persistent_edge_diameters})})
        # the same worker process (one start-up; each frame sent once), unless inline
        h.sinks.append(TrackerWorker(pconf, **worker_options, share=None if eo.worker == "inline" else h.sink))
    _HOOKS[label] = h
    yade_stop.install(_close_all)
    # initRun: the first firing is at the iteration the engine is added (the initial state; with
    # rate='increment' it primes the central difference)
    return wrapper.PyRunner(command=f"import reftri.yade as _rt; _rt.fire({label!r})", iterPeriod=eo.iterPeriod,
                            label=label, initRun=True)


_ENGINE_KEYWORDS = frozenset(f.name for f in dataclasses.fields(EngineOptions)) - {"iterPeriod"}

_ENGINE_DOC_HEAD = f"""A YADE `PyRunner` to append to `O.engines`: reference simplices at every `iterPeriod` iterations.

    engine(iterPeriod={default_of(EngineOptions, "iterPeriod")}, edge_length={default_of(TrackerConfig, "edge_length")}, \
count={default_of(TrackerConfig, "count")}, out={ENGINE_DEFAULT_OUT!r}, **options)

The first four may be given by position (scripts outside this repo do). `out` defaults to {ENGINE_DEFAULT_OUT!r}
for the engine (None: no files). The keywords are the engine's own (`reftri.core.adapter_config.EngineOptions`)
and every option of `TrackerConfig` (`reftri.core.config`); both tables below are made from those definitions,
like the README's. Triangle size: `edge_length` in length units, or `edge_diameters` times the mean particle
diameter (2 x the mean radius of the first frame's particles; a clump counts as the sphere of its members'
volume).

Returns the PyRunner; `reftri.yade.hook(label)` gives the hook, `reftri.yade.close(label)` writes summary.json.
In `yade -x`, Ctrl-C and SIGTERM pause YADE, write summary.json ("interrupted") and exit 130 / 143
(`reftri.sim.yade_stop`); an engine not closed by the script is closed at exit.

"""


def _engine_doc() -> str:
    return (_ENGINE_DOC_HEAD + options_table(markdown=False, of=EngineOptions) + "\n"
            + "Options of TrackerConfig (every one is a keyword of the engine):\n\n"
            + options_table(markdown=False))


engine.__doc__ = _engine_doc()


def _registered(label: Optional[str]) -> YadeHook:
    if label is None:
        label = DEFAULT_LABEL
    try:
        return _HOOKS[label]
    except KeyError:
        known = ", ".join(repr(k) for k in _HOOKS) or "none"
        raise KeyError(f"no reftri engine with label {label!r} in this process (engines: {known})") from None


def hook(label: str = DEFAULT_LABEL) -> YadeHook:
    """The hook behind the engine registered under `label`."""
    return _registered(label)


def close(label: str = DEFAULT_LABEL, summary: Optional[Mapping[str, Any]] = None) -> Dict[str, Any]:
    """Write summary.json for the engine under `label` (call at the end of the script); returns the summary.

    Waits for the worker to finish the queued steps; a Ctrl-C or SIGTERM meanwhile stops the worker after the
    step it is on (the queued ones are listed in summary.json, `steps_not_processed_at_stop`, with
    "interrupted") and takes effect once summary.json is written. Closing an engine that already closed (after
    an error or a signal) returns its summary.
    """
    h = _registered(label)
    with yade_stop.closing():
        return h.close(summary)


def periodic_cell(O: Any, d: int) -> Optional[PeriodicCell]:
    """YADE's periodic cell as a `PeriodicCell` (None unless ``O.periodic``).

    The cell vectors are the columns of ``O.cell.hSize``, the origin is (0, 0, 0), and the rate of the cell
    matrix is ``O.cell.velGrad * O.cell.hSize``. ``b.state.pos`` is unwrapped and ``b.state.vel`` is the total
    velocity of that position (the mean field ``velGrad * pos`` included, checked with ``homoDeform`` 2 and
    3): an image at pos + hSize n moves at vel + velGrad hSize n. In 2D the x-y block.
    """
    if not O.periodic:
        return None
    H = np.array(O.cell.hSize, dtype=float).reshape(3, 3)
    G = np.array(O.cell.velGrad, dtype=float).reshape(3, 3)
    Hd = G @ H
    return PeriodicCell(H[:d, :d], np.zeros(d), np.ones(d, dtype=bool), Hd[:d, :d])
