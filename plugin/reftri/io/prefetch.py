"""Read ahead: the next frame is read and parsed in a thread while the caller works on the current one.

`prefetch(frames, depth=1)` runs the iterator `frames` in a background thread, at most `depth` items ahead,
and yields its items in order; an exception raised by the iterator is re-raised in the caller at the same
place in the sequence. The parse kernel (`reftri.io.fastparse`) and file reads release the GIL, and most of
the numpy work of building a Frame does too, so on a machine with a spare core the reading costs the caller
little wall time (benchmarks/dump_parse.py measures it). Memory: the current frame, `depth` ready frames and
the one being parsed.
"""
from __future__ import annotations

import queue
import threading
from typing import Iterable, Iterator, TypeVar

T = TypeVar("T")

_DONE = object()


class _Failure:
    def __init__(self, exc: BaseException):
        self.exc = exc


def prefetch(items: Iterable[T], depth: int = 1) -> Iterator[T]:
    """Items of `items`, produced `depth` ahead in a daemon thread (depth 0: no thread)."""
    if depth <= 0:
        yield from items
        return
    q: "queue.Queue[object]" = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(obj: object) -> bool:
        while not stop.is_set():
            try:
                q.put(obj, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def work() -> None:
        try:
            for item in items:
                if not put(item):
                    return
        except BaseException as exc:  # handed to the consumer, raised there
            put(_Failure(exc))
            return
        put(_DONE)

    thread = threading.Thread(target=work, name="reftri-prefetch", daemon=True)
    thread.start()
    try:
        while True:
            obj = q.get()
            if obj is _DONE:
                return
            if isinstance(obj, _Failure):
                raise obj.exc
            yield obj  # type: ignore[misc]
    finally:
        stop.set()
        close = getattr(items, "close", None)
        thread.join(timeout=5.0)
        if close is not None and not thread.is_alive():
            close()
