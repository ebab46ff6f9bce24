"""Optical gains tracked in the loop by modal dithering: the delay model, recovery of known gains, the zeropoint."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rtc.offline.og_tracking import DitherTracker, TrackingConfig, delay_transfer


@pytest.fixture(autouse=True)
def _cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("UPWFS_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "upwfs-cache"))


def test_delay_transfer_follows_the_timeline():
    w = np.array([0.3, 1.0, 2.5])
    # 1.5 frames: a command from frame k covers all of exposure k + 2, a pure 2-frame delay
    np.testing.assert_allclose(delay_transfer(w, 1.5, 2), np.exp(-2j * w), atol=1e-12)
    # 1 frame with 2 sub-steps: half of exposure k + 1 and half of k + 2 see it, |H| = |cos(w / 2)|
    np.testing.assert_allclose(delay_transfer(w, 1.0, 2), (np.exp(-1j * w) + np.exp(-2j * w)) / 2, atol=1e-12)
    np.testing.assert_allclose(np.abs(delay_transfer(w, 1.0, 2)), np.abs(np.cos(w / 2)), atol=1e-12)


def _plant_loop(gains, frames, tracker, delay=2, gain=0.5, seed=0, turb_nm=20.0, noise_nm=2.0):
    """A modal integrator on a linear sensor of known optical gains: y_k = g (turb_k - c_{k-delay}) + noise."""
    rng = np.random.default_rng(seed)
    n = len(gains)
    turb = np.cumsum(rng.normal(0.0, turb_nm / 30, (frames, n)), axis=0)  # random walk: red, like turbulence
    sent = np.zeros((frames + delay, n))
    cmd = np.zeros(n)
    zeropoint = np.zeros(n)
    for k in range(frames):
        y = gains * (turb[k] - sent[k]) + rng.normal(0.0, noise_nm, n)
        cmd = 0.99 * cmd + gain * (y - zeropoint)
        out = cmd + tracker.probe(k)
        if tracker.observe(k, y, out):
            zeropoint = tracker.zeropoint
        sent[k + delay] = out
    return tracker


def test_the_dither_recovers_known_optical_gains_on_a_linear_plant():
    n = 40
    gains = np.linspace(0.9, 0.4, n)  # smooth in mode order, as a pyramid's optical gains are
    tr = DitherTracker(n, np.zeros(n), TrackingConfig(probes=8, amplitude_nm=5.0, window=400, blend=1.0))
    # the estimate's error is ~2 noise / (g amplitude sqrt(window)): 1-2 % here with 0.5 nm of noise per frame
    _plant_loop(gains, 2000, tr, noise_nm=0.5)
    assert len(tr.history) == 5
    probed = np.array(tr.history[-1]["probed_gains"])
    np.testing.assert_allclose(probed, gains[tr.modes], rtol=0.05)
    # the modes between the probes take the interpolated gain
    np.testing.assert_allclose(tr.gains, gains, atol=0.03)


def test_the_zeropoint_is_the_clipped_gain_times_the_offset_and_starts_plain():
    n = 20
    offset = np.linspace(-10.0, 10.0, n)
    tr = DitherTracker(n, offset, TrackingConfig(probes=4, window=64))
    np.testing.assert_allclose(tr.zeropoint, offset, rtol=1e-6)        # no window yet: the plain zeropoint
    tr.gains = np.full(n, 0.01)                                        # a mode read as ~0 keeps the floor
    np.testing.assert_allclose(tr.zeropoint, 0.05 * offset, rtol=1e-6)
    assert not tr.observe(0, None, np.zeros(n))                        # a skipped frame: no estimate, no crash
    assert tr.probe(7)[tr.modes].any() and not np.delete(tr.probe(7), tr.modes).any()


def test_too_many_probes_for_the_window_is_refused():
    with pytest.raises(ValueError, match="distinct frequency bins"):
        DitherTracker(140, np.zeros(140), TrackingConfig(probes=30, window=32))


def test_a_perfect_sensor_in_the_simulated_loop_reads_unit_gains():
    from rtc.offline.loopsim import oracle_reconstructor, simulate
    from sim_hw import build_bench, load_sim_config

    bench = build_bench(load_sim_config("small", {"camera": {"model": "noiseless"}}), seed=1)
    n = bench.modes.n_modes if hasattr(bench.modes, "n_modes") else bench.modes.phase.shape[0]
    tr = DitherTracker(n, np.zeros(n), TrackingConfig(probes=6, window=200, blend=1.0))
    res = simulate(bench, False, oracle_reconstructor(bench, n), n, gain=0.5, frames=400, settle=100, tracker=tr)
    assert not res.diverged and len(tr.history) == 2
    # the oracle reads the exposure's residual exactly, so its optical gain is 1 at every probed mode
    np.testing.assert_allclose(tr.history[-1]["probed_gains"], 1.0, atol=0.05)


def test_cli_og_tracking_adds_tracked_ncpa_rows(tmp_path):
    from rtc.cli.eval import main
    from rtc.offline.robustness import table

    jpath, png = tmp_path / "r.json", tmp_path / "r.png"
    argv = ["robustness", "--systems", "linear-mod", "--dm-shifts", "--rotations", "--wfs-shifts", "--ncpa", "50",
            "--og-tracking", "--track-window", "100", "--track-probes", "6", "--frames", "250", "--settle", "50",
            "--workers", "1", "--out", str(tmp_path / "o"), "--json", str(jpath), "--png", str(png), "--quiet"]
    assert main(argv) == 0
    rows = json.loads(jpath.read_text())
    assert [(r["value"], r["og_tracking"]) for r in rows] == [(50.0, False), (50.0, True)]
    plain, tracked = rows
    assert "og_gains" not in plain and tracked["og_windows"] == 2 and len(tracked["og_gains"]) == 140
    # the modulated pyramid under-reads at its closed-loop working point (README: mean gains 0.77-0.81)
    assert 0.4 < tracked["og_mean"] < 1.0 and len(tracked["og_probed_modes"]) == 6
    assert "ncpa 50 nm x OG tracked" in table(rows)
    assert png.stat().st_size > 10000
    assert main(["robustness", "--out", str(tmp_path), "--og-tracking", "--track-window", "4"]) == 2
