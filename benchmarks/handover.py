"""What handing a frame to the worker and writing stats.csv cost, per output step. A benchmark: it prints CPU times.

On the frames `benchmarks/worker_step.py --capture DIR` saved (the YADE engine's hand-overs in the shipped scenes):

- the frame through a pipe as `reftri.sim.worker` sends it (length-prefixed pickle, protocol 5): the sending
  thread's CPU (pickle + write; in YADE's process, on the engine's sender thread) and the receiving thread's
  (read + unpickle; in the worker), each by time.thread_time; for the 2D scene's two trackers, two processes
  (the frame pickled and sent twice) against one shared process (sent once, then an 'again' message, and
  unpickled once per tracker from the bytes kept);
- the reply (the step's stats row) back the same way;
- stats.csv over a run of N output steps (the scene's row, N times): each row appended as one line
  (`reftri.io.vtu.CsvTable` now) against the whole table rewritten atomically at every step (before).

    .venv/bin/python benchmarks/handover.py DIR [--steps 100] [--repeat 5]

CPU medians over the captured frames (and repeats); the machine this runs on is shared, so compare the columns of
one run, not runs.
"""
from __future__ import annotations

import argparse
import glob
import os
import pickle
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Callable, List, Tuple

from reftri.io.vtu import CsvTable, atomic_write_bytes
from reftri.sim.worker import _recv, _send


def through_pipe(messages: List[Any], repeat: int) -> Tuple[float, float]:
    """Median CPU (s) per message of the sending and of the receiving thread (`_send` / `_recv`)."""
    send_cpu: List[float] = []
    recv_cpu: List[float] = []
    for _ in range(repeat):
        r, w = os.pipe()
        rf, wf = os.fdopen(r, "rb"), os.fdopen(w, "wb")

        def reader() -> None:
            for _ in messages:
                c0 = time.thread_time()
                _recv(rf)
                recv_cpu.append(time.thread_time() - c0)

        t = threading.Thread(target=reader)
        t.start()
        for m in messages:
            c0 = time.thread_time()
            _send(wf, m)
            send_cpu.append(time.thread_time() - c0)
        t.join()
        rf.close()
        wf.close()
    return statistics.median(send_cpu), statistics.median(recv_cpu)


def cpu_of(fn: Callable[[], Any], repeat: int) -> float:
    out = []
    for _ in range(repeat):
        c0 = time.process_time()
        fn()
        out.append(time.process_time() - c0)
    return statistics.median(out)


def stats_csv(row: dict, steps: int, repeat: int) -> Tuple[float, float]:
    """CPU (s) per step over `steps` rows: appended (now) and rewritten whole (before)."""
    def append() -> None:
        with tempfile.TemporaryDirectory() as d:
            t = CsvTable(Path(d) / "stats.csv")
            for k in range(steps):
                t.append({**row, "step": k})

    def rewrite() -> None:  # the code before: the header and every line written atomically at each step
        with tempfile.TemporaryDirectory() as d:
            t = CsvTable(Path(d) / "stats.csv")
            for k in range(steps):
                r = {**row, "step": k}
                if not t._header:
                    t.append(r)
                    continue
                t.rows.append(r)
                t._lines.append(t._line(r))
                atomic_write_bytes(t.path, [t._header, *t._lines])

    return cpu_of(append, repeat) / steps, cpu_of(rewrite, repeat) / steps


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("frames", help="folder with the captured frames (3d/, 2d/) of benchmarks/worker_step.py --capture")
    ap.add_argument("--steps", type=int, default=100, help="output steps of the stats.csv run (the scenes: 100)")
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args(argv)
    from reftri.core.tracker import Tracker
    from reftri.io.schema import stats_row

    print(f"load average {os.getloadavg()[0]:.1f}; CPU medians (time.thread_time / process_time)")
    for scene in ("3d", "2d"):
        files = sorted(glob.glob(os.path.join(args.frames, scene, "frame_*.pkl")))
        if not files:
            print(f"[{scene}] no captured frames in {args.frames}/{scene}")
            continue
        frames = [pickle.load(open(f, "rb")) for f in files]
        f0 = frames[0][0]
        size = len(pickle.dumps(f0, protocol=pickle.HIGHEST_PROTOCOL))
        one = [("frame", (0, pickle.dumps(f, protocol=pickle.HIGHEST_PROTOCOL), sc)) for f, sc, _ in frames]
        s1, r1 = through_pipe(one, args.repeat)
        # the kept bytes unpickled again for the second tracker; the 'again' message itself
        again = [("again", (1, sc)) for _, sc, _ in frames]
        s2, r2 = through_pipe(again, args.repeat)
        loads = cpu_of(lambda: [pickle.loads(m[1][1]) for m in one], args.repeat) / len(one)
        dumps = cpu_of(lambda: [pickle.dumps(f, protocol=pickle.HIGHEST_PROTOCOL) for f, _, _ in frames],
                       args.repeat) / len(frames)
        old_send = [("frame", (f, sc)) for f, sc, _ in frames]  # before: the Frame pickled in the message
        s0, r0 = through_pipe(old_send, args.repeat)
        print(f"[{scene}] frame of {len(f0.ids)} particles, {size / 1e3:.0f} kB pickled")
        print(f"  one tracker, before: send {1e3 * s0:.3f} ms, receive {1e3 * r0:.3f} ms")
        print(f"  one tracker, now:    send {1e3 * (dumps + s1):.3f} ms (pickle {1e3 * dumps:.3f} + message "
              f"{1e3 * s1:.3f}), receive {1e3 * (r1 + loads):.3f} ms (message {1e3 * r1:.3f} + unpickle "
              f"{1e3 * loads:.3f})")
        print(f"  a second tracker: two processes {1e3 * s0:.3f} ms send + {1e3 * r0:.3f} ms receive more; "
              f"one process: {1e3 * s2:.3f} ms send + {1e3 * (r2 + loads):.3f} ms receive more")
        cfg = frames[0][2].replace(out=None)
        tr = Tracker(cfg)
        tr.step(frames[0][0], frames[0][1])
        res = tr.step(frames[1][0], frames[1][1]) if len(frames) > 1 else None
        if res is None:
            continue
        row = stats_row(res)
        reply = [("row", 0, res.step, row, 0.01, 0.01)] * 20
        rs, rr = through_pipe(reply, args.repeat)
        print(f"  reply (stats row, {len(row)} columns): send {1e3 * rs:.3f} ms, receive {1e3 * rr:.3f} ms")
        a, w = stats_csv(row, args.steps, max(1, args.repeat // 2))
        print(f"  stats.csv over {args.steps} steps, per step: appended {1e3 * a:.3f} ms, rewritten whole "
              f"(before) {1e3 * w:.3f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
