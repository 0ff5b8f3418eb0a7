"""`reftri dumps` and `reftri watch`: the post-hook on dump files (LIGGGHTS text and VTK dumps, YADE VTKRecorder).

    reftri dumps 'post/dump.*.liggghts' --out runs/x [--timestep DT] [--boundary post/boundary.txt]
    reftri dumps 'post/chute_*.vtk' --out runs/x --timestep 1e-5          (LIGGGHTS dump custom/vtk)
    reftri dumps 'out/run-spheres.*.vtu' --out runs/x --timestep 1e-4     (YADE VTKRecorder, O.dt)
    reftri watch post/ --out runs/x [--stop-file post/done] [--idle-timeout 60]

Frames from `reftri.io.dumps` go through the same `Tracker` as the YADE engine and the in-process hook.
Position-only dumps use the central difference between consecutive frames (method.md sec. 2). The next
frame is read in a thread while the current one is processed (`reftri.io.prefetch`). What the reader had
to assume (no time step, no ids) travels in the first frame's ``extra["assumptions"]``; the Tracker prints it
once and records it in summary.json.
Nothing already written is lost on an error: every output file is replaced atomically.
"""
from __future__ import annotations

import argparse
import glob
import sys
import warnings
from contextlib import contextmanager
from pathlib import Path
from typing import Iterable, Iterator

from reftri.cli.options import add_options, add_tracker_options, tracker_config
from reftri.core.adapter_config import DumpsOptions, WatchOptions



def configure_common(p: argparse.ArgumentParser) -> None:
    add_options(p, DumpsOptions)  # the commands' own flags, defined once (reftri.core.adapter_config)
    add_tracker_options(p)


def configure_dumps(p: argparse.ArgumentParser) -> None:
    p.add_argument("pattern", help="a glob of per-step dump files (quote it), a directory, or one dump file")
    configure_common(p)


def configure_watch(p: argparse.ArgumentParser) -> None:
    p.add_argument("directory", help="the folder (or glob) LIGGGHTS writes its dumps into")
    add_options(p, WatchOptions)
    configure_common(p)


@contextmanager
def _console_warnings() -> Iterator[None]:
    """DumpWarnings, and every warning raised in reftri's own code (the sampler's shortfall, ...), as one
    'reftri: warning:' line each, not Python's two-line warning format with a source line."""
    import os

    import reftri
    from reftri.io.dumps import DumpWarning

    previous = warnings.showwarning
    package = os.path.dirname(os.path.abspath(reftri.__file__)) + os.sep

    def show(message, category, filename, lineno, file=None, line=None):
        if issubclass(category, DumpWarning) or os.path.abspath(str(filename)).startswith(package):
            print(f"reftri: warning: {message}", file=sys.stderr, flush=True)
        else:
            previous(message, category, filename, lineno, file, line)

    warnings.showwarning = show
    try:
        yield
    finally:
        warnings.showwarning = previous


def _tracker_for(first, args: argparse.Namespace):
    from reftri.core.tracker import Tracker
    from reftri.io.sinks import run_folder_sinks

    config = tracker_config(args, has_velocities=first.v is not None, first=first)
    return Tracker(config, sinks=run_folder_sinks(config))


def process(items: Iterable, args: argparse.Namespace, *, progress=None) -> int:
    """Run (frame, scalars) items through a Tracker writing `args.out`; the exit status of the command.

    0: at least one step with simplices; 1: an error (the steps before it stay written, summary.json says
    what happened), or no frame, or no simplex at any step; 130/143: stopped by SIGINT/SIGTERM.
    """
    from reftri.core.frame import FrameError
    from reftri.io.sinks import RunFolderError
    from reftri.io.schema import stats_row
    from reftri.sim.signals import Interrupted, ignore_after_first, ignored, stop_on_signals

    tracker = None
    n = n_with_simplices = 0
    what = "dumps" if getattr(args, "pattern", None) is not None else "watch"

    def finish(extra):
        if tracker is not None:
            try:
                tracker.close(extra)
            except OSError as exc:
                print(f"reftri {what}: error: cannot write the summary: {exc}", file=sys.stderr)

    try:
        with stop_on_signals() as signals:
            for frame, scalars in items:
                if tracker is None:
                    tracker = _tracker_for(frame, args)
                with signals.deferred():  # a signal waits for the step: its VTU, PVD and stats row, together
                    res = tracker.step(frame, scalars=scalars)
                    n += res is not None
                if signals.signum is not None:
                    raise Interrupted(signals.signum)
                if res is None:
                    continue
                n_with_simplices += res.counts["n_simplices"] > 0
                if progress is not None:
                    progress(res)
                if args.verbose:
                    row = stats_row(res)
                    print(f"reftri: step {frame.step} ({frame.source}): {row['n_simplices']} simplices, "
                          f"mean D22 {row.get('all_D22_mean', float('nan')):.4g}", flush=True)
    except Interrupted as exc:
        ignore_after_first()
        finish({"interrupted": exc.name})
        print(f"reftri {what}: stopped by {exc.name} after {n} output steps; the files in {args.out} are complete "
              "(summary.json written)", file=sys.stderr)
        return exc.exit_status
    except (RunFolderError, FrameError, ValueError, OSError) as exc:
        print(f"reftri {what}: error: {exc}", file=sys.stderr)
        if tracker is not None:
            finish({"error": str(exc)})
            print(f"reftri {what}: {n} step{'s' if n != 1 else ''} written to {args.out} before the error",
                  file=sys.stderr)
        return 1
    with ignored():  # the input is done: a signal now would only cut summary.json short
        return _conclude(tracker, n, n_with_simplices, what, args, finish)


def _conclude(tracker, n: int, n_with_simplices: int, what: str, args: argparse.Namespace, finish) -> int:
    if tracker is None:
        watched = getattr(args, "directory", None)
        if what == "watch" and watched is not None and not glob.has_magic(watched) and not Path(watched).exists():
            print(f"reftri watch: no frames: {watched} does not exist (nothing appeared there in "
                  f"{args.idle_timeout:g} s, --idle-timeout)", file=sys.stderr)
        else:
            print(f"reftri {what}: no frames with particles found", file=sys.stderr)
        return 1
    if n_with_simplices == 0:
        reason = (f"no simplex at any of the {n} output steps: is the edge length "
                  f"({tracker.edge_length:.4g}) larger than the specimen, or are all particles excluded?"
                  if n else "only one frame: rate='increment' needs two")
        finish({"error": reason})
        print(f"reftri {what}: error: {reason}", file=sys.stderr)
        return 1
    finish(None)
    print(f"reftri: {n} output steps written to {args.out} (reftri.pvd, stats.csv, summary.json)")
    return 0


def _timestep(args):
    if args.timestep is None and args.boundary:
        from reftri.io.boundary import BoundaryTable

        table = BoundaryTable.read(Path(args.boundary))
        if "dt" in table.meta:
            return table.meta["dt"]
        c = table.columns
        if "dt" in c and len(c["dt"]):
            return float(c["dt"][0])
    return args.timestep


def _progress_bar(total, desc: str):
    """A tqdm bar on stderr (off when stderr is not a terminal); returns (callback, close)."""
    from tqdm import tqdm

    bar = tqdm(total=total, unit="step", desc=desc, disable=None)

    def update(res):
        bar.set_postfix_str(f"step {res.step} t={res.time:.4g}", refresh=False)
        bar.update(1)

    return update, bar.close


def run_dumps(args: argparse.Namespace) -> int:
    from reftri.io.prefetch import prefetch
    from reftri.io.sources import DumpSource

    try:
        source = DumpSource(args.pattern, timestep=_timestep(args), dim=args.dim, name_pattern=args.name_pattern,
                            boundary=Path(args.boundary) if args.boundary else None,
                            coordination_column=args.coordination_column, check_order=args.check_order)
        n_files = len(source.files())
    except (ValueError, OSError) as exc:
        print(f"reftri dumps: error: {exc}", file=sys.stderr)
        return 1
    update, close = _progress_bar(n_files if n_files > 1 else None, "reftri dumps")
    try:
        with _console_warnings():  # the next frame is read in a thread while this one is processed
            return process(prefetch(source), args, progress=update)
    finally:
        close()


def run_watch(args: argparse.Namespace) -> int:
    from reftri.io.prefetch import prefetch
    from reftri.io.sources import WatchSource

    try:
        source = WatchSource(args.directory, timestep=_timestep(args), dim=args.dim, name_pattern=args.name_pattern,
                             boundary=Path(args.boundary) if args.boundary else None,
                             coordination_column=args.coordination_column, idle_timeout=args.idle_timeout,
                             interval=args.interval, stop_file=args.stop_file, check_order=args.check_order)
    except (ValueError, OSError) as exc:
        print(f"reftri watch: error: {exc}", file=sys.stderr)
        return 1
    update, close = _progress_bar(None, "reftri watch")
    try:
        with _console_warnings():
            return process(prefetch(source), args, progress=update)
    finally:
        close()
