"""``rtc bench operator``: the cases it builds (tuned and reported seeds apart, each tool off and on on the same
seeds), and a short run through real ``rtc run`` / ``rtc sim`` processes whose numbers must make physical sense:
an NCPA lowers the Strehl, the tracked optical gains agree with push-pull ones at the same working point, and a
plain hand-over's measured step is the predicted one where the engines' mean mismatch dominates."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rtc.bench.operator import OperatorConfig, best_gains, main, report_cases, tuning_cases


def test_cases_are_tuned_on_some_seeds_and_reported_on_others_each_tool_off_and_on():
    cfg = OperatorConfig(seeds=(11, 12), tune_seeds=(1, 2), gains=(0.3, 0.5))
    tune = tuning_cases(cfg)
    assert {c.seed for c in tune} == {1, 2} and {c.gain for c in tune} == {0.3, 0.5}
    assert {(c.system, c.magnitude) for c in tune} == {(s, m) for s in ("cnn", "linear") for m in (4.0, 8.0, 12.0)}
    assert {(c.system, c.magnitude) for c in tune if c.variant == "og"} == {("cnn", 8.0), ("linear", 8.0)}
    assert all("dm.stroke_um=0.0" in c.loop_sets for c in tune)  # no saturation trip ends a run
    rows = [{"group": "tune", "system": c.system, "magnitude": c.magnitude, "gain": c.gain, "variant": c.variant,
             "strehl_long": c.gain if c.magnitude < 10 and c.variant == "scalar" else 1 - c.gain} for c in tune]
    gains = best_gains(rows)
    assert gains[("cnn", 8.0, "scalar")] == 0.5 and gains[("linear", 12.0, "scalar")] == 0.3
    assert gains[("cnn", 8.0, "og")] == 0.3  # the tracked loop has its own best gain
    cases = report_cases(cfg, gains)
    assert {c.seed for c in cases} == {11, 12}
    keys = [c.key for c in cases]
    assert len(keys) == len(set(keys))  # one file per case
    for group, off, on in (("og", "off", "on"), ("gains", "scalar", "optimised"),
                           ("predictor", "integrator", "predictor")):
        for seed in (11, 12):
            sel = [c for c in cases if c.group == group and c.seed == seed and c.system == "cnn"]
            assert {off, on} <= {c.variant for c in sel}, group
    ncpa = [c for c in cases if c.ncpa_nm == 100.0 and c.seed == 11 and c.system == "cnn"]
    assert [c.variant for c in ncpa] == ["off", "on"] and ncpa[1].push_pull
    assert any("og_tracking.enabled=true" in s for s in ncpa[1].loop_sets)
    assert ncpa[0].gain == 0.5 and ncpa[1].gain == 0.3
    assert all(c.gain == gains[("cnn", c.magnitude, "scalar")] for c in cases
               if c.system == "cnn" and c.variant not in ("on",))
    with pytest.raises(ValueError, match="must not share a seed"):
        OperatorConfig(seeds=(1, 11), tune_seeds=(1,)).check()


@pytest.mark.slow
def test_a_short_run_through_the_daemon_gives_numbers_that_make_physical_sense(tmp_path, capsys):
    out = tmp_path / "op"
    rc = main(["--groups", "og,handover", "--systems", "cnn", "--seeds", "11", "--tune-seeds", "1", "--gains",
               "0.5", "--frames", "1400", "--settle", "900", "--fit-frames", "500", "--out", str(out), "--json",
               str(tmp_path / "op.json"), "--quiet"])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "optical-gain tracking" in text and "hand-over CNN -> linear" in text and "CPU" in text
    pairs = json.loads((tmp_path / "op.json").read_text())
    assert all({"group", "condition", "seeds", "machine", "settings"} <= set(p) for p in pairs)
    og = {p["condition"]: p for p in pairs if p["group"] == "og" and p["on"] == "on"}
    assert set(og) == {"none", "NCPA 50 nm", "NCPA 100 nm", "DM shift 0.3 pitch"}
    assert 0 < og["NCPA 100 nm"]["strehl_off"] < og["NCPA 50 nm"]["strehl_off"] < og["none"]["strehl_off"] <= 1
    for cond in ("NCPA 50 nm", "NCPA 100 nm"):  # the tracker reads the pyramid's gains as push-pull does
        p = og[cond]
        assert 0.3 < p["og_mean"] < 1.2 and abs(p["og_mean"] - p["push_pull_og_mean"]) < 0.1
        assert p["og_tracked_minus_push_pull_rms"] < 0.2
    runs = {r.name for r in (out / "runs").glob("*.json")}
    assert len(runs) == 3 + 9 + 4  # tuning (8, 4, 8 tracked), og, hand-overs plain and bumpless at 8 and 4
    hand = {p["condition"]: p for p in pairs if p["group"] == "handover"}
    plain = hand["plain, magnitude 4: linear -> CNN"]
    assert np.isfinite(plain["switch_step_um"]) and plain["switch_step_um"] > 0
    assert plain["switch_step_um"] == pytest.approx(plain["predicted_step_um"], rel=0.5)
    assert hand["bumpless, magnitude 4: linear -> CNN"]["predicted_step_um"] < 0.2 * plain["predicted_step_um"]
    # resumable: a rerun keeps the rows and runs nothing
    assert main(["--groups", "og,handover", "--systems", "cnn", "--seeds", "11", "--tune-seeds", "1", "--gains",
                 "0.5", "--frames", "1400", "--settle", "900", "--fit-frames", "500", "--out", str(out),
                 "--quiet"]) == 0
