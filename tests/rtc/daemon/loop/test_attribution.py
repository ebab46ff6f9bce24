"""Late frames are attributed to the machine (the loop thread lost its CPU or woke late) or to the loop itself
(its work overran with the CPU in hand), from measurements of the thread itself."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from rtc.daemon.loop import attribution as at
from rtc.daemon.loop.attribution import MissAttribution


def _spin(seconds: float) -> None:
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


def _frame(a: MissAttribution, work_s: float, frame: int = 0, wake_ns: int = 10_000, missed: int = 0):
    t0 = time.monotonic_ns()
    a.frame_start()
    _spin(work_s)
    return a.frame_end(frame, wake_ns, time.monotonic_ns() - t0, missed)


def test_a_frame_in_time_is_not_counted_and_nothing_is_late_before_the_period_is_known():
    a = MissAttribution(period_ns=0)
    assert _frame(a, 0.002) is None
    a.period_ns = 50_000_000
    assert _frame(a, 0.001) is None and a.late == {"machine": 0, "loop": 0}


def test_work_that_overruns_with_the_cpu_in_hand_is_the_loops():
    """Injected work: 1.5 ms of the loop's own computation at 1 kHz, the thread at SCHED_FIFO (as the daemon can
    run) so that a busy machine cannot take its CPU; where that is not permitted, the frames the machine did
    preempt are rightly the machine's, and only the others are required to be the loop's."""
    a = MissAttribution(period_ns=1_000_000)
    try:
        old = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except (OSError, AttributeError):
        old = None
    try:
        verdicts = [_frame(a, 0.0015, frame=k) for k in range(20)]
    finally:
        if old is not None:
            os.sched_setscheduler(0, old[0], old[1])
    assert all(v is not None for v in verdicts)  # every one of them was late
    assert a.late["loop"] >= 1 and a.as_dict()["late_loop"] == a.late["loop"]
    assert all(v.why == "overrun" for v in verdicts if v.whose == "loop")
    assert all(v.why in ("preempted", "cpu_share") for v in verdicts if v.whose == "machine")


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) < 1,
                    reason="needs CPU affinity")
def test_a_frame_delayed_by_a_preempting_process_on_its_cpu_is_the_machines():
    cpu = min(os.sched_getaffinity(0))
    saved = os.sched_getaffinity(0)
    hog = subprocess.Popen([sys.executable, "-c",
                            f"import os, time; os.sched_setaffinity(0, {{{cpu}}}); end = time.time() + 30\n"
                            "while time.time() < end: pass"])
    try:
        os.sched_setaffinity(0, {cpu})  # this thread and the hog share one CPU: the scheduler preempts us
        time.sleep(0.2)
        a = MissAttribution(period_ns=1_000_000)
        verdicts = [_frame(a, 0.03, frame=k) for k in range(3)]  # 30 ms of wall time each, half of it the hog's
    finally:
        os.sched_setaffinity(0, saved)
        hog.kill()
        hog.wait()
    assert all(v is not None and v.whose == "machine" for v in verdicts), verdicts
    assert a.late["loop"] == 0 and a.reasons.get("preempted", 0) + a.reasons.get("cpu_share", 0) == 3


def _counted(monkeypatch) -> tuple[dict, MissAttribution]:
    """An attribution reading a fake thread CPU clock and involuntary-switch count, ``clock["cpu"]`` and
    ``clock["csw"]``, at a 1000 ns period."""
    clock = {"cpu": 0, "csw": 0}

    class Usage:
        @property
        def ru_nivcsw(self):
            return clock["csw"]

    monkeypatch.setattr(at, "_thread_ns", lambda: clock["cpu"])
    monkeypatch.setattr(at, "_getrusage", lambda who: Usage())
    a = MissAttribution(period_ns=1000)
    return clock, a


def test_the_rules_in_order_on_measured_counters(monkeypatch):
    """preempted > cpu share > late wake > overrun, and missed frames go to the late frame that caused them."""
    clock, a = _counted(monkeypatch)

    def frame(k, wake, busy, cpu, csw, missed=0):
        a.frame_start()
        clock["cpu"] += cpu
        clock["csw"] += csw
        return a.frame_end(k, wake, busy, missed)

    assert frame(0, 100, 2000, 2000, 1).why == "preempted"
    assert frame(1, 100, 2000, 1000, 0, missed=2).why == "cpu_share"
    assert frame(2, 800, 500, 500, 0, missed=1).why == "late_wake"
    assert frame(3, 100, 1500, 1500, 0, missed=1).why == "overrun"
    assert frame(4, 100, 200, 200, 0, missed=3) is None  # the frames lost during frame 3: the loop's
    assert a.late == {"machine": 3, "loop": 1}
    assert a.missed == {"machine": 4, "loop": 3}  # frames 1, 2, 3 lost 2 + 1 + 1 after machine-late frames


def test_the_loop_attributes_its_late_frames_in_stats_and_status(running, kit):
    """The daemon's frame feeds the attribution: the camera period is learnt from the write times, and a frame
    made late by the loop's own (injected) work is counted as the loop's in stats and status."""
    loop, cam, names, post = running()
    for _ in range(20):  # a camera every 2 ms
        post()
        time.sleep(0.002)
    engine = loop.engine
    real = engine.run_bound if loop.slot.bound else engine.run

    def slow(*args, **kw):  # the loop's own work: 30 ms, far over the 2 ms period
        _spin(0.03)
        return real(*args, **kw)

    setattr(engine, "run_bound" if loop.slot.bound else "run", slow)
    try:
        post()
    finally:
        setattr(engine, "run_bound" if loop.slot.bound else "run", real)
    late = loop.statistics().as_dict()["late"]
    assert late["period_us"] > 0
    assert late["late_machine"] + late["late_loop"] >= 1
    assert loop.status()["late"]["late_loop"] == late["late_loop"]


def test_frames_missed_while_the_loop_waited_are_the_machines_unless_the_loop_worked_between(monkeypatch):
    clock, a = _counted(monkeypatch)
    a.frame_start(10_000)
    clock["cpu"] += 100 + 200  # 100 ns of CPU in the 3000 ns gap, then the frame's 200 ns
    assert a.frame_end(1, 50, 200, missed=2, t_wake_ns=13_000) is None  # in time itself
    assert a.missed == {"machine": 2, "loop": 0} and a.missed_reasons == {"late_wake": 2}
    a.frame_start(13_300)
    clock["cpu"] += 2500 + 200  # the loop worked 2500 ns between the frames (health checks, requests)
    a.frame_end(2, 50, 200, missed=1, t_wake_ns=16_000)
    assert a.missed == {"machine": 2, "loop": 1} and a.missed_reasons == {"late_wake": 2, "between_frames": 1}
