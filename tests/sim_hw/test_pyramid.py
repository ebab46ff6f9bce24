"""Pyramid WFS optics: agreement with hcipy, flux, symmetry, batch and error paths."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from sim_hw import PyramidSensor, SimShapeError, load_sim_config
from sim_hw.pupils import circular_pupil, magellan_pupil

hcipy = pytest.importorskip("hcipy")

WL_NM = 875.0
D = 6.5


def _signal(ref, frame):
    return frame / frame.sum() - ref / ref.sum()


def _random_opd(n, pupil, rms_rad, seed):
    rng = np.random.default_rng(seed)
    opd = gaussian_filter(rng.normal(size=(n, n)), 2.0)
    return opd * (rms_rad * WL_NM / (2 * np.pi) / opd[pupil > 0.5].std())


def _hcipy_frames(pupil, wfs, opds, modulated, steps):
    n, b, p = wfs.n_pupil, wfs.sampling, wfs.pupil_box_px
    dx, crop = D / n, 2 * p * b
    grid = hcipy.make_pupil_grid(n, D)
    out_grid = hcipy.make_pupil_grid(crop, crop * dx)
    wl = WL_NM * 1e-9
    optics = hcipy.PyramidWavefrontSensorOptics(grid, out_grid, separation=p * b * dx, pupil_diameter=D,
                                                 wavelength_0=wl, q=wfs.padding_q)
    if modulated:
        optics = hcipy.ModulatedPyramidWavefrontSensorOptics(optics, wfs.modulation_lambda_over_d * wl / D,
                                                             num_steps=steps)
    res = []
    for opd in opds:
        field = hcipy.Field((np.sqrt(pupil) * np.exp(2j * np.pi * opd / WL_NM)).ravel(), grid)
        out = optics.forward(hcipy.Wavefront(field, wl))
        power = sum(w.power for w in out) if modulated else out.power
        img = np.asarray(power).reshape(crop, crop).reshape(2 * p, b, 2 * p, b).sum(axis=(1, 3))
        res.append(np.rot90(img, 2))    # hcipy's frame is ours rotated by 180 degrees
    return res


@pytest.fixture(scope="module")
def geometry():
    wfs = load_sim_config("small").wfs
    pupil = magellan_pupil(wfs.n_pupil)
    return wfs, pupil


def test_unmodulated_matches_hcipy_with_same_padding_and_separation(geometry):
    wfs, pupil = geometry
    n = wfs.n_pupil
    opd = _random_opd(n, pupil, 1.0, seed=1)
    ours = PyramidSensor(pupil, wfs, modulated=False)
    a = _signal(ours.frame(np.zeros((n, n))), ours.frame(opd))
    ref, img = _hcipy_frames(pupil, wfs, [np.zeros((n, n)), opd], False, 1)
    h = _signal(ref, img)
    assert np.corrcoef(a.ravel(), h.ravel())[0, 1] >= 0.999


@pytest.fixture(scope="module")
def hcipy_modulated(geometry):
    wfs, pupil = geometry
    n = wfs.n_pupil
    opd = _random_opd(n, pupil, 1.0, seed=2)
    ref, img = _hcipy_frames(pupil, wfs, [np.zeros((n, n)), opd], True, wfs.n_steps)
    return opd, _signal(ref, img)


@pytest.mark.parametrize(("method", "tol"), [("fast", 0.02), ("exact", 1e-4)])
def test_modulated_agrees_with_hcipy_input_tilt_modulation(geometry, hcipy_modulated, method, tol):
    wfs, pupil = geometry
    n = wfs.n_pupil
    opd, h = hcipy_modulated
    ours = PyramidSensor(pupil, dataclasses.replace(wfs, modulation_method=method), modulated=True)
    assert ours.n_steps == 20          # 4 ceil(2 pi 3 / 4)
    a = _signal(ours.frame(np.zeros((n, n))), ours.frame(opd))
    rel = np.sqrt(np.mean((a - h) ** 2)) / np.sqrt(np.mean(h**2))
    assert rel <= tol


@pytest.mark.parametrize("modulated", [False, True])
def test_flux_is_conserved(geometry, modulated):
    wfs, pupil = geometry
    n = wfs.n_pupil
    s = PyramidSensor(pupil, wfs, modulated=modulated, photons=1e6)
    opd = _random_opd(n, pupil, 0.5, seed=3)
    assert s.full_plane_power(opd) == pytest.approx(1e6, rel=1e-4)      # Parseval, whole plane, no stop
    flat = s.frame(np.zeros((n, n)))
    assert 0.97e6 < flat.sum() <= 1e6 * (1 + 1e-5)                      # little light outside the pupil boxes


@pytest.mark.parametrize("modulated", [False, True])
def test_flat_wavefront_gives_four_equal_quadrants(modulated):
    wfs = load_sim_config("small").wfs
    p = wfs.pupil_box_px
    s = PyramidSensor(circular_pupil(wfs.n_pupil), wfs, modulated=modulated)
    f = s.reference_frame()
    q = np.array([f[:p, :p].sum(), f[:p, p:].sum(), f[p:, :p].sum(), f[p:, p:].sum()])
    assert np.allclose(q / q.sum(), 0.25, atol=2e-5)
    # Each quadrant is symmetric too (apex between four pixels): mirror images of each other.
    assert np.allclose(f[:p, :p], f[:p, p:][:, ::-1], rtol=1e-3, atol=1e-6 * f.max())


def test_tilt_moves_light_between_quadrants(geometry):
    wfs, pupil = geometry
    n, p = wfs.n_pupil, wfs.pupil_box_px
    s = PyramidSensor(pupil, wfs)
    x = (np.arange(n) - (n - 1) / 2) / n
    tilt = np.broadcast_to(x[None, :] * WL_NM * 0.5, (n, n))         # 0.5 lambda/D of tilt along x
    f = s.frame(tilt)
    left, right = f[:, :p].sum(), f[:, p:].sum()
    assert abs(left - right) / f.sum() > 0.2


def test_frames_batch_equals_single_frames(geometry):
    wfs, pupil = geometry
    n = wfs.n_pupil
    s = PyramidSensor(pupil, wfs)
    batch = np.stack([_random_opd(n, pupil, 0.3, seed=i) for i in range(3)])
    out = s.frames(batch)
    assert out.shape == (3,) + s.frame_shape
    assert np.array_equal(out[1], s.frame(batch[1]))


def test_valid_pixel_mask_covers_four_pupils(geometry):
    wfs, pupil = geometry
    s = PyramidSensor(pupil, wfs)
    m = s.valid_pixel_mask()
    p = wfs.pupil_box_px
    assert m.shape == (2 * p, 2 * p)
    assert m[:p, :p].sum() == m[p:, p:].sum() > 0.6 * (p - 4) ** 2
    assert not m[:2].any() and not m[:, :2].any()                      # the 2-px margin stays empty
    # Strong modulation images the pupil geometrically: the light falls inside the mask. (Unmodulated, only
    # about half does: the flat-wavefront pupil images of an unmodulated pyramid are strongly diffracted.)
    wide = dataclasses.replace(wfs, modulation_lambda_over_d=15.0)
    ref = PyramidSensor(pupil, wide, modulated=True).reference_frame()
    assert ref[m].sum() > 0.9 * ref.sum()


def test_wrong_opd_shape_is_rejected(geometry):
    wfs, pupil = geometry
    s = PyramidSensor(pupil, wfs)
    with pytest.raises(SimShapeError, match="expected"):
        s.frame(np.zeros((10, 10)))
