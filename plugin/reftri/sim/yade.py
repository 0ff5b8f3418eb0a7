"""The YADE engine: reference simplices sampled on the fly, written as VTU/PVD + statistics.

Usage in any YADE script (Debian YADE 2023.02a, `python /usr/bin/yade -n -x script.py`)::

    import reftri.yade
    O.engines += [reftri.yade.engine(iterPeriod=500, edge_length=5e-3, count=3000, out='run/')]

The engine is a `PyRunner` whose command calls a hook kept in this module's
registry (facts measured on this YADE: a Python subclass of PyRunner is accepted
but its action() is never called, a subclass of GlobalEngine aborts; the command
string runs in `__main__`'s globals, 12-15 us per firing). The hook turns the
scene into a `reftri.Frame` and hands it to a `reftri.Tracker`: this module only
reads YADE state.

Reading state: `State` objects of the selected bodies are cached and their `pos`
(and `vel`, only for rate='velocity') indexed directly (about 0.3 us per body in
2D, against 10 us through `O.bodies`); the cache is rebuilt when bodies are erased or added (checked every
firing by the body count and a sample of the cached ids, and fully every
`rescan_every` firings). Only spheres count by default (walls, boxes and facets
are boundaries); clumps count as one particle at their centre, with the radius
of the sphere of equal member volume. Coordination numbers (for rattler
exclusion) are the real interactions of each body (a clump's: its members'), boundaries included.

Never imports vtk or pyvista (two VTK builds in one process segfault): VTU files
are written by `reftri.io.vtu` (raw binary; meshio when compressed).
"""
from __future__ import annotations

import logging
import math
import operator
import sys
import time
import traceback
from pathlib import Path
from typing import Any, Callable, Dict, Mapping, Optional

import numpy as np

from reftri.core.frame import Frame
from reftri.core.tracker import TrackerConfig
from reftri.sim.worker import TrackerWorker

log = logging.getLogger("reftri.yade")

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
        rattlers: bool = True,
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
        self.rattlers = rattlers
        self.rattler_every = max(1, int(rattler_every))
        self.rescan_every = max(1, int(rescan_every))
        self.verbose = verbose
        self.n_fired = 0
        self.n_errors = 0
        self.time_spent = 0.0
        self.time_parts = {"read_state": 0.0, "scalars": 0.0, "hand_over": 0.0}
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
        if self.dim == "auto":
            blocked = [("z" in s.blockedDOFs) for s in self._states]
            self._dim = 2 if all(blocked) else 3
        else:
            self._dim = int(self.dim)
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
        if self.rattlers and self.config.exclude_rattlers:
            if self._coordination is None or self.n_fired % self.rattler_every == 0:
                self._coordination = self._coordination_numbers()
            extra["coordination"] = self._coordination
        return Frame(
            ids=self._ids, x=pos, v=vel, radii=self._radii, time=O.time, step=O.iter,
            source=f"YADE iteration {O.iter}", extra=extra,
        )

    # ------------------------------------------------------------------ firing
    def __call__(self) -> None:
        t0 = time.perf_counter()
        yade, _ = _yade()
        O = yade.Omega()
        try:
            if O.iter == self._last_iter:
                return
            self._last_iter = O.iter
            t1 = time.perf_counter()
            frame = self.frame()
            t2 = time.perf_counter()
            scal = dict(self.scalars()) if self.scalars is not None else None
            t3 = time.perf_counter()
            for sink in self.sinks:
                sink.submit(frame, scalars=scal)
            self.time_parts["read_state"] += t2 - t1
            self.time_parts["scalars"] += t3 - t2
            self.time_parts["hand_over"] += time.perf_counter() - t3
            if self.verbose and self.sink.last_row is not None:
                r = self.sink.last_row
                print(f"reftri: iter {O.iter} t={O.time:.4g} (last done: step {r['step']}) "
                      f"simplices={r['n_simplices']} mean D22={r.get('all_D22_mean', float('nan')):.4g}")
        except Exception as exc:
            self.n_errors += 1
            msg = f"reftri engine {self.label!r} failed at iteration {O.iter}: {type(exc).__name__}: {exc}"
            if self.config.out is not None:
                try:
                    Path(self.config.out).mkdir(parents=True, exist_ok=True)
                    with open(Path(self.config.out) / "error.log", "a") as fh:
                        fh.write(msg + "\n" + traceback.format_exc() + "\n")
                except OSError:
                    pass
            if self.on_error == "stop":
                print(msg + "\n(files written so far are complete; pass on_error='log' to log and go on)",
                      file=sys.stderr)
                O.pause()
                raise RuntimeError(msg) from exc
            log.error(msg)
            print(msg + " (on_error='log': going on)", file=sys.stderr)
        finally:
            self.n_fired += 1
            self.time_spent += time.perf_counter() - t0

    def close(self, summary: Optional[Mapping[str, Any]] = None) -> Dict[str, Any]:
        """Wait for the worker to finish the queued steps and write summary.json (engine costs included)."""
        extra = {"engine_seconds": self.time_spent, "engine_seconds_parts": dict(self.time_parts),
                 "engine_firings": self.n_fired, "engine_errors": self.n_errors,
                 "engine_worker": "inline" if self.sink.inline else "process"}
        if summary:
            extra.update(summary)
        for other in self.sinks[1:]:
            done = other.close(extra)
            extra.setdefault("also", []).append({"out": other.config.out, "mode": other.config.mode,
                                                 "n_steps": done["n_steps"],
                                                 "worker_cpu_seconds": done.get("worker_cpu_seconds")})
        return self.sink.close(extra)


def engine(
    iterPeriod: int = 1000,
    edge_length: Optional[float] = None,
    count: int = 3000,
    out: Optional[str] = "reftri_run/",
    *,
    label: str = "reftri",
    dim: Any = "auto",
    particles: Any = "spheres",
    group_mask: Optional[int] = None,
    scalars: Optional[Callable[[], Mapping[str, Any]]] = None,
    on_error: str = "stop",
    rattler_every: int = 1,
    rescan_every: int = 20,
    verbose: bool = False,
    worker: str = "process",
    persistent_count: int = 0,
    persistent_vtu_every: int = 1,
    **tracker_options: Any,
):
    """A YADE `PyRunner` to append to `O.engines`: reference simplices at every `iterPeriod` iterations.

    Public options (scripts outside this repo use them): `iterPeriod`, `edge_length`
    (None: 5 mean diameters), `count` (simplices per output step), `out` (run folder).

    More options:
    - rate='velocity' | 'increment' (central difference of positions between firings, method.md sec. 2);
    - mode='resample' | 'persistent' (same particles across steps, with integrals, sec. 4);
    - regions={'middle': reftri.Box(lo, hi) or a callable of the frame}, sample_region=...;
    - radius_quantile, prefer_large (reference particles by size), exclude_rattlers (True: particles
      with fewer than d contacts in YADE's contact network are not vertices), min_contacts;
      rattler_every: recount contacts every this many firings (default 1; counting takes about 1 ms
      per 3,000 bodies, as long as reading the positions; in a quasi-static scene, where rattlers
      change slowly, 5 saves most of it);
    - particles='spheres' (default), or a callable body -> bool; group_mask (body.mask & group_mask);
    - dim='auto' (2 when every particle has 'z' in blockedDOFs), 2 or 3;
    - scalars: a callable returning a dict of boundary quantities written with each statistics row;
    - on_error='stop' (default: a clear message, the run pauses, the exception propagates) or 'log'
      (log to out/error.log and stderr and go on); files already written stay complete either way;
    - persistent_count=N: also follow N persistent simplices (same frames, read once) with their time
      integrals int tr(L) dt, int D dt, gamma_max (method.md sec. 4), written to OUT/persistent/;
      persistent_vtu_every=K writes their VTU every K firings and at the end (large sets);
    - worker='process' (default: sampling, statistics and files run in a worker process on the other core;
      the engine only reads state and hands the Frame over) or 'inline' (all in YADE's thread);
    - seed, ci, ci_method, area_cell, quantities, vtu_every, vtu_count, compression, adaptive_tolerance: see
      TrackerConfig (vtu_count applies to the resampled series only).
    Returns the PyRunner; `reftri.yade.hook(label)` gives the hook, `reftri.yade.close(label)` writes summary.json.
    """
    _, wrapper = _yade()
    if not isinstance(label, str) or not label.isidentifier():
        raise ValueError(f"label must be a Python identifier, got {label!r}")
    if worker not in ("process", "inline"):
        raise ValueError(f"worker must be 'process' or 'inline', got {worker!r}")
    config = TrackerConfig(edge_length=edge_length, count=count, out=out, **tracker_options)
    if label in _HOOKS and not _HOOKS[label].sink._closed:
        _HOOKS[label].sink.abort()  # a script that re-creates its engine (e.g. after O.load) replaces the old
    h = YadeHook(
        TrackerWorker(config, inline=(worker == "inline")), label=label, dim=dim, particles=particles, group_mask=group_mask, scalars=scalars,
        on_error=on_error, rattler_every=rattler_every, rescan_every=rescan_every, verbose=verbose,
    )
    if persistent_count:
        pconf = TrackerConfig(**{**config.__dict__, "mode": "persistent", "count": int(persistent_count),
                                 "out": None if out is None else str(Path(out) / "persistent"),
                                 "vtu_every": int(persistent_vtu_every), "vtu_count": None,
                                 "area_cell": 0.0})  # region means come from the resampled set
        h.sinks.append(TrackerWorker(pconf, inline=(worker == "inline")))
    _HOOKS[label] = h
    # initRun: the first firing is at the iteration the engine is added (the initial state; with
    # rate='increment' it primes the central difference)
    return wrapper.PyRunner(command=f"import reftri.yade as _rt; _rt.fire({label!r})", iterPeriod=int(iterPeriod),
                            label=label, initRun=True)


def hook(label: str = "reftri") -> YadeHook:
    """The hook behind the engine registered under `label`."""
    return _HOOKS[label]


def close(label: str = "reftri", summary: Optional[Mapping[str, Any]] = None) -> Dict[str, Any]:
    """Write summary.json for the engine under `label` (call at the end of the script)."""
    return _HOOKS[label].close(summary)
