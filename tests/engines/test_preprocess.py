"""The preprocessing kernel against the direct numpy formula, border, channel order, low flux, batch path."""

from __future__ import annotations

import numpy as np
import pytest

from engines import (
    InputShapeError,
    LowFluxError,
    Preprocessor,
    PreprocessParams,
    normalise_reference,
)


def direct(raw, dark, mask, ref, norm, p, origins, border):
    d = raw.astype(np.float64) - dark
    flux = d[mask].sum()
    img = (d / flux - ref) * norm
    out = np.stack([img[y:y + p, x:x + p] for y, x in origins])
    out[:, :border] = 0
    out[:, -border:] = 0
    out[:, :, :border] = 0
    out[:, :, -border:] = 0
    return out


@pytest.fixture
def params(rng):
    p = 12
    h = w = 2 * p
    mask = rng.random((h, w)) > 0.3
    dark = rng.random((h, w)).astype(np.float32)
    ref = normalise_reference(rng.random((h, w)) * 100 + 5, mask, dark)
    return PreprocessParams(frame_shape=(h, w), pupil_box=p, reference=ref, image_norm=250.0, dark=dark, mask=mask,
                            min_flux=10.0)


def test_kernel_matches_direct_formula(params, rng):
    raw = (rng.random(params.frame_shape) * 1000).astype(np.uint16)
    out = np.full(params.input_shape, np.nan, np.float32)
    Preprocessor(params).run(raw, out)
    want = direct(raw, params.dark, params.mask, params.reference, params.image_norm, params.pupil_box,
                  params.origins, params.border)
    np.testing.assert_allclose(out, want, rtol=1e-5, atol=1e-6 * np.abs(want).max())


def test_reference_frame_gives_zero_and_border_is_zero(rng):
    p = 10
    frame = rng.random((2 * p, 2 * p)) * 50 + 1
    prm = PreprocessParams(frame_shape=frame.shape, pupil_box=p, reference=normalise_reference(frame), image_norm=7.0)
    out = Preprocessor(prm).run((frame * 3.0).astype(np.float32), np.ones((4, p, p), np.float32))
    np.testing.assert_allclose(out, 0.0, atol=1e-6)


def test_channel_order_is_tl_tr_bl_br(rng):
    p = 6
    raw = np.ones((2 * p, 2 * p), np.float32)
    raw[:p, :p], raw[:p, p:], raw[p:, :p], raw[p:, p:] = 1, 2, 3, 4
    prm = PreprocessParams(frame_shape=raw.shape, pupil_box=p, reference=np.zeros_like(raw), border=1)
    out = Preprocessor(prm).run(raw, np.empty((4, p, p), np.float32))
    assert [out[c, 2, 2] * raw.sum() for c in range(4)] == pytest.approx([1, 2, 3, 4])
    assert np.all(out[:, 0, :] == 0) and np.all(out[:, :, -1] == 0)


def test_low_flux_raises_and_leaves_out_untouched(params):
    out = np.full(params.input_shape, 5.0, np.float32)
    with pytest.raises(LowFluxError) as info:
        Preprocessor(params).run(params.dark.copy(), out)
    assert info.value.flux == pytest.approx(0.0, abs=1e-3)
    assert np.all(out == 5.0)


def test_batch_uses_the_same_kernel(params, rng):
    raws = (rng.random((3, *params.frame_shape)) * 1000).astype(np.float32)
    pre = Preprocessor(params)
    batch = pre.run_batch(raws)
    for i in range(3):
        np.testing.assert_array_equal(batch[i], pre.run(raws[i], np.empty(params.input_shape, np.float32)))


def test_wrong_shapes_raise(params):
    pre = Preprocessor(params)
    with pytest.raises(InputShapeError, match="raw frame shape"):
        pre.run(np.ones((5, 5)), np.empty(params.input_shape, np.float32))
    with pytest.raises(InputShapeError, match="out must be"):
        pre.run(np.ones(params.frame_shape), np.empty(params.input_shape, np.float64))
    with pytest.raises(InputShapeError, match="reference"):
        PreprocessParams(frame_shape=(16, 16), pupil_box=8, reference=np.zeros((4, 4)))


def test_params_round_trip_through_dict(params):
    back = PreprocessParams.from_dict(params.to_dict())
    np.testing.assert_array_equal(back.reference, params.reference)
    np.testing.assert_array_equal(back.mask, params.mask)
    np.testing.assert_array_equal(back.dark, params.dark)
    assert back.origins == params.origins and back.image_norm == params.image_norm


@pytest.mark.parametrize("border", [0, 1, 3])
@pytest.mark.parametrize("origins", [None, ((0, 0), (0, 12), (11, 1), (12, 12))])
def test_any_border_matches_the_formula_on_grid_and_gather_paths(rng, border, origins):
    # border 0 (the shipped small models): every crop pixel passes; a slice like out[:, -0:] would zero them all
    p = 12
    raw = (rng.random((2 * p, 2 * p)) * 1000 + 1).astype(np.float32)
    ref = normalise_reference(rng.random(raw.shape) * 100 + 5)
    prm = PreprocessParams(frame_shape=raw.shape, pupil_box=p, reference=ref, image_norm=30.0, border=border,
                           quadrant_origins=origins)
    out = Preprocessor(prm).run(raw, np.full((4, p, p), np.nan, np.float32))
    img = (raw.astype(np.float64) / raw.sum() - ref) * 30.0
    want = np.zeros((4, p, p))
    for c, (y, x) in enumerate(prm.origins):
        want[c, border:p - border, border:p - border] = img[y + border:y + p - border, x + border:x + p - border]
    np.testing.assert_allclose(out, want, rtol=1e-5, atol=1e-6 * np.abs(want).max())
    assert np.count_nonzero(out) == 4 * (p - 2 * border) ** 2
    assert np.all(out[:, border:p - border, border:p - border] != 0)
