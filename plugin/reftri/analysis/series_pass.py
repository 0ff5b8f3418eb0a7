"""The one pass of `reftri inspect` over a run's snapshots: everything the figures need from the VTU series.

The figures (`reftri.analysis.figure_registry`) say what they need; `scan_series` reads every step once and
collects only that:

- ``states``: the snapshots of the chosen states (figs. 9, 10, 13, 14);
- ``bands``: the band located at every step (`reftri.analysis.band.locate_band`; the band figures, fig. 9);
- ``mean_D``: 3D, the mean rate of deformation D of every region at every step, from the VTU simplices
  (`mean_D_rows`);
- ``mask``: the particle-attached mask of fig. 11 and its gdot_max statistics at every step. Without
  ``--mask-ids`` the mask is drawn around the middle of the last step's band (the paper's steady-state band),
  so that step is read first; when it has no single dominant band, the latest step that has one draws it,
  from the slim copies (positions, ids, gdot_max) kept during the pass, without reading the series again.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, FrozenSet, List, Optional, Sequence

import numpy as np

from reftri.analysis.rundata import Missing, RunData, Snapshot

#: what a figure may need from the series
NEEDS = frozenset({"states", "bands", "mask", "mean_D"})
#: the independent components of D, 0-based (i, j)
D_COMPONENTS = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))


@dataclass
class SeriesProducts:
    """What the pass collected, by index into `RunData.entries`."""

    snaps: Dict[int, Snapshot] = field(default_factory=dict)  #: the chosen states that could be read
    bands: Dict[int, Any] = field(default_factory=dict)  #: `band.Band` per step
    mask: Optional[List[int]] = None  #: particle ids of the fig. 11 mask polygon
    mask_source: Optional[str] = None
    mask_rows: List[Dict[str, float]] = field(default_factory=list)  #: `figures.mask_statistics` per step
    mean_D: List[Dict[str, Any]] = field(default_factory=list)  #: `mean_D_rows` per 3D step
    vertical: Optional[int] = None  #: 3D: the axis taken as up for the bands' dip (the most compressive)

    def shown(self, sel: Sequence[int]) -> List[int]:
        """The chosen states that could be read."""
        return [i for i in sel if i in self.snaps]


def mask_from_band(snap: Snapshot, band) -> List[int]:
    """Particle ids at the corners of a mask over the middle of a located 2D band (paper fig. 11)."""
    from reftri.analysis.band import band_polygon

    corners = band_polygon(band, snap.x)
    ok = ~snap.excluded
    cand = np.flatnonzero(ok) if ok.any() else np.arange(snap.x.shape[0])
    ids = []
    for c in corners:
        j = cand[int(np.argmin(np.sum((snap.x[cand, :2] - c) ** 2, axis=1)))]
        ids.append(int(snap.ids[j]))
    if len(set(ids)) < 3:
        raise Missing("the band is too small for a mask polygon")
    return ids


def loading_axis(s: Snapshot) -> Optional[int]:
    """3D: the axis of the most negative mean D_ii over the valid simplices (the loading axis of a triaxial
    compression, the 'up' of a band's dip); None without D."""
    if s.dim != 3 or "D" not in s.cell_data or not s.cells.size:
        return None
    ok = s.valid
    diag = [np.nanmean(s.tensor("D", k, k)[ok]) if ok.any() else np.nan for k in range(3)]
    return int(np.nanargmin(diag)) if np.isfinite(diag).any() else None


def mean_D_rows(i: int, s: Snapshot, regions: Dict[str, Any]) -> List[Dict[str, Any]]:
    """The mean of each independent component of D over the valid simplices of each region ('all' first)
    whose centroid is inside, at one 3D step."""
    from reftri.core.regions import resolve_region

    if s.dim != 3 or "D" not in s.cell_data or not s.cells.size:
        return []
    ok = s.valid
    cen = s.centroids
    comps = {f"D{a + 1}{b + 1}": s.tensor("D", a, b) for a, b in D_COMPONENTS}
    rows = []
    for name, reg in [("all", None)] + list(regions.items()):
        try:
            inside = ok if reg is None else ok & resolve_region(reg, s.frame()).contains(cen)
        except (ValueError, KeyError):  # a particle-attached region whose particles are gone
            continue
        row: Dict[str, Any] = {"index": i, "step": s.step, "time": s.time, "region": name, "n": int(inside.sum())}
        for k, v in comps.items():
            row[k] = float(np.mean(v[inside])) if inside.any() else float("nan")
        rows.append(row)
    return rows


class _Pass:
    """State of one pass (see `scan_series`)."""

    def __init__(self, run: RunData, needs: FrozenSet[str], sel: Sequence[int], *, mask_ids, n_boot: int, seed: int,
                 attempt: Callable[[str, Callable[[], Any]], Any]):
        self.run = run
        self.needs = needs
        self.sel = set(sel)
        self.n_boot = n_boot
        self.seed = seed
        self.attempt = attempt
        self.out = SeriesProducts(mask=list(mask_ids) if mask_ids else None)
        if self.out.mask:
            self.out.mask_source = "given (--mask-ids)"
        self.need_bands = bool(needs & {"bands", "mask"})
        self.slims: Dict[int, Snapshot] = {}  # kept while the mask is unknown
        self.first: Optional[tuple] = None  # (index, snapshot) of the step read ahead of the pass
        edge = run.edge_length()
        self.edge = edge if np.isfinite(edge) and edge > 0 else None

    # ------------------------------------------------------------------ per step
    def band_of(self, s: Snapshot):
        """The band of one step; the strip along the hull (flexible boundaries shear fast) left out:
        half a simplex edge."""
        from reftri.analysis.band import locate_band

        margin = 0.5 * (self.edge if self.edge is not None else 4.0 * s.mean_diameter)
        if s.dim == 3 and self.out.vertical is None:
            self.out.vertical = loading_axis(s)
        return locate_band(s.centroids, s.gdot, mean_diameter=s.mean_diameter, valid=s.valid, n_boot=self.n_boot,
                           seed=self.seed, margin=margin if np.isfinite(margin) else 0.0, hull_points=s.x,
                           vertical=self.out.vertical if s.dim == 3 else None)

    def locate(self, i: int, s: Snapshot) -> None:
        if i in self.out.bands or "gdot_max" not in s.cell_data or not s.cells.size:
            return
        b = self.attempt(f"band at step {s.step}", lambda: self.band_of(s))
        if b is not None:
            self.out.bands[i] = b

    def set_mask(self, s: Snapshot, band) -> bool:
        try:
            self.out.mask = mask_from_band(s, band)
        except (Missing, ValueError) as exc:
            self.run.problems.append(f"fig. 11 mask: {exc}")
            return False
        self.out.mask_source = f"drawn around the middle of the band at step {s.step}"
        return True

    def mask_row(self, i: int, s: Snapshot) -> None:
        from reftri.analysis.figures import mask_statistics

        e = self.run.entries[i]
        r = self.attempt(f"fig. 11 at step {e.step}", lambda: mask_statistics(s, self.out.mask))
        if r is not None:
            r["index"] = i
            r["axial_strain"] = self.run.value("axial_strain", e)
            self.out.mask_rows.append(r)

    def collect(self, i: int, s: Snapshot) -> None:
        if "states" in self.needs and i in self.sel:
            self.out.snaps[i] = s
        if self.need_bands:
            self.locate(i, s)
        if "mean_D" in self.needs:
            self.out.mean_D.extend(mean_D_rows(i, s, self.run.regions))
        if "mask" in self.needs:
            if self.out.mask is not None:
                self.mask_row(i, s)
            else:
                self.slims[i] = s.slim()

    # ------------------------------------------------------------------ the pass
    def last_readable(self) -> Optional[int]:
        """Read the last readable step first: its band draws the default mask."""
        for i in reversed(range(len(self.run.entries))):
            s = self.run.load(self.run.entries[i])
            if s is not None:
                self.first = (i, s)
                return i
        return None

    def run_pass(self, progress: bool) -> SeriesProducts:
        run, out = self.run, self.out
        entries = run.entries
        if "mask" in self.needs and out.mask is None:
            last = self.last_readable()
            if last is not None and "gdot_max" in self.first[1].cell_data:
                self.locate(last, self.first[1])
                b = out.bands.get(last)
                if b is not None and b.dominant:
                    self.set_mask(self.first[1], b)
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=len(entries), desc="reftri inspect", unit="step", file=sys.stderr,
                       disable=len(entries) < 2)
        first_gdot = None
        for i, e in enumerate(entries):
            s = self.first[1] if self.first is not None and self.first[0] == i else run.load(e)
            if bar is not None:
                bar.update(1)
            if s is None:
                continue
            if first_gdot is None:
                first_gdot = "gdot_max" in s.cell_data
            self.collect(i, s)
        if bar is not None:
            bar.close()
        if "mask" in self.needs and out.mask is None:
            self.mask_after_the_pass()
        if first_gdot is False:
            run.problems.append("the VTU files have no gdot_max cell array")
        return out

    def mask_after_the_pass(self) -> None:
        """No single dominant band at the last step: the latest step that has one draws the mask."""
        out = self.out
        dom = [i for i in sorted(out.bands) if out.bands[i].dominant]
        if not dom:
            self.run.note("fig. 11: no step has a single dominant band to draw the mask from: give --mask-ids")
            return
        j = dom[-1]
        if j in self.slims and self.set_mask(self.slims[j], out.bands[j]):
            self.run.note(f"fig. 11: no single dominant band at the last step; the mask follows the band "
                          f"of step {self.slims[j].step}, the latest with one")
            for i in sorted(self.slims):
                self.mask_row(i, self.slims[i])
        self.slims.clear()


def scan_series(run: RunData, needs: FrozenSet[str], sel: Sequence[int], *, mask_ids=None, n_boot: int = 20,
                seed: int = 0, progress: bool = True,
                attempt: Optional[Callable[[str, Callable[[], Any]], Any]] = None) -> SeriesProducts:
    """Read every step of the series once and collect what `needs` asks for (see the module docstring).

    `attempt(label, fn)` runs one computation and returns None when it fails (the caller reports why);
    by default failures propagate.
    """
    unknown = set(needs) - NEEDS
    if unknown:
        raise ValueError(f"unknown series needs {sorted(unknown)}; known: {sorted(NEEDS)}")
    if not needs or not run.entries:
        return SeriesProducts(mask=list(mask_ids) if mask_ids else None,
                              mask_source="given (--mask-ids)" if mask_ids else None)
    p = _Pass(run, frozenset(needs), sel, mask_ids=mask_ids, n_boot=n_boot, seed=seed,
              attempt=attempt or (lambda label, fn: fn()))
    out = p.run_pass(progress)
    if "states" in needs and not out.shown(sel):
        run.problems.append("none of the chosen states could be read")
    return out
