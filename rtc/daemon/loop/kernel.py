"""The frame kernel: one WFS frame -> preprocess -> engine -> checks -> modal filter -> M2C -> DM channel sum.

This is the whole computation of a frame, with its interlocks, and nothing else: no streams, no waiting, no
clocks, no control plane. :class:`~rtc.daemon.loop.service.RtcLoop` (``rtc run``) wraps it with the streams,
the wait for a frame and the requests of other threads; every offline evaluation (``rtc eval closed-loop``,
``robustness``, ``budget``, ``noise`` through :mod:`rtc.offline.loopsim`) runs the same object in simulated time.
What the operator runs is what is measured.

Per frame, in order (the stages the daemon times are in brackets):

1. [preprocess] the raw frame into the engine input (:meth:`FrameKernel.preprocess`); a frame without flux
   (``LowFluxError``) is not reconstructed (:meth:`FrameKernel.low_flux`), and while the loop is closed the
   low-flux interlock may open it;
2. [inference] the engine: ``modeval`` (nm);
3. [control] loop closed: the modal filter step, whose NaN/Inf test is folded into its clip test (a non-finite
   step leaves the command untouched and refuses the frame); loop open: the NaN/Inf test alone (one dot
   product). A refused frame opens the loop and switches to the fallback engine. Then M2C into the loop
   channel, the channel sum, the saturation, limit and overrun interlocks, and the divergence interlock.

A trip opens the loop at once (:meth:`FrameKernel.open_loop`: the controller holds or zeroes, the loop channel
with it), so the sum of this very frame carries it to the DM. The results are attributes, valid until the next
frame: :attr:`modeval`, :attr:`engine_ok`, :attr:`trip`, ``controller.cmd`` and ``channels.total``.

Dither (:attr:`FrameKernel.probe`): modal offsets added to the closed loop's command on its way to the M2C, not
integrated (the optical-gain probes).

The operator's tools (each None, off, unless configured or attached at a frame boundary; with all of them off
the frame is the plain one above, to the bit): the optical-gain tracker (:attr:`FrameKernel.og`,
``[og_tracking]``), the pseudo-open loop with its ring and the predictor (:attr:`FrameKernel.pol`,
:attr:`FrameKernel.ring`, :attr:`FrameKernel.predictor`, ``[modal_gains]``, ``[predictor]``) and the bumpless
hand-over ramp (:attr:`FrameKernel.ramp`). With any of them on, step 3 becomes, in this order:

a. the loop opened or closed since the last frame (a request, a trip, the end of ``step N``): the tools start
   afresh (the tracker's window and the predictor's history; the ramp is dropped; the POL's command history
   is the DM's own, recorded every frame, and restarts only after a ``zero`` request);
b. loop closed and tracking: :attr:`probe` = the tracker's dither for this frame;
c. the hand-over ramp adds its share of the engines' mismatch to :attr:`modeval`;
d. the POL of this frame (:meth:`PseudoOpenLoop.measure`), pushed into the ring (NaN for a frame not
   reconstructed);
e. the modal filter step, then the predictor (:meth:`Predictor.predict` on the POL, :meth:`Predictor.merge`
   into the controller's command, which is clipped to its limits again), then the M2C of command + probe;
f. the command the DM holds from this frame (:attr:`applied`: what went to the M2C; on a frame not
   reconstructed or while open, the one the DM keeps; 0 after a trip that zeroes) recorded by the POL and,
   while closed, with this frame's reconstruction (None when refused), by the tracker;
g. at a tracker window end with new gains: ``gain_factors = designed / g`` (``apply_gains``), ``zeropoint =
   g x NCPA offset`` (``apply_zeropoint``) from the operator's designed values (:attr:`base_factors`,
   :attr:`ncpa`, kept apart: :meth:`set_controller`), and the POL's ``g`` and zeropoint; a tracker that
   recommends opening the loop opens it (a trip). The tracker's part (f-g) runs in :meth:`FrameKernel.observe`:
   at the end of :meth:`~FrameKernel.control`, or in the daemon after the DM post (off the latency path).
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from engines import LowFluxError
from rtc.daemon.loop.controller import ModalController
from rtc.daemon.loop.dm_channels import DmChannels
from rtc.daemon.loop.engine_slot import EngineSlot
from rtc.daemon.loop.modal_gains import PseudoOpenLoop
from rtc.daemon.loop.og_tracker import OpticalGainTracker, compensated_gain_factors, scaled_zeropoint
from rtc.daemon.loop.pol_ring import PolRing
from rtc.daemon.loop.predictor import Predictor
from rtc.daemon.loop.safety import SafetyMonitor
from rtc.daemon.loop.shadow import HandoverRamp

__all__ = ["FrameKernel"]

_NAN = float("nan")


class FrameKernel:
    """One loop's frame computation (see the module docstring).

    Parameters
    ----------
    slot : EngineSlot
        The engine in use and its preprocessor.
    controller : ModalController
    safety : SafetyMonitor
    m2c : float32 (n_act * n_act, n_modes)
        Modes to DM command, µm per nm.
    channels : DmChannels
        The loop channel and the channel sum.
    stroke_um : float
        DM saturation level (0: no saturation check).
    on_trip : {"zero", "hold"}
        What a trip does to the loop channel.
    tripped : callable, optional
        ``tripped(reason)`` after every trip (the daemon logs, counts and publishes it).

    Attributes
    ----------
    frames : int
        Frames stepped (the frame number of the trip log).
    og : OpticalGainTracker or None
        The optical-gain tracker attached (:meth:`attach_og`); ``og_apply_gains``, ``og_apply_zeropoint``.
    pol, ring, predictor : PseudoOpenLoop, PolRing, Predictor or None
        The pseudo-open loop, its ring and the predictor (:meth:`attach_pol`: all three or none).
    ramp : HandoverRamp or None
        A bumpless hand-over in progress.
    tools : bool
        Any of them attached (the frame runs step 3 with the tools).
    applied : float32 (n_modes,)
        The modal command that went to the M2C last, dither included (kept while the tools are on).
    base_factors, ncpa : float32 (n_modes,)
        The operator's designed ``gain_factors`` and ``zeropoint`` (the NCPA offset), before optical-gain
        compensation.
    optical_gains : float64 (n_modes,)
        The optical gains in use (the tracker's last, 1 before any).
    og_windows : int
        Tracker windows ended (the daemon publishes each).
    og_origin : int
        :attr:`frames` when the tracker was attached: its frame 0 (the dither's phase and its windows count from
        it, so a replay through a daemon that ran before sees the recorded dither).
    defer_observe : bool
        The caller runs :meth:`observe` after the DM post (the daemon); False: :meth:`control` does.
    """

    def __init__(self, slot: EngineSlot, controller: ModalController, safety: SafetyMonitor, m2c: np.ndarray,
                 channels: DmChannels, *, stroke_um: float = 0.0, on_trip: str = "zero",
                 tripped: Callable[[str], None] | None = None) -> None:
        self.slot = slot
        self.controller = controller
        self.safety = safety
        self.m2c = m2c
        self.channels = channels
        self.stroke_um = float(stroke_um)
        self.zero_on_trip = on_trip == "zero"
        self.tripped = tripped
        self.n_modes = controller.n_modes
        self.modeval = np.zeros(self.n_modes, np.float32)
        self.probe: np.ndarray | None = None
        self._probed = np.zeros(self.n_modes, np.float32)
        self.engine_ok = True
        self.trip = ""
        self.frames = 0
        n = self.n_modes
        self.og: OpticalGainTracker | None = None
        self.og_apply_gains = self.og_apply_zeropoint = False
        self.pol: PseudoOpenLoop | None = None
        self.ring: PolRing | None = None
        self.predictor: Predictor | None = None
        self.ramp: HandoverRamp | None = None
        self.tools = False
        self.applied = np.zeros(n, np.float32)
        self.base_factors = controller.gain_factors.copy()
        self.ncpa = controller.zeropoint.copy()
        self.optical_gains = np.ones(n)
        self.og_windows = 0
        self.og_origin = 0
        self.defer_observe = False
        self._observe: tuple | None = None  # (frame, reconstruction or None): the tracker's input of this frame
        self._was_closed = controller.closed

    @classmethod
    def from_config(cls, cfg, slot: EngineSlot, m2c: np.ndarray,
                    tripped: Callable[[str], None] | None = None) -> FrameKernel:
        """The kernel of a loop config (``[controller]``, ``[safety]``, ``[dm]``): what ``rtc run`` builds, and
        what an offline evaluation builds to run the operator's loop. ``controller.factors`` (a file) is the
        caller's to load."""
        c = cfg.controller
        n = int(m2c.shape[1])
        side = int(round(np.sqrt(m2c.shape[0])))
        kernel = cls(slot, ModalController(n, c.gain, c.leak, c.mult, c.limit_nm), SafetyMonitor(cfg.safety, n),
                     m2c, DmChannels((side, side)), stroke_um=cfg.dm.stroke_um, on_trip=cfg.safety.on_trip,
                     tripped=tripped)
        kernel.configure_tools(cfg)
        return kernel

    # ------------------------------------------------------------------ the operator's tools
    def configure_tools(self, cfg) -> None:
        """Attach the tools a loop config turns on: the tracker (``og_tracking.enabled``), the pseudo-open loop
        with its ring and the predictor (``modal_gains.pol_ring_frames > 0``). Raises ``ConfigError`` for a
        section that does not fit this loop (a probed mode it does not have)."""
        n = self.n_modes
        og = cfg.og_tracking
        if og.enabled:
            self.attach_og(OpticalGainTracker(n, og.tracker_config()), og.apply_gains, og.apply_zeropoint)
        mg = cfg.modal_gains
        if mg.pol_ring_frames:
            self.attach_pol(PseudoOpenLoop(n, delay_frames=mg.delay_frames, substeps=mg.substeps),
                            PolRing(mg.pol_ring_frames, n), Predictor(n, cfg.predictor.predictor_config()))

    def _tools_changed(self) -> None:
        """Recompute :attr:`tools`; tools that come on start from the command the DM holds now."""
        on = self.og is not None or self.pol is not None or self.ramp is not None
        if on and not self.tools:
            ctl = self.controller
            np.copyto(self.applied, ctl.cmd)  # without tools the M2C got the controller's command
            self._was_closed = ctl.closed
        self.tools = on

    def attach_og(self, tracker: OpticalGainTracker, apply_gains: bool = True, apply_zeropoint: bool = True) -> None:
        """Track the optical gains with ``tracker`` (at a frame boundary); the compensation uses its gains now."""
        ctl = self.controller
        if self.og is None:  # nothing compensates: the controller holds the designed values
            np.copyto(self.base_factors, ctl.gain_factors)
            np.copyto(self.ncpa, ctl.zeropoint)
        self.og, self.og_apply_gains, self.og_apply_zeropoint = tracker, bool(apply_gains), bool(apply_zeropoint)
        self.og_origin = self.frames  # its frame 0: the same dither whatever the loop's frame count (a replay)
        tracker.set_enabled(True)
        tracker.reset()
        self._tools_changed()
        self._apply_optical_gains(tracker.gains)

    def detach_og(self) -> None:
        """Stop tracking: no dither, and the designed gain factors and zeropoint back in the controller (the
        optical gains last found stay those of the POL)."""
        og = self.og
        if og is None:
            return
        og.set_enabled(False)
        self.og = None
        self.probe = None
        ctl = self.controller
        if self.og_apply_gains:
            ctl.set("gain_factors", self.base_factors)
        if self.og_apply_zeropoint:
            ctl.set("zeropoint", self.ncpa)
        if self.pol is not None:
            self.pol.set_zeropoint(ctl.zeropoint)
        self._tools_changed()

    def attach_pol(self, pol: PseudoOpenLoop, ring: PolRing, predictor: Predictor) -> None:
        """Build the pseudo-open loop every frame, keep it in ``ring``, and run ``predictor`` on it."""
        self.pol, self.ring, self.predictor = pol, ring, predictor
        pol.set_optical_gains(self.optical_gains)
        pol.set_zeropoint(self.controller.zeropoint)
        self._tools_changed()
        pol.reset(self.applied)
        predictor.reset()

    def start_ramp(self, ramp: HandoverRamp | None) -> None:
        """Run a bumpless hand-over ramp from the next frame (None: drop one in progress)."""
        self.ramp = ramp
        self._tools_changed()

    def set_controller(self, name: str, value) -> None:
        """Set a controller parameter; ``gain_factors`` and ``zeropoint`` are the operator's designed values,
        kept as such and compensated for the optical gains while the tracker applies them."""
        if name == "gain_factors":
            np.copyto(self.base_factors, value, casting="same_kind")
            if self.og is not None and self.og_apply_gains:
                value = compensated_gain_factors(self.base_factors, self.optical_gains)
        elif name == "zeropoint":
            np.copyto(self.ncpa, value, casting="same_kind")
            if self.og is not None and self.og_apply_zeropoint:
                value = scaled_zeropoint(self.ncpa, self.optical_gains)
        ctl = self.controller
        ctl.set(name, value)
        if name == "zeropoint" and self.pol is not None:
            self.pol.set_zeropoint(ctl.zeropoint)

    def _apply_optical_gains(self, g: np.ndarray) -> None:
        """New optical gains (a tracker window end): the compensation and the POL's ``g`` (allocates)."""
        np.copyto(self.optical_gains, g)
        ctl = self.controller
        if self.og_apply_gains:
            ctl.set("gain_factors", compensated_gain_factors(self.base_factors, g))
        if self.og_apply_zeropoint:
            ctl.set("zeropoint", scaled_zeropoint(self.ncpa, g))
        if self.pol is not None:
            self.pol.set_optical_gains(g)
            self.pol.set_zeropoint(ctl.zeropoint)

    def _reset_tools(self, zeroed: bool = False) -> None:
        """The loop opened or closed (or was zeroed): the tracker's window, the predictor's history and the ramp
        start afresh. The POL's command history is what the DM held frame by frame (recorded open or closed, the
        zeroed command of a trip included), so it stays, but after a ``zero`` request, which reaches the DM
        between frames: then it restarts from the zeroed command."""
        if self.og is not None:
            self.og.reset()
            self.probe = None
        if self.pol is not None:
            if zeroed:
                self.pol.reset(self.applied)
            self.predictor.reset()
        if self.ramp is not None:
            self.ramp = None
            self._tools_changed()

    # ------------------------------------------------------------------ the stages
    def begin(self) -> None:
        """Start a frame: no trip yet, the engine output not refused."""
        self.engine_ok = True
        self.trip = ""

    def preprocess(self, raw: np.ndarray) -> None:
        """Raw frame -> engine input (:attr:`EngineSlot.x`); raises ``LowFluxError`` for a frame without flux."""
        self.slot.pre.run(raw, self.slot.x)

    def low_flux(self, flux: float) -> None:
        """The frame had no flux: it is not reconstructed; while closed, the low-flux interlock decides."""
        self.engine_ok = False
        if self.controller.closed:
            reason = self.safety.check_low_flux(flux)
            if reason:
                self.open_loop(reason)

    def reconstruct(self) -> None:
        """The engine on the engine input: :attr:`modeval` (skipped for a refused frame)."""
        if not self.engine_ok:
            return
        slot = self.slot
        if slot.bound:
            slot.engine.run_bound(self.modeval)
        else:
            slot.engine.run(slot.x, out=self.modeval)

    def control(self, over_budget_streak: int = 0) -> None:
        """Checks, modal filter, M2C, channel sum and interlocks (module docstring, step 3)."""
        if self.tools:
            self._control_tools(over_budget_streak)
            return
        if not self.engine_ok:
            return
        ctl, safety = self.controller, self.safety
        if ctl.closed:
            if ctl.update(self.modeval) is None:  # NaN/Inf: the command is untouched
                self._refuse(safety.check_output(_NAN))
                return
            cmd = ctl.cmd
            if self.probe is not None:
                cmd = np.add(cmd, self.probe, out=self._probed)
            self.channels.command(self.m2c, cmd)
            reason = safety.check_limits(ctl.last_clipped, self.channels.saturated(self.stroke_um),
                                         over_budget_streak)
            if reason is None and safety.divergence_frames > 0:
                reason = safety.check_divergence(ctl.cmd)
            if reason is not None:
                self.open_loop(reason)
        else:
            ctl.last_clipped = 0
            v = self.modeval
            reason = safety.check_output(float(np.dot(v, v)))  # not finite when v holds NaN/Inf
            if reason is not None:
                self._refuse(reason)

    def _control_tools(self, over_budget_streak: int) -> None:
        """Step 3 with the operator's tools (module docstring, a-g)."""
        ctl, safety = self.controller, self.safety
        closed = ctl.closed
        self._observe = None
        if closed != self._was_closed:
            self._reset_tools()
        og, pl, pred = self.og, self.pol, self.predictor
        k = self.frames - self.og_origin  # the dither's phase counts from the tracker's attachment
        if og is not None:
            self.probe = og.probe(k) if closed else None
        observed = None  # this frame's reconstruction, for the tracker (None: not reconstructed)
        if not self.engine_ok:  # not reconstructed: the DM keeps its command
            if pl is not None:
                pol = pl.measure(None)
                self.ring.push(pol)
                if closed:
                    pred.predict(pol)
        else:
            v = self.modeval
            ramp = self.ramp
            if ramp is not None:
                ramp.apply(v)
                if ramp.done:
                    self.start_ramp(None)
            if pl is not None:
                pol = pl.measure(v)
                self.ring.push(pol)
            if closed:
                if ctl.update(v) is None:  # NaN/Inf: the command is untouched
                    self._refuse(safety.check_output(_NAN))
                else:
                    if pred is not None:
                        pred.predict(pol)
                        if pred.enabled:
                            pred.merge(ctl.cmd)
                            ctl.last_clipped = ctl.clip_command()
                    cmd = ctl.cmd
                    if self.probe is not None:
                        cmd = np.add(cmd, self.probe, out=self._probed)
                    self.channels.command(self.m2c, cmd)
                    np.copyto(self.applied, cmd)
                    observed = v
                    reason = safety.check_limits(ctl.last_clipped, self.channels.saturated(self.stroke_um),
                                                 over_budget_streak)
                    if reason is None and safety.divergence_frames > 0:
                        reason = safety.check_divergence(ctl.cmd)
                    if reason is not None:
                        self.open_loop(reason)  # on_trip zero: the DM gets 0 from this frame (applied too)
            else:
                ctl.last_clipped = 0
                reason = safety.check_output(float(np.dot(v, v)))  # not finite when v holds NaN/Inf
                if reason is not None:
                    self._refuse(reason)
        # what the DM holds from this frame on: the POL's history stays exact across trips and open loop
        if pl is not None:
            pl.record_command(self.applied)
        if ctl.closed != closed:  # opened in this frame (a trip, the end of step N)
            self._reset_tools()
        self._was_closed = ctl.closed
        if og is not None and closed and ctl.closed:
            self._observe = (k, observed)
            if not self.defer_observe:
                self.observe()

    def observe(self) -> None:
        """The tracker's part of this frame (step f-g): fed this frame's reconstruction and command; at a window
        end the new gains apply from the next frame, and a tracker that recommends it opens the loop. Run by
        :meth:`control`, or, with :attr:`defer_observe` (the daemon), by the caller after the DM post: a window
        end's estimate (a few hundred µs) is then off the frame's latency (its trip reaches the DM with the next
        post)."""
        pending = self._observe
        if pending is None:
            return
        self._observe = None
        og = self.og
        if og is None:
            return
        og.observe(pending[0], pending[1], self.applied)
        self._og_window_end()
        if not self.controller.closed and self._was_closed:  # the tracker opened it
            self._reset_tools()
            self._was_closed = False

    def _og_window_end(self) -> None:
        """After the tracker's observe: a window end applies new gains, and may open the loop."""
        og = self.og
        if not og.window_done:
            return
        self.og_windows += 1
        if og.updated:
            self._apply_optical_gains(og.gains)
        if og.recommend_open and self.controller.closed:
            self.open_loop(og.open_reason)

    def end(self) -> None:
        """The frame is done (counted)."""
        self.frames += 1

    # ------------------------------------------------------------------ whole frames
    def step(self, raw: np.ndarray, over_budget_streak: int = 0) -> None:
        """One whole frame from a raw camera frame (offline evaluations; the daemon runs the stages itself)."""
        self.begin()
        try:
            self.preprocess(raw)
        except LowFluxError as exc:
            self.low_flux(exc.flux)
        self.reconstruct()
        self.control(over_budget_streak)
        self.end()

    def step_modes(self, modeval: np.ndarray | None, over_budget_streak: int = 0) -> None:
        """One frame from modal coefficients measured elsewhere (an oracle sensor); None: a frame without a
        measurement (no flux: the DM holds)."""
        self.begin()
        if modeval is None:
            self.engine_ok = False
        else:
            np.copyto(self.modeval, modeval)
        self.control(over_budget_streak)
        self.end()

    # ------------------------------------------------------------------ trips
    def _refuse(self, reason: str) -> None:
        """The engine output is not finite: never integrate it nor publish it; open, then the fallback."""
        self.engine_ok = False
        if self.controller.closed:
            self.open_loop(reason)
        self.slot.use_fallback(reason)

    def open_loop(self, reason: str) -> None:
        """Open the loop for a safety reason, zeroing or holding the loop channel (``on_trip``)."""
        self.controller.loop_off()
        self.safety.reset_divergence()
        self.safety.record(self.frames, reason)
        self.trip = reason
        if self.zero_on_trip:
            self.controller.zero()
            self.channels.zero_loop()
            self.applied[...] = 0.0
        if self.tripped is not None:
            self.tripped(reason)

    def zero(self) -> None:
        """Modal command and loop channel to zero (``rtc ctl zero``)."""
        self.controller.zero()
        self.safety.reset_divergence()
        self.channels.zero_loop()
        self.applied[...] = 0.0
        if self.tools:
            self._reset_tools(zeroed=True)

    def restart_tools(self, cfg) -> None:
        """The tools as a loop of ``cfg`` starts them (``rtc ctl zero --tools``, after :meth:`zero`): a new
        tracker if the config tracks (optical gains 1, the designed gain factors and zeropoint back), an empty
        POL ring, an unfitted predictor, no ramp. With the integrator zeroed this is the state of a freshly
        started daemon, which a HIL check of a recording made from one needs."""
        self.detach_og()
        self.pol = self.ring = self.predictor = None
        self.ramp = None
        self.optical_gains[...] = 1.0
        self.og_windows = 0
        self._tools_changed()
        self.configure_tools(cfg)
        self._was_closed = False  # as a kernel is built: a loop closed now is closed afresh at the next frame

