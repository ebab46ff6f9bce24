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
