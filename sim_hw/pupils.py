"""Telescope apertures on the simulation grid: the first element of the optical chain.

The pupil grid has ``N`` pixels across the diameter ``D`` with pixel centres at ``(j - (N-1)/2) * D/N``, so an
even ``N`` puts the optical axis between four pixels (as hcipy's even grids do). Transmission is the area fraction
of each pixel (4x4 supersampling), so the thin Magellan spiders stay visible at coarse sampling.
"""

from __future__ import annotations

import numpy as np

__all__ = ["pupil_coordinates", "magellan_pupil", "elt_toy_pupil", "circular_pupil", "make_pupil", "petal_masks",
           "petal_of"]

_SUPERSAMPLE = 4


def pupil_coordinates(n: int, diameter_m: float, supersample: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates (y, x) in metres of an ``n`` x ``n`` grid spanning ``diameter_m``.

    With ``supersample > 1`` the grid is ``n*supersample`` across (sub-pixel centres of the same extent).
    """
    m = n * supersample
    c = (np.arange(m) - (m - 1) / 2) * (diameter_m / m)
    return np.meshgrid(c, c, indexing="ij")


def _spider(y, x, origin, angle_deg, width):
    # Half-infinite bar from ``origin`` along ``angle_deg`` (as hcipy's make_spider_infinite).
    a = np.deg2rad(angle_deg)
    dx, dy = x - origin[0], y - origin[1]
    along = dx * np.cos(a) + dy * np.sin(a)
    across = -dx * np.sin(a) + dy * np.cos(a)
    return ~((along >= 0) & (np.abs(across) <= width / 2))


def _area_fraction(func, n: int, diameter_m: float) -> np.ndarray:
    y, x = pupil_coordinates(n, diameter_m, _SUPERSAMPLE)
    fine = func(y, x).astype(np.float32)
    return fine.reshape(n, _SUPERSAMPLE, n, _SUPERSAMPLE).mean(axis=(1, 3))


def circular_pupil(n: int, diameter_m: float = 6.5, obstruction: float = 0.0) -> np.ndarray:
    """Circular (optionally centrally obstructed) pupil, (n, n) float32 transmission in [0, 1]."""

    def func(y, x):
        r = np.hypot(x, y)
        return (r <= diameter_m / 2) & (r >= obstruction * diameter_m / 2)

    return _area_fraction(func, n, diameter_m)


def magellan_pupil(n: int, diameter_m: float = 6.5) -> np.ndarray:
    """Magellan Clay pupil (0.29 obstruction, four offset spiders as in hcipy), (n, n) float32."""
    scale = diameter_m / 6.5
    w1, w2 = 0.75 * 0.0254 * scale, 1.5 * 0.0254 * scale
    off = 0.34 * scale

    def func(y, x):
        r = np.hypot(x, y)
        ok = (r <= diameter_m / 2) & (r >= 0.29 * diameter_m / 2)
        ok &= _spider(y, x, (-off, 0.0), 45.0, w1) & _spider(y, x, (-off, 0.0), -45.0, w1)
        ok &= _spider(y, x, (off, 0.0), 225.0, w2) & _spider(y, x, (off, 0.0), 135.0, w2)
        return ok

    return _area_fraction(func, n, diameter_m)


def _elt_spiders(y, x, width):
    ok = np.ones_like(x, dtype=bool)
    for i in range(6):
        ok &= _spider(y, x, (0.0, 0.0), 30.0 + 60.0 * i, width)
    return ok


def elt_toy_pupil(n: int, diameter_m: float = 6.5, spider_fraction: float = 0.03) -> np.ndarray:
    """Downscaled ELT: obstruction 9.4/39.1, six spiders at 30 deg + 60 deg i, ``spider_fraction`` x D thick.

    The spiders are thick enough (about 1.5 pixels at the small config) to split the pupil into six petals.
    """
    obs = 9.414 / 39.146

    def func(y, x):
        r = np.hypot(x, y)
        return (r <= diameter_m / 2) & (r >= obs * diameter_m / 2) & _elt_spiders(y, x, spider_fraction * diameter_m)

    return _area_fraction(func, n, diameter_m)


def petal_of(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Index (0-5) of the ELT-toy petal sector of each position (any units), sectors centred at 0, 60, ... 300
    degrees, bounded by the spiders at 30 + 60 i degrees."""
    ang = np.mod(np.degrees(np.arctan2(y, x)) + 30.0, 360.0)
    return np.minimum((ang // 60.0).astype(int), 5)


def petal_masks(n: int, diameter_m: float = 6.5) -> np.ndarray:
    """Boolean (6, n, n) indicator of the six ELT-toy petal sectors, centred at 0, 60, ... 300 degrees."""
    idx = petal_of(*pupil_coordinates(n, diameter_m))
    return np.stack([idx == i for i in range(6)])


def make_pupil(kind: str, n: int, diameter_m: float) -> np.ndarray:
    """Dispatch on the config's ``telescope.pupil`` value ('magellan', 'elt_toy', 'circular')."""
    if kind == "magellan":
        return magellan_pupil(n, diameter_m)
    if kind == "elt_toy":
        return elt_toy_pupil(n, diameter_m)
    if kind == "circular":
        return circular_pupil(n, diameter_m)
    raise ValueError(f"telescope.pupil: unknown pupil {kind!r} (choose magellan, elt_toy or circular)")
