"""Raw frames (any dump format) -> `Frame`s: column discovery, unwrapping, checks, what was assumed.

Columns are found by name and may come in any order (the VTK reader names its arrays the same way:
``v`` -> vx vy vz, ``i`` -> ix iy iz, YADE's ``radii``/``linVelVec`` -> radius, vx vy vz):

- ``id`` (required; a VTK file without ids numbers particles by their order, and says so), ``radius`` or
  ``diameter`` (required);
- positions, the first of these sets that is present: ``xu yu zu`` (unwrapped), ``xsu ysu zsu`` (scaled
  unwrapped), ``x y z`` (wrapped), ``xs ys zs`` (scaled wrapped). Scaled coordinates are mapped to box
  coordinates with the frame's box (triclinic too); wrapped ones are unwrapped with the image flags
  ``ix iy iz`` when they are there, else a `DumpWarning` says once that particles crossing a periodic
  boundary will jump;
- velocities ``vx vy vz`` (optional: without them ``Frame.v`` is None, and the tracker uses central
  differences of positions);
- a contact count for rattler exclusion, the first of `COORDINATION_COLUMNS` present (or the one named),
  copied to ``Frame.extra["coordination"]``;
- every other column (``type``, ``mass``, ``c_...``, ``f_...``) is kept, sorted like the particles, in
  ``Frame.extra`` under its own name. A column named twice (LIGGGHTS tutorials write ``id type type x y z``)
  is kept once; a position, velocity, id or radius column named twice with different values is an error.

What was assumed is said once per series, in ``extra["assumptions"]`` of the first frame with particles: a
list of (key, message), which the Tracker prints once and writes to summary.json. Keys: ``rates_per_step``
(no velocities and no time step: time is the step number, so rates from position increments are per step),
``time_is_step`` (velocities but no time step: the time column and time integrals are in steps),
``ids_from_order`` (a VTK file without ids). A missing contact count is the Tracker's to judge (it knows
whether rattlers are to be excluded): it says so itself.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Dict, List, Optional, Tuple

import numpy as np

from reftri.core.cell import PeriodicCell, continuous_matrix
from reftri.core.frame import Frame, FrameError, is_planar
from reftri.io.dump_base import DumpError, DumpWarning, RawFrame

POSITION_SETS = (("xu", "yu", "zu"), ("xsu", "ysu", "zsu"), ("x", "y", "z"), ("xs", "ys", "zs"))
#: per-particle contact counts, in the order they are looked for (LIGGGHTS `compute contact/atom` as
#: c_contacts etc., YADE VTKRecorder's `coordNumber`)
COORDINATION_COLUMNS = ("coordination", "c_contacts", "c_contact", "c_cn", "c_coord", "coordNumber")


@dataclass
class _Layout:
    """Which column holds what, for one list of column names."""

    id: Optional[int]
    radius: int
    radius_scale: float
    pos_kind: str  # "u", "su", "", "s"
    pos: List[int]  # 2 or 3 column indices (z may be missing)
    vel: Optional[List[int]]
    image: Optional[List[Optional[int]]]  # per axis, None where not dumped
    coordination: Optional[int]
    extra: List[Tuple[str, int]]
    used: List[int]
    twins: List[Tuple[str, int, int]]  # (name, first, later) of used columns named twice


def _layout(columns: List[str], path: str, line: Optional[int], coordination: Optional[str],
            ids_required: bool = True) -> _Layout:
    index: Dict[str, int] = {}
    twins_all: List[Tuple[str, int, int]] = []
    for j, name in enumerate(columns):
        if name in index:
            twins_all.append((name, index[name], j))
        else:
            index[name] = j
    found = " ".join(columns)
    if "id" not in index and ids_required:
        raise DumpError(path, line, f"missing column 'id' (columns found: {found})")
    if "radius" in index:
        radius, scale = index["radius"], 1.0
    elif "diameter" in index:
        radius, scale = index["diameter"], 0.5
    else:
        raise DumpError(path, line, f"missing column 'radius' (or 'diameter') (columns found: {found})")
    chosen = None
    for names in POSITION_SETS:  # a complete set first, then one without z
        if all(n in index for n in names):
            chosen = names
            break
    if chosen is None:
        for names in POSITION_SETS:
            if names[0] in index and names[1] in index:
                chosen = names[:2]
                break
    if chosen is None:
        raise DumpError(path, line, "missing position columns: need x y z, xu yu zu, xs ys zs or xsu ysu zsu "
                                    f"(columns found: {found})")
    kind = chosen[0][1:]
    pos = [index[n] for n in chosen]
    vnames = [n for n in ("vx", "vy", "vz") if n in index]
    if not vnames:
        vel = None
    elif vnames in (["vx", "vy", "vz"], ["vx", "vy"]):
        vel = [index[n] for n in vnames]
    else:
        missing = [n for n in ("vx", "vy", "vz") if n not in index]
        raise DumpError(path, line, f"incomplete velocity columns: found {' '.join(vnames)}, missing {' '.join(missing)}")
    image = None
    if kind in ("", "s") and any(n in index for n in ("ix", "iy", "iz")):
        image = [index.get(n) for n in ("ix", "iy", "iz")]
    if coordination is not None:
        if coordination not in index:
            raise DumpError(path, line, f"no contact-count column {coordination!r} (columns found: {found})")
        coord = index[coordination]
    else:
        coord = next((index[n] for n in COORDINATION_COLUMNS if n in index), None)
    ident = index.get("id")
    used = ([ident] if ident is not None else []) + [radius] + pos + (vel or []) \
        + [j for j in (image or []) if j is not None]
    twins = [t for t in twins_all if t[1] in used]
    repeated = {t[2] for t in twins_all}
    extra = [(name, j) for j, name in enumerate(columns) if j not in used and j not in repeated]
    return _Layout(ident, radius, scale, kind, pos, vel, image, coord, extra, used, twins)


def _stack(columns: List[np.ndarray]) -> np.ndarray:
    """(N, k) C-ordered array of the columns."""
    out = np.empty((len(columns[0]), len(columns)))
    for a, c in enumerate(columns):
        out[:, a] = c
    return out


def _id_order(ids: np.ndarray) -> Optional[np.ndarray]:
    """Row order that sorts `ids` (None if sorted and unique already); duplicates stay next to each other.

    Ids of a dump are usually a compact range (1..N with a few gaps): then a scatter into the range gives
    the order in O(N), several times faster than a sort of a shuffled array; otherwise a stable argsort.
    """
    n = len(ids)
    if n < 2 or bool(np.all(ids[1:] > ids[:-1])):
        return None
    lo, hi = int(ids.min()), int(ids.max())
    if hi - lo < 4 * n:
        slot = np.full(hi - lo + 1, -1, dtype=np.int64)
        slot[ids - lo] = np.arange(n)
        order = slot[slot >= 0]
        if len(order) == n:
            return order
    return np.argsort(ids, kind="stable")


def _affine_misfit(x: np.ndarray, v: np.ndarray) -> float:
    """RMS of v minus its least-squares affine fit in x."""
    A = np.column_stack([x - x.mean(axis=0), np.ones(len(x))])
    coef, *_ = np.linalg.lstsq(A, v, rcond=None)
    return float(np.sqrt(np.mean((v - A @ coef) ** 2)))


def _list_particles(rows: np.ndarray, ids: Optional[np.ndarray], raw: RawFrame, limit: int = 5) -> str:
    parts = []
    for r in rows[:limit]:
        who = f"particle id {int(ids[r])}" if ids is not None else "particle"
        parts.append(f"{who} {raw.row_text(int(r))}")
    more = len(rows) - limit
    return ", ".join(parts) + (f" and {more} more" if more > 0 else "")


class FrameBuilder:
    """Turns raw frames into Frames; holds the per-series state (dim, order, what was said once).

    `timestep` dt gives time = step * dt; `dim` is 2, 3 or None (automatic: the first frame with particles
    decides by `reftri.core.frame.is_planar`, later frames must agree); `check_order` requires increasing
    steps; `coordination` names the contact-count column (default: the first of COORDINATION_COLUMNS).
    `step_word` is what the format calls a step in messages ("step", or "iteration" for YADE).
    """

    def __init__(self, timestep: Optional[float], dim: Optional[int], check_order: bool,
                 coordination: Optional[str] = None):
        if dim not in (None, 2, 3):
            raise ValueError(f"dim must be 2, 3 or None, got {dim!r}")
        if timestep is not None and not (np.isfinite(timestep) and timestep > 0):
            raise ValueError(f"timestep (dt) must be a positive number, got {timestep!r}")
        self.timestep = timestep
        self.dim = dim
        self.check_order = check_order
        self.coordination = coordination
        self.auto_dim: Optional[int] = None
        self.auto_from = ""
        self.last: Optional[Tuple[int, str]] = None  # (step, where)
        self.warned_wrapped = False
        self.assumed = False  # the assumptions were recorded (on the first frame with particles)
        self._layouts: Dict[Tuple[Tuple[str, ...], bool], _Layout] = {}
        self._previous_cell: Optional[Tuple[float, np.ndarray]] = None  # (time, box matrix) of the last frame
        self._remap_v: Optional[bool] = None  # velocities of the wrapped positions (fix deform ... remap v)

    # ------------------------------------------------------------------------------------------------ build
    def build(self, raw: RawFrame, path: str) -> Frame:
        where = f"{path} (step {raw.step}" + (f", line {raw.frame_line})" if raw.frame_line else ")")
        if self.check_order and self.last is not None and raw.step <= self.last[0]:
            raise DumpError(
                path, raw.step_line,
                f"step {raw.step} does not come after step {self.last[0]} of the previous frame ({self.last[1]}); "
                "frames must be in increasing step order (to accept a reset_timestep or a restarted run, pass "
                "check_order=False, on the command line --no-check-order)",
            )
        ids_required = not raw.notes.get("ids_optional", False)
        key = (tuple(raw.columns), ids_required)
        lay = self._layouts.get(key)
        if lay is None:
            lay = _layout(raw.columns, path, raw.atoms_line, self.coordination, ids_required)
            self._layouts[key] = lay
        cols = raw.arrays
        n = raw.n
        for name, a, b in lay.twins:
            if not np.array_equal(cols[a], cols[b], equal_nan=True):
                raise DumpError(path, raw.atoms_line, f"column {name!r} appears twice (fields {a + 1} and {b + 1}) "
                                                      "with different values")
        self._check_finite(raw, lay, path)
        if lay.id is not None:
            ids_f = cols[lay.id]
            ids = ids_f.astype(np.int64)
            nonint = np.flatnonzero(ids != ids_f)
            if nonint.size:
                r = int(nonint[0])
                raise DumpError(path, raw.row_lineno(r), f"particle id {ids_f[r]!r} is not an integer")
        else:
            ids = np.arange(n, dtype=np.int64)
        order = _id_order(ids)
        if order is None:
            sids = ids  # already in id order, so without duplicates
        else:
            sids = ids[order]
            if np.any(sids[1:] == sids[:-1]):
                self._raise_duplicates(ids, raw, path)
        radii = cols[lay.radius] * lay.radius_scale if lay.radius_scale != 1.0 else cols[lay.radius]
        nonpos = np.flatnonzero(radii <= 0)
        if nonpos.size:
            r = int(nonpos[0])
            raise DumpError(path, raw.row_lineno(r),
                            f"non-positive radius {radii[r]!r} for " + _list_particles(nonpos, ids, raw))

        srt = raw if order is None else raw.permuted(order)  # rows in id order from here on
        if srt is not raw:  # the unsorted table is not needed any more: let it go (one copy of a frame at a time)
            raw.matrix, raw.arrays, cols, radii = None, [], None, None
            if lay.id is not None:
                ids_f = None
        scols = srt.arrays
        x = self._positions(srt, lay, path, raw, order)
        v = None
        if lay.vel is not None:
            v = np.take(srt.matrix, lay.vel, axis=1) if srt.matrix is not None else _stack([scols[j] for j in lay.vel])
        d = self._choose_dim(raw, x, v, path, where)
        if x.shape[1] > d:
            x = x[:, :d]
        if v is not None:
            if v.shape[1] < d:
                raise DumpError(path, raw.atoms_line, "velocity columns vx vy without vz in a 3D frame")
            v = np.ascontiguousarray(v[:, :d])
        radii = scols[lay.radius] * lay.radius_scale if lay.radius_scale != 1.0 else scols[lay.radius]

        extra: Dict[str, object] = {"box": raw.box, "dump_file": path, "dump_line": raw.frame_line}
        for name, j in lay.extra:  # contiguous copies: the frame holds no view of the parsed table
            col = scols[j]
            if name in ("type", "mol") and np.isfinite(col).all() and (col == np.round(col)).all():
                col = col.astype(np.int64)
            extra[name] = np.ascontiguousarray(col)
        if lay.coordination is not None:
            name = raw.columns[lay.coordination]
            extra["coordination"] = extra.get(name, scols[lay.coordination])
        if self.timestep is not None:
            t = raw.step * self.timestep
        elif raw.time is not None:
            t = raw.time
        else:
            t = float(raw.step)
        if n and not self.assumed:
            self.assumed = True
            notes = self._assumptions(raw, lay, v is not None)
            if notes:
                extra["assumptions"] = notes
        fields = dict(ids=sids, x=x, v=v, radii=np.ascontiguousarray(radii, dtype=np.float64), time=float(t),
                      step=int(raw.step), source=where, extra=extra)
        cell = self._periodic_cell(raw.box, x.shape[1], float(t))
        if cell is not None:
            fields["cell"] = cell
            if v is not None and lay.image is not None and n:
                fields["v"] = self._unwrapped_velocities(x, v, scols, lay, cell, extra)
        if n == 0:  # e.g. before LIGGGHTS's fix insert/pour has inserted any: a valid Frame without particles
            frame = Frame(**fields)
        else:
            try:
                frame = Frame(**fields)
            except FrameError as e:  # pragma: no cover - the checks above should catch everything
                raise DumpError(path, raw.frame_line, str(e)) from None
        self.last = (raw.step, where)
        return frame

    def _periodic_cell(self, box, d: int, t: float) -> Optional[PeriodicCell]:
        """The dump's box as a `PeriodicCell` when its boundary flags say some axis is periodic (None: open, or
        a dump that does not say). Its rate: the backward difference of the box since the previous frame
        (exact for fix deform at a constant rate; None at the first frame). Velocities are taken as those of
        the unwrapped positions (fix deform ... remap x); with remap v use rate='increment'."""
        if box is None or box.boundary is None or not any(box.periodic[:d]):
            return None
        H = box.matrix
        cell = PeriodicCell(H[:d, :d], np.asarray(box.lo, dtype=float)[:d], list(box.periodic[:d]))
        prev, self._previous_cell = self._previous_cell, (t, H)
        if prev is not None and t > prev[0]:
            cell.rate = ((continuous_matrix(prev[1], H) - prev[1]) / (t - prev[0]))[:d, :d]  # across a flip too
        return cell

    def _unwrapped_velocities(self, x: np.ndarray, v: np.ndarray, scols, lay: "_Layout", cell: PeriodicCell,
                              extra: Dict[str, object]) -> np.ndarray:
        """The velocities of the unwrapped positions `x`.

        LIGGGHTS' ``fix deform ... remap x`` (its default) leaves an atom's velocity alone when it crosses a
        periodic face: it belongs to the unwrapped position. ``remap v`` shifts it by the box's rate: it
        belongs to the wrapped position, and unwrapped it is v + Hdot n (n the image flags). The dump does not
        say which; the first frame where some particle has crossed decides, once for the series, by which
        positions (unwrapped or wrapped) the velocities fit an affine field better (the other choice puts
        jumps of Hdot n into it)."""
        d = x.shape[1]
        img = np.zeros((len(x), d))
        for a, j in enumerate(lay.image[:d]):
            if j is not None:
                img[:, a] = scols[j]
        if not img.any():
            return v
        if self._remap_v is None:
            wrapped = x - img @ cell.matrix.T
            self._remap_v = _affine_misfit(wrapped, v) < _affine_misfit(x, v)
        if not self._remap_v:
            return v
        if cell.rate is None:
            extra.setdefault("assumptions", []).append(
                ("dump_remap_v_first", "velocities of the wrapped positions (fix deform ... remap v) in a frame "
                 "without the box's rate (the first): they are used as they are"))
            return v
        return v + img @ cell.rate.T

    # ----------------------------------------------------------------------------------------------- checks
    def _check_finite(self, raw: RawFrame, lay: _Layout, path: str) -> None:
        cols = raw.arrays
        flags = raw.notes.get("nonfinite")
        if flags is not None and not any(flags[j] for j in lay.used):  # the parser saw no NaN/inf there
            return
        bad_any = None
        for j in lay.used:
            fin = np.isfinite(cols[j])
            if not fin.all():
                bad_any = ~fin if bad_any is None else (bad_any | ~fin)
        if bad_any is None:
            return
        bad = np.flatnonzero(bad_any)
        r = int(bad[0])
        names = [raw.columns[j] for j in lay.used if not np.isfinite(cols[j][r])]
        ids = None
        if lay.id is not None and np.isfinite(cols[lay.id][bad]).all():
            ids = cols[lay.id]
        raise DumpError(path, raw.row_lineno(r), f"non-finite value in column {', '.join(repr(c) for c in names)} for "
                        + _list_particles(bad, ids, raw))

    @staticmethod
    def _raise_duplicates(ids: np.ndarray, raw: RawFrame, path: str) -> None:
        _, first = np.unique(ids, return_index=True)
        repeat = np.ones(len(ids), dtype=bool)
        repeat[first] = False
        rows = np.flatnonzero(repeat)  # rows repeating an id seen before, in file order
        dup_ids = list(dict.fromkeys(int(i) for i in ids[rows]))
        msgs = []
        for d in dup_ids[:5]:
            where = [raw.row_lineno(int(r)) for r in np.flatnonzero(ids == d)]
            if raw.row_line is not None:
                msgs.append(f"id {d} at lines {', '.join(str(w) for w in where)}")
            else:
                msgs.append(f"id {d} at points {', '.join(str(int(r)) for r in np.flatnonzero(ids == d))}")
        more = f" and {len(dup_ids) - 5} more ids" if len(dup_ids) > 5 else ""
        raise DumpError(path, raw.row_lineno(int(rows[0])), "duplicate particle ids: " + "; ".join(msgs) + more)

    # --------------------------------------------------------------------------------------------- positions
    def _positions(self, raw: RawFrame, lay: _Layout, path: str, orig: RawFrame,
                   order: Optional[np.ndarray]) -> np.ndarray:
        """Positions of `raw` in box coordinates, unwrapped where possible (`orig`, `order`: for messages)."""
        cols = raw.arrays
        p = np.take(raw.matrix, lay.pos, axis=1) if raw.matrix is not None else _stack([cols[j] for j in lay.pos])
        kind = lay.pos_kind
        box = raw.box
        needs_box = kind in ("s", "su") or lay.image is not None
        if needs_box and box is None:
            what = "scaled coordinates" if kind in ("s", "su") else "image flags"
            hint = raw.notes.get("box_hint", "")
            raise DumpError(path, raw.atoms_line, f"{what} need the box (ITEM: BOX BOUNDS), which this frame does not "
                                                  f"have{hint}")
        if kind in ("", "s") and lay.image is None and not self.warned_wrapped:
            if box is not None and box.boundary is not None:
                per = box.periodic[: 2 if (self.dim == 2 or len(lay.pos) == 2) else 3]
                wrapped = any(per)
            else:
                wrapped = box is not None  # a box without periodicity flags (LIGGGHTS's VTK bounding box)
            if wrapped:
                self.warned_wrapped = True
                unknown = box is None or box.boundary is None
                warnings.warn(
                    f"{path}: positions are wrapped into the box"
                    + (" if it is periodic (the file does not say)" if unknown else " (periodic)")
                    + " and there are no image flags; particles crossing a periodic boundary will jump. "
                    "Dump xu yu zu or add ix iy iz.",
                    DumpWarning,
                    stacklevel=3,
                )
        if not needs_box or kind == "u":
            return p
        assert box is not None
        two = p.shape[1] == 2
        if two:
            if box.tilt is not None and (box.tilt[1] != 0 or box.tilt[2] != 0):
                raise DumpError(path, raw.atoms_line, "no z column, but the triclinic box has xz/yz tilt")
            p = np.column_stack([p, np.zeros(len(p))])
        if kind in ("s", "su"):
            p = box.from_scaled(p)
        if lay.image is not None:
            img = np.zeros((len(p), 3))
            for a, j in enumerate(lay.image):
                if j is not None:
                    img[:, a] = cols[j]
            nonint = np.flatnonzero((img != np.round(img)).any(axis=1))
            if nonint.size:
                r = int(nonint[0]) if order is None else int(order[nonint[0]])
                raise DumpError(path, orig.row_lineno(r), "image flag is not an integer")
            if img.any():
                p = p + box.image_shift(img)
        return p[:, :2] if two else p

    def _choose_dim(self, raw: RawFrame, x: np.ndarray, v: Optional[np.ndarray], path: str, where: str) -> int:
        if self.dim == 2:
            return 2
        if x.shape[1] == 2:
            if self.dim == 3:
                raise DumpError(path, raw.atoms_line, "dim=3 but the frame has no z column")
            return 2
        if self.dim == 3:
            return 3
        if len(x) == 0:
            return self.auto_dim or 3
        planar = is_planar(x, v)
        if self.auto_dim is None:
            self.auto_dim = 2 if planar else 3
            self.auto_from = where
        elif self.auto_dim == 2 and not planar:
            z = x[:, 2]
            raise DumpError(
                path, raw.frame_line,
                f"frame is not planar (z from {z.min():g} to {z.max():g}"
                + ("" if v is None or v.shape[1] < 3 else f", |vz| up to {np.abs(v[:, 2]).max():g}")
                + f"), but dim=2 was chosen automatically from the planar first frame ({self.auto_from}); "
                "pass dim=3 (or dim=2 to drop z anyway)",
            )
        return self.auto_dim

    # ------------------------------------------------------------------------------------------- assumptions
    def _assumptions(self, raw: RawFrame, lay: _Layout, has_v: bool) -> List[Tuple[str, str]]:
        notes: List[Tuple[str, str]] = []
        step = raw.notes.get("step_word", "step")
        dt_hint = raw.notes.get("dt_hint", "pass --timestep DT (the simulation's time step)")
        if self.timestep is None and raw.time is None:
            if not has_v:
                notes.append(("rates_per_step",
                              f"no velocity columns and no time step: time is the {step} number, so rates from "
                              f"position increments (and time integrals) are per {step}, not per unit time; {dt_hint}"))
            else:
                notes.append(("time_is_step",
                              f"no time step: time is the {step} number (the time column and the time integrals of "
                              f"persistent simplices are in {step}s; rates from velocities are per unit time); "
                              f"{dt_hint}"))
        if lay.id is None:
            notes.append(("ids_from_order",
                          "no particle ids: particles are identified by their order in each file, which is right only "
                          "if none was added or removed (record ids: the 'id' recorder of VTKRecorder, column id)"))
        return notes
