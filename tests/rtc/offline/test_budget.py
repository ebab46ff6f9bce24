"""Error budget and transfer functions: the integrator theory, the PSD ratio, and terms that add up."""

from __future__ import annotations

import numpy as np
import pytest

from rtc.offline.budget import SEGMENT, error_budget, measured_tf, theory_rtf


def test_integrator_theory_rejects_low_and_passes_noise_low():
    f = np.array([1.0, 10.0, 100.0, 999.0])
    t = theory_rtf(f, 2000.0, gain=0.4, leak=0.0, delay_frames=1.5)
    assert t["delay_frames_discrete"] == 2
    assert t["rtf"][0] < 0.01 and t["rtf"][0] < t["rtf"][1] < t["rtf"][2]   # rejection grows with frequency
    assert t["ntf"][0] == pytest.approx(1.0, abs=1e-3)                    # noise passes at low frequency
    assert t["ntf"][-1] < 0.3


def test_measured_tf_recovers_a_known_filter():
    """y = x filtered by a first-order high-pass: the PSD ratio must follow |H| (the estimator has teeth)."""
    rng = np.random.default_rng(0)
    x = rng.standard_normal((SEGMENT * 40, 3)).astype(np.float32)
    y = x.copy()
    y[1:] -= 0.9 * x[:-1]                                                 # H(z) = 1 - 0.9 z^-1
    m = measured_tf(y, x, 2000.0)
    z = np.exp(2j * np.pi * m["f_hz"] / 2000.0)
    expect = np.abs(1 - 0.9 / z)
    assert np.allclose(m["tf"][0][1:-1], expect[1:-1], rtol=0.15)
    assert len(m["groups"]) == 3


@pytest.mark.slow
def test_budget_terms_add_up_to_the_measured_residual(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("UPWFS_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "upwfs-cache"))
    from rtc.offline.closed_loop import load_system
    from sim_hw import build_bench, load_sim_config

    def factory(noiseless):
        over = {"photons": {"magnitude": 11.0}} | ({"camera": {"model": "noiseless"}} if noiseless else {})
        return build_bench(load_sim_config("small", over), 1)

    r = error_budget(factory, load_system("linear-unmod", "small"), False, gain=0.3, frames=400, settle=100)
    assert not r["diverged"]
    assert r["fitting_nm"] > 20 and r["servo_lag_nm"] > 0 and r["noise_nm"] > 0
    assert r["total_nm"] == pytest.approx(r["measured_total_nm"], rel=0.1)
    parts = np.sqrt(r["fitting_nm"] ** 2 + r["servo_lag_nm"] ** 2 + r["aliasing_reconstruction_nm"] ** 2
                    + r["noise_nm"] ** 2)
    assert parts == pytest.approx(r["total_nm"], rel=0.05)


def test_cli_takes_gain_modes_and_frame_rate_from_a_sweep(tmp_path, tmp_path_factory, monkeypatch):
    import json

    from rtc.cli.eval import main

    monkeypatch.setenv("UPWFS_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "upwfs-cache"))
    sweep = tmp_path / "closed_loop.json"
    sweep.write_text(json.dumps([{"system": "linear-unmod", "magnitude": 11.0, "gain": 0.3, "ho_factor": 1.0,
                                  "controlled": 0.5, "frame_rate_hz": 1000.0},
                                 {"system": "linear-unmod", "magnitude": 8.0, "gain": 0.9, "ho_factor": 1.0}]))
    out = tmp_path / "b"
    assert main(["budget", "--systems", "linear-unmod", "--magnitude", "11", "--gains-from", str(sweep),
                 "--frames", "400", "--settle", "100", "--out", str(out)]) == 0
    r = json.loads((out / "budget.json").read_text())["systems"]["linear-unmod"]
    assert (r["gain"], r["controlled"], r["frame_rate_hz"]) == (0.3, 0.5, 1000.0)
    assert r["total_nm"] > 0 and (out / "transfer_functions.png").stat().st_size > 10000


def test_gains_from_sweep_takes_the_rows_at_the_magnitude_with_defaults_for_older_sweeps():
    from rtc.offline.budget import gains_from_sweep

    rows = [{"system": "linear-unmod", "magnitude": 11.0, "gain": 0.3, "ho_factor": 1.0, "controlled": 0.5,
             "frame_rate_hz": 1000.0},
            {"system": "linear-mod", "magnitude": 11.0, "gain": 0.2, "ho_factor": 1.5},
            {"system": "linear-unmod", "magnitude": 8.0, "gain": 0.9, "ho_factor": 1.0}]
    assert gains_from_sweep(rows, 11.0) == {"linear-unmod": (0.3, 1.0, 0.5, 1000.0),
                                            "linear-mod": (0.2, 1.5, 1.0, 0.0)}
    assert gains_from_sweep(rows, 14.0) == {}


def test_bench_overrides_of_the_three_runs():
    from rtc.offline.budget import bench_overrides

    assert bench_overrides(8.0, False) == {"photons": {"magnitude": 8.0}}
    assert bench_overrides(11.0, True, 1000.0) == {"photons": {"magnitude": 11.0}, "camera": {"model": "noiseless"},
                                                   "timing": {"frame_rate_hz": 1000.0}}


def test_budget_table_has_a_row_per_term_and_says_diverged():
    from rtc.offline.budget import TERMS, budget_table

    ok = {k: 1.5 for k in TERMS}
    lines = budget_table({"linear-mod": ok, "cnn-unmod": {"diverged": True, "gain": 0.9}}).splitlines()
    assert lines[0].split() == ["term", "linear-mod", "cnn-unmod"]
    assert [ln.split()[0] for ln in lines[1:]] == list(TERMS)
    assert lines[1].split()[1:] == ["1.5", "diverged"]


def test_the_predictor_lowers_the_servo_lag_term_in_fast_frozen_flow(tmp_path_factory, monkeypatch):
    """Every layer at 30 m/s: the oracle loop (the true modes, no noise) lags by the delay alone, which the
    daemon's predictor, fitted on that loop's pseudo-open loop, predicts away in part."""
    monkeypatch.setenv("UPWFS_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "upwfs-cache"))
    from rtc.offline.closed_loop import load_system
    from sim_hw import build_bench, load_sim_config

    def factory(noiseless):
        over = {"photons": {"magnitude": 8.0}, "atmosphere": {"wind_speeds_m_s": [30.0] * 7}}
        return build_bench(load_sim_config("small", over | ({"camera": {"model": "noiseless"}} if noiseless
                                                           else {})), 1)

    engine = load_system("cnn-unmod", "small")
    plain = error_budget(factory, engine, False, gain=0.5, frames=1600, settle=900)
    pred = error_budget(factory, engine, False, gain=0.5, frames=1600, settle=900, predict_at=800)
    assert pred["predictor_driven_oracle"] > 10 and pred["predict_at"] == 800
    assert pred["servo_lag_nm"] < 0.85 * plain["servo_lag_nm"], (pred["servo_lag_nm"], plain["servo_lag_nm"])


def test_cli_predictor_and_wind_add_a_predictor_column(tmp_path, tmp_path_factory, monkeypatch, capsys):
    import json

    from rtc.cli.eval import main

    monkeypatch.setenv("UPWFS_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "upwfs-cache"))
    out = tmp_path / "b"
    assert main(["budget", "--systems", "linear-unmod", "--magnitude", "6", "--gain", "0.3", "--predictor", "--wind",
                 "30", "--frames", "700", "--settle", "400", "--out", str(out), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "wind 30 m/s" in text and "linear-unmod + predictor" in text
    d = json.loads((out / "budget.json").read_text())
    assert d["wind_m_s"] == 30.0 and d["systems"]["linear-unmod + predictor"]["predict_at"] == 300
    assert "predict_at" not in d["systems"]["linear-unmod"]
    assert main(["budget", "--predictor", "--settle", "250", "--out", str(out)]) == 2  # no frames left to fit on
