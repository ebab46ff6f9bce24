"""Simulated sensing for the orchestration jobs: modal coefficients -> raw WFS frame -> engine input.

Where it sits: between sim_hw (optics, camera noise) and engines (the daemon's own Preprocessor) for
:mod:`rtc.offline.datagen`, :mod:`rtc.offline.calibrate` and :mod:`rtc.offline.evaluate`. It is the one place that knows how a raw frame
at a given guide-star magnitude is made, and how the preprocessing constants (reference = the simulator's flat
frame, pupil mask, ``image_norm``) are derived, so training, calibration and evaluation cannot drift apart.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from engines.errors import LowFluxError
from engines.preprocess import Preprocessor, PreprocessParams, normalise_reference
from rtc.offline.errors import DatagenError

_MAX_EXPOSURES = 10

__all__ = ["basis_id_of", "SimSensor", "make_preprocess_params", "default_image_norm", "valid_pixel_mask"]


def default_image_norm(reference: np.ndarray, mask: np.ndarray | None = None) -> float:
    """The ``image_norm`` rule: the number of illuminated pixels of the reference (above 10 % of its peak).

    After flux normalisation an illuminated pixel averages ``1/n_illuminated``; multiplying by that count makes
    the mean pupil pixel 1 and a relative intensity change ``d`` read ``d``, so inputs are O(0.01-1) over the
    training range (0.2-600 nm) without a data-dependent pilot run. One rule for the linear engines and the CNN.
    """
    ref = np.asarray(reference, dtype=np.float64)
    if mask is not None:
        ref = ref * np.asarray(mask, dtype=bool)
    return float(max(np.count_nonzero(ref > 0.1 * ref.max()), 1))


def valid_pixel_mask(frame_shape: tuple[int, int], pupil_px: int, border: int = 2) -> np.ndarray:
    """Flux-normalisation mask: every pixel the engine sees (the four crops minus their zero border).

    This keeps nearly all the light at any aberration (diffracted light stays in the boxes, §3.4) while
    excluding pixels the network never sees.
    """
    h, w = frame_shape
    p, b = pupil_px, border
    mask = np.zeros((h, w), bool)
    for y, x in ((0, 0), (0, w - p), (h - p, 0), (h - p, w - p)):
        mask[y + b : y + p - b, x + b : x + p - b] = True
    return mask


def make_preprocess_params(
    reference_raw: np.ndarray, pupil_px: int, image_norm: float | None = None, dark: np.ndarray | None = None,
    border: int = 2,
) -> PreprocessParams:
    """Preprocessing constants from a noiseless flat-wavefront frame (the simulator's reference).

    Parameters
    ----------
    reference_raw : ndarray, shape (2P, 2P)
        Flat-wavefront frame, photons (any flux: it is normalised).
    pupil_px : int
        P, the quadrant size in pixels.
    image_norm : float, optional
        Input scale; default :func:`default_image_norm`.
    dark : ndarray, optional
        Dark frame subtracted before normalisation (None for the simulator).
    border : int
        Zero frame inside each crop, pixels (MagAO-X ``zeroPad`` = 2; 0: the engine sees every pixel).

    Returns
    -------
    PreprocessParams
    """
    reference_raw = np.asarray(reference_raw, dtype=np.float32)
    mask = valid_pixel_mask(reference_raw.shape, pupil_px, border)
    reference = normalise_reference(reference_raw, mask=mask, dark=dark)
    if image_norm is None:
        image_norm = default_image_norm(reference, mask)
    return PreprocessParams(frame_shape=reference_raw.shape, pupil_box=pupil_px, reference=reference,
                            image_norm=float(image_norm), dark=dark, mask=mask, border=int(border))


def basis_id_of(bench: Any, sim: str = "custom") -> str:
    """The bench's modal-basis identifier: ``bench.modes.basis_id`` when sim_hw provides one, else
    ``<config name>-<kind>-<n_modes>-v1`` (e.g. ``small-fourier-140-v1``) from the bench's config."""
    modes = bench.modes
    explicit = getattr(modes, "basis_id", None)
    if explicit:
        return str(explicit)
    cfg = getattr(bench, "cfg", None) or getattr(bench, "config", None)
    name = getattr(cfg, "name", None) or str(sim)
    kind = getattr(modes, "kind", "modes")
    return f"{name}-{kind}-{int(np.asarray(modes.phase).shape[0])}-v1"


class SimSensor:
    """One pyramid (modulated or not) of a sim_hw bench, sensing modal wavefronts at a guide-star magnitude.

    Parameters
    ----------
    bench : sim_hw.SimBench
        From ``sim_hw.build_bench``.
    modulated : bool
        Which pyramid.
    image_norm : float, optional
        Passed to :func:`make_preprocess_params`.
    border : int
        Zero frame inside each crop (pixels), passed to :func:`make_preprocess_params`.
    """

    def __init__(self, bench: Any, modulated: bool, image_norm: float | None = None, border: int = 2) -> None:
        self.bench = bench
        self.modulated = bool(modulated)
        self.wfs = bench.wfs(self.modulated)
        self.phase = np.ascontiguousarray(bench.modes.phase, dtype=np.float32)
        self.n_modes = int(self.phase.shape[0])
        self.reference_raw = np.asarray(bench.reference_frame(self.modulated), dtype=np.float32)
        self.reference_flux = float(self.reference_raw.sum())
        if not self.reference_flux > 0:
            raise DatagenError("simulator reference frame has no flux; check the sim config's source/photons")
        self.pupil_px = self.reference_raw.shape[0] // 2
        self.params = make_preprocess_params(self.reference_raw, self.pupil_px, image_norm=image_norm, border=border)
        self.preprocessor = Preprocessor(self.params)
        self.input_shape = (4, self.pupil_px, self.pupil_px)
        cfg = getattr(bench, "cfg", None)
        self.wavelength_nm = float(cfg.wfs.wavelength_nm if cfg is not None else bench.wavelength_nm)

    def noise_rms_nm(self, magnitude: float | np.ndarray) -> np.ndarray:
        """Rough photon-noise rms (nm, summed over all modes) of a linear reconstruction at ``magnitude``.

        ``sqrt(2 n_modes) lambda / (2 pi s sqrt(N_ph))`` with sqrt(2) the EMCCD excess-noise factor and an
        effective sensitivity s = 1.0 (the ideal unmodulated s = 1.4 of pwfs-and-cnn.md §3.5, reduced by read
        noise, CIC and flux normalisation: s = 1.0 matches the measured noise of the small bench's linear
        reconstructor at magnitudes 5-10 to ~5 %). Used only to pair magnitudes with wavefront rms in the
        training set, not as a physics result.
        """
        n_ph = self.bench.photons_per_frame(0.0) * 10.0 ** (-0.4 * np.asarray(magnitude, dtype=np.float64))
        return np.sqrt(2.0 * self.n_modes) * self.wavelength_nm / (2 * np.pi * 1.0 * np.sqrt(n_ph))

    def mean_flux(self, magnitude: float) -> float:
        """Mean flux the daemon's preprocessing sums per frame at ``magnitude`` (photo-electrons over its pixels:
        the star's light that reaches them plus the camera's dark and CIC background)."""
        mask = self.params.mask
        star = float(self.reference_raw[mask].sum()) / self.reference_flux * self.bench.photons_per_frame(magnitude)
        camera = getattr(self.bench, "camera", None)
        noiseless = getattr(camera, "model", "") == "noiseless"
        background = 0.0 if noiseless else float(getattr(camera, "background_e", 0.0))
        return star + background * int(np.count_nonzero(mask))

    def magnitude_for_noise(self, noise_rms_nm: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`noise_rms_nm`: the magnitude at which the noise reaches ``noise_rms_nm``."""
        sigma0 = float(self.noise_rms_nm(0.0))
        return 5.0 * np.log10(np.maximum(np.asarray(noise_rms_nm, dtype=np.float64), 1e-30) / sigma0)

    def opd_nm(self, coeffs_nm: np.ndarray, extra_opd_nm: np.ndarray | None = None) -> np.ndarray:
        """Pupil OPD (nm) of a coefficient vector (nm), plus an optional out-of-band map."""
        opd = np.tensordot(np.asarray(coeffs_nm, dtype=np.float32), self.phase, axes=1)
        if extra_opd_nm is not None:
            opd = opd + extra_opd_nm
        return opd

    def raw_frame(
        self,
        coeffs_nm: np.ndarray,
        magnitude: float,
        rng: np.random.Generator,
        extra_opd_nm: np.ndarray | None = None,
    ) -> np.ndarray:
        """A raw camera frame of the wavefront ``coeffs_nm`` at ``magnitude`` (NaN = noiseless, no camera).

        Returns
        -------
        ndarray, shape (2P, 2P), float32: photo-electrons (noisy) or photons (noiseless)
        """
        return self._expose(self.wfs.frame(self.opd_nm(coeffs_nm, extra_opd_nm)), magnitude, rng)

    def _expose(self, intensity: np.ndarray, magnitude: float, rng: np.random.Generator) -> np.ndarray:
        if math.isnan(magnitude):
            return np.asarray(intensity, dtype=np.float32)
        # scale to the star's photons: the frame's own flux stays free (light lost outside the pupils is physical)
        scale = self.bench.photons_per_frame(float(magnitude)) / self.reference_flux
        return np.asarray(self.bench.camera.expose(intensity * scale, rng), dtype=np.float32)

    def preprocess(self, raw: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """The daemon's preprocessing of one raw frame -> float32 (4, P, P).

        Raises
        ------
        engines.errors.LowFluxError
            The frame has no flux (the daemon would skip it).
        """
        if out is None:
            out = np.empty(self.input_shape, np.float32)
        self.preprocessor.run(raw, out=out)
        return out

    def sense(
        self,
        coeffs_nm: np.ndarray,
        magnitude: float,
        rng: np.random.Generator,
        out: np.ndarray | None = None,
        extra_opd_nm: np.ndarray | None = None,
    ) -> np.ndarray:
        """Engine input (4, P, P) float32 for one wavefront: :meth:`raw_frame` then :meth:`preprocess`.

        A noisy frame without flux (possible only at the faintest magnitudes) is exposed again, up to
        ``_MAX_EXPOSURES`` times: the daemon skips such frames, so they have no place in a training set.

        Raises
        ------
        DatagenError
            No exposure had flux (the magnitude is too faint for this bench).
        """
        intensity = self.wfs.frame(self.opd_nm(coeffs_nm, extra_opd_nm))
        for _ in range(_MAX_EXPOSURES):
            raw = self._expose(intensity, magnitude, rng)
            try:
                return self.preprocess(raw, out=out)
            except LowFluxError:
                if math.isnan(magnitude):
                    break
        raise DatagenError(f"no flux in {_MAX_EXPOSURES} exposures at magnitude {magnitude}; lower the "
                           "magnitude range of the data config")
