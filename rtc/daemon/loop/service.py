"""The daemon's loop: the frame kernel with its streams, the wait for a frame and the requests of other threads.

Chain: ``camwfs`` (raw (2P,2P), or (4,P,P) preprocessed upstream) -> :class:`~rtc.daemon.loop.waiter.FrameWaiter`
-> :class:`~rtc.daemon.loop.kernel.FrameKernel` (preprocess -> engine -> modal filter -> M2C -> channel sum,
interlocks) -> ``dm00disp`` (posted once per processed frame, loop open or closed, so a lockstep simulator can
wait on it) -> after the DM, off the latency path: ``dm00disp01``, ``<loop>_modeval``, ``<loop>_modecmd``,
``<loop>_wfsim``, ``<loop>_timing``; then, when they are on, the operator's tools' outputs: the optical gains
``<loop>_og`` at each tracker window end, and the shadow engine (:mod:`~rtc.daemon.loop.shadow`) on the same
frame, its reconstruction in ``<loop>_modeval_shadow`` (skipped and counted when its measured cost would make
the loop miss its next frame). Every output carries the input's ``atime`` and trigger. The streams
themselves (writer locks, opening, re-created or truncated files, a lost input) are
:class:`~rtc.daemon.loop.loop_streams.LoopStreams`; what happens when a frame fails, the streams' health check
(run on its period from the frame, error and idle paths), a lost input and posts outside a frame are
:class:`~rtc.daemon.loop.health.LoopHealth`.

The raw camera frame is used in place in the stream's mapping (:class:`streams.InPlaceReader`) and checked for
an overwrite after the preprocessing has read it; on an overwrite the newer frame is taken once more, then a
copy. The preprocessing writes straight into the engine's bound input buffer. The DM saturation check stays
before the DM post: after it, a trip would reach the DM one frame later.

Threading: :meth:`RtcLoop.run` runs in one thread (the daemon's main thread). Other threads never touch the
loop's buffers: they use the loop API (:class:`~rtc.daemon.loop.api.LoopApi`), whose requests run in the loop
thread at the next frame boundary, or within :data:`~rtc.daemon.loop.waiter.REQUEST_SLICE_S` when no frame
comes, and hand a prepared engine over through the engine slot, taken at a frame boundary. Everything the
per-frame path touches is preallocated.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np

from engines import EngineError, LowFluxError
from rtc.daemon.control.params import daemon_params
from rtc.daemon.loop.api import LoopApi
from rtc.daemon.loop.controller import ModalController
from rtc.daemon.loop.dm_channels import load_m2c
from rtc.daemon.loop.engine_slot import EngineSlot
from rtc.daemon.loop.flux_switch import FluxSwitch
from rtc.daemon.loop import health
from rtc.daemon.loop.health import LoopHealth
from rtc.daemon.loop.kernel import FrameKernel
from rtc.daemon.loop.loop_streams import LoopStreams
from rtc.daemon.loop.models import (LoopModelSpec, build_preprocessor, check_loop_model, load_faint, load_fallback,
                                    load_model)
from rtc.daemon.loop.safety import SafetyMonitor
from rtc.daemon.loop.shadow import ShadowEngine
from rtc.daemon.loop.timing import STAGES, LoopTimer, stage_times_us
from rtc.daemon.loop.waiter import FrameWaiter, RequestsPending
from rtc.daemon.loop.writer_lock import WriterLocks
from rtc.daemon.process.config import LoopConfig, resolve_path
from engines.metadata import NpzArrays
from rtc.errors import DaemonConfigError, ParamError
from streams import CLOCK_ISIO, InPlaceReader, StreamError

__all__ = ["RtcLoop", "LOOP_STATES"]

log = logging.getLogger(__name__)

LOOP_STATES = ("INIT", "ACTIVE", "STOPPED", "CRASHED")
"""INIT (built, not running), ACTIVE (:meth:`RtcLoop.run` stepping), STOPPED (run returned), CRASHED (run raised)."""

_clock_ns = time.clock_gettime_ns  # six stamps a frame: the clock itself, one Python frame less each


class RtcLoop(LoopApi, LoopHealth):
    """One loop: the frame kernel, its streams, the waiter, the timer and the loop API, stepped frame by frame.

    Parameters
    ----------
    cfg : LoopConfig
        The validated configuration.
    engine : Engine, optional
        Use this engine instead of loading ``cfg.engine.path`` (tests, benchmarks; not model-checked).
    m2c : ndarray, optional
        Use this modes-to-command matrix instead of loading ``cfg.dm.m2c``.

    Read-only attributes: ``cfg``, ``state`` (:data:`LOOP_STATES`), ``kernel``, ``slot``, ``engine``,
    ``engine_label``, ``pre``, ``x``, ``modeval``, ``n_modes``, ``n_act``, ``input_shape``, ``params``,
    ``telemetry_hz``, ``errors``, ``error_streak`` (frames failed in a row), ``outputs_state``, ``last_trip``,
    ``last_cnt0``, ``timer``, ``controller``, ``safety``, ``streams``, ``reader``, ``m2c``.
    """

    def __init__(self, cfg: LoopConfig, engine=None, m2c: np.ndarray | None = None) -> None:
        self.cfg = cfg
        self.state = "INIT"
        given = engine is not None
        engine = engine if given else load_model(cfg, cfg.engine.path)
        self.n_modes = int(engine.n_modes)
        self.input_shape = tuple(engine.input_shape)
        basis = getattr(engine.metadata, "basis_id", "") or None
        self.m2c = m2c if m2c is not None else load_m2c(resolve_path(cfg, cfg.dm.m2c), n_modes=self.n_modes,
                                                        basis_id=basis)
        if self.m2c.shape[1] != self.n_modes:
            raise DaemonConfigError(f"M2C has {self.m2c.shape[1]} modes, the engine outputs {self.n_modes}")
        self.n_act = int(round(np.sqrt(self.m2c.shape[0])))
        sensor = cfg.input.sensor or getattr(engine.metadata, "sensor", "")
        self.model_spec = LoopModelSpec(self.input_shape, self.n_modes, basis or "", sensor)
        self.raw_mode = cfg.input.kind == "raw"
        self.overrides: dict = {}  # dark/reference/image_norm/flux_min set at run time
        if not given:
            check_loop_model(engine, self.model_spec, f"engine.path {cfg.engine.path!r}", cfg)
        # (topic, payload) for the telemetry socket: parameter changes and loop events; appended from any
        # thread (deque appends are atomic), drained by the control server
        self.events: collections.deque = collections.deque(maxlen=4096)
        self._requests_of_thread = threading.local()  # .last: a thread's last request (its frame stamps emit)
        self.timer = LoopTimer(cfg.control.stats_ring, int(cfg.safety.overrun_us * 1e3))
        self.slot = EngineSlot(engine, str(cfg.engine.path) or "given", self.preprocessor_for,
                               fallback=load_fallback(cfg, self.model_spec, self.preprocessor_for),
                               faint=load_faint(cfg, self.model_spec, engine), on_switch=self._switched)
        raw_shape = tuple(self.slot.pre.params.frame_shape) if self.raw_mode else None
        self.params = daemon_params(self.n_modes, raw_shape)
        self.kernel = FrameKernel.from_config(cfg, self.slot, self.m2c, tripped=self._tripped)
        self.kernel.defer_observe = True  # step() runs the tracker's observe after the DM post
        if cfg.controller.factors:
            self._load_factors(resolve_path(cfg, cfg.controller.factors))
        # the operator's tools: the tracker object outlives `og off` (its gains and state), the shadow engine
        self.og_tracker = self.kernel.og
        self.tools_digest = cfg.tools_digest()  # in status: a HIL check matches the tool config with it
        self._og_published = 0  # tracker windows published (stream <loop>_og, event og_window)
        self.shadow: ShadowEngine | None = None
        self._step_watch = None  # DmStepWatch of a hand-over in progress
        self.last_handover: dict | None = None  # the last hand-over: engines, frame, measured DM steps
        if cfg.shadow.path:
            self.shadow = self._start_shadow(cfg.shadow.path)
        self._shadow_margin_ns = int(cfg.shadow.margin_us * 1e3)
        self._cam_period_ns = 0  # camera period from the frames' write times (when the waiter learns none)
        self._cam_last = (0, 0)  # (write time, cnt0) of the last frame
        self._shadow_errors = 0  # shadow runs that raised in a row
        self.telemetry_hz = cfg.control.telemetry_hz
        self.raw: np.ndarray | None = None  # the last-resort copy of an overwritten camera frame
        self.timing_us = np.zeros(len(STAGES), np.float32)  # the <loop>_timing frame
        # wait_frame_boundary(): the control thread asks for the next frame boundary and the loop sets
        # _frame_done after that frame's outputs, so the control work runs while the loop waits for its next
        # frame instead of stalling it mid-frame (snapshots at random times cost missed frames at 2 kHz)
        self._snapshot_request = False
        self._frame_done = threading.Event()
        self._pending: collections.deque = collections.deque()  # _Request s for the loop thread
        self.last_trip: str = ""
        self.last_cnt0 = -1
        self.stop_requested = False
        self.errors = 0
        self.error_streak = 0  # frames failed in a row (safety.frame_errors_to_trip trips the loop)
        self._post_waiters: list = []  # requests waiting for the next DM post (health.PostResult)
        self._outputs_state = "ok"  # the outputs' problems at the last health check
        self._error_log: dict[str, float] = {}  # frame-error message -> last time it was logged in full
        self._last_wake = 0
        self._dm_dirty = False  # loop channel changed outside a frame: post it (and the sum) when idle
        self._next_health_ns = 0
        self.input_lost = ""  # why the input stream is unusable ('' when it is fine)
        self._input_next_try = 0.0
        self._input_next_reminder = 0.0
        self._missed_base = 0  # frames missed by the readers before the current one (input reopened)
        self._no_frame_since = self._next_no_frame_note = 0.0  # no-frame reminders (_remind_no_frames)
        self._no_frame_cnt0 = -1
        self.io: LoopStreams | None = None
        self.waiter: FrameWaiter | None = None
        self._stop_event: threading.Event | None = None  # run()'s stop argument

    # ------------------------------------------------------------------ what the loop runs
    @property
    def controller(self) -> ModalController:
        return self.kernel.controller

    @property
    def safety(self) -> SafetyMonitor:
        return self.kernel.safety

    @property
    def engine(self):
        return self.slot.engine

    @property
    def engine_label(self) -> str:
        return self.slot.label

    @property
    def pre(self):
        return self.slot.pre

    @property
    def x(self) -> np.ndarray:
        """The engine input buffer (the last preprocessed frame)."""
        return self.slot.x

    @property
    def modeval(self) -> np.ndarray:
        return self.kernel.modeval

    @property
    def flux_switch(self) -> FluxSwitch | None:
        return self.slot.flux_switch

    # ------------------------------------------------------------------ setup
    def _load_factors(self, path: Path) -> None:
        """``controller.factors``: each array's header is checked ((n_modes,), numbers) before it is read."""
        try:
            with NpzArrays(path) as z:
                values = {name: z.read(name, (self.n_modes,), kinds="biuf")
                          for name in ModalController.ARRAYS if name in z}
        except (OSError, ValueError) as exc:
            raise DaemonConfigError(f"controller.factors: cannot use {path} ({exc})") from None
        for name, value in values.items():
            try:
                self.kernel.set_controller(name, self.params.validate(name, value))
            except ParamError as exc:
                raise DaemonConfigError(f"controller.factors: {path}: {exc}") from None

    def _start_shadow(self, path: str) -> ShadowEngine:
        """``shadow.path`` loaded and checked as a swap would be (a failed check is a config error)."""
        engine = load_model(self.cfg, path)
        check_loop_model(engine, self.model_spec, f"shadow.path {path!r}", self.cfg)
        return ShadowEngine(engine, str(path), self.preprocessor_for(engine))

    def preprocessor_for(self, engine):
        """The preprocessor ``engine`` runs with (its metadata + config + the run-time settings now); None for
        preprocessed input. Built in the caller's thread."""
        return build_preprocessor(self.cfg, engine, dict(self.overrides)) if self.raw_mode else None

    def _switched(self, kind: str, label: str, reason: str) -> None:
        log.info("engine switched to %s at frame %d (%s)", label, self.timer.frames, kind)
        data = {"engine": label, **({"reason": reason} if reason else {})}
        if kind == "flux_switch" and self.slot.flux_switch is not None:
            data["mean_flux"] = self.slot.flux_switch.mean_flux
        self.emit("event", kind=kind, **data)

    def name(self, suffix: str) -> str:
        """Stream name of a daemon output (``aol0_modeval``)."""
        return f"{self.cfg.name}_{suffix}"

    @property
    def streams(self) -> dict:
        """The output and DM streams by role (``modeval``, ``dm00``, ``dm``, ...); empty before :meth:`open_streams`."""
        return self.io.streams if self.io is not None else {}

    @property
    def reader(self):
        """The input stream's reader (None while the input is lost)."""
        return self.io.reader if self.io is not None else None

    @property
    def dm(self):
        """The :class:`~rtc.daemon.loop.dm_channels.DmCombiner` (None before :meth:`open_streams`)."""
        return self.io.dm if self.io is not None else None

    def open_streams(self, locks: WriterLocks | None = None) -> None:
        """Take the writer locks (unless ``locks`` are given: ``rtc run`` takes them before loading the engine),
        open the input stream (waiting up to ``input.open_timeout_s``) and create/reuse every output.

        An input whose reader slots are all taken does not raise: the loop starts with it lost (the reason
        names the PIDs holding the slots) and attaches when a slot frees.
        """
        expected = tuple(self.pre.params.frame_shape) if self.raw_mode else self.input_shape
        io = LoopStreams(self.cfg, self.n_modes, self.input_shape, expected, self.n_act, self.kernel.channels,
                         locks=locks)
        try:
            io.open()
        except BaseException:
            io.close()
            raise
        self.io = io
        if self.kernel.og is not None:
            io.add_output("og", io.make_output("og", (self.n_modes,)))
        if self.shadow is not None:
            io.add_output("modeval_shadow", io.make_output(f"{self.cfg.outputs.modeval}_shadow", (self.n_modes,)))
        r = io.reader
        if self.raw_mode:
            self.raw = np.zeros(r.shape, r.dtype) if r is not None else np.zeros(expected, np.float32)
        self.waiter = FrameWaiter(self._wrap(r) if r is not None else None, self.cfg.input.spin_us,
                                  self.cfg.input.trigger_timeout_s, self._has_requests)
        if r is None:
            self._lose_input(io.input_problem, at_start=True)

    def _wrap(self, reader):
        """The reader the waiter uses: in place for a raw input (the preprocessing reads it once)."""
        return InPlaceReader(reader) if self.raw_mode else reader

    # ------------------------------------------------------------------ requests, in the loop thread
    def _apply_pending(self, idle: bool = False) -> None:
        """Run the queued requests; ``idle`` (no frame in flight): post the DM now if a request changed it."""
        self.slot.take_pending()
        while self._pending:
            req = self._pending.popleft()
            try:
                req.fn()
            except Exception:  # a bad request must never end the loop; it is logged with its traceback
                log.exception("control request failed in the loop thread")
            req.frame = self.timer.frames
            req.done.set()
        if idle and self._dm_dirty:
            self._post_idle()

    # ------------------------------------------------------------------ the frame
    def open_loop(self, reason: str) -> None:
        """Open the loop for a safety reason (logged), zeroing or holding the loop channel as configured.

        A zeroed channel reaches the DM with the frame being processed, or at once when there is none (the
        timeout and error paths post it).
        """
        self.kernel.frames = self.timer.frames
        self.kernel.open_loop(reason)

    def _tripped(self, reason: str) -> None:
        self.last_trip = reason
        self.emit("event", kind="trip", reason=reason)
        if self.kernel.zero_on_trip:
            self._dm_dirty = True

    def step(self) -> bool:
        """Wait for one frame (trigger timeout) and process it; returns False when no frame was processed.

        Requests submitted meanwhile are applied between the wake and the processing, so they take effect on
        the very next frame (or within ``REQUEST_SLICE_S`` when no frame comes).
        """
        if self.input_lost:
            return self._wait_for_input()
        waiter = self.waiter
        kernel = self.kernel
        try:
            frame = waiter.wait(self.raw if self.raw_mode else kernel.slot.x)
        except TimeoutError:
            self.timer.timeouts += 1
            self._remind_no_frames()
            if self.controller.closed:
                reason = self.safety.check_timeout(self.cfg.input.trigger_timeout_s)
                if reason:
                    self.open_loop(reason)
            self._apply_pending(idle=True)  # after the check: a loop closed during this wait gets a full timeout
            self._idle_health()
            return False
        except RequestsPending:
            self._apply_pending(idle=True)
            self._idle_health()
            return False
        except StreamError as exc:  # the input broke: writer died mid-write, truncated, re-created unlike itself
            self._lose_input(str(exc))
            return False
        t_wake = _clock_ns(CLOCK_ISIO)
        attribution = self.timer.attribution  # its counters were read at the end of the previous frame
        if self._pending or self.slot.pending:
            self._apply_pending()
        io = self.io
        r = io.reader
        timer = self.timer
        timer.missed_frames = self._missed_base + r.missed_frames
        kernel.frames = timer.frames
        kernel.begin()
        if self.raw_mode:
            try:
                frame = self._preprocess_in_place(frame)
            except LowFluxError as exc:
                kernel.low_flux(exc.flux)
        elif frame.data is not kernel.slot.x:
            np.copyto(kernel.slot.x, frame.data)  # the engine switched buffers during the wait
        t_pre = _clock_ns(CLOCK_ISIO)
        kernel.reconstruct()
        t_inf = _clock_ns(CLOCK_ISIO)
        kernel.control(timer.over_budget_streak)
        t_ctl = _clock_ns(CLOCK_ISIO)
        trigger = (r.stream.inode, frame.cnt0, r.sem_index, t_wake)
        atime = frame.atime_ns
        dm = io.dm
        dm.post(atime, trigger)
        t_post = _clock_ns(CLOCK_ISIO)
        self._dm_dirty = False  # this frame's posts carry any zeroing
        if self._step_watch is not None and self._step_watch.note(kernel.channels.loop_cmd):
            self.last_handover.update(self._step_watch.result())  # the hand-over's DM steps, as posted
            self._step_watch = None
        # secondary outputs after the DM: they are not on the frame -> DM latency path
        st = io.streams
        dm.post_loop_channel(atime, trigger)
        if self._post_waiters:
            self._resolve_posts("")
        if kernel.engine_ok:
            st["modeval"].write_sum(kernel.modeval, atime=atime, trigger=trigger)
        st["modecmd"].write_sum(self.controller.cmd, atime=atime, trigger=trigger)
        dec = self.cfg.outputs.wfsim_decimation
        if dec and timer.frames % dec == 0:
            st["wfsim"].write_sum(kernel.slot.x, atime=atime, trigger=trigger)
        t_aux = _clock_ns(CLOCK_ISIO)
        if waiter.spin_ns:
            waiter.learn(frame)
        wt = frame.writetime_ns
        period = t_wake - self._last_wake if self._last_wake else 0
        self._last_wake = t_wake
        stages = (t_wake - wt, t_pre - t_wake, t_inf - t_pre, t_ctl - t_inf, t_post - t_ctl, t_aux - t_post,
                  t_post - wt, period)
        timer.record(*stages)
        attribution.camera(wt, frame.cnt0)
        t_end = _clock_ns(CLOCK_ISIO)
        attribution.frame_end(timer.frames, t_wake - wt, t_end - t_wake, frame.missed, t_wake)
        attribution.frame_start(t_end)  # for the next frame: off the frame -> DM path (the wait is voluntary)
        timing = st.get("timing")
        if timing is not None:  # this frame's stage times, for the recorder (off the latency path)
            timing.write_sum(stage_times_us(self.timing_us, stages), atime=atime, trigger=trigger)
        if kernel.tools:
            kernel.observe()  # the tracker's part of the frame, off the latency path
            if kernel.og_windows != self._og_published:
                self._publish_og(atime, trigger)
        if self.shadow is not None:
            self._run_shadow(self.shadow, frame, atime, trigger)
        kernel.end()
        self.error_streak = 0
        self.last_cnt0 = frame.cnt0
        if self._snapshot_request:
            self._snapshot_request = False
            self._frame_done.set()
        if t_aux >= self._next_health_ns:  # a few stat() calls, twice a second, after the frame's writes
            self._check_streams(t_aux)
        return True

    # ------------------------------------------------------------------ the operator's tools, after the DM
    def _publish_og(self, atime: int, trigger) -> None:
        """A tracker window ended: the gains on ``<loop>_og``, and an ``og_window`` event with the state."""
        kernel = self.kernel
        self._og_published = kernel.og_windows
        og = kernel.og
        if og is None:
            return
        gains = og.gains.astype(np.float32)
        s = self.io.streams.get("og")
        if s is not None:
            s.write_sum(gains, atime=atime, trigger=trigger)
        state = og.state()
        self.emit("event", kind="og_window", **{k: v for k, v in state.items() if k != "last_window"},
                  last_window=state["last_window"], optical_gains=gains)

    def _camera_period(self, frame) -> int:
        """The camera period (ns): the waiter's when it learns one, else a running mean of this loop's own."""
        wt, c = frame.writetime_ns, frame.cnt0
        last_wt, last_c = self._cam_last
        self._cam_last = (wt, c)
        if last_c and c > last_c and 0 < wt - last_wt < 1_000_000_000:
            dt = (wt - last_wt) // (c - last_c)
            p = self._cam_period_ns
            self._cam_period_ns = dt if not p else (p * 15 + dt) // 16
        return self.waiter.period_ns or self._cam_period_ns

    def _run_shadow(self, sh: ShadowEngine, frame, atime: int, trigger) -> None:
        """The shadow on this frame, unless its cost would pass the next frame's due time (skipped, counted)."""
        period = self._camera_period(frame)
        kernel = self.kernel
        if not kernel.engine_ok:
            return  # nothing to compare with
        t0 = _clock_ns(CLOCK_ISIO)
        if period and sh.would_miss(t0, frame.writetime_ns + period - self._shadow_margin_ns):
            sh.skipped += 1
            sh.cost_ns -= sh.cost_ns >> 10  # forget a slow run slowly: the shadow is tried again now and then
            return
        try:
            if self.raw_mode:
                in_place = frame.data is not self.raw
                zc = self.waiter.reader
                if in_place and not zc.intact(frame):
                    sh.overwritten += 1
                    return
                sh.preprocess(frame.data)
                if in_place and not zc.intact(frame):
                    sh.overwritten += 1
                    return
            else:
                sh.preprocess(kernel.slot.x)
            sh.reconstruct(kernel.modeval)
            sh.last_run_frame = self.timer.frames
            if self._step_watch is not None:  # a hand-over's first frame: its step against the engine left
                self._step_watch.counterfactual(self.m2c, self.controller.effective("gain_mult"), kernel.modeval,
                                                sh.modeval)
            out = self.io.streams.get("modeval_shadow")
            if out is not None:
                out.write_sum(sh.modeval, atime=atime, trigger=trigger)
        except LowFluxError:
            sh.skipped += 1
            return
        except (EngineError, StreamError, ValueError, FloatingPointError) as exc:
            self._shadow_errors += 1
            self._log_error(f"shadow engine {sh.label} failed: {type(exc).__name__}: {exc}")
            if self._shadow_errors >= 10:
                log.error("shadow engine %s failed 10 times in a row: stopped", sh.label)
                self.shadow = None
                self.emit("event", kind="shadow_stopped", engine=sh.label, reason=str(exc))
            return
        self._shadow_errors = 0
        sh.note_cost(_clock_ns(CLOCK_ISIO) - t0)

    def say_if_input_writer_is_gone(self) -> bool:
        """Log, once, when the input stream's writer is not running (stream files left by a stopped camera or
        simulator): the loop is up and will wait for frames, but nothing will send them until it restarts."""
        r = self.reader
        if r is None:
            return False
        try:
            alive, pid = r.stream.writer_alive(), r.stream.writer_pid()
        except StreamError:
            return False
        if alive or not pid:
            return False
        log.warning("input stream %r: its writer (PID %d) is not running; the loop waits for frames until the "
                    "camera or `rtc sim` writes it again", self.cfg.input.stream, pid)
        return True

    def _remind_no_frames(self) -> None:
        """While no frame comes, say so every INPUT_REMINDER_S, with whether the input's writer still runs."""
        now = time.monotonic()
        if self._no_frame_since == 0.0 or self.last_cnt0 != self._no_frame_cnt0:
            self._no_frame_since, self._no_frame_cnt0 = now, self.last_cnt0
            self._next_no_frame_note = now + health.INPUT_REMINDER_S
            return
        if now < self._next_no_frame_note:
            return
        self._next_no_frame_note = now + health.INPUT_REMINDER_S
        gone = ""
        try:
            s = self.reader.stream
            if not s.writer_alive():
                gone = f"; its writer (PID {s.writer_pid()}) is not running"
        except (StreamError, AttributeError):
            pass
        log.warning("no frame on input stream %r for %.0f s%s", self.cfg.input.stream, now - self._no_frame_since,
                    gone)

    def _preprocess_in_place(self, frame):
        """Preprocess the camera frame where it lies; on an overwrite during the read, the newer frame once
        more, then a consistent copy. Returns the frame used (its ``cnt0``, times and trigger go with the
        outputs); raises ``LowFluxError`` for a frame without flux."""
        kernel, zc = self.kernel, self.waiter.reader
        for attempt in range(3):
            try:
                kernel.preprocess(frame.data)
            except LowFluxError:
                if attempt == 2 or zc.intact(frame):
                    raise
            else:
                if attempt == 2 or zc.intact(frame):
                    return frame
            frame = zc.retake() if attempt == 0 else zc.copy(self.raw)
        return frame  # not reached

    # ------------------------------------------------------------------ running
    def run(self, stop: threading.Event | None = None, max_frames: int | None = None,
            on_boundary: Callable[[], None] | None = None) -> None:
        """Step until ``stop`` is set, :meth:`request_stop` was called or ``max_frames`` were processed.

        ``on_boundary`` (e.g. the systemd watchdog) is called after every step, frame or not.
        """
        if self.io is None:
            self.open_streams()
        self._stop_event = stop
        self.state = "ACTIVE"
        if self.cfg.controller.loop_on_at_start:
            self.controller.loop_on()
        n0 = self.timer.frames
        self.timer.attribution.frame_start(_clock_ns(CLOCK_ISIO))  # in the loop thread: counters are per thread
        try:
            while not self.stop_requested and not (stop is not None and stop.is_set()):
                try:
                    self.step()
                except InterruptedError:
                    continue  # a signal during the wait: the stop flag is checked next
                except (StreamError, EngineError, ValueError, FloatingPointError) as exc:
                    self._frame_failed(exc)  # the one broad catch, at the frame boundary: carry on
                if on_boundary is not None:
                    on_boundary()
                if max_frames is not None and self.timer.frames - n0 >= max_frames:
                    break
        except BaseException:
            self.state = "CRASHED"
            raise
        self.state = "STOPPED"
        self._apply_pending(idle=True)

    def shutdown(self) -> None:
        """End cleanly: DM loop channel to flat (or hold), post it, close every stream (write flags stay 0), give
        the writer locks up (a daemon taking over waits for exactly this)."""
        if self.dm is not None:
            self.controller.loop_off()
            if self.cfg.dm.on_exit == "flat":
                self.controller.zero()
                self.kernel.channels.zero_loop()
            try:
                self.dm.post_all()
                self.streams["modecmd"].write(self.controller.cmd)
            except StreamError as exc:
                log.error("DM post at exit failed: %s", exc)
            log.info("DM %s at exit (dm.on_exit = %s)", "flat" if self.cfg.dm.on_exit == "flat" else "held",
                     self.cfg.dm.on_exit)
        if self.io is not None:
            self.io.close()
            self.io = None
        self.state = "STOPPED"
