"""The trimmed frame of :class:`rtc.daemon.loop.RtcLoop` (``hotpath = "trimmed"`` or ``"folded"``).

The same chain, checks and outputs as :meth:`RtcLoop._step_reference` (read that first: this is it with fewer
numpy calls and no copies before the DM post); what differs and why is in :mod:`rtc.daemon.loop`'s docstring.
Equality with the reference, bit for bit (``"trimmed"``), is ``tests/rtc/daemon/test_hotpath.py``.
"""

from __future__ import annotations

from engines import LowFluxError
from rtc.daemon.fastpath import clock_ns, sq_norm, stage_times_us
from rtc.daemon.waiter import RequestsPending
from streams import CLOCK_ISIO, StreamError

__all__ = ["bind_engine", "step_trimmed"]

_NAN = float("nan")


def bind_engine(loop) -> tuple:
    """(engine, preprocessor, input buffer or None, folded linear or None) for the loop's current engine.

    The engine's input buffer becomes ``loop.x`` (what ``last_input()`` and the ``wfsim`` output read). With
    "folded", frames that go through the folded map leave it as it was (the last ``wfsim`` frame's input).
    """
    engine, pre = loop.engine, loop.pre
    xin = folded = None
    if loop.raw_mode and hasattr(engine, "run_bound") and hasattr(engine, "input_buffer"):
        xin = engine.input_buffer
        if xin.shape != loop.x.shape or xin.dtype != loop.x.dtype:
            xin = None
    if xin is not None:
        loop.x = xin
    if xin is not None and loop.hotpath == "folded" and hasattr(engine, "folded") and pre is not None:
        folded = engine.folded(pre)
    loop._bound = (engine, pre, xin, folded)
    return loop._bound


def _preprocess_again(loop, zc, x, folded):
    """The frame was overwritten while the loop used it in place: take the newer one, then a copy.

    Returns the frame used (its ``cnt0``, times and trigger go with the outputs). ``folded``: the modes are
    computed here (into ``loop.modeval``), no engine run follows.
    """
    frame = zc.retake()
    for last in (False, True):
        try:
            if folded is not None:
                folded.run_raw(frame.data, loop.modeval)
            else:
                loop.pre.run(frame.data, x)
        except LowFluxError:
            if last or zc.intact(frame):
                raise
        else:
            if last or zc.intact(frame):
                return frame
        frame = zc.copy(loop.raw)  # a consistent private copy: used whatever the writer does next
    return frame  # not reached


def step_trimmed(loop) -> bool:
    """One frame, trimmed; as :meth:`RtcLoop._step_reference` (returns False when no frame was processed)."""
    if loop.input_lost:
        return loop._wait_for_input()
    cfg = loop.cfg
    waiter = loop.waiter
    raw_mode = loop.raw_mode
    try:
        frame = waiter.wait(loop.raw if raw_mode else loop.x)
    except TimeoutError:
        loop.timer.timeouts += 1
        if loop.controller.closed:
            reason = loop.safety.check_timeout(cfg.input.trigger_timeout_s)
            if reason:
                loop.open_loop(reason)
        loop._apply_pending(idle=True)
        loop._idle_health()
        return False
    except RequestsPending:
        loop._apply_pending(idle=True)
        return False
    except StreamError as exc:
        loop._lose_input(str(exc))
        return False
    t_wake = clock_ns(CLOCK_ISIO)
    if loop._pending or loop._next_engine is not None:
        loop._apply_pending()
    io = loop.io
    r = io.reader
    dm, st = io.dm, io.streams
    timer = loop.timer
    timer.missed_frames = loop._missed_base + r.missed_frames
    ctl = loop.controller
    safety = loop.safety
    modeval = loop.modeval
    engine = loop.engine
    bound = loop._bound
    if bound[0] is not engine or bound[1] is not loop.pre:
        bound = bind_engine(loop)
    xin, folded = bound[2], bound[3]
    x = loop.x
    engine_ok = True
    if raw_mode:
        if folded is not None:
            dec = cfg.outputs.wfsim_decimation
            if dec and timer.frames % dec == 0:
                folded = None  # the wfsim frame is the preprocessed input: make it
        zc = waiter.reader
        try:
            try:  # in place in the camera's stream; checked for an overwrite after use
                if folded is None:
                    loop.pre.run(frame.data, x)
                else:
                    folded.run_raw(frame.data, modeval)
            except LowFluxError:
                if zc.intact(frame):
                    raise
                frame = _preprocess_again(loop, zc, x, folded)
            else:
                if not zc.intact(frame):
                    frame = _preprocess_again(loop, zc, x, folded)
        except LowFluxError as exc:
            engine_ok = False
            if ctl.closed:
                reason = safety.check_low_flux(exc.flux)
                if reason:
                    loop.open_loop(reason)
    t_pre = clock_ns(CLOCK_ISIO)
    if engine_ok and folded is None:
        if xin is None:
            engine.run(x, out=modeval)
        else:
            engine.run_bound(modeval)
    t_inf = clock_ns(CLOCK_ISIO)
    if engine_ok:
        if ctl.closed:
            if ctl.update_checked(modeval) is None:  # NaN/Inf: the command is untouched
                reason = safety.check_output(_NAN)
                engine_ok = False
                loop.open_loop(reason)
                loop._use_fallback(reason)
            else:
                dm.set_loop_command(loop.m2c, ctl.cmd)
                n_sat = dm.saturated_sum(cfg.dm.stroke_um)
                reason = safety.check_limits(ctl.last_clipped, n_sat, timer.over_budget_streak)
                if reason is None and loop._div_on:
                    reason = safety.check_divergence(ctl.cmd)
                if reason is not None:
                    loop.open_loop(reason)
        else:
            ctl.last_clipped = 0
            reason = safety.check_output(sq_norm(modeval))
            if reason is not None:
                engine_ok = False
                loop._use_fallback(reason)
    t_ctl = clock_ns(CLOCK_ISIO)
    trigger = (r.stream.inode, frame.cnt0, r.sem_index, t_wake)
    dm.post_sum(frame.atime_ns, trigger)
    t_post = clock_ns(CLOCK_ISIO)
    loop._dm_dirty = False
    dm.post_loop_channel(frame.atime_ns, trigger)
    if engine_ok:
        st["modeval"].write(modeval, atime=frame.atime_ns, trigger=trigger)
    st["modecmd"].write(ctl.cmd, atime=frame.atime_ns, trigger=trigger)
    dec = cfg.outputs.wfsim_decimation
    if dec and timer.frames % dec == 0:
        st["wfsim"].write(x, atime=frame.atime_ns, trigger=trigger)
    t_aux = clock_ns(CLOCK_ISIO)
    if waiter.spin_ns:
        waiter.learn(frame)
    wt = frame.writetime_ns
    period = t_wake - loop._last_wake if loop._last_wake else 0
    loop._last_wake = t_wake
    stages = (t_wake - wt, t_pre - t_wake, t_inf - t_pre, t_ctl - t_inf, t_post - t_ctl, t_aux - t_post,
              t_post - wt, period)
    timer.record(*stages)
    timing = st.get("timing")
    if timing is not None:
        timing.write(stage_times_us(loop.timing_us, stages), atime=frame.atime_ns, trigger=trigger)
    loop.last_cnt0 = frame.cnt0
    if loop._snapshot_request:
        loop._snapshot_request = False
        loop._frame_done.set()
    if t_aux >= loop._next_health_ns:
        loop._check_streams(t_aux)
    return True
