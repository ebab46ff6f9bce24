"""Science camera: the PSF of the residual wavefront at the science wavelength and its Strehl ratio.

At the end of the chain (after DM correction). Strehl is the peak of the *continuous* PSF divided by the peak of
the unaberrated PSF of the same pupil: the sampled image (``oversampling`` px per lambda/D) only starts the search,
and the peak is refined to 1/2000 of a pixel by evaluating the PSF between samples, so a pure tilt reads 1 wherever
the PSF centre falls (the peak pixel alone reads 0.84 for a 0.25 lambda/D tilt at 2 px per lambda/D). Between
samples: the instantaneous PSF from the pupil field by a matrix Fourier transform; the long exposure from its
mean OTF, exact because a PSF sampled at >= 2 px per lambda/D holds every spatial frequency of the pupil's
autocorrelation. ``strehl_marechal`` gives exp(-sigma^2) as a cross-check. The long-exposure PSF and Strehl
accumulate over the frames passed to :meth:`ScienceCamera.accumulate`.
"""

from __future__ import annotations

import numpy as np
import scipy.fft

from .errors import SimShapeError

__all__ = ["ScienceCamera", "residual_rms_nm"]

# Peak refinement: a 5x5 grid around the best point, shrunk by SHRINK per stage, STAGES stages: the last spacing is
# 1/(2 * SHRINK**(STAGES-1)) px, where the PSF is flat to ~1e-6 of its peak.
_GRID = np.linspace(-1.0, 1.0, 5)
_SHRINK = 4.0
_STAGES = 6


def residual_rms_nm(opd_nm: np.ndarray, mask: np.ndarray) -> float:
    """Piston-removed rms of an OPD map over a boolean mask, nm."""
    v = np.asarray(opd_nm, np.float64)[mask]
    return float(np.sqrt(np.mean((v - v.mean()) ** 2)))


class ScienceCamera:
    """Monochromatic imaging camera at ``cfg.wavelength_nm``.

    Parameters
    ----------
    pupil : ndarray
        (N, N) transmission (amplitude^2).
    cfg : ScienceConfig
        ``wavelength_nm``, ``oversampling`` (px per lambda/D), ``image_px`` (cut-out size).
    """

    def __init__(self, pupil: np.ndarray, cfg):
        self.n = pupil.shape[0]
        self.wavelength_nm = cfg.wavelength_nm
        self.m = max(cfg.oversampling * self.n, cfg.image_px)
        self.image_px = min(cfg.image_px, self.m)
        self.amplitude = np.sqrt(np.asarray(pupil, np.float32))
        self.mask = pupil >= 0.5
        self._rad_per_nm = np.float32(2 * np.pi / cfg.wavelength_nm)
        self._buf = np.zeros((self.m, self.m), np.complex64)
        self._coords = np.arange(self.n, dtype=np.float64)
        self._peak_flat = 1.0
        self._peak_flat = float(np.abs(self.amplitude.astype(np.float64).sum()) ** 2)
        self.reset()

    def reset(self) -> None:
        """Forget the long exposure."""
        self._sum = np.zeros((self.m, self.m), np.float64)  # the full image: its OTF gives the peak between samples
        self._count = 0

    def _field(self, opd_nm: np.ndarray) -> np.ndarray:
        ph = np.asarray(opd_nm, np.float64) * (2 * np.pi / self.wavelength_nm)
        return self.amplitude * np.exp(1j * ph)

    def _intensity_at(self, field: np.ndarray, ky: np.ndarray, kx: np.ndarray) -> np.ndarray:
        """Unnormalised PSF at fractional image pixels (ky, kx) (0 = optical axis), by a matrix DFT of the field."""
        ey = np.exp(-2j * np.pi * np.outer(ky, self._coords) / self.m)
        ex = np.exp(-2j * np.pi * np.outer(self._coords, kx) / self.m)
        return np.abs(ey @ field @ ex) ** 2

    def _long_intensity_at(self, otf: np.ndarray, ky: np.ndarray, kx: np.ndarray) -> np.ndarray:
        """Mean PSF at fractional pixels from its OTF (``otf = ifft2`` of the unshifted mean image)."""
        f = np.fft.fftfreq(self.m) * self.m
        ey = np.exp(-2j * np.pi * np.outer(ky, f) / self.m)
        ex = np.exp(-2j * np.pi * np.outer(f, kx) / self.m)
        return (ey @ otf @ ex).real

    @staticmethod
    def _refine(evaluate, start: tuple[float, float]) -> float:
        """Largest value of ``evaluate(ky, kx)`` near ``start`` by shrinking-grid search."""
        cy, cx, step, best = float(start[0]), float(start[1]), 1.0, -np.inf
        for _ in range(_STAGES):
            ky, kx = cy + step * _GRID, cx + step * _GRID
            vals = evaluate(ky, kx)
            iy, ix = np.unravel_index(int(np.argmax(vals)), vals.shape)
            cy, cx, best = ky[iy], kx[ix], max(best, float(vals[iy, ix]))
            step /= _SHRINK
        return best

    def _full(self, opd_nm: np.ndarray) -> np.ndarray:
        """The whole m x m image, unshifted (optical axis at [0, 0]), normalised to the unaberrated peak."""
        opd = np.asarray(opd_nm, np.float32)
        if opd.shape != (self.n, self.n):
            raise SimShapeError(f"OPD map has shape {opd.shape}, expected ({self.n}, {self.n}) nm")
        ph = opd * self._rad_per_nm
        b = self._buf
        b[: self.n, : self.n].real = self.amplitude * np.cos(ph)
        b[: self.n, : self.n].imag = self.amplitude * np.sin(ph)
        f = scipy.fft.fft2(b, workers=1)
        return (f.real**2 + f.imag**2) / np.float32(self._peak_flat)

    def _cutout(self, full: np.ndarray) -> np.ndarray:
        # The on-axis sample is [0, 0]: shift it to the image centre and cut out.
        f = np.fft.fftshift(full)
        c, h = self.m // 2, self.image_px // 2
        return f[c - h:c - h + self.image_px, c - h:c - h + self.image_px]

    def _peak_pixel(self, full: np.ndarray, m: int) -> tuple[float, float]:
        """Brightest sample inside the camera's field (the cut-out): a PSF pushed out of the field is lost, as on
        the real camera, and the periodic FFT image never wraps a far-off PSF back onto the axis."""
        cut = self._cutout(full)
        iy, ix = np.unravel_index(int(np.argmax(cut)), cut.shape)
        h = self.image_px // 2
        return float(iy - h), float(ix - h)

    def psf(self, opd_nm: np.ndarray) -> np.ndarray:
        """PSF (image_px, image_px) float32 normalised so the unaberrated peak is 1, optical axis at the centre."""
        return self._cutout(self._full(opd_nm)).astype(np.float32)

    def strehl(self, opd_nm: np.ndarray) -> float:
        """Instantaneous Strehl ratio: peak of the continuous PSF / unaberrated peak (position independent)."""
        return self._strehl(opd_nm, self._full(opd_nm))

    def _strehl(self, opd_nm: np.ndarray, full: np.ndarray) -> float:
        field = self._field(opd_nm)
        start = self._peak_pixel(full, self.m)
        return self._refine(lambda ky, kx: self._intensity_at(field, ky, kx), start) / self._peak_flat

    def strehl_marechal(self, opd_nm: np.ndarray) -> float:
        """exp(-(2 pi sigma / lambda)^2) with sigma the piston-removed rms over the pupil mask."""
        s = residual_rms_nm(opd_nm, self.mask) * 2 * np.pi / self.wavelength_nm
        return float(np.exp(-s * s))

    def accumulate(self, opd_nm: np.ndarray, *, with_strehl: bool = True) -> tuple[np.ndarray, float]:
        """Add a frame to the long exposure; returns (instantaneous PSF cut-out, its Strehl or NaN when
        ``with_strehl`` is false: the peak search costs more than the image, so the simulator asks only for the
        frames it publishes)."""
        full = self._full(opd_nm)
        self._sum += full
        self._count += 1
        strehl = self._strehl(opd_nm, full) if with_strehl else float("nan")
        return self._cutout(full).astype(np.float32), strehl

    @property
    def long_exposure(self) -> np.ndarray:
        """Mean PSF cut-out of the accumulated frames, unaberrated peak = 1 (zeros before the first)."""
        return self._cutout(self._sum / max(self._count, 1)).astype(np.float32)

    @property
    def strehl_long(self) -> float:
        """Long-exposure Strehl: peak of the continuous mean PSF (0 before the first frame)."""
        if not self._count:
            return 0.0
        mean = self._sum / self._count
        otf = np.fft.ifft2(mean)
        start = self._peak_pixel(mean, self.m)
        return self._refine(lambda ky, kx: self._long_intensity_at(otf, ky, kx), start)
