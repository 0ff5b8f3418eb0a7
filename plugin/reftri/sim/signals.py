"""Ctrl-C and SIGTERM (a batch scheduler's time limit) end a command cleanly.

Inside `stop_on_signals()`, SIGINT and SIGTERM raise `Interrupted` in the main thread at the next Python
instruction, once; a second signal while the command is shutting down is ignored, so that summary.json is
still written. The command catches `Interrupted`, closes its Tracker (the files written so far stay valid,
summary.json records ``"interrupted": "SIGTERM"``), prints one line and exits with `Interrupted.exit_status`
(128 + the signal number: 130 for SIGINT, 143 for SIGTERM, as a shell reports it).

`stop_on_signals()` yields a `SignalState`: `state.deferred()` is a block where a signal is only recorded (no
exception), for a command that is closing anyway and only needs to know (`state()` is the signal's name, or
None): `reftri liggghts` closes its worker so, telling it to stop after its current step on a signal.

The worker process ignores both signals (`ignore_in_worker`): it finishes the file it is writing and stops when
its parent tells it to, or when its input ends.
"""
from __future__ import annotations

import contextlib
import signal
import threading
from typing import Iterator, Optional


class Interrupted(Exception):
    """A command was stopped by a signal."""

    def __init__(self, signum: int):
        self.signum = int(signum)
        super().__init__(f"stopped by {self.name}")

    @property
    def name(self) -> str:
        try:
            return signal.Signals(self.signum).name
        except ValueError:
            return f"signal {self.signum}"

    @property
    def exit_status(self) -> int:
        return 128 + self.signum


class SignalState:
    """The first SIGINT/SIGTERM seen inside `stop_on_signals`; calling it gives its name (None: none yet)."""

    def __init__(self) -> None:
        self.signum: Optional[int] = None
        self.raising = True

    def __call__(self) -> Optional[str]:
        return None if self.signum is None else Interrupted(self.signum).name

    @property
    def exit_status(self) -> Optional[int]:
        return None if self.signum is None else 128 + self.signum

    @contextlib.contextmanager
    def deferred(self) -> Iterator["SignalState"]:
        """A signal inside this block is recorded, not raised (the caller looks at the state after it)."""
        old, self.raising = self.raising, False
        try:
            yield self
        finally:
            self.raising = old

    def handler(self, signum: int, _frame) -> None:
        if self.signum is not None:  # already shutting down: let it finish writing
            return
        self.signum = signum
        if self.raising:
            raise Interrupted(signum)


@contextlib.contextmanager
def stop_on_signals(*signums: int) -> Iterator[SignalState]:
    """SIGINT and SIGTERM (or `signums`) raise `Interrupted` inside the block (once: a second signal is ignored;
    inside `state.deferred()` none is raised); the old handlers come back after.

    Outside the main thread (where Python cannot install handlers) the block runs unchanged.
    """
    state = SignalState()
    if threading.current_thread() is not threading.main_thread():
        yield state
        return
    signums = signums or (signal.SIGINT, signal.SIGTERM)
    old = {s: signal.signal(s, state.handler) for s in signums}
    try:
        yield state
    finally:
        for s, h in old.items():
            signal.signal(s, h)


@contextlib.contextmanager
def ignored(*signums: int) -> Iterator[None]:
    """SIGINT and SIGTERM ignored inside the block (a command's last writes: summary.json), restored after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {s: signal.signal(s, signal.SIG_IGN) for s in signums or (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def ignore_after_first(*signums: int) -> None:
    """Ignore further SIGINT/SIGTERM while an interrupted command writes its summary."""
    for s in signums or (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, signal.SIG_IGN)


def ignore_in_worker() -> None:
    """In the worker process: SIGINT and SIGTERM are the parent's to handle; the parent closes the worker."""
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, signal.SIG_IGN)
