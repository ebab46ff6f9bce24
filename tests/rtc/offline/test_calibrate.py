"""Linear calibration: the control matrix inverts the interaction matrix; the saved file is a working engine."""

from __future__ import annotations

import math

import numpy as np
import pytest

from engines import load_engine
from rtc.offline.calibrate import (
    SimBackend,
    calibrate,
    control_matrix,
    default_amplitude_nm,
    save_calibration,
)
from rtc.offline.errors import CalibrationError
from tests.rtc.offline.fake_bench import FakeBench


@pytest.fixture(scope="module")
def unmod():
    backend = SimBackend(FakeBench(), modulated=False)
    return backend, calibrate(backend, progress=False)


def test_default_amplitudes_are_0p01_and_0p03_rad():
    assert default_amplitude_nm(False, 875.0) == pytest.approx(1.3926, rel=1e-3)
    assert default_amplitude_nm(True, 875.0) == pytest.approx(3 * 1.3926, rel=1e-3)


def test_control_matrix_inverts_the_interaction_matrix_on_its_range(unmod):
    _, res = unmod
    np.testing.assert_allclose(res.control_matrix @ res.interaction_matrix, np.eye(12), atol=1e-3)
    assert res.n_kept == 12


def test_small_poked_modes_are_reconstructed_within_a_few_percent(unmod, tmp_path):
    backend, res = unmod
    path = save_calibration(tmp_path / "lin.npz", res, basis_id="fake-12")
    eng = load_engine(path)
    rng = np.random.default_rng(1)
    for i in (0, 5, 11):
        a = np.zeros(12)
        a[i] = 2.0 + rng.random()  # nm, near the push-pull amplitude
        x = backend.sensor.sense(a, math.nan, rng)
        est = eng.run(x)
        assert np.linalg.norm(est - a) / np.linalg.norm(a) < 0.03


def test_saved_file_carries_the_metadata(unmod, tmp_path):
    _, res = unmod
    eng = load_engine(save_calibration(tmp_path / "lin.npz", res, basis_id="fake-12"))
    md = eng.metadata
    assert md.kind == "linear" and md.basis_id == "fake-12" and md.n_modes == 12
    assert md.extra["sensor"] == "unmodulated" and md.extra["n_kept"] == 12
    assert len(md.extra["singular_values"]) == 12
    np.testing.assert_array_equal(md.preprocess.reference, res.preprocess.reference)
    assert md.training_data_hash.startswith("im-sha256:")


def test_cutoff_truncates_and_bad_cutoff_is_refused():
    im = np.diag([1.0, 1e-2, 1e-5])
    cm, s, n_kept = control_matrix(im, 1e-3)
    assert n_kept == 2 and cm[2, 2] == 0
    with pytest.raises(CalibrationError, match="cutoff"):
        control_matrix(im, 2.0)


def test_modulated_sensor_has_lower_gain_and_is_calibrated_separately():
    res = calibrate(SimBackend(FakeBench(), modulated=True), progress=False)
    assert res.modulated is True and res.amplitude_nm == pytest.approx(4.178, rel=1e-3)
    np.testing.assert_allclose(res.control_matrix @ res.interaction_matrix, np.eye(12), atol=1e-3)


def test_calibrate_cli_writes_a_loadable_modulated_engine(tmp_path, monkeypatch):
    import rtc.offline.datagen
    from rtc.cli.calibrate import main
    from tests.rtc.offline.fake_bench import make_fake_bench

    monkeypatch.setattr(rtc.offline.datagen, "sim_bench", make_fake_bench)
    out = tmp_path / "mod.npz"
    assert main(["small", "--modulated", "--out", str(out), "--quiet", "--json", str(tmp_path / "s.json")]) == 0
    eng = load_engine(out)
    assert eng.metadata.extra["sensor"] == "modulated" and eng.n_modes == 12
    assert eng.metadata.preprocess.border == 2                    # MagAO-X's zeroPad unless told otherwise
    assert main(["small", "--out", str(tmp_path / "b0.npz"), "--border", "0", "--quiet"]) == 0
    assert load_engine(tmp_path / "b0.npz").metadata.preprocess.border == 0
    assert main(["small", "--out", str(tmp_path / "x.txt")]) == 2


def test_real_small_bench_control_matrix_reconstructs_small_modes():
    from rtc.offline.datagen import sim_bench

    backend = SimBackend(sim_bench("small", None, 0), modulated=False)
    res = calibrate(backend, progress=False)
    assert res.n_kept == backend.n_modes
    rng = np.random.default_rng(3)
    for i in (0, 70, backend.n_modes - 1):
        a = np.zeros(backend.n_modes)
        a[i] = 2.0
        est = res.control_matrix @ backend.sensor.sense(a, math.nan, rng).ravel()
        assert np.linalg.norm(est - a) / 2.0 < 0.03
