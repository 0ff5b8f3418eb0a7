"""Read particle dumps into `Frame`s: LIGGGHTS/LAMMPS ``dump custom`` text (plain or gzip), LIGGGHTS
``dump custom/vtk`` (legacy .vtk ASCII or binary, XML .vtp/.vtu, parallel .pvtp/.pvtu) and YADE VTKRecorder
``spheres`` files (.vtu). Works on finished runs and on runs that are still writing their dumps.

The format is found from each file's content, not its name (`reftri.io.sniff`); a file of a known kind that
is not read (dump local, dump xyz, a data or restart file, HDF5, a .pvd collection) gets a message naming
it. Given a directory or a glob, the files are grouped into series by name and the mesh files
(``dump mesh/stl``, ``dump mesh/vtk``, VTKRecorder facets), LIGGGHTS's ``*_boundingBox_*`` files and
anything that is not a dump (logs, tables) are left aside: one particle series must remain
(`reftri.io.dump_series`).

Formats (one module each): `reftri.io.dump_text` (text dumps: ``ITEM: TIMESTEP`` ... ``ITEM: ATOMS id type
x y z ...``, one or many frames a file), `reftri.io.dump_vtk` (VTK: one frame a file, the step from the
name). Both give raw frames that `reftri.io.dump_frames` turns into Frames with one set of rules: columns
found by name in any order (id, radius or diameter, positions ``xu``/``xsu``/``x``/``xs`` with image flags
and the box for unwrapping, velocities, a contact count for rattlers, the rest into ``Frame.extra``), rows
sorted by id, ``Frame.extra`` with ``box``, ``dump_file``, ``dump_line``. What had to be assumed (no time step,
no contact count, no ids) is listed once, in ``extra["assumptions"]`` of the first frame with particles.

Time: dumps carry the step number only. With ``timestep=dt`` ``Frame.time = step * dt``; without it
``Frame.time`` is a time written in the file (LAMMPS ``ITEM: TIME``, a VTK ``TimeValue`` field) if any, else
``float(step)``. (``step * dt`` is wrong if the run changed ``timestep`` or used ``reset_timestep``; YADE
runs with a time stepper that changes O.dt have no fixed dt either.)

Dimension (`dim`): 3 keeps x, y, z; 2 drops z (quasi-2D scenes), without checking that the frame is planar.
``dim=None`` decides from the first non-empty frame of the series by `reftri.core.frame.is_planar`; the
choice is then kept, and a later frame that is not planar raises `DumpError`.

Completeness: a text frame is accepted only when all its rows are present as complete lines; a VTK file only
when it parses to the end. The strict readers (`read_dump`, `iter_dump_frames`) treat files as finished: a
truncated last frame is a `DumpError`. `DumpWatcher` treats the last file of a series as being written.

Errors: every problem raises `DumpError` (a ValueError) naming the file and, for text, the 1-based line:
truncated frames, NUL bytes, rows with the wrong number of fields or non-numeric values, missing columns
(naming the columns found), duplicate ids, NaN/inf in the id, position, velocity, radius or image columns
(naming the particle), steps that do not increase. Particles may appear and disappear between frames.

Per-processor text dumps (``%`` in the dump file name under MPI: several files per step, each with its own
atoms) are joined step by step by `iter_dump_frames`; gzip-compressed text dumps (``gzip post/dump.*``) are
read as they are. `DumpWatcher` does not follow per-processor files (it says so).

Speed: the ATOMS block and ASCII VTK arrays are parsed by a numba kernel that releases the GIL
(`reftri.io.fastparse`), so `reftri.io.prefetch.prefetch` can read the next frame on another core while the
current one is processed; benchmarks/dump_parse.py prints the figures.
"""
from __future__ import annotations

import heapq
import os
import time as _time
from pathlib import Path
from typing import Callable, Dict, Iterable, Iterator, List, Optional, Tuple, Union

from reftri.core.frame import Frame
from reftri.io.dump_base import (
    Box,
    DumpError,
    DumpWarning,
    PathLike,
    RawFrame,
    merge_raw,
    natural_key,
)
from reftri.io.dump_frames import COORDINATION_COLUMNS, FrameBuilder
from reftri.io.dump_series import Series, SeriesFinder, has_magic, per_processor_groups
from reftri.io.dump_text import TextDumpFile
from reftri.io.dump_vtk import VtkDumpFile
from reftri.io.sniff import sniff

__all__ = [
    "Box",
    "COORDINATION_COLUMNS",
    "DumpError",
    "DumpWarning",
    "DumpWatcher",
    "dump_files",
    "iter_dump_frames",
    "read_dump",
    "watch_dumps",
]

#: file name pattern inside a directory: None = every file, sorted out by content
DEFAULT_PATTERN: Optional[str] = None

_DumpFile = Union[TextDumpFile, VtkDumpFile]


def _open(path: Path, kind: str) -> _DumpFile:
    return TextDumpFile(path) if kind == "text" else VtkDumpFile(path)


def _kind_of(path: Path) -> str:
    k = sniff(path)
    if k.kind in ("vtk_legacy", "vtk_xml"):
        return "vtk"
    if k.kind in ("text_dump", "empty"):
        return "text"
    raise DumpError(str(path), None, f"not a particle dump: {k.what}. reftri reads LIGGGHTS 'dump custom' (text, "
                                     "maybe gzipped) and 'dump custom/vtk' files and YADE VTKRecorder 'spheres' files")


def _no_files(source: PathLike, series: Series) -> FileNotFoundError:
    p = Path(source)
    if not p.exists() and not has_magic(str(source)):
        return FileNotFoundError(f"{source} does not exist")
    msg = f"no dump files match {source}"
    if series.ignored:
        msg += " (left aside: " + "; ".join(series.ignored[:6]) + ")"
    return FileNotFoundError(msg)


def dump_files(pattern: PathLike, *, name_pattern: Optional[str] = DEFAULT_PATTERN) -> List[Path]:
    """The files of a dump series in step order.

    `pattern` is a file, a glob (``post/dump*.liggghts``, ``post/chute_*.vtk``) or a directory (every file in
    it, or those matching `name_pattern`). Files are ordered by the numbers in their names, numerically
    (dump.200 before dump.1000). Meshes, bounding boxes and files that are not dumps are left out; raises
    DumpError if the particle files form several series (e.g. ``dump.*.liggghts`` and ``dump.liggghts``).
    """
    return SeriesFinder(pattern, name_pattern).find().files


def read_dump(
    path: PathLike,
    *,
    timestep: Optional[float] = None,
    dim: Optional[int] = None,
    check_order: bool = True,
    coordination: Optional[str] = None,
) -> List[Frame]:
    """All frames of one finished dump file (text: one or many frames; VTK: one), in file order.

    Strict: any problem, including a truncated last frame, raises `DumpError` naming the file and line.
    `timestep` is the simulation time step dt (time = step * dt); `dim` is 2, 3 or None (automatic, see the
    module docstring); `check_order` requires increasing steps; `coordination` names the contact-count column.
    """
    p = Path(path)
    if p.is_dir() or (not p.exists() and has_magic(str(path))):
        raise ValueError(f"read_dump reads one file; use iter_dump_frames for {path}")
    builder = FrameBuilder(timestep, dim, check_order, coordination)
    f = _open(p, _kind_of(p))
    return list(f.read(final=True, build=lambda raw: builder.build(raw, f.name)))


def iter_dump_frames(
    pattern_or_paths: Union[PathLike, Iterable[PathLike]],
    *,
    timestep: Optional[float] = None,
    dim: Optional[int] = None,
    name_pattern: Optional[str] = DEFAULT_PATTERN,
    check_order: bool = True,
    coordination: Optional[str] = None,
) -> Iterator[Frame]:
    """Frames of a finished dump series, in time order, one file at a time (one frame in memory).

    `pattern_or_paths`: a glob of per-step files (``post/dump*.liggghts``, ``post/chute_*.vtk``,
    ``out/run-spheres.*.vtu``), a directory, a single (multi-frame) file, or a list of files (ordered
    numerically by name). Strict like `read_dump`; steps must increase across all files unless
    ``check_order=False``. Per-processor text files (several files with the same steps) are joined.
    """
    if isinstance(pattern_or_paths, (str, os.PathLike)):
        series = SeriesFinder(pattern_or_paths, name_pattern).find()
        if not series.files:
            raise _no_files(pattern_or_paths, series)
        files, kind = series.files, series.kind
        kinds = [kind] * len(files)
    else:
        files = sorted((Path(f) for f in pattern_or_paths), key=natural_key)
        kinds = [_kind_of(f) for f in files]
    builder = FrameBuilder(timestep, dim, check_order, coordination)
    objs = [_open(f, k) for f, k in zip(files, kinds)]
    groups = None
    if len(objs) > 1 and all(k == "text" for k in kinds):
        groups = per_processor_groups([o.first_step() for o in objs])
    if groups is None:
        for o in objs:
            yield from o.read(final=True, build=lambda raw, name=o.name: builder.build(raw, name))
        return
    yield from _merged(objs, groups, builder)


def _merged(objs: List[_DumpFile], groups: List[List[int]], builder: FrameBuilder) -> Iterator[Frame]:
    """Frames of per-processor files: the pieces of each step joined (K-way merge by step)."""
    nproc = len(groups[0])
    firsts = [o.first_step() for o in objs]
    iters = [o.read(final=True) for o in objs]
    heap: List[Tuple[int, int, Optional[RawFrame]]] = [(s if s is not None else -1, i, None)
                                                        for i, s in enumerate(firsts)]
    heapq.heapify(heap)
    while heap:
        step = heap[0][0]
        parts: List[RawFrame] = []
        names: List[str] = []
        while heap and heap[0][0] == step:
            _, i, raw = heapq.heappop(heap)
            if raw is None:
                raw = next(iters[i], None)
                if raw is None:
                    continue
                if raw.step != step:  # the first frame was not at the step its first lines said
                    heapq.heappush(heap, (raw.step, i, raw))
                    continue
            parts.append(raw)
            names.append(objs[i].name)
            nxt = next(iters[i], None)
            if nxt is not None:
                heapq.heappush(heap, (nxt.step, i, nxt))
        if not parts:
            continue
        if len(parts) != nproc:
            raise DumpError(names[0], parts[0].step_line,
                            f"step {step} is in {len(parts)} per-processor files ({', '.join(Path(n).name for n in names[:4])}"
                            f"{', ...' if len(names) > 4 else ''}), but the first step was in {nproc}: a processor's "
                            "file is missing or cut short")
        raw = merge_raw(parts, names[0]) if len(parts) > 1 else parts[0]
        label = names[0] if len(names) == 1 else f"{names[0]} (+{len(names) - 1} per-processor files)"
        yield builder.build(raw, label)


class DumpWatcher:
    """Frames of a dump series that LIGGGHTS (or YADE) may still be writing.

    `source` is a directory (every file in it, sorted out by content, or those matching `name_pattern`), a
    glob pattern (``post/dump*.liggghts``) or a single appended text file (which may not exist yet; its
    folder must). `poll` returns the frames completed since the last poll, in step order, and never a
    partial frame:

    - the last file of the series is taken to be still written: an incomplete frame at its end (header or
      rows missing, a last line without newline, a VTK file not written to its end) is left for a later poll;
    - a file followed by a later file is finished (LIGGGHTS closes a per-step file before it opens the
      next): it is read strictly, so a truncated frame there raises `DumpError`;
    - a malformed complete frame raises `DumpError`. Frames that precede a bad frame in the same poll are
      returned first, the error is raised by the next `poll`.

    Example::

        w = DumpWatcher("post", name_pattern="dump*.liggghts", timestep=1e-5, dim=2)
        for frame in w.watch(idle_timeout=600, stop_file="post/done"):
            tracker.step(frame)
    """

    def __init__(
        self,
        source: PathLike,
        *,
        name_pattern: Optional[str] = DEFAULT_PATTERN,
        timestep: Optional[float] = None,
        dim: Optional[int] = None,
        check_order: bool = True,
        coordination: Optional[str] = None,
    ):
        self.source = str(source)
        self.name_pattern = name_pattern
        self._builder = FrameBuilder(timestep, dim, check_order, coordination)
        self._finder = SeriesFinder(source, name_pattern)
        self._files: Dict[str, _DumpFile] = {}
        self._max_key: Optional[tuple] = None
        self._max_name = ""
        self._error: Optional[DumpError] = None
        self._signature: Tuple = ()
        self._kind: Optional[str] = None
        self.frames_read = 0
        self.last_change = _time.monotonic()  # when new bytes or files were last seen
        self._check_source()

    def _check_source(self) -> None:
        p = Path(self.source)
        if has_magic(self.source):
            base = Path(self.source.split("*")[0].split("?")[0].split("[")[0])
            folder = base if self.source.endswith(("/", os.sep)) or base.is_dir() else base.parent
            if str(folder) and not folder.exists():
                raise DumpError(self.source, None, f"the folder {folder} does not exist")
        elif not p.exists() and not p.parent.exists():
            # a single file may appear later, but LIGGGHTS does not create folders
            raise DumpError(self.source, None, f"no such directory: neither {p} nor its folder {p.parent} exists")

    # ---------------------------------------------------------------- files
    def files(self) -> List[Path]:
        """The files of the series present now, in step order."""
        p = Path(self.source)
        if p.is_dir() or has_magic(self.source):
            series = self._finder.find(final=False)
            if series.files and self._kind is None:
                self._kind = series.kind
            return series.files
        return [p] if p.is_file() else []

    @property
    def pending(self) -> Optional[str]:
        """What the watcher waits for at the end of the series (an incomplete frame), or None."""
        for st in self._files.values():
            if not st.done and st.tail:
                return f"{st.name}: {st.tail}"
        return None

    def _new_file(self, f: Path) -> _DumpFile:
        kind = self._kind
        if kind is None or not (Path(self.source).is_dir() or has_magic(self.source)):
            kind = _kind_of(f)
        st = _open(f, kind)
        if isinstance(st, TextDumpFile) and self._files:
            s = st.first_step()
            for other in self._files.values():
                if isinstance(other, TextDumpFile) and s is not None and other.first_step() == s \
                        and other.name != st.name:
                    raise DumpError(st.name, None, f"starts at the same step ({s}) as {other.name}: per-processor "
                                                   "dump files ('%' in the dump name) are read after the run with "
                                                   "'reftri dumps', not watched; write one file per step (no %) to "
                                                   "watch a run")
        return st

    # ----------------------------------------------------------------- poll
    def poll(self, *, final: bool = False) -> List[Frame]:
        """New complete frames since the last poll (possibly none).

        ``final=True`` declares that the writer has finished: the last file is then read strictly too (an
        incomplete last frame raises DumpError).
        """
        if self._error is not None:
            err, self._error = self._error, None
            raise err
        files = self.files()
        sig = tuple((str(f), _size(f)) for f in files)
        if sig != self._signature:
            self._signature = sig
            self.last_change = _time.monotonic()
        out: List[Frame] = []
        try:
            for k, f in enumerate(files):
                name = str(f)
                st = self._files.get(name)
                if st is None:
                    key = natural_key(f)
                    if self._max_key is not None and key < self._max_key:
                        raise DumpError(name, None, f"file appeared after {self._max_name}, which comes later in "
                                                    "step order; files must appear in step order")
                    st = self._new_file(f)
                    self._files[name] = st
                    self._max_key, self._max_name = key, name
                if st.done:
                    continue
                finished = final or k < len(files) - 1
                try:
                    for frame in st.read(final=finished, build=lambda raw, name=st.name: self._builder.build(raw, name)):
                        out.append(frame)
                except FileNotFoundError:
                    if final:
                        raise
                    break  # deleted meanwhile: look again at the next poll
                if not st.done:
                    break  # an incomplete file: later files wait for it
        except DumpError as err:
            if out:
                self._error = err
            else:
                raise
        self.frames_read += len(out)
        return out

    # ---------------------------------------------------------------- watch
    def watch(
        self,
        *,
        timeout: Optional[float] = None,
        idle_timeout: Optional[float] = 60.0,
        interval: float = 0.5,
        stop_file: Optional[PathLike] = None,
        stop: Optional[Callable[[], bool]] = None,
    ) -> Iterator[Frame]:
        """Yield frames as they are completed, until one of:

        - `stop_file` exists or `stop()` returns True: both mean the writer has finished (e.g. ``shell touch
          post/done`` at the end of the LIGGGHTS input, or ``stop=lambda: proc.poll() is not None``); the rest
          is then read strictly (``poll(final=True)``) and the generator ends;
        - nothing changed in the files (no new file, no size change) for `idle_timeout` seconds (None: no
          limit);
        - `timeout` seconds have passed since the start (None: no limit).

        An incomplete last frame is not yielded when the watch ends on a timeout; `pending` tells what is
        missing. `interval` is the poll period in seconds.
        """
        start = _time.monotonic()
        self.last_change = start
        while True:
            done = (stop_file is not None and os.path.exists(stop_file)) or (stop is not None and bool(stop()))
            frames = self.poll(final=done)
            yield from frames
            if done:
                if self._error is not None:
                    err, self._error = self._error, None
                    raise err
                return
            now = _time.monotonic()
            if timeout is not None and now - start >= timeout:
                return
            if idle_timeout is not None and now - self.last_change >= idle_timeout:
                return
            _time.sleep(interval)


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return -1


def watch_dumps(
    source: PathLike,
    *,
    name_pattern: Optional[str] = DEFAULT_PATTERN,
    timestep: Optional[float] = None,
    dim: Optional[int] = None,
    check_order: bool = True,
    coordination: Optional[str] = None,
    timeout: Optional[float] = None,
    idle_timeout: Optional[float] = 60.0,
    interval: float = 0.5,
    stop_file: Optional[PathLike] = None,
    stop: Optional[Callable[[], bool]] = None,
) -> Iterator[Frame]:
    """``DumpWatcher(source, ...).watch(...)`` in one call; see `DumpWatcher.watch`."""
    watcher = DumpWatcher(source, name_pattern=name_pattern, timestep=timestep, dim=dim, check_order=check_order,
                          coordination=coordination)
    return watcher.watch(timeout=timeout, idle_timeout=idle_timeout, interval=interval, stop_file=stop_file, stop=stop)
