"""The machine baseline probes of ``rtc bench loop`` / ``rtc bench stalls``: shapes and invariants of the results."""

from __future__ import annotations

import json

from rtc.bench.stalls import THRESHOLDS_US, main, probe, wake_probe


def test_spin_probe_counts_fall_with_the_threshold_and_cover_the_time():
    r = probe(0.05)
    counts = [r["gaps_over_us"][str(t)] for t in THRESHOLDS_US]
    assert counts == sorted(counts, reverse=True)  # a gap over 500 µs is also over 100 µs
    assert 0.05 <= r["seconds"] < 1.0 and 0.0 <= r["lost_fraction"] < 1.0
    assert r["n_gaps"] >= counts[0] and r["max_gap_us"] >= (50 if counts[0] else 0)


def test_sleep_probe_wakes_once_per_tick_and_never_early():
    r = wake_probe(0.05, rate_hz=1000.0)
    assert r["wakes"] == 50
    assert 0.0 <= r["median_late_us"] <= r["p99_late_us"] <= r["max_late_us"]
    counts = [r["late_over_us"][str(t)] for t in THRESHOLDS_US]
    assert counts == sorted(counts, reverse=True) and counts[0] <= 50


def test_cli_writes_one_object_per_cpu(tmp_path, capsys):
    out = tmp_path / "stalls.json"
    assert main(["--seconds", "0.2", "--cpus", "0", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert [r["case"] for r in rows] == ["cpu0"] and rows[0]["cpu"] == 0
    assert rows[0]["sleep"]["wakes"] == 200 and "spinning thread loses its CPU" in capsys.readouterr().out
