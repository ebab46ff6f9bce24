"""Dynamic-range evaluation: JSON fields, case/magnitude layout, error grows with rms for a linear reconstructor."""

from __future__ import annotations

import json

import numpy as np
import pytest

from engines import load_engine
from rtc.offline.calibrate import SimBackend, calibrate, save_calibration
from rtc.offline.evaluate import (
    DynamicRangeConfig,
    EvalCase,
    dynamic_range,
    plot_dynamic_range,
    summary_table,
)
from tests.rtc.offline.fake_bench import FakeBench


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("eval")
    bench = FakeBench()
    cases = []
    for modulated, name in ((False, "unmod+linear"), (True, "mod+linear")):
        path = save_calibration(tmp / f"{name}.npz", calibrate(SimBackend(bench, modulated), progress=False),
                                basis_id="fake-12")
        cases.append(EvalCase(name, load_engine(path), modulated, str(path)))
    cfg = DynamicRangeConfig(rms_min_nm=5, rms_max_nm=300, n_rms=4, magnitudes=(8.0,), n_draws=3)
    return dynamic_range(bench, cases, cfg, progress=False)


def test_result_has_one_entry_per_case_and_magnitude(result):
    assert result["magnitudes"] == [None, 8.0]
    assert len(result["rms_nm"]) == 4 and result["rms_nm"][0] == pytest.approx(5.0)
    keys = {(r["case"], r["magnitude"]) for r in result["cases"]}
    assert keys == {(c, m) for c in ("unmod+linear", "mod+linear") for m in (None, 8.0)}
    for r in result["cases"]:
        assert {"sensor", "engine", "rel_error_median", "rel_error_mean", "rel_error_p90"} <= set(r)
        assert len(r["rel_error_median"]) == 4
    json.dumps(result)  # JSON-serialisable


def test_linear_unmodulated_error_grows_with_rms_and_is_small_when_small(result):
    r = next(c for c in result["cases"] if c["case"] == "unmod+linear" and c["magnitude"] is None)
    err = np.array(r["rel_error_median"])
    assert err[0] < 0.05 and err[-1] > 3 * err[0]


def test_table_and_png(result, tmp_path):
    text = summary_table(result, None)
    assert "unmod+linear" in text and "noiseless" in text
    plot_dynamic_range(result, tmp_path / "dr.png")
    assert (tmp_path / "dr.png").stat().st_size > 1000


def test_eval_cli_help_and_usage_errors():
    from rtc.cli.eval import main

    assert main(["dynamic-range", "--help"]) == 0
    assert main(["dynamic-range", "--draws", "0"]) == 2
    assert main([]) == 2


def test_out_of_band_content_raises_the_linear_error_and_is_recorded(tmp_path):
    """The same draws with an out-of-band wavefront on top: aliasing makes the small-signal error grow."""
    bench = FakeBench()
    path = save_calibration(tmp_path / "u.npz", calibrate(SimBackend(bench, False), progress=False),
                            basis_id="fake-12")
    cases = [EvalCase("unmod+linear", load_engine(path), False, str(path))]
    base = DynamicRangeConfig(rms_min_nm=5, rms_max_nm=20, n_rms=2, magnitudes=(), n_draws=3)
    clean = dynamic_range(bench, cases, base, progress=False)
    dirty = dynamic_range(bench, cases, DynamicRangeConfig(**{**base.__dict__, "out_of_band_fraction": 1.0}),
                          progress=False)
    assert dirty["out_of_band_fraction"] == 1.0 and clean["out_of_band_fraction"] == 0.0
    e_clean = np.array(clean["cases"][0]["rel_error_median"])
    e_dirty = np.array(dirty["cases"][0]["rel_error_median"])
    assert np.all(e_dirty > e_clean)


def test_kolmogorov_is_accepted_by_the_cli():
    from rtc.cli.eval import _psd_index
    from rtc.offline.evaluate import KOLMOGOROV

    assert _psd_index("kolmogorov") == KOLMOGOROV and _psd_index("-2.5") == -2.5


def test_noise_propagation_of_a_linear_reconstructor_does_not_depend_on_the_working_point(tmp_path):
    from rtc.offline.evaluate import noise_propagation

    bench = FakeBench()
    path = save_calibration(tmp_path / "u.npz", calibrate(SimBackend(bench, False), progress=False),
                            basis_id="fake-12")
    cases = [EvalCase("unmod+linear", load_engine(path), False, str(path))]
    res = noise_propagation(bench, cases, rms_nm=(0.0, 10.0), magnitude=8.0, n_draws=3, n_noise=6, progress=False)
    noise = res["cases"][0]["noise_nm"]
    assert all(v > 0 for v in noise)
    assert noise[1] == pytest.approx(noise[0], rel=0.5)  # same noise statistics, different draws
    bright = noise_propagation(bench, cases, rms_nm=(0.0,), magnitude=2.0, n_draws=3, n_noise=6, progress=False)
    assert bright["cases"][0]["noise_nm"][0] < noise[0]  # more photons, less noise


def test_response_is_the_small_signal_gain_and_referred_noise_divides_by_it(tmp_path):
    from rtc.offline.evaluate import noise_propagation

    bench = FakeBench()
    path = save_calibration(tmp_path / "u.npz", calibrate(SimBackend(bench, False), progress=False),
                            basis_id="fake-12")
    plain = load_engine(path)

    class Damped:  # the same reconstructor at half gain: half the noise, half the response, same referred noise
        def __init__(self, inner):
            self.inner, self.metadata, self.n_modes, self.input_shape = (inner, inner.metadata, inner.n_modes,
                                                                          inner.input_shape)

        def run(self, x, out=None):
            out = self.inner.run(x, out=out)
            out *= 0.5
            return out

    cases = [EvalCase("unmod+linear", plain, False, str(path)), EvalCase("damped", Damped(plain), False, "")]
    res = noise_propagation(bench, cases, rms_nm=(0.0,), magnitude=8.0, n_draws=3, n_noise=6, progress=False)
    lin, damped = res["cases"]
    assert lin["response"][0] == pytest.approx(1.0, abs=0.05)          # calibrated: unit gain at the origin
    assert damped["response"][0] == pytest.approx(0.5 * lin["response"][0], rel=1e-3)
    assert damped["noise_nm"][0] == pytest.approx(0.5 * lin["noise_nm"][0], rel=1e-3)
    assert damped["noise_referred_nm"][0] == pytest.approx(lin["noise_referred_nm"][0], rel=1e-3)
    assert lin["response_noisy"][0] == pytest.approx(lin["response"][0], rel=0.05)   # linear: noise cancels


def test_cli_noise_reads_another_models_folder_and_names_a_missing_file(tmp_path, tmp_path_factory, monkeypatch,
                                                                      capsys):
    from rtc.cli.eval import main
    from rtc.paths import MODELS_DIR

    monkeypatch.setenv("UPWFS_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "upwfs-cache"))
    models = tmp_path / "models"
    models.mkdir()
    assert main(["noise", "--models", str(models), "--out", str(tmp_path / "n")]) == 1
    assert "small_cnn_fp32.onnx" in capsys.readouterr().err
    for name in ("small_cnn_fp32.onnx", "small_linear_mod.npz", "small_linear_unmod.npz"):
        (models / name).symlink_to(MODELS_DIR / name)
    assert main(["noise", "--models", str(models), "--rms", "0", "--draws", "1", "--noise-draws", "2",
                 "--out", str(tmp_path / "n"), "--quiet"]) == 0
    res = json.loads((tmp_path / "n" / "noise.json").read_text())
    # no faint-star CNN in that folder: its case is left out, the three others run
    assert [c["case"] for c in res["cases"]] == ["unmod+cnn", "unmod+linear", "mod+linear"]
