"""`reftri dumps` and `reftri watch`: the LIGGGHTS dump post-hook.

    reftri dumps 'post/dump.*.liggghts' --out runs/x [--timestep DT] [--boundary post/boundary.txt]
    reftri watch post/ --out runs/x [--stop-file post/done] [--idle-timeout 60]

Frames from `reftri.io.dumps` go through the same `Tracker` as the YADE engine and the in-process hook.
Position-only dumps use the central difference between consecutive frames (method.md sec. 2).
Nothing already written is lost on an error: every output file is replaced atomically.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Iterable, Optional

from reftri.cli.options import add_tracker_options, tracker_config

COORDINATION_COLUMNS = ("coordination", "c_contacts", "c_contact", "c_cn", "c_coord")


def configure_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--timestep", type=float, default=None,
                   help="the LIGGGHTS timestep dt: time = step * dt (default: read from the boundary table, "
                        "else time = step)")
    p.add_argument("--boundary", default=None,
                   help="boundary table (header line, one row per output step; columns step or time, and e.g. "
                        "H v_bc D22_bc stress_ratio) whose values are written beside each statistics row")
    p.add_argument("--coordination-column", default=None,
                   help=f"per-atom contact count column for rattler exclusion (default: the first of "
                        f"{', '.join(COORDINATION_COLUMNS)} present)")
    p.add_argument("--name-pattern", default="dump*", help="file pattern inside a directory (default dump*)")
    p.add_argument("-v", "--verbose", action="store_true", help="a line per output step")
    add_tracker_options(p)


def configure_dumps(p: argparse.ArgumentParser) -> None:
    p.add_argument("pattern", help="a glob of per-step dump files (quote it), a directory, or one dump file")
    configure_common(p)


def configure_watch(p: argparse.ArgumentParser) -> None:
    p.add_argument("directory", help="the folder (or glob) LIGGGHTS writes its dumps into")
    p.add_argument("--stop-file", default=None, help="stop when this file exists (e.g. `shell touch` at the end)")
    p.add_argument("--idle-timeout", type=float, default=60.0, help="stop after this many seconds without data")
    p.add_argument("--interval", type=float, default=0.5, help="polling interval in seconds")
    configure_common(p)


def _with_coordination(frame, column: Optional[str]):
    names = [column] if column else list(COORDINATION_COLUMNS)
    for name in names:
        if name in frame.extra:
            frame.extra["coordination"] = frame.extra[name]
            break
    else:
        if column:
            raise SystemExit(f"{frame.source}: no column {column!r} in the dump")
    return frame


def process(frames: Iterable, args: argparse.Namespace) -> int:
    from reftri.io.boundary import BoundaryTable
    from reftri.core.tracker import Tracker

    table = BoundaryTable.read(Path(args.boundary)) if args.boundary else None
    tracker = None
    n = 0
    try:
        for frame in frames:
            if frame.n == 0:
                continue
            if args.dim == 2 and frame.dim == 3:
                frame = frame.as_2d()
            frame = _with_coordination(frame, args.coordination_column)
            if tracker is None:
                tracker = Tracker(tracker_config(args, has_velocities=frame.v is not None, first=frame))
            scalars = None
            if table is not None:
                if tracker.config.rate == "increment" and tracker.previous is not None:
                    t_mid = 0.5 * (tracker.previous.time + frame.time)
                    scalars = table.at(time=t_mid)
                else:
                    scalars = table.at(step=frame.step, time=frame.time)
            res = tracker.step(frame, scalars=scalars)
            n += res is not None
            if res is not None and args.verbose:
                print(f"reftri: step {frame.step} ({frame.source}): {res.row['n_simplices']} simplices, "
                      f"mean D22 {res.row.get('all_D22_mean', float('nan')):.4g}", flush=True)
    except (ValueError, OSError) as exc:
        print(f"reftri: error: {exc}", file=sys.stderr)
        if tracker is not None:
            tracker.close({"error": str(exc)})
            print(f"reftri: {n} steps written to {args.out} before the error", file=sys.stderr)
        return 1
    if tracker is None:
        print("reftri: no frames with particles found", file=sys.stderr)
        return 1
    tracker.close()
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


def run_dumps(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from reftri.io.dumps import dump_files, iter_dump_frames

    try:
        n_files = len(dump_files(args.pattern, name_pattern=args.name_pattern))
    except (ValueError, OSError):
        n_files = None
    frames = iter_dump_frames(args.pattern, timestep=_timestep(args), dim=args.dim, name_pattern=args.name_pattern)
    if n_files and n_files > 1:  # one frame per file: a progress bar over the files (stderr)
        frames = tqdm(frames, total=n_files, unit="frame", desc="reftri dumps", disable=None)
    return process(frames, args)


def run_watch(args: argparse.Namespace) -> int:
    from reftri.io.dumps import watch_dumps

    return process(watch_dumps(args.directory, timestep=_timestep(args), dim=args.dim,
                               name_pattern=args.name_pattern, idle_timeout=args.idle_timeout,
                               interval=args.interval, stop_file=args.stop_file), args)
