"""Smoke test of ``rtc bench loop``: a few hundred frames, JSON rows with the documented keys."""

from __future__ import annotations

import json

import pytest

from rtc.bench import loop as bench_loop


@pytest.mark.bench
@pytest.mark.slow
def test_bench_loop_writes_json_rows(tmp_path):
    out = tmp_path / "b.json"
    rc = bench_loop.main(["--frames", "300", "--warmup", "50", "--rates", "500", "--engines", "linear",
                          "--probe-s", "0.4", "--in-process", "--json", str(out)])
    assert rc == 0
    rows = json.loads(out.read_text())
    assert [r["case"] for r in rows] == ["linear@500Hz", "linear@in-process"]
    inproc = rows[1]  # camera and loop in one thread: every frame processed, none missed
    assert inproc["frames"] == 300 and inproc["missed_frames"] == 0 and inproc["overhead_median_us"] > 0
    r = rows[0]
    for key in ("case", "rate_hz", "engine", "median_us", "p99_us", "p999_us", "max_us", "missed_frames", "frames"):
        assert key in r
    # a loaded shared machine may make the loop miss frames: only the bookkeeping is checked here
    assert r["engine"] == "linear" and r["rate_hz"] == 500 and r["frames"] > 0
    assert r["frames"] + r["missed_frames"] <= 350
    assert 0 < r["median_us"] <= r["p99_us"] <= r["max_us"]
    assert out.with_suffix(".png").exists()
    stalls = r["machine_stalls"]  # the same-run baseline: both probes, on the loop's CPU
    assert stalls["sleep"]["wakes"] == 400 and stalls["spin"]["seconds"] >= 0.2


def test_bench_loop_usage_errors():
    assert bench_loop.main(["--engines", "gpu"]) == 2
