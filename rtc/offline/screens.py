"""Random power-law wavefronts drawn directly in the controlled modal space (training data and evaluation).

Where it sits: the first stage of :mod:`rtc.offline.datagen` and :mod:`rtc.offline.evaluate`. A wavefront is a coefficient
vector ``a`` (nm, on sim_hw's orthonormal modal basis) whose modes are weighted by their spatial frequency so that
the phase PSD follows ``k**index``; its L2 norm is the wavefront rms in nm (docs/architecture.md, units), so the
network's target ``y = a`` is known exactly. An optional out-of-band residual (orthogonal to every mode, so it
does not change ``y``) stands in for what the DM cannot make.

Pure numpy; no sim_hw import (the caller passes the basis arrays).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "mode_frequencies",
    "draw_log_uniform",
    "power_law_coefficients",
    "out_of_band_residual",
    "out_of_band_residuals",
]

# Floor on the frequency used for weighting (cycles/pupil): keeps tip/tilt-like modes (whose measured frequency
# is ~0.5-1 c/p because of the pupil edge) from getting unbounded weights at steep indices.
_MIN_FREQ_CPP = 0.5


def mode_frequencies(phase: np.ndarray, pupil: np.ndarray) -> np.ndarray:
    """Spatial frequency of each mode, cycles per pupil diameter.

    The median frequency of the mode's power spectrum (half the power lies below it), on a 2x zero-padded FFT.
    For a Fourier mode of k cycles/pupil this returns ~k. The median, not the rms: the pupil edge gives the
    spectrum 1/k^2 tails that make any k^2-weighted mean grow with the grid size.

    Parameters
    ----------
    phase : ndarray, shape (n_modes, N, N)
        Mode OPD maps (nm per nm of coefficient), zero outside the pupil.
    pupil : ndarray, shape (N, N)
        Pupil transmission; its extent along x defines the diameter D in pixels.

    Returns
    -------
    ndarray, shape (n_modes,), float64
        Frequencies in cycles/pupil, at least 0.5.
    """
    phase = np.asarray(phase)
    if phase.ndim != 3:
        raise ValueError(f"mode phase maps: expected shape (n_modes, N, N), got {phase.shape}")
    n = phase.shape[-1]
    cols = np.flatnonzero(np.asarray(pupil).max(axis=0) > 0)
    diameter_px = float(cols[-1] - cols[0] + 1) if cols.size else float(n)
    m = 2 * n
    f = np.fft.fftfreq(m) * diameter_px  # cycles per pupil diameter
    k = np.hypot(f[:, None], f[None, :]).ravel()
    order = np.argsort(k, kind="stable")
    k_sorted = k[order]
    out = np.empty(phase.shape[0])
    for i in range(0, phase.shape[0], 64):  # batches bound the memory of the padded FFTs
        spec = np.abs(np.fft.fft2(phase[i : i + 64].astype(np.float32), s=(m, m))) ** 2
        cum = np.cumsum(spec.reshape(spec.shape[0], -1)[:, order], axis=1)
        half = np.argmax(cum >= 0.5 * cum[:, -1:], axis=1)
        out[i : i + 64] = k_sorted[half]
    return np.maximum(out, _MIN_FREQ_CPP)


def draw_log_uniform(rng: np.random.Generator, lo: float, hi: float, n: int) -> np.ndarray:
    """``n`` values log-uniform in [lo, hi] (lo = hi gives a constant)."""
    if not 0 < lo <= hi:
        raise ValueError(f"log-uniform range: need 0 < lo <= hi, got ({lo}, {hi})")
    return np.exp(rng.uniform(np.log(lo), np.log(hi), size=n))


def power_law_coefficients(
    rng: np.random.Generator, freqs_cpp: np.ndarray, rms_nm: np.ndarray, index: np.ndarray,
    corner_cpp: np.ndarray | None = None,
) -> np.ndarray:
    """Gaussian modal coefficients with PSD ``k**index``, each row scaled to exactly ``rms_nm``.

    With ``corner_cpp`` (per sample, cycles/pupil; 0 = open loop) the PSD is multiplied by the rejection of an
    integrator on frozen-flow turbulence, ``k**2 / (k**2 + corner**2)``: a closed-loop residual, ``k**(index+2)``
    (flat or rising) below the corner, the open-loop power law above it.

    Parameters
    ----------
    rng : numpy Generator
    freqs_cpp : ndarray, shape (n_modes,)
        Mode spatial frequencies, cycles/pupil (:func:`mode_frequencies`).
    rms_nm : ndarray, shape (n,)
        Wavefront rms of each sample, nm (= L2 norm of the row on an orthonormal basis).
    index : ndarray, shape (n,)
        PSD power-law index per sample (e.g. in [-3, -1]); mode std is ``k**(index/2)``.

    Returns
    -------
    ndarray, shape (n, n_modes), float64, nm
    """
    rms_nm = np.asarray(rms_nm, dtype=np.float64)
    index = np.asarray(index, dtype=np.float64)
    weights = np.asarray(freqs_cpp, dtype=np.float64)[None, :] ** (index[:, None] / 2.0)
    if corner_cpp is not None:
        k = np.asarray(freqs_cpp, dtype=np.float64)[None, :]
        weights = weights / np.sqrt(1.0 + (np.asarray(corner_cpp, dtype=np.float64)[:, None] / k) ** 2)
    a = rng.standard_normal(weights.shape) * weights
    norm = np.linalg.norm(a, axis=1, keepdims=True)
    return a * (rms_nm[:, None] / np.maximum(norm, 1e-300))


def out_of_band_residual(
    rng: np.random.Generator, phase: np.ndarray, pupil: np.ndarray, rms_nm: float
) -> np.ndarray:
    """One map of :func:`out_of_band_residuals`: shape (N, N), float32, nm (zero outside the pupil)."""
    return out_of_band_residuals(rng, phase, pupil, np.array([rms_nm]))[0]


def out_of_band_residuals(
    rng: np.random.Generator, phase: np.ndarray, pupil: np.ndarray, rms_nm: np.ndarray
) -> np.ndarray:
    """White OPD maps with every modal component removed, each scaled to its ``rms_nm`` over the pupil.

    Projection uses the orthonormality of the basis (unit rms over the pupil pixels): ``c_i = mean(phase_i w)``,
    for all maps at once in float32 (two GEMMs over the pupil pixels: ~1 ms a map at MagAO-X size, where a
    per-map float64 projection cost ~70 ms).

    Returns
    -------
    ndarray, shape (n, N, N), float32, nm (zero outside the pupil)
    """
    mask = np.asarray(pupil) > 0
    rms_nm = np.asarray(rms_nm, dtype=np.float64).reshape(-1)
    out = np.zeros((rms_nm.size, *mask.shape), np.float32)
    n_pix = int(mask.sum())
    if n_pix == 0 or not np.any(rms_nm > 0):
        return out
    flat = np.ascontiguousarray(np.asarray(phase)[:, mask], dtype=np.float32)  # (n_modes, n_pix)
    w = rng.standard_normal((rms_nm.size, n_pix), dtype=np.float32)
    w -= ((w @ flat.T) / n_pix) @ flat
    rms = np.sqrt(np.mean(np.square(w, dtype=np.float64), axis=1))
    w *= (rms_nm / np.maximum(rms, 1e-30)).astype(np.float32)[:, None]
    out[:, mask] = w
    return out
