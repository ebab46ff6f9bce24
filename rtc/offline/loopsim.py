"""One AO loop in simulated time, in this process: the core that sweeps, error budgets and transfer functions share.

Where it sits: under :mod:`rtc.offline.closed_loop`, :mod:`rtc.offline.robustness`, :mod:`rtc.offline.budget`
and :mod:`rtc.offline.optical_gain`. Frame ``k`` is integrated by :class:`sim_hw.timeline.Timeline` (sub-steps
and the configured loop delay, 1.5 frames by default) and handed to the daemon's own frame kernel
(:class:`rtc.daemon.loop.kernel.FrameKernel`: preprocessing, engine, NaN refusal, modal filter, M2C, DM channel
sum, interlocks), whose DM command goes back to the timeline. The same object runs in ``rtc run``: with
``loop_cfg`` (a loop config) it is built exactly as the daemon builds it, and the DM commands are bit for bit
the daemon's against ``rtc sim`` in lockstep (``tests/rtc/test_lockstep_parity.py``).

Without ``loop_cfg``, the kernel of a sweep: gain and leak as given, the clip at :data:`DIVERGED_NM`, and the
interlocks disarmed (a sweep explores gains past stability on purpose: "diverged" is its result, not a trip);
the NaN/Inf refusal of the engine output runs armed or not. With ``record`` the per-frame modal coefficients of
the true residual, the open-loop turbulence and the measurement are kept for the transfer functions.
``science_opd_nm`` is a static aberration of the science path only (NCPA: the WFS never sees it) and
``zeropoint`` the controller's modal offset that compensates it (the loop drives the measurement to it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["LoopResult", "engine_reconstructor", "oracle_reconstructor", "simulate", "petal_rms_nm"]

Reconstructor = Any
"""An :class:`EngineSensor` (the camera frame through preprocessing and an engine, in the kernel), or a callable
``reconstruct(sim_frame) -> modeval`` (nm, float32 (n_modes,)) measuring elsewhere (an oracle), or None for a
frame without a measurement (the DM holds)."""

DIVERGED_NM = 1e4
"""A residual above this (nm rms) stops the run as diverged."""


@dataclass
class LoopResult:
    strehl_short: list[float] = field(default_factory=list)
    strehl_long: float = 0.0
    resid_rms_nm: list[float] = field(default_factory=list)
    """Piston-removed residual rms on the science path (WFS path + ``science_opd_nm``) per frame after settling."""
    open_loop_rms_nm: list[float] = field(default_factory=list)
    diverged: bool = False
    inband_rms_nm: list[float] = field(default_factory=list)
    """rms of the residual's controlled-mode part per recorded frame (orthonormal modes: the coefficient norm)."""
    oob_rms_nm: list[float] = field(default_factory=list)
    """rms of the open-loop turbulence outside the controlled modes (the fitting error) per recorded frame."""
    resid_modes: np.ndarray | None = None
    open_modes: np.ndarray | None = None
    meas_modes: np.ndarray | None = None
    skipped_frames: int = 0
    """Frames without a measurement (no flux: the daemon's LowFluxError; a refused engine output): the DM holds."""
    trips: list[str] = field(default_factory=list)
    """Interlock trips of the kernel (none when disarmed, but a NaN/Inf engine output)."""
    dm_commands: np.ndarray | None = None
    """(frames, n_act, n_act) float32: the DM command of every frame (``record_dm``), what the DM stream shows."""
    petal_rms_nm: list[float] = field(default_factory=list)
    """Segmented (ELT-toy) pupil: rms over the six petals of their mean residual, piston removed, per frame."""
    open_loop_petal_rms_nm: list[float] = field(default_factory=list)
    """The same of the open-loop turbulence (+ low-wind effect), every ``strehl_every`` frames."""
    predictor: dict | None = None
    """``predict_at``: the fit's summary (:meth:`rtc.daemon.loop.predictor.FitReport.summary`)."""

    def summary(self) -> dict[str, Any]:
        res = float(np.median(self.resid_rms_nm)) if self.resid_rms_nm and not self.diverged else math.inf
        ol = float(np.median(self.open_loop_rms_nm)) if self.open_loop_rms_nm else math.nan
        return {"strehl_short_median": float(np.median(self.strehl_short)) if self.strehl_short else 0.0,
                "strehl_long": 0.0 if self.diverged else float(self.strehl_long), "resid_rms_nm_median": res,
                "open_loop_rms_nm_median": ol, "diverged": self.diverged, "skipped_frames": self.skipped_frames,
                "closes": bool(not self.diverged and res < ol),
                **({"petal_rms_nm_median": float(np.median(self.petal_rms_nm)) if not self.diverged else math.inf,
                    "petal_rms_nm_p95": float(np.percentile(self.petal_rms_nm, 95)) if not self.diverged
                    else math.inf,
                    "open_loop_petal_rms_nm_median": float(np.median(self.open_loop_petal_rms_nm))
                    if self.open_loop_petal_rms_nm else math.nan} if self.petal_rms_nm else {})}


def engine_reconstructor(engine: Any) -> Reconstructor:
    """The daemon's path: the engine with its own preprocessing constants, run by the frame kernel."""
    return EngineSensor(engine)


def oracle_reconstructor(bench: Any, n_modes: int) -> Reconstructor:
    """A perfect, noiseless, linear sensor: the controlled-mode coefficients of the exposure-mean residual."""
    def reconstruct(frame: Any) -> np.ndarray:
        return bench.modes.project(frame.residual_opd_nm)[:n_modes]

    return reconstruct


class EngineSensor:
    """The WFS camera frame through preprocessing and ``engine``: in :func:`simulate`, the kernel runs both (the
    daemon's path); called directly (``sensor(sim_frame)``, the optical-gain probes), the same two steps with
    buffers of its own: modeval (reused buffer), or None for a frame without flux."""

    def __init__(self, engine: Any) -> None:
        self.engine = engine
        self._pre = None
        self._x = np.empty(engine.input_shape, np.float32)
        self._y = np.empty(engine.n_modes, np.float32)

    def __call__(self, frame: Any) -> np.ndarray | None:
        from engines import LowFluxError, Preprocessor

        if self._pre is None:
            self._pre = Preprocessor(self.engine.metadata.preprocess)
        try:
            self._pre.run(frame.raw, out=self._x)
        except LowFluxError:
            return None  # the daemon skips a frame without flux and holds the DM
        self.engine.run(self._x, out=self._y)
        return self._y


def _petal_weights(bench: Any) -> np.ndarray | None:
    """(6, N, N) float32 petal indicators over the pupil mask, each normalised to unit sum (None: not ELT-toy)."""
    if getattr(getattr(bench.cfg, "telescope", None), "pupil", "") != "elt_toy":
        return None
    from sim_hw.pupils import petal_masks

    w = (petal_masks(bench.n, bench.cfg.telescope.diameter_m) & bench.mask).astype(np.float32)
    return w / w.sum(axis=(1, 2), keepdims=True)


def petal_rms_nm(opd_nm: np.ndarray, weights: np.ndarray) -> float:
    """rms over the petals of each petal's mean OPD, their mean removed (the differential petal piston)."""
    p = np.tensordot(weights, np.asarray(opd_nm, np.float32), axes=2).astype(np.float64)
    return float(np.sqrt(np.mean((p - p.mean()) ** 2)))


def simulate(bench: Any, modulated: bool, reconstruct: Reconstructor, n_modes: int, *, gain: float = 0.0,
             leak: float = 0.01, gain_factors: np.ndarray | None = None, frames: int = 2000, settle: int = 500,
             record: bool = False, strehl_every: int = 10, zeropoint: np.ndarray | None = None,
             science_opd_nm: np.ndarray | None = None, tracker: Any = None, loop_cfg: Any = None,
             record_dm: bool = False, predict_at: int | None = None) -> LoopResult:
    """Run the loop for ``frames`` frames; Strehl and statistics over the frames after ``settle``.

    ``zeropoint`` (nm per mode) is the controller's target for the measurement; ``science_opd_nm`` ((N, N) nm) is
    added to the residual on the science camera only. Both None: the plain loop. ``tracker``
    (:class:`rtc.offline.og_tracking.DitherTracker`) puts its dither on the kernel's probe, is fed the
    reconstruction and the command, and replaces the zeropoint whenever one of its windows ends. ``loop_cfg``
    (a :class:`rtc.daemon.process.config.LoopConfig`): the kernel of that loop (its controller, interlocks,
    DM stroke, and the operator's tools it turns on: optical-gain tracking, pseudo-open loop and predictor, run
    in the kernel as in the daemon; ``gain`` and ``leak`` are then the config's); ``record_dm``: keep every
    frame's DM command. ``predict_at``: the daemon's predictive control (``[predictor]`` defaults, the bench's
    delay) on the pseudo-open loop of the frames before this one, fitted at this frame (``rtc ctl predictor fit``)
    and driving from the next (``predictor on``); its fit's summary in :attr:`LoopResult.predictor`.
    """
    from sim_hw.science import residual_rms_nm
    from sim_hw.timeline import Timeline

    kernel = _kernel(bench, reconstruct, n_modes, gain, leak, loop_cfg)
    ctrl = kernel.controller
    if predict_at is not None:
        _attach_predictor(kernel, bench, n_modes, predict_at)
    if tracker is not None and kernel.og is not None:
        raise ValueError("simulate: tracker= and the loop config's og_tracking.enabled both dither the loop; "
                         "give one")
    # the designed gain factors and zeropoint: the kernel's tools ([og_tracking], [modal_gains], [predictor] of
    # loop_cfg) compensate them for the optical gains as the daemon does
    if gain_factors is not None:
        kernel.set_controller("gain_factors", np.asarray(gain_factors, np.float32))
    if zeropoint is not None:
        kernel.set_controller("zeropoint", np.asarray(zeropoint, np.float32))
    ncpa = None if science_opd_nm is None else np.asarray(science_opd_nm, np.float32) * bench.mask
    petals = _petal_weights(bench)
    ctrl.loop_on()
    tl = Timeline(bench, modulated)
    sci = bench.science
    sci.reset()
    out = LoopResult()
    out.trips = kernel_trips = []
    kernel.tripped = kernel_trips.append
    keep = frames - settle
    if record:
        out.resid_modes = np.zeros((keep, n_modes), np.float32)
        out.open_modes = np.zeros((keep, n_modes), np.float32)
        out.meas_modes = np.zeros((keep, n_modes), np.float32)
    if record_dm:
        out.dm_commands = np.zeros((frames,) + kernel.channels.total.shape, np.float32)
    engine_sensor = isinstance(reconstruct, EngineSensor)
    for k in range(frames):
        if k == predict_at:
            report = kernel.predictor.fit(kernel.ring.latest(predict_at))
            kernel.predictor.set_enabled(True)
            out.predictor = report.summary()
        f = tl.next_frame()
        if tracker is not None:
            kernel.probe = tracker.probe(f.index)
        if engine_sensor:
            kernel.step(f.raw)
        else:
            kernel.step_modes(reconstruct(f))
        y = kernel.modeval if kernel.engine_ok else None
        if y is None:
            out.skipped_frames += 1
        if tracker is not None:
            cmd = ctrl.cmd + kernel.probe
            if tracker.observe(f.index, y, cmd):
                kernel.set_controller("zeropoint", tracker.zeropoint)
        tl.submit(kernel.channels.total, f.index)
        if record_dm:
            out.dm_commands[k] = kernel.channels.total
        if not math.isfinite(f.residual_rms_nm) or f.residual_rms_nm > DIVERGED_NM:
            out.diverged = True
            break
        if k < settle:
            continue
        if ncpa is None:
            _, s = sci.accumulate(f.residual_opd_nm, with_strehl=k % strehl_every == 0)
            out.resid_rms_nm.append(f.residual_rms_nm)
        else:
            science = f.residual_opd_nm + ncpa
            _, s = sci.accumulate(science, with_strehl=k % strehl_every == 0)
            out.resid_rms_nm.append(residual_rms_nm(science, bench.mask))
        if petals is not None:
            out.petal_rms_nm.append(petal_rms_nm(f.residual_opd_nm, petals))
        if record or k % strehl_every == 0:
            atm = bench.atmosphere
            ol = atm.opd_nm(f.t_center_s) * bench.mask if atm is not None else np.zeros_like(f.residual_opd_nm)
            ol_rms = residual_rms_nm(ol, bench.mask)
            if k % strehl_every == 0:
                out.strehl_short.append(s)
                out.open_loop_rms_nm.append(ol_rms)
                if petals is not None:
                    out.open_loop_petal_rms_nm.append(petal_rms_nm(ol, petals))
            if record:
                i = k - settle
                out.resid_modes[i] = bench.modes.project(f.residual_opd_nm)[:n_modes]
                out.open_modes[i] = bench.modes.project(ol)[:n_modes]
                out.meas_modes[i] = y
                out.inband_rms_nm.append(float(np.linalg.norm(out.resid_modes[i])))
                inband = out.open_modes[i]
                out.oob_rms_nm.append(math.sqrt(max(ol_rms**2 - float(inband @ inband), 0.0)))
    out.strehl_long = sci.strehl_long
    return out


def _attach_predictor(kernel: Any, bench: Any, n_modes: int, frames: int) -> None:
    """The daemon's pseudo-open loop, a ring of ``frames`` and an unfitted predictor, on the bench's delay."""
    from rtc.daemon.loop.modal_gains import PseudoOpenLoop
    from rtc.daemon.loop.pol_ring import PolRing
    from rtc.daemon.loop.predictor import Predictor, PredictorConfig

    if kernel.pol is not None:
        raise ValueError("simulate: predict_at= and a loop config with a POL ring both attach a predictor; give one")
    t = bench.cfg.timing
    kernel.attach_pol(PseudoOpenLoop(n_modes, delay_frames=t.loop_delay_frames, substeps=t.substeps),
                      PolRing(frames, n_modes),
                      Predictor(n_modes, PredictorConfig(delay_frames=t.loop_delay_frames, substeps=t.substeps)))


def _kernel(bench: Any, reconstruct: Reconstructor, n_modes: int, gain: float, leak: float, loop_cfg: Any):
    """The frame kernel of one run: the loop config's, or a sweep's (see the module docstring)."""
    from engines import Preprocessor
    from rtc.daemon.loop.controller import ModalController
    from rtc.daemon.loop.dm_channels import DmChannels
    from rtc.daemon.loop.engine_slot import EngineSlot
    from rtc.daemon.loop.kernel import FrameKernel
    from rtc.daemon.loop.safety import SafetyMonitor
    from rtc.daemon.process.config import SafetyConfig

    m2c = np.ascontiguousarray(np.asarray(bench.modes.m2c, np.float32)[:, :n_modes])
    if isinstance(reconstruct, EngineSensor):
        engine = reconstruct.engine
        if loop_cfg is not None:
            from rtc.daemon.loop.models import build_preprocessor

            def make_pre(e):
                return build_preprocessor(loop_cfg, e, {})
        else:
            def make_pre(e):
                return Preprocessor(e.metadata.preprocess)
        slot = EngineSlot(engine, "offline", make_pre)
    else:
        slot = EngineSlot(_NoEngine((1,), n_modes), "oracle", lambda e: None)
    if loop_cfg is not None:
        return FrameKernel.from_config(loop_cfg, slot, m2c)
    ctrl = ModalController(n_modes, gain=gain, leak=leak, limit=DIVERGED_NM)
    disarmed = SafetyConfig(enabled=False, divergence_frames=0)
    n_act = bench.dm.n_act
    return FrameKernel(slot, ctrl, SafetyMonitor(disarmed, n_modes), m2c, DmChannels((n_act, n_act)))


@dataclass(frozen=True)
class _NoEngine:
    """The engine slot's occupant when the modes are measured elsewhere (an oracle sensor)."""

    input_shape: tuple
    n_modes: int
