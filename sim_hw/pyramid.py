"""Pyramid wavefront sensor optics: pupil field -> focal plane -> 4-facet pyramid -> four pupil images.

Sits between the summed OPD (atmosphere + DM) and the camera (:mod:`sim_hw.camera`). The algorithm is
``docs/pwfs-and-cnn.md`` section 3.1 with FFTs of size ``M = q N`` (complex64, one thread):

1. E = A exp(i phi) with sum |E|^2 = photons, zero-padded to M x M; a phasor exp(i pi n (M-1)/M) per axis
   (fftshift combined with a half-pixel shift) puts the focal samples at half-integer frequencies, so the
   pyramid apex falls between four pixels;
2. FFT, field stop (radius ``field_stop_lambda_over_d``; default N/2 as hcipy), pyramid phase
   ``-pi s (|u_x| + |u_y|)`` (u in cycles/pixel, s the pupil separation in simulation pixels);
3. inverse FFT, |.|^2, crop the central (2 P b)^2 region, bin b x b -> the (2P, 2P) detector frame.

Modulation (radius r lambda/D, ``n_steps`` points) uses the fast method: one forward FFT and one inverse FFT per
point with the pyramid mask (and the field stop on it) shifted analytically by r lambda/D, the facet surface
averaged over each focal pixel, intensities averaged; ``modulation_method = "exact"`` tilts the input instead
(two FFTs per point, identical to hcipy's slow method). Orientation: hcipy's frame is this one rotated by 180 degrees.

``pupil_shift_px`` (misregistration of the WFS camera) multiplies the pyramid mask by a linear phase ramp: the
re-imaged detector field, the inverse FFT of the masked focal field, moves by that many detector pixels (sub-pixel
exact, the four pupils together), while the PSF on the apex does not move.
"""

from __future__ import annotations

import numpy as np
import scipy.fft

from .errors import SimShapeError

__all__ = ["PyramidSensor"]


class PyramidSensor:
    """Noiseless pyramid WFS (unmodulated or modulated) producing (2P, 2P) detector frames in photons.

    Parameters
    ----------
    pupil : ndarray
        (N, N) amplitude transmission on the simulation grid.
    wfs : WfsConfig
        Geometry and wavelength (``pupil_box_px`` P, ``sampling`` b, ``padding_q``, field stop, modulation).
    modulated : bool
        Modulate with ``wfs.modulation_lambda_over_d`` over ``wfs.n_steps`` points.
    photons : float
        Photons entering the pupil per frame (the frame sums to this minus what falls outside the detector).
    pupil_shift_px : (float, float)
        (x, y) shift of the four pupil images on the detector, detector pixels (0: the nominal geometry).
    """

    def __init__(self, pupil: np.ndarray, wfs, modulated: bool = False, photons: float = 1.0,
                 pupil_shift_px: tuple[float, float] = (0.0, 0.0)):
        n = wfs.n_pupil
        if pupil.shape != (n, n):
            raise SimShapeError(f"pupil has shape {pupil.shape}, expected ({n}, {n}) for wfs.pupil_box_px="
                                f"{wfs.pupil_box_px}, sampling={wfs.sampling}")
        self.n = n
        self.m = m = wfs.fft_size
        self.box = wfs.pupil_box_px
        self.margin = wfs.pupil_margin_px
        self.b = wfs.sampling
        self.sep = self.box * self.b               # pupil separation, simulation px
        self.wavelength_nm = wfs.wavelength_nm
        self.modulated = bool(modulated)
        self.modulation = wfs.modulation_lambda_over_d if modulated else 0.0
        self.n_steps = wfs.n_steps if modulated else 1
        self.photons = float(photons)
        self.amplitude = np.sqrt(np.asarray(pupil, np.float32))
        self._amp_norm = np.float32(1.0 / np.sqrt(np.sum(self.amplitude**2)))
        self._lo = (m - n) // 2
        crop = 2 * self.box * self.b
        self._c0 = (m - crop) // 2
        self._crop = crop
        # Fold the centring phasor of the pupil sub-block into the phase (radians).
        j = np.arange(self._lo, self._lo + n)
        ramp = np.pi * j * (m - 1) / m
        self._phasor = np.mod(ramp[:, None] + ramp[None, :], 2 * np.pi).astype(np.float32)
        self._rad_per_nm = np.float32(2 * np.pi / self.wavelength_nm)
        u = (np.arange(m) - (m - 1) / 2) / m        # focal frequencies, cycles/pixel
        r_stop = wfs.field_stop_lambda_over_d or n / 2
        q = m / n
        self._r_stop_px = r_stop * q
        stop = (np.hypot(u[:, None], u[None, :]) * m <= self._r_stop_px).astype(np.float32)
        self.method = wfs.modulation_method if modulated else "fast"
        theta = 2 * np.pi * np.arange(self.n_steps) / self.n_steps
        shifts = self.modulation / n * np.stack([np.cos(theta), np.sin(theta)], axis=1)  # cycles/px (x, y)
        self._tilts = None
        if self.method == "exact":
            # Tip-tilt of the input: the PSF circles the apex at r lambda/D (hcipy's slow method).
            x = np.arange(n) - (n - 1) / 2
            self._tilts = (2 * np.pi * (shifts[:, 0, None, None] * x[None, None, :]
                                        + shifts[:, 1, None, None] * x[None, :, None])).astype(np.float32)
            shifts = np.zeros((1, 2))
        elif not self.modulated:
            shifts = np.zeros((1, 2))
        masks = np.empty((len(shifts), m, m), np.complex64)
        for i, (ax, ay) in enumerate(shifts):
            # The field stop sits on the pyramid, so it moves with the mask (as a tip-tilt modulator does).
            uy, ux = u[:, None] + ay, u[None, :] + ax
            phase = -np.pi * self.sep * (_pixel_mean_abs(u + ay, m)[:, None] + _pixel_mean_abs(u + ax, m)[None, :])
            shifted_stop = np.hypot(uy, ux) * m <= self._r_stop_px
            masks[i] = (shifted_stop * np.exp(1j * phase)).astype(np.complex64)
        self.pupil_shift_px = (float(pupil_shift_px[0]), float(pupil_shift_px[1]))
        if any(self.pupil_shift_px):
            # ifft(F exp(-2 pi i u s)) = g(x - s): the detector image moves by +s simulation pixels
            sx, sy = (v * self.b for v in self.pupil_shift_px)
            ramp = np.exp(-2j * np.pi * (u[:, None] * sy + u[None, :] * sx)).astype(np.complex64)
            masks *= ramp
        self._masks = masks
        self._field = np.zeros((m, m), np.complex64)
        self._stop = stop
        self._reference = None

    # ------------------------------------------------------------------ geometry
    @property
    def frame_shape(self) -> tuple[int, int]:
        """Detector frame shape (2P, 2P)."""
        return (2 * self.box, 2 * self.box)

    def valid_pixel_mask(self, threshold: float = 0.5) -> np.ndarray:
        """(2P, 2P) bool: detector pixels inside the four geometric pupil images (binned transmission)."""
        n, b, box = self.n, self.b, self.box
        binned = (self.amplitude**2).reshape(n // b, b, n // b, b).mean(axis=(1, 3))
        out = np.zeros(self.frame_shape, bool)
        d = n // b
        for qy in range(2):
            for qx in range(2):
                y0, x0 = qy * box + self.margin, qx * box + self.margin
                out[y0:y0 + d, x0:x0 + d] = binned >= threshold
        return out

    # ------------------------------------------------------------------ optics
    def _pupil_field(self, opd_nm: np.ndarray, tilt: np.ndarray | None = None) -> np.ndarray:
        opd = np.asarray(opd_nm, np.float32)
        if opd.shape != (self.n, self.n):
            raise SimShapeError(f"OPD map has shape {opd.shape}, expected ({self.n}, {self.n}) nm")
        ph = opd * self._rad_per_nm + self._phasor
        if tilt is not None:
            ph += tilt
        a = self.amplitude * (self._amp_norm * np.float32(np.sqrt(self.photons)))
        f = self._field
        lo, hi = self._lo, self._lo + self.n
        f[lo:hi, lo:hi].real = a * np.cos(ph)
        f[lo:hi, lo:hi].imag = a * np.sin(ph)
        return f

    def _focal(self, opd_nm: np.ndarray, tilt: np.ndarray | None = None) -> np.ndarray:
        f = self._pupil_field(opd_nm, tilt)
        lo, hi = self._lo, self._lo + self.n
        # Rows outside the pupil block are zero: transform along x only where there is light.
        tmp = np.zeros_like(f)
        tmp[lo:hi] = scipy.fft.fft(f[lo:hi], axis=1, workers=1)
        return scipy.fft.fft(tmp, axis=0, workers=1, overwrite_x=True)

    def _detector(self, focal: np.ndarray, mask: np.ndarray) -> np.ndarray:
        c0, c1 = self._c0, self._c0 + self._crop
        g = scipy.fft.ifft(focal * mask, axis=0, workers=1, overwrite_x=True)[c0:c1]
        g = scipy.fft.ifft(g, axis=1, workers=1, overwrite_x=True)[:, c0:c1]
        return g.real**2 + g.imag**2

    def intensity(self, opd_nm: np.ndarray) -> np.ndarray:
        """Crop of the detector-plane intensity at simulation sampling, (2Pb, 2Pb) float32 photons."""
        acc = None
        if self._tilts is not None:
            for tilt in self._tilts:
                img = self._detector(self._focal(opd_nm, tilt), self._masks[0])
                acc = img if acc is None else acc + img
        else:
            focal = self._focal(opd_nm)
            for mask in self._masks:
                img = self._detector(focal, mask)
                acc = img if acc is None else acc + img
        if self.n_steps > 1:
            acc *= np.float32(1.0 / self.n_steps)
        return acc

    def frame(self, opd_nm: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Noiseless detector frame for an OPD map.

        Parameters
        ----------
        opd_nm : ndarray
            (N, N) OPD in nm over the pupil grid.
        out : ndarray, optional
            (2P, 2P) float32 array to write into.

        Returns
        -------
        ndarray
            (2P, 2P) float32, photons per pixel; sums to ``photons`` less what falls outside the pupil boxes.
        """
        img = self.intensity(opd_nm)
        p2, b = 2 * self.box, self.b
        binned = img.reshape(p2, b, p2, b).sum(axis=(1, 3), dtype=np.float32)
        if out is None:
            return binned
        out[...] = binned
        return out

    def frames(self, opd_batch: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Noiseless frames for a batch of OPD maps, (B, N, N) nm -> (B, 2P, 2P) float32 photons."""
        opd_batch = np.asarray(opd_batch, np.float32)
        if opd_batch.ndim != 3:
            raise SimShapeError(f"opd_batch must be (B, {self.n}, {self.n}), got {opd_batch.shape}")
        out = np.empty((len(opd_batch),) + self.frame_shape, np.float32) if out is None else out
        for i, opd in enumerate(opd_batch):
            self.frame(opd, out=out[i])
        return out

    def reference_frame(self) -> np.ndarray:
        """Frame of a flat wavefront (cached), (2P, 2P) float32 photons."""
        if self._reference is None or self._reference[0] != self.photons:
            self._reference = (self.photons, self.frame(np.zeros((self.n, self.n), np.float32)))
        return self._reference[1].copy()

    def full_plane_power(self, opd_nm: np.ndarray) -> float:
        """Total power of the whole M x M detector plane with no field stop (equals ``photons``: Parseval)."""
        u = (np.arange(self.m) - (self.m - 1) / 2) / self.m
        pyr = np.exp(-1j * np.pi * self.sep * (np.abs(u[:, None]) + np.abs(u[None, :])))
        g = scipy.fft.ifft2(self._focal(opd_nm) * pyr, workers=1)
        return float(np.sum(np.abs(g) ** 2))


def _pixel_mean_abs(v: np.ndarray, m: int, supersample: int = 8) -> np.ndarray:
    """Mean of |v| over each focal pixel (width 1/m): the facet surface averaged over the pixel.

    A shifted (modulated) mask puts the apex inside a pixel; averaging the surface there, as hcipy's fast method
    does, halves the error of the fast method against tilting the input (1 % instead of 2.4 % rms at q = 3).
    Where a pixel does not straddle the apex the mean equals |v| exactly, so the unmodulated mask is unchanged.
    """
    off = (np.arange(supersample) - (supersample - 1) / 2) / (supersample * m)
    return np.abs(v[:, None] + off[None, :]).mean(axis=1)
