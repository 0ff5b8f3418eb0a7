"""ctypes binding to the LIGGGHTS shared library (``libliggghts.so.3``).

LIGGGHTS 3.8 exports the (2013) LAMMPS C library interface.  This module wraps
the part of it that an in-process hook needs: run commands and input files,
read particle state and variables.  Everything it relies on was measured on
Debian's LIGGGHTS-PUBLIC 3.8.0 (``/usr/lib/x86_64-linux-gnu/libliggghts.so.3``):

* ``void lammps_open_no_mpi(int argc, char **argv, void **ptr)`` returns void
  and hands the instance back through ``ptr``; ``argv[0]`` is a dummy program
  name; it calls ``MPI_Init`` itself.  Opening a second instance in the same
  process works but re-registers every style (hundreds of "Style collision"
  warnings on stderr), so this module allows one instance per process: run
  each session in a fresh process (`LiggghtsProcess` does that for you).
* ``-screen none`` segfaults as soon as an STL mesh is read (the standalone
  binary too), so a screen *file* is always used, plus ``-log``.
* An input error calls ``error->all``: message to the screen and log files,
  ``MPI_Finalize``, then ``exit(1)`` -- the calling Python process dies, with
  no Python exception and nothing on its own stdout/stderr.  `Liggghts`
  checks what it can before handing a command over (files exist, names are
  known); `LiggghtsProcess` runs the library in a child process and turns a
  death into `LiggghtsError` carrying the tail of the screen file.
* ``lammps_command`` blocks until a ``run`` ends.  Each ``run`` costs about
  3 ms of set-up; ``run N pre no post no`` saves most of it.  The first
  thermo line of a run (its set-up) reports mesh/surface/stress forces
  doubled; values read after a run has ended are the last step's.
* ``lammps_extract_global(ptr, "natoms")`` points to an int64 (``bigint``),
  ``"nlocal"`` to an int; there is no ``ntimestep`` (use an equal-style
  variable ``step``).
* ``lammps_extract_atom`` returns the local arrays: ``id``, ``type``,
  ``mask`` (int*), ``radius``, ``rmass``, ``density`` (double*), ``x``,
  ``v``, ``f``, ``omega``, ``torque`` (double**, rows contiguous from
  ``[0]``); NULL for an unknown name.  Local order is not id order (atoms are
  sorted spatially), so this module sorts by id.
* ``lammps_gather_atoms`` requires consecutive ids 1..natoms: otherwise it
  only prints "WARNING: Library error in lammps_gather_atoms" and leaves the
  buffer untouched.  `Liggghts.gather` therefore reads the local arrays and
  sorts by id (valid on one process, where nlocal == natoms), and uses
  ``gather_atoms`` only when the ids are consecutive.  Deleted or inserted
  particles are thus handled.
* ``lammps_extract_variable(ptr, name, group)`` evaluates equal-style
  variables (malloc'ed double, freed with ``lammps_free``) and atom-style ones
  (malloc'ed nlocal doubles, local order); it returns NULL for other styles
  (index, string, loop...) and unknown names.  Calling it with a group that
  does not exist makes an atom-style variable return NULL while an
  equal-style one still evaluates: that tells the two apart.
* Gathering id, x and v of 3,000 particles costs about 27 us (raw library);
  `gather` (ctypes calls, copies and the sort by id) took 50-90 us for
  50-900 particles here.  Gathered values are bit-identical to a ``%.17g``
  dump of the same step (tested).
* A shear stage split into ``run N`` then ``run N pre no post no`` chunks
  gives dumps bit-identical to one long run; ``pre yes`` on every chunk
  re-sorts and re-neighbours and changes the trajectory slightly (1e-4
  relative in wall stress after 5,000 steps).
* ``lammps_open(argc, argv, MPI_Comm, &ptr)`` runs one instance on a
  communicator (mpi4py's ``MPI._handleof(comm)`` is the Open MPI handle);
  under ``mpirun`` every rank calls the same commands in the same order.
  Rank 0 alone writes the screen, the log and ``print ... file`` files.
* An error found on one rank only (``error->one``, e.g. a missing mesh
  file) calls ``MPI_Abort``: the process is killed with its stdio buffers,
  so a screen *file* loses the ERROR line.  With ``screen_to_stdout`` the
  screen is the process's C ``stdout``, line-buffered (``setvbuf``) and
  pointed at the screen file (``dup2``): every line reaches the file at
  once.  An error found on all ranks (``error->all``) closes screen and
  log, calls ``MPI_Finalize`` and ``exit(1)``; C ``on_exit`` handlers then
  still run with Python alive (`on_process_exit`).
* ``ntimestep`` is an int64 global; the thermo keyword ``time`` (an
  equal-style variable) is the elapsed simulation time (``reset_timestep``
  sets it to 0 too); ``xy xz yz`` (tilt) are thermo keywords, not globals;
  the library does not expose the periodicity (taken from the ``boundary``
  commands this object executes; LIGGGHTS' default is ``p p p``).
* ``lammps_extract_atom("image")``: the packed image flags (int32:
  ``(ix+512) | (iy+512) << 10 | (iz+512) << 20``, checked against a dump's
  ``ix iy iz``).
* ``lammps_extract_compute(ptr, id, style, type)`` invokes the compute when
  it is not current (LAMMPS' library rule; checked): a per-atom
  ``contact/atom`` read this way between runs equals the dump column of
  the same step, and after it a variable using that compute evaluates
  between runs instead of failing with "Compute used in variable between
  runs is not current" (which ends the process).
* LIGGGHTS 3.8.0 reads memory it never initialised (valgrind: "Conditional jump or move depends on
  uninitialised value(s)"), which a fresh ``liggghts`` process survives (the kernel's pages are zero and
  its stack holds LIGGGHTS' own earlier frames) and a Python process, whose heap and stack hold Python's
  leftovers, does not, at random, depending on what it did before:
  - ``set ... diameter v_NAME`` tests a value the ``Set`` object (on the stack) never assigns when the
    value is a variable: "Invalid diameter in set command" on one rank of two (45,000 spheres; the
    other rank then waits in an ``MPI_Allreduce`` for ever; 1 run in 4 here). `Liggghts.command` gives
    such a ``set`` a ``set`` with a number on an empty group just before, from the same stack depth,
    which leaves a valid value in that place (6 of 6 runs then pass);
  - the first run on a triclinic granular box reads uninitialised heap memory in
    ``AtomVecSphere::pack_border_vel`` and dies in ``MPI_Sendrecv`` with "invalid rank" (most runs here).
    With ``MALLOC_PERTURB_=255`` glibc fills every allocation with zeros, and it passes every time:
    `LiggghtsProcess` starts its child with it, and ``reftri liggghts`` under mpirun re-executes each
    rank with it before MPI starts (`reexec_with_zeroed_heap`).
* For a ``mesh/surface/stress/servo`` fix, global vector components 1-3
  (``extract_fix(id, 0..2)``) are the force of the particles on the mesh,
  4-6 the torque, 7-9 the current centre (``com`` plus the servo's
  displacement); ``mesh/surface/stress`` has 1-6 only (no position: a
  ``move/mesh linear`` mesh's position follows from its velocity).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import multiprocessing
import os
import re
import signal
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

PathLike = Union[str, "os.PathLike[str]"]

__all__ = [
    "LiggghtsError",
    "Liggghts",
    "LiggghtsProcess",
    "find_library",
    "library_available",
    "read_input_variables",
    "screen_tail",
    "ATOM_FIELDS",
    "STATE_COLUMNS",
    "unpack_state",
    "unwrap",
    "on_process_exit",
]

DEFAULT_LIBRARY = "/usr/lib/x86_64-linux-gnu/libliggghts.so.3"
LIBRARY_ENV = "REFTRI_LIGGGHTS_LIB"

#: per-atom fields known to `Liggghts.gather`: name -> (kind, columns);
#: kind "i" = int*, "d" = double*, "d2" = double** (atom_style granular).
ATOM_FIELDS: Dict[str, Tuple[str, int]] = {
    "id": ("i", 1),
    "type": ("i", 1),
    "mask": ("i", 1),
    "radius": ("d", 1),
    "rmass": ("d", 1),
    "density": ("d", 1),
    "x": ("d2", 3),
    "v": ("d2", 3),
    "f": ("d2", 3),
    "omega": ("d2", 3),
    "torque": ("d2", 3),
    "image": ("i", 1),
}

#: columns of a packed particle state (`Liggghts.local_state`): float64, one row per particle
STATE_COLUMNS = ("id", "x", "y", "z", "vx", "vy", "vz", "radius", "image", "coordination")

# image flags of LIGGGHTS 3.8 (32-bit imageint): 10 bits per dimension, offset 512
_IMGMASK, _IMGMAX, _IMGBITS = 1023, 512, 10

#: thermo keywords whose compute `Liggghts.invoke_computes` may invoke between runs: the temperature only.
#: (Pressure and potential energy need the virial or energy tallied on that step, which LIGGGHTS checks
#: with an error that ends the process; they are current after a run only when the thermo output has them.)
_THERMO_COMPUTES = {"thermo_temp": ("temp", "ke")}

_NO_GROUP = b"__reftri_no_such_group__"
_SET_WITH_VARIABLE = re.compile(r"^\s*set\s.*\sv_\w")
_opened_in_this_process = False


class LiggghtsError(RuntimeError):
    """A LIGGGHTS call failed; the message includes the screen file's tail."""


# --------------------------------------------------------------------- library
def find_library() -> Optional[str]:
    """Path of the LIGGGHTS shared library, or None if it is absent.

    Looks at ``$REFTRI_LIGGGHTS_LIB``, then Debian's path, then the linker's
    search (``ctypes.util.find_library('liggghts')``).
    """
    env = os.environ.get(LIBRARY_ENV)
    if env:
        return env if os.path.exists(env) else None
    if os.path.exists(DEFAULT_LIBRARY):
        return DEFAULT_LIBRARY
    return ctypes.util.find_library("liggghts")


def library_available() -> bool:
    """True if the shared library can be found (it is not loaded)."""
    return find_library() is not None


def _load(path: Optional[str]) -> ctypes.CDLL:
    path = path or find_library()
    if path is None:
        raise LiggghtsError(
            "libliggghts not found: install Debian's liggghts package or set "
            f"${LIBRARY_ENV} to the shared library")
    lib = ctypes.CDLL(path)
    vp, cp, ci = ctypes.c_void_p, ctypes.c_char_p, ctypes.c_int
    lib.lammps_open_no_mpi.argtypes = [ci, ctypes.POINTER(cp), ctypes.POINTER(vp)]
    lib.lammps_open_no_mpi.restype = None
    lib.lammps_open.argtypes = [ci, ctypes.POINTER(cp), vp, ctypes.POINTER(vp)]
    lib.lammps_open.restype = None
    lib.lammps_extract_compute.argtypes = [vp, cp, ci, ci]
    lib.lammps_extract_compute.restype = vp
    lib.lammps_close.argtypes = [vp]
    lib.lammps_close.restype = None
    lib.lammps_file.argtypes = [vp, cp]
    lib.lammps_file.restype = None
    lib.lammps_command.argtypes = [vp, cp]
    lib.lammps_command.restype = vp          # internal buffer: never freed
    lib.lammps_free.argtypes = [vp]
    lib.lammps_free.restype = None
    lib.lammps_extract_global.argtypes = [vp, cp]
    lib.lammps_extract_global.restype = vp
    lib.lammps_extract_atom.argtypes = [vp, cp]
    lib.lammps_extract_atom.restype = vp
    lib.lammps_extract_variable.argtypes = [vp, cp, cp]
    lib.lammps_extract_variable.restype = vp
    lib.lammps_extract_fix.argtypes = [vp, cp, ci, ci, ci, ci]
    lib.lammps_extract_fix.restype = vp
    lib.lammps_get_natoms.argtypes = [vp]
    lib.lammps_get_natoms.restype = ci
    lib.lammps_gather_atoms.argtypes = [vp, cp, ci, ci, vp]
    lib.lammps_gather_atoms.restype = None
    return lib


def screen_tail(path: Optional[PathLike], lines: int = 25) -> str:
    """Last `lines` lines of a screen or log file ('' if unreadable)."""
    if path is None:
        return ""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - 64 * 1024))
            text = f.read().decode("utf-8", "replace")
    except OSError:
        return ""
    return "\n".join(text.splitlines()[-lines:])


def _error_lines(text: str) -> str:
    """ERROR lines of a screen text, else the text itself."""
    errs = [l for l in text.splitlines() if "ERROR" in l]
    return "\n".join(errs) if errs else text


# ------------------------------------------------------------- process plumbing
#: glibc fills each allocated block with (value ^ 0xff): 255 gives zeros, as fresh pages are
ZEROED_HEAP = ("MALLOC_PERTURB_", "255")


def heap_is_zeroed() -> bool:
    """Whether this process started with `ZEROED_HEAP` (glibc reads it once, at start-up)."""
    return os.environ.get(ZEROED_HEAP[0]) == ZEROED_HEAP[1]


def reexec_with_zeroed_heap() -> None:
    """Execute this process again (same pid, same command line) with `ZEROED_HEAP` set, unless it has it.

    For an MPI rank, before MPI is initialised (the launcher knows the rank by its pid and environment,
    both kept). See the module docstring for why LIGGGHTS needs it."""
    import sys

    if heap_is_zeroed() or os.environ.get("REFTRI_REEXECUTED"):
        return
    env = dict(os.environ)
    env[ZEROED_HEAP[0]] = ZEROED_HEAP[1]
    env["REFTRI_REEXECUTED"] = "1"
    for f in (sys.stdout, sys.stderr):
        f.flush()
    os.execve(sys.executable, list(sys.orig_argv), env)


_libc = ctypes.CDLL(None)
_EXIT_CALLBACK = ctypes.CFUNCTYPE(None, ctypes.c_int, ctypes.c_void_p)
_exit_callbacks: List[Any] = []  # keeps the ctypes callbacks alive


def screen_to_file(path: PathLike) -> int:
    """Point this process's stdout (fd 1) at `path`, C stdio line-buffered; returns a copy of the old fd 1.

    LIGGGHTS without ``-screen`` writes its screen to C ``stdout`` (rank 0); line-buffered, every line is in
    the file before an ``MPI_Abort`` can kill the process. Python's own ``sys.stdout`` is re-opened on the
    returned descriptor, so that the caller's messages still reach the terminal.
    """
    import sys

    sys.stdout.flush()
    saved = os.dup(1)
    fd = os.open(os.fspath(path), os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    os.dup2(fd, 1)
    os.close(fd)
    stdout = ctypes.c_void_p.in_dll(_libc, "stdout")
    _libc.setvbuf.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_int, ctypes.c_size_t]
    _libc.setvbuf(stdout, None, 1, 0)  # _IOLBF
    sys.stdout = open(saved, "w", buffering=1, closefd=False)
    return saved


def on_process_exit(callback: Any) -> None:
    """Call ``callback(status)`` when C ``exit()`` ends this process (LIGGGHTS' ``error->all``).

    glibc's ``on_exit``: the handler runs inside ``exit()``, after LIGGGHTS has closed its files and called
    ``MPI_Finalize`` (no MPI call is allowed any more), with the Python interpreter still alive, so the
    caller can report the error and close its Tracker. Exceptions in `callback` are printed and ignored.
    """
    def handler(status: int, _arg: Any) -> None:
        try:
            callback(int(status))
        except BaseException as exc:  # noqa: BLE001 - nothing may escape into C
            try:
                import sys
                sys.stderr.write(f"reftri: error while reporting the exit: {exc}\n")
                sys.stderr.flush()
            except Exception:
                pass

    cb = _EXIT_CALLBACK(handler)
    _exit_callbacks.append(cb)
    _libc.on_exit.argtypes = [_EXIT_CALLBACK, ctypes.c_void_p]
    _libc.on_exit(cb, None)


def thermo_computes(formula: str) -> List[str]:
    """Ids of the thermo computes a formula's thermo keywords read (``ke`` -> ``thermo_temp`` ...)."""
    words = set(re.findall(r"[A-Za-z_][A-Za-z0-9_]*", formula))
    return [cid for cid, keys in _THERMO_COMPUTES.items() if words.intersection(keys)]


# ---------------------------------------------------------------- particle state
def decode_image(image: np.ndarray) -> np.ndarray:
    """Packed image flags (int32, `STATE_COLUMNS`' ``image``) -> (N, 3) int64 ``ix iy iz``."""
    img = np.asarray(image).astype(np.int64)
    return np.stack([(img & _IMGMASK) - _IMGMAX, ((img >> _IMGBITS) & _IMGMASK) - _IMGMAX,
                     (img >> (2 * _IMGBITS)) - _IMGMAX], axis=1)


def unwrap(x: np.ndarray, image: np.ndarray, cell: Mapping[str, Any]) -> np.ndarray:
    """Unwrapped positions x + image . (cell vectors), orthogonal or tilted (LAMMPS' ``domain->unmap``).

    ``a = (lx, 0, 0)``, ``b = (xy, ly, 0)``, ``c = (xz, yz, lz)``; image flags are zero in non-periodic
    dimensions (LIGGGHTS only changes them when it remaps across a periodic boundary).
    """
    img = np.asarray(image, dtype=np.float64)
    lx, ly, lz = (cell["xhi"] - cell["xlo"], cell["yhi"] - cell["ylo"], cell["zhi"] - cell["zlo"])
    out = np.array(x, dtype=np.float64, copy=True)
    if not img.any():
        return out
    # in LIGGGHTS' order of additions (dump xu yu zu), so that both agree to the last bit
    out[:, 0] += img[:, 0] * lx
    out[:, 0] += img[:, 1] * cell["xy"]
    out[:, 0] += img[:, 2] * cell["xz"]
    out[:, 1] += img[:, 1] * ly
    out[:, 1] += img[:, 2] * cell["yz"]
    out[:, 2] += img[:, 2] * lz
    return out


def id_order(ids: np.ndarray) -> np.ndarray:
    """The permutation that sorts `ids` (unique; `LiggghtsError` names duplicates).

    Dense ids (the usual case: 1..N with a few deleted or inserted) are placed by a counting pass, O(N);
    sparse ones are sorted (O(N log N))."""
    ids = np.asarray(ids, dtype=np.int64)
    n = ids.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    lo, hi = int(ids.min()), int(ids.max())
    if hi - lo < 4 * n + 1024:
        slot = np.full(hi - lo + 1, -1, dtype=np.int64)
        slot[ids - lo] = np.arange(n)
        order = slot[slot >= 0]
        if order.shape[0] == n:
            return order
    order = np.argsort(ids, kind="stable")
    s = ids[order]
    dup = np.flatnonzero(s[1:] == s[:-1])
    if dup.size:
        raise LiggghtsError("duplicate atom ids: " + ", ".join(str(int(i)) for i in np.unique(s[dup])[:10]))
    return order


def unpack_state(columns: np.ndarray) -> Dict[str, np.ndarray]:
    """`STATE_COLUMNS` as rows of a (10, N) array (particles in any order, e.g. several ranks' side by
    side) -> arrays sorted by id: ``id`` (int64), ``x``, ``v`` (N, 3), ``radius``, ``image`` (N, 3) int64 and
    ``coordination`` (float, NaN where no contact count was read). Raises `LiggghtsError` on duplicate ids."""
    columns = np.asarray(columns, dtype=np.float64).reshape(len(STATE_COLUMNS), -1)
    ids = columns[0].astype(np.int64)
    order = id_order(ids)
    c = np.take(columns, order, axis=1)
    return {"id": ids[order], "x": c[1:4].T.copy(), "v": c[4:7].T.copy(), "radius": c[7].copy(),
            "image": decode_image(c[8]), "coordination": c[9].copy()}


# ------------------------------------------------------------- input variables
_VAR_RE = re.compile(r"^\s*variable\s+(\S+)\s+(\S+)\s*(.*?)\s*$")


def _strip_comment(line: str) -> str:
    out, quote = [], None
    for ch in line:
        if quote:
            if ch == quote:
                quote = None
        elif ch in "\"'":
            quote = ch
        elif ch == "#":
            break
        out.append(ch)
    return "".join(out)


def _logical_lines(text: str) -> List[str]:
    lines, buf = [], ""
    for raw in text.splitlines():
        line = _strip_comment(raw).rstrip()
        if line.endswith("&"):
            buf += line[:-1] + " "
            continue
        lines.append(buf + line)
        buf = ""
    if buf:
        lines.append(buf)
    return lines


def read_input_variables(path: PathLike, overrides: Optional[Mapping[str, Any]] = None,
                         _depth: int = 0, _out: Optional[Dict[str, Tuple[str, str]]] = None,
                         _fixed: Optional[set] = None) -> Dict[str, Tuple[str, str]]:
    """Variables an input file defines, without running it.

    Returns ``{name: (style, value)}`` with LIGGGHTS' precedence: an
    index-style variable keeps its first value and a ``-var`` override (given
    here as `overrides`) beats it; equal/atom/string definitions replace
    earlier ones.  Values are the raw text (equal-style formulas are not
    evaluated); ``include`` files are followed, their path substituted from
    the index/string values known so far (relative paths: from the current
    directory as LIGGGHTS does, else from the including file's directory).
    Lines inside ``if`` strings are not seen.  Use it e.g. to learn
    ``nout`` before running, or `Liggghts.variable` for a live value.
    """
    out: Dict[str, Tuple[str, str]] = {} if _out is None else _out
    fixed: set = set() if _fixed is None else _fixed
    if _depth == 0:
        for k, v in (overrides or {}).items():
            out[str(k)] = ("index", str(v))
            fixed.add(str(k))
    path = Path(path)
    text = path.read_text()

    def subst(t: str) -> Optional[str]:
        def rep(m: "re.Match[str]") -> str:
            name = m.group(1) or m.group(2)
            if name not in out or out[name][0] not in ("index", "string", "loop", "world"):
                raise KeyError(name)
            return out[name][1]
        try:
            return re.sub(r"\$\{(\w+)\}|\$(\w)", rep, t)
        except KeyError:
            return None

    for line in _logical_lines(text):
        words = line.split()
        if len(words) >= 2 and words[0] == "include" and _depth < 8:
            inc = subst(words[1])
            if inc is None:
                continue
            cand = [Path(inc)] if os.path.isabs(inc) else [Path(inc), path.parent / inc]
            for c in cand:
                if c.is_file():
                    read_input_variables(c, None, _depth + 1, out, fixed)
                    break
            continue
        m = _VAR_RE.match(line)
        if not m:
            continue
        name, style, rest = m.groups()
        if style == "delete":
            out.pop(name, None)
            fixed.discard(name)
            continue
        if name in fixed and style in ("index", "loop", "world", "universe", "uloop"):
            continue
        value = rest.strip()
        if len(value) >= 2 and value[0] == value[-1] and value[0] in "\"'":
            value = value[1:-1]
        if style in ("index", "loop"):
            value = value.split()[0] if value and value[0] not in "\"'" else value
            fixed.add(name)
        elif style in ("equal", "atom"):
            value = " ".join(value.split())
        out[name] = (style, value)
    return out


# ------------------------------------------------------------------ in-process
class Liggghts:
    """One LIGGGHTS instance in this process (via ``lammps_open_no_mpi``).

    Parameters
    ----------
    screen, log : files for LIGGGHTS' screen output and log (``"none"`` is
        refused for the screen: it segfaults once an STL mesh is read).
    args : further command-line arguments, e.g. ``["-echo", "screen"]``.
    variables : ``-var NAME VALUE`` pairs (set index-style variables).
    library : path of the shared library (default: `find_library`).
    allow_reopen : allow a second instance in the same process (noisy and
        untested by LIGGGHTS; prefer a fresh process).

    An input error terminates this process with status 1 (see module doc);
    the message is then in `screen` and `log` only.  Use `LiggghtsProcess`
    when that must become a Python exception.
    """

    def __init__(self, screen: PathLike = "screen.liggghts", log: PathLike = "log.liggghts",
                 args: Sequence[str] = (), variables: Optional[Mapping[str, Any]] = None,
                 library: Optional[str] = None, allow_reopen: bool = False, comm: Any = None,
                 screen_to_stdout: bool = False) -> None:
        global _opened_in_this_process
        if str(screen).strip().lower() == "none":
            raise LiggghtsError("screen='none' makes LIGGGHTS segfault when it reads an STL "
                                "mesh; give a file name")
        if _opened_in_this_process and not allow_reopen:
            raise LiggghtsError("LIGGGHTS was already opened in this process; run each session "
                                "in a fresh process (LiggghtsProcess) or pass allow_reopen=True")
        self.screen = os.fspath(screen)
        self.log = os.fspath(log)
        self.comm = comm
        self.rank = 0 if comm is None else int(comm.Get_rank())
        self.size = 1 if comm is None else int(comm.Get_size())
        for p in (self.screen, self.log):
            d = os.path.dirname(os.path.abspath(p))
            if not os.path.isdir(d):
                raise LiggghtsError(f"directory of {p!r} does not exist")
        self._lib = _load(library)
        #: a copy of the process's stdout before the screen took it over (`screen_to_stdout`), else None
        self.stdout_fd: Optional[int] = None
        if screen_to_stdout:
            argv: List[str] = ["reftri", "-log", self.log]
            if self.rank == 0:
                self.stdout_fd = screen_to_file(self.screen)
        else:
            argv = ["reftri", "-screen", self.screen, "-log", self.log]
        self._known_vars: set = set()
        self._own: set = set()  # variables and computes this object defined (gone after `clear`)
        self.periodic: List[Optional[bool]] = [True, True, True]  # LIGGGHTS' default boundary p p p
        self.deform_remap: Dict[str, str] = {}  # fix deform id -> its remap keyword (x, v or none)
        self.deform_commands: Dict[str, str] = {}  # fix deform id -> its command (for the box's rate)
        self._var_values: Dict[str, str] = {str(k): str(v) for k, v in (variables or {}).items()}
        for k, v in (variables or {}).items():
            argv += ["-var", str(k), str(v)]
            self._known_vars.add(str(k))
        argv += [str(a) for a in args]
        for i, a in enumerate(argv[:-2]):
            if a in ("-var", "-v"):
                self._known_vars.add(argv[i + 1])
                self._var_values.setdefault(argv[i + 1], argv[i + 2])
        self._argv_keep = [a.encode() for a in argv]
        c_argv = (ctypes.c_char_p * len(argv))(*self._argv_keep)
        handle = ctypes.c_void_p()
        if comm is None:
            self._lib.lammps_open_no_mpi(len(argv), c_argv, ctypes.byref(handle))
        else:
            from mpi4py import MPI

            self._lib.lammps_open(len(argv), c_argv, ctypes.c_void_p(MPI._handleof(comm)), ctypes.byref(handle))
        if not handle.value:
            raise LiggghtsError("lammps_open returned no instance\n" + screen_tail(self.screen))
        self._h: Optional[ctypes.c_void_p] = handle
        _opened_in_this_process = True

    # ------------------------------------------------------------ life cycle
    def close(self) -> None:
        """Destroy the instance (closes dump, log and screen files)."""
        if self._h is not None:
            self._lib.lammps_close(self._h)
            self._h = None

    def __enter__(self) -> "Liggghts":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._h is None

    def _handle(self) -> ctypes.c_void_p:
        if self._h is None:
            raise LiggghtsError("LIGGGHTS instance is closed")
        return self._h

    # -------------------------------------------------------------- commands
    def command(self, cmd: str) -> None:
        """Execute one input line (blocks until a ``run`` has ended).

        A wrong command ends the process (exit(1)); only simple checks are
        made here: no embedded newline (use `commands`), and ``variable``
        definitions are recorded for `variable`.
        """
        if "\n" in cmd.strip():
            raise LiggghtsError("command() takes one line; use commands() for several")
        self._note_variables(cmd)
        h = self._handle()
        if _SET_WITH_VARIABLE.match(cmd):
            # LIGGGHTS 3.8 tests a value the `set` command object never assigned when the value is a variable
            # (an uninitialised member, on the stack): a `set` with a number just before, from here (the same
            # stack depth), leaves a valid value there. See the module docstring.
            self.define("reftri_none_", "group reftri_none_ id 0")
            self._lib.lammps_command(h, b"set group reftri_none_ diameter 1.0")
        self._lib.lammps_command(h, cmd.strip().encode())
        self._note_state(cmd)

    def commands(self, lines: Union[str, Iterable[str]]) -> None:
        """Execute several lines (a string with newlines, or an iterable)."""
        if isinstance(lines, str):
            lines = _logical_lines(lines)
        for line in lines:
            if line.strip():
                self.command(line)

    def file(self, path: PathLike) -> None:
        """Run an input file (``lammps_file``); relative paths inside it are
        resolved from the current working directory, as for ``liggghts -in``."""
        p = os.fspath(path)
        if not os.path.isfile(p):
            raise LiggghtsError(f"input file {p!r} does not exist")
        try:
            self._known_vars.update(read_input_variables(p, self._var_values))
        except (OSError, UnicodeDecodeError):
            pass
        self._lib.lammps_file(self._handle(), p.encode())

    def run(self, n: int, pre: bool = True, post: bool = False) -> None:
        """``run n`` (``pre no`` skips the ~3 ms set-up: only valid when
        nothing changed since the previous run)."""
        n = int(n)
        if n < 0:
            raise LiggghtsError("run needs n >= 0")
        self.command(f"run {n} pre {'yes' if pre else 'no'} post {'yes' if post else 'no'}")

    def _note_state(self, cmd: str) -> None:
        """What the library does not tell: the periodicity (``boundary``, ``change_box ... boundary``,
        unknown after ``read_restart``), and that ``clear`` deleted this object's own definitions."""
        words = _strip_comment(cmd).split()
        if not words:
            return
        if words[0] == "clear":
            self._own.clear()
            self.periodic = [True, True, True]
            self.deform_remap.clear()
            self.deform_commands.clear()
        elif words[0] == "fix" and len(words) >= 4 and words[3] == "deform":
            remap = words[words.index("remap") + 1] if "remap" in words[4:-1] else "x"
            self.deform_remap[words[1]] = remap
            text = _strip_comment(cmd)
            try:  # expanded once, now, as LIGGGHTS just read it (rank 0 gets the text)
                self.deform_commands[words[1]] = self.expand(text) if "$" in text else text
            except LiggghtsError:
                self.deform_commands[words[1]] = ""
        elif words[0] == "unfix" and len(words) >= 2:
            self.deform_remap.pop(words[1], None)
            self.deform_commands.pop(words[1], None)
        elif words[0] == "boundary" and len(words) >= 4:
            self.periodic = [None if "$" in w else w == "p" for w in words[1:4]]
        elif words[0] == "change_box" and "boundary" in words:
            i = words.index("boundary")
            if len(words) >= i + 4 and all("$" not in w for w in words[i + 1:i + 4]):
                self.periodic = [w == "p" for w in words[i + 1:i + 4]]
            else:
                self.periodic = [None, None, None]
        elif words[0] == "read_restart":
            self.periodic = [None, None, None]

    def _note_variables(self, cmd: str) -> None:
        m = _VAR_RE.match(_strip_comment(cmd))
        if m:
            if m.group(2) == "delete":
                self._known_vars.discard(m.group(1))
            else:
                self._known_vars.add(m.group(1))

    # --------------------------------------------------------------- globals
    def natoms(self) -> int:
        """Total number of particles (``extract_global("natoms")``, int64)."""
        p = self._lib.lammps_extract_global(self._handle(), b"natoms")
        return int(ctypes.cast(p, ctypes.POINTER(ctypes.c_int64))[0])

    def nlocal(self) -> int:
        """Particles owned by this process (int)."""
        p = self._lib.lammps_extract_global(self._handle(), b"nlocal")
        return int(ctypes.cast(p, ctypes.POINTER(ctypes.c_int))[0])

    def extract_global(self, name: str) -> Union[float, int]:
        """A global: ``dt``, ``box[xyz]lo/hi``, ``sub*``: float; ``natoms``,
        ``nlocal``, ``nghost``, ``proc*``, ``myloc*``, ``ago``: int."""
        p = self._lib.lammps_extract_global(self._handle(), name.encode())
        if not p:
            raise LiggghtsError(f"unknown global {name!r}")
        if name == "natoms":
            return int(ctypes.cast(p, ctypes.POINTER(ctypes.c_int64))[0])
        if name == "dt" or name.startswith(("box", "sub")):
            return float(ctypes.cast(p, ctypes.POINTER(ctypes.c_double))[0])
        return int(ctypes.cast(p, ctypes.POINTER(ctypes.c_int))[0])

    def box(self) -> np.ndarray:
        """Box bounds as a (3, 2) array [[xlo, xhi], [ylo, yhi], [zlo, zhi]]."""
        return np.array([[self.extract_global(f"box{a}{s}") for s in ("lo", "hi")] for a in "xyz"])

    # -------------------------------------------------------------- variables
    def extract_variable(self, name: str) -> float:
        """Value of an equal-style variable (evaluated now).

        Raises `LiggghtsError` for unknown names and for other styles (index,
        string, atom...: use `variable` or `extract_atom_variable`).  Between
        runs, a formula using a compute that is not current is an input error
        (process exit); fix values (``f_ID``) and thermo keywords are safe.
        """
        p = self._lib.lammps_extract_variable(self._handle(), name.encode(), _NO_GROUP)
        if not p:
            raise LiggghtsError(f"{name!r} is not an equal-style variable (or does not exist)")
        try:
            return float(ctypes.cast(p, ctypes.POINTER(ctypes.c_double))[0])
        finally:
            self._lib.lammps_free(p)

    def extract_variables(self, names: Sequence[str]) -> List[float]:
        """Several equal-style variables at once (one round trip through `LiggghtsProcess`)."""
        return [self.extract_variable(n) for n in names]

    def extract_atom_variable(self, name: str, group: str = "all") -> Tuple[np.ndarray, np.ndarray]:
        """Atom-style variable: ``(ids, values)`` sorted by id (0 outside `group`)."""
        h = self._handle()
        ids = self._local("id")
        p = self._lib.lammps_extract_variable(h, name.encode(), group.encode())
        if not p:
            raise LiggghtsError(f"{name!r} is not an atom-style variable or group {group!r} "
                                "does not exist")
        try:
            vals = np.ctypeslib.as_array(ctypes.cast(p, ctypes.POINTER(ctypes.c_double)),
                                         shape=(ids.shape[0],)).copy()
        finally:
            self._lib.lammps_free(p)
        order = np.argsort(ids, kind="stable")
        return ids[order], vals[order]

    def variable(self, name: str) -> str:
        """Text value of any variable style (index, string, equal, ...).

        Equal-style ones are evaluated through `extract_variable`; others are
        written with ``print "${name}" file ...`` to a temporary file.  Since
        a missing variable would end the process, only names this object has
        seen defined (``-var``, `command`, `file`) are accepted; else KeyError.
        """
        h = self._handle()
        p = self._lib.lammps_extract_variable(h, name.encode(), _NO_GROUP)
        if p:
            try:
                return repr(float(ctypes.cast(p, ctypes.POINTER(ctypes.c_double))[0]))
            finally:
                self._lib.lammps_free(p)
        if name not in self._known_vars or not re.fullmatch(r"[A-Za-z0-9_]+", name):
            raise KeyError(f"variable {name!r} is not known to be defined")
        fd, tmp = tempfile.mkstemp(prefix="reftri_var_", suffix=".txt")
        os.close(fd)
        try:
            self._lib.lammps_command(h, f'print "${{{name}}}" file {tmp} screen no'.encode())
            with open(tmp) as f:
                return f.read().rstrip("\n")
        finally:
            os.unlink(tmp)

    def expand(self, text: str) -> str:
        """`text` with LIGGGHTS' own substitution of ``${name}``, ``$x`` and ``$(expression)``.

        Done by ``print "text" file F screen no`` (rank 0 writes F; the text also goes to the log). A name
        that is not defined ends the process, as in an input: callers expand only what the input itself
        would. Text holding both quote characters cannot be expanded this way (LiggghtsError).
        """
        if "$" not in text:
            return text
        if '"' in text and "'" in text:
            raise LiggghtsError(f"cannot expand text with both quote characters: {text!r}")
        q = "'" if '"' in text else '"'
        fd, tmp = tempfile.mkstemp(prefix="reftri_expand_", suffix=".txt")
        os.close(fd)
        try:
            self._lib.lammps_command(self._handle(), f"print {q}{text}{q} file {tmp} screen no".encode())
            if self.rank != 0:
                return ""
            with open(tmp) as f:
                return f.read().rstrip("\n")
        finally:
            os.unlink(tmp)

    def define(self, name: str, definition: str) -> None:
        """Define this object's own variable or compute once (again after a ``clear``): e.g.
        ``define("reftri_time_", "variable reftri_time_ equal time")``."""
        if name not in self._own:
            self._lib.lammps_command(self._handle(), definition.encode())
            self._own.add(name)

    def step(self) -> int:
        """The current timestep (``ntimestep``, int64)."""
        p = self._lib.lammps_extract_global(self._handle(), b"ntimestep")
        return int(ctypes.cast(p, ctypes.POINTER(ctypes.c_int64))[0])

    def elapsed_time(self) -> float:
        """The elapsed simulation time (thermo keyword ``time``: follows ``timestep`` changes; 0 after
        ``reset_timestep 0``)."""
        self.define("reftri_time_", "variable reftri_time_ equal time")
        return self.extract_variable("reftri_time_")

    def cell(self) -> Dict[str, Any]:
        """The simulation box as data: ``xlo xhi ylo yhi zlo zhi`` and the tilts ``xy xz yz`` (floats), and
        ``periodic_x/y/z`` (bool, or None when unknown: after ``read_restart``)."""
        out: Dict[str, Any] = {}
        for a in "xyz":
            for side in ("lo", "hi"):
                out[f"{a}{side}"] = float(self.extract_global(f"box{a}{side}"))
        for t in ("xy", "xz", "yz"):
            self.define(f"reftri_{t}_", f"variable reftri_{t}_ equal {t}")
            out[t] = self.extract_variable(f"reftri_{t}_")
        for a, per in zip("xyz", self.periodic):
            out[f"periodic_{a}"] = per
        # velocities of atoms remapped across a periodic face are shifted by the box's rate (fix deform
        # ... remap v): they belong to the wrapped positions
        out["remap_v"] = "v" in self.deform_remap.values()
        out["rate"] = self._deform_rate(out)
        return out

    def _deform_rate(self, box: Mapping[str, Any]) -> Optional[List[List[float]]]:
        """dH/dt of the box (H: columns a, b, c) from the active ``fix deform`` commands, as far as they say it
        in closed form: ``x|y|z trate R``, ``xy|xz|yz erate R`` (d(xy)/dt = R ly, R lz for xz, yz: the
        perpendicular length, constant under shear) and ``trate R``, and ``vel V`` with ``units box``. None if
        any parameter is of another style (the frame source then takes the backward difference of the box)."""
        rate = np.zeros((3, 3))
        lengths = {"x": box["xhi"] - box["xlo"], "y": box["yhi"] - box["ylo"], "z": box["zhi"] - box["zlo"]}
        where = {"x": (0, 0), "y": (1, 1), "z": (2, 2), "xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}
        perpendicular = {"xy": "y", "xz": "z", "yz": "z"}
        for cmd in self.deform_commands.values():
            words = cmd.split()
            if len(words) < 5 or "$" in cmd:
                return None
            units_box = "units" in words and words[words.index("units") + 1:words.index("units") + 2] == ["box"]
            i = 5
            while i < len(words):
                w = words[i]
                if w in ("remap", "flip", "units"):
                    i += 2
                    continue
                if w not in where or i + 2 >= len(words) + 1:
                    return None
                style = words[i + 1]
                try:
                    value = float(words[i + 2])
                except (IndexError, ValueError):
                    return None
                r, c = where[w]
                current = lengths[w] if len(w) == 1 else box[w]
                if style == "trate":
                    rate[r, c] = value * current
                elif style == "erate" and len(w) == 2:
                    rate[r, c] = value * lengths[perpendicular[w]]
                elif style == "vel" and units_box:
                    rate[r, c] = value
                else:
                    return None
                i += 3
        return rate.tolist()

    def invoke_computes(self, ids: Sequence[str]) -> List[str]:
        """Make these computes current at this step (``lammps_extract_compute`` invokes a compute that is
        not), so that variables using them evaluate between runs. Global scalar, then global vector, then
        per-atom vector are tried; returns the ids that exist."""
        h = self._handle()
        found = []
        for cid in ids:
            for style, kind in ((0, 0), (0, 1), (1, 1), (1, 2)):
                if self._lib.lammps_extract_compute(h, cid.encode(), style, kind):
                    found.append(cid)
                    break
        return found

    def local_state(self, coordination_compute: Optional[str] = None) -> np.ndarray:
        """This rank's particles as a (10, n_local) float64 array, one row per `STATE_COLUMNS` entry (ids
        and packed image flags are exact in float64), in local order: contiguous rows, so that ranks' blocks
        are gathered and joined without strided copies. ``coordination`` is the per-atom compute
        `coordination_compute` (invoked if not current), NaN without one."""
        n = self.nlocal()
        out = np.empty((len(STATE_COLUMNS), n), dtype=np.float64)
        out[9] = np.nan
        if coordination_compute:
            # invoked on every rank, also one without particles: a compute may communicate
            p = self._lib.lammps_extract_compute(self._handle(), coordination_compute.encode(), 1, 1)
            if not p:
                raise LiggghtsError(f"compute {coordination_compute!r} is not a per-atom vector compute")
            if n:
                out[9] = np.ctypeslib.as_array(ctypes.cast(p, ctypes.POINTER(ctypes.c_double)), shape=(n,))
        if n == 0:
            return out
        out[0] = self._view("id", n)
        out[1:4] = self._view("x", n).T
        out[4:7] = self._view("v", n).T
        out[7] = self._view("radius", n)
        out[8] = self._view("image", n)
        return out

    def gather_state(self, coordination_compute: Optional[str] = None) -> np.ndarray:
        """All particles as a (10, N) `STATE_COLUMNS` array, on one process (`local_state`; the MPI
        version is `reftri.sim.liggghts_mpi.MpiSession.gather_state`)."""
        if self.nlocal() != self.natoms():
            raise LiggghtsError("gather_state() on one rank of several: use the MPI session")
        return self.local_state(coordination_compute)

    def snapshot(self, coordination_compute: Optional[str] = None, computes: Sequence[str] = (),
                 variables: Sequence[str] = ()) -> Dict[str, Any]:
        """Everything a frame needs, in one call (one round trip to a child process, one broadcast under
        MPI): ``step``, ``time`` (elapsed), ``cell``, ``values`` of the equal-style `variables` (after
        invoking `computes`), and ``state``: this rank's `local_state` (`unpack_state` sorts it)."""
        if computes:
            self.invoke_computes(computes)
        out: Dict[str, Any] = {"step": self.step(), "time": self.elapsed_time(), "cell": self.cell(),
                               "values": [self.extract_variable(v) for v in variables],
                               "state": self.local_state(coordination_compute)}
        return out

    def variable_int(self, name: str) -> int:
        """Integer value of a variable (e.g. ``reftri_every``, steps between
        output steps); raises if it is not integral."""
        v = float(self.variable(name))
        if not np.isfinite(v) or v != round(v):
            raise LiggghtsError(f"variable {name!r} = {v!r} is not an integer")
        return int(round(v))

    def extract_fix(self, fix_id: str, index: Optional[int] = None) -> float:
        """A global scalar (``index=None``) or vector component (0-based) of
        a fix, e.g. ``extract_fix("left", 6)`` = ``f_left[7]``, the x of a
        servo wall's centre; ``extract_fix("top", 1)`` = y force on a mesh.
        Raises for an unknown fix id (checked: NULL is returned); an index
        past the fix's vector is not checked by the library (0-8 for a servo
        mesh, 0-5 for mesh/surface/stress)."""
        h = self._handle()
        if index is None:
            p = self._lib.lammps_extract_fix(h, fix_id.encode(), 0, 0, 0, 0)
        else:
            p = self._lib.lammps_extract_fix(h, fix_id.encode(), 0, 1, int(index), 0)
        if not p:
            raise LiggghtsError(f"fix {fix_id!r} has no such global value")
        try:
            return float(ctypes.cast(p, ctypes.POINTER(ctypes.c_double))[0])
        finally:
            self._lib.lammps_free(p)

    # ------------------------------------------------------------ particles
    def _view(self, name: str, n: int) -> np.ndarray:
        """A numpy view (no copy) of a local per-atom array: valid until LIGGGHTS runs again."""
        kind, cols = ATOM_FIELDS[name]
        p = self._lib.lammps_extract_atom(self._handle(), name.encode())
        if not p:
            raise LiggghtsError(f"atom style has no field {name!r}")
        if kind == "i":
            return np.ctypeslib.as_array(ctypes.cast(p, ctypes.POINTER(ctypes.c_int)), shape=(n,))
        if kind == "d":
            return np.ctypeslib.as_array(ctypes.cast(p, ctypes.POINTER(ctypes.c_double)), shape=(n,))
        rows = ctypes.cast(p, ctypes.POINTER(ctypes.POINTER(ctypes.c_double)))
        return np.ctypeslib.as_array(rows[0], shape=(n, cols))

    def _local(self, name: str, n: Optional[int] = None) -> np.ndarray:
        if name not in ATOM_FIELDS:
            raise LiggghtsError(f"unknown per-atom field {name!r}; known: {sorted(ATOM_FIELDS)}")
        kind, cols = ATOM_FIELDS[name]
        h = self._handle()
        if n is None:
            n = self.nlocal()
        if n == 0:  # (a rank without particles may have no arrays yet)
            return np.zeros((0,) if cols == 1 else (0, cols),
                            dtype=np.int64 if kind == "i" else np.float64)
        p = self._lib.lammps_extract_atom(h, name.encode())
        if not p:
            raise LiggghtsError(f"atom style has no field {name!r}")
        if kind == "i":
            a = np.ctypeslib.as_array(ctypes.cast(p, ctypes.POINTER(ctypes.c_int)), shape=(n,))
            return a.astype(np.int64)
        if kind == "d":
            a = np.ctypeslib.as_array(ctypes.cast(p, ctypes.POINTER(ctypes.c_double)), shape=(n,))
            return a.copy()
        rows = ctypes.cast(p, ctypes.POINTER(ctypes.POINTER(ctypes.c_double)))
        a = np.ctypeslib.as_array(rows[0], shape=(n, cols))
        return a.copy()

    def ids_consecutive(self) -> bool:
        """True if the atom ids are exactly 1..natoms (gather_atoms works)."""
        ids = self._local("id")
        n = self.natoms()
        return ids.shape[0] == n and (n == 0 or (int(ids.max()) == n and int(ids.min()) == 1
                                                 and np.unique(ids).shape[0] == n))

    def gather(self, names: Sequence[str] = ("id", "x", "v", "radius")) -> Dict[str, np.ndarray]:
        """Per-particle arrays sorted by id: ``{name: array}``; ``id`` always
        included (int64); vectors are (N, 3) float64, scalars (N,).

        Reads the local arrays (``extract_atom``) and sorts by id, which is
        robust to deleted or inserted particles (non-consecutive ids).  With
        several MPI processes (nlocal < natoms) it raises: use
        `gather_atoms` there, valid only for consecutive ids.
        """
        names = list(dict.fromkeys(["id", *names]))
        for nm in names:
            if nm not in ATOM_FIELDS:
                raise LiggghtsError(f"unknown per-atom field {nm!r}; known: {sorted(ATOM_FIELDS)}")
        natoms, nlocal = self.natoms(), self.nlocal()
        if nlocal == natoms:
            ids = self._local("id", nlocal)
            order = np.argsort(ids, kind="stable")
            out = {"id": ids[order]}
            if out["id"].shape[0] > 1 and not np.all(out["id"][1:] > out["id"][:-1]):
                raise LiggghtsError("duplicate atom ids")
            for nm in names[1:]:
                out[nm] = self._local(nm, nlocal)[order]
            return out
        # several processes: only gather_atoms can collect, and only for
        # consecutive ids, which cannot be checked here without computes
        raise LiggghtsError(f"{nlocal} of {natoms} particles on this process: several MPI "
                            "processes are not supported by gather(); use gather_atoms() if "
                            "the ids are known to be consecutive")

    def gather_atoms(self, name: str) -> np.ndarray:
        """``lammps_gather_atoms``: one field of all processes in id order.

        Only for consecutive ids (checked here: the library itself would just
        warn and return garbage)."""
        if name not in ATOM_FIELDS:
            raise LiggghtsError(f"unknown per-atom field {name!r}")
        kind, cols = ATOM_FIELDS[name]
        n = self.natoms()
        if self.nlocal() == n and not self.ids_consecutive():
            raise LiggghtsError("atom ids are not consecutive: use gather()")
        if kind == "i":
            if cols != 1:
                raise LiggghtsError("gather_atoms of int arrays is broken for count > 1")
            buf = np.zeros(n, dtype=np.intc)
            self._lib.lammps_gather_atoms(self._handle(), name.encode(), 0, 1,
                                          buf.ctypes.data_as(ctypes.c_void_p))
            return buf.astype(np.int64)
        buf = np.zeros(n * cols, dtype=np.float64)
        self._lib.lammps_gather_atoms(self._handle(), name.encode(), 1, cols,
                                      buf.ctypes.data_as(ctypes.c_void_p))
        return buf if cols == 1 else buf.reshape(n, cols)


# ------------------------------------------------------------- child process
def _serve(conn: Any, kwargs: Dict[str, Any], stderr_path: Optional[str]) -> None:  # runs in the child
    # the parent handles Ctrl-C and SIGTERM and then closes this process: no KeyboardInterrupt here
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    if stderr_path:  # MPI's own messages (MPI_Abort) and anything else LIGGGHTS says on stderr
        fd = os.open(stderr_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(fd, 2)
        os.close(fd)
    try:
        lmp = Liggghts(screen_to_stdout=True, **kwargs)
    except BaseException as e:  # noqa: BLE001 - report anything to the parent
        conn.send(("err", ("err", f"{type(e).__name__}: {e}")))
        return
    conn.send(("ok", None))
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            break
        method, args, kw = msg
        if method == "__close__":
            lmp.close()
            conn.send(("ok", None))
            break
        try:
            res = getattr(lmp, method)(*args, **kw)
            conn.send(("ok", res))
        except BaseException as e:  # noqa: BLE001
            kind = type(e).__name__ if isinstance(e, (KeyError, ValueError, TypeError)) else "err"
            conn.send(("err", (kind, f"{type(e).__name__}: {e}" if kind == "err" else e.args)))


_PASSED_ERRORS = {"KeyError": KeyError, "ValueError": ValueError, "TypeError": TypeError}


def failure_report(screen: Optional[PathLike], log: Optional[PathLike] = None,
                   stderr: Optional[PathLike] = None, lines: int = 12) -> str:
    """What LIGGGHTS said before it stopped: its ERROR lines, then the last lines of the screen file, of
    the log file when it differs, and of the process's stderr (MPI's messages), each named."""
    parts = []
    screen_text = screen_tail(screen, lines)
    log_text = screen_tail(log, lines) if log else ""
    errs = [l for l in (screen_text + "\n" + log_text).splitlines() if "ERROR" in l]
    if errs:
        parts.append("\n".join(dict.fromkeys(errs)))
    if screen_text.strip():
        parts.append(f"--- last lines of {screen} ---\n{screen_text}")
    if log_text.strip() and log_text.strip() != screen_text.strip():
        parts.append(f"--- last lines of {log} ---\n{log_text}")
    err_text = screen_tail(stderr, lines) if stderr else ""
    if err_text.strip():
        parts.append(f"--- stderr ---\n{err_text}")
    if not parts:
        parts.append(f"(LIGGGHTS wrote nothing to {screen}" + (f" or {log}" if log else "") + ")")
    return "\n".join(parts)


class LiggghtsProcess:
    """A `Liggghts` running in a child process (multiprocessing, spawn).

    Same methods as `Liggghts` (command, commands, file, run, natoms,
    extract_global, extract_variable, extract_atom_variable, variable,
    variable_int, extract_fix, ids_consecutive, gather, gather_atoms, expand,
    step, elapsed_time, cell, invoke_computes, local_state, gather_state); each
    call is sent to the child and its result (numpy arrays included) sent
    back.  If LIGGGHTS ends the child (``exit(1)`` on an input error,
    ``MPI_Abort``, a segfault), the call raises `LiggghtsError` with the exit
    status and what LIGGGHTS said (`failure_report`: the screen is
    line-buffered in the child, so even an ``MPI_Abort`` leaves its ERROR
    line there).  Every session gets a fresh process, as LIGGGHTS needs
    (MPI_Init, one instance per process).  The child ignores SIGINT and
    SIGTERM: the parent decides when it ends (`close`).
    """

    _METHODS = ("command", "commands", "file", "run", "natoms", "nlocal", "extract_global",
                "box", "extract_variable", "extract_variables", "extract_atom_variable", "variable", "variable_int",
                "extract_fix", "ids_consecutive", "gather", "gather_atoms", "expand", "define", "step",
                "elapsed_time", "cell", "invoke_computes", "local_state", "gather_state", "snapshot")

    size = 1

    def __init__(self, screen: PathLike = "screen.liggghts", log: PathLike = "log.liggghts",
                 args: Sequence[str] = (), variables: Optional[Mapping[str, Any]] = None,
                 library: Optional[str] = None, timeout: Optional[float] = None,
                 stderr: Optional[PathLike] = None) -> None:
        self.screen = os.path.abspath(os.fspath(screen))
        self.log = os.path.abspath(os.fspath(log))
        self.stderr = None if stderr is None else os.path.abspath(os.fspath(stderr))
        self.timeout = timeout
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        kwargs = dict(screen=self.screen, log=self.log, args=list(args),
                      variables=dict(variables or {}), library=library)
        self._proc = ctx.Process(target=_serve, args=(child, kwargs, self.stderr), daemon=True)
        old = os.environ.get(ZEROED_HEAP[0])
        os.environ[ZEROED_HEAP[0]] = ZEROED_HEAP[1]  # the child only (see the module docstring)
        try:
            self._proc.start()
        finally:
            if old is None:
                os.environ.pop(ZEROED_HEAP[0], None)
            else:
                os.environ[ZEROED_HEAP[0]] = old
        child.close()
        self._lock = threading.Lock()
        self._unanswered = 0  # calls whose reply was not read (the caller was interrupted)
        self._call_raw(None)

    def _died(self) -> LiggghtsError:
        self._proc.join(5)
        code = self._proc.exitcode
        how = f"killed by signal {-code}" if code is not None and code < 0 else f"exit status {code}"
        return LiggghtsError(f"LIGGGHTS process ended ({how}):\n"
                             + failure_report(self.screen, self.log, self.stderr))

    def _call_raw(self, msg: Optional[Tuple[str, tuple, dict]]) -> Any:
        with self._lock:
            if msg is not None:
                if not self._proc.is_alive():
                    raise self._died()
                try:
                    self._conn.send(msg)
                except (BrokenPipeError, OSError):
                    raise self._died() from None
            self._unanswered += 1
            t0 = time.monotonic()
            while True:
                while not self._conn.poll(0.05):
                    if not self._proc.is_alive() and not self._conn.poll(0):
                        raise self._died()
                    if self.timeout is not None and time.monotonic() - t0 > self.timeout:
                        self._proc.kill()
                        raise LiggghtsError(f"LIGGGHTS call timed out after {self.timeout} s")
                try:
                    status, res = self._conn.recv()
                except EOFError:
                    raise self._died() from None
                self._unanswered -= 1
                if self._unanswered == 0:
                    break  # earlier replies belonged to calls abandoned by an interruption
        if status == "err":
            kind, payload = res
            if kind in _PASSED_ERRORS:
                raise _PASSED_ERRORS[kind](*payload)
            raise LiggghtsError(payload)
        return res

    def __getattr__(self, name: str) -> Any:
        if name in LiggghtsProcess._METHODS:
            return lambda *a, **k: self._call_raw((name, a, k))
        raise AttributeError(name)

    @property
    def alive(self) -> bool:
        return self._proc.is_alive()

    def close(self, grace: Optional[float] = 10.0) -> None:
        """Close the instance and wait for the child to end.

        After an interrupted call the child may still be inside a ``run``: it gets `grace` seconds (None:
        no limit) to finish it and close LIGGGHTS (which flushes its dumps and log); then it is killed.
        """
        if self._proc.is_alive():
            deadline = None if grace is None else time.monotonic() + grace

            def remaining() -> Optional[float]:
                return None if deadline is None else max(0.0, deadline - time.monotonic())

            try:
                with self._lock:
                    while self._unanswered > 0:  # replies of abandoned calls: the child is still busy
                        r = remaining()
                        if r == 0.0 or not self._proc.is_alive():
                            raise TimeoutError
                        if self._conn.poll(0.1 if r is None else min(r, 0.1)):
                            self._conn.recv()
                            self._unanswered -= 1
                    self._conn.send(("__close__", (), {}))
                    if self._conn.poll(remaining()):
                        self._conn.recv()
                self._proc.join(5)
            except (TimeoutError, EOFError, OSError):
                pass
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(5)
        self._conn.close()

    def __enter__(self) -> "LiggghtsProcess":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
