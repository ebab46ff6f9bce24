"""The hot loop of one AO control loop: WFS frame -> preprocess -> engine -> modal filter -> DM, every frame timed.

Chain: ``camwfs`` (raw (2P,2P), or (4,P,P) preprocessed upstream) -> :class:`~rtc.daemon.waiter.FrameWaiter`
-> :class:`engines.Preprocessor` -> engine -> ``<loop>_modeval`` -> :class:`~rtc.daemon.controller.
ModalController` -> M2C -> ``dm00disp01`` -> channel sum -> ``dm00disp`` (posted once per processed frame, loop
open or closed, so a lockstep simulator can wait on it) -> ``<loop>_modecmd``. Every output carries the input's
``atime`` and trigger. The streams themselves (opening, re-created or truncated files, a lost input) are
:class:`~rtc.daemon.loopstreams.LoopStreams`.

Threading: :meth:`RtcLoop.run` runs in one thread (the daemon's main thread). Other threads never touch the
loop's buffers: they use the loop API below, whose requests run in the loop thread at the next frame boundary,
or within :data:`~rtc.daemon.waiter.REQUEST_SLICE_S` when no frame comes, and hand a prepared engine over
through one reference, swapped at a frame boundary. Everything the per-frame path touches is preallocated.

Three implementations of the frame, chosen by ``realtime.hotpath`` (or ``RtcLoop(cfg, hotpath=...)``), with the
same outputs: ``"trimmed"`` (:func:`rtc.daemon.hotpath.step_trimmed`, the default), ``"reference"``
(:meth:`RtcLoop._step_reference`, the plain one: the baseline of ``rtc bench hotpath`` / ``rtc bench loop
--hotpaths`` and of the equality tests) and ``"folded"``. Trimmed: the camera frame is used in place in the
stream's mapping and checked for an overwrite after use (taken once more, then copied), the preprocessing writes straight into the engine's input buffer (ONNX Runtime's bound input),
the NaN test of a closed loop is folded into the controller's clip test (ping-pong integrator buffers), and the
DM sum is computed once and stored straight into the DM stream; ``tests/rtc/daemon/test_hotpath.py`` checks
modeval, modecmd and the DM command bit for bit against the reference. ``"folded"`` adds, for a linear engine,
the preprocessing folded into the control matrix (:class:`engines.linear_engine.FoldedLinear`: equal to
float32 round-off, not bitwise; the ``wfsim`` frames still come from the preprocessor). Decision: the DM
saturation check stays before the DM post in every variant: after it, a trip would reach the DM one frame
later, to save three small ufuncs (its sum is shared with the post, so it costs little before). The trimmed
path was opt-in while one end-to-end run of the shipped CNN loop had not converged with it; that was not seen
again in 18 runs of the six shipped configs on ``rtc sim`` after the divergence interlock's false trip was fixed,
nor in the full test suite run with it as the default.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
import types
from pathlib import Path
from typing import Callable

import numpy as np

from engines import EngineError, LowFluxError
from rtc.daemon.config import LoopConfig, resolve_path
from rtc.daemon.controller import ModalController
from rtc.daemon.dmcomb import load_m2c
from rtc.daemon.fastpath import ZeroCopyReader, clock_ns, sq_norm, stage_times_us
from rtc.daemon.fluxswitch import FluxSwitch
from rtc.daemon.hotpath import step_trimmed
from rtc.daemon.loop_api import LoopApi
from rtc.daemon.loopstreams import HEALTH_PERIOD_S, LoopStreams
from rtc.daemon.model_check import LoopModelSpec, ModelCheckError, check_model
from rtc.daemon.modelio import build_preprocessor, open_engine
from rtc.daemon.params import daemon_params
from rtc.daemon.safety import SafetyMonitor
from rtc.daemon.timing import STAGES, LoopTimer
from rtc.daemon.waiter import REQUEST_SLICE_S, FrameWaiter, RequestsPending
from rtc.errors import DaemonConfigError
from streams import CLOCK_ISIO, StreamError

__all__ = ["RtcLoop", "LOOP_STATES", "HOTPATHS", "build_preprocessor", "open_engine"]

log = logging.getLogger(__name__)

LOOP_STATES = ("INIT", "ACTIVE", "STOPPED", "CRASHED")
"""INIT (built, not running), ACTIVE (:meth:`RtcLoop.run` stepping), STOPPED (run returned), CRASHED (run raised)."""

HOTPATHS = ("reference", "trimmed", "folded")
"""Implementations of the frame (see the module docstring)."""

INPUT_REMINDER_S = 60.0
"""While the input stream is lost, a reminder is logged this often (one line; the loss itself is logged once)."""


class RtcLoop(LoopApi):
    """One loop: streams, engine, preprocessor, controller, safety and timing, stepped frame by frame.

    Parameters
    ----------
    cfg : LoopConfig
        The validated configuration.
    engine : Engine, optional
        Use this engine instead of loading ``cfg.engine.path`` (tests, benchmark; not model-checked).
    m2c : ndarray, optional
        Use this modes-to-command matrix instead of loading ``cfg.dm.m2c``.
    hotpath : str, optional
        One of :data:`HOTPATHS` (module docstring); default: the config's ``realtime.hotpath``.

    The loop API (what other threads may ask and read) is :class:`~rtc.daemon.loop_api.LoopApi`.

    Read-only attributes: ``cfg``, ``state`` (:data:`LOOP_STATES`), ``engine``, ``engine_label``, ``n_modes``,
    ``n_act``, ``input_shape``, ``params``, ``telemetry_hz``, ``errors``, ``last_trip``, ``last_cnt0``,
    ``timer``, ``controller``, ``safety``, ``pre``, ``modeval``, ``streams``, ``reader``, ``m2c``.
    """

    def __init__(self, cfg: LoopConfig, engine=None, m2c: np.ndarray | None = None,
                 hotpath: str | None = None) -> None:
        hotpath = cfg.realtime.hotpath if hotpath is None else hotpath
        if hotpath not in HOTPATHS:
            raise DaemonConfigError(f"hotpath: {hotpath!r} is not one of {', '.join(HOTPATHS)}")
        self.hotpath = hotpath
        self.step = self._step_reference if hotpath == "reference" else types.MethodType(step_trimmed, self)
        self._bound = (None, None, None, None)  # (engine, preprocessor, input buffer, folded linear)
        self.cfg = cfg
        self.state = "INIT"
        given = engine is not None
        self.engine = engine if given else self._load_engine(cfg.engine.path)
        self.n_modes = int(self.engine.n_modes)
        self.input_shape = tuple(self.engine.input_shape)
        basis = getattr(self.engine.metadata, "basis_id", "") or None
        self.m2c = m2c if m2c is not None else load_m2c(resolve_path(cfg, cfg.dm.m2c), n_modes=self.n_modes,
                                                        basis_id=basis)
        if self.m2c.shape[1] != self.n_modes:
            raise DaemonConfigError(f"M2C has {self.m2c.shape[1]} modes, the engine outputs {self.n_modes}")
        self.n_act = int(round(np.sqrt(self.m2c.shape[0])))
        sensor = cfg.input.sensor or getattr(self.engine.metadata, "sensor", "")
        self.model_spec = LoopModelSpec(self.input_shape, self.n_modes, basis or "", sensor)
        self.raw_mode = cfg.input.kind == "raw"
        self.overrides: dict = {}  # dark/reference/image_norm/flux_min set at run time
        self.pre = build_preprocessor(cfg, self.engine, self.overrides) if self.raw_mode else None
        if not given:
            self._check_model(self.engine, f"engine.path {cfg.engine.path!r}")
        raw_shape = tuple(self.pre.params.frame_shape) if self.pre is not None else None
        self.params = daemon_params(self.n_modes, raw_shape)
        c = cfg.controller
        self.controller = ModalController(self.n_modes, c.gain, c.leak, c.mult, c.limit_nm)
        if c.factors:
            self._load_factors(resolve_path(cfg, c.factors))
        self.safety = SafetyMonitor(cfg.safety, self.n_modes)
        self.timer = LoopTimer(cfg.control.stats_ring, int(cfg.safety.overrun_us * 1e3))
        self.telemetry_hz = cfg.control.telemetry_hz
        self.x = np.zeros(self.input_shape, np.float32)  # engine input (preprocessed frame)
        self.modeval = np.zeros(self.n_modes, np.float32)
        self.raw: np.ndarray | None = None
        self.timing_us = np.zeros(len(STAGES), np.float32)  # the <loop>_timing frame
        # (topic, payload) for the telemetry socket: parameter changes and loop events; appended from any
        # thread (deque appends are atomic), drained by the control server
        self.events: collections.deque = collections.deque(maxlen=4096)
        # wait_frame_boundary(): the control thread asks for the next frame boundary and the loop sets
        # _frame_done after that frame's outputs, so the control work runs while the loop waits for its next
        # frame instead of stalling it mid-frame (snapshots at random times cost missed frames at 2 kHz)
        self._snapshot_request = False
        self._frame_done = threading.Event()
        self.fallback = None  # (engine, preprocessor, label), loaded, checked and warm before the loop starts
        if cfg.safety.fallback_engine:
            fb = self._load_engine(cfg.safety.fallback_engine)
            self._check_model(fb, f"safety.fallback_engine {cfg.safety.fallback_engine!r}")
            fb_pre = build_preprocessor(cfg, fb, self.overrides) if self.raw_mode else None
            self.fallback = (fb, fb_pre, f"fallback {cfg.safety.fallback_engine}")
        self._pending: collections.deque = collections.deque()
        self._next_engine = None  # (engine, preprocessor, label): the one atomic hand-over reference
        self.engine_label = str(cfg.engine.path) or "given"
        self.flux_switch: FluxSwitch | None = None
        self._pair = None  # ((bright engine, None, label), (faint engine, None, label)): one preprocessor for both
        if cfg.engine.faint_path:
            self._load_faint_pair()
        self.last_trip: str = ""
        self.last_cnt0 = -1
        self.stop_requested = False
        self.errors = 0
        self._error_log: dict[str, float] = {}  # frame-error message -> last time it was logged in full
        self._last_wake = 0
        self._dm_dirty = False  # loop channel changed outside a frame: post it (and the sum) when idle
        self._div_on = self.safety.divergence_frames > 0
        self._next_health_ns = 0
        self.input_lost = ""  # why the input stream is unusable ('' when it is fine)
        self._input_next_try = 0.0
        self._input_next_reminder = 0.0
        self._missed_base = 0  # frames missed by the readers before the current one (input reopened)
        self.io: LoopStreams | None = None
        self.waiter: FrameWaiter | None = None
        self._stop_event: threading.Event | None = None  # run()'s stop argument

    # ------------------------------------------------------------------ setup
    def _load_engine(self, path: str):
        if not path:
            raise DaemonConfigError("engine.path: required (an .onnx CNN or a .npz linear reconstructor)")
        return open_engine(self.cfg, path)

    def _load_faint_pair(self) -> None:
        cfg = self.cfg
        label = f"engine.faint_path {cfg.engine.faint_path!r}"
        faint = self._load_engine(cfg.engine.faint_path)
        self._check_model(faint, label)
        mine, theirs = (getattr(e.metadata, "preprocess", None) for e in (self.engine, faint))
        if self.raw_mode and (mine is None or theirs is None or mine.to_dict() != theirs.to_dict()):
            # one preprocessor serves both: a switch changes the engine only, and run-time overrides hold
            raise DaemonConfigError(f"{label}: its preprocessing (reference, image_norm, crops, border) differs "
                                    f"from engine.path's; a bright/faint pair must share it")
        self.flux_switch = FluxSwitch(cfg.engine.faint_below_flux, cfg.engine.faint_hysteresis)
        self._pair = ((self.engine, None, self.engine_label), (faint, None, f"faint {cfg.engine.faint_path}"))

    def _check_flux(self) -> None:
        """Bright/faint switch on the mean flux since the last look (loop thread, after a frame's writes)."""
        pre = self.pre
        if pre is None:
            return
        flux_sum, frames = pre.flux_sum, pre.flux_frames
        pre.flux_sum, pre.flux_frames = 0.0, 0
        bright, faint = self._pair
        if self.engine is not bright[0] and self.engine is not faint[0]:
            return  # a swap or the fallback took over: the pair stands down
        if self._next_engine is not None:
            return  # a swap is pending: it wins
        go_faint = self.flux_switch.decide(flux_sum, frames)
        if go_faint is None:
            return
        nxt = faint if go_faint else bright
        if self.engine is not nxt[0]:
            log.info("mean flux %.4g per frame %s %.4g: switching to %s", self.flux_switch.mean_flux,
                     "below" if go_faint else "above",
                     self.flux_switch.below if go_faint else self.flux_switch.above, nxt[2])
            self.emit("event", kind="flux_switch", engine=nxt[2], mean_flux=self.flux_switch.mean_flux)
            self._next_engine = nxt

    def _check_model(self, engine, label: str) -> dict:
        try:
            return check_model(engine, self.model_spec, label=label, atol=self.cfg.engine.swap_atol)
        except ModelCheckError as exc:
            raise DaemonConfigError(str(exc)) from None

    def _load_factors(self, path: Path) -> None:
        try:
            with np.load(path) as z:
                for name in ModalController.ARRAYS:
                    if name in z:
                        self.controller.set(name, self.params.validate(name, z[name]))
        except OSError as exc:
            raise DaemonConfigError(f"controller.factors: cannot read {path} ({exc})") from None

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
        """The :class:`~rtc.daemon.dmcomb.DmCombiner` (None before :meth:`open_streams`)."""
        return self.io.dm if self.io is not None else None

    def open_streams(self) -> None:
        """Open the input stream (waiting up to ``input.open_timeout_s``) and create/reuse every output."""
        expected = tuple(self.pre.params.frame_shape) if self.raw_mode else self.input_shape
        io = LoopStreams(self.cfg, self.n_modes, self.input_shape, expected, self.n_act)
        try:
            io.open()
        except BaseException:
            io.close()
            raise
        self.io = io
        r = io.reader
        self.raw = np.zeros(r.shape, r.dtype) if self.raw_mode else None
        self.waiter = FrameWaiter(self._wrap(r), self.cfg.input.spin_us, self.cfg.input.trigger_timeout_s,
                                  self._has_requests)

    def _wrap(self, reader):
        """The reader the waiter uses: zero-copy on the trimmed path of a raw input, else the reader itself."""
        return ZeroCopyReader(reader) if self.raw_mode and self.hotpath != "reference" else reader

    # ------------------------------------------------------------------ requests, in the loop thread
    def _apply_pending(self, idle: bool = False) -> None:
        """Run the queued requests; ``idle`` (no frame in flight): post the DM now if a request changed it."""
        nxt = self._next_engine
        if nxt is not None:
            self._next_engine = None
            self.engine, pre, self.engine_label = nxt
            if pre is not None:
                self.pre = pre
            log.info("engine switched to %s at frame %d", self.engine_label, self.timer.frames)
            self.emit("event", kind="swap", engine=self.engine_label)
        while self._pending:
            fn, done = self._pending.popleft()
            try:
                fn()
            except Exception:  # a bad request must never end the loop; it is logged with its traceback
                log.exception("control request failed in the loop thread")
            done.set()
        if idle and self._dm_dirty:
            self._post_idle()

    def _post_idle(self) -> None:
        """Post the DM sum, the loop channel and the modal command now (no frame is coming to carry them)."""
        self._dm_dirty = False
        dm = self.dm
        if dm is None:
            return
        try:
            dm.post_all()
            self.streams["modecmd"].write(self.controller.cmd)
        except StreamError as exc:
            self._log_error(f"DM post outside a frame failed: {exc}")

    # ------------------------------------------------------------------ the frame
    def open_loop(self, reason: str) -> None:
        """Open the loop for a safety reason (logged), zeroing or holding the loop channel as configured.

        A zeroed channel reaches the DM with the frame being processed, or at once when there is none (the
        timeout and error paths post it).
        """
        self.controller.loop_off()
        self.safety.reset_divergence()
        self.last_trip = reason
        self.safety.record(self.timer.frames, reason)
        self.emit("event", kind="trip", reason=reason)
        if self.cfg.safety.on_trip == "zero":
            self.controller.zero()
            if self.dm is not None:
                self.dm.zero_loop()
                self._dm_dirty = True

    def _use_fallback(self, reason: str) -> None:
        if self.fallback is None or self.engine is self.fallback[0]:
            return
        log.warning("switching to the fallback engine %s (%s)", self.fallback[2], reason)
        self.emit("event", kind="fallback", engine=self.fallback[2], reason=reason)
        self.engine, pre, self.engine_label = self.fallback
        if pre is not None:
            self.pre = pre

    def step(self) -> bool:  # replaced per instance by _step_reference or hotpath.step_trimmed
        """Wait for one frame (trigger timeout) and process it; returns False when no frame was processed."""
        return self._step_reference()

    def _step_reference(self) -> bool:
        """Wait for one frame (trigger timeout) and process it; returns False when no frame was processed.

        Requests submitted meanwhile are applied between the wake and the processing, so they take effect on
        the very next frame (or within ``REQUEST_SLICE_S`` when no frame comes).
        """
        if self.input_lost:
            return self._wait_for_input()
        cfg = self.cfg
        try:
            frame = self.waiter.wait(self.raw if self.raw_mode else self.x)
        except TimeoutError:
            self.timer.timeouts += 1
            if self.controller.closed:
                reason = self.safety.check_timeout(cfg.input.trigger_timeout_s)
                if reason:
                    self.open_loop(reason)
            self._apply_pending(idle=True)  # after the check: a loop closed during this wait gets a full timeout
            self._idle_health()
            return False
        except RequestsPending:
            self._apply_pending(idle=True)
            return False
        except StreamError as exc:  # the input broke: writer died mid-write, truncated, re-created unlike itself
            self._lose_input(str(exc))
            return False
        t_wake = clock_ns(CLOCK_ISIO)
        if self._pending or self._next_engine is not None:
            self._apply_pending()
        r = self.waiter.reader
        io = self.io
        dm, st = io.dm, io.streams
        self.timer.missed_frames = self._missed_base + r.missed_frames
        ctl = self.controller
        engine_ok = True
        if self.raw_mode:
            try:
                self.pre.run(self.raw, self.x)
            except LowFluxError as exc:
                engine_ok = False
                if ctl.closed:
                    reason = self.safety.check_low_flux(exc.flux)
                    if reason:
                        self.open_loop(reason)
        t_pre = clock_ns(CLOCK_ISIO)
        if engine_ok:
            self.engine.run(self.x, out=self.modeval)
        t_inf = clock_ns(CLOCK_ISIO)
        if engine_ok:
            reason = self.safety.check_output(sq_norm(self.modeval))
            if reason is not None:
                engine_ok = False  # never integrate NaN, nor write it to a stream
                if ctl.closed:
                    self.open_loop(reason)
                self._use_fallback(reason)
            elif ctl.update(self.modeval):
                dm.set_loop_command(self.m2c, ctl.cmd)
                n_sat = dm.saturated(cfg.dm.stroke_um)
                reason = self.safety.check_limits(ctl.last_clipped, n_sat, self.timer.over_budget_streak)
                if reason is None and self._div_on:
                    reason = self.safety.check_divergence(ctl.cmd)
                if reason is not None:
                    self.open_loop(reason)
        t_ctl = clock_ns(CLOCK_ISIO)
        trigger = (r.stream.inode, frame.cnt0, r.sem_index, t_wake)
        dm.post(frame.atime_ns, trigger)
        t_post = clock_ns(CLOCK_ISIO)
        self._dm_dirty = False  # this frame's posts carry any zeroing
        # secondary outputs after the DM: they are not on the frame -> DM latency path
        dm.post_loop_channel(frame.atime_ns, trigger)
        if engine_ok:
            st["modeval"].write(self.modeval, atime=frame.atime_ns, trigger=trigger)
        st["modecmd"].write(ctl.cmd, atime=frame.atime_ns, trigger=trigger)
        dec = cfg.outputs.wfsim_decimation
        if dec and self.timer.frames % dec == 0:
            st["wfsim"].write(self.x, atime=frame.atime_ns, trigger=trigger)
        t_aux = clock_ns(CLOCK_ISIO)
        if self.waiter.spin_ns:
            self.waiter.learn(frame)
        wt = frame.writetime_ns
        period = t_wake - self._last_wake if self._last_wake else 0
        self._last_wake = t_wake
        stages = (t_wake - wt, t_pre - t_wake, t_inf - t_pre, t_ctl - t_inf, t_post - t_ctl, t_aux - t_post,
                  t_post - wt, period)
        self.timer.record(*stages)
        timing = st.get("timing")
        if timing is not None:  # this frame's stage times, for the recorder (off the latency path)
            timing.write(stage_times_us(self.timing_us, stages), atime=frame.atime_ns, trigger=trigger)
        self.last_cnt0 = frame.cnt0
        if self._snapshot_request:
            self._snapshot_request = False
            self._frame_done.set()
        if t_aux >= self._next_health_ns:  # a few stat() calls, twice a second, after the frame's writes
            self._check_streams(t_aux)
        return True

    # ------------------------------------------------------------------ streams: health, a lost input
    def _check_streams(self, now: int) -> None:
        self._next_health_ns = now + int(HEALTH_PERIOD_S * 1e9)
        if self.flux_switch is not None:
            self._check_flux()
        if self.io.check_outputs():
            self.emit("event", kind="streams_reopened")

    def _idle_health(self) -> None:
        now = clock_ns(CLOCK_ISIO)
        if now >= self._next_health_ns:
            self._check_streams(now)

    def _lose_input(self, why: str) -> None:
        """The input stream is unusable: open the loop (DM per ``on_trip``, posted now), wait for it to return."""
        self.input_lost = why
        log.error("input stream %r lost: %s; the loop opens and waits for the stream to come back",
                  self.cfg.input.stream, why)
        self.emit("event", kind="input_lost", reason=why)
        self.io.drop_input()
        if self.controller.closed:
            self.open_loop(f"input stream lost: {why}")
        self._apply_pending()
        self._post_idle()  # the zeroed channel (on_trip = "zero") reaches the DM now
        self.errors += 1
        now = time.monotonic()
        self._input_next_try = now + HEALTH_PERIOD_S
        self._input_next_reminder = now + INPUT_REMINDER_S

    def _wait_for_input(self) -> bool:
        """One idle slice while the input is lost: requests, a reopen attempt at a low rate, a rare reminder."""
        time.sleep(REQUEST_SLICE_S)
        self._apply_pending(idle=True)
        self._idle_health()
        now = time.monotonic()
        if now < self._input_next_try:
            return False
        self._input_next_try = now + HEALTH_PERIOD_S
        why = self.io.reopen_input()
        if not why:
            r = self.io.reader
            if self.raw_mode and (self.raw.shape, self.raw.dtype) != (r.shape, r.dtype):
                self.raw = np.zeros(r.shape, r.dtype)
            self._missed_base = self.timer.missed_frames
            self.waiter.reader = self._wrap(r)
            self.waiter.forget()
            log.warning("input stream %r is back (inode %d); the loop stays open until `rtc ctl loop on`",
                        self.cfg.input.stream, r.stream.inode)
            self.emit("event", kind="input_back")
            self.input_lost = ""
        elif now >= self._input_next_reminder:
            self._input_next_reminder = now + INPUT_REMINDER_S
            log.warning("input stream %r still lost: %s", self.cfg.input.stream, why)
        return False

    # ------------------------------------------------------------------ running
    def _log_error(self, text: str, exc: BaseException | None = None) -> None:
        """Log a frame error: in full the first time, then one line at most every INPUT_REMINDER_S per message."""
        now = time.monotonic()
        last = self._error_log.get(text)
        if last is None:
            log.error("%s", text, exc_info=exc)
        elif now - last >= INPUT_REMINDER_S:
            log.error("%s (again)", text)
        else:
            return
        if len(self._error_log) > 100:
            self._error_log.clear()
        self._error_log[text] = now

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
        try:
            while not self.stop_requested and not (stop is not None and stop.is_set()):
                try:
                    self.step()
                except InterruptedError:
                    continue  # a signal during the wait: the stop flag is checked next
                except (StreamError, EngineError, ValueError, FloatingPointError) as exc:
                    # the one broad catch, at the frame boundary: log, open the loop, carry on
                    self._log_error(f"frame failed: {type(exc).__name__}: {exc}", exc)
                    if self.controller.closed:
                        self.open_loop(f"frame error: {type(exc).__name__}: {exc}")
                    # the once-per-frame post a lockstep simulator waits on, and the zeroed loop channel
                    self._post_idle()
                    self.errors += 1  # last: whoever waits for the count sees the trip and the posts done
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
        """End cleanly: DM loop channel to flat (or hold), post it, close every stream (write flags stay 0)."""
        if self.dm is not None:
            self.controller.loop_off()
            if self.cfg.dm.on_exit == "flat":
                self.controller.zero()
                self.dm.zero_loop()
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
