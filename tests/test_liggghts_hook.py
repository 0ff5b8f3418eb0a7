"""The LIGGGHTS adapters on real LIGGGHTS 3.8.0: the in-process hook and the dump post-hook (watch mode too)."""
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from reftri.cli import main as reftri_main
from reftri.io.dumps import read_dump
from reftri.io.vtu import read_csv, read_pvd
from conftest import ROOT

INPUTS = ROOT / "liggghts_inputs"
LIGGGHTS = shutil.which("liggghts") or "/usr/bin/liggghts"
pytestmark = pytest.mark.liggghts

if not Path(LIGGGHTS).exists():
    pytest.skip("LIGGGHTS is not installed (Debian package liggghts)", allow_module_level=True)


def reftri_cli(*args):
    """Run the reftri CLI in a subprocess (LIGGGHTS needs a fresh process per session)."""
    return subprocess.run([sys.executable, "-m", "reftri", *map(str, args)], capture_output=True, text=True,
                          timeout=600)


def d22_ratios(stats):
    c = read_csv(stats)
    sel = (c["axial_strain"] > 0.01) & np.isfinite(c["D22_bc"])
    return c, sel, c["middle_D22_mean"][sel] / c["D22_bc"][sel]


@pytest.fixture(scope="module")
def inprocess_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("lig_inproc")
    p = reftri_cli("liggghts", INPUTS / "biaxial_small.in", "--out", out, "--var", "dumpdir", out / "dumps",
                   "--count", 600, "--middle", "0.5", "1.0", "--seed", 3)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    return out, p


def test_inprocess_hook_writes_series_with_named_arrays(inprocess_run):
    import pyvista as pv

    out, p = inprocess_run
    entries = read_pvd(out / "reftri.pvd")
    assert len(entries) == 11  # step 0 and 10 output steps
    mesh = pv.read(entries[-1][1])
    assert set(np.unique(mesh.celltypes)) == {pv.CellType.TRIANGLE}
    for name in ("L", "D", "W", "tr_L", "gdot_max", "theta", "quality", "flag"):
        assert name in mesh.cell_data.keys(), name
    assert mesh.n_points == 288 and np.all(mesh.points[:, 2] == 0)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_steps"] == 11 and summary["every"] > 0
    assert "hook_fraction" in summary


def test_gathered_state_equals_dump_of_same_step(inprocess_run):
    import pyvista as pv

    out, _ = inprocess_run
    for t, path in read_pvd(out / "reftri.pvd")[::5]:
        mesh = pv.read(path)
        step = int(path.stem.split("_")[-1])
        frame = read_dump(out / "dumps" / f"dump.{step}.liggghts")[0]
        np.testing.assert_array_equal(mesh.point_data["id"], frame.ids)
        np.testing.assert_array_equal(mesh.points[:, :2], frame.x[:, :2])  # bit-identical (%.17g dumps)
        np.testing.assert_array_equal(mesh.point_data["velocity"][:, :2], frame.v[:, :2])
        # contact counts: reftri's own compute contact/atom, the same as the input's dump column c_contacts,
        # and particles with fewer than 2 contacts are no vertices (rattlers), from the first frame on
        np.testing.assert_array_equal(mesh.point_data["coordination"], frame.extra["c_contacts"].astype(int))
        rattler = mesh.point_data["coordination"] < 2
        np.testing.assert_array_equal(mesh.point_data["excluded"].astype(bool), rattler)
        assert not np.isin(np.flatnonzero(rattler), mesh.cells_dict[5]).any()


def test_inprocess_mean_d22_near_boundary_estimate(inprocess_run):
    out, _ = inprocess_run
    c, sel, r = d22_ratios(out / "stats.csv")
    assert sel.sum() >= 6
    assert abs(np.median(r) - 1) < 0.10, r  # small scene: 288 spheres, 600 simplices
    # before localization (3 % strain) the whole specimen deforms about as the middle does
    assert abs(np.median(c["all_D22_mean"][sel] / c["D22_bc"][sel]) - 1) < 0.15


def test_dump_post_hook_reproduces_inprocess_run(inprocess_run, tmp_path):
    """Same frames, same seed: the dump path and the in-process path give the same statistics."""
    out, _ = inprocess_run
    p = reftri_cli("dumps", str(out / "dumps" / "dump.*.liggghts"), "--out", tmp_path, "--count", 600,
                   "--middle", "0.5", "1.0", "--seed", 3, "--timestep", 2e-6, "--dim", 2)
    assert p.returncode == 0, p.stderr[-3000:]
    a = read_csv(out / "stats.csv")
    b = read_csv(tmp_path / "stats.csv")
    np.testing.assert_allclose(b["all_D22_mean"], a["all_D22_mean"], rtol=1e-12)
    np.testing.assert_allclose(b["middle_D22_mean"], a["middle_D22_mean"], rtol=1e-12)


def test_dump_post_hook_position_only_and_bad_dumps(inprocess_run, tmp_path):
    out, _ = inprocess_run
    files = sorted((out / "dumps").glob("dump.*.liggghts"), key=lambda f: int(f.name.split(".")[1]))
    # position-only copies: central differences (rate increment chosen automatically)
    pos = tmp_path / "pos"
    pos.mkdir()
    for f in files[:5]:
        lines = f.read_text().splitlines(True)
        i = next(k for k, ln in enumerate(lines) if ln.startswith("ITEM: ATOMS"))
        rows = [" ".join(np.array(ln.split())[[0, 1, 2, 3, 4, 8]]) + "\n" for ln in lines[i + 1:]]
        (pos / f.name).write_text("".join(lines[:i]) + "ITEM: ATOMS id type x y z radius\n" + "".join(rows))
    p = reftri_cli("dumps", str(pos / "dump.*.liggghts"), "--out", tmp_path / "o1", "--count", 200,
                   "--timestep", 2e-6, "--dim", 2)
    assert p.returncode == 0, p.stderr[-2000:]
    c = read_csv(tmp_path / "o1" / "stats.csv")
    assert len(c["step"]) == 4 and np.all(c["dt"] > 0)
    # a truncated last frame: a clear error naming the file and line, earlier steps kept
    bad = tmp_path / "bad"
    bad.mkdir()
    for f in files[:4]:
        shutil.copy(f, bad / f.name)
    text = (bad / files[3].name).read_text().splitlines(True)
    (bad / files[3].name).write_text("".join(text[:-40]))
    p = reftri_cli("dumps", str(bad / "dump.*.liggghts"), "--out", tmp_path / "o2", "--count", 200,
                   "--timestep", 2e-6, "--dim", 2)
    assert p.returncode == 1
    assert files[3].name in p.stderr and "line" in p.stderr and "truncated" in p.stderr
    assert len(read_pvd(tmp_path / "o2" / "reftri.pvd")) == 3


def test_inprocess_input_error_reaches_the_user(tmp_path):
    bad = tmp_path / "bad.in"
    bad.write_text("units si\natom_style granular\nthis_is_not_a_command 1 2 3\n")
    p = reftri_cli("liggghts", bad, "--out", tmp_path / "o")
    assert p.returncode == 1
    assert "this_is_not_a_command" in p.stderr or "Unknown command" in p.stderr, p.stderr[-2000:]


def test_watch_mode_while_liggghts_writes(tmp_path):
    dumps = tmp_path / "dumps"
    dumps.mkdir()
    stop = tmp_path / "done"
    sim = subprocess.Popen([LIGGGHTS, "-in", str(INPUTS / "biaxial_small.in"), "-var", "dumpdir", str(dumps),
                            "-var", "inputdir", str(INPUTS), "-var", "meshdir", str(INPUTS / "meshes"),
                            "-log", str(tmp_path / "log.txt"), "-screen", str(tmp_path / "screen.txt")],
                           cwd=tmp_path)
    watch = subprocess.Popen([sys.executable, "-m", "reftri", "watch", str(dumps), "--out", str(tmp_path / "w"),
                              "--count", "300", "--timestep", "2e-6", "--dim", "2", "--stop-file", str(stop),
                              "--idle-timeout", "300", "--interval", "0.2"], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    seen_during_run = 0
    while sim.poll() is None:
        time.sleep(0.5)
        if (tmp_path / "w" / "reftri.pvd").exists():
            seen_during_run = max(seen_during_run, len(read_pvd(tmp_path / "w" / "reftri.pvd")))
    assert sim.returncode == 0
    stop.touch()
    so, se = watch.communicate(timeout=300)
    assert watch.returncode == 0, se[-2000:]
    assert seen_during_run >= 1  # steps were processed while LIGGGHTS was still writing
    assert len(read_pvd(tmp_path / "w" / "reftri.pvd")) == 11


@pytest.mark.slow
def test_3d_variant_through_the_hook_writes_tetra(tmp_path):
    import pyvista as pv

    p = reftri_cli("liggghts", INPUTS / "triaxial3d.in", "--out", tmp_path, "--var", "dumpdir", tmp_path / "d",
                   "--var", "nx", 6, "--var", "ny", 12, "--var", "nz", 4, "--var", "strain", 0.02, "--var",
                   "nout", 4, "--count", 200, "--edge-diameters", 3)
    assert p.returncode == 0, p.stderr[-3000:]
    mesh = pv.read(read_pvd(tmp_path / "reftri.pvd")[-1][1])
    assert set(np.unique(mesh.celltypes)) == {pv.CellType.TETRA}
    assert "plane_normal" in mesh.cell_data.keys() and np.ptp(mesh.points[:, 2]) > 0
    # contact counts (reftri's compute contact/atom): fewer than 3 (d) contacts are rattlers in 3D
    np.testing.assert_array_equal(mesh.point_data["excluded"].astype(bool), mesh.point_data["coordination"] < 3)


# ------------------------------------------------------------------------------------- the old convention
def test_dorun_convention_still_gives_the_same_run(inprocess_run, tmp_path):
    """-var dorun 0: the input skips its production run and the runner adds it (nsteps in chunks of
    reftri_every): the same frames and statistics as hooking the input's own run."""
    out, _ = inprocess_run
    p = reftri_cli("liggghts", INPUTS / "biaxial_small.in", "--out", tmp_path, "--var", "dumpdir", tmp_path / "d",
                   "--var", "dorun", 0, "--count", 600, "--middle", "0.5", "1.0", "--seed", 3)
    assert p.returncode == 0, p.stderr[-3000:]
    a, b = read_csv(out / "stats.csv"), read_csv(tmp_path / "stats.csv")
    for col in ("step", "time", "all_D22_mean", "middle_D22_mean", "D22_bc", "stress_ratio"):
        np.testing.assert_array_equal(a[col], b[col])
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["appended_steps"] == 5020 and not any(r["hooked"] for r in s["runs"][:-1])


# ---------------------------------------------------------------------------------------------- failures
FLOW = ROOT / "tests" / "data" / "liggghts" / "in.flow"


def test_liggghts_that_dies_reports_its_own_last_lines(tmp_path):
    """A mesh file LIGGGHTS cannot read: it stops on one rank (error->one, MPI_Abort, stdio buffers lost);
    the screen is line-buffered, so its ERROR line is reported, with the line of the input."""
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    (meshes / "square_x.stl").write_text("solid x\n facet normal 1 0 0\n  outer loop\n   vertex 0 0 0\n   vertex x\n")
    for f in ("stirred_bed.in", "stirred_bed_materials.in"):
        shutil.copy(INPUTS / f, tmp_path / f)
    p = reftri_cli("liggghts", tmp_path / "stirred_bed.in", "--out", tmp_path / "o")
    assert p.returncode == 1
    assert "ERROR" in p.stderr and "Mesh error" in p.stderr and "stirred_bed.in:58" in p.stderr
    assert "Traceback" not in p.stderr
    assert "LIGGGHTS failed" in json.loads((tmp_path / "o" / "summary.json").read_text())["error"]
    # a missing mesh file is found before LIGGGHTS reads it (under mpirun, MPI_Abort would say nothing)
    (meshes / "square_x.stl").unlink()
    p = reftri_cli("liggghts", tmp_path / "stirred_bed.in", "--out", tmp_path / "o2")
    assert p.returncode == 2 and "stirred_bed.in:39" in p.stderr and "square_x.stl: no such file" in p.stderr


def test_no_frame_and_no_simplex_exit_nonzero_with_the_reason(tmp_path):
    p = reftri_cli("liggghts", FLOW, "--var", "out", tmp_path, "--out", tmp_path / "o1", "--runs", "none")
    assert p.returncode == 1 and "no run was hooked" in p.stderr and "#8 at" in p.stderr
    p = reftri_cli("liggghts", FLOW, "--var", "out", tmp_path, "--out", tmp_path / "o2", "--edge-length", 10,
                   "--keep-rattlers")
    assert p.returncode == 1 and "no simplex at any output step" in p.stderr
    assert "Traceback" not in p.stderr


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_signal_ends_with_one_line_files_intact_and_summary(tmp_path, signum):
    """Ctrl-C (SIGINT to the whole process group: the command, the LIGGGHTS child; the worker has its own
    session) or SIGTERM (to the command, as a scheduler sends it) while the worker is behind (stirred_bed.in
    hands a frame over every 20 steps, far faster than the worker's ~0.3 s per step): the command ends within
    a scheduler's grace period (Slurm's default KillWait is 30 s; it took about 1 s here, idle or loaded),
    because the worker finishes only the step it is on. stderr: the stop line, and before it at most the
    worker's one "cannot keep up" line (the same text summary.json records); no traceback from any process.
    Exit status 130/143, summary.json with "interrupted", every VTU of the series readable, no temporary file.
    """
    import pyvista as pv

    out = tmp_path / "o"
    proc = subprocess.Popen([sys.executable, "-m", "reftri", "liggghts", str(INPUTS / "stirred_bed.in"), "--out",
                             str(out), "--var", "dumpdir", str(tmp_path / "d"), "--runs", "all", "--every", "20",
                             "--count", "100", "--keep-rattlers"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        t0 = time.time()
        while not (out / "reftri.pvd").exists():
            assert proc.poll() is None and time.time() - t0 < 300, "the run ended before the signal"
            time.sleep(0.1)
        time.sleep(1.0)
        assert proc.poll() is None, "the run ended before the signal"
        if signum == signal.SIGINT:
            os.killpg(proc.pid, signum)
        else:
            proc.send_signal(signum)
        t_signal = time.time()
        try:
            so, se = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            pytest.fail("reftri liggghts did not end within 30 s of the signal")
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    print(f"ended {time.time() - t_signal:.1f} s after the signal")
    name = signal.Signals(signum).name
    assert proc.returncode == 128 + signum, se[-3000:]
    assert "Traceback" not in se + so and "Error" not in se, se[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["interrupted"] == name and s["n_steps"] >= 1
    assert s["engine_waits"] >= 1  # the worker was behind: the case this test is about
    lines = [ln for ln in se.splitlines() if ln.strip()]
    assert re.fullmatch(rf"reftri liggghts: stopped by {name} at .*stirred_bed\.in:\d+ .*; {s['n_steps']} output "
                        rf"steps? written to {re.escape(str(out))}(, \d+ handed over not processed)? "
                        r"\(summary\.json records it\)", lines[-1]), lines
    assert lines[:-1] == ([s["worker_behind"]] if "worker_behind" in s else []), lines
    if "worker_behind" in s:
        assert re.match(r"reftri liggghts: the worker cannot keep up: it needs \d+ ms of CPU per output step",
                        s["worker_behind"])
    skipped = s.get("steps_not_processed_at_stop", {"count": 0, "steps": []})
    assert skipped["count"] <= s["max_in_flight"] and len(skipped["steps"]) == skipped["count"]
    entries = read_pvd(out / "reftri.pvd")
    steps = read_csv(out / "stats.csv")["step"]
    assert len(entries) == s["n_steps"] == len(steps)
    assert not set(skipped["steps"]) & set(steps.astype(int))
    for _, path in entries:
        assert pv.read(path).n_cells > 0
    assert not list(out.glob(".*tmp*"))


def test_relative_out_is_relative_to_the_callers_directory(tmp_path):
    """--out and --var dumpdir relative: in the directory the command was started from, not the input's."""
    caller = tmp_path / "caller"
    caller.mkdir()
    shutil.copytree(INPUTS / "meshes", tmp_path / "inputs" / "meshes")
    shutil.copy(INPUTS / "stirred_bed.in", tmp_path / "inputs")
    shutil.copy(INPUTS / "stirred_bed_materials.in", tmp_path / "inputs")
    p = subprocess.run([sys.executable, "-m", "reftri", "liggghts", "../inputs/stirred_bed.in", "--out", "rel/o",
                        "--var", "dumpdir", "d", "--var", "nfinal", "100", "--every", "50", "--count", "30",
                        "--keep-rattlers"], cwd=caller, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    assert (caller / "rel" / "o" / "summary.json").is_file() and (caller / "d" / "final.liggghts").is_file()
    assert len(read_pvd(caller / "rel" / "o" / "reftri.pvd")) == 3  # steps 0, 50, 100 of the production run
    assert not (tmp_path / "inputs" / "rel").exists() and not (tmp_path / "inputs" / "d").exists()
    assert f"in {caller / 'rel' / 'o'}" in p.stderr


def test_verbose_lines_per_run_and_step(tmp_path):
    p = reftri_cli("liggghts", FLOW, "--var", "out", tmp_path, "--out", tmp_path / "o", "--every", 10,
                   "--keep-rattlers", "--edge-diameters", 3, "--count", 20, "-v")
    assert p.returncode == 0, p.stderr[-2000:]
    assert "run #8 at" in p.stderr and "(hooked)" in p.stderr and "(not hooked)" in p.stderr
    assert "reftri: step 170 (t " in p.stderr and "handed over" in p.stderr
