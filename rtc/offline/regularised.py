"""A regularised (MMSE-style) linear reconstructor for the sweeps: the shipped one's interaction, a noise weight
and a turbulence prior.

Where it sits: behind ``rtc eval closed-loop --mmse A ...`` (:mod:`rtc.offline.closed_loop`), which gives every
linear system this knob as it gives every system its gain. From the shipped control matrix ``R0`` (a
truncated-SVD inverse of the push-pull interaction matrix) the interaction matrix is ``D = pinv(R0)``; then

    R_a = (D^T W D + a s L^-1)^-1 D^T W

with ``W = diag(1 / (reference + floor))`` the photon-noise weight of each engine-input pixel (its variance grows
with the flat-wavefront intensity there), ``L = diag(prior)`` the open-loop turbulence variance of each mode on
the bench (:func:`modal_prior`, normalised to mean 1) and ``s = trace(D^T W D) / n_modes`` so that ``a`` is a
pure number: the noise-to-signal ratio the reconstructor assumes (0: weighted least squares). A faint star wants a
larger ``a``: the sweep tunes it per point like the gain.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["modal_prior", "regularised_matrix", "regularised_engine"]

VERSION = 1
"""Of the formula: part of the cached file's name, so a change never reads an older matrix."""
PRIOR_SCREENS = 64
"""Open-loop screens whose modal variance is the prior (at times 0.25 s apart: decorrelated by the wind)."""


def modal_prior(bench: Any, n_modes: int, screens: int = PRIOR_SCREENS) -> np.ndarray:
    """Variance (nm^2) of each mode's coefficient of the bench's open-loop turbulence, over ``screens`` screens."""
    coeffs = np.stack([bench.modes.project(bench.atmosphere.opd_nm(0.25 * k))[:n_modes] for k in range(screens)])
    return np.maximum(np.var(coeffs, axis=0), 1e-12)


def regularised_matrix(control_matrix: np.ndarray, reference: np.ndarray, prior: np.ndarray,
                       alpha: float) -> np.ndarray:
    """``R_a`` of the module docstring, float32 (n_modes, n_valid).

    Parameters
    ----------
    control_matrix : (n_modes, n_valid)
        The shipped least-squares reconstructor.
    reference : (n_valid,)
        The engine input of a flat wavefront on the valid pixels (its normalised intensity).
    prior : (n_modes,)
        Turbulence variance per mode (:func:`modal_prior`).
    alpha : float
        The assumed noise-to-signal ratio (>= 0).
    """
    if alpha < 0:
        raise ValueError(f"alpha must be >= 0, got {alpha}")
    r0 = np.asarray(control_matrix, np.float64)
    d = np.linalg.pinv(r0)                                     # (n_valid, n_modes)
    ref = np.abs(np.asarray(reference, np.float64).ravel())
    w = 1.0 / (ref + 0.05 * float(ref.mean()))                 # the floor: dark pixels are not noise-free
    dtw = d.T * w                                              # D^T W
    normal = dtw @ d
    lam = np.asarray(prior, np.float64) / float(np.mean(prior))
    s = float(np.trace(normal)) / normal.shape[0]
    return np.linalg.solve(normal + alpha * s * np.diag(1.0 / lam), dtw).astype(np.float32)


def _flat_intensity(params: Any) -> np.ndarray:
    """The normalised flat-wavefront frame cut into the engine's (4, P, P) crops, channel order."""
    ref = np.asarray(params.reference, np.float64)
    p = int(params.pupil_box)
    return np.stack([ref[y:y + p, x:x + p] for y, x in params.origins])


def regularised_engine(path: Path, bench: Any, alpha: float, cache: Path) -> Path:
    """The shipped linear engine file ``path`` with its matrix regularised by ``alpha``, written once into
    ``cache`` (same metadata and valid pixels; the prior from ``bench``'s config at seed 0); ``path`` itself for
    ``alpha == 0``."""
    if alpha == 0:
        return path
    from engines import load_engine, save_linear

    out = Path(cache) / f"{path.stem}_mmse{alpha:g}_v{VERSION}.npz"
    if out.exists():
        return out
    import os

    from sim_hw import build_bench
    engine = load_engine(path)
    cm = np.asarray(engine.control_matrix)
    valid = np.asarray(engine.valid_index)
    ref = _flat_intensity(engine.metadata.preprocess)
    prior = modal_prior(build_bench(bench.cfg, 0), engine.n_modes)  # one prior per config, whatever the run's seed
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f"{out.stem}.{os.getpid()}.tmp.npz")
    mask = np.zeros(int(np.prod(engine.input_shape)), bool)
    mask[valid] = True
    save_linear(tmp, regularised_matrix(cm, ref.ravel()[valid], prior, alpha), engine.metadata,
                valid_mask=mask.reshape(engine.input_shape))
    tmp.replace(out)  # a parallel worker never reads a half-written file
    return out
