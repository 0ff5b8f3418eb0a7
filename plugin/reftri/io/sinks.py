"""The run folder's sinks: what a Tracker's results become on disk (`reftri.io.schema` names them).

- `VtuSeriesSink`: ``<name>_<step>.vtu`` per output step (every `vtu_every`, and the last), ``<name>.pvd``;
- `StatsCsvSink`: ``stats.csv``, one row per step (`schema.stats_row`);
- `SummaryJsonSink`: ``summary.json`` at the end (options with regions as data, counts, the last row).

Every file is replaced atomically (`reftri.io.vtu`), so an interrupted run leaves valid files, and
`run_folder_sinks` refuses a folder that holds an earlier run unless `overwrite` (which removes the old run's
files, and only those).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np

from reftri.core.config import TrackerConfig, config_to_data
from reftri.core.kinematics import shear_direction_2d
from reftri.core.tracker import StepResult
from reftri.io import schema
from reftri.io.vtu import CsvTable, SeriesWriter, pad3, write_json


class RunFolderError(ValueError):
    """The run folder cannot be used (it holds an earlier run, or cannot be written)."""


def earlier_run_files(out: Path, name: str = "reftri") -> List[Path]:
    """Files of an earlier run of series `name` in `out` (its PVD, VTUs, stats.csv, summary.json, error.log)."""
    out = Path(out)
    if not out.is_dir():
        return []
    found = [out / n for n in (f"{name}.pvd", schema.STATS_NAME, schema.SUMMARY_NAME, schema.ERROR_LOG_NAME)
             if (out / n).exists()]
    found += sorted(out.glob(f"{name}_[0-9]*.vtu"))
    found += [p for p in [out / "field.pvd"] if p.exists()] + sorted(out.glob("field_[0-9]*.vti"))
    found += sorted(out.glob(f".{name}_*.tmp*")) + sorted(out.glob(".stats.csv.tmp*")) \
        + sorted(out.glob(".summary.json.tmp*")) + sorted(out.glob(f".{name}.pvd.tmp*"))
    return found


def prepare_run_folder(out: Path, name: str = "reftri", *, overwrite: bool = False) -> Path:
    """Create `out`, or check that it holds no earlier run (removing that run's files with `overwrite`)."""
    out = Path(out)
    old = earlier_run_files(out, name)
    if old:
        if not overwrite:
            raise RunFolderError(
                f"{out} holds an earlier run ({len(old)} files: {', '.join(p.name for p in old[:3])}"
                f"{', ...' if len(old) > 3 else ''}); choose another folder, or overwrite it "
                "(--overwrite, or overwrite=True)")
        for p in old:
            p.unlink(missing_ok=True)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RunFolderError(f"cannot create the run folder {out}: {exc.strerror or exc}") from exc
    probe = out / f".{name}.write-test"
    try:
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise RunFolderError(f"cannot write in the run folder {out}: {exc.strerror or exc}") from exc
    return out


class VtuSeriesSink:
    """The simplices of each output step as a VTU series with its PVD (cell and point arrays: schema)."""

    def __init__(self, out: Path, name: str = "reftri", *, every: int = 1, count: Optional[int] = None,
                 compression: Optional[str] = None):
        self.writer = SeriesWriter(Path(out), name, compression=compression)
        self.every = int(every)
        self.count = count
        self.n_seen = 0
        self._unwritten: Optional[StepResult] = None

    def write(self, result: StepResult) -> None:
        if not self.every:
            return
        if self.n_seen % self.every == 0:
            self._write(result)
            self._unwritten = None
        else:
            self._unwritten = result  # close() writes the last step if it was skipped
        self.n_seen += 1

    def _write(self, r: StepResult) -> Path:
        f = r.fields
        point_data: Dict[str, Any] = {"id": r.point_ids, "radius": r.radii, "velocity": r.velocities}
        if "coordination" in r.point_extra:
            point_data[schema.POINT_ARRAY_COORDINATION] = r.point_extra["coordination"]
        point_data["excluded"] = np.asarray(r.excluded).astype(np.int8)
        if r.n_primary is not None:
            point_data[schema.POINT_ARRAY_IMAGE_OF] = np.concatenate(
                [np.full(r.n_primary, -1, dtype=np.int64), np.asarray(r.image_of, dtype=np.int64)])
        point_data.update(r.point_data)  # per-particle fields (config.point_fields): field_*
        cells = r.simplices
        k = self.count
        # the sample is in random order: the first k are a random subset (cut before the derived arrays are made:
        # the same values, elementwise, for only the simplices written)
        cut = (lambda a: a[:k]) if k is not None and cells.shape[0] > k else (lambda a: a)
        cells = cut(cells)
        cell_data: Dict[str, Any] = {
            "L": cut(f.L), "D": cut(f.D), "W": cut(f.W), "tr_L": cut(f.tr_L), "gdot_max": cut(f.gdot_max),
            "quality": cut(f.quality), "flag": cut(f.flags), "simplex_id": cut(r.simplex_index),
        }
        if f.theta is not None:
            theta = cut(f.theta)
            cell_data["theta"] = theta
            cell_data["theta_deg"] = np.degrees(theta)
            cell_data["plane_normal"] = pad3(np.stack([np.cos(theta), np.sin(theta)], axis=1))
            cell_data["shear_direction"] = pad3(shear_direction_2d(theta))
        else:
            cell_data["plane_normal"] = cut(f.normal)
            cell_data["shear_direction"] = cut(f.tangent)
        if r.persistent:
            for name, v in r.integrals.items():
                cell_data[name] = cut(v)
        path = self.writer.write(r.time, r.step, r.points, cells, point_data, cell_data)
        r.files["vtu"] = str(path)
        return path

    def close(self, summary: Dict[str, Any]) -> None:
        if self._unwritten is not None:  # vtu_every skipped the last step: the series ends there
            self._write(self._unwritten)
            self._unwritten = None


class VtiSeriesSink:
    """The gridded field of each output step (StepResult.grid, config.field_grid) as a VTI series
    `field_<step>.vti` with `field.pvd`, on the steps the VTU series writes."""

    def __init__(self, out: Path, name: str = "field", *, every: int = 1):
        from reftri.io.vti import ImageSeriesWriter

        self.writer = ImageSeriesWriter(Path(out), name)
        self.every = int(every)
        self.n_seen = 0
        self._unwritten: Optional[StepResult] = None

    def write(self, result: StepResult) -> None:
        if not self.every or result.grid is None:
            return
        if self.n_seen % self.every == 0:
            self._write(result)
            self._unwritten = None
        else:
            self._unwritten = result
        self.n_seen += 1

    def _write(self, r: StepResult) -> None:
        g = r.grid
        r.files["vti"] = str(self.writer.write(r.time, r.step, g.shape, g.origin, g.spacing, g.point_data()))

    def close(self, summary: Dict[str, Any]) -> None:
        if self._unwritten is not None:
            self._write(self._unwritten)
            self._unwritten = None


class StatsCsvSink:
    """stats.csv: a row per step, one complete line appended per step (`reftri.io.vtu.CsvTable`)."""

    def __init__(self, path: Path):
        self.table = CsvTable(Path(path))
        self.last_row: Optional[Dict[str, Any]] = None

    def write(self, result: StepResult) -> None:
        row = schema.stats_row(result)
        self.table.append(row)
        self.last_row = row

    def close(self, summary: Dict[str, Any]) -> None:
        summary["last_row"] = self.last_row


class SummaryJsonSink:
    """summary.json, written when the run closes: the summary with the options' regions as data."""

    def __init__(self, path: Path, config: TrackerConfig):
        self.path = Path(path)
        self.config = config
        self.last_row: Optional[Dict[str, Any]] = None

    def write(self, result: StepResult) -> None:
        self.last_row = None  # the stats sink, when attached before, puts last_row into the summary

    def close(self, summary: Dict[str, Any]) -> None:
        summary["config"] = config_to_data(self.config, schema.region_to_json)
        summary.setdefault("last_row", None)
        write_json(self.path, summary)


def run_folder_sinks(config: TrackerConfig, *, overwrite: Optional[bool] = None, prepared: bool = False) -> List[Any]:
    """The sinks of a run folder `config.out`: the VTU series, stats.csv, summary.json (in this order).

    The folder is checked first (`prepare_run_folder`) unless `prepared` says the caller did (the worker
    process: its parent checked before starting it).
    """
    if config.out is None:
        return []
    ow = config.overwrite if overwrite is None else overwrite
    out = Path(config.out)
    if not prepared:
        prepare_run_folder(out, config.name, overwrite=ow)
    else:
        out.mkdir(parents=True, exist_ok=True)
    sinks = [
        VtuSeriesSink(out, config.name, every=config.vtu_every, count=config.vtu_count,
                      compression=config.compression),
        StatsCsvSink(out / schema.STATS_NAME),
        SummaryJsonSink(out / schema.SUMMARY_NAME, config),
    ]
    if config.field_grid is not None:
        sinks.insert(1, VtiSeriesSink(out, "field", every=config.vtu_every))
    return sinks


def config_without_output(config: TrackerConfig) -> TrackerConfig:
    """The same options with no run folder (for a Tracker whose sinks are attached by hand)."""
    return dataclasses.replace(config, out=None)


def run_folder_tracker(config: Optional[TrackerConfig] = None, **options: Any):
    """A Tracker writing the run folder `config.out` (`run_folder_sinks`): the pipeline with files in one call."""
    from reftri.core.tracker import Tracker

    if config is None:
        config = TrackerConfig(**options)
    elif options:
        config = config.replace(**options)
    return Tracker(config, sinks=run_folder_sinks(config))
