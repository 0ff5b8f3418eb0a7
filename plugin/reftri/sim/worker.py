"""A `Tracker` in a worker process: the simulation hands over a Frame and goes on.

The simulator adapters (YADE engine, LIGGGHTS hook) only read the state and send
the Frame (a few hundred kB for 3,000 particles) through a pipe; sampling,
kinematics, statistics and file writing run on the other core. On the 2-core
machines this project targets, that keeps the engine's cost on the simulation's
wall time to the state reading. `inline=True` runs the same Tracker in the
calling process (for debugging and for the tests that compare both).

Errors in the worker are sent back and raised by the next `submit` or by
`close`; files already written stay complete (every output file is replaced
atomically by the Tracker's writers).
"""
from __future__ import annotations

import os
from pathlib import Path
import pickle
import queue
import struct
import subprocess
import sys
import threading
import time
import traceback
from typing import Any, BinaryIO, Dict, Mapping, Optional

from reftri.core.frame import Frame
from reftri.core.tracker import Tracker, TrackerConfig
from reftri.io.schema import stats_row
from reftri.io.sinks import prepare_run_folder, run_folder_sinks

# The worker is a plain `python -m reftri.sim.worker` subprocess talking length-prefixed pickles over its
# stdin/stdout, not multiprocessing: multiprocessing's spawn re-imports the parent's __main__ file in the
# child, which inside YADE is /usr/bin/yade itself.


class WorkerError(RuntimeError):
    """An exception raised by the Tracker in the worker process (its traceback is in the message)."""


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


def serve(inp: BinaryIO, out: BinaryIO) -> None:
    """The worker loop: a TrackerConfig first, then ('frame', (frame, scalars)) items, then ('close', summary)."""
    config = _recv(inp)
    try:
        tracker = Tracker(config, sinks=run_folder_sinks(config, prepared=True))
    except BaseException as exc:  # noqa: BLE001
        _send(out, ("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"))
        return
    while True:
        try:
            kind, payload = _recv(inp)
        except EOFError:
            break
        try:
            if kind == "frame":
                frame, scalars = payload
                res = tracker.step(frame, scalars=scalars)
                _send(out, ("row", None if res is None else stats_row(res)))
            elif kind == "close":
                summary = dict(payload or {})
                # this process's CPU time (imports included): what it took from the other core
                summary["worker_cpu_seconds"] = time.process_time()
                _send(out, ("closed", tracker.close(summary)))
                break
        except BaseException as exc:  # noqa: BLE001 - everything goes back to the simulation
            _send(out, ("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"))
            if kind == "close":
                break


class TrackerWorker:
    """Runs `Tracker(config)` in a worker process; `submit` frames, `close` at the end.

    `max_pending` bounds the frames in flight (back-pressure: `submit` waits
    when the worker is that far behind), so memory stays bounded on long runs.

    `nice` (default 19, the lowest priority): when the simulation keeps every core
    busy (YADE -j2 on a 2-core machine) the worker must not take a core from it:
    an OpenMP loop waits for its slowest thread, so a worker at normal priority
    that preempts one of YADE's threads stalls both. Measured on the default scene
    at 3,000 triangles: see benchmarks/yade_overhead.py and the README.
    """

    def __init__(self, config: TrackerConfig, *, inline: bool = False, max_pending: int = 4, nice: int = 19):
        self.config = config
        self.inline = inline
        self.last_row: Optional[Dict[str, Any]] = None
        self.n_submitted = 0
        self.n_done = 0
        self.max_pending = max(1, int(max_pending))
        self._closed = False
        if config.out is not None:  # a folder holding an earlier run is refused here, in the caller
            prepare_run_folder(Path(config.out), config.name, overwrite=config.overwrite)
        if inline:
            self._tracker = Tracker(config, sinks=run_folder_sinks(config, prepared=True))
            return
        try:
            pickle.dumps(config)
        except Exception as exc:
            raise ValueError(f"the tracker options cannot be sent to a worker process ({exc}); use picklable "
                             "regions (Box, Polygon, ParticlePolygon, module-level functions) or run inline") from exc
        env = dict(os.environ)
        pkg_parent = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        env["PYTHONPATH"] = pkg_parent + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "reftri.sim.worker", str(int(nice))], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            env=env,
        )
        self._replies: "queue.Queue" = queue.Queue()
        self._reader = threading.Thread(target=self._read_replies, daemon=True, name="reftri-worker-reader")
        self._reader.start()
        # a sender thread writes to the pipe, so that submit() returns at once even while the worker is
        # busy with the previous step and the pipe is full (the write releases the GIL)
        self._outgoing: "queue.Queue" = queue.Queue(maxsize=self.max_pending)
        self._send_error: Optional[BaseException] = None
        self._sender = threading.Thread(target=self._send_loop, daemon=True, name="reftri-worker-sender")
        self._sender.start()
        self._outgoing.put(config)

    def _send_loop(self) -> None:
        while True:
            item = self._outgoing.get()
            try:
                _send(self._proc.stdin, item)
            except (BrokenPipeError, OSError, ValueError) as exc:
                self._send_error = exc
                return
            if isinstance(item, tuple) and item[0] == "close":
                return

    def _read_replies(self) -> None:
        try:
            while True:
                self._replies.put(_recv(self._proc.stdout))
        except (EOFError, OSError, ValueError):
            self._replies.put(("eof", None))

    @property
    def tracker(self) -> Optional[Tracker]:
        """The Tracker itself when inline (None when it lives in the worker process)."""
        return self._tracker if self.inline else None

    def _handle(self, kind: str, payload: Any) -> Optional[Dict[str, Any]]:
        if kind == "error":
            raise WorkerError(payload)
        if kind == "eof":
            code = self._proc.poll()
            raise WorkerError(f"the reftri worker process ended unexpectedly (exit code {code})")
        if kind == "row":
            self.n_done += 1
            if payload is not None:
                self.last_row = payload
        return payload if kind == "closed" else None

    def _drain(self) -> None:
        while True:
            try:
                self._handle(*self._replies.get_nowait())
            except queue.Empty:
                return

    def submit(self, frame: Frame, scalars: Optional[Mapping[str, Any]] = None) -> None:
        """Hand one output step over; raises WorkerError if an earlier step failed."""
        if self._closed:
            raise RuntimeError("worker is closed")
        self.n_submitted += 1
        if self.inline:
            res = self._tracker.step(frame, scalars=scalars)
            self.n_done += 1
            if res is not None:
                self.last_row = stats_row(res)
            return
        self._drain()
        if self._send_error is not None:
            self._drain()
            raise WorkerError(f"the reftri worker process ended unexpectedly (exit code {self._proc.poll()})")
        while self.n_submitted - 1 - self.n_done >= 2 * self.max_pending:  # back-pressure
            self._handle(*self._replies.get())
        self._outgoing.put(("frame", (frame, dict(scalars) if scalars else None)))

    def close(self, summary: Optional[Mapping[str, Any]] = None, timeout: float = 600.0) -> Dict[str, Any]:
        """Finish the queued steps, write summary.json, and return the summary."""
        if self._closed:
            raise RuntimeError("worker is closed")
        self._closed = True
        if self.inline:
            return self._tracker.close(summary)
        try:
            self._outgoing.put(("close", dict(summary) if summary else None))
            while True:
                try:
                    item = self._replies.get(timeout=timeout)
                except queue.Empty:
                    raise WorkerError(f"the reftri worker did not finish within {timeout} s")
                out = self._handle(*item)
                if item[0] == "closed":
                    return out
        finally:
            self._sender.join(10)
            try:
                self._proc.stdin.close()
            except OSError:
                pass
            try:
                self._proc.wait(10)
            except subprocess.TimeoutExpired:
                self._proc.kill()

    def abort(self) -> None:
        """Stop the worker without waiting (files written so far stay valid)."""
        self._closed = True
        if not self.inline and self._proc.poll() is None:
            self._proc.kill()
            self._proc.wait(5)


if __name__ == "__main__":
    if len(sys.argv) > 1 and int(sys.argv[1]):
        os.nice(int(sys.argv[1]))
    serve(sys.stdin.buffer, sys.stdout.buffer)
