"""Which files make up a dump series: found by content, meshes and bounding boxes left aside.

`find_series(source)`: `source` is one file, a glob (``post/chute_*.vtk``) or a directory (every file in it,
or those matching `name_pattern`). The files are grouped by name with their numbers blanked
(``dump.#.liggghts``, ``chute_#.vtk``, ``chute_boundingBox_#.vtk``, ``chute_mesh#.vtk``), and the first
file of each group is looked at: particle dumps (text ``dump custom``, plain or gzip; VTK particle files)
are kept; meshes (``dump mesh/stl``, ``dump mesh/vtk``, YADE's facet files), LIGGGHTS's bounding-box files
and anything that is not a dump (logs, tables, stop files) are left aside and listed in ``ignored``. One
particle series must remain. Files are in step order: by the numbers in their names, numerically.

Per-processor text dumps (``dump ... post/dump.*.%.liggghts`` under MPI: one file per processor and step)
form one group too; `per_processor_groups` finds the files that share a step from their first frames.
"""
from __future__ import annotations

import glob as _glob
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Tuple

from reftri.io.dump_base import DumpError, Incomplete, PathLike, natural_key, series_key
from reftri.io.sniff import Kind, sniff


@dataclass
class Series:
    files: List[Path]
    kind: str  # "text" or "vtk"
    ignored: List[str] = field(default_factory=list)  # "N files NAME: why"
    parallel: bool = False


def has_magic(s: str) -> bool:
    return any(c in s for c in "*?[")


def candidate_files(source: PathLike, name_pattern: Optional[str] = None) -> Tuple[List[Path], str]:
    """The files `source` names (a file, a glob, a directory), and the glob used (for messages)."""
    p = Path(source)
    if p.is_file():
        return [p], str(p)
    if p.is_dir():
        text = str(p / (name_pattern or "*"))
    else:
        text = str(source)
    if has_magic(text):
        files = [Path(f) for f in _glob.glob(text) if os.path.isfile(f) and not Path(f).name.startswith(".")]
    else:
        files = [p] if p.is_file() else []
    files.sort(key=natural_key)
    return files, text


def group_files(files: List[Path]) -> Dict[str, List[Path]]:
    groups: Dict[str, List[Path]] = {}
    for f in files:
        groups.setdefault(str(f.parent / series_key(f.name)), []).append(f)
    return groups


def classify(path: Path) -> Tuple[str, str, Optional[Kind]]:
    """(role, description, kind) of one file: role particles, mesh, box, empty, other or unsupported."""
    kind = sniff(path)
    if kind.kind == "text_dump":
        return "particles", kind.what, kind
    if kind.kind in ("vtk_legacy", "vtk_xml"):
        from reftri.io.dump_vtk import read_vtk

        try:
            data = read_vtk(path)
        except Incomplete:
            return "empty", "a VTK file being written", kind
        except DumpError as exc:
            return "unsupported", f"an unreadable VTK file ({exc.reason})", kind
        if data.role == "particles":
            return "particles", "VTK particles", kind
        if data.role == "box":
            return "box", "LIGGGHTS bounding-box files", kind
        return data.role or "other", data.why, kind
    if kind.kind == "mesh":
        return "mesh", kind.what, kind
    return kind.kind, kind.what, kind


class SeriesFinder:
    """Finds the particle series of a source, remembering what each group of files is (for a watcher)."""

    def __init__(self, source: PathLike, name_pattern: Optional[str] = None):
        self.source = source
        self.name_pattern = name_pattern
        self._roles: Dict[str, Tuple[str, str, Optional[Kind]]] = {}

    def find(self, *, final: bool = True) -> Series:
        files, text = candidate_files(self.source, self.name_pattern)
        single = Path(self.source).is_file()
        groups = group_files(files)
        particle: Dict[str, List[Path]] = {}
        kinds: Dict[str, str] = {}
        ignored: List[str] = []
        pending: List[str] = []
        for key, members in groups.items():
            role = self._roles.get(key)
            if role is None:
                for f in members:
                    role = classify(f)
                    if role[0] != "empty":
                        break
                if role is None:
                    continue
                if role[0] != "empty":
                    self._roles[key] = role
            what, why, kind = role
            if what == "particles":
                particle[key] = members
                kinds[key] = "text" if kind is not None and kind.kind == "text_dump" else "vtk"
            elif what == "empty":
                pending.append(key)
            else:
                n = len(members)
                ignored.append(f"{n} file{'s' if n > 1 else ''} {Path(key).name}: {why}")
                if single:
                    if what in ("unsupported", "other", "mesh", "box"):
                        raise DumpError(str(self.source), None, f"not a particle dump: {why}. reftri reads LIGGGHTS "
                                        "'dump custom' (text, maybe gzipped) and 'dump custom/vtk' files and YADE "
                                        "VTKRecorder 'spheres' files")
        # pieces of parallel VTK files: keep the .pvtp/.pvtu, not their pieces
        parallel = [k for k in particle if Path(k).suffix in (".pvtp", ".pvtu")]
        if parallel:
            for k in list(particle):
                if k not in parallel and Path(k).suffix in (".vtp", ".vtu"):
                    ignored.append(f"{len(particle[k])} files {Path(k).name}: pieces of the parallel files")
                    del particle[k]
        if len(particle) > 1:
            names = sorted(Path(k).name for k in particle)
            raise DumpError(text, None, f"the files form {len(particle)} different series "
                                        f"({', '.join(names[:6])}{', ...' if len(names) > 6 else ''}); "
                                        "pass a pattern that matches one dump only")
        if not particle:
            return Series([], "text", ignored)
        key, members = next(iter(particle.items()))
        return Series(members, kinds[key], ignored, parallel=bool(parallel))


def find_series(source: PathLike, name_pattern: Optional[str] = None) -> Series:
    return SeriesFinder(source, name_pattern).find()


def per_processor_groups(first_steps: List[Optional[int]]) -> Optional[List[List[int]]]:
    """Indices of files grouped by their first step when several files start at the same step, else None."""
    seen: Dict[int, List[int]] = {}
    for i, s in enumerate(first_steps):
        if s is not None:
            seen.setdefault(s, []).append(i)
    if all(len(v) == 1 for v in seen.values()):
        return None
    return [seen[s] for s in sorted(seen)]
