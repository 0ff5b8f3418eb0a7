"""Failed writes without YADE: atomic writes leave no temporary file; the worker reports the failed step.

A full disk is real where we may mount a tmpfs (root), simulated (an ENOSPC from write) everywhere.
"""
import errno
import json
import os
import subprocess
import time

import numpy as np
import pytest

from conftest import packing
from reftri.core.frame import Frame
from reftri.core.tracker import TrackerConfig
from reftri.io import vtu
from reftri.io.vtu import atomic_write_bytes, read_pvd, write_json
from reftri.sim.worker import TrackerWorker, WorkerError


def leftovers(folder):
    return sorted(p.name for p in folder.iterdir() if ".tmp" in p.name)


@pytest.fixture
def small_disk(tmp_path):
    mnt = tmp_path / "disk"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mnt)],
                      capture_output=True).returncode != 0:
        pytest.skip("cannot mount a tmpfs here (needs root)")
    yield mnt
    subprocess.run(["umount", str(mnt)], check=True)


def test_full_tmpfs_write_fails_and_leaves_no_temporary_file(small_disk):
    atomic_write_bytes(small_disk / "a.bin", b"x" * 20_000)
    with pytest.raises(OSError) as err:
        atomic_write_bytes(small_disk / "b.bin", [b"y" * 30_000, b"z" * 30_000])
    assert err.value.errno == errno.ENOSPC
    assert leftovers(small_disk) == [] and sorted(os.listdir(small_disk)) == ["a.bin"]
    # the room the removed temporary file held is free again: a small file still fits
    write_json(small_disk / "summary.json", {"error": "disk full"})
    assert json.loads((small_disk / "summary.json").read_text()) == {"error": "disk full"}
    # a failed replacement keeps the old content
    with pytest.raises(OSError):
        atomic_write_bytes(small_disk / "a.bin", b"w" * 70_000)
    assert (small_disk / "a.bin").read_bytes() == b"x" * 20_000 and leftovers(small_disk) == []


def test_simulated_enospc_at_write_and_at_close(tmp_path, monkeypatch):
    """ENOSPC can come from write() or only from close() (buffered data flushed then): both clean up."""
    real_open = open

    class FullDisk:
        def __init__(self, path, mode, when):
            self.fh, self.when = real_open(path, mode), when

        def write(self, data):
            if self.when == "write":
                raise OSError(errno.ENOSPC, "No space left on device (simulated)")
            return self.fh.write(data)

        def writelines(self, chunks):
            for c in chunks:
                self.write(c)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()
            if self.when == "close" and exc[0] is None:
                raise OSError(errno.ENOSPC, "No space left on device (simulated, at close)")

    for when in ("write", "close"):
        monkeypatch.setattr(vtu, "open", lambda p, m, w=when: FullDisk(p, m, w), raising=False)
        with pytest.raises(OSError, match="simulated"):
            atomic_write_bytes(tmp_path / f"{when}.bin", b"data")
        assert leftovers(tmp_path) == [] and not (tmp_path / f"{when}.bin").exists()
    monkeypatch.undo()


def frames(n=8, step=10):
    x, r = packing(200, 2, seed=3)
    L = np.array([[0.0, 0.01], [0.0, -0.01]])
    for k in range(n):
        yield Frame(np.arange(200), x + k * 1e-3 * (x @ L.T), x @ L.T, r, time=k * 1e-3, step=k * step)


@pytest.mark.parametrize("inline", [False, True])
def test_worker_reports_the_failed_step_and_keeps_the_others(tmp_path, inline):
    """The VTU of step 30 cannot be written: the error names step 30 (not the step it surfaced at), the
    frame handed over in the call that raised is kept, and every later step is written."""
    out = tmp_path / "run"
    w = TrackerWorker(TrackerConfig(edge_length=0.3 * 8, count=50, out=str(out), seed=1), inline=inline)
    (out / "reftri_000000030.vtu").mkdir(parents=True)  # after the folder check: that one write fails
    errors = []
    for f in frames():
        try:
            w.submit(f)
        except WorkerError as exc:
            errors += [e.step for e in exc.failures]
    try:
        w.close()
    except WorkerError as exc:  # a failure that arrived after the last submit comes with close
        errors += [e.step for e in exc.failures]
    assert errors == [30]
    steps = [int(p.stem.rsplit("_", 1)[1]) for _, p in read_pvd(out / "reftri.pvd")]
    assert steps == [0, 10, 20, 40, 50, 60, 70]
    s = json.loads((out / "summary.json").read_text())
    assert s["n_step_errors"] == 1 and s["step_errors"][0]["step"] == 30 and s["n_steps"] == 7
    assert leftovers(out) == []


def test_worker_stop_on_error_processes_nothing_after_the_failed_step(tmp_path):
    out = tmp_path / "run"
    w = TrackerWorker(TrackerConfig(edge_length=2.4, count=50, out=str(out), seed=1), stop_on_error=True)
    (out / "reftri_000000030.vtu").mkdir(parents=True)
    raised = None
    for f in frames():
        try:
            w.submit(f)
        except WorkerError as exc:
            raised = raised or exc
    try:
        s = w.close({"error": "stopped"})
    except WorkerError as exc:
        raised = raised or exc
        s = w.summary
    assert raised is not None and raised.step == 30 and "iteration 30" in str(raised)
    assert s["n_steps"] == 3 and s["steps_not_processed"]["steps"] == [40, 50, 60, 70][: s["steps_not_processed"]["count"]]
    assert s["steps_not_processed"]["count"] >= 1
    assert json.loads((out / "summary.json").read_text())["error"] == "stopped"


class RegionOfThisTest:
    """A region the worker process cannot import (this module is not on its path), like one defined in a
    user's YADE script."""

    def contains(self, points):
        return np.ones(len(points), dtype=bool)


def test_worker_that_cannot_start_is_an_error_not_a_hang(tmp_path):
    w = TrackerWorker(TrackerConfig(edge_length=2.4, count=50, out=str(tmp_path / "run"),
                                    regions={"mine": RegionOfThisTest()}), stall_timeout=30)
    with pytest.raises(WorkerError, match="could not start: .*test_worker_faults.*importable module"):
        for f in frames(3):
            w.submit(f)
            time.sleep(0.5)
        w.close()
