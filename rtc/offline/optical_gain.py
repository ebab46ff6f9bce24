"""Modal optical gains of a pyramid + reconstructor at its closed-loop working point, by push-pull probing.

Where it sits: used by :mod:`rtc.offline.robustness` (``--og-compensation``) to scale the NCPA zeropoint. A
pyramid's response to a mode shrinks when the rest of the wavefront is not flat (the residual spreads the PSF
over the pyramid's faces), so a reconstructor calibrated around a flat wavefront under-reads at the closed-loop
working point: ``measured_i ~ g_i true_i`` with ``g_i < 1``. A loop driven to ``modeval = zeropoint`` therefore
holds ``true = zeropoint / g``; a zeropoint of ``g_i offset_i`` puts the WFS path at ``offset``.

Method, as a real system probes it (modal dithering), here on the simulator's truth: residual OPD maps are taken
from a short closed loop at the working point (:func:`working_point_maps`, through
:func:`rtc.offline.loopsim.simulate`, so the same controller, delay and zeropoint); around each map every mode is
pushed and pulled by ``eps_nm`` and ``g_i = (m+_i - m-_i) / (2 eps)`` (:func:`estimate`), averaged over the maps.
The push-pull cancels the even (quadratic) part of the response, so ``eps_nm`` only has to be small against the
sensor's range, not against noise. Frames are noiseless by default: the gain is the slope of the *mean*
measurement, which photon noise does not change for a linear reconstructor and which a real system reaches by
long lock-in averaging; ``noisy=True`` exposes every probe frame with the bench's camera (at the bench's
magnitude) instead, to see the CNN's response to noisy inputs (a nonlinear reconstructor's mean can move with
noise) at the price of a noisier estimate.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

__all__ = ["OpticalGains", "estimate", "working_point_maps", "GAIN_FLOOR", "GAIN_CEIL"]

Reconstructor = Callable[[Any], np.ndarray]

GAIN_FLOOR, GAIN_CEIL = 0.05, 2.0
"""Bounds for :meth:`OpticalGains.clipped`: a probe that reads ~0 or a negative slope (a mode the reconstructor
does not see at this working point) must not flip or zero that mode's zeropoint."""


@dataclass
class OpticalGains:
    gains: np.ndarray
    """(n_modes,) mean of ``(m+_i - m-_i) / 2 eps`` over the maps."""
    spread: np.ndarray
    """(n_modes,) standard deviation of the per-map estimates (the working point's scatter, plus noise if noisy)."""
    jacobian: np.ndarray
    """(n_modes, n_modes) mean ``d measured_j / d true_i`` (row ``i``: the probe of mode ``i``); diagonal = gains."""
    eps_nm: float
    n_maps: int
    map_rms_nm: float
    """Mean piston-removed rms (nm) of the residual maps probed (the working point)."""
    noisy: bool

    def clipped(self) -> np.ndarray:
        return np.clip(self.gains, GAIN_FLOOR, GAIN_CEIL)

    def summary(self) -> dict[str, Any]:
        g = self.gains
        return {"og_mean": round(float(np.mean(g)), 4), "og_min": round(float(np.min(g)), 4),
                "og_max": round(float(np.max(g)), 4), "og_spread_mean": round(float(np.mean(self.spread)), 4),
                "og_eps_nm": self.eps_nm, "og_maps": self.n_maps, "og_map_rms_nm": round(self.map_rms_nm, 2),
                "og_noisy": self.noisy}


def _frame(raw: np.ndarray, opd: np.ndarray) -> Any:
    from sim_hw.timeline import SimFrame

    # what a reconstructor reads: the raw frame (engines) or the true residual (the oracle)
    return SimFrame(0, 0.0, raw, opd, float("nan"), -1)


def estimate(bench: Any, modulated: bool, reconstruct: Reconstructor, n_modes: int, maps: np.ndarray, *,
             eps_nm: float = 10.0, noisy: bool = False, rng: np.random.Generator | None = None) -> OpticalGains:
    """Push-pull every controlled mode by ``eps_nm`` around each residual OPD map ((R, N, N) nm or (N, N))."""
    from sim_hw.science import residual_rms_nm

    if not eps_nm > 0:
        raise ValueError(f"eps_nm must be > 0 (got {eps_nm})")
    maps = np.asarray(maps, np.float32).reshape(-1, bench.n, bench.n) * bench.mask
    if not len(maps):
        raise ValueError("no residual map to probe")
    rng = rng if rng is not None else np.random.default_rng(0)
    wfs = bench.wfs(modulated)
    probes = np.float32(eps_nm) * np.asarray(bench.modes.phase[:n_modes], np.float32)
    jac = np.zeros((len(maps), n_modes, n_modes), np.float64)
    for r, base in enumerate(maps):
        for i, probe in enumerate(probes):
            m = []
            for opd in (base + probe, base - probe):
                raw = wfs.frame(opd)
                if noisy:
                    raw = bench.camera.expose(raw, rng)
                m.append(np.array(reconstruct(_frame(raw, opd)), np.float64))   # copy: engines reuse their buffer
            jac[r, i] = (m[0] - m[1]) / (2.0 * eps_nm)
    diag = jac[:, np.arange(n_modes), np.arange(n_modes)]
    rms = float(np.mean([residual_rms_nm(m, bench.mask) for m in maps]))
    return OpticalGains(diag.mean(axis=0), diag.std(axis=0), jac.mean(axis=0), float(eps_nm), len(maps), rms, noisy)


def working_point_maps(bench: Any, modulated: bool, reconstruct: Reconstructor, n_modes: int, *, gain: float,
                       leak: float = 0.01, zeropoint: np.ndarray | None = None, n_maps: int = 8, settle: int = 200,
                       every: int = 25, gain_factors: np.ndarray | None = None) -> np.ndarray:
    """Residual OPD maps (R, N, N) nm of the WFS path of a short closed loop, one every ``every`` frames after
    ``settle`` (decorrelated by the wind); fewer than ``n_maps`` (possibly none) if the loop diverges.
    ``gain_factors``: per-mode factors of ``gain`` (a loop whose gains were compensated)."""
    from rtc.offline.loopsim import simulate

    kept: list[np.ndarray] = []
    calls = [0]

    def recording(frame: Any) -> np.ndarray:
        k = calls[0] - settle
        calls[0] += 1
        if k >= 0 and k % every == 0 and len(kept) < n_maps:
            kept.append(np.array(frame.residual_opd_nm, np.float32))
        return reconstruct(frame)

    simulate(bench, modulated, recording, n_modes, gain=gain, leak=leak, frames=settle + every * (n_maps - 1) + 1,
             settle=settle, zeropoint=zeropoint, strehl_every=every, gain_factors=gain_factors)
    return np.stack(kept) if kept else np.zeros((0, bench.n, bench.n), np.float32)
