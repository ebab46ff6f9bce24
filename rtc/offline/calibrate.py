"""Linear baseline calibration: push-pull interaction matrix and truncated-SVD control matrix.

Where it sits: ``rtc calibrate`` and step 2 of ``rtc train`` (the unmodulated reconstructor ``R`` initialises the
CNN's linear path). A :class:`SensorBackend` applies a modal shape and returns a raw camera frame -- through
sim_hw directly (:class:`SimBackend`) or through the DM and camera streams of a bench
(:class:`rtc.offline.calibrate_streams.StreamsBackend`). Every frame goes through the daemon's ``engines.Preprocessor``
(reference = the backend's flat frame), so the control matrix maps exactly the daemon's engine input to modal
coefficients (nm). The result is saved as a ``LinearEngine`` ``.npz`` carrying its metadata.

Push-pull amplitudes (``default_amplitude_nm``): 0.01 rad at the WFS wavelength (1.39 nm at 875 nm) for the
unmodulated pyramid -- its second-order term is ~0.6 phi_rms (pwfs-and-cnn.md §3.5), so a 0.01 rad poke is
linear to ~0.6 %, and push-pull cancels the even orders -- and 0.03 rad (4.2 nm) for the 3 lambda/D modulated one,
whose linear range is several times wider while its low-order gain is ~5x lower. In the noiseless simulator any
such amplitude gives the same matrix to < 1e-3; on a bench raise them until the frames' SNR is adequate.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from engines.metadata import code_version
from engines.preprocess import input_valid_mask
from rtc.offline.errors import CalibrationError
from rtc.offline.progress import Progress

__all__ = [
    "SensorBackend",
    "SimBackend",
    "CalibrationResult",
    "default_amplitude_nm",
    "measure_interaction_matrix",
    "control_matrix",
    "calibrate",
    "save_calibration",
]

log = logging.getLogger(__name__)

DEFAULT_CUTOFF = 1e-3
"""Singular values below this fraction of the largest are discarded (pwfs-and-cnn.md §3.5)."""


class SensorBackend(Protocol):
    """Applies a modal wavefront and returns a raw WFS frame (the only thing calibration needs)."""

    n_modes: int
    """Number of controlled modes."""
    wavelength_nm: float
    """WFS wavelength (for amplitudes given in radians)."""

    def reference_frame(self) -> np.ndarray:
        """Raw frame with the flat shape applied (2P, 2P)."""

    def measure(self, coeffs_nm: np.ndarray) -> np.ndarray:
        """Raw frame (2P, 2P) with modal coefficients ``coeffs_nm`` (nm) applied on top of the flat."""


def default_amplitude_nm(modulated: bool, wavelength_nm: float) -> float:
    """Push-pull amplitude (nm of OPD): 0.01 rad unmodulated, 0.03 rad modulated, at ``wavelength_nm``."""
    rad = 0.03 if modulated else 0.01
    return rad * wavelength_nm / (2 * math.pi)


class SimBackend:
    """Calibration through sim_hw directly: noiseless frames of one pyramid.

    Parameters
    ----------
    bench : sim_hw.SimBench
    modulated : bool
    border : int
        Zero frame inside each engine crop, pixels (the default preprocessing of :func:`calibrate`).
    """

    def __init__(self, bench: Any, modulated: bool, border: int = 2) -> None:
        from rtc.offline.sensing import SimSensor

        self.sensor = SimSensor(bench, modulated, border=border)
        self.border = int(border)
        self.modulated = bool(modulated)
        self.n_modes = self.sensor.n_modes
        cfg = getattr(bench, "cfg", None)
        self.wavelength_nm = float(cfg.wfs.wavelength_nm if cfg is not None else bench.wavelength_nm)
        self._rng = np.random.default_rng(0)  # unused by noiseless frames; kept for the call signature

    def reference_frame(self) -> np.ndarray:
        """The simulator's noiseless flat-wavefront frame."""
        return self.sensor.reference_raw

    def measure(self, coeffs_nm: np.ndarray) -> np.ndarray:
        """Noiseless frame of the modal wavefront."""
        return self.sensor.raw_frame(coeffs_nm, math.nan, self._rng)


@dataclass(frozen=True, eq=False)
class CalibrationResult:
    """An interaction matrix, its truncated-SVD inverse, and what made them."""

    interaction_matrix: np.ndarray
    """(n_pix, n_modes) float32: engine-input units per nm, n_pix = 4 P P (flattened input)."""
    control_matrix: np.ndarray
    """(n_modes, n_pix) float32: nm per engine-input unit."""
    singular_values: np.ndarray
    """All singular values of the interaction matrix, descending."""
    n_kept: int
    """Singular values kept."""
    cutoff: float
    """Relative cutoff used."""
    amplitude_nm: float
    """Push-pull amplitude, nm of OPD."""
    preprocess: Any
    """engines.PreprocessParams the matrices refer to."""
    modulated: bool | None = None
    """Which pyramid (None for an unknown backend)."""
    extra: dict = field(default_factory=dict)
    """Free-form provenance (sim config name, basis id, ...)."""


def measure_interaction_matrix(
    backend: SensorBackend, preprocessor: Any, amplitude_nm: float, *, progress: bool = True
) -> np.ndarray:
    """Push-pull interaction matrix: column i = (s(+a e_i) - s(-a e_i)) / (2 a), s = preprocessed frame.

    Parameters
    ----------
    backend : SensorBackend
    preprocessor : engines.Preprocessor
        The daemon's kernel, with the backend's reference.
    amplitude_nm : float
        Poke amplitude a, nm of OPD.
    progress : bool
        Progress bar on stderr.

    Returns
    -------
    ndarray, shape (4 P P, n_modes), float64

    Raises
    ------
    CalibrationError
        If the amplitude is not positive or a mode produces no signal.
    """
    if not amplitude_nm > 0:
        raise CalibrationError(f"push-pull amplitude must be > 0 nm, got {amplitude_nm}")
    shape = preprocessor.input_shape
    n_pix = int(np.prod(shape))
    im = np.empty((n_pix, backend.n_modes))
    plus = np.empty(shape, np.float32)
    minus = np.empty(shape, np.float32)
    coeffs = np.zeros(backend.n_modes)
    bar = Progress(backend.n_modes, "interaction matrix", "modes", enabled=progress)
    for i in range(backend.n_modes):
        coeffs[i] = amplitude_nm
        preprocessor.run(backend.measure(coeffs), out=plus)
        coeffs[i] = -amplitude_nm
        preprocessor.run(backend.measure(coeffs), out=minus)
        coeffs[i] = 0.0
        im[:, i] = (plus.astype(np.float64) - minus).ravel() / (2 * amplitude_nm)
        bar.update()
    bar.close()
    dead = np.flatnonzero(np.abs(im).max(axis=0) == 0)
    if dead.size:
        raise CalibrationError(f"modes {dead[:10].tolist()} give no WFS signal; check the DM/camera registration")
    return im


def control_matrix(im: np.ndarray, cutoff: float = DEFAULT_CUTOFF) -> tuple[np.ndarray, np.ndarray, int]:
    """Truncated-SVD pseudo-inverse of an interaction matrix.

    Parameters
    ----------
    im : ndarray, shape (n_pix, n_modes)
    cutoff : float
        Keep singular values >= ``cutoff`` x the largest (0 < cutoff < 1).

    Returns
    -------
    (control_matrix (n_modes, n_pix), singular_values (descending), n_kept)

    Raises
    ------
    CalibrationError
        On a cutoff outside (0, 1) or an all-zero matrix.
    """
    if not 0 < cutoff < 1:
        raise CalibrationError(f"SVD cutoff must be in (0, 1) (relative to the largest), got {cutoff}")
    u, s, vt = np.linalg.svd(np.asarray(im, dtype=np.float64), full_matrices=False)
    if s.size == 0 or s[0] == 0:
        raise CalibrationError("interaction matrix is zero; nothing to invert")
    keep = s >= cutoff * s[0]
    n_kept = int(keep.sum())
    cm = (vt[keep].T / s[keep]) @ u[:, keep].T
    return cm, s, n_kept


def calibrate(
    backend: SensorBackend,
    *,
    amplitude_nm: float | None = None,
    cutoff: float = DEFAULT_CUTOFF,
    image_norm: float | None = None,
    preprocess: Any = None,
    modulated: bool | None = None,
    progress: bool = True,
    extra: dict | None = None,
) -> CalibrationResult:
    """Measure the interaction matrix on ``backend`` and invert it.

    Parameters
    ----------
    backend : SensorBackend
    amplitude_nm : float, optional
        Push-pull amplitude; default :func:`default_amplitude_nm`.
    cutoff : float
        Relative SVD cutoff.
    image_norm : float, optional
        Input scale when ``preprocess`` is not given (default rule of rtc.offline.sensing).
    preprocess : engines.PreprocessParams, optional
        Use these constants (e.g. a training set's, so the CNN's linear path matches its data); default: built
        from the backend's reference frame.
    modulated : bool, optional
        Recorded in the result; default ``backend.modulated`` when it has one.
    progress : bool
    extra : dict, optional
        Provenance recorded in the metadata.

    Returns
    -------
    CalibrationResult
    """
    from engines.preprocess import Preprocessor
    from rtc.offline.sensing import make_preprocess_params

    if modulated is None:
        modulated = getattr(backend, "modulated", None)
    if amplitude_nm is None:
        amplitude_nm = default_amplitude_nm(bool(modulated), backend.wavelength_nm)
    if preprocess is None:
        ref = np.asarray(backend.reference_frame(), dtype=np.float32)
        preprocess = make_preprocess_params(ref, ref.shape[0] // 2, image_norm=image_norm,
                                            border=getattr(backend, "border", 2))
    im = measure_interaction_matrix(backend, Preprocessor(preprocess), amplitude_nm, progress=progress)
    cm, s, n_kept = control_matrix(im, cutoff)
    log.info("calibrated %d modes: kept %d singular values (cutoff %.1e, condition %.3g)",
             backend.n_modes, n_kept, cutoff, s[0] / s[n_kept - 1])
    return CalibrationResult(
        interaction_matrix=im.astype(np.float32),
        control_matrix=cm.astype(np.float32),
        singular_values=s,
        n_kept=n_kept,
        cutoff=float(cutoff),
        amplitude_nm=float(amplitude_nm),
        preprocess=preprocess,
        modulated=modulated,
        extra=dict(extra or {}),
    )


def save_calibration(path: Any, result: CalibrationResult, *, basis_id: str, n_modes: int | None = None) -> Any:
    """Save the control matrix as a ``LinearEngine`` ``.npz`` (engines.save_linear) with its metadata.

    The metadata's ``training_data_hash`` is the sha256 of the interaction matrix; ``extra`` records the
    sensor, push-pull amplitude, cutoff, number kept and all singular values; ``preprocess`` the constants
    (reference included) the daemon rebuilds its Preprocessor from.

    Returns
    -------
    pathlib.Path
    """
    import hashlib

    from engines import ModelMetadata, save_linear

    shape = tuple(result.preprocess.input_shape)
    mask = input_valid_mask(shape, result.preprocess.border)
    cm = result.control_matrix[:, mask.ravel()]
    meta = ModelMetadata(
        input_shape=shape,
        n_modes=int(n_modes or cm.shape[0]),
        basis_id=basis_id,
        training_data_hash="im-sha256:" + hashlib.sha256(result.interaction_matrix.tobytes()).hexdigest(),
        code_version=code_version(),
        precision="fp32",
        kind="linear",
        preprocess=result.preprocess,
        extra={
            "sensor": {True: "modulated", False: "unmodulated", None: "unknown"}[result.modulated],
            "amplitude_nm": result.amplitude_nm,
            "svd_cutoff": result.cutoff,
            "n_kept": result.n_kept,
            "singular_values": [float(s) for s in result.singular_values],
            **result.extra,
        },
    )
    return save_linear(path, cm, meta, valid_mask=mask)
