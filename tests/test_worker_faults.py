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


def slow_frames(n=8):
    """Frames whose step takes the worker a few tenths of a second (5,000 particles, 4,000 simplices)."""
    x, r = packing(5000, 2, seed=4)
    L = np.array([[0.0, 0.01], [0.0, -0.01]])
    for k in range(n):
        yield Frame(np.arange(len(x)), x + k * 1e-3 * (x @ L.T), x @ L.T, r, time=k * 1e-3, step=k * 10)


def wait_for_first_step(w, timeout=120):
    t0 = time.time()
    while w.n_done < 1:
        assert time.time() - t0 < timeout, "the worker finished no step"
        w._drain()
        time.sleep(0.01)


def check_stopped_series(out, s, n_frames):
    skipped = s["steps_not_processed_at_stop"]
    assert s["n_steps"] >= 1 and skipped["count"] >= 1 and s["n_steps"] + skipped["count"] == n_frames
    steps = [int(p.stem.rsplit("_", 1)[1]) for _, p in read_pvd(out / "reftri.pvd")]
    assert steps == [10 * k for k in range(s["n_steps"])]  # the steps before the stop, each complete
    assert skipped["steps"] == [10 * k for k in range(s["n_steps"], n_frames)]
    assert leftovers(out) == []


def test_stop_overtakes_the_queued_frames(tmp_path):
    """A signal's close (summary with "interrupted"): the worker finishes the step it is on and starts none of
    the queued ones, however many there are (the stop does not queue behind them); they are listed."""
    out = tmp_path / "run"
    w = TrackerWorker(TrackerConfig(edge_length=6.0, count=4000, out=str(out), seed=1), max_pending=8)
    for f in slow_frames():
        w.submit(f)
    wait_for_first_step(w)
    s = w.close({"interrupted": "SIGTERM"})
    assert json.loads((out / "summary.json").read_text())["interrupted"] == "SIGTERM"
    check_stopped_series(out, s, 8)
    assert s["n_steps"] < 8 - 1  # stopped well before the end (one step runs while the stop arrives)


def test_a_stop_requested_while_closing_stops_after_the_current_step(tmp_path):
    """A signal during the normal close (`stop_requested` turns true while the queued steps are finished):
    the rest are not processed and summary.json records "interrupted" with the signal's name."""
    out = tmp_path / "run"
    w = TrackerWorker(TrackerConfig(edge_length=6.0, count=4000, out=str(out), seed=1), max_pending=8,
                      stop_requested=lambda: "SIGINT" if w.n_done >= 1 else None)
    for f in slow_frames():
        w.submit(f)
    s = w.close()
    assert s["interrupted"] == "SIGINT"
    check_stopped_series(out, s, 8)


def test_a_wait_for_room_ended_by_an_exception_counts_no_frame(tmp_path):
    """A signal's exception inside the back-pressure wait: that frame was not handed over, so nothing is
    counted in flight for it (the close used to wait for its answer, which never came)."""
    out = tmp_path / "run"
    fired = []

    def stop_now():
        if len(fired) == 0 and w.in_flight >= 1:
            fired.append(1)
            raise KeyboardInterrupt  # what Interrupted does, at a random point of the wait
        return None

    w = TrackerWorker(TrackerConfig(edge_length=6.0, count=4000, out=str(out), seed=1), max_pending=1, stall_timeout=30,
                      stop_requested=stop_now)
    gen = slow_frames(3)
    w.submit(next(gen))
    with pytest.raises(KeyboardInterrupt):
        w.submit(next(gen))
    assert w.n_submitted == 1
    w.stop_requested = None
    t0 = time.time()
    s = w.close()
    assert s["n_steps"] == 1 and time.time() - t0 < w.stall_timeout

def test_waiting_while_the_worker_starts_is_not_reported_as_falling_behind(tmp_path, capsys):
    """The worker's first answers carry its start-up (imports, numba loading its kernels): a simulation that
    waits only for that is not told that the worker cannot keep up; summary.json records that waiting apart.
    (slow_report_after=0.05 s: without the start-up rule the start-up's wait alone is reported.)"""
    out = tmp_path / "run"
    w = TrackerWorker(TrackerConfig(edge_length=2.4, count=30, out=str(out), seed=1, vtu_every=0), max_pending=2,
                      slow_report_after=0.05, nice=0)
    x, r = packing(100, 2)
    for k in range(16):  # three at once: the third waits for the starting worker; then one every 0.15 s
        w.submit(Frame(np.arange(100), x + 0.001 * k, np.ones_like(x) * 0.01, r, time=0.1 * k, step=10 * k))
        if k >= 2:
            time.sleep(0.15)
    s = w.close()
    assert s["engine_startup_wait_seconds"] > 0.05, s
    assert "worker_behind" not in s and "cannot keep up" not in capsys.readouterr().err
    assert s["n_steps"] == 16


def _two_trackers(out):
    return (TrackerConfig(edge_length=2.4, count=50, out=str(out / "a"), seed=1),
            TrackerConfig(edge_length=2.4, count=30, out=str(out / "a" / "persistent"), seed=1, mode="persistent"))


def test_two_trackers_in_one_worker_process_write_what_two_processes_write(tmp_path):
    """The engine's resampled and persistent trackers share one process (`share=`): the same stats.csv and VTU
    files as with a process each; a failed step of one is reported by it alone, the other goes on; the process's
    CPU is counted once (in the summary of the one closed last)."""
    outs = {}
    for how in ("separate", "shared"):
        out = tmp_path / how
        ca, cb = _two_trackers(out)
        a = TrackerWorker(ca)
        b = TrackerWorker(cb, share=a if how == "shared" else None)
        assert (a._proc.pid == b._proc.pid) == (how == "shared")
        (out / "a" / "persistent" / "reftri_000000030.vtu").mkdir(parents=True)  # that one write fails in b
        errors = {"a": [], "b": []}
        for f in frames():
            for name, w in (("a", a), ("b", b)):
                try:
                    w.submit(f)
                except WorkerError as exc:
                    errors[name] += [e.step for e in exc.failures]
        try:
            b.close()
        except WorkerError as exc:
            errors["b"] += [e.step for e in exc.failures]
        a.close()
        assert errors == {"a": [], "b": [30]}
        assert a._proc.poll() is not None and b._proc.poll() is not None  # the process(es) ended
        outs[how] = out
    for sub in ("a", "a/persistent"):
        sep, sha = outs["separate"] / sub, outs["shared"] / sub
        assert (sep / "stats.csv").read_bytes() == (sha / "stats.csv").read_bytes()
        files = sorted(p.name for p in sep.glob("*.vtu") if p.is_file())
        assert files and files == sorted(p.name for p in sha.glob("*.vtu") if p.is_file())
        for p in map(sep.joinpath, files):
            assert p.read_bytes() == (sha / p.name).read_bytes()
    sa = json.loads((outs["shared"] / "a" / "summary.json").read_text())
    sb = json.loads((outs["shared"] / "a" / "persistent" / "summary.json").read_text())
    assert sa["worker_cpu_seconds"] > 0 and sb["worker_cpu_seconds"] is None and "worker_process_shared" in sb
    assert sb["n_step_errors"] == 1 and sb["step_errors"][0]["step"] == 30 and sa["n_step_errors"] == 0


def test_a_stop_reaches_every_tracker_of_a_shared_worker(tmp_path):
    """A stop (a signal) asked through one TrackerWorker stops the process: the queued frames of both are not
    processed and are listed in both summaries."""
    ca, cb = _two_trackers(tmp_path)
    ca.count = cb.count = 4000
    ca.edge_length = cb.edge_length = 6.0
    a = TrackerWorker(ca, max_pending=8)
    b = TrackerWorker(cb, share=a, max_pending=8)
    for f in frames(n=8):
        a.submit(f)
        b.submit(f)
    a.request_stop()
    sb = b.close({"interrupted": "SIGTERM"})
    sa = a.close({"interrupted": "SIGTERM"})
    for s in (sa, sb):
        done = s["n_steps"] + s.get("steps_not_processed_at_stop", {}).get("count", 0)
        assert done == 8 and s["interrupted"] == "SIGTERM"
    assert sa["n_steps"] < 8 or sb["n_steps"] < 8
