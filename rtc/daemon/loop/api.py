"""The loop API: what other threads (control server, commands, swap, signal handlers) may ask of a running loop.

Chain: :mod:`rtc.daemon.control.commands` / :mod:`rtc.daemon.control.server` / :mod:`rtc.daemon.loop.models` -> these methods of
:class:`rtc.daemon.loop.service.RtcLoop` -> a closure queued for the loop thread (applied at the next frame boundary, or
within :data:`~rtc.daemon.loop.waiter.REQUEST_SLICE_S` when no frame comes), or a copy of the loop's state. Nothing
outside the loop writes its attributes.

Requests, from any thread (each returns whether it was applied within ``wait`` s; the loop thread
applies it at the next frame boundary, or within ``REQUEST_SLICE_S`` when no frame comes):

- :meth:`set_param` ``(name, value, wait)``: apply a validated control parameter (slow work done first);
- :meth:`zero` ``(wait)``: modal command and loop channel to 0, posted to the DM at once (True only once the
  post reached the DM streams; :class:`~rtc.errors.OutputError` when it failed);
- :meth:`run_steps` ``(n, wait)``: close the loop for ``n`` frames, then open it;
- :meth:`reset_counters` ``(wait)``: zero the limit-hit counters;
- :meth:`submit` ``(fn, wait)``: run any closure in the loop thread (the primitive under the others);
- :meth:`hand_over` ``(engine, pre, label)``: publish a checked engine, switched at the next frame boundary;
- :meth:`request_stop` ``()``: end :meth:`run` at the next boundary (signal handlers);
- the operator's tools: :meth:`og_on` / :meth:`og_off` (optical-gain tracking), :meth:`install_predictor`,
  :meth:`predictor_on` (predictive control), :meth:`attach_shadow` / :meth:`detach_shadow` (a shadow engine),
  :meth:`switch_to_shadow` (the hand-over).

Reads, from any thread (copies or plain values):

- :meth:`param_value` ``(name)``: a parameter's current value;
- :meth:`status` / :meth:`telemetry` / :meth:`trips` / :meth:`statistics`: the ``status`` reply, the telemetry
  snapshot, the trip log, the stage statistics;
- :meth:`wait_frame_boundary` ``(timeout)``: block until the loop finished a frame (then it waits for the
  next one: the gap where the control thread's work does not compete with it for the GIL);
- :attr:`model_spec`, :meth:`preprocessor_for` ``(engine)``, :meth:`last_input` ``()``: what a swap checks
  a new model against and prepares for it;
- :meth:`emit` ``(topic, **data)``: queue an event for the telemetry socket; :attr:`events` the queue;
- :meth:`pol_frames` ``(frames)``: a copy of the last frames of pseudo-open-loop data (the POL ring);
  :meth:`og_state`, :meth:`predictor_state`, :meth:`shadow_state`: the tools' states.
"""

from __future__ import annotations

import threading
import time
from typing import Callable

import numpy as np

from engines import EngineError
from rtc.daemon.loop.models import build_preprocessor
from rtc.daemon.loop.shadow import DmStepWatch, HandoverRamp
from rtc.daemon.loop.timing import STAGES
from rtc.daemon.loop.health import PostResult
from rtc.errors import DaemonConfigError, OutputError, ParamError
from streams import now_ns

__all__ = ["LoopApi"]

_CONTROLLER = ("gain", "leak", "mult", "limit", "gain_factors", "leak_factors", "mult_factors", "limit_factors",
               "zeropoint")
_PREPROCESS = ("dark", "reference", "image_norm", "flux_min")


class _Request:
    """A closure for the loop thread, set ``done`` once it ran at the boundary after ``frame`` frames."""

    __slots__ = ("fn", "done", "frame")

    def __init__(self, fn: Callable[[], object]) -> None:
        self.fn = fn
        self.done = threading.Event()
        self.frame = -1


class LoopApi:
    """The requests and reads of :class:`rtc.daemon.loop.RtcLoop` (a mixin: the state is the loop's)."""

    def emit(self, topic: str, **data: object) -> None:
        """Queue an event for the telemetry socket (topics ``param`` and ``event``), stamped with time and frame.

        ``frame`` is the loop's frame count at the boundary where this thread's last request applied, when one
        applied since its last event (a change that took effect after ``frame`` frames: a replay re-applies it
        there); otherwise the count now."""
        req = getattr(self._requests_of_thread, "last", None)
        self._requests_of_thread.last = None
        frame = req.frame if req is not None and req.frame >= 0 else self.timer.frames
        self.events.append((topic, {**data, "frame": frame, "t_ns": now_ns()}))

    def submit(self, fn: Callable[[], object], wait: float | None = None) -> bool:
        """Run ``fn()`` in the loop thread at the next frame boundary; optionally wait ``wait`` s for it.

        Returns whether it ran within ``wait`` (True immediately when not waiting). The frame count at which it
        ran stamps this thread's next :meth:`emit`.
        """
        req = _Request(fn)
        self._requests_of_thread.last = req
        self._pending.append(req)
        if self.state != "ACTIVE":
            self._apply_pending(idle=True)  # no loop thread running: apply here
        return req.done.wait(wait) if wait else True

    def _has_requests(self) -> bool:
        # checked by the waiter between wait slices: requests, a new engine, or a stop end a frameless wait
        stop = self._stop_event
        return bool(self._pending) or self.slot.pending or self.stop_requested or \
            (stop is not None and stop.is_set())

    def hand_over(self, engine, pre, label: str) -> None:
        """Publish a fully prepared engine; the loop switches to it at the next frame boundary."""
        self.slot.hand_over(engine, pre, label)
        if self.state != "ACTIVE":
            self._apply_pending(idle=True)

    def set_param(self, name: str, value: object, wait: float | None = None) -> bool:
        """Apply the control parameter ``name`` (already validated by :attr:`params`) at the next boundary.

        A preprocessing parameter rebuilds the preprocessor here, in the caller's thread.

        Raises
        ------
        ParamError
            ``name`` is not settable; the preprocessor cannot be rebuilt with this value.
        """
        ctl, safety = self.controller, self.safety
        if name == "loop":
            def fn() -> None:
                (ctl.loop_on if value else ctl.loop_off)()
                safety.reset_divergence()
        elif name in _CONTROLLER:
            kernel = self.kernel

            def fn() -> None:
                kernel.set_controller(name, value)  # gain_factors, zeropoint: the designed ones
        elif name in ("safety", "max_modes_at_limit"):
            def fn() -> None:
                setattr(safety, "enabled" if name == "safety" else name, value)
        elif name == "telemetry_hz":
            def fn() -> None:
                self.telemetry_hz = value
        elif name in _PREPROCESS:
            overrides = {**self.overrides, name: value}
            engine = self.engine
            try:
                pre = build_preprocessor(self.cfg, engine, overrides) if self.raw_mode else None
            except (DaemonConfigError, EngineError, ValueError) as exc:
                raise ParamError(f"{name}: {exc}") from None

            sh = self.shadow
            try:
                sh_pre = build_preprocessor(self.cfg, sh.engine, overrides) if sh is not None and self.raw_mode \
                    else None
            except (DaemonConfigError, EngineError, ValueError) as exc:
                raise ParamError(f"{name}: the shadow engine's preprocessing: {exc}") from None

            def fn() -> None:
                self.overrides = overrides
                # the engine may have switched since (fallback, swap): then its own preprocessor, same settings
                now = pre if self.slot.engine is engine else self.preprocessor_for(self.slot.engine)
                self.slot.settings_changed(now)
                if sh is not None and self.shadow is sh and sh_pre is not None:
                    sh.pre = sh_pre  # the shadow sees the frames as the loop does
                if name == "flux_min":
                    safety.flux_min = value
        else:
            raise ParamError(f"{name}: not settable")
        return self.submit(fn, wait)

    def zero(self, wait: float | None = None, tools: bool = False) -> bool:
        """Modal command and loop channel to 0; posted to the DM (sum and loop channel) at once, frames or not.
        ``tools``: the operator's tools restart too, as the config starts them
        (:meth:`~rtc.daemon.loop.kernel.FrameKernel.restart_tools`).

        Returns True when the zeroed command was posted within ``wait`` s (without ``wait``: True once queued),
        False when not yet.

        Raises
        ------
        OutputError
            The command was zeroed but the DM post failed (a damaged DM stream): the message says why.
        """
        posted = PostResult()

        def fn() -> None:
            self.kernel.zero()
            if tools:
                self.kernel.restart_tools(self.cfg)
                self.og_tracker = self.kernel.og
                self._og_published = 0
            self._dm_dirty = True
            self._post_waiters.append(posted)

        t0 = time.monotonic()
        if not self.submit(fn, wait):
            return False
        if not wait:
            return True
        if not posted.done.wait(max(0.0, wait - (time.monotonic() - t0))):
            return False
        if posted.error:
            raise OutputError(f"zero: the modal command and the loop channel are 0, but the DM post failed: "
                              f"{posted.error}")
        return True

    def run_steps(self, n: int, wait: float | None = None) -> bool:
        """Close the loop for the next ``n`` frames, then open it (ValueError for ``n < 1``)."""
        if n < 1:
            raise ValueError(f"step count must be >= 1, got {n}")

        def fn() -> None:
            self.controller.step(n)
            self.safety.reset_divergence()
        return self.submit(fn, wait)

    def reset_counters(self, wait: float | None = None) -> bool:
        """Zero the per-mode limit-hit counters."""
        return self.submit(self.controller.reset_counters, wait)

    def request_stop(self) -> None:
        """End :meth:`run` at the next frame boundary (safe from a signal handler)."""
        self.stop_requested = True

    # ------------------------------------------------------------------ the operator's tools
    def og_on(self, tracker, stream=None, wait: float | None = None) -> bool:
        """Track the optical gains with ``tracker`` from the next frame boundary (``stream``: a new
        ``<loop>_og`` output to use from then on)."""
        c = self.cfg.og_tracking

        def fn() -> None:
            if stream is not None and self.io is not None:
                self.io.add_output("og", stream)
            self.kernel.attach_og(tracker, c.apply_gains, c.apply_zeropoint)
            self.og_tracker = tracker
        return self.submit(fn, wait)

    def og_off(self, wait: float | None = None) -> bool:
        """Stop tracking at the next frame boundary: no dither, the designed gain factors and zeropoint back."""
        return self.submit(self.kernel.detach_og, wait)

    def install_predictor(self, report, wait: float | None = None) -> bool:
        """Use the fit ``report`` (:meth:`Predictor.fit` with ``install=False``) from the next frame boundary."""
        return self.submit(lambda: self.kernel.predictor.install(report), wait)

    def predictor_on(self, on: bool, wait: float | None = None) -> bool:
        """The predictor drives its fitted modes (True) or none (False) from the next frame boundary."""
        return self.submit(lambda: self.kernel.predictor.set_enabled(on), wait)

    def attach_shadow(self, shadow, stream=None, wait: float | None = None) -> bool:
        """Run ``shadow`` (a :class:`~rtc.daemon.loop.shadow.ShadowEngine`) on the frames from the next frame
        boundary, replacing any other (``stream``: a new ``<loop>_modeval_shadow`` output)."""
        def fn() -> None:
            if stream is not None and self.io is not None:
                self.io.add_output("modeval_shadow", stream)
            self.shadow = shadow
            self._shadow_errors = 0
        return self.submit(fn, wait)

    def detach_shadow(self, wait: float | None = None) -> bool:
        """No shadow engine from the next frame boundary."""
        def fn() -> None:
            self.shadow = None
        return self.submit(fn, wait)

    def switch_to_shadow(self, shadow, new_shadow, version: int, profile: np.ndarray | None = None,
                         wait: float | None = None) -> dict:
        """The hand-over, at the next frame boundary: the loop runs ``shadow``'s engine (the integrator kept),
        ``new_shadow`` (the engine left) runs beside it, and with a ramp ``profile``
        (:func:`~rtc.daemon.loop.shadow.bumpless_profile`) while the loop is closed the engines' mismatch is
        ramped out (bumpless). Returns ``{"switched": bool, ...}``: False with a ``reason`` when the engines
        changed since the request was checked (or no boundary came within ``wait``: it switches at the next)."""
        result: dict = {"switched": False, "reason": "no frame boundary came within the wait"}

        def fn() -> None:
            if self.shadow is not shadow or self.slot.engine is not new_shadow.engine:
                result["reason"] = "the shadow or the loop's engine changed since the request was checked"
                return
            mismatch = shadow.recent_delta.copy()  # y_old - y_new, the freshest estimate
            self.slot.switch_to(shadow.engine, shadow.pre, shadow.label, version)
            ramped = profile is not None and self.controller.closed
            self.kernel.start_ramp(HandoverRamp(mismatch, profile=profile) if ramped else None)
            self.shadow = new_shadow
            self._shadow_errors = 0
            self._step_watch = DmStepWatch(self.kernel.channels.loop_cmd, self.cfg.handover.ramp_frames + 100)
            self.last_handover = {"from": new_shadow.label, "to": shadow.label, "bumpless": ramped,
                                  "frame": self.timer.frames}
            result.update(switched=True, reason="", ramped=ramped)
        self.submit(fn, wait)
        return result

    # ------------------------------------------------------------------ loop API: reads
    def param_value(self, name: str) -> object:
        """Current value of a control parameter (a copy for arrays)."""
        ctl = self.controller
        if name == "loop":
            return ctl.closed
        if name in _CONTROLLER:
            v = getattr(ctl, name)
            return v.copy() if isinstance(v, np.ndarray) else v
        if name in ("safety", "flux_min", "max_modes_at_limit"):
            return getattr(self.safety, "enabled" if name == "safety" else name)
        if name == "telemetry_hz":
            return self.telemetry_hz
        if self.pre is None or name not in _PREPROCESS:
            raise ParamError(f"unknown parameter {name!r}")
        prm = self.pre.params
        v = getattr(prm, name)
        return np.zeros(prm.frame_shape, np.float32) if v is None else v

    def statistics(self, stages: tuple[str, ...] = STAGES, last: int | None = None):
        """The stage statistics (:meth:`rtc.daemon.loop.timing.LoopTimer.statistics`)."""
        return self.timer.statistics(stages, last)

    def trips(self) -> list[dict]:
        """The last trips, oldest first: ``time_s``, ``frame``, ``reason``."""
        return [t._asdict() for t in list(self.safety.trips)]

    def status(self) -> dict:
        """The loop's state and counters (the ``status`` reply)."""
        st = self.timer.statistics(("total",))
        ctl = self.controller
        cfg = self.cfg
        return {
            "name": cfg.name, "state": self.state, "loop": ctl.closed, "steps_left": ctl.steps_left,
            "engine": self.engine_label, "provider": getattr(self.engine, "provider", "?"),
            "n_modes": self.n_modes, "n_act": self.n_act, "input": cfg.input.stream, "input_kind": cfg.input.kind,
            "input_state": f"lost: {self.input_lost}" if self.input_lost else "ok",
            "outputs_state": self.outputs_state, "frame_errors_in_a_row": self.error_streak,
            "sensor": self.model_spec.sensor,
            "frames": st.frames, "missed_frames": st.missed_frames, "timeouts": st.timeouts,
            "over_budget": st.over_budget, "late": st.late, "errors": self.errors, "rate_hz": st.rate_hz,
            "latency_us": st.stages["total"].as_dict(), "last_trip": self.last_trip,
            "trips": self.safety.trip_count, "safety": self.safety.enabled,
            "limit_hits_total": int(ctl.limit_hits.sum()),
            "flux_switch": None if self.flux_switch is None else self.flux_switch.state(),
            "tools_config": self.tools_digest, **self._tools_status(),
        }

    def _tools_status(self) -> dict:
        """The operator's tools in ``status`` (and the telemetry): each None when off."""
        kernel = self.kernel
        og = self.og_state()
        ring = kernel.ring
        pred = self.predictor_state()
        return {"og": og and {k: v for k, v in og.items() if k != "base_factors"},
                "pol_ring": None if ring is None else {"frames": ring.frames, "held": ring.held},
                "predictor": pred and {k: v for k, v in pred.items() if k != "table"},
                "shadow": self.shadow_state(per_mode=False),
                "handover_ramp_left": 0 if kernel.ramp is None else kernel.ramp.frames - kernel.ramp.k}

    def telemetry(self) -> dict:
        """The snapshot published on the telemetry socket."""
        st = self.timer.statistics(("total", "inference"), last=1000)
        ctl = self.controller
        return {
            "t": time.time(), "name": self.cfg.name, "state": self.state, "loop": ctl.closed,
            "frames": st.frames, "missed_frames": st.missed_frames, "rate_hz": st.rate_hz,
            "latency_us": st.stages["total"].as_dict(), "inference_us": st.stages["inference"].as_dict(),
            "last_cnt0": self.last_cnt0, "trips": self.safety.trip_count, "last_trip": self.last_trip,
            "outputs_state": self.outputs_state,
            "modeval": self.modeval.copy(), "modecmd": ctl.cmd.copy(), "limit_hits": ctl.limit_hits.copy(),
            **self._tools_status(), "shadow": self.shadow_state(per_mode=True),
        }

    def pol_frames(self, frames: int | None = None) -> np.ndarray:
        """A float64 copy of the last ``frames`` frames of pseudo-open-loop modal data (default: all the ring
        holds), oldest first; copied without stopping the loop (:class:`~rtc.daemon.loop.pol_ring.PolRing`).

        Raises
        ------
        ValueError
            No ring (``modal_gains.pol_ring_frames`` is 0), or fewer frames in it than asked (the message says
            how many it holds).
        """
        ring = self.kernel.ring
        if ring is None:
            raise ValueError("no pseudo-open-loop ring: set modal_gains.pol_ring_frames (e.g. 8192) in the config")
        return ring.latest(frames)

    def og_state(self) -> dict | None:
        """The optical-gain tracker: its :meth:`~OpticalGainTracker.state`, ``tracking`` (attached now), the
        ``optical_gains`` in use and the designed ``base_factors`` (None when the loop never tracked)."""
        tracker, kernel = self.og_tracker, self.kernel
        if tracker is None:
            return None
        c = self.cfg.og_tracking
        return {**tracker.state(), "tracking": kernel.og is not None, "apply_gains": c.apply_gains,
                "apply_zeropoint": c.apply_zeropoint,
                "optical_gains": kernel.optical_gains.astype(np.float32), "base_factors": kernel.base_factors.copy()}

    def predictor_state(self) -> dict | None:
        """The predictor: ``enabled``, ``fitted``, ``driven`` (modes now) and the installed fit's summary and
        table (None without a POL ring)."""
        pred = self.kernel.predictor
        if pred is None:
            return None
        rep = pred.report
        return {"enabled": pred.enabled, "fitted": rep is not None, "driven": int(pred.active.sum()) if pred.enabled
                else 0, "summary": rep.summary() if rep is not None else None,
                "table": rep.table() if rep is not None else None}

    def shadow_state(self, per_mode: bool = True) -> dict | None:
        """The shadow engine: ``engine``, ``may_switch`` and its agreement with the loop's engine (per mode with
        ``per_mode``), None when there is none."""
        sh = self.shadow
        if sh is None:
            return None
        a = sh.agreement()
        if not per_mode:
            a = {k: v for k, v in a.items() if not isinstance(v, np.ndarray)}
        return {"engine": sh.label, "may_switch": self.cfg.shadow.may_switch, "runs": sh.runs,
                "skipped": sh.skipped, "overwritten": sh.overwritten, "cost_us": sh.cost_ns / 1e3,
                "last_handover": self.last_handover, **a}

    def wait_frame_boundary(self, timeout: float) -> bool:
        """Block until the loop has finished a frame (it then waits for the next one), at most ``timeout`` s.

        A loop without frames (stopped, no camera) just costs the timeout.
        """
        self._frame_done.clear()
        self._snapshot_request = True
        done = self._frame_done.wait(timeout)
        self._snapshot_request = False
        return done

    def last_input(self) -> np.ndarray:
        """A copy of the last preprocessed frame (the engine input)."""
        return np.array(self.x, np.float32)

