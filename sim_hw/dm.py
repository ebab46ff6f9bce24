"""Deformable mirror: Gaussian influence functions on a square actuator grid, after the atmosphere in the chain.

The DM is separable: its surface is ``Gy @ C @ Gx.T`` with ``G`` the (N, n_act) 1-D Gaussian profiles, so one
update costs two small matrix products instead of an (N^2, n_act^2) influence matrix product. Commands are um of
mirror surface per actuator (MagAO-X convention); the OPD is twice the surface, in nm.

Misregistration (``shift_act``, ``rotation_deg``) moves the physical actuator grid against the pupil; the nominal
:attr:`DeformableMirror.profiles` (what the modal basis and the M2C are built on) do not move. A shift keeps the
surface separable (shifted profiles); a rotation makes each actuator's Gaussian a product of its own x and y
profiles, so the surface is ``(Gy * c) @ Gx.T`` over all n_act^2 actuators (isotropic Gaussians stay exact).
"""

from __future__ import annotations

import numpy as np

from .errors import SimShapeError

__all__ = ["DeformableMirror", "gaussian_profiles"]


def gaussian_profiles(n: int, diameter_m: float, n_act: int, pitch_m: float, crosstalk: float,
                      centres_m: np.ndarray | None = None) -> np.ndarray:
    """(n, n_act) 1-D influence profiles: exp(-x^2 / 2 sigma^2), sigma = pitch / sqrt(-2 ln crosstalk).

    ``crosstalk`` is the influence at the neighbouring actuator (0.15 for Boston Micromachines MEMS, as hcipy).
    ``centres_m`` (any length) replaces the nominal actuator positions, m from the pupil centre.
    """
    x = (np.arange(n) - (n - 1) / 2) * (diameter_m / n)
    a = (np.arange(n_act) - (n_act - 1) / 2) * pitch_m if centres_m is None else np.asarray(centres_m, float)
    sigma = pitch_m / np.sqrt(-2.0 * np.log(crosstalk))
    return np.exp(-((x[:, None] - a[None, :]) ** 2) / (2 * sigma**2))


class DeformableMirror:
    """Gaussian-influence DM over the (N, N) pupil grid.

    Parameters
    ----------
    cfg : DmConfig
        ``n_act``, ``crosstalk``, ``pitch_m`` (0 -> D / n_act), ``stroke_um``.
    n : int
        Pupil grid pixels across the diameter.
    diameter_m : float
        Pupil diameter, m.
    shift_act : (float, float)
        Misregistration: (x, y) shift of the actuator grid against the pupil, actuator pitches.
    rotation_deg : float
        Misregistration: rotation of the grid about the pupil centre (before the shift), degrees, from +x to +y.
    segments : (S, N, N) bool, optional
        A segmented mirror (``dm.segmented``, the ELT's M4 petals): each actuator belongs to the segment its
        nominal centre falls in (``segment_of``) and pushes that segment only, its influence normalised so a
        segment's actuators sum to 1 over it: a segment's piston is a real (exact) degree of freedom and no
        actuator couples two segments across a spider.
    segment_of : callable, optional
        ``segment_of(y_m, x_m) -> segment index`` of a position (m from the pupil centre); needed with
        ``segments``.
    """

    def __init__(self, cfg, n: int, diameter_m: float, shift_act: tuple[float, float] = (0.0, 0.0),
                 rotation_deg: float = 0.0, segments: np.ndarray | None = None, segment_of=None):
        self.n_act = na = cfg.n_act
        self.n = n
        self.pitch_m = p = cfg.pitch_m or diameter_m / cfg.n_act
        self.stroke_um = cfg.stroke_um
        self.shift_act = (float(shift_act[0]), float(shift_act[1]))
        self.rotation_deg = float(rotation_deg)
        self.profiles = gaussian_profiles(n, diameter_m, na, p, cfg.crosstalk)   # nominal: the calibrated model
        self._gy = self._gxt = None
        sx, sy = self.shift_act[0] * p, self.shift_act[1] * p
        a = (np.arange(na) - (na - 1) / 2) * p
        if self.rotation_deg:
            ay, ax = np.meshgrid(a, a, indexing="ij")      # actuator (iy, ix) at (ax, ay); command order row-major
            t = np.deg2rad(self.rotation_deg)
            cx = (ax * np.cos(t) - ay * np.sin(t)).ravel() + sx
            cy = (ax * np.sin(t) + ay * np.cos(t)).ravel() + sy
            self._gy = gaussian_profiles(n, diameter_m, na, p, cfg.crosstalk, cy).astype(np.float32)
            self._gxt = np.ascontiguousarray(gaussian_profiles(n, diameter_m, na, p, cfg.crosstalk, cx)
                                             .astype(np.float32).T)
            self._g32 = self._g32t = None
        else:
            gy = gaussian_profiles(n, diameter_m, na, p, cfg.crosstalk, a + sy) if sy else self.profiles
            gx = gaussian_profiles(n, diameter_m, na, p, cfg.crosstalk, a + sx) if sx else self.profiles
            self._g32 = gy.astype(np.float32)
            self._g32t = np.ascontiguousarray(gx.astype(np.float32).T)
        self.clipped = 0   # actuators clipped at the stroke limit by the last call
        self.segments = None
        if segments is not None:
            if self.rotation_deg:
                raise SimShapeError("a segmented DM does not take a rotation misregistration")
            ay, ax = np.meshgrid(a, a, indexing="ij")
            own = np.asarray(segment_of(ay, ax), int)             # (n_act, n_act) segment of each actuator
            self.segments = np.asarray(segments, bool)
            self._own = np.stack([own == k for k in range(len(self.segments))]).astype(np.float32)
            # Partition of unity on each segment: a segment's actuators' influences sum to 1 over it, so equal
            # commands move it as a rigid piston (its edges would otherwise sag where the Gaussians of the
            # actuators beyond the spider are missing). Weight = segment mask / that sum.
            gyn, gxn = self.profiles.astype(np.float32), self.profiles.astype(np.float32).T
            total = np.stack([gyn @ o @ gxn for o in self._own])
            self._seg32 = (self.segments / np.maximum(total, 1e-6)).astype(np.float32)

    @property
    def misregistered(self) -> bool:
        """True when the physical grid is shifted or rotated against the nominal one."""
        return bool(self.rotation_deg or any(self.shift_act))

    def _as_grid(self, command_um: np.ndarray) -> np.ndarray:
        c = np.asarray(command_um, np.float32)
        if c.size != self.n_act * self.n_act:
            raise SimShapeError(f"DM command has shape {c.shape}, expected ({self.n_act}, {self.n_act}) or "
                                f"({self.n_act * self.n_act},) um")
        return c.reshape(self.n_act, self.n_act)

    def clip(self, command_um: np.ndarray) -> np.ndarray:
        """Command limited to +-stroke_um (surface); sets :attr:`clipped` to the number of saturated actuators."""
        c = self._as_grid(command_um)
        over = np.abs(c) > self.stroke_um
        self.clipped = int(over.sum())
        return np.clip(c, -self.stroke_um, self.stroke_um) if self.clipped else c

    def surface_um(self, command_um: np.ndarray) -> np.ndarray:
        """Mirror surface (um) over the pupil grid, (N, N) float32, after the stroke limit."""
        c = self.clip(command_um)
        if self._gy is not None:
            return (self._gy * c.reshape(1, -1)) @ self._gxt
        if self.segments is not None:   # each segment moved by its own actuators only
            return np.einsum("syx,syx->yx", self._seg32, self._g32 @ (self._own * c) @ self._g32t)
        return self._g32 @ c @ self._g32t

    def influence(self, mask: np.ndarray) -> np.ndarray:
        """(mask pixels, n_act^2) float64 surface (um) of each nominal actuator's unit poke over ``mask``.

        What a modal basis of a segmented mirror is built on (the separable profiles cannot express the
        segment edges); n_pix x n_act^2, so meant for small grids."""
        g = self.profiles
        h = np.einsum("ya,xb->yxab", g, g)
        if self.segments is not None:
            act_seg = np.argmax(self._own, axis=0)                 # (n_act, n_act) segment of each actuator
            h = h * self._seg32[act_seg].transpose(2, 3, 0, 1)     # its segment's weight at every pixel
        return h[mask].reshape(int(mask.sum()), -1)

    def opd_nm(self, command_um: np.ndarray) -> np.ndarray:
        """Wavefront OPD (nm) = 2 x surface, (N, N) float32."""
        return self.surface_um(command_um) * np.float32(2000.0)

    def flat(self) -> np.ndarray:
        """A zero command, (n_act, n_act) float32."""
        return np.zeros((self.n_act, self.n_act), np.float32)
