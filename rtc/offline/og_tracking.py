"""Optical gains tracked during a closed-loop run by modal dithering, for the NCPA zeropoint.

Where it sits: used by :func:`rtc.offline.loopsim.simulate` (``tracker=``) through ``rtc eval robustness
--og-tracking``; :mod:`rtc.offline.optical_gain` measures the same gains once, before closing, by push-pull on
the simulator's truth. Here nothing but loop telemetry is used, as on a bench: a few modes carry a small sinusoid
added to the DM command (each its own frequency, a whole number of cycles per window), and at the end of each
window the reconstructed coefficient of a probed mode, demodulated at its frequency, is divided by the demodulated
DM command of that mode. With ``y = g (turbulence - H c)`` (``H`` the command-to-exposure transfer of the loop
delay) and the turbulence negligible at the probe frequency, ``|Y / C| = g |H|`` whatever the controller does with
the probe, so ``g = |Y| / (|C| |H|)``. Unprobed modes take the gain interpolated over the mode index (the gains
vary smoothly with spatial frequency, the order of the basis); each window's estimate is blended into the running
one (``blend``) and the zeropoint becomes ``clip(g) * offset``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from conftree import bounds
from rtc.offline.optical_gain import GAIN_CEIL, GAIN_FLOOR
from sim_hw.timeline import apply_substep

__all__ = ["TrackingConfig", "DitherTracker", "delay_transfer"]


@dataclass(frozen=True)
class TrackingConfig:
    """The dither: how many modes, how strong, how fast."""

    probes: int = field(default=10, metadata=bounds(1))
    """Modes dithered, log-spaced over the mode index (the first mode always)."""
    amplitude_nm: float = field(default=5.0, metadata=bounds(0.0, 100.0, lo_open=True))
    """Sinusoid amplitude on each probed mode (nm; rms amplitude / sqrt 2)."""
    window: int = field(default=400, metadata=bounds(16))
    """Frames per estimate (400 = 0.2 s at 2 kHz)."""
    band: tuple[float, float] = (0.35, 0.48)
    """Probe frequencies, as fractions of the frame rate: near Nyquist the integrator attenuates the dither
    (its rejection peaks near 0.15-0.25 of the rate and amplifies it there) and the turbulence has little power."""
    blend: float = field(default=0.5, metadata=bounds(0.0, 1.0, lo_open=True))
    """Weight of a new window's estimate in the running gains."""


def delay_transfer(omega: np.ndarray, delay_frames: float, substeps: int) -> np.ndarray:
    """Command-to-exposure transfer at ``omega`` (rad per frame) of the sim's timing: each of exposure 0's
    ``substeps`` sub-steps sees the newest command applied by then (:func:`sim_hw.timeline.apply_substep`), and the
    exposure averages them."""
    omega = np.asarray(omega, np.float64)
    lags = []
    for q in range(substeps):
        k = -1  # the newest command from before exposure 0 that applies by sub-step q
        while apply_substep(k, delay_frames, substeps) > q:
            k -= 1
        lags.append(-k)
    return np.mean([np.exp(-1j * omega * lag) for lag in lags], axis=0)


class DitherTracker:
    """Dithers ``cfg.probes`` modes, estimates their optical gains every ``cfg.window`` frames, and keeps the
    zeropoint ``clip(g) offset`` up to date.

    Parameters
    ----------
    n_modes : int
    offset : (n_modes,) array
        The WFS-path offset the zeropoint must make the loop reach (nm per mode).
    cfg : TrackingConfig
    delay_frames, substeps : float, int
        The loop timing (``timing.loop_delay_frames``, ``timing.substeps`` of the sim config).
    initial_gains : (n_modes,) array, optional
        Start value of the gains (default 1: the plain zeropoint until the first window ends).
    """

    def __init__(self, n_modes: int, offset: np.ndarray, cfg: TrackingConfig, *, delay_frames: float = 1.5,
                 substeps: int = 2, initial_gains: np.ndarray | None = None) -> None:
        self.cfg = cfg
        self.n = int(n_modes)
        self.offset = np.asarray(offset, np.float64).reshape(self.n)
        idx = np.unique(np.round(np.geomspace(1, self.n, min(cfg.probes, self.n))).astype(int) - 1)
        self.modes = idx
        lo, hi = cfg.band
        bins = np.unique(np.round(np.linspace(lo, hi, len(idx)) * cfg.window).astype(int))
        if len(bins) < len(idx):
            raise ValueError(f"og tracking: {len(idx)} probes need distinct frequency bins in {lo:g}-{hi:g} of the "
                             f"frame rate; a window of {cfg.window} frames gives {len(bins)}")
        self.omega = 2 * np.pi * bins / cfg.window          # rad per frame: whole cycles per window
        self.h = np.abs(delay_transfer(self.omega, delay_frames, substeps))
        self.gains = (np.ones(self.n) if initial_gains is None
                      else np.asarray(initial_gains, np.float64).reshape(self.n).copy())
        self.history: list[dict] = []
        self._y = np.zeros(len(idx), complex)
        self._c = np.zeros(len(idx), complex)
        self._count = 0
        self._probe = np.zeros(self.n, np.float32)

    @property
    def zeropoint(self) -> np.ndarray:
        """(n_modes,) float32: ``clip(g) * offset``."""
        return (np.clip(self.gains, GAIN_FLOOR, GAIN_CEIL) * self.offset).astype(np.float32)

    def probe(self, k: int) -> np.ndarray:
        """The dither to add to the modal DM command computed from frame ``k`` (nm per mode)."""
        self._probe[self.modes] = self.cfg.amplitude_nm * np.sin(self.omega * k)
        return self._probe

    def observe(self, k: int, measured: np.ndarray | None, command: np.ndarray) -> bool:
        """Feed frame ``k``'s reconstruction (None: skipped frame) and the modal command sent from it (probe
        included); True when a window just ended and :attr:`zeropoint` changed."""
        phasor = np.exp(-1j * self.omega * k)
        if measured is not None:
            self._y += np.asarray(measured, np.float64)[self.modes] * phasor
        self._c += np.asarray(command, np.float64)[self.modes] * phasor
        self._count += 1
        if self._count < self.cfg.window:
            return False
        c = np.abs(self._c)
        est = np.where(c > 0, np.abs(self._y) / np.maximum(c * self.h, 1e-30), np.nan)
        ok = np.isfinite(est)
        self._y[:] = self._c[:] = 0.0
        self._count = 0
        if not ok.any():
            return False
        new = np.interp(np.arange(self.n), self.modes[ok], est[ok])
        b = self.cfg.blend
        self.gains = (1 - b) * self.gains + b * new
        self.history.append({"frame": int(k), "probed_gains": [round(float(g), 3) for g in est],
                             "mean_gain": round(float(np.mean(self.gains)), 4)})
        return True
