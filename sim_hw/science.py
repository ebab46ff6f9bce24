"""Science camera: the PSF of the residual wavefront at the science wavelength, its Strehl ratio and pointing.

At the end of the chain (after DM correction). Two Strehl ratios, both normalised by the peak of the unaberrated
PSF of the same pupil, which sits on the optical axis (zero spatial frequency):

- **on axis** (:attr:`ScienceCamera.strehl_long`, the headline, and :meth:`ScienceCamera.strehl_on_axis`): the PSF
  at the optical axis. A DFT at zero frequency is the sum of the pupil field, so one frame's value is
  ``|sum E|^2 / |sum A|^2`` exactly, sub-pixel exact and independent of the image sampling; the long exposure is
  the mean of that over the frames, which is exactly the mean PSF at the axis. A static pointing error counts
  against it, as it does on a real detector at the target's position.
- **peak anywhere** (:meth:`ScienceCamera.strehl`, :attr:`ScienceCamera.strehl_long_peak`): the peak of the
  *continuous* PSF wherever it falls. The sampled image (``oversampling`` px per lambda/D) only starts the search,
  and the peak is refined to 1/2000 of a pixel by evaluating the PSF between samples, so a pure tilt reads 1
  wherever the PSF centre falls (the peak pixel alone reads 0.84 for a 0.25 lambda/D tilt at 2 px per lambda/D).
  Between samples: the instantaneous PSF from the pupil field by a matrix Fourier transform; the long exposure
  from its mean OTF, exact because a PSF sampled at >= 2 px per lambda/D holds every spatial frequency of the
  pupil's autocorrelation. A loop sitting at a static tilt reads high here (its mean PSF is sharp, off axis).

``strehl_marechal`` gives exp(-sigma^2) as a cross-check. :class:`TipTilt` splits a residual into piston, tip,
tilt and the high orders (:class:`ResidualTerms`); the camera keeps that split of every accumulated frame
(:meth:`ScienceCamera.frame_terms`, :attr:`ScienceCamera.last_terms`) and their mean tip/tilt, the static pointing
offset (:attr:`ScienceCamera.pointing_nm`, :attr:`ScienceCamera.pointing_lambda_over_d`). Everything long-exposure
accumulates over the frames passed to :meth:`ScienceCamera.accumulate`; :meth:`ScienceCamera.long_exposure_summary`
gathers it.

Cost: the image is one zero-padded FFT per frame, done as pocketfft's ``fft2`` does it (columns, then rows) but
transforming along the columns only those that hold the pupil, in place: the same values bit for bit
(``sim_hw.legacy`` keeps the plain version, ``tests/sim_hw/test_step_equality.py`` compares).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.fft

from .errors import SimShapeError
from .screens import power_law_opd

NCPA_SEED = 0x4E435041
"""Mixed into the seed of an NCPA map (:func:`ncpa_map`), so that it never repeats a screen of the same seed."""

__all__ = ["ScienceCamera", "ResidualTerms", "TipTilt", "residual_rms_nm", "residual_terms"]

# Peak refinement: a 5x5 grid around the best point, shrunk by SHRINK per stage, STAGES stages: the last spacing is
# 1/(2 * SHRINK**(STAGES-1)) px, where the PSF is flat to ~1e-6 of its peak.
_GRID = np.linspace(-1.0, 1.0, 5)
_SHRINK = 4.0
_STAGES = 6


def ncpa_map(mask: np.ndarray, rms_nm: float, index: float, seed: int) -> np.ndarray:
    """A static science-path aberration (NCPA): a power-law map with piston and tip-tilt removed (a science tilt
    is a pointing offset, not an aberration), ``rms_nm`` over ``mask``, zero outside it, from
    ``default_rng([seed, NCPA_SEED])``."""
    m = np.asarray(mask, bool)
    opd = power_law_opd(np.random.default_rng([seed, NCPA_SEED]), m.shape[0], index, 1.0, mask=m)
    y, x = np.indices(m.shape)
    a = np.stack([np.ones(m.sum()), x[m], y[m]], axis=1)
    v = opd[m] - a @ np.linalg.lstsq(a, opd[m].astype(np.float64), rcond=None)[0]
    out = np.zeros_like(opd)
    out[m] = v * (rms_nm / max(float(np.sqrt(np.mean(v**2))), 1e-30))
    return out


def residual_rms_nm(opd_nm: np.ndarray, mask: np.ndarray) -> float:
    """Piston-removed rms of an OPD map over a boolean mask, nm."""
    v = np.asarray(opd_nm)[mask].astype(np.float64)
    return float(np.sqrt(np.mean((v - v.mean()) ** 2)))


@dataclass(frozen=True)
class ResidualTerms:
    """A residual OPD split over the pupil mask: piston removed, the least-squares plane, the rest (nm).

    Attributes
    ----------
    tip_nm, tilt_nm : float
        Plane coefficients on the x (column) and y (row) ramps, each ramp normalised to unit rms over the mask:
        the signed rms of the tip (tilt) part of the OPD.
    tt_rms_nm : float
        rms of the fitted plane over the mask (``hypot(tip_nm, tilt_nm)`` on a pupil symmetric in x and y).
    ho_rms_nm : float
        rms of the OPD less piston and plane over the mask (the high orders).
    rms_nm : float
        Piston-removed rms (:func:`residual_rms_nm`); ``rms_nm**2 = tt_rms_nm**2 + ho_rms_nm**2``.
    pointing_lambda_over_d : (float, float)
        (x, y) displacement of the PSF that the plane causes on the science image, lambda/D at the camera's
        wavelength (+x: increasing column, +y: increasing row of the cut-out).
    """

    tip_nm: float
    tilt_nm: float
    tt_rms_nm: float
    ho_rms_nm: float
    rms_nm: float
    pointing_lambda_over_d: tuple[float, float]


class TipTilt:
    """Least-squares piston + tip + tilt over a boolean pupil mask, precomputed for fast per-frame splits.

    Parameters
    ----------
    mask : ndarray of bool
        (N, N) pupil mask on a grid of N px per telescope diameter D.
    wavelength_nm : float
        For :attr:`ResidualTerms.pointing_lambda_over_d`: a slope of ``wavelength_nm / N`` nm per px moves the PSF
        by 1 lambda/D.
    """

    def __init__(self, mask: np.ndarray, wavelength_nm: float):
        self.mask = np.asarray(mask, bool)
        self.n = self.mask.shape[0]
        self.wavelength_nm = float(wavelength_nm)
        yy, xx = np.nonzero(self.mask)
        x, y = xx - xx.mean(), yy - yy.mean()
        basis = np.stack([np.ones_like(x), x, y]).astype(np.float64)     # (3, n_mask)
        self._proj = np.linalg.pinv(basis.T)                             # (3, n_mask): LS coefficients
        self._cov = np.cov(np.stack([x, y]), bias=True)                  # covariance of the ramps over the mask
        self.ramp_rms_px = np.sqrt(np.diag(self._cov))                   # rms of x and y over the mask, px

    def coefficients(self, opd_nm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(masked OPD float64, LS coefficients [piston nm, slope_x nm/px, slope_y nm/px])."""
        v = np.asarray(opd_nm)[self.mask].astype(np.float64)
        return v, self._proj @ v

    def split(self, opd_nm: np.ndarray) -> ResidualTerms:
        """:class:`ResidualTerms` of one OPD map (nm)."""
        return self.terms(*self.coefficients(opd_nm))

    def terms(self, values: np.ndarray, coefficients: np.ndarray) -> ResidualTerms:
        """:class:`ResidualTerms` from :meth:`coefficients`' output."""
        var = float(np.mean((values - values.mean()) ** 2))
        s = coefficients[1:]
        tt_var = float(s @ self._cov @ s)
        # the LS residual is orthogonal to the plane: its variance is what is left (clipped at 0 against round-off)
        ho_var = max(var - tt_var, 0.0)
        k = self.n / self.wavelength_nm
        return ResidualTerms(float(s[0] * self.ramp_rms_px[0]), float(s[1] * self.ramp_rms_px[1]),
                             float(np.sqrt(tt_var)), float(np.sqrt(ho_var)), float(np.sqrt(var)),
                             (float(s[0] * k), float(s[1] * k)))


def residual_terms(opd_nm: np.ndarray, mask: np.ndarray, wavelength_nm: float = 1600.0) -> ResidualTerms:
    """:class:`ResidualTerms` of one OPD map over ``mask`` (builds a :class:`TipTilt`: keep one for many maps)."""
    return TipTilt(mask, wavelength_nm).split(opd_nm)


_TERM_KEYS = ("tip_nm", "tilt_nm", "tt_rms_nm", "ho_rms_nm", "rms_nm", "strehl_on_axis")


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
        self.n = n = pupil.shape[0]
        self.wavelength_nm = cfg.wavelength_nm
        self.m = m = max(cfg.oversampling * self.n, cfg.image_px)
        self.image_px = min(cfg.image_px, self.m)
        self.amplitude = np.sqrt(np.asarray(pupil, np.float32))
        self.mask = pupil >= 0.5
        self._rad_per_nm = np.float32(2 * np.pi / cfg.wavelength_nm)
        self._coords = np.arange(self.n, dtype=np.float64)
        self._peak_flat = 1.0
        self._peak_flat = float(np.abs(self.amplitude.astype(np.float64).sum()) ** 2)
        self.tiptilt = TipTilt(self.mask, cfg.wavelength_nm)
        # work buffers of _full: the pupil columns (rows n.. stay zero), a copy to transform, the padded plane, image
        self._cols = np.zeros((m, n), np.complex64)
        self._colwork = np.empty((m, n), np.complex64)
        self._plane = np.empty((m, m), np.complex64)
        self._image = np.empty((m, m), np.float32)
        self._image2 = np.empty((m, m), np.float32)
        self.last_terms: ResidualTerms | None = None
        """The split (:class:`ResidualTerms`) of the last frame passed to :meth:`accumulate`."""
        self.reset()

    def reset(self) -> None:
        """Forget the long exposure."""
        self._sum = np.zeros((self.m, self.m), np.float64)  # the full image: its OTF gives the peak between samples
        self._count = 0
        self._image_count = 0
        self._on_axis_sum = 0.0
        self._slope_sum = np.zeros(2)
        self._terms: list[tuple[float, ...]] = []           # per frame, in _TERM_KEYS order
        self.last_terms = None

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
        """The whole m x m image, unshifted (optical axis at [0, 0]), normalised to the unaberrated peak.

        A work buffer, overwritten by the next call. The FFT of the zero-padded field as pocketfft's ``fft2`` does
        it (axis 0, then axis 1), transforming along axis 0 only the n columns that hold the pupil (the others
        transform to exact zeros): bit for bit ``scipy.fft.fft2`` of the padded field."""
        w = self._colwork
        w[...] = self._fill(opd_nm)
        n = self.n
        w = scipy.fft.fft(w, axis=0, workers=1, overwrite_x=True)
        f = self._plane
        f[:, :n] = w
        f[:, n:] = 0.0
        f = scipy.fft.fft(f, axis=1, workers=1, overwrite_x=True)
        # (re^2 + im^2) / peak: the float32 operations of the plain expression, in place
        img, im2 = self._image, self._image2
        np.square(f.real, out=img)
        np.square(f.imag, out=im2)
        img += im2
        img /= np.float32(self._peak_flat)
        return img

    def _fill(self, opd_nm: np.ndarray) -> np.ndarray:
        """The complex64 pupil field into the first n rows of the (m, n) column buffer (the rest stays zero)."""
        opd = np.asarray(opd_nm, np.float32)
        if opd.shape != (self.n, self.n):
            raise SimShapeError(f"OPD map has shape {opd.shape}, expected ({self.n}, {self.n}) nm")
        ph = opd * self._rad_per_nm
        c = self._cols
        c[: self.n].real = self.amplitude * np.cos(ph)
        c[: self.n].imag = self.amplitude * np.sin(ph)
        return c

    def _cutout(self, full: np.ndarray) -> np.ndarray:
        # The on-axis sample is [0, 0]: the centre of the cut-out. fftshift then the central block, as four block
        # copies: cut-out row j is image row (j - h) mod m (the same values as np.fft.fftshift + slicing).
        p, h, m = self.image_px, self.image_px // 2, self.m
        out = np.empty((p, p), full.dtype)
        out[:h, :h] = full[m - h:, m - h:]
        out[:h, h:] = full[m - h:, :p - h]
        out[h:, :h] = full[:p - h, m - h:]
        out[h:, h:] = full[:p - h, :p - h]
        return out

    def _peak_pixel(self, full: np.ndarray, m: int) -> tuple[float, float]:
        """Brightest sample inside the camera's field (the cut-out): a PSF pushed out of the field is lost, as on
        the real camera, and the periodic FFT image never wraps a far-off PSF back onto the axis."""
        cut = self._cutout(full)
        iy, ix = np.unravel_index(int(np.argmax(cut)), cut.shape)
        h = self.image_px // 2
        return float(iy - h), float(ix - h)

    def psf(self, opd_nm: np.ndarray) -> np.ndarray:
        """PSF (image_px, image_px) float32 normalised so the unaberrated peak is 1, optical axis at the centre."""
        return self._cutout(self._full(opd_nm))

    def strehl(self, opd_nm: np.ndarray) -> float:
        """Instantaneous Strehl ratio: peak of the continuous PSF / unaberrated peak (position independent)."""
        return self._strehl(opd_nm, self._full(opd_nm))

    def strehl_on_axis(self, opd_nm: np.ndarray) -> float:
        """Instantaneous on-axis Strehl: the PSF at the optical axis / the unaberrated peak, ``|sum E|^2 / |sum A|^2``
        (exact at any sampling: a DFT at zero frequency is the sum). The value :meth:`accumulate` adds: the
        complex64 field of the image (float32 phase, ~1e-8 relative) summed in float64."""
        return abs(complex(np.sum(self._fill(opd_nm)[: self.n], dtype=np.complex128))) ** 2 / self._peak_flat

    def _strehl(self, opd_nm: np.ndarray, full: np.ndarray) -> float:
        field = self._field(opd_nm)
        start = self._peak_pixel(full, self.m)
        return self._refine(lambda ky, kx: self._intensity_at(field, ky, kx), start) / self._peak_flat

    def strehl_marechal(self, opd_nm: np.ndarray) -> float:
        """exp(-(2 pi sigma / lambda)^2) with sigma the piston-removed rms over the pupil mask."""
        s = residual_rms_nm(opd_nm, self.mask) * 2 * np.pi / self.wavelength_nm
        return float(np.exp(-s * s))

    def accumulate(self, opd_nm: np.ndarray, *, with_strehl: bool = True,
                   image: bool = True) -> tuple[np.ndarray | None, float]:
        """Add a frame to the long exposure; returns (instantaneous PSF cut-out, its peak Strehl or NaN when
        ``with_strehl`` is false: the peak search costs more than the image, so the simulator asks only for the
        frames it publishes).

        Every frame adds its on-axis Strehl (:attr:`strehl_long`) and its :class:`ResidualTerms`
        (:meth:`frame_terms`, :attr:`last_terms`, :attr:`pointing_nm`). ``image=False`` skips the image, the one
        FFT (about 80 % of the cost): the frame then counts in neither :attr:`long_exposure` nor
        :attr:`strehl_long_peak`, and the returned cut-out is None (unless ``with_strehl``, which needs it)."""
        full = self._full(opd_nm) if image or with_strehl else None
        c = self._cols if full is not None else self._fill(opd_nm)
        if image:
            self._sum += full
            self._image_count += 1
        self._count += 1
        # the image at the optical axis, from the field itself (float64 sum of the complex64 field)
        on_axis = abs(complex(np.sum(c[: self.n], dtype=np.complex128))) ** 2 / self._peak_flat
        self._on_axis_sum += on_axis
        values, coef = self.tiptilt.coefficients(opd_nm)
        t = self.tiptilt.terms(values, coef)
        self.last_terms = t
        self._slope_sum += coef[1:]
        self._terms.append((t.tip_nm, t.tilt_nm, t.tt_rms_nm, t.ho_rms_nm, t.rms_nm, on_axis))
        strehl = self._strehl(opd_nm, full) if with_strehl else float("nan")
        return (self._cutout(full) if full is not None else None), strehl

    @property
    def frames(self) -> int:
        """Frames in the long exposure (:attr:`strehl_long`, :attr:`pointing_nm`, :meth:`frame_terms`)."""
        return self._count

    @property
    def image_frames(self) -> int:
        """Frames in the long-exposure image (:attr:`long_exposure`, :attr:`strehl_long_peak`)."""
        return self._image_count

    @property
    def long_exposure(self) -> np.ndarray:
        """Mean PSF cut-out of the accumulated frames, unaberrated peak = 1 (zeros before the first)."""
        return self._cutout(self._sum / max(self._image_count, 1)).astype(np.float32)

    @property
    def strehl_long(self) -> float:
        """Long-exposure on-axis Strehl, the headline: the mean PSF at the optical axis / unaberrated peak, i.e.
        the mean over the frames of ``|sum E|^2 / |sum A|^2`` (0 before the first frame)."""
        return self._on_axis_sum / self._count if self._count else 0.0

    @property
    def strehl_long_peak(self) -> float:
        """Long-exposure peak Strehl: the peak of the continuous mean PSF wherever it falls (0 before the first
        frame). A loop sitting at a static tilt reads high here; :attr:`strehl_long` counts the offset."""
        if not self._image_count:
            return 0.0
        mean = self._sum / self._image_count
        otf = np.fft.ifft2(mean)
        start = self._peak_pixel(mean, self.m)
        return self._refine(lambda ky, kx: self._long_intensity_at(otf, ky, kx), start)

    @property
    def pointing_nm(self) -> tuple[float, float]:
        """Static pointing offset: the mean (tip, tilt) over the accumulated frames, nm on the unit-rms x and y
        ramps of the pupil (as :class:`ResidualTerms`); (0, 0) before the first frame."""
        if not self._count:
            return (0.0, 0.0)
        s = self._slope_sum / self._count * self.tiptilt.ramp_rms_px
        return (float(s[0]), float(s[1]))

    @property
    def pointing_lambda_over_d(self) -> tuple[float, float]:
        """Static pointing offset as the (x, y) displacement of the long-exposure PSF, lambda/D at the science
        wavelength (+x: increasing column, +y: increasing row of the cut-out); (0, 0) before the first frame."""
        if not self._count:
            return (0.0, 0.0)
        s = self._slope_sum / self._count * (self.n / self.wavelength_nm)
        return (float(s[0]), float(s[1]))

    def frame_terms(self) -> dict[str, np.ndarray]:
        """Per accumulated frame, float64 arrays: ``tip_nm``, ``tilt_nm``, ``tt_rms_nm``, ``ho_rms_nm``,
        ``rms_nm`` (:class:`ResidualTerms`) and ``strehl_on_axis``."""
        a = np.asarray(self._terms, np.float64).reshape(-1, len(_TERM_KEYS))
        return {k: a[:, i].copy() for i, k in enumerate(_TERM_KEYS)}

    def long_exposure_summary(self) -> dict[str, float]:
        """The long exposure in numbers: ``frames``, ``strehl_long`` (on axis), ``strehl_long_peak``, the static
        pointing (``pointing_tip_nm``, ``pointing_tilt_nm``, ``pointing_x_lambda_over_d``,
        ``pointing_y_lambda_over_d`` and its length ``pointing_lambda_over_d``), the medians over the frames of
        ``tt_rms_nm``, ``ho_rms_nm``, ``rms_nm`` (``*_median``) and ``wavelength_nm``."""
        t = self.frame_terms()
        px, py = self.pointing_lambda_over_d
        tip, tilt = self.pointing_nm

        def med(key: str) -> float:
            return float(np.median(t[key])) if self._count else float("nan")

        return {"frames": self._count, "strehl_long": self.strehl_long, "strehl_long_peak": self.strehl_long_peak,
                "pointing_tip_nm": tip, "pointing_tilt_nm": tilt, "pointing_x_lambda_over_d": px,
                "pointing_y_lambda_over_d": py, "pointing_lambda_over_d": float(np.hypot(px, py)),
                "tt_rms_nm_median": med("tt_rms_nm"), "ho_rms_nm_median": med("ho_rms_nm"),
                "rms_nm_median": med("rms_nm"), "wavelength_nm": float(self.wavelength_nm)}
