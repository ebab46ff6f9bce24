"""Interlocks of the loop: the checks that open it, each with a reason the operator can read.

Chain: after the engine and the controller of every frame, :meth:`SafetyMonitor.check_frame` looks at
the engine output, the clipped modes, the DM sum and the overrun streak; on a trigger timeout the loop calls
:meth:`SafetyMonitor.check_timeout`, on a frame the preprocessor rejects for low flux (``LowFluxError``,
threshold ``max(model min_flux, safety.flux_min)``) :meth:`SafetyMonitor.check_low_flux`. A non-None reason
makes the loop open, log it and count it; the checks themselves never raise and never allocate per frame.
"""

from __future__ import annotations

import collections
import logging
import math
import time

import numpy as np

from rtc.daemon.config import SafetyConfig

__all__ = ["SafetyMonitor", "Trip"]

log = logging.getLogger(__name__)

Trip = collections.namedtuple("Trip", "time_s frame reason")


class SafetyMonitor:
    """Evaluates the interlocks of :class:`~rtc.daemon.config.SafetyConfig` for ``n_modes`` modes.

    Attributes
    ----------
    enabled : bool
        Interlocks armed (settable at run time as the ``safety`` parameter).
    flux_min : float
        Raw-frame flux threshold, ADU per frame (0: off).
    max_modes_at_limit : int
        Clipped modes tolerated in one frame.
    trips : deque of Trip
        The last 100 trips (time, frame count, reason).
    """

    def __init__(self, cfg: SafetyConfig, n_modes: int) -> None:
        self.cfg = cfg
        self.enabled = cfg.enabled
        self.flux_min = cfg.flux_min
        self.max_modes_at_limit = cfg.max_modes_at_limit if cfg.max_modes_at_limit >= 0 else max(1, n_modes // 2)
        self.max_saturated = cfg.max_saturated
        self.overrun_frames = cfg.overrun_frames if cfg.overrun_us > 0 else 0
        self.trips: collections.deque[Trip] = collections.deque(maxlen=100)
        self.trip_count = 0

    def check_frame(self, modeval: np.ndarray, n_clipped: int, n_saturated: int,
                    consecutive_overruns: int) -> str | None:
        """Reason to open the loop for this frame, or None.

        Parameters
        ----------
        modeval : float32 (n_modes,)
            Engine output, nm.
        n_clipped : int
            Modes clipped by the controller this frame.
        n_saturated : int
            DM actuators at or beyond the stroke.
        consecutive_overruns : int
            Current streak of frames over the processing budget.
        """
        if not math.isfinite(float(np.dot(modeval, modeval))):
            return "engine output contains NaN or Inf"
        return self.check_limits(n_clipped, n_saturated, consecutive_overruns)

    def check_limits(self, n_clipped: int, n_saturated: int, consecutive_overruns: int) -> str | None:
        """:meth:`check_frame` without the NaN/Inf test, for a caller that already ran :meth:`nonfinite`."""
        if not self.enabled:
            return None
        if n_clipped > self.max_modes_at_limit:
            return f"{n_clipped} modes at their limit (> max_modes_at_limit {self.max_modes_at_limit})"
        if n_saturated > self.max_saturated:
            return f"DM saturation: {n_saturated} actuators at stroke (> safety.max_saturated {self.max_saturated})"
        if self.overrun_frames and consecutive_overruns >= self.overrun_frames:
            return (f"sustained overrun: {consecutive_overruns} consecutive frames over "
                    f"safety.overrun_us {self.cfg.overrun_us:g} µs")
        return None

    @staticmethod
    def nonfinite(modeval: np.ndarray) -> str | None:
        """'engine output contains NaN or Inf' when it does (checked armed or not), else None."""
        # one dot product: NaN or Inf anywhere (or an absurd 1e19 nm) makes it non-finite
        if not math.isfinite(float(np.dot(modeval, modeval))):
            return "engine output contains NaN or Inf"
        return None

    def check_low_flux(self, flux: float) -> str | None:
        """Reason to open the loop after a frame the preprocessor rejected for low flux (ADU), or None."""
        if not math.isfinite(flux):
            return f"WFS frame contains NaN or Inf (flux {flux})"
        if self.enabled:
            return f"flux {flux:.4g} ADU at or below the minimum (safety.flux_min {self.flux_min:.4g})"
        return None

    def check_timeout(self, timeout_s: float) -> str | None:
        """Reason to open the loop after a trigger timeout while closed, or None."""
        if self.enabled and self.cfg.trip_on_timeout:
            return f"no frame within the trigger timeout ({timeout_s * 1e3:.0f} ms)"
        return None

    def record(self, frame: int, reason: str) -> Trip:
        """Remember and log a trip (the loop has opened)."""
        trip = Trip(time.time(), frame, reason)
        self.trips.append(trip)
        self.trip_count += 1
        log.warning("safety: loop opened at frame %d: %s", frame, reason)
        return trip
