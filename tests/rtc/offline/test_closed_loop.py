"""Closed-loop sweeps: a short real run closes the loop, sweeps resume, the best gain is chosen per point."""

from __future__ import annotations

import json

import pytest

from rtc.offline.closed_loop import (
    RunSpec,
    SweepConfig,
    plot,
    run_one,
    summarise,
    sweep,
    table,
)


@pytest.fixture(autouse=True)
def _cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("UPWFS_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "upwfs-cache"))


@pytest.mark.slow
def test_the_cnn_closes_the_loop_on_the_small_bench():
    cfg = SweepConfig(frames=300, settle=100)
    closed = run_one(RunSpec("cnn-unmod", 8.0, 0.16, 1.0, seed=1, gain=0.5), cfg)
    opened = run_one(RunSpec("cnn-unmod", 8.0, 0.16, 1.0, seed=1, gain=0.0), cfg)  # gain 0: open loop
    assert closed["closes"] and not closed["diverged"]
    assert closed["strehl_long"] > 3 * opened["strehl_long"]
    assert closed["resid_rms_nm_median"] < 0.5 * closed["open_loop_rms_nm_median"]
    assert opened["resid_rms_nm_median"] == pytest.approx(opened["open_loop_rms_nm_median"], rel=0.05)


def test_sweep_resumes_and_keeps_finished_runs(tmp_path):
    cfg = SweepConfig(systems=("linear-unmod",), magnitudes=(8.0,), seeds=(1,), gains=(0.3,), frames=30, settle=10)
    runs = sweep(cfg, tmp_path, workers=1, progress=False)
    assert len(runs) == 1
    path = tmp_path / "runs" / f"{RunSpec('linear-unmod', 8.0, 0.16, 1.0, 1, 0.3).key}.json"
    mark = json.loads(path.read_text()) | {"strehl_long": 0.123}  # a sentinel: a rerun must not overwrite it
    path.write_text(json.dumps(mark))
    again = sweep(cfg, tmp_path, workers=1, progress=False)
    assert again[0]["strehl_long"] == 0.123


def _record(system, gain, strehl, seed=1, closes=True, ho=1.0, controlled=1.0):
    return {"system": system, "magnitude": 8.0, "r0_m": 0.16, "wind_scale": 1.0, "seed": seed, "gain": gain,
            "ho_factor": ho, "controlled": controlled, "strehl_long": strehl, "strehl_short_median": strehl,
            "resid_rms_nm_median": 100.0, "closes": closes}


def test_summary_takes_the_gain_with_the_best_mean_strehl_over_seeds(tmp_path):
    runs = [_record("cnn-unmod", 0.3, 0.6, 1), _record("cnn-unmod", 0.3, 0.62, 2),
            _record("cnn-unmod", 0.5, 0.7, 1), _record("cnn-unmod", 0.5, 0.5, 2),   # mean 0.60 < 0.61
            _record("linear-mod", 0.5, 0.4, ho=1.0), _record("linear-mod", 0.5, 0.45, ho=1.5, closes=False),
            _record("linear-unmod", 0.2, 0.1), _record("linear-unmod", 0.2, 0.2, controlled=0.5)]
    rows = {r["system"]: r for r in summarise(runs)}
    assert rows["cnn-unmod"]["gain"] == 0.3 and rows["cnn-unmod"]["seeds"] == 2
    assert rows["cnn-unmod"]["strehl_long_mean"] == pytest.approx(0.61)
    assert rows["linear-mod"]["ho_factor"] == 1.5 and not rows["linear-mod"]["closes"]
    assert rows["linear-unmod"]["controlled"] == 0.5 and rows["linear-unmod"]["strehl_long_mean"] == 0.2
    text = table(list(rows.values()))
    assert "cnn-unmod" in text and "*" in text and "c0.5" in text
    plot(list(rows.values()), tmp_path / "s.png", "test")
    assert (tmp_path / "s.png").stat().st_size > 5000


def test_cli_rejects_bad_arguments():
    from rtc.cli.eval import main

    assert main(["closed-loop", "--systems", "banana"]) == 2
    assert main(["closed-loop", "--seeing", "0.16"]) == 2
    assert main(["closed-loop", "--frames", "10", "--settle", "20"]) == 2
    assert main(["closed-loop", "--gains-at", "4:x"]) == 2
    assert main(["closed-loop", "--gains-at", "4"]) == 2
    assert main(["closed-loop", "--controlled", "0"]) == 2
    assert main(["closed-loop", "--controlled", "1.5"]) == 2
    assert main(["closed-loop", "--frame-rates", "-5"]) == 2


def test_modal_gain_factors_cut_the_uncontrolled_modes_and_scale_the_high_orders():
    import numpy as np

    from rtc.offline.closed_loop import modal_gain_factors

    assert modal_gain_factors(140) is None  # every gain 1: the controller's plain path
    f = modal_gain_factors(140, 1.0, 0.25)
    assert np.count_nonzero(f) == 35 and f[:35].min() == 1.0 and f[35:].max() == 0.0
    f = modal_gain_factors(140, 1.5, 0.75)  # the high-order factor on modes 70-104, nothing past 105
    assert f[:70].tolist() == [1.0] * 70 and f[70:105].tolist() == [1.5] * 35 and not f[105:].any()
    assert np.count_nonzero(modal_gain_factors(140, 1.0, 1e-6)) == 1  # one mode always stays controlled
    with pytest.raises(ValueError, match="controlled"):
        modal_gain_factors(140, 1.0, 0.0)


def test_controlled_fractions_multiply_the_runs_and_keep_old_keys():
    from rtc.offline.closed_loop import _specs

    cfg = SweepConfig(systems=("cnn-unmod", "linear-mod"), magnitudes=(14.0,), seeds=(1,), gains=(0.3,),
                      high_order_factors=(1.0,), controlled=(1.0, 0.5))
    specs = _specs(cfg)
    assert sorted((s.system, s.controlled) for s in specs) == [("cnn-unmod", 0.5), ("cnn-unmod", 1.0),
                                                               ("linear-mod", 0.5), ("linear-mod", 1.0)]
    keys = {s.controlled: s.key for s in specs if s.system == "cnn-unmod"}
    assert keys[1.0] == "cnn-unmod_m14_r0.16_w1_s1_g0.3_h1"  # the key of sweeps before the option
    assert keys[0.5].endswith("_c0.5")
    rated = _specs(SweepConfig(systems=("cnn-unmod",), magnitudes=(14.0,), seeds=(1,), gains=(0.3,),
                               frame_rates=(0.0, 1000.0)))
    assert sorted(s.key for s in rated) == ["cnn-unmod_m14_r0.16_w1_s1_g0.3_h1",
                                            "cnn-unmod_m14_r0.16_w1_s1_g0.3_h1_f1000"]


def test_a_frame_rate_override_runs_the_bench_at_that_rate_and_the_summary_keeps_the_best_rate():
    cfg = SweepConfig(frames=40, settle=10)
    slow = run_one(RunSpec("linear-mod", 12.0, 0.16, 1.0, seed=1, gain=0.3, frame_rate_hz=1000.0), cfg)
    fast = run_one(RunSpec("linear-mod", 12.0, 0.16, 1.0, seed=1, gain=0.3), cfg)
    assert slow["loop_rate_hz"] == 1000.0 and fast["loop_rate_hz"] == 2000.0 and fast["frame_rate_hz"] == 0.0
    slow["strehl_long"], fast["strehl_long"] = 0.3, 0.2  # the summary must pick the better rate, and say which
    rows = summarise([slow, fast])
    assert len(rows) == 1 and rows[0]["frame_rate_hz"] == 1000.0
    other = summarise([fast | {"system": "linear-unmod"}])  # a table mixing rates names each row's
    assert "1000Hz" in table(rows + other) and "2000Hz" in table(rows + other)


def test_a_loop_controlling_fewer_modes_leaves_the_others_uncorrected():
    import numpy as np

    cfg = SweepConfig(frames=200, settle=50)
    full = run_one(RunSpec("linear-mod", 8.0, 0.16, 1.0, seed=1, gain=0.5), cfg)
    few = run_one(RunSpec("linear-mod", 8.0, 0.16, 1.0, seed=1, gain=0.5, controlled=0.05), cfg)
    assert few["controlled"] == 0.05 and np.isfinite(few["strehl_long"])
    # 7 of 140 modes: the loop still closes on the low orders but leaves far more residual than the full loop
    assert full["resid_rms_nm_median"] < 0.8 * few["resid_rms_nm_median"]
    assert few["resid_rms_nm_median"] < few["open_loop_rms_nm_median"]


def test_gains_at_replaces_the_gain_grid_at_its_magnitudes():
    from rtc.offline.closed_loop import _specs

    cfg = SweepConfig(systems=("cnn-unmod",), magnitudes=(4.0, 12.0), seeds=(1,), gains=(0.3,),
                      gains_at=((4.0, (0.7, 0.9)),))
    assert sorted((s.magnitude, s.gain) for s in _specs(cfg)) == [(4.0, 0.7), (4.0, 0.9), (12.0, 0.3)]


def test_the_pair_runs_the_cnn_the_daemons_flux_switch_picks():
    from rtc.offline.closed_loop import PAIR, pair_member

    # the shipped small_cnn.toml switches to the faint-star CNN below ~magnitude 9.75 (README)
    assert pair_member("small", 8.0) == "cnn-unmod"
    assert pair_member("small", 13.0) == "cnn-faint-unmod"
    rec = run_one(RunSpec(PAIR, 13.0, 0.16, 1.0, seed=1, gain=0.3), SweepConfig(frames=20, settle=5))
    assert rec["engine"] == "cnn-faint-unmod" and rec["system"] == PAIR
    with pytest.raises(ValueError, match="faint_path"):
        pair_member("magaox", 13.0)


def test_a_frame_without_flux_is_skipped_and_the_dm_holds():
    import types

    import numpy as np

    from engines import load_engine
    from rtc.offline.loopsim import engine_reconstructor
    from rtc.paths import MODELS_DIR

    rec = engine_reconstructor(load_engine(MODELS_DIR / "small_linear_unmod.npz"))
    shape = load_engine(MODELS_DIR / "small_linear_unmod.npz").metadata.preprocess.frame_shape
    assert rec(types.SimpleNamespace(raw=np.zeros(shape, np.float32))) is None
    assert rec(types.SimpleNamespace(raw=np.ones(shape, np.float32))) is not None


def test_the_petal_metric_is_the_rms_of_the_differential_petal_pistons():
    import numpy as np

    from rtc.offline.loopsim import _petal_weights, petal_rms_nm
    from sim_hw import build_bench, load_sim_config
    from sim_hw.pupils import petal_masks

    bench = build_bench(load_sim_config("elt_toy"))
    w = _petal_weights(bench)
    p = np.array([30.0, -10.0, 0.0, 50.0, 5.0, -20.0])
    opd = np.tensordot(p, petal_masks(bench.n, 6.5).astype(np.float32), axes=1) + 7.0   # + a global piston
    assert petal_rms_nm(opd, w) == pytest.approx(np.sqrt(np.mean((p - p.mean()) ** 2)), rel=1e-5)
    assert _petal_weights(build_bench(load_sim_config("small"))) is None
