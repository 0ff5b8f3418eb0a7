"""Shared fixtures and helpers for the reftri tests."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
YADE = shutil.which("yade") or ("/usr/bin/yade" if os.path.exists("/usr/bin/yade") else None)
PVPYTHON = shutil.which("pvpython")
LIGGGHTS = shutil.which("liggghts") or ("/usr/bin/liggghts" if os.path.exists("/usr/bin/liggghts") else None)

#: With CI set (as .ci/run runs) or REFTRI_REQUIRE_TOOLS=1, a test that would skip fails instead, and a missing
#: YADE, LIGGGHTS or pvpython stops the run at once: a machine where the install half failed must not go green.
REQUIRE_TOOLS = bool(os.environ.get("CI")) or os.environ.get("REFTRI_REQUIRE_TOOLS", "") not in ("", "0")


def missing_tools() -> list:
    return [name for name, path in (("yade (/usr/bin/yade)", YADE), ("liggghts", LIGGGHTS), ("pvpython", PVPYTHON))
            if path is None]


def pytest_sessionstart(session):
    if REQUIRE_TOOLS and missing_tools():
        pytest.exit(f"REFTRI_REQUIRE_TOOLS/CI: missing {', '.join(missing_tools())}; install them "
                    "(scripts/setup.sh) or unset CI and REFTRI_REQUIRE_TOOLS to skip their tests", returncode=1)


def _fail_skip(report):
    if REQUIRE_TOOLS and report.skipped and not hasattr(report, "wasxfail"):
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        report.outcome = "failed"
        report.longrepr = f"skipped, which CI/REFTRI_REQUIRE_TOOLS does not allow: {reason}"


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    _fail_skip(outcome.get_result())


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    outcome = yield
    _fail_skip(outcome.get_result())


#: the pvpython script of `pvpython_read_last`: ParaView's own PVD reader, the last time step, every array
_PV_READ_LAST = textwrap.dedent("""
    import json, sys
    from paraview.simple import PVDReader, servermanager
    from vtk.util.numpy_support import vtk_to_numpy
    r = PVDReader(FileName=sys.argv[1])
    r.UpdatePipeline(max(r.TimestepValues))
    data = servermanager.Fetch(r)
    if data.IsA('vtkMultiBlockDataSet'):
        data = data.GetBlock(0)
    out = {'times': list(r.TimestepValues), 'n_cells': data.GetNumberOfCells(), 'cell': {}, 'point': {}}
    if data.IsA('vtkImageData'):
        out.update(dims=list(data.GetDimensions()), spacing=list(data.GetSpacing()), origin=list(data.GetOrigin()))
    for key, arrays in (('cell', data.GetCellData()), ('point', data.GetPointData())):
        for i in range(arrays.GetNumberOfArrays()):
            a = arrays.GetArray(i)
            out[key][a.GetName()] = vtk_to_numpy(a).tolist()
    json.dump(out, open(sys.argv[2], 'w'))
""")


def pvpython_read_last(pvd: Path, tmp_path: Path) -> dict:
    """The last time step of a PVD series as ParaView's pvpython reads it: {'times', 'n_cells', 'cell': {name:
    list}, 'point': {name: list}} (and 'dims', 'spacing', 'origin' for image data). Skips without pvpython."""
    if PVPYTHON is None:
        pytest.skip("ParaView's pvpython is not installed (Debian package paraview)")
    script, out = tmp_path / "pv_read_last.py", tmp_path / "pv_read_last.json"
    script.write_text(_PV_READ_LAST)
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
    proc = subprocess.run([PVPYTHON, "--force-offscreen-rendering", str(script), str(pvd), str(out)],
                          capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(out.read_text())


def packing(n: int, d: int, seed: int = 0, spacing: float = 1.0):
    """A jittered lattice of n points in d dimensions with radii 0.35-0.5 x spacing."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(n ** (1.0 / d)))
    grid = np.stack(np.meshgrid(*[np.arange(side)] * d, indexing="ij"), -1).reshape(-1, d)[:n].astype(float)
    x = (grid + rng.uniform(-0.2, 0.2, grid.shape)) * spacing
    r = rng.uniform(0.35, 0.5, n) * spacing
    return x, r


def run_yade(script: Path, *args: str, timeout: float = 600, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """Run a script in real YADE with this interpreter (the venv sees reftri)."""
    if YADE is None:
        pytest.skip("YADE is not installed (/usr/bin/yade absent)")
    cmd = [sys.executable, YADE, "-n", "-j1", "-x", str(script), *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=cwd)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
