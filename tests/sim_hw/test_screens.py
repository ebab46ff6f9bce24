"""Phase screens and the frozen-flow atmosphere against von Karman theory and frozen-flow geometry."""

from __future__ import annotations

import numpy as np
import pytest

from sim_hw import (
    Atmosphere,
    power_law_opd,
    von_karman_screen,
    von_karman_structure_function,
)
from sim_hw.config import AtmosphereConfig

R0, L0, PIX = 0.16, 25.0, 0.1


def test_structure_function_matches_von_karman_within_ten_percent():
    rng = np.random.default_rng(11)
    screens = von_karman_screen(rng, 512, PIX, R0, L0, 500.0, count=8)
    phase = screens.astype(np.float64) * (2 * np.pi / 500.0)        # nm -> rad at the r0 wavelength
    for lag in (2, 5, 10, 20):
        dx = np.mean((np.roll(phase, lag, axis=2) - phase) ** 2)
        dy = np.mean((np.roll(phase, lag, axis=1) - phase) ** 2)
        theory = von_karman_structure_function(lag * PIX, R0, L0)[0]
        assert 0.5 * (dx + dy) == pytest.approx(theory, rel=0.10), f"lag {lag * PIX} m"


def test_structure_function_theory_tends_to_kolmogorov_at_small_r():
    r = 0.05
    assert von_karman_structure_function(r, R0, 1e4)[0] == pytest.approx(6.88 * (r / R0) ** (5 / 3), rel=0.03)


def test_power_law_opd_has_the_requested_rms_and_slope():
    rng = np.random.default_rng(5)
    n = 64
    y, x = np.indices((n, n)) - (n - 1) / 2
    mask = np.hypot(x, y) <= n / 2
    maps = power_law_opd(rng, n, 2.0, 50.0, mask=mask, count=4)
    for m in maps:
        assert np.sqrt(np.mean(m[mask] ** 2)) == pytest.approx(50.0, rel=1e-5)
        assert abs(m[mask].mean()) < 1e-3 and np.all(m[~mask] == 0)
    # A steeper index puts relatively more power at low frequency: larger large-lag differences.
    steep = power_law_opd(np.random.default_rng(5), n, 4.0, 50.0, mask=mask, count=4)
    def ratio(a):
        return np.mean((a[:, :, 16:] - a[:, :, :-16]) ** 2) / np.mean((a[:, :, 1:] - a[:, :, :-1]) ** 2)
    assert ratio(steep) > 3 * ratio(maps)


def test_frozen_flow_translates_the_screen_at_the_wind_speed():
    cfg = AtmosphereConfig(heights_m=(1000.0,), cn2_fractions=(1.0,), wind_speeds_m_s=(10.0,),
                           wind_directions_rad=(0.0,), screen_px=256)
    atm = Atmosphere(cfg, 32, 3.2, np.random.default_rng(0))             # 0.1 m pixels
    atm.origin_px = np.floor(atm.origin_px)                              # start on screen samples
    a = atm.opd_nm(0.0)
    b = atm.opd_nm(0.03)                                                 # 0.3 m = 3 px along +x
    assert np.allclose(b[:, :-3], a[:, 3:], atol=1e-3)
    half = atm.opd_nm(0.005)                                             # half a pixel: bilinear mean
    assert np.allclose(half[:, :-1], 0.5 * (a[:, :-1] + a[:, 1:]), atol=1e-3)


def test_atmosphere_is_seeded_and_layers_weighted():
    cfg = AtmosphereConfig(screen_px=256)
    one = Atmosphere(cfg, 32, 6.5, np.random.default_rng(3)).opd_nm(0.1)
    two = Atmosphere(cfg, 32, 6.5, np.random.default_rng(3)).opd_nm(0.1)
    other = Atmosphere(cfg, 32, 6.5, np.random.default_rng(4)).opd_nm(0.1)
    assert np.array_equal(one, two) and not np.allclose(one, other)
    atm = Atmosphere(cfg, 32, 6.5, np.random.default_rng(3))
    var = atm.layers.reshape(atm.n_layers, -1).var(axis=1)
    frac = np.asarray(cfg.cn2_fractions) / sum(cfg.cn2_fractions)
    assert np.allclose(var / var.sum(), frac, rtol=0.35)
