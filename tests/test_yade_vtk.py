"""The post-hook on YADE's own output: VTKRecorder `spheres` files, recorded in a real YADE run.

tests/yade_scenes/vtkrecorder_scene.py moves 96 spheres (a plane lattice) in the homogeneous field v = L x and
records them with VTKRecorder (spheres + velocity + id + coordNumber + facets; and spheres alone) and with the
reftri engine itself. `reftri dumps` on the VTKRecorder files, with the engine's options, must give the
engine's statistics; positions-only files give L from central differences, and say what was assumed.
"""
from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, run_yade
from reftri.cli import main
from reftri.io.dumps import dump_files, iter_dump_frames

SCENE = ROOT / "tests" / "yade_scenes" / "vtkrecorder_scene.py"
STEPS = list(range(0, 401, 50))
DT = 1e-4
OPTIONS = ["--count", "200", "--edge-length", "0.03", "--seed", "3"]  # the engine's, in the scene


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("vtkrecorder")
    (out / "vtk").mkdir()
    res = run_yade(SCENE, str(out), timeout=300)
    assert res.returncode == 0 and "REFTRI-VTK-DONE" in res.stdout, res.stdout[-2000:] + res.stderr[-2000:]
    return out


def _stats(path: Path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.mark.yade
def test_recorder_files_found_and_read(recorded):
    vtk = recorded / "vtk"
    # the facets recorder's mesh files beside the spheres are left aside
    assert [f.name for f in dump_files(vtk, name_pattern="full-*")] == [f"full-spheres.{s}.vtu" for s in STEPS]
    frames = list(iter_dump_frames(vtk / "full-spheres.*.vtu", timestep=DT))
    assert [f.step for f in frames] == STEPS
    assert frames[-1].time == pytest.approx(400 * DT)
    L = np.array([[0.0, 0.2], [0.0, -0.1]])
    first = frames[0]
    assert first.dim == 2 and first.ids.tolist() == list(range(96))  # body ids from the 'id' recorder
    # v = L x0, recorded after one step of motion (x = x0 + v dt: 1e-5 relative) and in float32 positions
    np.testing.assert_allclose(first.v, first.x @ L.T, rtol=1e-4, atol=1e-9)
    np.testing.assert_array_equal(first.radii, np.full(96, 0.0025))
    assert first.extra["coordination"].tolist() == [0] * 96  # coordNumber (cell data), nothing touches
    assert "assumptions" not in first.extra  # time step, ids and contact counts all known


@pytest.mark.yade
def test_post_hook_gives_the_engine_statistics(recorded, tmp_path, capsys):
    rc = main(["dumps", str(recorded / "vtk" / "full-spheres.*.vtu"), "--out", str(tmp_path / "post"),
               "--timestep", str(DT), "--keep-rattlers", *OPTIONS])
    assert rc == 0
    assert "reftri: warning" not in capsys.readouterr().err
    engine = _stats(recorded / "engine" / "stats.csv")
    post = _stats(tmp_path / "post" / "stats.csv")
    assert list(post[0]) == list(engine[0])  # the same outputs, column for column
    assert [r["step"] for r in post] == [r["step"] for r in engine] == [str(s) for s in STEPS]
    for a, b in zip(engine, post):
        assert float(b["time"]) == pytest.approx(float(a["time"]), abs=1e-12)
        for q in ("D22", "D12", "W12", "gdot_max"):
            x, y = float(a[f"all_{q}_mean"]), float(b[f"all_{q}_mean"])
            assert math.isclose(x, y, rel_tol=1e-5), (q, a["step"], x, y)
    for q, want in (("D22", -0.1), ("D12", 0.1), ("W12", 0.1)):
        assert float(post[0][f"all_{q}_mean"]) == pytest.approx(want, rel=1e-4)


@pytest.mark.yade
def test_positions_only_recorder_files(recorded, tmp_path, capsys):
    pattern = str(recorded / "vtk" / "pos-spheres.*.vtu")
    rc = main(["dumps", pattern, "--out", str(tmp_path / "steps"), *OPTIONS])
    err = capsys.readouterr().err
    assert rc == 0
    assert err.count("no velocity columns and no time step: time is the iteration number") == 1
    assert err.count("no particle ids") == 1 and err.count("rattlers cannot be excluded") == 1
    per_step = _stats(tmp_path / "steps" / "stats.csv")
    assert float(per_step[0]["all_D12_mean"]) == pytest.approx(0.1 * DT, rel=0.02)  # per iteration
    rc = main(["dumps", pattern, "--out", str(tmp_path / "seconds"), "--timestep", str(DT), *OPTIONS])
    assert rc == 0
    rows = _stats(tmp_path / "seconds" / "stats.csv")
    assert len(rows) == len(STEPS) - 1  # central differences: one step fewer
    for r in rows:  # float32 positions, displacements of ~1e-5 m per output step: a few 1e-3 relative
        assert float(r["all_D12_mean"]) == pytest.approx(0.1, rel=0.02)
        assert float(r["all_D22_mean"]) == pytest.approx(-0.1, rel=0.02)
