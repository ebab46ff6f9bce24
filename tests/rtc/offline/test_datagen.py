"""Training-data generation: determinism per chunk, resume, manifest checks, daemon-identical preprocessing."""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest

from engines.preprocess import Preprocessor
from engines.training.data import ChunkDataset, load_manifest
from rtc.offline.datagen import DatagenConfig, SampleDrawer, generate_dataset
from rtc.offline.errors import DatagenError
from rtc.offline.pairs import chunks_from_pairs, load_pairs_npz
from rtc.offline.screens import mode_frequencies, power_law_coefficients
from rtc.offline.sensing import SimSensor
from tests.rtc.offline.fake_bench import FakeBench, make_fake_bench


def file_sha256(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def chunk_paths(root):
    return sorted(root.glob("x_*.npy")) + sorted(root.glob("y_*.npy"))


def read_all(root):
    ds = ChunkDataset(root)
    x, y = ds.arrays()
    return ds, x, y

CFG = DatagenConfig(n_samples=50, chunk_size=20, seed=3, noiseless_fraction=0.3)


def _gen(path, cfg=CFG, workers=1, **kw):
    return generate_dataset(path, cfg, workers=workers, progress=False, bench_factory=make_fake_bench, **kw)


def test_same_seed_gives_identical_chunks_and_hash(tmp_path):
    m1 = _gen(tmp_path / "a")
    m2 = _gen(tmp_path / "b")
    assert m1["hash"] == m2["hash"]
    for p1, p2 in zip(chunk_paths(tmp_path / "a"), chunk_paths(tmp_path / "b")):
        assert file_sha256(p1) == file_sha256(p2)
    m3 = _gen(tmp_path / "c", DatagenConfig(n_samples=50, chunk_size=20, seed=4, noiseless_fraction=0.3))
    assert m3["hash"] != m1["hash"]


def test_chunks_are_in_the_trainers_format_with_the_documented_distributions(tmp_path):
    m = _gen(tmp_path)
    assert [c["n"] for c in m["chunks"]] == [20, 20, 10] and m["n_samples"] == 50
    assert m["basis_id"] == "fake-12" and m["input_shape"] == [4, 12, 12] and m["n_modes"] == 12
    ds, x, y = read_all(tmp_path)
    assert ds.hash == m["hash"]
    rms = ds.aux("rms_nm")
    assert x.shape == (50, 4, 12, 12) and x.dtype == np.float32 and y.shape == (50, 12)
    np.testing.assert_allclose(np.linalg.norm(y, axis=1), rms, rtol=1e-5)  # orthonormal: L2 = wavefront rms
    assert rms.min() >= 0.2 and rms.max() <= 600
    mag = ds.aux("magnitude")
    assert 0 < np.isnan(mag).sum() < 50
    assert np.all(x[:, :, :2, :] == 0) and np.all(x[:, :, :, -2:] == 0)  # the 2-px zero border


def test_workers_do_not_change_chunk_content(tmp_path):
    _gen(tmp_path / "serial")
    _gen(tmp_path / "parallel", workers=2)
    for p1, p2 in zip(chunk_paths(tmp_path / "serial"), chunk_paths(tmp_path / "parallel")):
        assert file_sha256(p1) == file_sha256(p2)


def test_resume_skips_valid_chunks_and_regenerates_missing_or_corrupt(tmp_path):
    m = _gen(tmp_path)
    x0, x1, x2 = sorted(tmp_path.glob("x_*.npy"))
    kept_mtime = x0.stat().st_mtime_ns
    original = file_sha256(x1)
    (tmp_path / "chunk_00001.json").unlink()  # a chunk whose record never got written (killed run)
    x1.unlink()
    x2.write_bytes(b"garbage")                # a corrupt chunk
    m2 = _gen(tmp_path)
    assert x0.stat().st_mtime_ns == kept_mtime  # valid chunk untouched
    assert file_sha256(x1) == original and m2["hash"] == m["hash"]


def test_a_different_config_in_the_same_directory_is_refused(tmp_path):
    _gen(tmp_path)
    other = DatagenConfig(n_samples=50, chunk_size=20, seed=3, noiseless_fraction=0.5)
    with pytest.raises(DatagenError, match="different config"):
        _gen(tmp_path, other)
    assert _gen(tmp_path, other, overwrite=True)["generator"]["data"]["noiseless_fraction"] == 0.5


def test_chunk_input_equals_the_daemon_preprocessor_on_the_same_raw_frame():
    bench = FakeBench()
    sensor = SimSensor(bench, modulated=False)
    rng = np.random.default_rng(0)
    a = power_law_coefficients(rng, np.ones(12), np.array([50.0]), np.array([-2.0]))[0]
    raw = sensor.raw_frame(a, 5.0, np.random.default_rng(1))
    x = sensor.sense(a, 5.0, np.random.default_rng(1))
    daemon = Preprocessor(sensor.params)  # what the daemon builds from the model metadata
    expected = np.empty((4, 12, 12), np.float32)
    daemon.run(raw, out=expected)
    np.testing.assert_array_equal(x, expected)
    assert np.abs(x).max() > 0


def test_noise_depends_on_magnitude_and_noiseless_is_exact():
    sensor = SimSensor(FakeBench(), modulated=False)
    a = np.zeros(12)
    assert np.abs(sensor.sense(a, math.nan, np.random.default_rng(0))).max() < 1e-6
    faint = sensor.sense(a, 12.0, np.random.default_rng(0)).std()
    bright = sensor.sense(a, 2.0, np.random.default_rng(0)).std()
    assert faint > 5 * bright > 0


def test_power_law_weights_follow_the_index():
    rng = np.random.default_rng(0)
    freqs = np.repeat([1.0, 4.0], 50)
    a = power_law_coefficients(rng, freqs, np.full(400, 10.0), np.full(400, -2.0))
    ratio = np.sqrt((a[:, :50] ** 2).mean() / (a[:, 50:] ** 2).mean())
    assert ratio == pytest.approx(4.0, rel=0.1)  # std ~ k^(index/2) = k^-1


def test_mode_frequencies_recover_fourier_frequencies():
    n = 64
    y, x = (np.mgrid[:n, :n] + 0.5) / n
    pupil = np.ones((n, n))
    phase = np.stack([np.cos(2 * np.pi * k * x) * np.sqrt(2) for k in (2, 8)])
    f = mode_frequencies(phase, pupil)
    assert f == pytest.approx([2.0, 8.0], rel=0.1)


def test_pairs_become_the_same_chunks_as_the_simulator_would(tmp_path):
    bench = FakeBench()
    sensor = SimSensor(bench, modulated=False)
    drawer = SampleDrawer(sensor)
    rng = np.random.default_rng(0)
    y = power_law_coefficients(rng, drawer.freqs_cpp, np.full(7, 30.0), np.full(7, -2.0)).astype(np.float32)
    frames = np.stack([sensor.raw_frame(a, math.nan, rng) for a in y])
    cmds = (y.astype(np.float64) @ bench.modes.m2c.T).reshape(7, 8, 8)
    np.savez(tmp_path / "pairs.npz", frames=frames, dm_commands=cmds)
    pairs = load_pairs_npz(tmp_path / "pairs.npz")
    m = chunks_from_pairs(tmp_path / "ds", pairs["frames"], sensor.params, dm_commands_um=pairs["dm_commands"],
                          c2m=bench.modes.c2m, chunk_size=4, progress=False)
    assert len(m["chunks"]) == 2 and load_manifest(tmp_path / "ds")["hash"] == m["hash"]
    _, x, y_read = read_all(tmp_path / "ds")
    np.testing.assert_allclose(y_read, y, atol=1e-3)
    np.testing.assert_array_equal(x[3], sensor.preprocess(frames[3]))


def test_pairs_without_targets_are_refused(tmp_path):
    np.savez(tmp_path / "bad.npz", frames=np.zeros((2, 24, 24)))
    with pytest.raises(DatagenError, match="coefficients"):
        load_pairs_npz(tmp_path / "bad.npz")


def test_noisy_samples_keep_noise_below_the_configured_fraction_of_their_rms(tmp_path):
    sensor = SimSensor(FakeBench(), modulated=False)
    drawer = SampleDrawer(sensor)
    cfg = DatagenConfig(n_samples=400, noiseless_fraction=0.0, max_noise_to_signal=0.5, magnitude=(5.0, 20.0))
    s = drawer.draw(np.random.default_rng(0), 400, cfg)
    noisy = ~np.isnan(s["magnitude"])
    assert 0 < noisy.sum() < 400  # the tiniest samples stay noiseless
    ratio = sensor.noise_rms_nm(s["magnitude"][noisy]) / s["rms_nm"][noisy]
    assert ratio.max() <= 0.5 + 1e-6
    uncapped = drawer.draw(np.random.default_rng(0), 400, DatagenConfig(noiseless_fraction=0.0,
                                                                          max_noise_to_signal=0.0))
    assert not np.isnan(uncapped["magnitude"]).any()


def test_rms_focus_fraction_moves_samples_into_the_focus_range_and_zero_keeps_the_old_draw():
    drawer = SampleDrawer(SimSensor(FakeBench(), modulated=False))
    base = DatagenConfig(noiseless_fraction=1.0)
    focused = DatagenConfig(noiseless_fraction=1.0, rms_focus_nm=(20.0, 800.0), rms_focus_fraction=0.75)
    plain = drawer.draw(np.random.default_rng(1), 400, base)["rms_nm"]
    mixed = drawer.draw(np.random.default_rng(1), 400, focused)["rms_nm"]
    assert np.mean(plain >= 20) == pytest.approx(np.log(600 / 20) / np.log(600 / 0.2), abs=0.08)  # ~0.42
    assert np.mean(mixed >= 20) == pytest.approx(0.75 + 0.25 * 0.42, abs=0.06)
    assert mixed.min() >= 0.2 and mixed.max() <= 800
    # fraction 0 (the default) draws exactly what the config without the option drew
    off = DatagenConfig(noiseless_fraction=1.0, rms_focus_nm=(20.0, 800.0), rms_focus_fraction=0.0)
    np.testing.assert_array_equal(drawer.draw(np.random.default_rng(1), 50, off)["rms_nm"],
                                  drawer.draw(np.random.default_rng(1), 50, base)["rms_nm"])
    with pytest.raises(ValueError, match="rms_focus_nm"):
        DatagenConfig(rms_focus_nm=(800.0, 20.0))


def test_closed_loop_fraction_attenuates_low_orders_and_zero_keeps_the_old_draw(tmp_path):
    drawer = SampleDrawer(SimSensor(FakeBench(), modulated=False))
    base = DatagenConfig(noiseless_fraction=1.0, psd_index=(-2.0, -2.0))
    closed = DatagenConfig(noiseless_fraction=1.0, psd_index=(-2.0, -2.0), closed_loop_fraction=1.0,
                           closed_loop_rms_nm=(10.0, 150.0), closed_loop_corner_cpp=(4.0, 4.0))
    s = drawer.draw(np.random.default_rng(2), 400, closed)
    assert s["rms_nm"].min() >= 10 and s["rms_nm"].max() <= 150
    np.testing.assert_allclose(np.linalg.norm(s["y"], axis=1), s["rms_nm"], rtol=1e-5)
    assert np.all(s["closed_loop_corner_cpp"] == 4.0)
    # per-mode power normalised by the sample's rms: the rejection k^2/(k^2+16) divides the lowest-k modes'
    # share by much more than the highest-k ones'
    f = drawer.freqs_cpp
    lo, hi = f <= f.min() + 1e-6, f >= f.max() - 1e-6
    def share(y):
        p = (y / np.linalg.norm(y, axis=1, keepdims=True)) ** 2
        return p[:, lo].mean() / p[:, hi].mean()
    ratio_open = share(drawer.draw(np.random.default_rng(2), 400, base)["y"])
    expected = (f.min() ** 2 / (f.min() ** 2 + 16)) / (f.max() ** 2 / (f.max() ** 2 + 16))
    assert share(s["y"]) / ratio_open == pytest.approx(expected, rel=0.25)
    half = drawer.draw(np.random.default_rng(2), 400, DatagenConfig(noiseless_fraction=1.0, closed_loop_fraction=0.5))
    assert np.mean(half["closed_loop_corner_cpp"] > 0) == pytest.approx(0.5, abs=0.08)
    # fraction 0 (the default): exactly the old samples, no extra aux, the old dataset description
    off = DatagenConfig(noiseless_fraction=1.0, psd_index=(-2.0, -2.0), closed_loop_fraction=0.0,
                        closed_loop_rms_nm=(1.0, 2.0))
    a, b = (drawer.draw(np.random.default_rng(1), 30, c) for c in (off, base))
    assert sorted(a) == sorted(b) and "closed_loop_corner_cpp" not in a
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    m_off, m_base = _gen(tmp_path / "off", off), _gen(tmp_path / "base", base)
    assert "closed_loop_fraction" not in m_off["generator"]["data"] and m_off["hash"] == m_base["hash"]
    assert _gen(tmp_path / "cl", closed)["generator"]["data"]["closed_loop_fraction"] == 1.0
    with pytest.raises(ValueError, match="closed_loop_rms_nm"):
        DatagenConfig(closed_loop_rms_nm=(150.0, 10.0))


def test_out_of_band_residuals_are_orthogonal_to_the_modes_and_have_the_requested_rms():
    from rtc.offline.screens import out_of_band_residuals

    sensor = SimSensor(FakeBench(), modulated=False)
    drawer = SampleDrawer(sensor)
    maps = out_of_band_residuals(np.random.default_rng(0), sensor.phase, drawer.pupil, np.array([0.0, 3.0, 30.0]))
    mask = drawer.pupil > 0
    assert maps.shape == (3, *mask.shape) and maps.dtype == np.float32
    assert np.all(maps[:, ~mask] == 0) and np.all(maps[0] == 0)
    np.testing.assert_allclose(np.sqrt((maps[:, mask] ** 2).mean(axis=1)), [0.0, 3.0, 30.0], rtol=1e-5)
    coeffs = sensor.phase.reshape(sensor.n_modes, -1) @ maps.reshape(3, -1).T / mask.sum()
    assert np.abs(coeffs).max() < 1e-4 * 30
    s = drawer.draw(np.random.default_rng(0), 20, DatagenConfig(noiseless_fraction=1.0, out_of_band_fraction=0.5))
    plain = drawer.draw(np.random.default_rng(0), 20, DatagenConfig(noiseless_fraction=1.0))
    np.testing.assert_array_equal(s["y"], plain["y"])  # out-of-band content does not change the targets
    assert not np.array_equal(s["x"], plain["x"])


def test_border_px_zero_keeps_every_crop_pixel_and_the_default_keeps_the_old_description(tmp_path):
    cfg0 = DatagenConfig(n_samples=20, chunk_size=20, seed=3, noiseless_fraction=1.0, border_px=0)
    m0 = _gen(tmp_path / "b0", cfg0)
    assert m0["preprocess"]["border"] == 0 and m0["generator"]["data"]["border_px"] == 0
    m2 = _gen(tmp_path / "b2", DatagenConfig(n_samples=20, chunk_size=20, seed=3, noiseless_fraction=1.0))
    assert m2["preprocess"]["border"] == 2 and "border_px" not in m2["generator"]["data"]
    assert m0["hash"] != m2["hash"]
    # on the small bench the unmodulated pyramid's diffracted light lands in the old zero frame: now signal
    from rtc.offline.datagen import sim_bench

    sensor = SimSensor(sim_bench("small"), modulated=False, border=0)
    assert sensor.params.mask.all()   # the flux is normalised over every pixel the engine sees
    np.testing.assert_allclose(sensor.preprocess(sensor.reference_raw), 0.0, atol=1e-6)
    coeffs = np.random.default_rng(0).normal(0.0, 5.0, sensor.n_modes)
    x = sensor.sense(coeffs, math.nan, np.random.default_rng(0))
    assert np.abs(x[:, :2, :]).max() > 0.1 * np.abs(x).max()
