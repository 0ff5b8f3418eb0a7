"""Issue #13 at the command line of `reftri dumps` and `reftri watch`, on the recorded biaxial dumps (288 disks,
0.018 m wide, 11 files): each case as the issue tried it, by hand, made a test.

A full disk and an unwritable folder are real (a tmpfs of 1 MB, a read-only tmpfs), which needs root, as the
tests of tests/test_worker_faults.py and tests/test_faults_yade.py do.
"""
import glob
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from reftri.cli import main
from reftri.io.vtu import read_csv, read_pvd

DATA = Path(__file__).parent / "data" / "biaxial_small"
DUMPS = str(DATA / "dump.*.liggghts")


def cli(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "reftri", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)


def no_temporary_files(folder):
    assert not [p.name for p in Path(folder).iterdir() if ".tmp" in p.name]


@pytest.fixture
def mounted(tmp_path):
    """mounted(options) -> a fresh tmpfs mounted with those options (unmounted after the test)."""
    points = []

    def mount(options):
        mnt = tmp_path / f"mnt{len(points)}"
        mnt.mkdir()
        if subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(mnt)],
                          capture_output=True).returncode != 0:
            pytest.skip("cannot mount a tmpfs here (needs root)")
        points.append(mnt)
        return mnt

    yield mount
    for mnt in points:
        subprocess.run(["umount", str(mnt)], check=True)


def test_a_stray_particle_in_a_dump_is_not_a_vertex(tmp_path):
    """Case 1 by the command line: one particle at x = 1e10 in every dump asked the block errors for a
    43 TiB grid (a MemoryError traceback); now every step has its simplices, none on that particle."""
    stray = tmp_path / "stray"
    stray.mkdir()
    for name in ("dump.0.liggghts", "dump.502.liggghts", "dump.1004.liggghts"):
        lines = (DATA / name).read_text().splitlines(keepends=True)
        i = next(k for k, ln in enumerate(lines) if ln.startswith("ITEM: ATOMS")) + 1
        first = lines[i].split()
        assert first[0] == "1"
        first[2] = "1e10"
        lines[i] = " ".join(first) + "\n"
        (stray / name).write_text("".join(lines))
    out = tmp_path / "o"
    p = cli("dumps", stray / "dump.*.liggghts", "--out", out, "--count", 300, "--seed", 1, timeout=120)
    assert p.returncode == 0, p.stderr[-3000:]
    c = read_csv(out / "stats.csv")
    assert list(c["n_simplices"]) == [300, 300, 300] and np.isfinite(c["all_D22_area_sem"]).all()
    import pyvista as pv

    for _, path in read_pvd(out / "reftri.pvd"):
        mesh = pv.read(path)
        far = np.flatnonzero(mesh.points[:, 0] > 1.0)
        assert len(far) == 1 and mesh.n_cells == 300 and far[0] not in mesh.cell_connectivity  # no vertex


def test_full_disk_names_the_file_leaves_no_temporary_file_and_writes_the_summary(tmp_path, mounted):
    """Case 3: `reftri dumps ... --out T/d --count 2000` on a 1 MB tmpfs gave a double traceback, temporary
    files and no summary.json. Now: one error line naming the file, the steps before it complete, summary.json
    with the error, no temporary file, exit status 1."""
    disk = mounted("size=1m")
    p = cli("dumps", DUMPS, "--out", disk / "d", "--count", 2000)
    assert p.returncode == 1 and "Traceback" not in p.stderr, p.stderr[-3000:]
    assert "No space left on device: '" in p.stderr and "reftri_" in p.stderr.split("No space left")[1]
    s = json.loads((disk / "d" / "summary.json").read_text())
    assert "No space left on device" in s["error"]
    assert len(read_pvd(disk / "d" / "reftri.pvd")) == s["n_steps"] >= 1
    no_temporary_files(disk / "d")


def test_an_output_folder_that_cannot_be_written_is_a_message(tmp_path, mounted):
    """Case 7: an --out that exists but is not writable (root writes anywhere a mode allows: a read-only
    tmpfs), one that cannot be created, and one that is a file: one line each, exit status 1."""
    ro = mounted("ro,size=64k")
    (tmp_path / "afile").write_text("x")
    for out, words in ((ro, "Read-only file system"), (ro / "sub", "cannot create the run folder"),
                       (tmp_path / "afile", "cannot create the run folder")):
        p = cli("dumps", DUMPS, "--out", out, "--count", 50)
        lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
        assert p.returncode == 1 and len(lines) == 1 and words in lines[0] and str(out.name) in lines[0], p.stderr


def test_a_second_run_is_refused_unless_overwrite_which_clears_the_old_series(tmp_path, capsys):
    """Case 5: 11 steps, then a 4-step run into the same folder left a PVD of 4 and 11 VTU files."""
    out = tmp_path / "o"
    four = tmp_path / "four"
    four.mkdir()
    for step in (0, 502, 1004, 1506):
        shutil.copy(DATA / f"dump.{step}.liggghts", four)
    assert main(["dumps", DUMPS, "--out", str(out), "--count", "50"]) == 0
    assert len(list(out.glob("reftri_*.vtu"))) == 11
    capsys.readouterr()
    assert main(["dumps", str(four / "dump.*.liggghts"), "--out", str(out), "--count", "50"]) != 0
    assert "holds an earlier run" in capsys.readouterr().err
    assert len(read_pvd(out / "reftri.pvd")) == 11  # untouched
    assert main(["dumps", str(four / "dump.*.liggghts"), "--out", str(out), "--count", "50", "--overwrite"]) == 0
    assert len(read_pvd(out / "reftri.pvd")) == 4 == len(list(out.glob("reftri_*.vtu")))


def test_no_simplex_at_any_step_exits_nonzero_with_the_reason_said_once(tmp_path):
    """Case 6: --edge-length 1.0 on the 0.018 m wide specimen printed "11 output steps written", rc 0. Every
    warning is one line, said once (the assumptions were printed twice: once more by Python's logging)."""
    out = tmp_path / "o"
    p = cli("dumps", DUMPS, "--out", out, "--edge-length", 1.0)
    assert p.returncode == 1 and "Traceback" not in p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert lines[-1].startswith("reftri dumps: error: no simplex at any of the 11 output steps")
    assert all(ln.startswith("reftri") for ln in lines), lines  # no two-line Python warning
    assert len(lines) == len(set(lines)), lines
    assert "no simplex" in json.loads((out / "summary.json").read_text())["error"]


@pytest.mark.parametrize("command,signum,to_group", [("dumps", signal.SIGINT, True), ("watch", signal.SIGTERM, False),
                                                      ("dumps", signal.SIGTERM, False), ("watch", signal.SIGINT, True)])
def test_signal_ends_dumps_and_watch_with_one_line_and_the_summary(tmp_path, command, signum, to_group):
    """Case 4: Ctrl-C (to the process group) or SIGTERM (to the command) ended `dumps`/`watch` in a
    KeyboardInterrupt traceback or at once (rc 143) without summary.json. Now: one line, exit status 130/143,
    summary.json with "interrupted", the series complete."""
    out = tmp_path / "o"
    if command == "dumps":
        # 110 frames (the 11 dumps ten times over, their time steps renumbered onwards): a run of several seconds,
        # so that the signal lands inside it (11 frames took about 0.5 s once the steps got faster, and a signal
        # after the last step found the process exiting with Python's default handler: rc -15)
        src = tmp_path / "src"
        src.mkdir()
        frames = sorted(DATA.glob("dump.*.liggghts"), key=lambda f: int(f.name.split(".")[1]))
        for k in range(10):
            for f in frames:
                lines = f.read_text().splitlines(keepends=True)
                step = int(lines[1]) + 10000 * k
                lines[1] = f"{step}\n"
                (src / f"dump.{step}.liggghts").write_text("".join(lines))
        args = ["dumps", str(src / "dump.*.liggghts"), "--count", 3000, "--edge-diameters", 3]
    else:  # watch a folder where two dumps are, waiting for more
        src = tmp_path / "src"
        src.mkdir()
        for step in (0, 502):
            shutil.copy(DATA / f"dump.{step}.liggghts", src)
        args = ["watch", src, "--idle-timeout", 120, "--count", 100]
    proc = subprocess.Popen([sys.executable, "-m", "reftri", *map(str, args), "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        t0 = time.time()
        while len(glob.glob(str(out / "reftri_*.vtu"))) < 2:
            assert proc.poll() is None and time.time() - t0 < 120, "ended before the signal"
            time.sleep(0.05)
        (os.killpg if to_group else os.kill)(proc.pid, signum)
        so, se = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    name = signal.Signals(signum).name
    assert proc.returncode == 128 + signum, se[-3000:]
    assert "Traceback" not in se
    lines = [ln for ln in se.splitlines() if ln.strip() and "warning:" not in ln]
    s = json.loads((out / "summary.json").read_text())
    assert lines == [f"reftri {command}: stopped by {name} after {s['n_steps']} output steps; the files in {out} "
                     "are complete (summary.json written)"], se
    assert s["interrupted"] == name and s["n_steps"] >= 2
    assert len(read_pvd(out / "reftri.pvd")) == s["n_steps"] == len(read_csv(out / "stats.csv")["step"])
    no_temporary_files(out)
