"""The engine's CPU against YADE's own (reftri.sim.yade.engine_cpu_share), from synthetic summaries with known sums."""
import math

from reftri.sim.yade import CPU_SHARE_NOTE, engine_cpu_share, share_text


def summary(**kw):
    s = {"yade_process_cpu_seconds": 10.5, "engine_cpu_seconds": 0.3, "engine_threads_cpu_seconds":
         {"sender": 0.1, "reader": 0.1}, "worker_cpu_seconds": 1.5, "worker_step_cpu_median_seconds": 0.01,
         "n_steps": 100, "engine_worker": "process"}
    s.update(kw)
    return s


def test_share_of_the_yade_thread_handover_and_worker():
    sh = engine_cpu_share(summary())
    assert math.isclose(sh["yade_own_cpu_seconds"], 10.0)  # YADE's process less the engine's threads
    assert math.isclose(sh["engine_cpu_seconds_total"], 2.0) and math.isclose(sh["share"], 0.2)
    assert math.isclose(sh["workers_steps_cpu_seconds"], 1.0) and math.isclose(sh["workers_ms_per_step"], 10.0)
    # the steps' part is 10 % and the fixed part 1 s: room 0.5 - 1.0 < 0, so halving the steps' part
    # (10 % -> 5 %) is what is said, on a longer run
    text = share_text(sh)
    assert "20.0 % of YADE's own" in text and "2.0x fewer simplices" in text and "longer run" in text


def test_share_with_room_names_the_factor_that_reaches_five_percent():
    sh = engine_cpu_share(summary(worker_cpu_seconds=1.2, engine_cpu_seconds=0.05,
                                  engine_threads_cpu_seconds={"sender": 0.05}, yade_process_cpu_seconds=20.1))
    fixed = sh["engine_cpu_seconds_total"] - sh["workers_steps_cpu_seconds"]  # 0.3 s of start-up and threads
    factor = sh["workers_steps_cpu_seconds"] / (CPU_SHARE_NOTE * 20.0 - fixed)
    assert math.isclose(factor, 1.0 / 0.7)
    assert f"{factor:.1f}x fewer simplices" in share_text(sh)


def test_start_up_dominated_short_run():
    sh = engine_cpu_share(summary(worker_step_cpu_median_seconds=0.001, worker_cpu_seconds=0.7))
    assert "start-up" in share_text(sh) and "as long the whole" in share_text(sh)


def test_a_shared_worker_counts_its_process_once():
    s = summary(worker_cpu_seconds=None,
                also=[{"worker_cpu_seconds": 1.5, "worker_step_cpu_median_seconds": 0.005, "n_steps": 100}])
    sh = engine_cpu_share(s)
    assert math.isclose(sh["workers_cpu_seconds"], 1.5) and math.isclose(sh["workers_steps_cpu_seconds"], 1.5)  # 1.0 + 0.5: both trackers' steps


def test_no_figures_no_share():
    assert engine_cpu_share(summary(engine_worker="inline")) is None
    assert engine_cpu_share(summary(yade_process_cpu_seconds=None)) is None
    assert engine_cpu_share(summary(worker_cpu_seconds=None)) is None
