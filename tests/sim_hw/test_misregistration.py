"""Misregistration: DM grid shift and rotation, WFS pupil shift; nothing moves at zero, the basis stays nominal."""

from __future__ import annotations

import numpy as np
import pytest

from conftree import ConfigError
from sim_hw import DeformableMirror, build_bench, load_sim_config
from sim_hw.dm import gaussian_profiles


def _centroid(img: np.ndarray) -> tuple[float, float]:
    """(x, y) intensity-weighted centroid, pixels."""
    w = np.asarray(img, np.float64)
    y, x = np.indices(w.shape)
    return float((x * w).sum() / w.sum()), float((y * w).sum() / w.sum())


def _poke(dm: DeformableMirror, iy: int, ix: int) -> np.ndarray:
    c = dm.flat()
    c[iy, ix] = 1.0
    return dm.surface_um(c)


@pytest.fixture(scope="module")
def small():
    return load_sim_config("small")


def test_zero_misregistration_is_bit_identical_to_the_plain_mirror(small):
    n, d = small.wfs.n_pupil, small.telescope.diameter_m
    cfg0 = load_sim_config("small", {"misregistration": {"dm_shift_act": [0.0, 0.0], "dm_rotation_deg": 0.0,
                                                         "wfs_pupil_shift_px": [0.0, 0.0]}})
    bench = build_bench(cfg0, seed=1)
    c = np.random.default_rng(3).normal(0, 0.3, (14, 14)).astype(np.float32)
    g = gaussian_profiles(n, d, 14, d / 14, 0.15).astype(np.float32)       # the pre-misregistration formula
    assert np.array_equal(bench.dm.surface_um(c), g @ c @ g.T)
    assert np.array_equal(bench.dm.surface_um(c), DeformableMirror(small.dm, n, d).surface_um(c))
    assert not bench.dm.misregistered
    plain = build_bench(small, seed=1)
    opd = np.random.default_rng(4).normal(0, 50, (n, n)).astype(np.float32)
    assert np.array_equal(bench.wfs(False).frame(opd), plain.wfs(False).frame(opd))


@pytest.mark.parametrize(("shift", "rotation"), [((0.5, 0.0), 0.0), ((0.0, -0.5), 0.0), ((0.5, 0.25), 1e-9)])
def test_a_shift_moves_an_actuator_poke_by_that_many_pitches(small, shift, rotation):
    n, d = small.wfs.n_pupil, small.telescope.diameter_m
    pitch_px = n / small.dm.n_act
    x0, y0 = _centroid(_poke(DeformableMirror(small.dm, n, d), 6, 7))
    moved = DeformableMirror(small.dm, n, d, shift_act=shift, rotation_deg=rotation)  # 1e-9 deg: the general path
    x1, y1 = _centroid(_poke(moved, 6, 7))
    assert x1 - x0 == pytest.approx(shift[0] * pitch_px, abs=1e-3)
    assert y1 - y0 == pytest.approx(shift[1] * pitch_px, abs=1e-3)
    assert moved.misregistered
    assert np.array_equal(moved.profiles, DeformableMirror(small.dm, n, d).profiles)   # the model stays nominal


def test_a_rotation_turns_an_off_centre_poke_about_the_pupil_centre(small):
    n, d = small.wfs.n_pupil, small.telescope.diameter_m
    c = (n - 1) / 2
    x0, y0 = _centroid(_poke(DeformableMirror(small.dm, n, d), 4, 9))
    x1, y1 = _centroid(_poke(DeformableMirror(small.dm, n, d, rotation_deg=10.0), 4, 9))
    turned = np.degrees(np.arctan2(y1 - c, x1 - c) - np.arctan2(y0 - c, x0 - c))
    assert turned == pytest.approx(10.0, abs=0.05)
    assert np.hypot(x1 - c, y1 - c) == pytest.approx(np.hypot(x0 - c, y0 - c), abs=1e-3)


def test_the_rotated_path_equals_the_separable_one_at_zero_angle(small):
    n, d = small.wfs.n_pupil, small.telescope.diameter_m
    c = np.random.default_rng(5).normal(0, 0.3, (14, 14)).astype(np.float32)
    sep = DeformableMirror(small.dm, n, d, shift_act=(0.3, -0.2)).surface_um(c)
    gen = DeformableMirror(small.dm, n, d, shift_act=(0.3, -0.2), rotation_deg=1e-12).surface_um(c)
    assert np.allclose(gen, sep, atol=1e-5 * np.abs(sep).max())


def test_the_bench_builds_the_nominal_basis_on_a_misregistered_mirror(small):
    cfg = load_sim_config("small", {"misregistration": {"dm_rotation_deg": 3.0}, "modes": {"n_modes": 20}})
    nominal = build_bench(load_sim_config("small", {"modes": {"n_modes": 20}}), seed=1)
    bench = build_bench(cfg, seed=1)
    assert np.array_equal(bench.modes.m2c, nominal.modes.m2c)
    cmd = bench.modes.m2c[:, 5].reshape(14, 14)
    diff = (bench.dm.opd_nm(cmd) - nominal.dm.opd_nm(cmd))[bench.mask]
    assert np.sqrt(np.mean(diff**2)) > 0.05       # the physical DM moved: > 5 % of the mode's 1 nm rms


def test_a_wfs_pupil_shift_moves_the_four_pupil_images(small):
    """Whole detector pixels on the frame and half pixels (one simulation pixel at sampling 2) on the intensity:
    the shifted image equals the nominal one moved, up to the column/row the shift brings in from outside."""
    plain = build_bench(small, seed=1)
    opd = np.random.default_rng(6).normal(0, 40, (plain.n, plain.n)).astype(np.float32) * plain.mask
    for modulated in (False, True):
        one = build_bench(load_sim_config("small", {"misregistration": {"wfs_pupil_shift_px": [1.0, -1.0]}}), 1)
        a, b = one.wfs(modulated).frame(opd), plain.wfs(modulated).frame(opd)
        assert np.allclose(a[:-1, 1:], b[1:, :-1], atol=1e-5 * b.max())
        assert not np.allclose(a, b, atol=1e-2 * b.max())
    half = build_bench(load_sim_config("small", {"misregistration": {"wfs_pupil_shift_px": [0.5, 0.0]}}), 1)
    a, b = half.wfs(False).intensity(opd), plain.wfs(False).intensity(opd)
    assert small.wfs.sampling == 2 and np.allclose(a[:, 1:], b[:, :-1], atol=1e-5 * b.max())
    assert np.array_equal(half.valid_pixel_mask(), plain.valid_pixel_mask())   # the calibrated geometry


@pytest.mark.parametrize(("override", "key"), [
    ({"misregistration": {"dm_shift_act": [3.0, 0.0]}}, r"misregistration\.dm_shift_act\[0\]"),
    ({"misregistration": {"dm_shift_act": [0.1]}}, r"misregistration\.dm_shift_act"),
    ({"misregistration": {"dm_rotation_deg": 90.0}}, r"misregistration\.dm_rotation_deg"),
    ({"misregistration": {"wfs_pupil_shift_px": [0.0, "a"]}}, r"misregistration\.wfs_pupil_shift_px\[1\]"),
    ({"misregistration": {"dm_tilt": 1.0}}, r"misregistration\.dm_tilt"),
])
def test_bad_misregistration_keys_are_rejected_naming_the_key(override, key):
    with pytest.raises(ConfigError, match=key):
        load_sim_config("small", override)


def test_rtc_sim_overrides_reach_the_misregistration():
    from conftree import parse_overrides

    cfg = load_sim_config("small", parse_overrides(["misregistration.dm_shift_act=[0.2, -0.1]",
                                                    "misregistration.dm_rotation_deg=1.5"]))
    dm = build_bench(cfg, seed=1).dm
    assert dm.shift_act == (0.2, -0.1) and dm.rotation_deg == 1.5 and dm.misregistered
