"""The hot loop of one AO control loop: WFS frame -> preprocess -> engine -> modal filter -> DM, every frame timed.

Chain: ``camwfs`` (raw (2P,2P), or (4,P,P) preprocessed upstream) -> :class:`engines.Preprocessor` ->
engine -> ``<loop>_modeval`` -> :class:`~rtc.daemon.controller.ModalController` -> M2C -> ``dm00disp01`` ->
channel sum -> ``dm00disp`` (posted once per processed frame, loop open or closed, so a lockstep simulator can
wait on it) -> ``<loop>_modecmd``. Every output carries the input's ``atime`` and trigger.

Threading: :meth:`RtcLoop.run` runs in one thread (the daemon's main thread). Other threads never touch the
loop's buffers: they :meth:`RtcLoop.submit` closures that the loop runs at the next frame boundary (or at the
next trigger timeout when no frame comes), and hand a prepared engine over through one reference
(``_next_engine``), swapped at a frame boundary. Everything the per-frame path touches is preallocated.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np

from engines import EngineError, LowFluxError, Preprocessor, load_engine
from rtc.daemon.config import LoopConfig, resolve_path
from rtc.daemon.controller import ModalController
from rtc.daemon.dmcomb import DmCombiner, load_m2c
from rtc.daemon.params import daemon_params
from rtc.daemon.safety import SafetyMonitor
from rtc.daemon.timing import STAGES, LoopTimer
from rtc.errors import DaemonConfigError
from streams import CLOCK_ISIO, Stream, StreamError, StreamNotFoundError, now_ns

__all__ = ["RtcLoop", "LOOP_STATES", "build_preprocessor", "open_engine"]

log = logging.getLogger(__name__)

LOOP_STATES = ("INIT", "ACTIVE", "PAUSED", "STOPPED", "ERROR", "CRASHED")

_clock_ns = time.clock_gettime_ns  # now_ns() without its Python frame: six stamps per frame


def open_engine(cfg: LoopConfig, path: str | Path):
    """Load the engine file ``path`` with the config's provider, precision and thread count."""
    e = cfg.engine
    options = {"threads": e.threads or None, "warmup": e.warmup_runs}
    return load_engine(resolve_path(cfg, str(path)), provider=e.provider, precision=e.precision, **options)


def build_preprocessor(cfg: LoopConfig, engine, overrides: dict) -> Preprocessor:
    """Preprocessor from the engine metadata, with config and run-time overrides (dark, reference, norm).

    Raises
    ------
    DaemonConfigError
        The engine carries no preprocessing constants and the config gives no reference.
    """
    prm = engine.metadata.preprocess
    changes = {}
    for key in ("dark", "reference"):
        path = getattr(cfg.preprocess, key)
        if key in overrides:
            changes[key] = overrides[key]
        elif path:
            try:
                changes[key] = np.load(resolve_path(cfg, path)).astype(np.float32)
            except (OSError, ValueError) as exc:
                raise DaemonConfigError(f"preprocess.{key}: cannot read {path!r} ({exc}); give a .npy of the "
                                        "raw frame shape") from None
    if "image_norm" in overrides:
        changes["image_norm"] = overrides["image_norm"]
    elif cfg.preprocess.image_norm is not None:
        changes["image_norm"] = cfg.preprocess.image_norm
    if cfg.safety.flux_min > 0 or "flux_min" in overrides:
        floor = overrides.get("flux_min", cfg.safety.flux_min)
        changes["min_flux"] = max(prm.min_flux if prm is not None else 0.0, floor)
    if prm is None:
        raise DaemonConfigError(f"engine {cfg.engine.path!r} has no preprocessing constants in its metadata; "
                                "set input.kind = 'preprocessed' or re-export the model with them")
    return Preprocessor(prm.replace(**changes) if changes else prm)


class RtcLoop:
    """One loop: streams, engine, preprocessor, controller, safety and timing, stepped frame by frame.

    Parameters
    ----------
    cfg : LoopConfig
        The validated configuration.
    engine : Engine, optional
        Use this engine instead of loading ``cfg.engine.path`` (tests, benchmark).
    m2c : ndarray, optional
        Use this modes-to-command matrix instead of loading ``cfg.dm.m2c``.
    """

    def __init__(self, cfg: LoopConfig, engine=None, m2c: np.ndarray | None = None) -> None:
        self.cfg = cfg
        self.state = "INIT"
        self.engine = engine if engine is not None else self._load_engine(cfg.engine.path)
        self.n_modes = int(self.engine.n_modes)
        self.input_shape = tuple(self.engine.input_shape)
        basis = getattr(self.engine.metadata, "basis_id", "") or None
        self.m2c = m2c if m2c is not None else load_m2c(resolve_path(cfg, cfg.dm.m2c), n_modes=self.n_modes,
                                                        basis_id=basis)
        if self.m2c.shape[1] != self.n_modes:
            raise DaemonConfigError(f"M2C has {self.m2c.shape[1]} modes, the engine outputs {self.n_modes}")
        self.n_act = int(round(np.sqrt(self.m2c.shape[0])))
        self.raw_mode = cfg.input.kind == "raw"
        self.overrides: dict = {}  # dark/reference/image_norm/flux_min set at run time
        self.pre = build_preprocessor(cfg, self.engine, self.overrides) if self.raw_mode else None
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
        # The control thread's telemetry snapshot needs the GIL for ~0.1 ms: it asks for the next frame
        # boundary (snapshot_request) and the loop sets frame_done after that frame's outputs, so the work runs
        # while the loop waits for its next frame instead of stalling it mid-frame (measured: at 2 kHz with
        # the CNN, snapshots at random times cost ~one missed frame each).
        self.snapshot_request = False
        self.frame_done = threading.Event()
        self.fallback = None  # (engine, preprocessor, label), loaded and warm before the loop starts
        if cfg.safety.fallback_engine:
            fb = self._load_engine(cfg.safety.fallback_engine)
            if (fb.n_modes, tuple(fb.input_shape)) != (self.n_modes, self.input_shape):
                raise DaemonConfigError(f"safety.fallback_engine: {fb.n_modes} modes / input {fb.input_shape} "
                                        f"differ from the engine's {self.n_modes} / {self.input_shape}")
            fb_pre = build_preprocessor(cfg, fb, self.overrides) if self.raw_mode else None
            self.fallback = (fb, fb_pre, f"fallback {cfg.safety.fallback_engine}")
        self._pending: collections.deque = collections.deque()
        self._next_engine = None  # (engine, preprocessor, label): the one atomic hand-over reference
        self.engine_label = str(cfg.engine.path) or "given"
        self.last_trip: str = ""
        self.last_cnt0 = -1
        self.stop_requested = False
        self.errors = 0
        self._last_wake = 0
        self._spin_ns = int(cfg.input.spin_us * 1e3)
        self._period_ns = 0  # running estimate of the input frame period (spin wait)
        self._last_writetime = 0
        self._last_grid_cnt0 = 0
        self._grid_ns = 0  # predicted write time of the last frame on the camera's schedule
        self.streams: dict[str, Stream] = {}
        self.reader = None
        self.dm: DmCombiner | None = None

    # ------------------------------------------------------------------ setup
    def _load_engine(self, path: str):
        if not path:
            raise DaemonConfigError("engine.path: required (an .onnx CNN or a .npz linear reconstructor)")
        return open_engine(self.cfg, path)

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

    def open_streams(self) -> None:
        """Open the input stream (waiting up to ``input.open_timeout_s``) and create/reuse every output."""
        cfg = self.cfg
        try:
            src = Stream.open(cfg.input.stream, timeout=cfg.input.open_timeout_s)
        except StreamNotFoundError as exc:
            raise DaemonConfigError(f"input.stream: {exc}") from None
        expected = tuple(self.pre.params.frame_shape) if self.raw_mode else self.input_shape
        if tuple(src.shape) != expected:
            raise DaemonConfigError(f"input.stream {cfg.input.stream!r} has shape {src.shape}, the "
                                    f"{'engine preprocessing' if self.raw_mode else 'engine input'} needs "
                                    f"{expected} (input.kind = {cfg.input.kind!r})")
        self.streams["input"] = src
        if not self.raw_mode and src.dtype != np.float32:
            raise DaemonConfigError(f"input.stream {cfg.input.stream!r} is {src.dtype}; preprocessed input "
                                    "must be float32")
        self.raw = np.zeros(src.shape, src.dtype) if self.raw_mode else None
        mk = self._create
        self.streams["modeval"] = mk(self.name(cfg.outputs.modeval), (self.n_modes,))
        self.streams["modecmd"] = mk(self.name(cfg.outputs.modecmd), (self.n_modes,))
        if cfg.outputs.wfsim_decimation:
            self.streams["wfsim"] = mk(self.name(cfg.outputs.wfsim), self.input_shape)
        if cfg.outputs.timing:
            self.streams["timing"] = mk(self.name(cfg.outputs.timing), (len(STAGES),))
        shape = (self.n_act, self.n_act)
        chans = []
        for k in range(cfg.dm.n_channels):
            name = f"{cfg.dm.prefix}{k:02d}"
            chans.append(mk(name, shape) if k == cfg.dm.loop_channel else self._open_or_create(name, shape))
        self.streams.update({f"dm{k:02d}": s for k, s in enumerate(chans)})
        # the combined stream is what the DM driver reads: if the driver (or the simulator) made it, open it
        self.streams["dm"] = self._open_or_create(cfg.dm.prefix, shape)
        loop_ch = chans[cfg.dm.loop_channel]
        others = [s for k, s in enumerate(chans) if k != cfg.dm.loop_channel]
        self.dm = DmCombiner(loop_ch, others, self.streams["dm"])
        self.dm.loop_cmd[...] = loop_ch.array  # "hold" continuity across a daemon restart
        if not np.all(np.isfinite(self.dm.loop_cmd)):
            self.dm.zero_loop()
        self.reader = src.reader()

    def _open_or_create(self, name: str, shape: tuple) -> Stream:
        # operators' channels (flat, offsets) and the DM driver's combined stream: never replace a valid one
        # (that would lose the flat, or orphan the driver's reader)
        try:
            s = Stream.open(name)
        except StreamError:
            return self._create(name, shape)
        if tuple(s.shape) != shape or s.dtype != np.float32:
            s.close()
            raise DaemonConfigError(f"DM channel {name!r} exists with shape {s.shape} {s.dtype}, the M2C needs "
                                    f"{shape} float32; remove it (rtc streams rm {name}) or fix dm.m2c")
        return s

    def _create(self, name: str, shape: tuple) -> Stream:
        # reuse: readers of a stream we re-create after a restart stay attached (same inode)
        return Stream.create(name, shape, np.float32, nb_sem=self.cfg.outputs.nb_sem, exist_ok="reuse")

    # ------------------------------------------------------------------ cross-thread requests
    def emit(self, topic: str, **data: object) -> None:
        """Queue an event for the telemetry socket (topics ``param`` and ``event``), stamped with frame and time."""
        self.events.append((topic, {**data, "frame": self.timer.frames, "t_ns": now_ns()}))

    def submit(self, fn: Callable[[], object], wait: float | None = None) -> bool:
        """Run ``fn()`` in the loop thread at the next frame boundary; optionally wait ``wait`` s for it.

        Returns whether it ran within ``wait`` (True immediately when not waiting).
        """
        done = threading.Event()
        self._pending.append((fn, done))
        if self.state != "ACTIVE" and self.state != "PAUSED":
            self._apply_pending()  # no loop thread running: apply here
        return done.wait(wait) if wait else True

    def hand_over(self, engine, pre: Preprocessor | None, label: str) -> None:
        """Publish a fully prepared engine; the loop switches to it at the next frame boundary."""
        self._next_engine = (engine, pre, label)
        if self.state not in ("ACTIVE", "PAUSED"):
            self._apply_pending()

    def _apply_pending(self) -> None:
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

    # ------------------------------------------------------------------ the frame
    def open_loop(self, reason: str) -> None:
        """Open the loop for a safety reason (logged), zeroing or holding the loop channel as configured."""
        self.controller.loop_off()
        self.last_trip = reason
        self.safety.record(self.timer.frames, reason)
        self.emit("event", kind="trip", reason=reason)
        if self.cfg.safety.on_trip == "zero":
            self.controller.zero()
            self.dm.zero_loop()

    def _use_fallback(self, reason: str) -> None:
        if self.fallback is None or self.engine is self.fallback[0]:
            return
        log.warning("switching to the fallback engine %s (%s)", self.fallback[2], reason)
        self.emit("event", kind="fallback", engine=self.fallback[2], reason=reason)
        self.engine, pre, self.engine_label = self.fallback
        if pre is not None:
            self.pre = pre

    def step(self) -> bool:
        """Wait for one frame (trigger timeout) and process it; returns False on a timeout.

        Requests submitted meanwhile are applied between the wake and the processing, so they take effect on
        the very next frame (or at the timeout when no frame comes).
        """
        cfg = self.cfg
        r = self.reader
        try:
            frame = self._next_frame(r, self.raw if self.raw_mode else self.x)
        except TimeoutError:
            self.timer.timeouts += 1
            if self.controller.closed:
                reason = self.safety.check_timeout(cfg.input.trigger_timeout_s)
                if reason:
                    self.open_loop(reason)
            self._apply_pending()  # after the check: a loop closed during this wait gets a full timeout
            return False
        t_wake = _clock_ns(CLOCK_ISIO)
        if self._pending or self._next_engine is not None:
            self._apply_pending()
        self.timer.missed_frames = r.missed_frames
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
        t_pre = _clock_ns(CLOCK_ISIO)
        if engine_ok:
            self.engine.run(self.x, out=self.modeval)
        t_inf = _clock_ns(CLOCK_ISIO)
        if engine_ok:
            reason = self.safety.nonfinite(self.modeval)
            if reason is not None:
                engine_ok = False  # never integrate NaN, nor write it to a stream
                if ctl.closed:
                    self.open_loop(reason)
                self._use_fallback(reason)
            elif ctl.update(self.modeval):
                self.dm.set_loop_command(self.m2c, ctl.cmd)
                n_sat = self.dm.saturated(cfg.dm.stroke_um)
                # check_frame() minus its NaN/Inf test, which nonfinite() just did
                reason = self.safety.check_limits(ctl.last_clipped, n_sat, self.timer.consecutive_overruns)
                if reason is not None:
                    self.open_loop(reason)
        t_ctl = _clock_ns(CLOCK_ISIO)
        src = self.streams["input"]
        trigger = (src.inode, frame.cnt0, r.sem_index, t_wake)
        self.dm.post(frame.atime_ns, trigger)
        t_post = _clock_ns(CLOCK_ISIO)
        # secondary outputs after the DM: they are not on the frame -> DM latency path
        self.dm.post_loop_channel(frame.atime_ns, trigger)
        if engine_ok:
            self.streams["modeval"].write(self.modeval, atime=frame.atime_ns, trigger=trigger)
        self.streams["modecmd"].write(ctl.cmd, atime=frame.atime_ns, trigger=trigger)
        dec = cfg.outputs.wfsim_decimation
        if dec and self.timer.frames % dec == 0:
            self.streams["wfsim"].write(self.x, atime=frame.atime_ns, trigger=trigger)
        t_aux = _clock_ns(CLOCK_ISIO)
        if self._spin_ns:
            self._timed(frame)
        wt = frame.writetime_ns
        period = t_wake - self._last_wake if self._last_wake else 0
        self._last_wake = t_wake
        self.timer.record(t_wake - wt, t_pre - t_wake, t_inf - t_pre, t_ctl - t_inf, t_post - t_ctl,
                          t_aux - t_post, t_post - wt, period)
        timing = self.streams.get("timing")
        if timing is not None:  # this frame's stage times, for the recorder (off the latency path)
            tv = self.timing_us
            tv[:] = (t_wake - wt, t_pre - t_wake, t_inf - t_pre, t_ctl - t_inf, t_post - t_ctl, t_aux - t_post,
                     t_post - wt, period)  # one store: ns -> float32 as eight item stores would round them
            tv *= 1e-3
            timing.write(tv, atime=frame.atime_ns, trigger=trigger)
        self.last_cnt0 = frame.cnt0
        if self.snapshot_request:
            self.snapshot_request = False
            self.frame_done.set()
        return True

    def _next_frame(self, r, out: np.ndarray):
        """Wait for the next input frame: on the semaphore, or (``input.spin_us``) block, then poll ``cnt0``.

        The camera's period and frame grid are learnt by :meth:`_timed`, which :meth:`step` calls after the DM
        post (off the frame -> DM path)."""
        timeout = self.cfg.input.trigger_timeout_s
        spin_ns, period = self._spin_ns, self._period_ns
        if not spin_ns or not period:  # semaphore wait, or still learning the camera's period
            return r.read(out=out, timeout=timeout)
        if spin_ns >= period:  # never block: the CPU is the loop's
            try:
                return r.poll(timeout, out)
            except TimeoutError:
                self._period_ns = 0  # the camera stopped: learn its period again
                raise
        due = self._grid_ns + period
        block_s = (due - spin_ns - time.clock_gettime_ns(CLOCK_ISIO)) * 1e-9
        if block_s > 0:
            # a plain sleep, not a timed semaphore wait: its timeout path (health check, message, exception)
            # costs ~20 µs right when the frame is due; a frame earlier than the grid is picked up at the end
            time.sleep(block_s)
        try:
            return r.poll(3 * spin_ns * 1e-9, out)  # lets other threads have the GIL while polling
        except TimeoutError:
            return r.read(out=out, timeout=timeout)  # late or lost: back to the semaphore

    def _timed(self, frame):
        """Track the camera's frame grid (for the spin wait) from the frames' write times and counters.

        The period is a running mean of the intervals divided by the ``cnt0`` step (so frames the loop missed
        do not stretch it: a longer period would make the loop sleep past the next frame and miss more); the
        grid follows the earliest arrivals (a late frame does not move the next frame's due time, an early
        one pulls the grid back), so a camera on a fixed schedule is predicted even when some frames are late.
        """
        wt, c = frame.writetime_ns, frame.cnt0
        n = c - self._last_grid_cnt0
        if self._last_writetime and n > 0:
            dt = (wt - self._last_writetime) // n
            if 0 < dt < 1_000_000_000:
                self._period_ns = dt if not self._period_ns else (self._period_ns * 15 + dt) // 16
        else:
            n = 1
        self._last_writetime, self._last_grid_cnt0 = wt, c
        period = self._period_ns
        grid = self._grid_ns + n * period if self._grid_ns else wt
        self._grid_ns = wt if wt < grid or wt - grid > 4 * period else grid + (wt - grid) // 16
        return frame

    def _post_after_error(self) -> None:
        # keep the once-per-frame DM post a lockstep simulator waits on, even for a failed frame
        try:
            self.dm.post()
        except StreamError:
            log.exception("DM post after a failed frame failed too")

    def run(self, stop: threading.Event | None = None, max_frames: int | None = None,
            on_boundary: Callable[[], None] | None = None) -> None:
        """Step until ``stop`` is set, :attr:`stop_requested` becomes true or ``max_frames`` were processed.

        ``on_boundary`` (e.g. the systemd watchdog) is called after every step, frame or timeout.
        """
        if self.dm is None:
            self.open_streams()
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
                    self.errors += 1
                    log.exception("frame failed: %s", exc)
                    if self.controller.closed:
                        self.open_loop(f"frame error: {type(exc).__name__}: {exc}")
                    self._post_after_error()
                if on_boundary is not None:
                    on_boundary()
                if max_frames is not None and self.timer.frames - n0 >= max_frames:
                    break
        except BaseException:
            self.state = "CRASHED"
            raise
        self.state = "STOPPED"
        self._apply_pending()

    def shutdown(self) -> None:
        """End cleanly: DM loop channel to flat (or hold), post it, close every stream (write flags stay 0)."""
        if self.dm is not None:
            self.controller.loop_off()
            if self.cfg.dm.on_exit == "flat":
                self.controller.zero()
                self.dm.zero_loop()
            self.dm.post()
            self.dm.post_loop_channel()
            self.streams["modecmd"].write(self.controller.cmd)
            log.info("DM %s at exit (dm.on_exit = %s)", "flat" if self.cfg.dm.on_exit == "flat" else "held",
                     self.cfg.dm.on_exit)
        if self.reader is not None:
            self.reader.close()
            self.reader = None
        for s in self.streams.values():
            s.close()
        self.streams.clear()
        self.dm = None
        self.state = "STOPPED"
