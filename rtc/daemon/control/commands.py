"""The daemon's control commands: what each ``{"cmd": ...}`` message does, run in the control thread.

Chain: :class:`rtc.daemon.control.server.ControlServer` decodes a message -> :meth:`Commands.dispatch` validates it
(:mod:`rtc.daemon.control.params`), logs the change, and asks the loop through its API (:class:`rtc.daemon.loop.RtcLoop`:
``set_param``, ``zero``, ``run_steps``, ``reset_counters``, ``hand_over``; reads through ``param_value``,
``status``, ``telemetry``, ``trips``, ``statistics``), which applies it at its next frame boundary. Slow work
(engine swap, preprocessor rebuild) happens in the caller's thread, never in the loop.

Commands: ``ping``, ``status``, ``stats``, ``params``, ``get NAME``, ``set NAME VALUE``, ``loop on|off``,
``zero``, ``step N``, ``reset_counters``, ``swap PATH``, ``trips``, and the operator's tools: ``og on|off|status``
(optical-gain tracking), ``gains optimise [frames] [dry_run]`` (modal gains from the POL ring), ``predictor
fit|on|off|status``, ``shadow load PATH|off|status`` (a second engine on the same frames) and ``handover
[bumpless]`` (the loop's engine <-> the shadow). :func:`is_read_only` requests touch no loop state (they copy it):
the server answers them at once; the others change the loop and wait for its frame boundary, and the long ones
(:func:`is_job`: swap, shadow load, gains optimise, predictor fit) are prepared off the control thread first.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from rtc.daemon.loop.models import prepare_swap
from rtc.daemon.loop.og_tracker import MAX_GAIN_FACTOR
from rtc.errors import OutputError, ParamError, ProtocolError, RtcError, SwapError

__all__ = ["Commands", "READ_ONLY", "is_read_only", "is_job", "job_name", "HANDOVER_MIN_RUNS"]

log = logging.getLogger(__name__)

READ_ONLY = frozenset({"ping", "status", "stats", "params", "get", "trips"})
"""Commands that only read the loop (``get`` covers every parameter, ``telemetry_hz`` included)."""

HANDOVER_MIN_RUNS = 64
"""Shadow runs before a hand-over: the mismatch estimate is a running mean over ~16 frames."""


def is_read_only(msg: dict) -> bool:
    """A request that only reads the loop: :data:`READ_ONLY`, and the tools' ``status`` actions."""
    cmd = msg.get("cmd")
    return cmd in READ_ONLY or (cmd in ("og", "predictor", "shadow") and msg.get("action") == "status")


def is_job(msg: dict) -> bool:
    """A long request, prepared off the control thread one at a time: swap, shadow load, gains optimise,
    predictor fit."""
    cmd, action = msg.get("cmd"), msg.get("action")
    return cmd in ("swap", "gains") or (cmd, action) in (("shadow", "load"), ("predictor", "fit"))


def job_name(msg: dict) -> str:
    """``swap``, ``shadow load``, ``gains optimise``, ``predictor fit``."""
    return msg["cmd"] if msg["cmd"] == "swap" else f"{msg['cmd']} {msg.get('action')}"


def _rss(x: np.ndarray) -> float:
    return float(np.sqrt(np.sum(np.where(np.isfinite(x), x, 0.0) ** 2)))


def _summary(v: object) -> str:
    if isinstance(v, np.ndarray):
        return f"array{v.shape} min {v.min():.4g} max {v.max():.4g}" if v.size else "array()"
    return repr(v)


class Commands:
    """Command handlers bound to one :class:`~rtc.daemon.loop.RtcLoop`."""

    def __init__(self, loop) -> None:
        self.loop = loop
        self.changes = 0

    @property
    def _wait_s(self) -> float:
        # a boundary comes at least once per trigger timeout, frames or not
        return self.loop.cfg.input.trigger_timeout_s + 1.0

    def dispatch(self, msg: dict) -> dict:
        """Run one command; returns the reply map. Raises RtcError/ValueError subclasses for error replies."""
        cmd = msg["cmd"]
        handler = getattr(self, f"cmd_{cmd}", None)
        if handler is None:
            known = ", ".join(sorted(n[4:] for n in dir(self) if n.startswith("cmd_")))
            raise ProtocolError(f"unknown command {cmd!r} (known: {known})")
        return handler(msg)

    # ------------------------------------------------------------------ read-only
    def cmd_ping(self, msg: dict) -> dict:
        return {"pong": time.time()}

    def cmd_status(self, msg: dict) -> dict:
        return {**self.loop.status(), "changes": self.changes}

    def cmd_stats(self, msg: dict) -> dict:
        return {"stats": self.loop.statistics().as_dict()}

    def cmd_params(self, msg: dict) -> dict:
        return {"params": self.loop.params.describe()}

    def cmd_trips(self, msg: dict) -> dict:
        return {"trips": self.loop.trips()}

    def cmd_get(self, msg: dict) -> dict:
        name = msg.get("name")
        if not isinstance(name, str) or name not in self.loop.params:
            self.loop.params.validate(name, None)  # raises the 'unknown parameter' error
        return {"name": name, "value": self.loop.param_value(name)}

    # ------------------------------------------------------------------ changes
    def cmd_set(self, msg: dict) -> dict:
        lp = self.loop
        name = msg.get("name")
        if "value" not in msg:
            raise ParamError(f"set {name}: no 'value' in the request")
        value = lp.params.validate(name, msg["value"])
        old = lp.param_value(name)
        applied = lp.set_param(name, value, wait=self._wait_s)
        self.changes += 1
        log.info("set %s = %s (was %s)%s", name, _summary(value), _summary(old),
                 "" if applied else " [queued: no frame boundary yet]")
        lp.emit("param", name=name, old=old, new=value, applied=applied)
        return {"name": name, "applied": applied}

    def cmd_loop(self, msg: dict) -> dict:
        state = msg.get("state")
        if state not in ("on", "off", True, False):
            raise ParamError(f"loop: state must be 'on' or 'off', got {state!r}")
        return self.cmd_set({"name": "loop", "value": state in ("on", True)})

    def cmd_zero(self, msg: dict) -> dict:
        lp = self.loop
        tools = bool(msg.get("tools", False))
        self.changes += 1
        try:
            applied = lp.zero(wait=self._wait_s, tools=tools)
        except OutputError as exc:  # zeroed, not posted: the reply is the error, not applied
            log.error("%s", exc)
            lp.emit("event", kind="zero", applied=False, tools=tools, error=str(exc))
            raise
        log.info("zero: modal command and loop channel set to 0%s%s",
                 "; the operator's tools restarted as configured" if tools else "",
                 " (DM posted)" if applied else " [queued: no frame boundary yet]")
        lp.emit("event", kind="zero", applied=applied, tools=tools)
        return {"applied": applied, "tools": tools}

    def cmd_step(self, msg: dict) -> dict:
        n = msg.get("n")
        if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= 10_000_000:
            raise ParamError(f"step: n must be an integer in [1, 10000000], got {n!r}")
        applied = self.loop.run_steps(n, wait=self._wait_s)
        self.changes += 1
        log.info("step: loop closed for %d frames", n)
        self.loop.emit("event", kind="step", n=n, applied=applied)
        return {"n": n, "applied": applied}

    def cmd_reset_counters(self, msg: dict) -> dict:
        applied = self.loop.reset_counters(wait=self._wait_s)
        log.info("limit-hit counters reset")
        self.loop.emit("event", kind="reset_counters", applied=applied)
        return {"applied": applied}

    def cmd_swap(self, msg: dict) -> dict:
        path = msg.get("path")
        if not isinstance(path, str) or not path:
            raise ParamError("swap: 'path' (model file) is required")
        lp = self.loop
        engine, pre, report = prepare_swap(lp, path, reference=msg.get("reference"), atol=msg.get("atol"),
                                           warmup=msg.get("warmup"))
        old = lp.engine_label
        lp.hand_over(engine, pre, path)
        t0 = time.monotonic()
        while lp.engine is not engine and time.monotonic() - t0 < self._wait_s:
            time.sleep(0.001)
        switched = lp.engine is engine
        self.changes += 1
        log.info("swap: %s -> %s (%s)", old, path, "switched" if switched else "pending a frame boundary")
        lp.emit("event", kind="swap_request", old=old, new=path, switched=switched)
        return {"switched": switched, **report}

    # ------------------------------------------------------------------ the operator's tools
    def cmd_og(self, msg: dict) -> dict:
        """``og on|off|status``: optical-gain tracking by modal dithering (``[og_tracking]``)."""
        lp = self.loop
        action = msg.get("action")
        if action == "status":
            return {"og": lp.og_state()}
        if action not in ("on", "off"):
            raise ParamError(f"og: action must be 'on', 'off' or 'status', got {action!r}")
        kernel = lp.kernel
        if action == "off":
            was = kernel.og is not None
            applied = lp.og_off(wait=self._wait_s)
            self.changes += 1
            log.info("og off: tracking stopped, the designed gain factors and zeropoint back%s",
                     "" if was else " (it was not tracking)")
            lp.emit("event", kind="og", tracking=False, applied=applied)
            return {"tracking": False, "applied": applied}
        if kernel.og is not None:
            return {"tracking": True, "applied": True, "probes": kernel.og.modes.tolist()}
        from dataclasses import replace

        from rtc.daemon.loop.og_tracker import OpticalGainTracker

        tracker = lp.og_tracker
        if tracker is None:
            tracker = OpticalGainTracker(lp.n_modes, replace(lp.cfg.og_tracking.tracker_config(), enabled=True))
        stream = None
        if lp.io is not None and "og" not in lp.streams:
            stream = lp.io.make_output("og", (lp.n_modes,))
        applied = lp.og_on(tracker, stream, wait=self._wait_s)
        self.changes += 1
        log.info("og on: dithering modes %s at %s cycles per %d-frame window", tracker.modes.tolist(),
                 tracker.cycles.tolist(), tracker.window)
        lp.emit("event", kind="og", tracking=True, applied=applied)
        return {"tracking": True, "applied": applied, "probes": tracker.modes.tolist(),
                "cycles": tracker.cycles.tolist(), "window": tracker.window}

    def _need_ring(self, what: str):
        ring = self.loop.kernel.ring
        if ring is None:
            raise ParamError(f"{what} refused: the loop keeps no pseudo-open-loop data; set "
                             "modal_gains.pol_ring_frames (e.g. 8192) in its config")
        return ring

    def cmd_gains(self, msg: dict) -> dict:
        """``gains optimise [frames N] [dry_run]``: per-mode integrator gains from the POL ring (Gendron & Léna);
        applied as ``gain_factors`` at a frame boundary unless ``dry_run``."""
        from rtc.daemon.loop.modal_gains import optimise_modal_gains

        if msg.get("action") != "optimise":
            raise ParamError(f"gains: action must be 'optimise', got {msg.get('action')!r}")
        lp = self.loop
        ring = self._need_ring("gains optimise")
        mg = lp.cfg.modal_gains
        n = msg.get("frames") or ring.frames
        dry = bool(msg.get("dry_run", False))
        if n < mg.segment:
            raise ParamError(f"gains optimise refused: {n} frames are fewer than a Welch segment "
                             f"(modal_gains.segment = {mg.segment})")
        if n > ring.frames:
            raise ParamError(f"gains optimise refused: {n} frames asked, the POL ring keeps {ring.frames} "
                             "(modal_gains.pol_ring_frames)")
        if ring.held < n:
            raise ParamError(f"gains optimise refused: the POL ring holds {ring.held} frames, {n} asked; wait "
                             f"{n - ring.held} frames more, or ask fewer")
        pol = lp.pol_frames(n)
        kernel, ctl = lp.kernel, lp.controller
        g = kernel.optical_gains.copy()
        old_factors = ctl.gain_factors.copy()
        try:
            res = optimise_modal_gains(pol, mg.gain_config(), current_gains=ctl.effective("gain_mult"),
                                       leak=1.0 - ctl.effective("one_minus_leak").astype(np.float64),
                                       optical_gains=g)
            compensated = kernel.og is not None and kernel.og_apply_gains
            if compensated:  # the tracker divides the designed factors by g itself
                base = ctl.gain * ctl.mult * ctl.mult_factors.astype(np.float64)
                if np.any(base <= 0):
                    raise ValueError("gain_factors are relative to the controller's gain and mult, which must be > 0")
                factors = np.clip(res.new_effective_gain / base, 0.0, MAX_GAIN_FACTOR).astype(np.float32)
            else:
                factors = res.gain_factors(ctl.gain, ctl.mult, ctl.mult_factors)
        except ValueError as exc:
            raise ParamError(f"gains optimise refused: {exc}") from None
        factors = lp.params.validate("gain_factors", factors)
        clipped = [int(i) for i in np.flatnonzero(factors >= np.float32(MAX_GAIN_FACTOR))]
        table = res.table()
        for row, f0, f1 in zip(table, old_factors, factors):
            row["old_factor"], row["new_factor"] = round(float(f0), 4), round(float(f1), 4)
        reply = {"frames": int(n), "dry_run": dry, "applied": False, "compensated": compensated,
                 "expected_residual_nm": round(_rss(res.expected_residual_nm), 3),
                 "expected_residual_old_nm": round(_rss(res.expected_residual_old_nm), 3),
                 "scalar_gain": round(res.scalar_gain, 4), "gain_factors": factors,
                 "clipped_modes": clipped, "table": table}
        if dry:
            log.info("gains optimise (dry run) on %d frames: expected residual %.3g nm (now %.3g nm)", n,
                     reply["expected_residual_nm"], reply["expected_residual_old_nm"])
            return reply
        designed = kernel.base_factors.copy()
        applied = lp.set_param("gain_factors", factors, wait=self._wait_s)
        self.changes += 1
        log.info("gains optimise on %d frames: gain_factors set (expected residual %.3g nm, was %.3g nm)%s", n,
                 reply["expected_residual_nm"], reply["expected_residual_old_nm"],
                 "" if applied else " [queued: no frame boundary yet]")
        lp.emit("param", name="gain_factors", old=designed, new=factors, applied=applied)
        lp.emit("event", kind="gains_optimised", frames=int(n), applied=applied,
                expected_residual_nm=reply["expected_residual_nm"],
                expected_residual_old_nm=reply["expected_residual_old_nm"])
        reply["applied"] = applied
        return reply

    def cmd_predictor(self, msg: dict) -> dict:
        """``predictor fit [frames N] | install FIT | on | off | status``: fit on the POL ring off the frame thread
        (or take a given fit, :meth:`FitReport.to_wire`: a recorded one, replayed), install at a frame boundary
        (each mode falls back to the integrator as the fit's checks decide). The ``predictor_fit`` event carries
        the fit installed."""
        from rtc.daemon.loop.predictor import FitReport

        lp = self.loop
        action = msg.get("action")
        if action == "status":
            return {"predictor": lp.predictor_state()}
        self._need_ring(f"predictor {action}")
        pred = lp.kernel.predictor
        if action in ("fit", "install"):
            if action == "fit":
                pol = lp.pol_frames(msg.get("frames"))
                frames = int(len(pol))
                try:
                    report = pred.fit(pol, install=False)
                except ValueError as exc:
                    raise ParamError(f"predictor fit refused: {exc}") from None
            else:
                try:
                    report = FitReport.from_wire(msg.get("fit"), lp.n_modes, pred.order)
                except ValueError as exc:
                    raise ParamError(f"predictor install refused: {exc}") from None
                frames = report.frames_fit + report.frames_held_out
            installed = lp.install_predictor(report, wait=self._wait_s)
            self.changes += 1
            summary = report.summary()
            log.info("predictor %s on %d frames: %s%s", action, frames, summary,
                     "" if installed else " [queued: no frame boundary yet]")
            lp.emit("event", kind="predictor_fit", installed=installed, **summary, fit=report.to_wire())
            return {"installed": installed, "applied": installed, "enabled": pred.enabled, "frames": frames,
                    "summary": summary, "table": report.table()}
        if action not in ("on", "off"):
            raise ParamError(f"predictor: action must be 'fit', 'install', 'on', 'off' or 'status', got {action!r}")
        on = action == "on"
        applied = lp.predictor_on(on, wait=self._wait_s)
        self.changes += 1
        log.info("predictor %s%s", action, "" if pred.report is not None or not on else " (no fit installed yet)")
        lp.emit("event", kind="predictor", enabled=on, applied=applied)
        return {"enabled": on, "applied": applied, "fitted": pred.report is not None,
                "driven": int(pred.active.sum()) if on else 0}

    def cmd_shadow(self, msg: dict) -> dict:
        """``shadow load PATH | off | status``: a second engine on the loop's frames after the DM post."""
        from rtc.daemon.loop.shadow import ShadowEngine

        lp = self.loop
        action = msg.get("action")
        if action == "status":
            return {"shadow": lp.shadow_state()}
        if action == "off":
            old = lp.shadow.label if lp.shadow is not None else ""
            applied = lp.detach_shadow(wait=self._wait_s)
            self.changes += 1
            log.info("shadow off%s", f" ({old})" if old else " (there was none)")
            lp.emit("event", kind="shadow", engine="", applied=applied)
            return {"applied": applied, "was": old}
        if action != "load":
            raise ParamError(f"shadow: action must be 'load', 'off' or 'status', got {action!r}")
        path = msg.get("path")
        if not isinstance(path, str) or not path:
            raise SwapError("shadow refused: 'path' (model file) is required")
        try:
            engine, pre, report = prepare_swap(lp, path, reference=msg.get("reference"), atol=msg.get("atol"),
                                               warmup=msg.get("warmup"))
        except SwapError as exc:
            raise SwapError(str(exc).replace("swap refused", "shadow refused", 1)) from None
        shadow = ShadowEngine(engine, path, pre)
        stream = None
        if lp.io is not None and "modeval_shadow" not in lp.streams:
            stream = lp.io.make_output(f"{lp.cfg.outputs.modeval}_shadow", (lp.n_modes,))
        applied = lp.attach_shadow(shadow, stream, wait=self._wait_s)
        self.changes += 1
        log.info("shadow engine %s running beside %s%s", path, lp.engine_label,
                 "" if applied else " [queued: no frame boundary yet]")
        lp.emit("event", kind="shadow", engine=path, applied=applied)
        return {"loaded": applied, **report}

    def cmd_handover(self, msg: dict) -> dict:
        """``handover [bumpless]``: the shadow becomes the loop's engine and the engine the shadow, the integrator
        kept; refused when the first update's predicted actuator step exceeds ``handover.max_step_um``."""
        from rtc.daemon.loop.og_tracker import command_lags
        from rtc.daemon.loop.shadow import ShadowEngine, bumpless_profile, handover_steps, predicted_step_um

        lp = self.loop
        cfg = lp.cfg
        bumpless = cfg.handover.bumpless if msg.get("bumpless") is None else bool(msg["bumpless"])
        sh = lp.shadow
        if sh is None:
            raise RtcError("handover refused: no shadow engine runs (rtc ctl shadow load PATH first)")
        if not cfg.shadow.may_switch:
            raise RtcError(f"handover refused: the shadow {sh.label} may not be switched to (shadow.may_switch = "
                           "false)")
        if sh.runs < HANDOVER_MIN_RUNS:
            raise RtcError(f"handover refused: the shadow has run {sh.runs} frames; the engines' mismatch needs "
                           f"{HANDOVER_MIN_RUNS}")
        idle = lp.timer.frames - sh.last_run_frame
        if idle > HANDOVER_MIN_RUNS:
            raise RtcError(f"handover refused: the shadow has not run for {idle} frames (skipped {sh.skipped}: its "
                           f"{sh.cost_ns / 1e3:.0f} us do not fit in the frame period); its mismatch is stale")
        ctl = lp.controller
        mismatch = -sh.recent_delta  # y_new - y_old
        lags, weights = command_lags(cfg.modal_gains.delay_frames, cfg.modal_gains.substeps)
        loop_model = (ctl.effective("gain_mult"), ctl.effective("one_minus_leak"))
        g = lp.kernel.optical_gains.copy()
        ramp = cfg.handover.ramp_frames
        plain = handover_steps(lp.m2c, mismatch, *loop_model, lags, weights, optical_gains=g)
        ramped = handover_steps(lp.m2c, mismatch, *loop_model, lags, weights, ramp_frames=ramp, optical_gains=g)
        step = (ramped if bumpless else plain)["max_step_um"]
        bound = cfg.handover.max_step_um
        worst = int(np.argmax(np.abs(mismatch))) if mismatch.size else 0
        numbers = {"predicted_step_um": step, "plain_step_um": plain["max_step_um"],
                   "first_step_um": predicted_step_um(lp.m2c, loop_model[0], mismatch),
                   "total_move_um": plain["total_um"], "max_step_um": bound, "bumpless": bumpless,
                   "ramp_frames": ramp if bumpless else 0,
                   "mismatch_rms_nm": float(np.sqrt(np.mean(mismatch ** 2))) if mismatch.size else 0.0,
                   "mismatch_worst_mode": worst, "mismatch_worst_nm": float(mismatch[worst]) if mismatch.size else 0.0}
        if ctl.closed and step > bound:
            how = (f"with the {ramp}-frame bumpless ramp ({plain['total_um']:.4g} um in all)" if bumpless
                   else f"switching plainly (bumpless over {ramp} frames: {ramped['max_step_um']:.4g} um)")
            raise RtcError(f"handover refused: an actuator would step by {step:.4g} um in one frame {how}, over "
                           f"handover.max_step_um = {bound:g} um; the engines differ by "
                           f"{numbers['mismatch_rms_nm']:.3g} nm rms (mode {worst}: {numbers['mismatch_worst_nm']:.3g} "
                           "nm) over their last frames")
        version = lp.slot.settings_version
        old_engine, old_label = lp.engine, lp.engine_label
        new_shadow = ShadowEngine(old_engine, old_label, lp.preprocessor_for(old_engine))
        profile = bumpless_profile(*loop_model, ramp, lags, weights, optical_gains=g) if bumpless else None
        res = lp.switch_to_shadow(sh, new_shadow, version, profile, wait=self._wait_s)
        if not res["switched"] and "changed" in res["reason"]:
            raise RtcError(f"handover refused: {res['reason']}")
        self.changes += 1
        log.info("handover: %s -> %s (%s, predicted step %.4g um, bound %g um)%s", old_label, sh.label,
                 f"bumpless over {ramp} frames" if bumpless else "not bumpless", step, bound,
                 "" if res["switched"] else " [queued: no frame boundary yet]")
        lp.emit("event", kind="handover", old=old_label, new=sh.label, switched=res["switched"], **numbers)
        return {"switched": res["switched"], "engine": sh.label, "shadow": old_label, **numbers}

    # ------------------------------------------------------------------ telemetry
    def telemetry(self) -> dict:
        """The snapshot published on the telemetry socket."""
        return self.loop.telemetry()
