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


def _record(system, gain, strehl, seed=1, closes=True, ho=1.0):
    return {"system": system, "magnitude": 8.0, "r0_m": 0.16, "wind_scale": 1.0, "seed": seed, "gain": gain,
            "ho_factor": ho, "strehl_long": strehl, "strehl_short_median": strehl, "resid_rms_nm_median": 100.0,
            "closes": closes}


def test_summary_takes_the_gain_with_the_best_mean_strehl_over_seeds(tmp_path):
    runs = [_record("cnn-unmod", 0.3, 0.6, 1), _record("cnn-unmod", 0.3, 0.62, 2),
            _record("cnn-unmod", 0.5, 0.7, 1), _record("cnn-unmod", 0.5, 0.5, 2),   # mean 0.60 < 0.61
            _record("linear-mod", 0.5, 0.4, ho=1.0), _record("linear-mod", 0.5, 0.45, ho=1.5, closes=False)]
    rows = {r["system"]: r for r in summarise(runs)}
    assert rows["cnn-unmod"]["gain"] == 0.3 and rows["cnn-unmod"]["seeds"] == 2
    assert rows["cnn-unmod"]["strehl_long_mean"] == pytest.approx(0.61)
    assert rows["linear-mod"]["ho_factor"] == 1.5 and not rows["linear-mod"]["closes"]
    text = table(list(rows.values()))
    assert "cnn-unmod" in text and "*" in text
    plot(list(rows.values()), tmp_path / "s.png", "test")
    assert (tmp_path / "s.png").stat().st_size > 5000


def test_cli_rejects_bad_arguments():
    from rtc.cli.eval import main

    assert main(["closed-loop", "--systems", "banana"]) == 2
    assert main(["closed-loop", "--seeing", "0.16"]) == 2
    assert main(["closed-loop", "--frames", "10", "--settle", "20"]) == 2
    assert main(["closed-loop", "--gains-at", "4:x"]) == 2
    assert main(["closed-loop", "--gains-at", "4"]) == 2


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
