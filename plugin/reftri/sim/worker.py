"""A `Tracker` in a worker process: the simulation hands over a Frame and goes on.

The simulator adapters (YADE engine, LIGGGHTS hook) only read the state and send
the Frame (a few hundred kB for 3,000 particles) through a pipe; sampling,
kinematics, statistics and file writing run in the worker, at the lowest
priority (nice 19). With a spare core the simulation then pays only for reading
its state and handing the frame over. Without one (a busy machine, YADE -j2 on
two cores) the worker runs only when the simulation waits for it: the work is
the same, and its CPU time adds to the wall time (benchmarks/yade_overhead.py).
`inline=True` runs the same Tracker in the calling process (for debugging and for
the tests that compare both).

Several Trackers fed the same frames (the YADE engine's resampled and persistent sets) share one worker
process (`TrackerWorker(config, share=first)`): one start-up (imports, numba's kernels), and a frame handed
to both is pickled and sent once. Each keeps its own files, back-pressure, errors and summary.json.

At most `max_pending` frames are in flight; when the worker is that far behind,
`submit` waits for it (the wait is timed, bounded by `stall_timeout`, reported
once with numbers, and recorded in summary.json; no frame is ever dropped).

Errors: a failed step is reported back with the step (iteration) of the frame
that failed, and raised as `WorkerError` by the next `submit` (the frame handed
over in that call is queued first, so it is not lost) or by `close`. With
`stop_on_error` the worker processes no frame after a failed one (they are
listed in summary.json); otherwise it goes on. Files already written stay
complete: every output file is replaced atomically (`reftri.io.vtu`), and a
failed write leaves no temporary file. summary.json lists the failed steps.

Signals: the worker ignores SIGINT and SIGTERM and runs in its own session, so a
Ctrl-C at the terminal or a scheduler's SIGTERM reaches only the simulation,
which stops the worker (`request_stop`, or `close` with a summary holding
"interrupted"): the worker finishes the step it is on (its files complete), does
not start the frames still queued (summary.json lists them under
``steps_not_processed_at_stop``), and writes summary.json. The stop goes through
a pipe of its own, so it is not queued behind the frames: the wait after a
signal is one step, not `max_pending` of them, however far behind the worker is.
"""
from __future__ import annotations

import collections
import os
import select
import pickle
import queue
import statistics
import struct
import subprocess
import sys
import threading
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, Callable, Dict, List, Mapping, Optional

from reftri.core.frame import Frame
from reftri.core.tracker import Tracker, TrackerConfig
from reftri.io.schema import stats_row
from reftri.io.sinks import prepare_run_folder, run_folder_sinks

# The worker is a plain `python -m reftri.sim.worker` subprocess talking length-prefixed pickles over its
# stdin/stdout, not multiprocessing: multiprocessing's spawn re-imports the parent's __main__ file in the
# child, which inside YADE is /usr/bin/yade itself.

#: summary.json keeps at most this many failed steps individually (the count is always exact)
MAX_LISTED_ERRORS = 100

#: the worker's first answers include its start-up (imports; numba loading its kernels, or compiling them on a
#: first run): waiting until then is not the worker falling behind, and their CPU is not a step's
STARTUP_STEPS = 2


@dataclass
class StepFailure:
    """One output step the Tracker could not process."""

    step: Optional[int]  #: the simulator's step (iteration) of the frame; None: not a frame (start, summary)
    error: str  #: one line: exception type and message
    detail: str = ""  #: the traceback

    def record(self) -> Dict[str, Any]:
        return {"step": self.step, "error": self.error}


class WorkerError(RuntimeError):
    """Steps that failed in the Tracker (`failures`, each with its step), or a worker that ended or hung."""

    def __init__(self, message: str, failures: Optional[List[StepFailure]] = None):
        super().__init__(message)
        self.failures: List[StepFailure] = list(failures or [])

    @property
    def step(self) -> Optional[int]:
        """The step (iteration) of the first failed frame, if a frame failed."""
        return self.failures[0].step if self.failures else None

    @classmethod
    def of(cls, failures: List[StepFailure]) -> "WorkerError":
        first = failures[0]
        msg = (f"step at iteration {first.step} failed: {first.error}" if first.step is not None
               else f"the reftri worker could not start: {first.error}")
        if len(failures) > 1:
            more = ", ".join(str(f.step) for f in failures[1:6]) + (", ..." if len(failures) > 6 else "")
            msg += f" (and {len(failures) - 1} later step(s): iteration {more})"
        return cls(msg, failures)


def _failure(step: Optional[int], exc: BaseException) -> StepFailure:
    return StepFailure(step, f"{type(exc).__name__}: {exc}", traceback.format_exc())


def _send(fh: BinaryIO, obj: Any) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    fh.write(struct.pack("<Q", len(data)))
    fh.write(data)
    fh.flush()


def _recv(fh: BinaryIO) -> Any:
    head = fh.read(8)
    if len(head) < 8:
        raise EOFError
    (n,) = struct.unpack("<Q", head)
    data = fh.read(n)
    if len(data) < n:
        raise EOFError
    return pickle.loads(data)


def _new_tracker(config: TrackerConfig) -> Tracker:
    """The Tracker with the run folder's sinks (the folder was checked by `TrackerWorker`, in the caller)."""
    return Tracker(config, sinks=run_folder_sinks(config, prepared=True))


def _row(result) -> Optional[Dict[str, Any]]:
    return None if result is None else stats_row(result)


class _StepLog:
    """Failed and skipped steps of one Tracker (in the worker, or inline), for the replies and summary.json."""

    def __init__(self, stop_on_error: bool):
        self.stop_on_error = stop_on_error
        self.failures: List[StepFailure] = []
        self.skipped: List[Optional[int]] = []
        self.skipped_at_stop: List[Optional[int]] = []  # handed over, not started: the run was stopped

    @property
    def stopped(self) -> bool:
        return self.stop_on_error and bool(self.failures)

    def summary(self) -> Dict[str, Any]:
        out: Dict[str, Any] = {"n_step_errors": len(self.failures)}
        if self.failures:
            out["step_errors"] = [f.record() for f in self.failures[:MAX_LISTED_ERRORS]]
        if self.skipped:
            out["steps_not_processed"] = {
                "count": len(self.skipped), "steps": self.skipped[:MAX_LISTED_ERRORS],
                "why": "handed over after a failed step, with on_error='stop' (the run stops at the failure)"}
        if self.skipped_at_stop:
            out["steps_not_processed_at_stop"] = {
                "count": len(self.skipped_at_stop), "steps": self.skipped_at_stop[:MAX_LISTED_ERRORS],
                "why": "handed over before the run was stopped (a signal): the worker finished the step it was "
                       "on and started no other"}
        return out


class _StopPipe:
    """The worker's end of the stop pipe: a byte on it means "finish the current step, start no other"."""

    def __init__(self, fd: Optional[int]):
        self.fd = fd
        self.requested = False

    def check(self) -> bool:
        if not self.requested and self.fd is not None:
            try:
                ready = select.select([self.fd], [], [], 0)[0]
                if ready:
                    data = os.read(self.fd, 64)
                    if data:
                        self.requested = True
                    else:  # the simulation closed its end (it ended): nothing more will come on it
                        os.close(self.fd)
                        self.fd = None
            except OSError:
                self.fd = None
        return self.requested


def serve(inp: BinaryIO, out: BinaryIO, stop_fd: Optional[int] = None) -> None:
    """The worker loop: one process for one or more Trackers fed the same frames.

    Messages: the process's options first (a dict, empty so far), then ('add', (k, config_pickle, options)) to
    start Tracker k (options: ``stop_on_error``),
    ('frame', (k, frame_pickle, scalars)) for a step of Tracker k, ('again', (k, scalars)) for Tracker k on the
    last frame sent (the simulation hands a frame over once however many Trackers it feeds; each Tracker gets its
    own copy of it, unpickled again), and ('close', (k, summary)). The worker ends when every Tracker it started
    is closed (or at the end of its input).

    Replies, in order, each with the Tracker's k: ('row', k, step, row, cpu_seconds, wall_seconds) or
    ('error', k, failure) or ('skipped', k, step) for each frame; ('closed', k, summary) for a close;
    ('fatal', k, failure, what) if Tracker k cannot start (the worker ends after it) or its summary.json cannot
    be written. A failure is a StepFailure's fields as a dict: only builtin types cross the pipe (the worker
    runs as __main__). A byte on `stop_fd` (the stop pipe): the frames not yet started, of every Tracker, are
    answered ('skipped', k, step) and listed in summary.json (``steps_not_processed_at_stop``).

    ``worker_cpu_seconds`` (this process's CPU, imports included) goes into the summary of the last Tracker
    closed; the others record None and ``worker_process_shared``: the process is counted once.
    """
    stop = _StopPipe(stop_fd)
    try:
        _recv(inp)  # the process's options (none so far)
    except EOFError:
        return
    trackers: Dict[int, Tracker] = {}
    logs: Dict[int, _StepLog] = {}
    outs: Dict[int, Any] = {}
    last_frame = b""
    while True:
        try:
            kind, payload = _recv(inp)
        except EOFError:
            break
        if kind in ("frame", "again"):
            if kind == "frame":
                k, last_frame, scalars = payload
            else:
                k, scalars = payload
            frame = pickle.loads(last_frame)  # a fresh copy for each Tracker, as from a process of its own
            steps = logs[k]
            if stop.check():
                steps.skipped_at_stop.append(frame.step)
                _send(out, ("skipped", k, frame.step))
                continue
            if steps.stopped:
                steps.skipped.append(frame.step)
                _send(out, ("skipped", k, frame.step))
                continue
            c0, w0 = time.process_time(), time.perf_counter()
            try:
                res = trackers[k].step(frame, scalars=scalars)
            except Exception as exc:  # noqa: BLE001 - everything goes back to the simulation
                failure = _failure(frame.step, exc)
                steps.failures.append(failure)
                _send(out, ("error", k, failure.__dict__))
                continue
            _send(out, ("row", k, frame.step, _row(res), time.process_time() - c0, time.perf_counter() - w0))
        elif kind == "add":
            k, blob, options = payload
            try:
                config = pickle.loads(blob)
            except Exception as exc:  # e.g. a region class defined in the simulation's script (its __main__)
                _send(out, ("fatal", k, StepFailure(
                    None, f"{type(exc).__name__}: {exc} (the options could not be read in the worker process: "
                          "define regions and callables in an importable module, or run the tracker inline)",
                    traceback.format_exc()).__dict__, "start"))
                return
            try:
                trackers[k] = _new_tracker(config)
            except Exception as exc:  # e.g. the run folder cannot be created
                _send(out, ("fatal", k, _failure(None, exc).__dict__, "start"))
                return
            logs[k] = _StepLog(bool(options.get("stop_on_error", False)))
            outs[k] = config.out
        elif kind == "close":
            k, summary = payload
            summary = dict(summary or {})
            summary.update(logs[k].summary())
            tracker = trackers.pop(k)
            if trackers:  # another Tracker still runs here: its summary counts this process's CPU
                summary["worker_cpu_seconds"] = None
                summary["worker_process_shared"] = (f"one worker process with {sorted(str(outs[j]) for j in trackers)}"
                                                     ": its CPU is in the summary of the Tracker closed last")
            else:
                # this process's CPU time (imports included): what it took from the other core
                summary["worker_cpu_seconds"] = time.process_time()
                if len(outs) > 1:
                    summary["worker_process_shared"] = f"one worker process for {sorted(map(str, outs.values()))}"
            try:
                closed = tracker.close(summary)
            except Exception as exc:  # noqa: BLE001 - e.g. no room left for summary.json
                _send(out, ("fatal", k, _failure(None, exc).__dict__, "write summary.json"))
            else:
                _send(out, ("closed", k, closed))
            if not trackers:
                break


class _WorkerProcess:
    """One worker process (`serve`) and the two threads of the simulation's process that talk to it.

    Shared by the TrackerWorkers of one engine (`TrackerWorker(..., share=first)`): one start-up, and a frame
    handed to several of them is pickled and sent once (then 'again'). Replies are routed to each
    TrackerWorker's queue by its index, without it (the items `TrackerWorker._handle` reads).
    """

    def __init__(self, nice: int):
        env = dict(os.environ)
        pkg_parent = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        env["PYTHONPATH"] = pkg_parent + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        # start_new_session: a Ctrl-C at the terminal goes to the foreground process group, i.e. to the
        # simulation only, also while the worker is still starting (before it can ignore signals itself)
        stop_r, self.stop_w = os.pipe()  # a stop request is not queued behind the frames (see `request_stop`)
        self.stop_w: Optional[int]
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "reftri.sim.worker", str(int(nice)), str(stop_r)], stdin=subprocess.PIPE,
                stdout=subprocess.PIPE, env=env, start_new_session=True, pass_fds=(stop_r,),
            )
        except BaseException:
            os.close(self.stop_w)
            self.stop_w = None
            raise
        finally:
            os.close(stop_r)
        self.stop_sent = False
        self.queues: List["queue.Queue"] = []  # the replies of TrackerWorker k
        self.n_open = 0  # TrackerWorkers not closed yet
        self._n_close_sent = 0
        self._last_frame: Optional[Frame] = None  # the frame sent last (kept: `is` compares with a live object)
        self.threads_cpu = {"sender": 0.0, "reader": 0.0}  # CPU of the two threads in the simulation's process
        # a sender thread writes to the pipe, so that submit() returns at once even while the worker is
        # busy with the previous step and the pipe is full (the write releases the GIL)
        self.outgoing: "queue.Queue" = queue.Queue()
        self.send_error: Optional[BaseException] = None
        self.outgoing.put({})  # the process's options (none so far; each Tracker's come with its 'add')
        self._reader = threading.Thread(target=self._read_replies, daemon=True, name="reftri-worker-reader")
        self._sender = threading.Thread(target=self._send_loop, daemon=True, name="reftri-worker-sender")
        self._reader.start()
        self._sender.start()

    def add(self, config_pickle: bytes, stop_on_error: bool) -> "tuple[int, queue.Queue]":
        """Start one more Tracker in the process: its index and its reply queue."""
        k = len(self.queues)
        replies: "queue.Queue" = queue.Queue()
        self.queues.append(replies)
        self.n_open += 1
        self.outgoing.put(("add", (k, config_pickle, {"stop_on_error": bool(stop_on_error)})))
        return k, replies

    def _broadcast(self, item) -> None:
        for q in list(self.queues):
            q.put(item)

    def _send_loop(self) -> None:
        while True:
            item = self.outgoing.get()
            try:
                if isinstance(item, tuple) and item[0] == "frame":
                    k, frame, scalars = item[1]
                    if frame is self._last_frame:  # the same frame for another Tracker: not sent twice
                        item = ("again", (k, scalars))
                    else:
                        self._last_frame = frame
                        item = ("frame", (k, pickle.dumps(frame, protocol=pickle.HIGHEST_PROTOCOL), scalars))
                _send(self.proc.stdin, item)
            except (BrokenPipeError, OSError, ValueError) as exc:
                self.send_error = exc
                self._broadcast(("eof", None))
                return
            finally:
                self.threads_cpu["sender"] = time.thread_time()
            if isinstance(item, tuple) and item[0] == "close":
                self._n_close_sent += 1
                if self._n_close_sent >= len(self.queues):
                    return

    def _read_replies(self) -> None:
        try:
            while True:
                item = _recv(self.proc.stdout)
                self.threads_cpu["reader"] = time.thread_time()
                self.queues[item[1]].put((item[0],) + tuple(item[2:]))
        except (EOFError, OSError, ValueError):
            self._broadcast(("eof", None))
        except BaseException as exc:  # noqa: BLE001 - a reply that cannot be read: never leave submit waiting
            self._broadcast(("eof", f"{type(exc).__name__}: {exc}"))

    def request_stop(self) -> None:
        """A byte on the stop pipe: the worker finishes the step it is on and starts no other (of any Tracker)."""
        if self.stop_sent or self.stop_w is None:
            return
        self.stop_sent = True
        try:
            os.write(self.stop_w, b"s")
        except OSError:  # the worker is gone: close reports it
            pass
        try:
            os.setpriority(os.PRIO_PROCESS, self.proc.pid, os.getpriority(os.PRIO_PROCESS, 0))
        except (OSError, AttributeError):  # not permitted: it finishes at nice 19
            pass

    def release(self) -> None:
        """One TrackerWorker closed; after the last one, the process ends (its input closed) and is waited for."""
        self.n_open -= 1
        if self.n_open > 0:
            return
        self._sender.join(10)
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        self.close_stop_pipe()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()

    def close_stop_pipe(self) -> None:
        if self.stop_w is not None:
            os.close(self.stop_w)
            self.stop_w = None

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)
        self.close_stop_pipe()


class TrackerWorker:
    """Runs `Tracker(config)` in a worker process; `submit` frames, `close` at the end.

    `max_pending` bounds the frames in flight (back-pressure: `submit` waits when the worker is that far
    behind), so memory stays bounded on long runs. A wait that sees no step finish for `stall_timeout`
    seconds raises WorkerError (a stuck worker never hangs the simulation). The first time the waiting
    adds up to more than `slow_report_after` (seconds, and 1 % of the elapsed time), one message on stderr
    says how far behind the worker is, with its time per step against the time between hand-overs, and
    `slow_hint` (what to change); summary.json records the waiting (`engine_wait_seconds`, ...).

    `nice` (default 19, the lowest priority): when the simulation keeps every core busy (YADE -j2 on a
    2-core machine) the worker must not take a core from it: an OpenMP loop waits for its slowest thread,
    so a worker at normal priority that preempts one of YADE's threads stalls both.

    `stop_on_error`: after a failed step the worker processes no further frame (they are listed in
    summary.json); otherwise each failed step is reported and the later ones are processed.

    `stop_requested`: a callable; while it returns a true value (e.g. the signal's name), `submit` does not
    wait for room (a signal arrived: the simulation must get back to its loop to stop), and `close` stops
    the worker as `request_stop` does, recording the value as ``"interrupted"`` in summary.json.
    """

    def __init__(self, config: TrackerConfig, *, inline: bool = False, max_pending: int = 4, nice: int = 19,
                 stop_on_error: bool = False, stall_timeout: float = 600.0, slow_report_after: float = 1.0,
                 slow_hint: str = "fewer simplices per output step or fewer output steps",
                 name: str = "reftri", stop_requested: Optional[Callable[[], bool]] = None,
                 share: Optional["TrackerWorker"] = None):
        self.config = config
        self.inline = inline
        self.name = name
        self.last_row: Optional[Dict[str, Any]] = None
        self.n_submitted = 0
        self.n_done = 0  # frames answered (row, error or skipped)
        self.max_pending = max(1, int(max_pending))
        self.stall_timeout = float(stall_timeout)
        self.slow_report_after = float(slow_report_after)
        self.slow_hint = slow_hint
        self.stop_requested = stop_requested  # e.g. a signal arrived: do not keep the simulation waiting
        self.wait_seconds = 0.0  # time submit() spent waiting for the worker
        self.n_waits = 0  # submits that waited
        self.close_wait_seconds = 0.0
        self.slow_reported: Optional[str] = None  # the message, once printed
        self.startup_wait_seconds: Optional[float] = None  # waiting until the worker's first STARTUP_STEPS answers
        self._n_counted = 0  # steps counted by _count_step
        self.step_cpu = collections.deque(maxlen=50)  # worker CPU of the last processed steps
        self.step_wall = collections.deque(maxlen=50)
        self.steps_cpu_total = 0.0
        self.steps_wall_total = 0.0
        self.summary: Optional[Dict[str, Any]] = None  # what close() returned
        self._steps = _StepLog(stop_on_error)
        self._unreported: List[StepFailure] = []
        self._fatal: Optional[StepFailure] = None
        self._fatal_what = ""
        self._submit_times = collections.deque(maxlen=11)  # the last hand-overs (the gaps between them)
        self._first_submit: Optional[float] = None
        self._closed = False
        if config.out is not None:  # a folder holding an earlier run is refused here, in the caller
            prepare_run_folder(Path(config.out), config.name, overwrite=config.overwrite)
        if inline:
            self._tracker = _new_tracker(config)
            return
        try:
            blob = pickle.dumps(config, protocol=pickle.HIGHEST_PROTOCOL)
        except Exception as exc:
            raise ValueError(f"the tracker options cannot be sent to a worker process ({exc}); use picklable "
                             "regions (Box, Polygon, ParticlePolygon, module-level functions) or run inline") from exc
        if share is not None:
            if share.inline or share._closed:
                raise ValueError("share: an open TrackerWorker with a worker process")
            self._link = share._link
        else:
            self._link = _WorkerProcess(nice)
        self._k, self._replies = self._link.add(blob, stop_on_error)

    @property
    def _proc(self) -> subprocess.Popen:
        return self._link.proc

    @property
    def threads_cpu(self) -> Dict[str, float]:
        """CPU of the two threads in the simulation's process (of the process, when shared)."""
        return self._link.threads_cpu

    @property
    def stop_sent(self) -> bool:
        return False if self.inline else self._link.stop_sent

    @property
    def tracker(self) -> Optional[Tracker]:
        """The Tracker itself when inline (None when it lives in the worker process)."""
        return self._tracker if self.inline else None

    @property
    def in_flight(self) -> int:
        return self.n_submitted - self.n_done

    @property
    def failures(self) -> List[StepFailure]:
        """Every failed step so far (reported or not)."""
        return list(self._steps.failures)

    # ------------------------------------------------------------------ replies
    def _ended(self) -> WorkerError:
        code = self._proc.poll()
        if code is None:
            try:
                code = self._proc.wait(2)
            except subprocess.TimeoutExpired:
                code = "still running"
        return WorkerError(f"the reftri worker process ended unexpectedly (exit code {code})")

    def _handle(self, item) -> Optional[Dict[str, Any]]:
        kind = item[0]
        if kind == "row":
            _, _step, row, cpu, wall = item
            self.n_done += 1
            self._count_step(cpu, wall)
            if row is not None:
                self.last_row = row
        elif kind == "error":  # a frame failed
            self.n_done += 1
            failure = StepFailure(**item[1])
            self._steps.failures.append(failure)
            self._unreported.append(failure)
        elif kind == "fatal":  # the Tracker could not start, or summary.json could not be written
            self._fatal = StepFailure(**item[1])
            self._fatal_what = item[2]
            if item[2] == "start":
                self._unreported.append(self._fatal)
        elif kind == "skipped":
            self.n_done += 1
            self._steps.skipped.append(item[1])
        elif kind == "eof":
            if self._fatal is not None:
                raise WorkerError(f"the reftri worker could not {self._fatal_what}: {self._fatal.error}",
                                  [self._fatal])
            if item[1]:
                raise WorkerError(f"a reply of the reftri worker could not be read: {item[1]}")
            raise self._ended()
        elif kind == "closed":
            return item[1]
        return None

    def _count_step(self, cpu: float, wall: float) -> None:
        self._n_counted += 1
        if self._n_counted == STARTUP_STEPS:
            self.startup_wait_seconds = self.wait_seconds
        self.step_cpu.append(cpu)
        self.step_wall.append(wall)
        self.steps_cpu_total += cpu
        self.steps_wall_total += wall

    def _drain(self) -> None:
        while True:
            try:
                item = self._replies.get_nowait()
            except queue.Empty:
                return
            self._handle(item)

    def _raise_unreported(self) -> None:
        if self._unreported:
            failures, self._unreported = self._unreported, []
            raise WorkerError.of(failures)

    def _wait_for_reply(self, why: str, timeout: Optional[float] = None) -> None:
        """Block until the worker answers (a step done, failed or skipped); bounded by stall_timeout."""
        timeout = self.stall_timeout if timeout is None else max(1e-3, timeout)
        try:
            item = self._replies.get(timeout=timeout)
        except queue.Empty:
            raise WorkerError(
                f"the reftri worker finished no step in {timeout:.0f} s ({why}; {self.in_flight} "
                f"frame(s) in flight): it is stuck or far too slow") from None
        self._handle(item)

    def _wait_for_room(self, t0: float) -> None:
        """Wait until fewer than max_pending frames are in flight: in short slices, so that a stop request (a
        signal: `stop_requested`) ends the wait at once (the frame is then queued beyond the limit)."""
        deadline = t0 + self.stall_timeout
        while self.in_flight >= self.max_pending:
            if self.stop_requested is not None and self.stop_requested():
                return
            left = deadline - time.perf_counter()
            if left <= 0:
                raise WorkerError(
                    f"the reftri worker finished no step in {self.stall_timeout:.0f} s (waiting to hand a frame "
                    f"over; {self.in_flight} frame(s) in flight): it is stuck or far too slow")
            try:
                item = self._replies.get(timeout=min(0.2, left))
            except queue.Empty:
                continue
            self._handle(item)
            deadline = time.perf_counter() + self.stall_timeout  # a step finished: the worker is alive

    # ------------------------------------------------------------------ the simulation's side
    def submit(self, frame: Frame, scalars: Optional[Mapping[str, Any]] = None) -> None:
        """Hand one output step over; raises WorkerError for steps that failed since the last call.

        The frame is queued before the error is raised: it is processed (unless `stop_on_error` and a step
        failed), so an error never costs the next step.
        """
        if self._closed:
            raise RuntimeError("worker is closed")
        now = time.perf_counter()
        self._submit_times.append(now - self.wait_seconds)  # the simulation's own clock (waits taken out)
        if self._first_submit is None:
            self._first_submit = now
        if self.inline:
            self.n_submitted += 1
            self._submit_inline(frame, scalars)
            return
        self._drain()
        if self._link.send_error is not None:
            raise self._ended()
        waited = False
        if self.in_flight >= self.max_pending:  # back-pressure: at most max_pending frames ahead of the worker
            t0 = time.perf_counter()
            self.n_waits += 1
            waited = True
            try:
                self._wait_for_room(t0)
            finally:  # also when a signal's exception ends the wait: the frame is then not handed over
                self.wait_seconds += time.perf_counter() - t0
        # counted only now: a wait ended by an exception (a signal) leaves no frame counted but never sent
        self.n_submitted += 1
        self._link.outgoing.put(("frame", (self._k, frame, dict(scalars) if scalars else None)))
        if waited:
            self._report_if_slow()
        self._raise_unreported()

    def _submit_inline(self, frame: Frame, scalars: Optional[Mapping[str, Any]]) -> None:
        self.n_done += 1
        if self._steps.stopped:
            self._steps.skipped.append(frame.step)
            return
        c0, w0 = time.process_time(), time.perf_counter()
        try:
            res = self._tracker.step(frame, scalars=scalars)
        except Exception as exc:  # noqa: BLE001
            failure = _failure(frame.step, exc)
            self._steps.failures.append(failure)
            raise WorkerError.of([failure]) from exc
        self._count_step(time.process_time() - c0, time.perf_counter() - w0)
        row = _row(res)
        if row is not None:
            self.last_row = row

    def _report_if_slow(self) -> None:
        if self.slow_reported is not None or self.n_submitted < 3 or self.startup_wait_seconds is None:
            return  # (still starting up)
        elapsed = time.perf_counter() - self._first_submit
        if self.wait_seconds - self.startup_wait_seconds < max(self.slow_report_after, 0.01 * elapsed):
            return
        self.slow_reported = self.slow_message()
        print(self.slow_reported, file=sys.stderr, flush=True)

    def slow_message(self) -> str:
        """How far behind the worker is, in numbers, and what to change."""
        # the steps after the start-up (while they are still among the last ones kept)
        skip = max(0, STARTUP_STEPS - (self._n_counted - len(self.step_cpu)))
        cpus = list(self.step_cpu)[skip:] or list(self.step_cpu)
        walls = list(self.step_wall)[skip:] or list(self.step_wall)
        cpu = statistics.median(cpus[-10:]) if cpus else float("nan")
        wall = statistics.median(walls[-10:]) if walls else float("nan")
        startup = self.startup_wait_seconds or 0.0
        t = list(self._submit_times)
        gap = statistics.median(b - a for a, b in zip(t[:-1], t[1:])) if len(t) > 1 else float("nan")
        elapsed = time.perf_counter() - self._first_submit if t else 0.0
        return (f"{self.name}: the worker cannot keep up: it needs {1e3 * cpu:.0f} ms of CPU per output step "
                f"({1e3 * wall:.0f} ms wall), one is handed over every {1e3 * gap:.0f} ms of simulation; the "
                f"simulation has waited {self.wait_seconds:.1f} s of {elapsed:.1f} s so far"
                + (f" ({startup:.1f} s of it while the worker started)" if startup >= 0.05 else "")
                + f" (at most {self.max_pending} steps in flight; nothing is dropped, it waits). The worker runs at "
                f"nice 19 and gets CPU when a core is idle or the simulation waits. To change: {self.slow_hint}. "
                "(Reported once; summary.json records the waiting.)")

    def load_summary(self) -> Dict[str, Any]:
        """The hand-over's figures for summary.json."""
        out = {"engine_wait_seconds": self.wait_seconds, "engine_waits": self.n_waits,
               "engine_startup_wait_seconds": self.startup_wait_seconds or 0.0,
               "engine_close_wait_seconds": self.close_wait_seconds, "max_in_flight": self.max_pending,
               "worker_steps_cpu_seconds": self.steps_cpu_total, "worker_steps_wall_seconds": self.steps_wall_total}
        if self.step_cpu:
            out["worker_step_cpu_median_seconds"] = statistics.median(self.step_cpu)
        if not self.inline:
            out["engine_threads_cpu_seconds"] = dict(self.threads_cpu)
            out["worker_pid"] = self._proc.pid
        if self.slow_reported:
            out["worker_behind"] = self.slow_reported
        return out

    def request_stop(self) -> None:
        """Tell the worker to finish the step it is on and start no other (a signal arrived).

        The request goes through a pipe of its own, so it overtakes the queued frames; they are answered as
        not processed and listed in summary.json (``steps_not_processed_at_stop``) at `close`. The worker,
        at nice 19 so far, gets this process's priority back where the system allows it (root, or
        RLIMIT_NICE), so that finishing its step does not wait behind other processes. Idempotent.
        """
        if not self.inline:
            self._link.request_stop()

    def flush(self, timeout: Optional[float] = None) -> None:
        """Wait until the worker has answered every frame handed over so far (not timed as waiting).

        Raises WorkerError for steps that failed since the last `submit`.
        """
        if not self.inline and not self._closed:
            self._drain()
            deadline = time.perf_counter() + (self.stall_timeout if timeout is None else timeout)
            while self.in_flight > 0:
                self._wait_for_reply("flush", min(self.stall_timeout, deadline - time.perf_counter()))
        self._raise_unreported()

    def close(self, summary: Optional[Mapping[str, Any]] = None, timeout: float = 600.0,
              stop: Optional[bool] = None) -> Dict[str, Any]:
        """Finish the queued steps, write summary.json, and return the summary.

        `stop` (default: True when `summary` holds "interrupted", i.e. a signal stopped the run): the worker
        finishes the step it is on and processes none of the queued ones (`request_stop`). A stop requested
        while this waits for the queued steps (`stop_requested` turns true: a signal during the close) does
        the same, and summary.json records ``"interrupted"``.

        Raises WorkerError if steps failed that no `submit` has reported yet, or if summary.json could not be
        written; summary.json (when it could be written) lists every failed step either way.
        """
        if self._closed:
            raise RuntimeError("worker is closed")
        self._closed = True
        summary = dict(summary or {})
        if stop is None:
            stop = "interrupted" in summary
        if self.inline:
            summary.update(self._steps.summary())
            summary.update(self.load_summary())
            try:
                self.summary = self._tracker.close(summary)
            except Exception as exc:  # noqa: BLE001 - e.g. no room left for summary.json
                raise WorkerError(f"writing summary.json failed: {type(exc).__name__}: {exc}",
                                  [_failure(None, exc)]) from exc
            return self.summary
        try:
            t0 = time.perf_counter()
            deadline = t0 + timeout
            if stop:
                self.request_stop()
            last = t0
            while self.in_flight > 0 and not self.stop_sent:  # the worker finishes what it has (timed)
                why = self.stop_requested() if self.stop_requested is not None else None
                if why:  # a signal while closing: the steps not started yet are not processed
                    summary.setdefault("interrupted", why if isinstance(why, str) else "stop requested")
                    self.request_stop()
                    break
                if time.perf_counter() - last > self.stall_timeout:
                    raise WorkerError(f"the reftri worker finished no step in {self.stall_timeout:.0f} s "
                                      f"(finishing the queued steps at close; {self.in_flight} frame(s) in "
                                      "flight): it is stuck or far too slow")
                if time.perf_counter() > deadline:
                    raise WorkerError(f"the reftri worker did not finish within {timeout} s")
                try:
                    item = self._replies.get(timeout=0.2)
                except queue.Empty:
                    continue
                self._handle(item)
                last = time.perf_counter()
            self.close_wait_seconds = time.perf_counter() - t0
            summary.update(self.load_summary())
            self._link.outgoing.put(("close", (self._k, summary)))
            while True:
                try:
                    item = self._replies.get(timeout=max(1e-3, deadline - time.perf_counter()))
                except queue.Empty:
                    raise WorkerError(f"the reftri worker did not finish within {timeout} s") from None
                if item[0] == "fatal" and item[2] != "start":
                    failure = StepFailure(**item[1])
                    raise WorkerError(f"writing summary.json failed: {failure.error}", [failure])
                out = self._handle(item)
                if item[0] == "closed":
                    self.summary = out
                    self._raise_unreported()
                    return out
        finally:
            self._link.release()

    def abort(self) -> None:
        """Stop the worker without waiting (files written so far stay valid)."""
        self._closed = True
        if not self.inline:
            self._link.kill()


def main(argv: List[str]) -> None:
    """The worker process's entry point (`python -m reftri.sim.worker NICE [STOP_FD]`)."""
    from reftri.sim.signals import ignore_in_worker

    ignore_in_worker()  # the simulation handles SIGINT/SIGTERM and then closes the worker (see the docstring)
    if len(argv) > 1 and int(argv[1]):
        os.nice(int(argv[1]))
    try:
        serve(sys.stdin.buffer, sys.stdout.buffer, int(argv[2]) if len(argv) > 2 else None)
    except BrokenPipeError:  # the simulation is gone (killed): nothing to report to
        pass


if __name__ == "__main__":
    from reftri.sim import worker as _module  # this file again, as reftri.sim.worker (not __main__)

    _module.main(sys.argv)
