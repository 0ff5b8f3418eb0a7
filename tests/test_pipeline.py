"""The seams of the pipeline (issue #11): Tracker without files, sinks, frame sources, the worker, the options.

- the Tracker computes only; sinks receive every result; `Tracker.run` takes any frame source;
- the worker in a process and inline give identical rows;
- boundary scalars are referred to the row's time in one place, and D22_bc (eq. 17) is derived there;
- the command line maps onto TrackerConfig field by field; the README's option table is the registry's;
- the run folder is refused when it holds an earlier run, unless overwrite.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest

import reftri
from reftri.core.boundary import BoundaryAligner, platen_rate
from reftri.core.config import TrackerConfig, iter_options, options_table
from reftri.core.tracker import CollectingSink, Tracker
from reftri.io import schema
from reftri.io.sinks import RunFolderError, run_folder_sinks, run_folder_tracker
from reftri.io.sources import NpzSource, RunFolderSource, save_frames_npz

from conftest import packing

ROOT = Path(__file__).resolve().parents[1]


def moving_frames(n_frames=4, n=900, seed=0, with_v=True):
    x, r = packing(n, 2, seed=seed)
    L0 = np.array([[0.01, 0.004], [0.0, -0.02]])
    ids = np.arange(len(x)) * 3 + 7
    out = []
    for k in range(n_frames):
        xk = x + (x @ L0.T) * k
        v = xk @ L0.T if with_v else None
        out.append((reftri.Frame(ids, xk, v, r, time=float(k), step=10 * k,
                                 extra={"coordination": np.full(len(x), 4)}),
                    {"H": 10.0 - k, "v_bc": 0.5, "sigma": float(k * k)}))
    return out


def test_tracker_without_sinks_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    sink = CollectingSink()
    summary = Tracker(TrackerConfig(edge_length=4.0, count=300, seed=1), sinks=[sink]).run(moving_frames())
    assert len(sink.results) == 4 and summary["n_steps"] == 4
    assert list(tmp_path.iterdir()) == []
    r = sink.results[-1]
    assert abs(r.statistics["all"].plain["D22"].mean + 0.02) < 1e-12  # homogeneous L: exact


def test_a_config_with_a_folder_needs_its_sinks(tmp_path):
    with pytest.raises(ValueError, match="computes only"):
        Tracker(TrackerConfig(edge_length=4.0, out=str(tmp_path / "x")))


def test_worker_process_and_inline_give_identical_rows(tmp_path):
    from reftri.sim.worker import TrackerWorker

    rows = {}
    for how in ("inline", "process"):
        cfg = TrackerConfig(edge_length=4.0, count=400, seed=5, rate="increment", mode="persistent",
                            out=str(tmp_path / how), regions={"low": reftri.Box((0, 0), (15, 15))})
        w = TrackerWorker(cfg, inline=how == "inline")
        for frame, scalars in moving_frames(5):
            w.submit(frame, scalars)
        w.close()
        rows[how] = (tmp_path / how / "stats.csv").read_text()
    assert rows["inline"] == rows["process"] and rows["inline"].count("\n") == 5


def test_increment_rows_get_midpoint_scalars_and_eq17():
    sink = CollectingSink()
    Tracker(TrackerConfig(edge_length=4.0, count=200, seed=1, rate="increment"), sinks=[sink]).run(moving_frames(3))
    r0 = sink.results[0]
    assert r0.time == 0.5 and r0.scalars["H"] == 9.5 and r0.scalars["sigma"] == 0.5
    assert r0.scalars["D22_bc"] == platen_rate(0.5, 9.5) == -2 * 0.5 / 9.5  # derived after averaging
    sink = CollectingSink()
    Tracker(TrackerConfig(edge_length=4.0, count=200, seed=1), sinks=[sink]).run(moving_frames(2))
    assert sink.results[1].scalars["H"] == 9.0 and sink.results[1].scalars["D22_bc"] == -2 * 0.5 / 9.0


def test_aligner_keeps_a_given_D22_bc_and_new_quantities():
    a = BoundaryAligner(increment=True)
    assert a.row_scalars({"H": 2.0, "v_bc": 1.0}) == {"H": 2.0, "v_bc": 1.0, "D22_bc": -1.0}
    assert a.row_scalars({"H": 1.0, "v_bc": 1.0, "new": 3.0, "D22_bc": 7.0}) == \
        {"H": 1.5, "v_bc": 1.0, "new": 3.0, "D22_bc": 7.0}


def test_run_folder_refused_unless_overwrite(tmp_path):
    cfg = TrackerConfig(edge_length=4.0, count=100, seed=1, out=str(tmp_path))
    run_folder_tracker(cfg).run(moving_frames(3))
    n_vtu = len(list(tmp_path.glob("reftri_*.vtu")))
    assert n_vtu == 3
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(RunFolderError, match="earlier run"):
        run_folder_sinks(cfg)
    run_folder_tracker(cfg.replace(overwrite=True)).run(moving_frames(2))
    assert len(list(tmp_path.glob("reftri_*.vtu"))) == 2  # the old series is gone, not mixed in
    assert (tmp_path / "notes.txt").read_text() == "mine"  # and only the old run's files were removed
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["n_steps"] == 2 and s["config"]["overwrite"] is True


def test_summary_stores_regions_as_data(tmp_path):
    box = reftri.Box((1.0, 2.0), (8.0, 9.5))
    run_folder_tracker(edge_length=4.0, count=100, seed=1, out=str(tmp_path), regions={"mid": box}).run(
        moving_frames(2))
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["config"]["regions"]["mid"] == {"type": "Box", "lo": [1.0, 2.0], "hi": [8.0, 9.5]}
    assert schema.summary_regions(s)["mid"] == box
    assert s["last_row"]["mid_n"] > 0 and "mid_D22_area_mean" in s["last_row"]


def test_npz_and_run_folder_sources_give_the_same_statistics(tmp_path):
    items = moving_frames(3)
    npz = save_frames_npz(tmp_path / "frames.npz", items)
    back = list(NpzSource(npz))
    assert [f.step for f, _ in back] == [0, 10, 20] and back[1][1] == items[1][1]
    np.testing.assert_array_equal(back[2][0].x, items[2][0].x)
    cfg = TrackerConfig(edge_length=4.0, count=300, seed=9, exclude_rattlers=False)
    a, b = CollectingSink(), CollectingSink()
    Tracker(cfg, sinks=[a]).run(items)
    Tracker(cfg, sinks=[b]).run(back)
    assert [schema.stats_row(r) for r in a.results] == [schema.stats_row(r) for r in b.results]
    # a run folder read back: its points, ids, radii and velocities at each written step
    run_folder_tracker(cfg.replace(out=str(tmp_path / "run"))).run(items)
    again = list(RunFolderSource(tmp_path / "run"))
    assert [f.step for f, _ in again] == [0, 10, 20]
    f2 = again[2][0]
    np.testing.assert_allclose(f2.x, items[2][0].x)
    np.testing.assert_allclose(f2.v, items[2][0].v)
    assert again[2][1]["H"] == 8.0 and "all_D22_mean" not in again[2][1]


def _parse(argv):
    from reftri.cli.options import add_tracker_options, tracker_config

    p = argparse.ArgumentParser()
    add_tracker_options(p)
    return tracker_config(p.parse_args(argv), has_velocities=True)


@pytest.mark.parametrize("f", [f for f in iter_options() if f.metadata.get("cli")], ids=lambda f: f.name)
def test_every_flag_sets_its_option(f):
    values = {int: "7", float: "0.25", str: None}
    t = str(f.type)
    if f.name == "out":
        cfg = _parse(["--out", "somewhere"])
        assert cfg.out == "somewhere"
        return
    if "bool" in t:
        cfg = _parse(["--out", "o", f.metadata["cli"]])
        assert getattr(cfg, f.name) is True
        return
    if f.metadata.get("choices"):
        val = f.metadata["choices"][-1]
        cfg = _parse(["--out", "o", f.metadata["cli"], str(val)])
        assert getattr(cfg, f.name) == val
        return
    raw = values[int] if ("int" in t and "float" not in t) else values[float]
    cfg = _parse(["--out", "o", f.metadata["cli"], raw])
    assert getattr(cfg, f.name) == type(getattr(cfg, f.name))(raw)


def test_special_flags():
    cfg = _parse(["--out", "o", "--keep-rattlers", "--region", "a=0,0,1,2"])
    assert cfg.exclude_rattlers is False and cfg.regions["a"] == reftri.Box((0.0, 0.0), (1.0, 2.0))
    assert _parse(["--out", "o"]).exclude_rattlers is True
    with pytest.raises(SystemExit, match="count"):
        _parse(["--out", "o", "--count", "0"])


def test_readme_option_table_is_the_registry():
    text = (ROOT / "README.md").read_text()
    m = re.search(r"<!-- options:begin -->\n(.*?)<!-- options:end -->", text, re.S)
    assert m, "README.md has no generated option table (<!-- options:begin --> ... <!-- options:end -->)"
    assert m.group(1).strip() == options_table(markdown=True).strip(), \
        "README's option table differs from the registry: paste the output of `reftri options --markdown`"


def test_every_option_is_documented():
    for f in dataclasses.fields(TrackerConfig):
        assert f.metadata.get("help") and f.metadata.get("group"), f.name


def test_selftest_passes():
    from reftri.cli import main

    assert main(["selftest"]) == 0


# ------------------------------------------------------------------ the adapters' own options (one registry)
def test_readme_adapter_tables_are_the_registry():
    """Every generated table of the README (TrackerConfig's and each adapter's) is the registry's output."""
    from reftri.cli.options import README_TABLES, update_readme

    text = (ROOT / "README.md").read_text()
    for marker in README_TABLES:
        assert f"<!-- {marker}:begin -->" in text, marker
    assert update_readme(text) == text, \
        "README's generated tables differ from the registry: run `reftri options --readme README.md`"


def test_engine_signature_docstring_and_checks_come_from_the_registry():
    import inspect

    from reftri.core.adapter_config import ENGINE_DEFAULT_OUT, EngineOptions
    from reftri.sim import yade

    sig = inspect.signature(yade.engine).parameters
    assert list(sig)[:4] == ["iterPeriod", "edge_length", "count", "out"]  # positional, as scripts use them
    assert sig["iterPeriod"].default == EngineOptions().iterPeriod
    assert sig["edge_length"].default == TrackerConfig().edge_length and sig["count"].default == TrackerConfig().count
    assert sig["out"].default == ENGINE_DEFAULT_OUT
    doc = yade.engine.__doc__
    for f in dataclasses.fields(EngineOptions) + dataclasses.fields(TrackerConfig):
        assert f"  {f.name}" in doc, f"engine docstring lacks {f.name}"
        assert f.metadata["help"][:40] in doc
    # the engine's keyword set is exactly EngineOptions' fields (besides iterPeriod, positional)
    assert yade._ENGINE_KEYWORDS == {f.name for f in dataclasses.fields(EngineOptions)} - {"iterPeriod"}
    assert not yade._ENGINE_KEYWORDS & {f.name for f in dataclasses.fields(TrackerConfig)}
    for bad, what in ((dict(iterPeriod=0), "iterPeriod"), (dict(iterPeriod=2.5), "iterPeriod"),
                      (dict(worker="thread"), "worker"), (dict(on_error="ignore"), "on_error"),
                      (dict(label="not a name"), "label"), (dict(dim=4), "dim"), (dict(max_pending=0), "max_pending"),
                      (dict(persistent_count=-1), "persistent_count"),
                      (dict(persistent_edge_diameters=0.0), "persistent_edge_diameters")):
        with pytest.raises(ValueError, match=what):
            EngineOptions(**bad)
    assert EngineOptions(iterPeriod=20.0).iterPeriod == 20 and EngineOptions(persistent_vtu_every=0).persistent_vtu_every == 0


@pytest.mark.parametrize("command", ["liggghts", "dumps", "watch"])
def test_every_adapter_flag_sets_its_option(command):
    """Each of the command's own flags (`reftri.core.adapter_config`) lands in its option, by its name."""
    from reftri.cli import dumps, liggghts
    from reftri.cli.options import adapter_options
    from reftri.core.adapter_config import DumpsOptions, LiggghtsOptions, WatchOptions

    configure, classes, positional = {
        "liggghts": (liggghts.configure_parser, [LiggghtsOptions], "in.x"),
        "dumps": (dumps.configure_dumps, [DumpsOptions], "d.*"),
        "watch": (dumps.configure_watch, [WatchOptions, DumpsOptions], "dir"),
    }[command]
    p = argparse.ArgumentParser()
    configure(p)
    for cls in classes:
        defaults = adapter_options(p.parse_args([positional, "--out", "o"]), cls)
        assert defaults == cls(), "the flags' defaults are the registry's"
        for f in dataclasses.fields(cls):
            flag, t = f.metadata["cli"], str(f.type)
            if "bool" in t:
                args = [flag]
                want = not f.default
            elif f.metadata["argparse"].get("nargs") == 2:
                args, want = [flag, "a", "1", flag, "b", "2"], [["a", "1"], ["b", "2"]]
            elif f.metadata["argparse"].get("action") == "append":
                args, want = [flag, "a", flag, "b=c"], ["a", "b=c"]
            elif "int" in t:
                args, want = [flag, "7"], 7
            elif "float" in t:
                args, want = [flag, "0.25"], 0.25
            else:
                args, want = [flag, "somewhere"], "somewhere"
            got = adapter_options(p.parse_args([positional, "--out", "o", *args]), cls)
            assert getattr(got, f.name) == want, (command, flag)
            for alias in f.metadata["aliases"]:
                got = adapter_options(p.parse_args([positional, "--out", "o", alias]), cls)
                assert getattr(got, f.name) == want, (command, alias)
