"""Drive an unmodified LIGGGHTS input through the library, command by command, and hook its runs.

LIGGGHTS' own reader (``lammps_file``) runs a whole file without returning, so the hook could only see the
state after it. This module reads the input itself and hands LIGGGHTS one command at a time
(``lammps_command``), doing what LIGGGHTS' reader would do for the commands that steer the reading:

- ``include FILE`` (a stack of files), ``label`` and ``jump FILE|SELF [LABEL]`` (re-read a file, or switch
  to another, and skip to the label without executing anything, as LIGGGHTS does);
- ``next V ...``: executed by LIGGGHTS; whether a variable ran out of values (LIGGGHTS then deletes it and
  skips the next ``jump``) is read back by defining it again as an index variable holding a sentinel;
- ``if "cond" then "c1" ... elif "cond" ... else ...``: LIGGGHTS evaluates the conditions (the same line
  with each branch replaced by the definition of a variable), and this module executes the chosen branch's
  commands, so that a ``run`` or ``jump`` inside it is followed;
- ``run N [upto] [start N1] [stop N2] [pre yes|no] [post yes|no] [every M c1 ...]``: a hooked run is split
  into chunks of `every` steps (``run n start S0 stop S1 pre no post no`` after the first: measured on
  LIGGGHTS 3.8.0, the trajectory is bit-identical to the single run, and start/stop keep the run's own
  bounds for fixes that ramp over a run); ``run ... every`` is done segment by segment as LIGGGHTS does it,
  its commands executed here;
- ``quit`` ends the input (LIGGGHTS would end the process).

Every other command is passed on as written (LIGGGHTS substitutes its variables). Substitution in the
commands read here uses LIGGGHTS itself (`expand`). What cannot be followed (``partition``, ``next`` on
``universe``/``uloop`` variables, a label never found, text with both quote characters in a place this module
must expand) is refused with `InputError` naming the file and line, and pointing to the dump post-hook.

Which runs are hooked (`RunSelector`): by default every execution of the input's *last* run command in the
text (includes expanded, a ``run`` inside an ``if`` counts: the production run), or those named.

The driver is a generator of `OutputPoint`: LIGGGHTS is paused while the caller reads the state.
"""
from __future__ import annotations

import math
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, Iterator, List, Mapping, Optional, Sequence, Tuple

from reftri.sim.liggghts_lib import _logical_lines, _strip_comment

__all__ = [
    "InputError",
    "Line",
    "Token",
    "tokenize",
    "read_lines",
    "scan_run_sites",
    "RunSelector",
    "RunRecord",
    "OutputPoint",
    "InputDriver",
    "DEFAULT_OUTPUTS_PER_RUN",
]

#: output steps per hooked run when neither --every nor the input's variable reftri_every says
DEFAULT_OUTPUTS_PER_RUN = 20
POST_HOOK_HINT = ("the dump post-hook reads what the input writes instead: add a `dump custom` (id x y z vx vy "
                  "vz radius) and run `reftri dumps` on it")
_SENTINEL = "__reftri_exhausted__"
_IF_VAR = "reftri_if_"

Site = Tuple[str, int]


class InputError(ValueError):
    """The input uses something the driver cannot follow (the message names the file and line)."""


@dataclass(frozen=True)
class Line:
    """One logical line (continuations joined, comment removed) and where it starts."""

    path: str
    number: int
    text: str

    @property
    def where(self) -> str:
        return f"{self.path}:{self.number}"


@dataclass(frozen=True)
class Token:
    """A word of a command: `text` without its quotes, `raw` as written."""

    text: str
    raw: str
    quoted: bool


def tokenize(line: str) -> List[Token]:
    """Split a command into words as LIGGGHTS does: whitespace separates, a word starting with a quote
    runs to the matching quote (the other quote character may be nested inside)."""
    out: List[Token] = []
    i, n = 0, len(line)
    while i < n:
        if line[i].isspace():
            i += 1
            continue
        if line[i] in "\"'":
            q = line[i]
            j = line.find(q, i + 1)
            if j < 0:
                raise InputError(f"unbalanced quote in: {line}")
            out.append(Token(line[i + 1:j], line[i:j + 1], True))
            i = j + 1
        else:
            j = i
            while j < n and not line[j].isspace():
                j += 1
            out.append(Token(line[i:j], line[i:j], False))
            i = j
    return out


def read_lines(path: Path) -> List[Line]:
    """The logical lines of an input file, each with the number of its first physical line."""
    text = Path(path).read_text(errors="replace")
    out: List[Line] = []
    buf, start = "", None
    for k, raw in enumerate(text.splitlines(), start=1):
        line = _strip_comment(raw).rstrip()
        if start is None:
            start = k
        if line.endswith("&"):
            buf += line[:-1] + " "
            continue
        full = (buf + line).strip()
        if full:
            out.append(Line(str(path), start, full))
        buf, start = "", None
    if buf.strip():
        out.append(Line(str(path), start or 1, buf.strip()))
    return out


# ----------------------------------------------------------------------------------------------- run sites
def _static_subst(text: str, values: Mapping[str, Tuple[str, str]]) -> Optional[str]:
    def rep(m: "re.Match[str]") -> str:
        name = m.group(1) or m.group(2)
        if name not in values or values[name][0] not in ("index", "string", "loop", "world"):
            raise KeyError(name)
        return values[name][1]

    try:
        return re.sub(r"\$\{(\w+)\}|\$(\w)", rep, text)
    except KeyError:
        return None


def _has_run(line: str) -> bool:
    """Whether a line is a ``run`` command or an ``if`` with a ``run`` in a branch."""
    try:
        toks = tokenize(line)
    except InputError:
        return False
    if not toks:
        return False
    if toks[0].text == "run":
        return True
    if toks[0].text == "if":
        return any(t.quoted and t.text.split()[:1] == ["run"] for t in toks[2:])
    return False


def scan_run_sites(path: Path, variables: Optional[Mapping[str, Any]] = None) -> Tuple[List[Site], List[str]]:
    """The run commands of an input in the order of its text, ``include`` and ``jump FILE`` followed.

    Returns the sites ``(file, line)`` and the lines of includes whose file could not be resolved without
    running the input (their runs are missing from the list). File names are resolved as LIGGGHTS does
    (from the current directory), variables from the input's own index/string definitions and `variables`.
    """
    from reftri.sim.liggghts_lib import read_input_variables

    try:
        values = read_input_variables(path, variables)
    except (OSError, ValueError):
        values = {str(k): ("index", str(v)) for k, v in (variables or {}).items()}
    sites: List[Site] = []
    unresolved: List[str] = []
    seen: set = set()

    def walk(p: Path, depth: int) -> None:
        key = os.path.abspath(p)
        if depth > 16 or key in seen:
            return
        seen.add(key)
        for ln in read_lines(p):
            words = ln.text.split()
            if words[0] in ("include", "jump") and len(words) >= 2 and words[1] != "SELF":
                name = _static_subst(words[1], values)
                target = Path(name) if name else None
                if target is not None and not target.is_file() and not target.is_absolute():
                    alt = p.parent / name
                    target = alt if alt.is_file() else target
                if target is None or not target.is_file():
                    unresolved.append(ln.where)
                else:
                    walk(target, depth + 1)
                continue
            if _has_run(ln.text):
                sites.append((os.path.abspath(ln.path), ln.number))

    walk(Path(path), 0)
    return sites, unresolved


class RunSelector:
    """Which runs are hooked: ``last`` (every execution of the last run command in the text), ``all``,
    ``none``, or a comma-separated list of ordinals (``3``: the third run executed; ``2-5``) and sites
    (``FILE:LINE``, ``:LINE`` for the main input)."""

    def __init__(self, spec: str, main: Path, last_site: Optional[Site]):
        self.spec = spec.strip() or "last"
        self.last_site = last_site
        self.all = self.spec == "all"
        self.none = self.spec == "none"
        self.ordinals: set = set()
        self.sites: set = set()
        if self.spec in ("last", "all", "none"):
            return
        for item in self.spec.split(","):
            item = item.strip()
            try:
                if ":" in item:
                    f, line = item.rsplit(":", 1)
                    fp = os.path.abspath(f) if f else os.path.abspath(main)
                    self.sites.add((fp, int(line)))
                elif "-" in item:
                    a, b = item.split("-", 1)
                    self.ordinals.update(range(int(a), int(b) + 1))
                else:
                    self.ordinals.add(int(item))
            except ValueError:
                raise InputError(f"--runs {spec!r}: expected last, all, none, or ordinals (3, 2-5) and sites "
                                 f"(FILE:LINE, :LINE), comma-separated; not {item!r}") from None

    def wants(self, ordinal: int, site: Site) -> bool:
        if self.none:
            return False
        if self.all:
            return True
        if self.spec == "last":
            return site == self.last_site
        return ordinal in self.ordinals or site in self.sites


# --------------------------------------------------------------------------------------------------- driver
@dataclass
class RunRecord:
    """One run the input executed (summary.json lists them)."""

    ordinal: int
    where: str
    steps: int
    first_step: int
    hooked: bool
    every: Optional[int] = None
    last_step: Optional[int] = None
    seconds: float = 0.0

    def as_dict(self) -> Dict[str, Any]:
        return {k: getattr(self, k) for k in ("ordinal", "where", "steps", "first_step", "last_step", "hooked",
                                              "every", "seconds")}


@dataclass
class OutputPoint:
    """The state the caller may read now: the start of a hooked run or the end of one of its chunks."""

    step: int
    run: RunRecord
    kind: str  #: 'start' or 'chunk'
    steps_done: int = 0  #: steps of this run done so far


@dataclass
class _RunSpec:
    n: int
    upto: bool = False
    start: Optional[int] = None
    stop: Optional[int] = None
    pre: bool = True
    post: bool = True
    every: Optional[int] = None
    commands: List[str] = field(default_factory=list)


@dataclass
class _File:
    path: Path
    lines: List[Line]
    pos: int = 0


class InputDriver:
    """Execute an input through `session` (a `Liggghts`, `LiggghtsProcess` or MPI session), yielding an
    `OutputPoint` at the start of every hooked run and after each of its chunks.

    Parameters
    ----------
    session : the library session (``command``, ``expand``, ``extract_variable``, ``variable``, ``step``,
        ``define``).
    path : the input file.
    runs : `RunSelector` spec (``last`` by default).
    every : steps between output steps in hooked runs (None: the input's variable ``reftri_every``, else
        1/`DEFAULT_OUTPUTS_PER_RUN` of the run).
    setup_frame : give each hooked run's first frame after a ``run 0`` (forces and neighbour lists set up,
        which per-atom computes read between runs need, e.g. contact counts).
    coordination : define ``compute reftri_contacts_ all contact/atom`` before the first run when the pair
        style is granular (`coordination_compute` then names it).
    on_run : called with (RunRecord, 'start'|'end') for every run (progress display).
    on_message : called with a one-line notice (e.g. the output interval chosen).
    """

    def __init__(self, session: Any, path: Path, *, runs: str = "last", every: Optional[int] = None,
                 variables: Optional[Mapping[str, Any]] = None, setup_frame: bool = True,
                 coordination: bool = True, on_run: Optional[Callable[[RunRecord, str], None]] = None,
                 on_message: Optional[Callable[[str], None]] = None):
        self.session = session
        self.path = Path(path)
        self.every = every
        self.setup_frame = setup_frame
        self.coordination = coordination
        self.on_run = on_run or (lambda rec, what: None)
        self.on_message = on_message or (lambda msg: None)
        sites, unresolved = scan_run_sites(self.path, variables)
        self.sites = sites
        self.unresolved_includes = unresolved
        self.selector = RunSelector(runs, self.path, sites[-1] if sites else None)
        if unresolved and self.selector.spec == "last":
            self.on_message("the input includes files named by variables known only while it runs ("
                            + ", ".join(unresolved) + "): the last run may be in one of them; name the runs "
                            "to hook with --runs if the wrong one is hooked")
        self.runs: List[RunRecord] = []
        self.formulas: Dict[str, str] = {}  #: equal/atom-style variable definitions seen (name -> formula)
        self.coordination_compute: Optional[str] = None
        self.last_output_step: Optional[int] = None
        self.current: Optional[Line] = None  #: the line being executed (error messages)
        self._stack: List[_File] = []
        self._label: Optional[Tuple[str, Line]] = None
        self._jump_skip = False
        self._pair_granular = False
        self._quit = False
        self._told: set = set()

    # ----------------------------------------------------------------------------------------- reading
    def __iter__(self) -> Iterator[OutputPoint]:
        return self.execute_input()

    def execute_input(self) -> Iterator[OutputPoint]:
        """Run the whole input; yields the output points of the hooked runs."""
        self._push(self.path, None)
        while self._stack and not self._quit:
            f = self._stack[-1]
            if f.pos >= len(f.lines):
                if self._label is not None:  # LIGGGHTS looks for the label in the file jumped to only
                    name, where = self._label
                    raise InputError(f"{where.where}: jump to label {name!r}, which is not in {f.path} "
                                     "(LIGGGHTS stops there too: 'Label wasn't found in input script')")
                self._stack.pop()
                continue
            line = f.lines[f.pos]
            f.pos += 1
            if self._label is not None:
                words = line.text.split()
                if len(words) >= 2 and words[0] == "label" and words[1] == self._label[0]:
                    self._label = None
                continue
            yield from self._execute(line.text, line)

    def run_after_input(self, nsteps: int) -> Iterator[OutputPoint]:
        """A hooked run of `nsteps` steps after the input (``--steps``, or the ``dorun`` convention)."""
        line = Line("<after the input>", 0, f"run {int(nsteps)}")
        yield from self._run(tokenize(line.text)[1:], line, force_hooked=True)

    def _push(self, path: Path, where: Optional[Line]) -> None:
        if len(self._stack) >= 32:
            raise InputError(f"{where.where if where else path}: includes nested more than 32 deep")
        try:
            lines = read_lines(path)
        except OSError as exc:
            w = f"{where.where}: " if where else ""
            raise InputError(f"{w}cannot read {path}: {exc.strerror or exc}") from None
        self._stack.append(_File(Path(path), lines))

    # ---------------------------------------------------------------------------------------- commands
    def _refuse(self, where: Line, what: str) -> InputError:
        return InputError(f"{where.where}: {what}; the in-process hook cannot follow this input ({POST_HOOK_HINT})")

    def _execute(self, text: str, where: Line) -> Iterator[OutputPoint]:
        self.current = where
        toks = tokenize(text)
        if not toks:
            return
        cmd = toks[0].text
        if cmd == "include":
            self._push(self._file_arg(toks, where), where)
        elif cmd == "label":
            pass
        elif cmd == "jump":
            self._jump(toks, where)
        elif cmd == "next":
            self._next(toks, where)
        elif cmd == "if":
            yield from self._if(toks, where)
        elif cmd == "run":
            yield from self._run(toks[1:], where)
        elif cmd == "quit":
            self._quit = True
            self._stack.clear()
        elif cmd in ("partition", "python"):
            raise self._refuse(where, f"`{cmd}` is not supported")
        else:
            self._check_files(toks, text, where)
            self._note(toks)
            self.session.command(text)

    def _note(self, toks: List[Token]) -> None:
        cmd = toks[0].text
        if cmd == "variable" and len(toks) >= 3:
            name, style = toks[1].text, toks[2].text
            if style in ("equal", "atom") and len(toks) >= 4:
                self.formulas[name] = " ".join(t.text for t in toks[3:])
            elif style == "delete":
                self.formulas.pop(name, None)
        elif cmd == "pair_style" and len(toks) >= 2:
            self._pair_granular = toks[1].text.startswith("gran")
        elif cmd == "clear":
            self.formulas.clear()
            self._pair_granular = False
            self.coordination_compute = None

    def _file_arg(self, toks: List[Token], where: Line) -> Path:
        if len(toks) < 2:
            raise InputError(f"{where.where}: {toks[0].text} needs a file name")
        name = self._expand(toks[1].raw if not toks[1].quoted else toks[1].text, where)
        p = Path(name)
        if not p.is_file():
            raise InputError(f"{where.where}: {toks[0].text} {name}: no such file (relative to "
                             f"{os.getcwd()}, where LIGGGHTS runs)")
        return p

    def _check_files(self, toks: List[Token], text: str, where: Line) -> None:
        """A file LIGGGHTS would find missing on one rank only (mesh files, data files) makes it call
        MPI_Abort, which kills the run without a word under mpirun: check first."""
        words = [t.text for t in toks]
        names: List[str] = []
        if words[0] == "fix" and len(words) > 3 and words[3].startswith("mesh/") and "file" in words:
            names.append(words[words.index("file") + 1] if words.index("file") + 1 < len(words) else "")
        elif words[0] in ("read_data", "read_restart") and len(words) > 1:
            names.append(words[1])
        for name in names:
            if "$" in name:
                name = self._expand(name, where)
            if name and "*" not in name and "%" not in name and not Path(name).is_file():
                raise InputError(f"{where.where}: {words[0]} ... {name}: no such file (relative to "
                                 f"{os.getcwd()}, where LIGGGHTS runs)")

    def _expand(self, text: str, where: Line) -> str:
        if "$" not in text:
            return text
        try:
            return self.session.expand(text)
        except Exception as exc:  # both quote characters
            if type(exc).__name__ == "LiggghtsError":
                raise self._refuse(where, str(exc)) from None
            raise

    def _jump(self, toks: List[Token], where: Line) -> None:
        if self._jump_skip:  # a `next` ran out of values: LIGGGHTS skips the next jump
            self._jump_skip = False
            return
        if len(toks) < 2:
            raise InputError(f"{where.where}: jump needs a file name (or SELF)")
        target = self._expand(toks[1].text, where)
        if target == "SELF":
            f = self._stack[-1] if self._stack else None
            if f is None:
                raise InputError(f"{where.where}: jump SELF outside an input file")
            f.pos = 0
        else:
            p = Path(target)
            if not p.is_file():
                raise InputError(f"{where.where}: jump {target}: no such file (relative to {os.getcwd()})")
            if self._stack:
                self._stack.pop()
            self._push(p, where)
        if len(toks) >= 3:
            self._label = (self._expand(toks[2].text, where), where)

    def _next(self, toks: List[Token], where: Line) -> None:
        self.session.command(" ".join(t.raw for t in toks))
        exhausted = False
        for t in toks[1:]:
            name = t.text
            if not re.fullmatch(r"[A-Za-z0-9_]+", name):
                raise self._refuse(where, f"next {name}: unusual variable name")
            # an exhausted variable is deleted; defining it as an index variable then succeeds (an existing
            # one is left as it is), and its value tells which happened
            self.session.command(f"variable {name} index {_SENTINEL}")
            if self.session.expand("${" + name + "}") == _SENTINEL:
                self.session.command(f"variable {name} delete")
                exhausted = True
        if exhausted:
            self._jump_skip = True

    def _if(self, toks: List[Token], where: Line) -> Iterator[OutputPoint]:
        if len(toks) < 3 or toks[2].text != "then" or toks[2].quoted:
            raise InputError(f"{where.where}: expected if BOOLEAN then COMMANDS ...")
        branches: List[Tuple[Optional[Token], List[str]]] = [(toks[1], [])]
        i = 3
        while i < len(toks):
            t = toks[i]
            if not t.quoted and t.text == "elif" and i + 1 < len(toks):
                branches.append((toks[i + 1], []))
                i += 2
                continue
            if not t.quoted and t.text == "else":
                branches.append((None, []))
                i += 1
                continue
            branches[-1][1].append(t.text)
            i += 1
        # LIGGGHTS evaluates the conditions: the same if with each branch replaced by a variable definition
        probe = [f"if {branches[0][0].raw} then \"variable {_IF_VAR} equal 1\""]
        for k, (cond, _) in enumerate(branches[1:], start=2):
            if cond is not None:
                probe.append(f"elif {cond.raw} \"variable {_IF_VAR} equal {k}\"")
        probe.append(f"else \"variable {_IF_VAR} equal 0\"")
        self.session.command(" ".join(probe))
        chosen = int(round(self.session.extract_variable(_IF_VAR)))
        if chosen == 0:
            chosen = len(branches) if branches[-1][0] is None else 0
        if chosen == 0:
            return
        for cmd in branches[chosen - 1][1]:
            if cmd != "NULL":
                yield from self._execute(cmd, where)

    # -------------------------------------------------------------------------------------------- runs
    def _parse_run(self, toks: List[Token], where: Line) -> Optional[_RunSpec]:
        k = next((i for i, t in enumerate(toks) if not t.quoted and t.text == "every"), len(toks))
        head = " ".join(t.raw for t in toks[:k])
        words = self._expand(head, where).split() if head else []
        if not words:
            return None
        try:
            spec = _RunSpec(n=int(words[0]))
            i = 1
            while i < len(words):
                w = words[i]
                if w == "upto":
                    spec.upto, i = True, i + 1
                elif w in ("start", "stop"):
                    setattr(spec, w, int(words[i + 1]))
                    i += 2
                elif w in ("pre", "post"):
                    if words[i + 1] not in ("yes", "no"):
                        return None
                    setattr(spec, w, words[i + 1] == "yes")
                    i += 2
                else:
                    return None
            if k < len(toks):
                spec.every = int(self._expand(toks[k + 1].text, where))
                spec.commands = [t.text for t in toks[k + 2:] if t.text != "NULL"]
                if spec.every <= 0:
                    return None
        except (ValueError, IndexError):
            return None
        return spec

    def _interval(self, nsteps: int) -> int:
        if self.every:
            return int(self.every)
        try:
            value = float(self.session.variable("reftri_every"))
            if value >= 1 and value == int(value):
                return int(value)
        except (KeyError, ValueError, TypeError):
            pass
        e = max(1, math.ceil(nsteps / DEFAULT_OUTPUTS_PER_RUN))
        if e not in self._told:
            self._told.add(e)
            self.on_message(f"output every {e} steps ({DEFAULT_OUTPUTS_PER_RUN} per hooked run; --every N to "
                            "choose)")
        return e

    def _run(self, toks: List[Token], where: Line, force_hooked: bool = False) -> Iterator[OutputPoint]:
        if self.coordination and self._pair_granular and self.coordination_compute is None:
            # per-particle contact counts for rattler exclusion, read (and computed) at output steps only
            self.session.define("reftri_contacts_", "compute reftri_contacts_ all contact/atom")
            self.coordination_compute = "reftri_contacts_"
        raw = "run " + " ".join(t.raw for t in toks)
        spec = self._parse_run(toks, where)
        site = (os.path.abspath(where.path), where.number)
        ordinal = len(self.runs) + 1
        hooked = force_hooked or self.selector.wants(ordinal, site)
        if spec is None:  # not a run this module understands: LIGGGHTS reports the error itself
            self.session.command(raw)
            return
        first = int(self.session.step())
        nsteps = spec.n - first if spec.upto else spec.n
        if nsteps < 0:
            self.session.command(raw)
            return
        rec = RunRecord(ordinal, where.where, nsteps, first, hooked)
        self.runs.append(rec)
        self.on_run(rec, "start")
        t0 = time.perf_counter()
        if not hooked and spec.every is None:
            self.session.command(raw)
        else:
            yield from self._chunks(spec, rec, first, nsteps, where)
        rec.seconds = time.perf_counter() - t0
        rec.last_step = int(self.session.step())
        self.on_run(rec, "end")

    def _chunks(self, spec: _RunSpec, rec: RunRecord, first: int, nsteps: int,
                where: Line) -> Iterator[OutputPoint]:
        every = self._interval(nsteps) if rec.hooked and nsteps > 0 else None
        rec.every = every
        if nsteps == 0:
            self.session.command(f"run 0 pre {'yes' if spec.pre else 'no'} post {'yes' if spec.post else 'no'}")
            if rec.hooked and first != self.last_output_step:
                self.last_output_step = first
                yield OutputPoint(first, rec, "chunk", 0)
            return
        seg = spec.every
        # boundaries (offsets from the first step) where a chunk ends
        ends = set()
        if every:
            ends.update(range(every, nsteps, every))
        if seg:
            ends.update(range(seg, nsteps, seg))
        ends.add(nsteps)
        ends = sorted(e for e in ends if e > 0)
        pre_next = spec.pre or seg is not None  # LIGGGHTS sets up the first segment of `run every` always
        if rec.hooked and first != self.last_output_step:
            if self.setup_frame:
                self.session.command(f"run 0 pre {'yes' if pre_next else 'no'} post no")
                pre_next = False
            self.last_output_step = first
            yield OutputPoint(first, rec, "start", 0)
        done = 0
        for end in ends:
            n = end - done
            at_segment_end = seg is not None and (end % seg == 0 or end == nsteps)
            if seg is None:
                lo = spec.start if spec.start is not None else first
                hi = spec.stop if spec.stop is not None else first + nsteps
                post = spec.post and end == nsteps
            else:  # LIGGGHTS' own segments have their own bounds unless start/stop are given
                s0 = first + (done // seg) * seg
                lo = spec.start if spec.start is not None else s0
                hi = spec.stop if spec.stop is not None else min(s0 + seg, first + nsteps)
                post = spec.post and at_segment_end
            self.session.command(f"run {n} start {lo} stop {hi} pre {'yes' if pre_next else 'no'} "
                                 f"post {'yes' if post else 'no'}")
            done = end
            pre_next = False
            if rec.hooked and (end % every == 0 or end == nsteps):
                self.last_output_step = first + end
                yield OutputPoint(first + end, rec, "chunk", end)
            if at_segment_end:
                for cmd in spec.commands:
                    yield from self._execute(cmd, where)
                pre_next = spec.pre
