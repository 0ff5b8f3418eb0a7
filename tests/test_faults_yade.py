"""Failures in real YADE (issue 13): a failed engine, a failed write, a full disk, a removed folder, signals.

Each test runs a tiny 2D scene (100 disks, a few hundred iterations) in a YADE subprocess.
"""
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import YADE, run_yade
from reftri.io.vtu import read_csv, read_pvd

pytestmark = pytest.mark.yade

SCENE = """
import os, shutil, sys, time
import numpy as np
import reftri.yade
from yade import utils
OUT = {out!r}
for i in range(100):  # a square lattice of touching disks, squeezed by the initial overlap
    b = utils.sphere((0.98 * (i % 10), 0.98 * (i // 10), 0), 0.5)
    b.state.blockedDOFs = "zXY"
    b.state.vel = (0.01 * (i % 10), -0.01 * (i // 10), 0)
    O.bodies.append(b)
O.engines = [ForceResetter(), InsertionSortCollider([Bo1_Sphere_Aabb()]),
             InteractionLoop([Ig2_Sphere_Sphere_ScGeom()], [Ip2_FrictMat_FrictMat_FrictPhys()],
                             [Law2_ScGeom_FrictPhys_CundallStrack()]), NewtonIntegrator(damping=0.5)]
O.dt = 1e-5
"""


def engine_line(out_expr: str = "OUT", **options) -> str:
    opts = dict(iterPeriod=10, edge_length=2.5, count=30, exclude_rattlers=False, seed=1)
    opts.update(options)
    args = ", ".join(f"{k}={v!r}" if not isinstance(v, Raw) else f"{k}={v}" for k, v in opts.items())
    return f"O.engines += [reftri.yade.engine(out={out_expr}, {args})]\n"


class Raw(str):
    """An option value written into the script as code, not as a literal."""


def script(tmp_path: Path, body: str, out: Path) -> Path:
    p = tmp_path / "scene.py"
    p.write_text(SCENE.format(out=str(out)) + body)
    return p


def output_of(p: subprocess.CompletedProcess) -> str:
    return re.sub(r"\x1b\[[0-9;]*m", "", p.stdout + p.stderr)  # YADE colours its tracebacks


def steps_in_pvd(out: Path):
    entries = read_pvd(out / "reftri.pvd")
    for _, f in entries:
        assert f.exists(), f  # the PVD lists only files that are there
    return [int(f.stem.rsplit("_", 1)[1]) for _, f in entries]


def no_temporary_files(out: Path):
    left = [p.name for p in out.rglob(".*tmp*")]
    assert not left, left


def blocked_vtu(step: int) -> str:
    """Script lines: once the engine has checked its folder, a directory where the VTU of `step` would go, so
    that this one write fails (IsADirectoryError) and the others do not."""
    return f"os.makedirs(os.path.join(OUT, 'reftri_{step:09d}.vtu'))\n"


@pytest.mark.parametrize("worker", ["process", "inline"])
def test_failed_step_stops_the_script_nonzero_exit_error_in_summary(tmp_path, worker):
    """Default on_error: the step at iteration 50 cannot be written; the run stops there, `O.run` raises,
    yade exits non-zero (it exited 0 and the script went on when the engine paused YADE before raising),
    summary.json holds the error with the iteration of the step that failed."""
    out = tmp_path / "o"
    p = run_yade(script(tmp_path, engine_line(worker=worker) + blocked_vtu(50) + """
O.run(300, True)
print("SCRIPT WENT ON", O.iter)
""", out), timeout=300)
    text = output_of(p)
    assert p.returncode != 0, text[-3000:]
    assert "SCRIPT WENT ON" not in text and "Fatal Python error" not in text
    assert "the step at iteration 50 failed: IsADirectoryError" in text, text[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["failed_at_iteration"] == 50 and "IsADirectoryError" in s["error"]
    assert s["step_errors"][0]["step"] == 50
    assert s["stopped_at_iteration"] < 300
    assert steps_in_pvd(out) == [0, 10, 20, 30, 40]  # the steps before the failure, complete
    not_processed = s.get("steps_not_processed", {"steps": []})["steps"]
    assert all(k > 50 for k in not_processed)  # handed over after the failure, listed, not silently lost
    no_temporary_files(out)


def test_engine_error_stops_the_script_inline(tmp_path):
    """An error in the engine itself (the script's boundary probe raises at iteration 20)."""
    out = tmp_path / "o"
    p = run_yade(script(tmp_path, """
calls = [0]
def probe():
    calls[0] += 1
    if calls[0] == 3:
        raise ValueError("boundary probe failed on purpose")
    return {"H": 1.0}
""" + engine_line(worker="inline", scalars=Raw("probe")) + """
O.run(300, True)
print("SCRIPT WENT ON", O.iter)
""", out), timeout=300)
    text = output_of(p)
    assert p.returncode != 0 and "SCRIPT WENT ON" not in text and "Fatal Python error" not in text, text[-3000:]
    assert text.count("reftri engine 'reftri_engine' failed at iteration 20: ValueError: boundary probe") >= 1
    s = json.loads((out / "summary.json").read_text())
    assert s["failed_at_iteration"] == 20 and "boundary probe failed on purpose" in s["error"]
    assert steps_in_pvd(out) == [0, 10]


def test_output_folder_removed_during_the_run(tmp_path):
    """The folder is removed at iteration 80 (after the worker caught up): the step at 80 fails and is
    reported as such, the folder is not re-created (error.log used to), the run stops with a non-zero exit."""
    out = tmp_path / "o"
    p = run_yade(script(tmp_path, """
def remove_output():
    if O.iter == 80:
        reftri.yade.hook().flush()
        shutil.rmtree(OUT)
O.engines += [PyRunner(command="remove_output()", iterPeriod=1)]
""" + engine_line() + """
O.run(400, True)
print("SCRIPT WENT ON", O.iter)
""", out), timeout=300)
    text = output_of(p)
    assert p.returncode != 0 and "SCRIPT WENT ON" not in text, text[-3000:]
    found = re.search(r"the step at iteration (\d+) failed: FileNotFoundError", text)
    assert found and int(found.group(1)) == 80, text[-3000:]
    assert not out.exists()


def test_on_error_log_logs_once_drops_nothing_keeps_later_steps(tmp_path):
    """on_error='log': the step at 50 cannot be written, the probe fails at 30, one disk becomes NaN at 65.
    Each failure is printed once; every other step is in the series (the frame handed over when the error
    came back included), and the steps after the NaN are kept (the NaN disk is no vertex)."""
    out = tmp_path / "o"
    p = run_yade(script(tmp_path, """
def probe():
    if O.iter == 30:
        raise ValueError("probe failed at 30")
    return {"probe_iter": O.iter}
nan_id = O.bodies.append(utils.sphere((50, 50, 0), 0.5))  # far from the others: no contact
O.bodies[nan_id].state.blockedDOFs = "zXY"
def make_nan():
    if O.iter == 65:
        O.bodies[nan_id].state.pos = (float("nan"), 50, 0)
        O.bodies[nan_id].dynamic = False
O.engines += [PyRunner(command="make_nan()", iterPeriod=1)]
""" + engine_line(on_error="log", scalars=Raw("probe"), rate="velocity") + blocked_vtu(50) + """
O.run(151, True)
s = reftri.yade.close()
print("DONE", O.iter, s["n_steps"], s["engine_errors"])
""", out), timeout=300)
    text = output_of(p)
    assert p.returncode == 0, text[-3000:]
    assert "DONE 151" in text
    assert text.count("probe failed at 30") == 1, text
    assert len(re.findall(r"the step at iteration 50 failed: IsADirectoryError", text)) == 1, text
    assert text.count("non-finite position") == 1
    steps = steps_in_pvd(out)
    assert steps == [k for k in range(0, 151, 10) if k != 50], steps
    c = read_csv(out / "stats.csv")
    assert list(c["step"].astype(int)) == steps
    assert all(c["n_simplices"] > 0)
    probe = dict(zip(c["step"].astype(int), c["probe_iter"]))
    assert probe[30] != probe[30]  # NaN: that row has no boundary values, the others have theirs
    assert all(probe[k] == k for k in steps if k != 30)
    s = json.loads((out / "summary.json").read_text())
    assert s["nonfinite_particles"]["ids"] == [100] and s["nonfinite_particles"]["first_iteration"] == 70
    assert [e["step"] for e in s["step_errors"]] == [50]
    assert s["engine_errors"] == 2
    no_temporary_files(out)


def _run_and_signal(tmp_path: Path, body: str, out: Path, signum: int):
    """Start YADE in its own process group, wait for 3 output steps, send `signum` to the whole group
    (as a terminal's Ctrl-C or a scheduler does), return (exit status, output)."""
    if YADE is None:
        pytest.skip("YADE is not installed")
    path = script(tmp_path, body, out)

    def default_signals():  # a shell's background job would have SIGINT ignored
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)

    log = open(tmp_path / "yade.log", "w+")
    proc = subprocess.Popen([sys.executable, YADE, "-n", "-j1", "-x", str(path)], stdout=log,
                            stderr=subprocess.STDOUT, start_new_session=True, preexec_fn=default_signals)
    try:
        t0 = time.time()
        while len(list(out.glob("reftri_*.vtu"))) < 3:
            assert proc.poll() is None and time.time() - t0 < 120, "YADE ended before the signal"
            time.sleep(0.1)
        os.killpg(proc.pid, signum)
        rc = proc.wait(120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    log.seek(0)
    return rc, re.sub(r"\x1b\[[0-9;]*m", "", log.read())


@pytest.mark.parametrize("signum,worker", [(signal.SIGINT, "process"), (signal.SIGTERM, "inline")])
def test_signal_writes_summary_and_exits_128_plus_signum(tmp_path, signum, worker):
    """Ctrl-C / SIGTERM to YADE's process group: YADE stops at once (without the engine a Ctrl-C waits for
    the end of O.run), the worker (its own session; it ignores both) finishes, summary.json says
    "interrupted", the series is complete, exit status 130 / 143, one line, no traceback."""
    out = tmp_path / "o"
    rc, text = _run_and_signal(tmp_path, engine_line(worker=worker) + """
O.run(10**8, True)
print("SCRIPT WENT ON", O.iter)
""", out, signum)
    name = signal.Signals(signum).name
    assert rc == 128 + signum, text[-3000:]
    assert "SCRIPT WENT ON" not in text and "Traceback" not in text and "Fatal" not in text, text[-3000:]
    assert len(re.findall(rf"reftri: stopped by {name} at iteration \d+", text)) == 1, text[-2000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["interrupted"] == name and s["interrupted_at_iteration"] > 0
    steps = steps_in_pvd(out)
    assert s["n_steps"] == len(steps) >= 3 and steps == list(range(0, 10 * len(steps), 10))
    no_temporary_files(out)
    if worker == "process":  # the worker ended with YADE (it is not in YADE's process group)
        time.sleep(0.5)
        assert not Path(f"/proc/{s['worker_pid']}").exists() or \
            Path(f"/proc/{s['worker_pid']}/stat").read_text().split()[2] == "Z"


def test_default_label_shadows_nothing_period_checked_summary_at_exit(tmp_path):
    """The default label is no package name (YADE makes labels builtins: 'reftri' shadowed the package);
    iterPeriod=0 is refused; an engine the script never closes is closed at exit (summary.json written)."""
    out = tmp_path / "o"
    p = run_yade(script(tmp_path, """
import builtins
from reftri.yade import engine
for bad in (0, -5, 2.5):
    try:
        engine(iterPeriod=bad, out=OUT)
    except ValueError as exc:
        print("REFUSED", bad, exc)
O.engines += [engine(iterPeriod=10, edge_length=2.5, count=30, exclude_rattlers=False, out=OUT)]
O.run(41, True)
print("BUILTIN reftri", hasattr(builtins, "reftri"), "BUILTIN reftri_engine", type(builtins.reftri_engine).__name__)
print("HOOK", reftri.yade.hook().label)
# no reftri.yade.close(): the engine is closed at exit
""", out), timeout=300)
    text = output_of(p)
    assert p.returncode == 0, text[-3000:]
    assert text.count("REFUSED") == 3 and "iterPeriod must be" in text
    assert "BUILTIN reftri False BUILTIN reftri_engine PyRunner" in text
    assert "HOOK reftri_engine" in text
    s = json.loads((out / "summary.json").read_text())
    assert s["n_steps"] == 5 and "closed_at_exit" in s


def test_full_disk_no_temporary_file_error_at_the_failed_step(tmp_path):
    """A 300 kB tmpfs: the VTUs fill it; the step that does not fit is reported with its own iteration, the
    half-written file is removed (8 temporary files stayed before), summary.json records the error."""
    mnt = tmp_path / "small_disk"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=300k", "tmpfs", str(mnt)]).returncode != 0:
        pytest.skip("cannot mount a tmpfs here (needs root)")
    try:
        out = mnt / "o"
        p = run_yade(script(tmp_path, engine_line(count=300, edge_length=3.0) + """
O.run(2000, True)
print("SCRIPT WENT ON", O.iter)
""", out), timeout=300)
        text = output_of(p)
        assert p.returncode != 0 and "SCRIPT WENT ON" not in text, text[-3000:]
        found = re.search(r"the step at iteration (\d+) failed: OSError: \[Errno 28\] No space left", text)
        assert found, text[-3000:]
        failed = int(found.group(1))
        steps = steps_in_pvd(out)
        assert failed == steps[-1] + 10  # the first step that did not fit; all before it are complete
        no_temporary_files(out)
        if (out / "summary.json").exists():  # written in the room the removed temporary file left
            s = json.loads((out / "summary.json").read_text())
            assert s["failed_at_iteration"] == failed
    finally:
        subprocess.run(["umount", str(mnt)])


def test_worker_behind_reported_once_with_numbers_nothing_dropped(tmp_path):
    """A worker far slower than the firings (2,000 triangles on 100 disks per step, every 2 iterations): YADE waits for it,
    which is said once with the numbers, recorded in summary.json, and every step is written. (600 steps: the
    waiting while the worker starts does not count, and more than 1 s must remain after it; with 100, a worker
    at about 11 ms per step left about 1 s, at the edge, and with 200 one at 5 ms per step (the compiled sampler
    of 2026-12-25) did too.)"""
    out = tmp_path / "o"
    p = run_yade(script(tmp_path, engine_line(iterPeriod=2, count=2000, max_pending=2, vtu_count=10) + """
O.run(1200, True)
s = reftri.yade.close()
print("STEPS", s["n_steps"], "WAITED", s["engine_wait_seconds"], s["engine_waits"])
sh = s["engine_cpu_share"]
print("SHARE", sh["share"], sh["workers_cpu_seconds"], sh["yade_own_cpu_seconds"])
""", out), timeout=300)
    text = output_of(p)
    assert p.returncode == 0, text[-3000:]
    assert text.count("the worker cannot keep up") == 1, text[-3000:]
    # what the engine cost against YADE's own CPU, said once at close with what to change
    assert text.count("of YADE's own") == 1 and "fewer simplices" in text, text[-3000:]
    share, workers, own = map(float, re.search(r"SHARE (\S+) (\S+) (\S+)", text).groups())
    msg = re.search(r"it needs (\d+) ms of CPU per output step .* one is handed over every (\d+) ms of simulation", text)
    assert msg and int(msg.group(1)) > int(msg.group(2)), text[-3000:]
    assert "count=2000" in text  # what to change
    s = json.loads((out / "summary.json").read_text())
    assert s["n_steps"] == 600 and s["engine_wait_seconds"] > 1.0 and s["engine_waits"] > 5
    assert "cannot keep up" in s["worker_behind"]
    assert len(steps_in_pvd(out)) == 600
    assert workers == s["worker_cpu_seconds"] > 0 and 0 < own < s["yade_process_cpu_seconds"]
    assert share > 0.05 and abs(share * own - workers - s["engine_cpu_seconds"]
                                - sum(s["engine_threads_cpu_seconds"].values())) < 1e-9


def test_scalars_are_the_frames_own_passed_raw(tmp_path):
    """The engine samples the boundary scalars when it reads the frame and passes them on raw: in
    rate='velocity' the row's probe equals the row's iteration; in rate='increment' the Tracker refers them
    to the increment's midpoint (the average of the two frames' values: exact for a linear probe)."""
    pytest.importorskip("reftri.core.boundary", reason="the Tracker's BoundaryAligner (issue 11) has not landed")
    out_v, out_i = tmp_path / "v", tmp_path / "i"
    p = run_yade(script(tmp_path, f"""
def probe():
    return {{"probe_iter": float(O.iter), "probe_time": O.time}}
""" + engine_line(repr(str(out_v)), scalars=Raw("probe"), rate="velocity", label="velocity_engine")
        + engine_line(repr(str(out_i)), scalars=Raw("probe"), rate="increment", label="increment_engine") + """
O.run(101, True)
reftri.yade.close("velocity_engine"); reftri.yade.close("increment_engine")
""", tmp_path / "unused"), timeout=300)
    assert p.returncode == 0, output_of(p)[-3000:]
    v = read_csv(out_v / "stats.csv")
    assert list(v["probe_iter"]) == list(v["step"].astype(float)) and len(v["step"]) == 11
    i = read_csv(out_i / "stats.csv")
    assert len(i["step"]) == 10
    assert max(abs(i["probe_time"] - i["time"])) < 1e-12


def test_a_sphere_flung_far_away_is_simply_not_a_vertex(tmp_path):
    """Case 1 in YADE: one sphere flung 1e4 m away (1e4 diameters here) left every later step with 0 simplices
    and NaN statistics, and the run exited 0 with a warning. Now every step has its simplices and finite
    statistics; the flung sphere is no vertex."""
    out = tmp_path / "o"
    p = run_yade(script(tmp_path, engine_line() + """
O.run(31, True)
O.bodies[37].state.pos = (1e4, 0.3e4, 0)
O.bodies[37].state.vel = (0, 0, 0)
O.run(30, True)
reftri.yade.close()
print("DONE", O.iter)
""", out), timeout=300)
    text = output_of(p)
    assert p.returncode == 0 and "DONE 61" in text and "Traceback" not in text, text[-3000:]
    c = read_csv(out / "stats.csv")
    assert list(c["step"]) == list(range(0, 61, 10))
    assert (c["n_simplices"] == 30).all() and np.isfinite(c["all_D22_mean"]).all()
    import meshio

    last = meshio.read(out / "reftri_000000060.vtu")
    far = np.flatnonzero(last.points[:, 0] > 100)
    assert len(far) == 1 and not np.isin(far, last.cells[0].data).any()
