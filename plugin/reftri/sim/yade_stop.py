"""How a YADE run with the reftri engine ends on Ctrl-C, SIGTERM, or a script that forgets `close()`.

Facts measured on Debian's YADE 2023.02a (`yade -n -x script.py`):

- Python's default SIGINT handler raises KeyboardInterrupt only when the main thread runs Python again:
  inside `O.run(N, True)` it waits in C++ until the N iterations are done (a run of 2e6 iterations went on
  for 36 s after the Ctrl-C, then the script ended with a traceback and exit status 1). SIGTERM kills YADE
  at once (status 143), with no summary.
- `O.pause()` called from another Python thread stops the simulation loop within an iteration, and
  `O.run(N, True)` then returns in the main thread, where a pending Python signal handler runs next.
- An exception raised by a PyRunner (without `O.pause()`) stops the loop, and `O.run(N, True)` re-raises it
  as `RuntimeError: PyRunner error ...`; `yade -x` then prints it and exits with status 1.
- `yade -x` re-raises `SystemExit` from the script, so `SystemExit(130)` is the exit status.

So, in a non-interactive YADE (`-x`) whose SIGINT/SIGTERM handlers are still Python's defaults (a handler
the script installed, or a signal ignored as `nohup` does, is left alone), `install` sets handlers that,
on the first signal, pause YADE, close every open engine (summary.json gets ``"interrupted": "SIGINT"``
and the iteration), print one line and raise ``SystemExit(128 + signum)``: exit status 130 or 143. A
wake-up pipe (`signal.set_wakeup_fd`) read by a small thread pauses YADE at once even while the main
thread waits in `O.run(N, True)`. A second signal while the engines close is ignored. If the signal
arrives while the script is inside `reftri.yade.close()`, that close finishes first.

`atexit`: an engine still open when the script ends (no `reftri.yade.close()`) is closed then, so that
summary.json is written anyway.
"""
from __future__ import annotations

import atexit
import os
import signal
import sys
import threading
from typing import Any, Callable, Dict, List, Optional

#: close every open engine with this summary; returns one line per engine (what was written where)
CloseAll = Callable[[Dict[str, Any]], List[str]]

_state: Dict[str, Any] = {"installed": False, "close_all": None, "signum": None, "closing": 0,
                          "atexit": False, "wakeup": None}
_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _omega():
    from yade import O  # noqa: F401  (only inside YADE)

    return O


def _pause_yade() -> Optional[int]:
    """Pause the simulation loop and wait for it to stop; the current iteration, or None outside YADE."""
    try:
        O = _omega()
    except ImportError:
        return None
    try:
        if O.running:
            O.pause()
            O.wait()
    except Exception:  # noqa: BLE001 - a stored engine error re-raised by wait(): the loop is stopped anyway
        pass
    return int(O.iter)


def stop_requested() -> Optional[str]:
    """The signal's name once a handled signal arrived, else None (the engines then hand frames over without
    waiting, and a worker being closed stops after its current step)."""
    if _state["signum"] is not None:
        return signal_name(_state["signum"])
    return _state.get("requested") or None


def signal_name(signum: int) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


def _on_signal(signum: int, _frame) -> None:
    if _state["signum"] is not None:  # already stopping: let the engines finish writing
        return
    _state["signum"] = signum
    if _state["closing"]:  # inside reftri.yade.close(): it finishes, then `after_close` exits
        return
    stop(signum)


def stop(signum: int) -> None:
    """Pause YADE, close the engines with the interruption recorded, print one line, exit 128 + signum."""
    name = signal_name(signum)
    iteration = _pause_yade()
    lines: List[str] = []
    close_all = _state["close_all"]
    if close_all is not None:
        _state["closing"] += 1
        try:
            lines = close_all({"interrupted": name, "interrupted_at_iteration": iteration})
        finally:
            _state["closing"] -= 1
    where = "" if iteration is None else f" at iteration {iteration}"
    done = "; ".join(lines) if lines else "no open reftri engine"
    print(f"reftri: stopped by {name}{where}; {done}; exit status {128 + signum}", file=sys.stderr, flush=True)
    raise SystemExit(128 + signum)


class closing:
    """Context for `reftri.yade.close()`: a signal during it waits until the summary is written."""

    def __enter__(self):
        _state["closing"] += 1
        return self

    def __exit__(self, *exc) -> None:
        _state["closing"] -= 1
        signum = _state["signum"]
        if signum is not None and not _state["closing"] and exc[0] is None:
            print(f"reftri: stopped by {signal_name(signum)} while writing the summary (written)",
                  file=sys.stderr, flush=True)
            raise SystemExit(128 + signum)


def _noninteractive_yade() -> bool:
    try:
        import yade.runtime

        return bool(yade.runtime.opts.exitAfter)
    except (ImportError, AttributeError):
        return False


def _pause_on_wakeup(fd: int) -> None:
    """The wake-up pipe's reader: a signal byte pauses YADE, so that O.run(N, True) returns to Python."""
    while True:
        try:
            data = os.read(fd, 64)
        except OSError:
            return
        if not data:
            return
        got = [b for b in data if b in _SIGNALS]
        if got:
            _state["requested"] = signal_name(got[0])  # an engine waiting for its worker stops waiting
            try:
                O = _omega()
                if O.running:
                    O.pause()
            except Exception:  # noqa: BLE001
                pass


def install(close_all: CloseAll) -> List[str]:
    """Once per process, in YADE's main thread: the signal handlers above and the close at exit.

    Returns the names of the signals handled (empty in an interactive YADE, outside the main thread, or
    where the script already handles or ignores them).
    """
    _state["close_all"] = close_all
    if not _state["atexit"]:
        atexit.register(_close_at_exit)
        _state["atexit"] = True
    if _state["installed"] or threading.current_thread() is not threading.main_thread():
        return list(_state.get("handled", []))
    _state["installed"] = True
    handled: List[str] = []
    if not _noninteractive_yade():  # an interactive session: Ctrl-C belongs to the shell
        _state["handled"] = handled
        return handled
    for s in _SIGNALS:
        if signal.getsignal(s) in (signal.default_int_handler, signal.SIG_DFL):
            signal.signal(s, _on_signal)
            handled.append(signal_name(s))
    _state["handled"] = handled
    if handled:
        r, w = os.pipe()
        os.set_blocking(w, False)
        try:
            old = signal.set_wakeup_fd(w, warn_on_full_buffer=False)
        except ValueError:
            old = None
        if old != -1:  # someone else's wake-up fd (or none possible): keep theirs, handlers still work
            if old is not None:
                signal.set_wakeup_fd(old)
            os.close(r)
            os.close(w)
        else:
            _state["wakeup"] = (r, w)
            threading.Thread(target=_pause_on_wakeup, args=(r,), daemon=True, name="reftri-signal-wakeup").start()
    return handled


def _close_at_exit() -> None:
    close_all = _state["close_all"]
    if close_all is None:
        return
    _pause_yade()
    lines = close_all({"closed_at_exit": "the script ended without reftri.yade.close()"})
    if lines:
        print("reftri: the script ended without reftri.yade.close(); closed at exit: " + "; ".join(lines),
              file=sys.stderr, flush=True)
