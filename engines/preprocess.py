"""The preprocessing kernel: raw WFS camera frame -> engine input (4, P, P) float32.

Where it sits: camera stream ``camwfs`` (2P, 2P) -> :class:`Preprocessor` -> engine (CNN or linear) -> modes.
The daemon runs :meth:`Preprocessor.run` once per frame; the training-data generator runs
:meth:`Preprocessor.run_batch`, which calls the very same kernel frame by frame, so the network is trained on
exactly what the loop will feed it (pwfs-and-cnn.md §7.5).

The math, per frame (MagAO-X ``nnReconstructor`` conventions, pwfs-and-cnn.md §1.2-1.3)::

    d    = raw - dark                                   (dark optional)
    flux = sum(d[mask])                                 (valid-pixel mask, 2-D)
    out[c] = crop_c(d / flux - reference) * image_norm  for c = (y1,x1), (y1,x2), (y2,x1), (y2,x2)
    out[:, :border, :] = out[:, -border:, :] = out[:, :, :border] = out[:, :, -border:] = 0

``reference`` is itself a normalised frame (``normalise_reference``), so a frame equal to the reference gives a
zero input. A flux at or below ``min_flux`` (or not finite) raises :class:`~engines.errors.LowFluxError` and leaves
``out`` untouched: the daemon skips that frame (holds the DM) and opens the loop if it persists.
"""

from __future__ import annotations

import base64
from dataclasses import dataclass, field

import numpy as np

from engines.errors import InputShapeError, LowFluxError

__all__ = ["PreprocessParams", "Preprocessor", "input_valid_mask", "normalise_reference"]


def _b64(a: np.ndarray) -> dict:
    a = np.ascontiguousarray(a)
    return {"dtype": str(a.dtype), "shape": list(a.shape), "b64": base64.b64encode(a.tobytes()).decode("ascii")}


def _unb64(d: dict) -> np.ndarray:
    raw = base64.b64decode(d["b64"])
    return np.frombuffer(raw, dtype=np.dtype(d["dtype"])).reshape(d["shape"]).copy()


def normalise_reference(frame: np.ndarray, mask: np.ndarray | None = None, dark: np.ndarray | None = None) -> np.ndarray:
    """Turn a flat-wavefront frame into the normalised reference ``(frame - dark) / sum_mask(frame - dark)``.

    Parameters
    ----------
    frame : (H, W) array
        Reference frame (ADU, photo-electrons or photons: only ratios matter).
    mask, dark : (H, W) arrays, optional
        Valid-pixel mask for the flux sum (default: every pixel) and dark frame (same units as ``frame``).

    Returns
    -------
    (H, W) float32
    """
    d = np.asarray(frame, dtype=np.float64)
    if dark is not None:
        d = d - np.asarray(dark, dtype=np.float64)
    flux = d[mask.astype(bool)].sum() if mask is not None else d.sum()
    if not np.isfinite(flux) or flux <= 0:
        raise LowFluxError(f"reference frame has no flux ({flux}); record it with the source on", float(flux))
    return (d / flux).astype(np.float32)


@dataclass(frozen=True, eq=False)
class PreprocessParams:
    """Constants of the preprocessing kernel; they travel inside every model file's metadata.

    Parameters
    ----------
    frame_shape : (H, W)
        Raw camera frame shape, pixels; (2P, 2P) for our simulator.
    pupil_box : int
        P, the side of each square pupil crop in pixels (24 small, 64 MagAO-X).
    reference : (H, W) float32
        Normalised reference frame (see :func:`normalise_reference`), dimensionless.
    image_norm : float
        Scale applied after reference subtraction so the training-set input std is about 1 (``imageNorm``).
    quadrant_origins : four (y, x), optional
        Top-left corner of each crop in channel order (y1,x1), (y1,x2), (y2,x1), (y2,x2); default the four
        quadrants of the frame.
    border : int
        Width of the zero frame inside each crop, pixels (MagAO-X ``zeroPad`` = 2).
    dark : (H, W) float32, optional
        Dark frame subtracted first (raw units).
    mask : (H, W) bool, optional
        Valid pixels for the flux sum; default every pixel of the frame.
    min_flux : float
        Flux (raw units, after dark) at or below which a frame raises LowFluxError.
    """

    frame_shape: tuple[int, int]
    pupil_box: int
    reference: np.ndarray
    image_norm: float = 1.0
    quadrant_origins: tuple[tuple[int, int], ...] | None = None
    border: int = 2
    dark: np.ndarray | None = None
    mask: np.ndarray | None = None
    min_flux: float = 0.0
    _origins: tuple[tuple[int, int], ...] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        h, w = (int(v) for v in self.frame_shape)
        p = int(self.pupil_box)
        object.__setattr__(self, "frame_shape", (h, w))
        object.__setattr__(self, "pupil_box", p)
        origins = self.quadrant_origins or ((0, 0), (0, w - p), (h - p, 0), (h - p, w - p))
        origins = tuple((int(y), int(x)) for y, x in origins)
        if len(origins) != 4:
            raise InputShapeError(f"quadrant_origins: need 4 (y, x) corners, got {len(origins)}")
        for y, x in origins:
            if not (0 <= y <= h - p and 0 <= x <= w - p):
                raise InputShapeError(f"quadrant_origins: crop at ({y}, {x}) of size {p} leaves the {h}x{w} frame")
        if not 0 <= self.border < p // 2:
            raise InputShapeError(f"border: must be in [0, {p // 2}), got {self.border}")
        object.__setattr__(self, "_origins", origins)
        for name in ("reference", "dark", "mask"):
            a = getattr(self, name)
            if a is None:
                continue
            a = np.ascontiguousarray(a, dtype=bool if name == "mask" else np.float32)
            if a.shape != (h, w):
                raise InputShapeError(f"{name}: shape {a.shape} != frame_shape {(h, w)}; record it on this camera")
            a.flags.writeable = False
            object.__setattr__(self, name, a)
        if self.reference is None:
            raise InputShapeError("reference: required (a normalised flat-wavefront frame)")

    @property
    def origins(self) -> tuple[tuple[int, int], ...]:
        """The four crop corners actually used, (y, x) in channel order."""
        return self._origins

    @property
    def input_shape(self) -> tuple[int, int, int]:
        """Engine input shape (4, P, P)."""
        return (4, self.pupil_box, self.pupil_box)

    def to_dict(self) -> dict:
        """JSON-ready form (arrays as base64 float32/bool), as stored in model metadata."""
        return {
            "frame_shape": list(self.frame_shape),
            "pupil_box": self.pupil_box,
            "quadrant_origins": [list(o) for o in self.origins],
            "border": self.border,
            "image_norm": float(self.image_norm),
            "min_flux": float(self.min_flux),
            "reference": _b64(self.reference),
            "dark": None if self.dark is None else _b64(self.dark),
            "mask": None if self.mask is None else _b64(self.mask),
        }

    @classmethod
    def from_dict(cls, d: dict) -> PreprocessParams:
        """Inverse of :meth:`to_dict`; raises KeyError/ValueError on a malformed dict (callers wrap it)."""
        return cls(
            frame_shape=tuple(d["frame_shape"]),
            pupil_box=d["pupil_box"],
            reference=_unb64(d["reference"]),
            image_norm=d["image_norm"],
            quadrant_origins=tuple(tuple(o) for o in d["quadrant_origins"]),
            border=d["border"],
            dark=None if d.get("dark") is None else _unb64(d["dark"]),
            mask=None if d.get("mask") is None else _unb64(d["mask"]),
            min_flux=d.get("min_flux", 0.0),
        )

    def replace(self, **changes) -> PreprocessParams:
        """Copy with some fields changed (e.g. a fresh dark or reference from the daemon's config)."""
        kw = {k: getattr(self, k) for k in ("frame_shape", "pupil_box", "reference", "image_norm",
                                            "quadrant_origins", "border", "dark", "mask", "min_flux")}
        kw.update(changes)
        return PreprocessParams(**kw)


class Preprocessor:
    """Allocation-free per-frame kernel built from :class:`PreprocessParams`.

    Parameters
    ----------
    params : PreprocessParams
    """

    def __init__(self, params: PreprocessParams) -> None:
        self.params = params
        p, b = params.pupil_box, params.border
        h, w = params.frame_shape
        self._work = np.empty(h * w, np.float32)
        self._out_ok: np.ndarray | None = None  # last ``out`` that passed the checks, and its flat view
        self._out_flat: np.ndarray | None = None
        self._raw_key: np.ndarray | None = None  # last float32 C-contiguous raw frame, and its flat view
        self._raw_flat: np.ndarray | None = None
        # flux = one BLAS dot with the mask (all ones without a mask): ~2 µs, where ndarray.sum() costs ~4
        self._fluxw = (np.ones(h * w, np.float32) if params.mask is None
                       else params.mask.astype(np.float32).ravel())
        # One gather maps the frame onto the (4, P, P) output in a single pass: index of the source pixel of
        # every output pixel, a 0/1 vector that zeroes the border, and the reference crops pre-scaled by
        # image_norm (border already zero). Per frame: take, two multiplies, one subtract, all in place.
        yy, xx = np.mgrid[0:p, 0:p]
        index = np.empty((4, p, p), np.intp)
        ref = np.zeros((4, p, p), np.float32)
        for c, (y, x) in enumerate(params.origins):
            index[c] = (yy + y) * w + (xx + x)
            ref[c] = params.reference[y:y + p, x:x + p] * np.float32(params.image_norm)
        inner = np.zeros((p, p), np.float32)
        inner[b:p - b, b:p - b] = 1.0
        ref *= inner
        self._ref = ref
        self._index = index.ravel()
        self._inner = np.ascontiguousarray(np.broadcast_to(inner, (4, p, p))).ravel()
        self._ref_flat = ref.ravel()
        # Fast path when the four crops sit on a 2x2 grid (the quadrants, or any pupils aligned in rows and
        # columns): one strided copy of the four inner regions into a buffer whose 2-px border stays zero
        # forever, then a multiply into ``out`` and the reference subtraction; no index gather, no border
        # multiply (the zero border times the scale is zero, minus the zero reference border). Same values.
        (y0, x0), (y1, x1), (y2, x2), (y3, x3) = params.origins
        self._grid = y0 == y1 and y2 == y3 and x0 == x2 and x1 == x3
        self._crops = np.zeros((4, p, p), np.float32)
        self._crops_flat = self._crops.reshape(-1)
        self._crops_inner = self._crops.reshape(2, 2, p, p)[:, :, b:p - b, b:p - b]
        item = np.dtype(np.float32).itemsize
        self._grid_start = (y0 + b) * w + x0 + b
        self._grid_shape = (2, 2, p - 2 * b, p - 2 * b)
        self._grid_strides = ((y2 - y0) * w * item, (x1 - x0) * item, w * item, item)
        self._view_key: object = None  # the array the cached strided view reads (raw frame or _work)
        self._view: np.ndarray | None = None
        # flux of the frames normalised since the owner last reset these (the daemon's bright/faint switch)
        self.flux_sum = 0.0
        self.flux_frames = 0

    @property
    def input_shape(self) -> tuple[int, int, int]:
        """Output shape (4, P, P)."""
        return self.params.input_shape

    def run(self, raw: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Preprocess one raw frame into ``out`` (no allocation).

        Parameters
        ----------
        raw : (H, W) array, any real dtype
            Raw camera frame (ADU or photo-electrons).
        out : (4, P, P) float32, C-contiguous
            Destination; written completely (border included).

        Returns
        -------
        out

        Raises
        ------
        InputShapeError
            ``raw`` or ``out`` has the wrong shape / dtype.
        LowFluxError
            Flux over the mask <= ``min_flux`` or not finite; ``out`` untouched.
        """
        prm = self.params
        if raw.shape != prm.frame_shape:
            raise InputShapeError(f"raw frame shape {raw.shape} != {prm.frame_shape} (camera ROI changed?)")
        if out is not self._out_ok or out.shape != self._ref.shape:  # same buffer every frame: dtype checked once
            if out.shape != self._ref.shape or out.dtype != np.float32 or not out.flags.c_contiguous:
                raise InputShapeError(f"out must be C-contiguous float32 {self._ref.shape}, got {out.dtype} "
                                      f"{out.shape}")
            self._out_ok, self._out_flat = out, out.reshape(-1)
        if prm.dark is not None:
            src = np.subtract(raw.reshape(-1), prm.dark.reshape(-1), out=self._work, casting="unsafe")
            key = self._work
        elif raw is self._raw_key:  # the loop's frame buffer, validated below on its first frame
            src = key = self._raw_flat
        elif raw.dtype == np.float32 and raw.flags.c_contiguous:
            src = raw.reshape(-1)  # a view: no copy of the frame at all
            self._raw_key, self._raw_flat = raw, src
            key = src
        else:
            src = self._work
            np.copyto(src, raw.reshape(-1), casting="unsafe")
            key = self._work
        flux = float(np.dot(src, self._fluxw))
        if not (flux > prm.min_flux) or flux != flux or flux == float("inf"):
            raise LowFluxError(f"frame flux {flux:.4g} <= min_flux {prm.min_flux:.4g} (source lost or shutter "
                               "closed?); frame skipped", flux)
        self.flux_sum += flux
        self.flux_frames += 1
        flat = self._out_flat
        scale = float(prm.image_norm) / flux  # a Python float: numpy applies it as float32, as np.float32(scale) would
        if self._grid:
            if key is not self._view_key:  # the loop passes the same buffer every frame: build the view once
                self._view = np.lib.stride_tricks.as_strided(src[self._grid_start:], self._grid_shape,
                                                             self._grid_strides, writeable=False)
                self._view_key = key
            np.copyto(self._crops_inner, self._view)
            np.multiply(self._crops_flat, scale, out=flat)
        else:
            np.take(src, self._index, out=flat)
            np.multiply(flat, scale, out=flat)
            np.multiply(flat, self._inner, out=flat)
        np.subtract(flat, self._ref_flat, out=flat)
        return out

    def run_batch(self, raw: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Preprocess a stack of frames with the same kernel as :meth:`run` (for training data).

        Parameters
        ----------
        raw : (N, H, W) array
        out : (N, 4, P, P) float32, optional

        Returns
        -------
        (N, 4, P, P) float32

        Raises
        ------
        LowFluxError
            On the first frame without flux; the message gives its index.
        """
        raw = np.asarray(raw)
        if raw.ndim != 3:
            raise InputShapeError(f"run_batch expects (N, H, W) frames, got shape {raw.shape}")
        if out is None:
            out = np.empty((raw.shape[0], *self._ref.shape), np.float32)
        elif out.shape != (raw.shape[0], *self._ref.shape) or out.dtype != np.float32:
            raise InputShapeError(f"out must be float32 {(raw.shape[0], *self._ref.shape)}, got {out.dtype} {out.shape}")
        for i in range(raw.shape[0]):
            try:
                self.run(raw[i], out[i])
            except LowFluxError as exc:
                raise LowFluxError(f"frame {i}: {exc}", exc.flux) from None
        return out


def input_valid_mask(input_shape: tuple[int, int, int], border: int = 2) -> np.ndarray:
    """(4, P, P) bool: the engine-input pixels inside the zero border, which the preprocessing never zeroes (the
    columns a control matrix keeps, the pixels the CNN's linear path reads)."""
    mask = np.zeros(input_shape, bool)
    mask[:, border : input_shape[1] - border, border : input_shape[2] - border] = True
    return mask
