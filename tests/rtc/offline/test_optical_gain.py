"""Modal optical gains by push-pull probing: 1 where the sensor is linear, below 1 for the unmodulated pyramid
around an aberrated wavefront, and the working-point maps and zeropoint of ``--og-compensation``."""

from __future__ import annotations

import numpy as np
import pytest

from rtc.offline.closed_loop import load_system
from rtc.offline.loopsim import engine_reconstructor, oracle_reconstructor
from rtc.offline.optical_gain import estimate, working_point_maps
from rtc.offline.robustness import RobustnessConfig, RunSpec, ncpa_map, og_zeropoint


@pytest.fixture(autouse=True)
def _cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("UPWFS_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "upwfs-cache"))


def _bench(tmp_path_factory, camera: str):
    import os

    os.environ.setdefault("UPWFS_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "upwfs-cache"))
    from sim_hw import build_bench, load_sim_config

    return build_bench(load_sim_config("small", {"atmosphere": {"enabled": False}, "camera": {"model": camera}}), 1)


@pytest.fixture(scope="module")
def still_bench(tmp_path_factory):
    """Small bench, no turbulence, noiseless camera: only the probes and the maps act."""
    return _bench(tmp_path_factory, "noiseless")


def _aberrated(bench, rms_nm: float, n: int = 3) -> np.ndarray:
    """Tip-tilt-free power-law wavefronts of ``rms_nm`` (seeded), standing in for closed-loop residuals."""
    return np.stack([ncpa_map(bench, rms_nm, 2.0, seed) for seed in range(n)])


def test_oracle_reads_every_mode_with_gain_one(still_bench):
    bench = still_bench
    og = estimate(bench, False, oracle_reconstructor(bench, 140), 140, _aberrated(bench, 150.0, 2), eps_nm=10.0)
    # the oracle projects the true residual on orthonormal modes: slope 1, no cross-talk, float32 rounding only
    assert np.allclose(og.gains, 1.0, atol=1e-3)
    assert np.allclose(og.jacobian, np.eye(140), atol=1e-3)
    assert og.n_maps == 2 and og.map_rms_nm == pytest.approx(150.0, rel=1e-3)


def test_linear_modulated_reads_gain_one_at_a_flat_wavefront(still_bench):
    bench = still_bench
    rec = engine_reconstructor(load_system("linear-mod", "small"))
    og = estimate(bench, True, rec, 140, np.zeros((bench.n, bench.n), np.float32), eps_nm=5.0)
    # calibrated by push-pull (4.2 nm) around this same flat wavefront, so R D = 1 on the controlled modes up to
    # the SVD truncation; the cubic term at 5 nm is ~(2 pi 5 / 875)^2 ~ 0.1 %. Measured: 0.999-1.000 per mode.
    assert np.all(np.abs(og.gains - 1.0) < 0.01), (og.gains.min(), og.gains.max())


def test_unmodulated_linear_under_reads_around_100_nm(still_bench):
    bench = still_bench
    rec = engine_reconstructor(load_system("linear-unmod", "small"))
    flat = estimate(bench, False, rec, 140, np.zeros((1, bench.n, bench.n), np.float32), eps_nm=5.0)
    og = estimate(bench, False, rec, 140, _aberrated(bench, 100.0), eps_nm=10.0)
    assert np.all(np.abs(flat.gains - 1.0) < 0.01)        # the same reconstructor is linear at its calibration point
    # 100 nm at 875 nm is 0.72 rad: the unmodulated pyramid's slope drops well below 1 (measured mean 0.67)
    assert 0.3 < og.gains.mean() < 0.85 and og.gains.max() < 0.95 and og.gains.min() > 0
    assert np.all(og.spread > 0)                           # the maps differ, so do their gains


def test_noisy_probes_average_to_the_mean_slope(tmp_path_factory):
    bench = _bench(tmp_path_factory, "emccd")
    rec = engine_reconstructor(load_system("linear-mod", "small"))
    zeros = np.zeros((2, bench.n, bench.n), np.float32)
    clean = estimate(bench, True, rec, 140, zeros, eps_nm=10.0)
    noisy = estimate(bench, True, rec, 140, zeros, eps_nm=10.0, noisy=True, rng=np.random.default_rng(1))
    assert clean.spread.max() < 1e-6 and not clean.noisy    # identical maps, noiseless: no scatter at all
    assert noisy.noisy and noisy.spread.mean() > 0.02        # photon + EMCCD noise on every probe frame
    assert abs(noisy.gains.mean() - 1.0) < 0.05              # but the mean slope is the noiseless one


def test_working_point_maps_sit_at_the_zeropoint(still_bench):
    bench = still_bench
    offset = bench.modes.project(ncpa_map(bench, 80.0, 3.0, seed=3))[:140]
    maps = working_point_maps(bench, False, oracle_reconstructor(bench, 140), 140, gain=0.5, leak=0.0,
                              zeropoint=offset, n_maps=3, settle=60, every=10)
    assert maps.shape == (3, bench.n, bench.n)
    for m in maps:       # no turbulence, oracle, no leak: the loop holds the WFS path exactly at the zeropoint
        assert np.allclose(bench.modes.project(m)[:140], offset, atol=0.05)


def test_og_zeropoint_of_an_oracle_is_the_offset(still_bench):
    bench = still_bench
    offset = -bench.modes.project(ncpa_map(bench, 50.0, 3.0, seed=1))[:140]
    cfg = RobustnessConfig(og_compensation=True, og_iterations=2, og_maps=2)
    zp, info = og_zeropoint(bench, False, oracle_reconstructor(bench, 140), 140, offset,
                            RunSpec("cnn-unmod", "ncpa", 50.0, 1, 0.5, True), cfg)
    assert np.allclose(zp, offset, atol=1e-3 * np.abs(offset).max())
    assert len(info["og_history"]) == 2 and len(info["og_gains"]) == 140
    assert info["og_min"] == pytest.approx(1.0, abs=1e-3) and info["og_maps"] == 2


def test_bad_probe_settings_are_refused(still_bench):
    rec = oracle_reconstructor(still_bench, 140)
    with pytest.raises(ValueError, match="eps_nm"):
        estimate(still_bench, False, rec, 140, np.zeros((1, still_bench.n, still_bench.n)), eps_nm=0.0)
    with pytest.raises(ValueError, match="no residual map"):
        estimate(still_bench, False, rec, 140, np.zeros((0, still_bench.n, still_bench.n)))
    assert "og_iterations" in RobustnessConfig(og_iterations=0).problems()[0]
