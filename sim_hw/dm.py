"""Deformable mirror: Gaussian influence functions on a square actuator grid, after the atmosphere in the chain.

The DM is separable: its surface is ``Gy @ C @ Gx.T`` with ``G`` the (N, n_act) 1-D Gaussian profiles, so one
update costs two small matrix products instead of an (N^2, n_act^2) influence matrix product. Commands are um of
mirror surface per actuator (MagAO-X convention); the OPD is twice the surface, in nm.
"""

from __future__ import annotations

import numpy as np

from .errors import SimShapeError

__all__ = ["DeformableMirror", "gaussian_profiles"]


def gaussian_profiles(n: int, diameter_m: float, n_act: int, pitch_m: float, crosstalk: float) -> np.ndarray:
    """(n, n_act) 1-D influence profiles: exp(-x^2 / 2 sigma^2), sigma = pitch / sqrt(-2 ln crosstalk).

    ``crosstalk`` is the influence at the neighbouring actuator (0.15 for Boston Micromachines MEMS, as hcipy).
    """
    x = (np.arange(n) - (n - 1) / 2) * (diameter_m / n)
    a = (np.arange(n_act) - (n_act - 1) / 2) * pitch_m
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
    """

    def __init__(self, cfg, n: int, diameter_m: float):
        self.n_act = cfg.n_act
        self.n = n
        self.pitch_m = cfg.pitch_m or diameter_m / cfg.n_act
        self.stroke_um = cfg.stroke_um
        self.profiles = gaussian_profiles(n, diameter_m, cfg.n_act, self.pitch_m, cfg.crosstalk)
        self._g32 = self.profiles.astype(np.float32)
        self._g32t = np.ascontiguousarray(self._g32.T)
        self.clipped = 0   # actuators clipped at the stroke limit by the last call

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
        return self._g32 @ c @ self._g32t

    def opd_nm(self, command_um: np.ndarray) -> np.ndarray:
        """Wavefront OPD (nm) = 2 x surface, (N, N) float32."""
        return self.surface_um(command_um) * np.float32(2000.0)

    def flat(self) -> np.ndarray:
        """A zero command, (n_act, n_act) float32."""
        return np.zeros((self.n_act, self.n_act), np.float32)
