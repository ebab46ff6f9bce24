"""Science camera: the PSF of the residual wavefront at the science wavelength and its Strehl ratio.

At the end of the chain (after DM correction). Strehl is the PSF peak divided by the peak of the unaberrated PSF
of the same pupil (the PSF is sampled so the optical axis falls on a pixel); ``strehl_marechal`` gives
exp(-sigma^2) as a cross-check. The long-exposure PSF and Strehl accumulate over the frames passed to
:meth:`ScienceCamera.accumulate`.
"""

from __future__ import annotations

import numpy as np
import scipy.fft

from .errors import SimShapeError

__all__ = ["ScienceCamera", "residual_rms_nm"]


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
        self._peak_flat = 1.0
        self._peak_flat = float(self._raw(np.zeros((self.n, self.n), np.float32)).max())
        self.reset()

    def reset(self) -> None:
        """Forget the long exposure."""
        self._sum = np.zeros((self.image_px, self.image_px), np.float64)
        self._count = 0

    def _raw(self, opd_nm: np.ndarray) -> np.ndarray:
        opd = np.asarray(opd_nm, np.float32)
        if opd.shape != (self.n, self.n):
            raise SimShapeError(f"OPD map has shape {opd.shape}, expected ({self.n}, {self.n}) nm")
        ph = opd * self._rad_per_nm
        b = self._buf
        b[: self.n, : self.n].real = self.amplitude * np.cos(ph)
        b[: self.n, : self.n].imag = self.amplitude * np.sin(ph)
        f = scipy.fft.fft2(b, workers=1)
        # The on-axis sample is f[0, 0]: shift it to the image centre and cut out.
        f = np.fft.fftshift(f.real**2 + f.imag**2)
        c, h = self.m // 2, self.image_px // 2
        return f[c - h:c - h + self.image_px, c - h:c - h + self.image_px] / np.float32(self._peak_flat)

    def psf(self, opd_nm: np.ndarray) -> np.ndarray:
        """PSF (image_px, image_px) float32 normalised so the unaberrated peak is 1 (peak value = Strehl)."""
        return self._raw(opd_nm).astype(np.float32)

    def strehl(self, opd_nm: np.ndarray) -> float:
        """Instantaneous Strehl ratio: PSF peak / unaberrated peak."""
        return float(self._raw(opd_nm).max())

    def strehl_marechal(self, opd_nm: np.ndarray) -> float:
        """exp(-(2 pi sigma / lambda)^2) with sigma the piston-removed rms over the pupil mask."""
        s = residual_rms_nm(opd_nm, self.mask) * 2 * np.pi / self.wavelength_nm
        return float(np.exp(-s * s))

    def accumulate(self, opd_nm: np.ndarray) -> tuple[np.ndarray, float]:
        """Add a frame to the long exposure; returns (instantaneous PSF, its Strehl)."""
        img = self._raw(opd_nm)
        self._sum += img
        self._count += 1
        return img.astype(np.float32), float(img.max())

    @property
    def long_exposure(self) -> np.ndarray:
        """Mean PSF of the accumulated frames (zeros before the first)."""
        return (self._sum / max(self._count, 1)).astype(np.float32)

    @property
    def strehl_long(self) -> float:
        """Long-exposure Strehl: peak of the mean PSF."""
        return float(self._sum.max() / self._count) if self._count else 0.0
